"""Run time against error: train each configuration for a fixed wall-clock budget, side by side.

Usage (see bench/README.md)::

    .venv/bin/python bench/run_bench.py                       # default run (~25 min on 2 cores)
    .venv/bin/python bench/run_bench.py --size 64 --views 20 --test-views 4 --budget 20 \
        --scenes primitives                                   # smoke test (~3 min)
    .venv/bin/python bench/run_bench.py --full                # every config on every scene, 300 s

One process per (scene, configuration) job, so that peak memory is per job and no state leaks.
The parent generates the scenes (``python -m datagen make-scene``, cached under bench/.cache/),
runs the jobs one after another (same threads, same seeds), and writes bench/results/.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
CACHE = BENCH / ".cache"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))

import report  # noqa: E402 - bench/ is put on sys.path just above
from report import REPORT_TIMES  # noqa: E402

# ----------------------------------------------------------------------------- what is measured

#: datagen make-scene arguments of each scene (real meshes: spot is y-up, fuze z-up, bunny y-up)
SCENES: dict[str, list[str]] = {
    "primitives": ["--preset", "primitives"],
    "thin": ["--preset", "thin"],
    "textured": ["--preset", "textured"],
    "spot": ["--mesh", str(ROOT / "tests/data/meshes/spot/spot.obj"), "--up", "y"],
    "fuze": ["--mesh", str(ROOT / "tests/data/meshes/fuze.ply"), "--up", "z"],
    "bunny": ["--mesh", str(ROOT / "tests/data/meshes/bunny.ply"), "--up", "y"],
}

#: configuration -> (preset, TrainConfig overrides); "kornia" is bench/kornia_baseline.py
CONFIGS: dict[str, tuple[str, dict]] = {
    "vanilla": ("vanilla", {}),
    "mlp-small": ("mlp-small", {}),
    # the density grid field, as these were measured (the default now takes the SDF field where
    # the images have alpha: bench/bench_geometry.py)
    "default": ("default", dict(field="grid")),  # = grid-dense + occupancy + early stop + colour skip
    "grid-dense": ("default", dict(field="grid", occupancy=False, early_stop=0.0, color_min_weight=0.0)),
    "+occupancy": ("default", dict(field="grid", early_stop=0.0, color_min_weight=0.0)),
    "+early-stop": ("default", dict(field="grid", color_min_weight=0.0)),
    "+bf16": ("default", dict(field="grid", bf16=True)),
    "kornia": ("kornia", {}),
}
ALIASES = {"+color-skip": "default"}
GRID_CONFIGS = ("default", "grid-dense", "+occupancy", "+early-stop", "+bf16")

#: extra evaluation times (finer time-to-threshold), skipped for configs whose evaluation is slow
EXTRA_TIMES = (5.0, 10.0, 20.0, 45.0, 90.0, 180.0, 240.0)


# ----------------------------------------------------------------------------- helpers


def _hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:10]


def scene_dir(name: str, args) -> Path:
    spec = {
        "scene": SCENES[name],
        "size": args.size,
        "views": args.views,
        "test": args.test_views,
        "val": 1,
        "seed": args.seed,
    }
    return CACHE / "scenes" / f"{name}-{args.size}px-{args.views}v-{args.test_views}t-{_hash(spec)}"


def make_scene(name: str, args) -> Path:
    from scene_cache import make_dataset

    return make_dataset(SCENES[name], scene_dir(name, args), args)


def maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


class RssSampler:
    """Peak RSS (MB) of this process while not paused, sampled every ``dt`` s (psutil)."""

    def __init__(self, dt: float = 0.02):
        try:
            import psutil

            self._proc = psutil.Process()
        except ImportError:  # fall back to ru_maxrss (includes evaluation peaks)
            self._proc = None
        self.dt, self.peak, self.paused = dt, 0.0, False
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def rss(self) -> float:
        return self._proc.memory_info().rss / 2**20 if self._proc else maxrss_mb()

    def _run(self):
        while not self._stop.wait(self.dt):
            if not self.paused:
                self.peak = max(self.peak, self.rss())

    def __enter__(self):
        self.baseline = self.rss()
        self.peak = self.baseline
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


# ----------------------------------------------------------------------------- evaluation sets


class EvalSet:
    """A fixed random pixel subset of test views, the same for every configuration.

    ``n_per_view`` pixels (without replacement, seeded) of each of ``views``; or all pixels.
    """

    def __init__(self, frames, views: list[int], n_per_view: int | None, seed: int):
        import numpy as np
        import torch

        from nerf.train.checkpoint import background_color
        from nerfkit.image import composite

        rng = np.random.default_rng(seed)
        h, w = frames.height, frames.width
        self.views = list(views)
        self.full = n_per_view is None or n_per_view >= h * w
        idx = []
        for _ in self.views:
            idx.append(np.arange(h * w) if self.full else np.sort(rng.choice(h * w, n_per_view, replace=False)))
        idx = np.stack(idx)
        self.u, self.v = idx % w, idx // w  # (n_views, n) integer pixel column / row
        bg = background_color("white")
        gts = []
        for k, vi in enumerate(self.views):
            rgba = torch.from_numpy(frames.images[vi][self.v[k], self.u[k]])
            gts.append(composite(rgba, bg))
        self.gt = torch.stack(gts)  # (n_views, n, 3)
        self.frames = frames

    @property
    def n_rays(self) -> int:
        return int(self.u.size)

    def psnr(self, rgb):
        """rgb (n_views, n, 3) -> mean of per-view PSNR and PSNR of the pooled MSE."""
        from nerfkit.image import psnr_from_mse

        mse = ((rgb.clamp(0, 1) - self.gt) ** 2).mean(dim=(1, 2))
        per_view = [psnr_from_mse(float(m)) for m in mse]
        return float(sum(per_view) / len(per_view)), psnr_from_mse(float(mse.mean()))

    def ours_rays(self):
        import torch

        from nerf.render.rays import camera_rays

        f = self.frames
        os_, ds_ = [], []
        for k, vi in enumerate(self.views):
            c2w = torch.from_numpy(f.c2w[vi])
            fx, fy, cx, cy = f.intrinsics(vi)
            u = torch.from_numpy(self.u[k]).float() + 0.5
            v = torch.from_numpy(self.v[k]).float() + 0.5
            o, d = camera_rays(c2w, fx, fy, cx, cy, u, v)
            os_.append(o)
            ds_.append(d)
        return torch.cat(os_), torch.cat(ds_)


def render_ours(model, cfg, es: EvalSet, chunk: int):
    """Our renderer on an EvalSet: returns rgb (n_views, n, 3) and n_evals (n_views, n)."""
    import torch

    from nerf.render import render_image, render_rays
    from nerf.train.checkpoint import background_color

    bg = background_color(cfg.background)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        if es.full:  # whole images: exactly what render_image does
            f = es.frames
            outs = [
                render_image(
                    model, torch.from_numpy(f.c2w[vi]), f.intrinsics(vi), f.width, f.height, cfg.render, bg, chunk=chunk
                )
                for vi in es.views
            ]
            rgb = torch.stack([o.rgb.reshape(-1, 3) for o in outs])
            nev = torch.stack([o.n_evals.reshape(-1) for o in outs])
        else:
            o, d = es.ours_rays()
            rs, ns = [], []
            for i in range(0, o.shape[0], chunk):
                out = render_rays(model, o[i : i + chunk], d[i : i + chunk], cfg.render, background=bg)
                rs.append(out.rgb)
                ns.append(out.n_evals)
            rgb = torch.cat(rs).view(len(es.views), -1, 3)
            nev = torch.cat(ns).view(len(es.views), -1)
    if was_training:
        model.train()
    return rgb, nev.float()


# ----------------------------------------------------------------------------- worker jobs


def _time_points(budget: float, extra: bool) -> list[float]:
    pts = [t for t in REPORT_TIMES if t <= budget] + ([t for t in EXTRA_TIMES if t <= budget] if extra else [])
    if budget not in pts:
        pts.append(budget)
    return sorted(set(pts))


def _train_cfg(name: str, data: Path, out: Path, job: dict):
    from nerf.train.config import preset_config

    preset, over = CONFIGS[name]
    cfg = preset_config(preset)
    return dataclasses.replace(
        cfg,
        **over,
        data=str(data),
        out=str(out),
        seed=job["seed"],
        threads=job["threads"],
        minutes=job.get("budget", 0.0) / 60.0,
        iters=job.get("iters", 10**9),
        val_every=0,
        ckpt_every=10**9,
        log_every=1,
        keep_ckpts=1,
    )


def bare_field_rate(model, cfg, n_points: int, reps: int = 3, seed: int = 1234) -> float:
    """Seconds of one forward+backward of ``model.fine`` (density and colour) on ``n_points``
    uniform points in the box with random unit directions (median of ``reps``)."""
    import torch

    from nerf.render.options import autocast as _autocast

    g = torch.Generator().manual_seed(seed)
    aabb = model.aabb
    ts = []
    for _ in range(reps):
        x = aabb[0] + torch.rand(n_points, 3, generator=g) * (aabb[1] - aabb[0])
        d = torch.nn.functional.normalize(torch.randn(n_points, 3, generator=g), dim=-1)
        t0 = time.perf_counter()
        with _autocast(cfg, x.device):
            s, c = model.fine(x, d)
        loss = s.float().mean() + c.float().mean()
        loss.backward()
        ts.append(time.perf_counter() - t0)
    for p in model.parameters():
        p.grad = None
    ts.sort()
    return ts[len(ts) // 2]


def _due_points(state: dict, points: list, budget: float, wall: float):
    """The time points that ``wall`` has reached and that are to be evaluated.

    Advances ``state["i"]``; extra (non-reported) points are skipped once ``state["extra"]`` is
    False (an evaluation took longer than ``--max-extra-eval-s``).
    """
    while state["i"] < len(points) and wall >= points[state["i"]]:
        tp = points[state["i"]]
        state["i"] += 1
        if tp in REPORT_TIMES or tp == budget or state["extra"]:
            yield tp


def _eval_point(render, es, job: dict, state: dict, tp: float, wall: float, step: int) -> dict:
    """Evaluate ``render(es) -> (rgb, evals)`` at one time point; the record of the series."""
    t0 = time.perf_counter()
    rgb, nev = render(es)
    p_view, p_pool = es.psnr(rgb)
    dt = time.perf_counter() - t0
    if dt > job["max_extra_eval_s"]:
        state["extra"] = False
    return {
        "t": tp,
        "wall": wall,
        "step": step,
        "psnr": p_view,
        "psnr_pooled": p_pool,
        "evals_per_ray": float(nev.mean()),
        "eval_s": dt,
    }


def job_train(job: dict) -> dict:
    """Train one configuration for ``budget`` seconds; evaluate at the time points (clock stopped)."""
    import torch

    from datagen.dataset import load_dataset
    from nerf.train import train

    torch.set_num_threads(job["threads"])
    res = {"job": job}
    data = Path(job["data"])
    ds = load_dataset(data, splits=("train", "test"), load_depth=False)
    test = ds.splits["test"]
    n_eval_views = min(job["eval_views"], test.n)
    es = EvalSet(test, list(range(n_eval_views)), max(1, job["eval_pixels"] // n_eval_views), job["seed"])
    name = job["config"]
    if name == "kornia":
        return _job_kornia(job, ds, es, res)
    run = CACHE / "runs" / f"{job['scene']}-{name}-{_hash(job)}"
    cfg = _train_cfg(name, data, run, job)
    res["config"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}
    budget = job["budget"]
    points = _time_points(budget, extra=True)
    series, step_walls, probes = [], [], []
    state = {"i": 0, "extra": True, "last_wall": 0.0}
    metrics_path = run / "metrics.jsonl"

    def callback(step, wall, model):
        step_walls.append(wall - state["last_wall"])
        state["last_wall"] = wall
        for tp in _due_points(state, points, budget, wall):
            rss.paused = True
            rec = _eval_point(lambda e: render_ours(model, cfg, e, job["chunk"]), es, job, state, tp, wall, step)
            if name in GRID_CONFIGS and job.get("probe", True):
                probes.append({"t": tp, "step": step, **_probe(model, cfg, metrics_path, step_walls)})
            series.append(rec)
            print(
                f"[{job['scene']}/{name}] t={tp:g}s wall={wall:.1f} step={step} psnr={rec['psnr']:.2f} "
                f"evals/ray={rec['evals_per_ray']:.1f} (eval {rec['eval_s']:.1f}s)",
                file=sys.stderr,
                flush=True,
            )
            rss.paused = False

    with RssSampler() as rss:
        t_start = time.perf_counter()
        result = train(cfg, progress=False, overwrite=True, callback=callback)
        res["train_elapsed_s"] = time.perf_counter() - t_start
    res["rss_baseline_mb"], res["rss_peak_train_mb"] = rss.baseline, rss.peak
    res.update(_train_stats(metrics_path, cfg.rays, result, step_walls))
    res["series"], res["probes"] = series, probes
    # final evaluation on every test view (a pixel subset of them where that would be too slow)
    from nerf.train.checkpoint import load_run

    loaded = load_run(run)
    model = loaded.model
    res.update(_final_eval(job, test, es, series, lambda e: render_ours(model, cfg, e, job["chunk"])))
    if name == "default" and job.get("mesh_res"):
        res["mesh"] = mesh_metrics(loaded, ds, job["mesh_res"])
    res["maxrss_mb"] = maxrss_mb()
    return res


def _samples_per_ray(metrics_path: Path) -> list[float]:
    recs = [json.loads(x) for x in metrics_path.read_text().splitlines()]
    return [r["samples_per_ray"] for r in recs if "samples_per_ray" in r]


def _probe(model, cfg, metrics_path: Path, step_walls: list[float]) -> dict:
    """Throughput probe, side by side with the steps just taken: the bare field on as many
    points as the last 20 steps evaluated, against the mean of the last 32 step times."""
    import numpy as np

    spr = _samples_per_ray(metrics_path)[-20:]
    n = int(round((float(np.mean(spr)) if spr else float("nan")) * cfg.rays))
    t_bare = bare_field_rate(model, cfg, n)
    t_step = float(np.mean(step_walls[-32:]))  # two occupancy-update periods
    return {"samples_per_step": n, "step_s": t_step, "bare_s": t_bare, "ratio": t_bare / t_step}


def _train_stats(metrics_path: Path, rays: int, result, step_walls: list[float]) -> dict:
    """Steps, evaluations per ray and throughput of a finished training run."""
    import numpy as np

    spr = _samples_per_ray(metrics_path)
    return {
        "steps": result.step,
        "wall": result.wall_time,
        "train_evals_per_ray": float(np.mean(spr)) if spr else None,
        "train_evals_per_ray_last": float(np.mean(spr[-50:])) if spr else None,
        "samples_per_s": float(np.sum(spr) * rays / result.wall_time) if spr else None,
        "steps_per_s": result.step / result.wall_time,
        "step_s_median": float(np.median(step_walls)) if step_walls else None,
    }


def _final_eval(job, test, es, series, render) -> dict:
    """PSNR on all test views; pixel subset (seeded) if the estimated time exceeds the cap."""
    per_ray = max((p["eval_s"] / es.n_rays for p in series), default=0.0)
    total = test.n * test.height * test.width
    fit = job["max_final_eval_s"] / per_ray if per_ray > 0 else total
    npv = None if fit >= total else max(es.n_rays // max(1, len(es.views)), int(fit // test.n))
    fs = EvalSet(test, list(range(test.n)), npv, job["seed"] + 1)
    t0 = time.perf_counter()
    rgb, nev = render(fs)
    p_view, p_pool = fs.psnr(rgb)
    return {
        "final": {
            "psnr": p_view,
            "psnr_pooled": p_pool,
            "evals_per_ray": float(nev.mean()),
            "views": test.n,
            "full_images": fs.full,
            "pixels": fs.n_rays,
            "eval_s": time.perf_counter() - t0,
        }
    }


def _job_kornia(job, ds, es, res) -> dict:
    import kornia_baseline as kb
    import torch

    train_f, test = ds.splits["train"], ds.splits["test"]
    res["ray_check_max_error"] = kb.check_rays(train_f, ds.near, ds.far, view=0)
    bg = torch.ones(3)
    kr = kb.KorniaRun(
        train_f,
        ds.near,
        ds.far,
        bg,
        num_ray_points=job["kornia_points"],
        batch_size=job["kornia_batch"],
        lr=job["kornia_lr"],
        num_img_rays=job["kornia_img_rays"],
        seed=job["seed"],
    )
    res["config"] = {
        **dict(num_ray_points=job["kornia_points"], batch_size=job["kornia_batch"], lr=job["kornia_lr"]),
        **dict(num_img_rays=job["kornia_img_rays"], ndc=False, irregular_ray_sampling=True),
        **dict(near=ds.near, far=ds.far),
    }
    test_cams = kb.to_kornia_cameras(test.c2w, test.fx, test.fy, test.cx, test.cy, test.width, test.height)
    budget = job["budget"]
    points = _time_points(budget, extra=True)
    series, state = [], {"i": 0, "extra": True}

    def render(e: EvalSet):
        rgb = kr.render(test_cams, e.views, e.u, e.v, chunk=job["chunk"], seed=job["seed"])
        return rgb.view(len(e.views), -1, 3), torch.full(e.u.shape, float(kr.num_ray_points))

    def callback(step, wall, loss):
        for tp in _due_points(state, points, budget, wall):
            rss.paused = True
            rec = _eval_point(render, es, job, state, tp, wall, step)
            series.append(rec)
            print(
                f"[{job['scene']}/kornia] t={tp:g}s wall={wall:.1f} step={step} psnr={rec['psnr']:.2f} "
                f"(eval {rec['eval_s']:.1f}s)",
                file=sys.stderr,
                flush=True,
            )
            rss.paused = False

    with RssSampler() as rss:
        steps, wall = kr.train(budget, callback)
    res["rss_baseline_mb"], res["rss_peak_train_mb"] = rss.baseline, rss.peak
    res["steps"], res["wall"] = steps, wall
    res["train_evals_per_ray"] = float(kr.num_ray_points)
    res["samples_per_s"] = steps * kr.batch_size * kr.num_ray_points / wall
    res["steps_per_s"] = steps / wall
    res["series"], res["probes"] = series, []
    res.update(_final_eval(job, test, es, series, render))
    res["maxrss_mb"] = maxrss_mb()
    return res


def job_dense(job: dict) -> dict:
    """Train for a fixed number of iterations; PSNR and evaluations per ray on all test views."""
    import torch

    from datagen.dataset import load_dataset
    from nerf.train import train
    from nerf.train.checkpoint import load_run

    torch.set_num_threads(job["threads"])
    data = Path(job["data"])
    ds = load_dataset(data, splits=("test",), load_depth=False)
    test = ds.splits["test"]
    run = CACHE / "runs" / f"{job['scene']}-{job['config']}-dense-{_hash(job)}"
    cfg = _train_cfg(job["config"], data, run, job)
    result = train(cfg, progress=False, overwrite=True)
    model = load_run(run).model
    fs = EvalSet(test, list(range(test.n)), None, job["seed"])
    t0 = time.perf_counter()
    rgb, nev = render_ours(model, cfg, fs, job["chunk"])
    p_view, p_pool = fs.psnr(rgb)
    hit = nev > 0
    return {
        "job": job,
        "steps": result.step,
        "wall": result.wall_time,
        "psnr": p_view,
        "psnr_pooled": p_pool,
        "evals_per_ray": float(nev.mean()),
        "evals_per_hit_ray": float(nev[hit].mean()) if hit.any() else 0.0,
        "hit_fraction": float(hit.float().mean()),
        "nominal_dense": cfg.render.n_coarse + cfg.render.n_coarse + cfg.render.n_fine,
        "eval_s": time.perf_counter() - t0,
    }


def mesh_metrics(run, ds, resolutions: list[int]) -> dict:
    """``eval mesh`` (its defaults: smoothed, calibrated level, outer surface, decimated) at each
    resolution, timed; F-score vs GT."""
    from eval.commands import MeshConfig, mesh_from_run
    from eval.geometry import compare_meshes
    from nerfkit.mesh import load_mesh

    gt = load_mesh(ds.mesh_path) if ds.mesh_path else None
    out = {}
    for res in resolutions:
        t0 = time.perf_counter()
        try:
            mesh = mesh_from_run(run, MeshConfig(run=str(run.run_dir), res=res, progress=False))
        except Exception as e:  # noqa: BLE001 - a failed extraction is a result, not a crash
            out[str(res)] = {"total_s": time.perf_counter() - t0, "error": str(e)}
            continue
        t1 = time.perf_counter()
        rec = {"total_s": t1 - t0, "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces))}
        if gt is not None:
            g = compare_meshes(mesh, gt, n_points=100_000)
            rec.update(
                fscore=g["fscore"],
                precision=g["precision"],
                recall=g["recall"],
                chamfer_l1=g["chamfer_l1"],
                tau=g["tau"],
                compare_s=time.perf_counter() - t1,
            )
        out[str(res)] = rec
        print(
            f"[mesh] res {res}: {rec['total_s']:.1f}s, F {rec.get('fscore', float('nan')):.3f}",
            file=sys.stderr,
            flush=True,
        )
    return out


def worker(path: str) -> None:
    from nerfkit.memory import reuse_freed_memory

    reuse_freed_memory()  # as every command does (nerfkit.cli.run_main): the jobs train in-process
    job = json.loads(Path(path).read_text())
    fn = {"train": job_train, "dense": job_dense}[job["kind"]]
    res = fn(job)
    Path(job["result"]).write_text(json.dumps(res, indent=1))


# ----------------------------------------------------------------------------- parent


def run_job(job: dict, resume: bool) -> dict:
    key = _hash(job)
    jdir = CACHE / "jobs"
    jdir.mkdir(parents=True, exist_ok=True)
    res_path = jdir / f"{job['kind']}-{job['scene']}-{job['config']}-{key}.json"
    if resume and res_path.is_file():
        print(f"[bench] reuse {res_path.name}", file=sys.stderr)
        return json.loads(res_path.read_text())
    job = {**job, "result": str(res_path)}
    spec = jdir / f"{res_path.stem}.job.json"
    spec.write_text(json.dumps(job))
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker", str(spec)], cwd=ROOT)
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    elapsed = time.perf_counter() - t0
    if p.returncode != 0 or not res_path.is_file():
        print(f"[bench] job {res_path.stem} failed (exit {p.returncode})", file=sys.stderr)
        return {"job": job, "error": f"exit {p.returncode}", "elapsed_s": elapsed}
    res = json.loads(res_path.read_text())
    res["peak_rss_mb"] = ru.ru_maxrss / 1024.0  # this job's process alone (os.wait4)
    res["elapsed_s"] = elapsed
    res_path.write_text(json.dumps(res, indent=1))
    print(f"[bench] {res_path.stem}: {elapsed:.0f} s", file=sys.stderr, flush=True)
    return res


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="primitives,spot,fuze", help="comma-separated: " + ",".join(SCENES))
    ap.add_argument(
        "--configs", default=",".join(CONFIGS), help="configs run on the first scene (and on all with --full)"
    )
    ap.add_argument("--other-configs", default="default", help="configs run on the other scenes ('all' = --configs)")
    ap.add_argument("--size", type=int, default=128, help="image width and height")
    ap.add_argument("--views", type=int, default=100, help="training views")
    ap.add_argument("--test-views", type=int, default=20, help="test views")
    ap.add_argument("--budget", type=float, default=60.0, help="training seconds per configuration")
    ap.add_argument("--eval-views", type=int, default=5, help="test views used at the intermediate time points")
    ap.add_argument("--eval-pixels", type=int, default=4096, help="random pixels (over --eval-views) at time points")
    ap.add_argument(
        "--max-final-eval-s",
        type=float,
        default=30.0,
        help="final evaluation renders all test views unless estimated slower than this "
        "(then a random pixel subset of all test views)",
    )
    ap.add_argument(
        "--max-extra-eval-s",
        type=float,
        default=4.0,
        help="evaluations slower than this drop the extra (non-reported) time points",
    )
    ap.add_argument(
        "--dense-iters", type=int, default=50, help="iterations of the dense-marching comparison (0 = skip)"
    )
    ap.add_argument("--dense-scenes", default="primitives", help="scenes of the dense-marching comparison")
    ap.add_argument("--mesh-res", default="128,256", help="extract_mesh resolutions for the default config ('' = skip)")
    ap.add_argument("--kornia-points", type=int, default=64, help="kornia: samples per ray")
    ap.add_argument("--kornia-batch", type=int, default=1024, help="kornia: rays per step")
    ap.add_argument("--kornia-lr", type=float, default=1e-3, help="kornia: Adam learning rate (setup_solver default)")
    ap.add_argument("--kornia-img-rays", type=int, default=128, help="kornia: rays drawn per training image per epoch")
    ap.add_argument("--chunk", type=int, default=2048, help="rays per chunk at evaluation")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads of every job")
    ap.add_argument("--seed", type=int, default=0, help="seed of scenes, training and evaluation pixels")
    ap.add_argument(
        "--full",
        action="store_true",
        help="full-size run: budget 300 s, every config on every scene, dense comparison 400 iterations",
    )
    ap.add_argument("--resume", action="store_true", help="reuse finished jobs from bench/.cache/jobs")
    ap.add_argument("--out", default=str(BENCH / "results"), help="results folder")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.full:
        args.budget = max(args.budget, 300.0)
        args.scenes = "primitives,thin,spot,fuze" if args.scenes == "primitives,spot,fuze" else args.scenes
        args.other_configs = "all"
        args.max_final_eval_s = max(args.max_final_eval_s, 600.0)
        args.dense_iters = max(args.dense_iters, 400)
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.worker:
        worker(args.worker)
        return
    t_all = time.perf_counter()
    scenes = [s for s in args.scenes.split(",") if s]
    for s in scenes:
        if s not in SCENES:
            sys.exit(f"--scenes: unknown scene {s!r}; choose from {', '.join(SCENES)}")
    first = [ALIASES.get(c, c) for c in args.configs.split(",") if c]
    other = first if args.other_configs == "all" else [ALIASES.get(c, c) for c in args.other_configs.split(",") if c]
    for c in set(first) | set(other):
        if c not in CONFIGS:
            sys.exit(f"--configs: unknown config {c!r}; choose from {', '.join(CONFIGS)}")
    dirs = {s: make_scene(s, args) for s in scenes}
    common = dict(seed=args.seed, threads=args.threads, chunk=args.chunk)
    mesh_res = [int(r) for r in args.mesh_res.split(",") if r]
    jobs = []
    for i, s in enumerate(scenes):
        for c in first if i == 0 else other:
            jobs.append(
                dict(
                    kind="train",
                    scene=s,
                    config=c,
                    data=str(dirs[s]),
                    budget=args.budget,
                    eval_views=args.eval_views,
                    eval_pixels=args.eval_pixels,
                    max_final_eval_s=args.max_final_eval_s,
                    max_extra_eval_s=args.max_extra_eval_s,
                    mesh_res=mesh_res if c == "default" else [],
                    kornia_points=args.kornia_points,
                    kornia_batch=args.kornia_batch,
                    kornia_lr=args.kornia_lr,
                    kornia_img_rays=args.kornia_img_rays,
                    **common,
                )
            )
    if args.dense_iters > 0:
        for s in [x for x in args.dense_scenes.split(",") if x in dirs]:
            for c in ("grid-dense", "default"):
                jobs.append(dict(kind="dense", scene=s, config=c, data=str(dirs[s]), iters=args.dense_iters, **common))
    results = []
    for k, job in enumerate(jobs):
        print(
            f"[bench] job {k + 1}/{len(jobs)}: {job['kind']} {job['scene']} {job['config']}",
            file=sys.stderr,
            flush=True,
        )
        results.append(run_job(job, args.resume))
    cmd = "python bench/run_bench.py " + " ".join(sys.argv[1:] if argv is None else argv)
    report.write_all(results, args, Path(args.out), cmd.strip(), time.perf_counter() - t_all)


if __name__ == "__main__":
    main()
