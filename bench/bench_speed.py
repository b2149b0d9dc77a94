"""Speed against error: the sparse sampler beside dense marching (and kornia.nerf), same run.

Usage::

    .venv/bin/python bench/bench_speed.py                 # ~40 min on 2 cores, run it alone
    .venv/bin/python bench/bench_speed.py --quick         # smoke test (~4 min)

Every job trains in its own process (same seeds and threads, one after the other) for a wall-clock
budget; the test PSNR is measured at fixed training times with the clock stopped, on
``--eval-views`` test views (all pixels), and at the end on every test view. Per job the table
gives: steps and rays per second, ``samples_per_ray`` (field evaluations per training ray, every
pass and pre-pass counted, from ``metrics.jsonl``) and colour evaluations per ray, the CPU
utilisation of the training loop (user + system CPU seconds over wall seconds, evaluation
excluded), the PSNR at each time and the time to 30 dB (first evaluation at or above it, linearly
interpolated; ``-`` when not reached).

Parts:

1. ``primitives``, ``spot``, ``fuze`` at 128x128, 100 training views, ``--budget`` seconds each:
   ``sparse`` (the default) and ``dense`` (the previous release's default: 64 stratified + 64
   importance samples per ray, masked, occupancy grid at 64^3).
2. ``teapot`` at 64x64 on a black background: ``sparse`` and kornia.nerf (bench/kornia_baseline.py).
3. A harder scene: ``bob`` at 200x200, 80 training views from the whole sphere
   (``--hemisphere false``), ``sparse`` for ``--hard-minutes``, PSNR at 1, 3 and 10 minutes.

Writes ``--out``/speed.json, speed.md (the table) and speed.png (PSNR against training time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
CACHE = BENCH / ".cache" / "speed"
for p in (ROOT, BENCH):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from bench_geometry import read_metrics  # noqa: E402

MESHES = ROOT / "tests" / "data" / "meshes"
#: scene -> datagen make-scene arguments
SCENES = {
    "primitives": ["--preset", "primitives"],
    "spot": ["--mesh", str(MESHES / "spot" / "spot.obj"), "--up", "y"],
    "fuze": ["--mesh", str(MESHES / "fuze.ply"), "--up", "z"],
    "teapot-64": ["--mesh", str(MESHES / "teapot.stl"), "--up", "z", "--size", "64"],
    "bob-200-sphere": [
        "--mesh",
        str(MESHES / "bob" / "bob_tri.obj"),
        "--up",
        "y",
        "--size",
        "200",
        "--views",
        "80",
        "--hemisphere",
        "false",
    ],
}
#: configuration -> TrainConfig overrides of the default ("dense": the previous release's sampling)
CONFIGS = {
    "sparse": {},
    "dense": {"sampler": "dense", "n_fine": 64, "occ_res": 64, "distortion_weight": 0.1},
}
EVAL_TIMES = (5, 10, 15, 20, 25, 30, 40, 50, 60, 75, 90, 105, 120, 180, 240, 300, 450, 600)


def make_scene(name: str, args) -> Path:
    extra = SCENES[name]
    size = [] if "--size" in extra else ["--size", "128"]
    views = [] if "--views" in extra else ["--views", str(args.views)]
    out = CACHE / "data" / f"{name}-v{args.views}-t{args.test_views}-s{args.seed}"
    if not (out / "scene.json").is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            [
                sys.executable,
                "-m",
                "datagen",
                "make-scene",
                *extra,
                *size,
                *views,
                "--out",
                str(out),
                "--test-views",
                str(args.test_views),
                "--val-views",
                "1",
                "--seed",
                str(args.seed),
                "--quiet",
                "--overwrite",
                "true",
            ],
            cwd=ROOT,
            check=True,
        )
    return out


# ----------------------------------------------------------------------------- one job (worker)


def _cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class LoopCpu:
    """CPU seconds of a training loop between its step callbacks, and its CPU utilisation.

    Counting starts at the first callback, and so does the wall clock it is divided by: the CPU
    that ``train()`` spends before its first step (the dataset, the visual hull) is outside the
    training clock, and counting it put the column above the number of cores. Each callback
    calls :meth:`step` first and :meth:`resume` after its evaluation, which is not counted.
    ``cpu_seconds`` is the process's CPU clock (injected by the tests).
    """

    def __init__(self, cpu_seconds=_cpu_seconds):
        self._now = cpu_seconds
        self.cpu = 0.0
        self._mark = None
        self._wall0 = None

    def step(self, wall: float) -> None:
        """At a step callback, ``wall`` the training clock (seconds)."""
        now = self._now()
        if self._wall0 is None:
            self._wall0 = wall
        else:
            self.cpu += now - self._mark
        self._mark = now

    def resume(self) -> None:
        """After the callback's evaluation: its CPU is not counted."""
        self._mark = self._now()

    def utilisation(self, wall: float) -> float:
        """CPU seconds per wall second from the first callback to ``wall``; nan before a second one."""
        if self._wall0 is None or wall <= self._wall0:
            return float("nan")
        return self.cpu / (wall - self._wall0)


class _Evaluator:
    """Test PSNR on fixed views (all pixels), rendered by ``render(c2w, K, w, h) -> rgb``."""

    def __init__(self, frames, views, background):
        import torch

        from nerfkit.image import composite as composite_on

        self.frames, self.views = frames, list(views)
        self.gt = [composite_on(torch.from_numpy(frames.images[i]), background) for i in self.views]

    def psnr(self, render) -> float:
        import math

        se, n = 0.0, 0
        for i, gt in zip(self.views, self.gt):
            rgb = render(i)
            se += float(((rgb - gt) ** 2).sum())
            n += gt.numel()
        return 10.0 * math.log10(1.0 / max(se / n, 1e-12)) if n else float("nan")


def job_nerf(job: dict) -> dict:
    import dataclasses

    import torch

    from datagen.dataset import load_dataset
    from nerf.render import render_image
    from nerf.train import train
    from nerf.train.checkpoint import background_color
    from nerf.train.config import TrainConfig

    torch.set_num_threads(job["threads"])
    out = CACHE / "runs" / f"{job['scene']}-{job['config']}"
    cfg = dataclasses.replace(
        TrainConfig(),
        data=job["data"],
        out=str(out),
        iters=10**7,
        val_every=0,
        seed=job["seed"],
        threads=job["threads"],
        minutes=job["budget"] / 60.0,
        **job["overrides"],
    )
    ds = load_dataset(job["data"], splits=("test",), load_depth=False)
    test = ds.splits["test"]
    bg = background_color(cfg.background, torch.device("cpu"))
    ev = _Evaluator(test, range(min(job["eval_views"], test.n)), bg)
    times = [t for t in EVAL_TIMES if t <= job["budget"]]
    series, state, clock = [], {"i": 0}, LoopCpu()

    def render(model, i):
        c2w = torch.from_numpy(test.c2w[i])
        return render_image(model, c2w, test.intrinsics(i), test.width, test.height, cfg.render, bg).rgb

    def callback(step, wall, model):
        clock.step(wall)
        while state["i"] < len(times) and wall >= times[state["i"]]:
            model.eval()
            p = ev.psnr(lambda i: render(model, i))
            model.train()
            series.append({"t": times[state["i"]], "wall": wall, "step": step, "psnr": p})
            print(
                f"[{job['scene']}/{job['config']}] t={times[state['i']]}s step={step} psnr={p:.2f}",
                file=sys.stderr,
                flush=True,
            )
            state["i"] += 1
        clock.resume()

    res = train(cfg, progress=False, overwrite=True, callback=callback)
    from nerf.train.checkpoint import load_run

    model = load_run(out).model
    final = _Evaluator(test, range(test.n), bg).psnr(lambda i: render(model, i))
    return _summary(job, res, cfg.rays, out, clock.utilisation(res.wall_time), series, final)


def _summary(job: dict, res, rays: int, run: Path, cpu_util: float, series: list, final: float) -> dict:
    """One table row: rates, evaluations per ray over the second half of the run, CPU use."""
    metrics = read_metrics(run)
    spr = [m for m in metrics if "samples_per_ray" in m]
    tail = spr[len(spr) // 2 :] or spr
    return {
        "job": job,
        "steps": res.step,
        "wall": res.wall_time,
        "steps_per_s": res.step / res.wall_time,
        "rays_per_s": res.step * rays / res.wall_time,
        "samples_per_ray": sum(m["samples_per_ray"] for m in tail) / max(1, len(tail)),
        "color_per_ray": sum(m.get("color_per_ray", 0.0) for m in tail) / max(1, len(tail)),
        "cpu_util": cpu_util,
        "series": series,
        "final_psnr": final,
    }


def job_kornia(job: dict) -> dict:
    import kornia_baseline as kb
    import numpy as np
    import torch

    from datagen.dataset import load_dataset

    torch.set_num_threads(job["threads"])
    ds = load_dataset(job["data"], splits=("train", "test"), load_depth=False)
    train_f, test = ds.splits["train"], ds.splits["test"]
    bg = torch.zeros(3) if job.get("background") == "black" else torch.ones(3)
    kr = kb.KorniaRun(train_f, ds.near, ds.far, bg, seed=job["seed"])
    cams = kb.to_kornia_cameras(test.c2w, test.fx, test.fy, test.cx, test.cy, test.width, test.height)
    v, u = np.meshgrid(np.arange(test.height), np.arange(test.width), indexing="ij")

    def render(i):
        return kr.render(cams, [i], u.reshape(1, -1), v.reshape(1, -1), seed=job["seed"]).view(
            test.height, test.width, 3
        )

    ev = _Evaluator(test, range(min(job["eval_views"], test.n)), bg)
    times = [t for t in EVAL_TIMES if t <= job["budget"]]
    series, state, clock = [], {"i": 0}, LoopCpu()

    def callback(step, wall, loss):
        clock.step(wall)
        while state["i"] < len(times) and wall >= times[state["i"]]:
            p = ev.psnr(render)
            series.append({"t": times[state["i"]], "wall": wall, "step": step, "psnr": p})
            print(
                f"[{job['scene']}/kornia] t={times[state['i']]}s step={step} psnr={p:.2f}", file=sys.stderr, flush=True
            )
            state["i"] += 1
        clock.resume()

    steps, wall = kr.train(job["budget"], callback)
    final = _Evaluator(test, range(test.n), bg).psnr(render)
    return {
        "job": job,
        "steps": steps,
        "wall": wall,
        "steps_per_s": steps / wall,
        "rays_per_s": steps * kr.batch_size / wall,
        "samples_per_ray": float(kr.num_ray_points),
        "color_per_ray": float(kr.num_ray_points),
        "cpu_util": clock.utilisation(wall),
        "series": series,
        "final_psnr": final,
    }


def run_job(job: dict) -> dict:
    """One job in a fresh process: no state leaks from one configuration to the next."""
    path = CACHE / "jobs" / f"{job['scene']}-{job['config']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(job))
    subprocess.run([sys.executable, __file__, "--worker", str(path)], cwd=ROOT, check=True)
    return json.loads(path.with_suffix(".result.json").read_text())


def worker(path: str) -> None:
    from nerfkit.memory import reuse_freed_memory

    reuse_freed_memory()  # as every command does (nerfkit.cli.run_main): the jobs train in-process
    job = json.loads(Path(path).read_text())
    res = job_kornia(job) if job["config"] == "kornia" else job_nerf(job)
    Path(path).with_suffix(".result.json").write_text(json.dumps(res, indent=1))


# ----------------------------------------------------------------------------- report


def time_to(series: list[dict], thr: float) -> float | None:
    prev = None
    for s in series:
        if s["psnr"] >= thr:
            if prev is None:
                return float(s["wall"])
            f = (thr - prev["psnr"]) / max(s["psnr"] - prev["psnr"], 1e-9)
            return float(prev["wall"] + f * (s["wall"] - prev["wall"]))
        prev = s
    return None


def psnr_at(series: list[dict], t: float) -> float | None:
    return next((s["psnr"] for s in series if s["t"] == t), None)


def markdown(results: list[dict], cmd: str, elapsed: float) -> str:
    fmt = lambda x, f="{:.2f}": "-" if x is None else f.format(x)  # noqa: E731
    cols = (15, 30, 60, 120)
    lines = [
        "# Speed: sparse sampler vs dense marching",
        "",
        f"`{cmd}` on {platform.node()} ({os.cpu_count()} CPUs), {elapsed / 60:.1f} min, "
        f"{time.strftime('%Y-%m-%d %H:%M')}. PSNR on the first test views at each training time (clock "
        "stopped), final PSNR on every test view; samples/ray = field evaluations per training ray, "
        "every pass counted (second half of the run); CPU = user+sys seconds of the training loop "
        "per wall second (2 = both cores).",
        "",
        "| scene | config | steps/s | rays/s | samples/ray | colour/ray | CPU | "
        + " | ".join(f"PSNR@{c}s" for c in cols)
        + " | final PSNR | time to 30 dB |",
        "|" + "---|" * (9 + len(cols)),
    ]
    for r in results:
        j = r["job"]
        if j["scene"].startswith("bob-200"):
            continue
        lines.append(
            f"| {j['scene']} | {j['config']} | {r['steps_per_s']:.2f} | {r['rays_per_s']:.0f} | "
            f"{r['samples_per_ray']:.1f} | {r['color_per_ray']:.1f} | {r['cpu_util']:.2f} | "
            + " | ".join(fmt(psnr_at(r["series"], c)) for c in cols)
            + f" | {r['final_psnr']:.2f} | {fmt(time_to(r['series'], 30.0), '{:.0f} s')} |"
        )
    by = {(r["job"]["scene"], r["job"]["config"]): r for r in results}
    lines += ["", "Ratios, same scene, same run (sparse / dense):", ""]
    for s in ("primitives", "spot", "fuze"):
        a, b = by.get((s, "sparse")), by.get((s, "dense"))
        if a and b:
            lines.append(
                f"- {s}: rays/s x{a['rays_per_s'] / b['rays_per_s']:.2f}, samples/ray "
                f"{a['samples_per_ray']:.1f} vs {b['samples_per_ray']:.1f}, PSNR@120s "
                f"{fmt(psnr_at(a['series'], 120))} vs {fmt(psnr_at(b['series'], 120))}"
            )
    a, k = by.get(("teapot-64", "sparse")), by.get(("teapot-64", "kornia"))
    if a and k:
        lines.append(
            f"- teapot 64x64 (black background): sparse {fmt(psnr_at(a['series'], 120))} dB vs "
            f"kornia.nerf {fmt(psnr_at(k['series'], 120))} dB at 120 s"
        )
    hard = [r for r in results if r["job"]["scene"].startswith("bob-200")]
    for r in hard:
        lines += [
            "",
            f"Harder scene: bob, 200x200, 80 views over the whole sphere, `{r['job']['config']}`: "
            + ", ".join(f"PSNR@{t // 60} min {fmt(psnr_at(r['series'], t))}" for t in (60, 180, 600))
            + f"; final {r['final_psnr']:.2f} dB; {r['steps_per_s']:.2f} steps/s, "
            f"{r['samples_per_ray']:.1f} samples/ray, CPU {r['cpu_util']:.2f}.",
        ]
    return "\n".join(lines) + "\n"


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(dict.fromkeys(r["job"]["scene"] for r in results))
    fig, axes = plt.subplots(1, len(scenes), figsize=(4 * len(scenes), 3.4), squeeze=False)
    for ax, s in zip(axes[0], scenes):
        for r in (r for r in results if r["job"]["scene"] == s):
            ser = r["series"]
            ax.plot(
                [p["wall"] for p in ser],
                [p["psnr"] for p in ser],
                marker="o",
                ms=3,
                label=f"{r['job']['config']} ({r['samples_per_ray']:.0f} evals/ray)",
            )
        ax.axhline(30, color="grey", lw=0.5, ls="--")
        ax.set_title(s)
        ax.set_xlabel("training time (s)")
        ax.set_ylabel("test PSNR (dB)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def plan_jobs(args) -> list[dict]:
    """The jobs of the three parts, one after the other (scenes made once, cached)."""
    common = dict(seed=args.seed, threads=args.threads, eval_views=args.eval_views)
    jobs = []
    for s in [x for x in args.scenes.split(",") if x]:
        data = str(make_scene(s, args))
        for c, over in CONFIGS.items():
            jobs.append(dict(scene=s, config=c, data=data, overrides=over, budget=args.budget, **common))
    if not args.quick:
        data = str(make_scene("teapot-64", args))
        jobs.append(
            dict(
                scene="teapot-64",
                config="sparse",
                data=data,
                overrides={"background": "black"},
                budget=args.budget,
                **common,
            )
        )
        jobs.append(
            dict(
                scene="teapot-64",
                config="kornia",
                data=data,
                overrides={},
                background="black",
                budget=args.budget,
                **common,
            )
        )
    if args.hard_minutes > 0:
        data = str(make_scene("bob-200-sphere", args))
        jobs.append(
            dict(
                scene="bob-200-sphere",
                config="sparse",
                data=data,
                overrides={},
                budget=args.hard_minutes * 60.0,
                **common,
            )
        )
    return jobs


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", type=float, default=120.0, help="training seconds per job (parts 1 and 2)")
    ap.add_argument("--hard-minutes", type=float, default=10.0, help="training minutes of part 3 (0 = skip)")
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--test-views", type=int, default=20)
    ap.add_argument("--eval-views", type=int, default=5, help="test views at the intermediate times")
    ap.add_argument("--scenes", default="primitives,spot,fuze", help="part 1")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="smoke test: primitives only, 20 s, no part 3")
    ap.add_argument("--out", default=str(BENCH / "results" / "speed"))
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.worker)
        return
    if args.quick:
        args.budget, args.hard_minutes, args.scenes, args.views, args.test_views = 20.0, 0.0, "primitives", 30, 4
    t0 = time.perf_counter()
    jobs = plan_jobs(args)
    results = []
    for i, job in enumerate(jobs):
        print(f"[bench] job {i + 1}/{len(jobs)}: {job['scene']} {job['config']}", file=sys.stderr, flush=True)
        results.append(run_job(job))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = "python bench/bench_speed.py " + " ".join(sys.argv[1:] if argv is None else argv)
    elapsed = time.perf_counter() - t0
    (out / "speed.json").write_text(json.dumps(results, indent=1))
    (out / "speed.md").write_text(markdown(results, cmd.strip(), elapsed))
    plot(results, out / "speed.png")
    print((out / "speed.md").read_text())


if __name__ == "__main__":
    main()
