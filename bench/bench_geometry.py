"""Views AND geometry against training time: PSNR, depth error and the F-score of both extractors.

Usage (see bench/README.md)::

    .venv/bin/python bench/bench_geometry.py                  # ~45 min on 2 cores
    .venv/bin/python bench/bench_geometry.py --scenes primitives --minutes 1 --ablations '' \\
        --size 64 --views 30 --test-views 4                    # smoke test (~3 min)

Two parts, one after the other on the same machine, same seeds and threads:

1. **Default** on every scene for ``--minutes`` of training (wall clock, evaluation excluded):
   test PSNR on all test views at ``--psnr-at`` seconds (clock stopped) and at the end (there
   also with anti-aliased edges, ``eval psnr --supersample 4``), depth
   error inside the mask of the expected and the median depth, and both mesh extractors
   (``eval mesh --method mc`` and ``--method tsdf`` with their defaults) scored against the
   dataset's ground-truth mesh (``eval geometry``'s ``compare_meshes``).
2. **Ablations** on ``--ablation-scenes`` for ``--ablation-minutes``: the default with each
   geometry term switched off (opacity loss, distortion loss, random background) and with all
   three off (the training of the previous release), and with the distortion weight decaying
   to 0.3 of itself at ``lr_decay_steps`` (``--distortion-decay``), and with the previous default's
   grid growth (``grow-100-250``), measured the same way.

Writes ``--out``/results.json, results.md (the tables) and geometry.png (F-score against the
threshold for both extractors on every scene, and the ablations' F-score and depth error).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
for p in (ROOT, BENCH):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

#: datagen arguments of each scene (real meshes: spot and bob are y-up, fuze z-up)
SCENES = {
    "primitives": ["--preset", "primitives"],
    "spot": ["--mesh", str(ROOT / "tests/data/meshes/spot/spot.obj"), "--up", "y"],
    "fuze": ["--mesh", str(ROOT / "tests/data/meshes/fuze.ply"), "--up", "z"],
    "bob": ["--mesh", str(ROOT / "tests/data/meshes/bob/bob_tri.obj"), "--up", "y"],
}

#: ablation name -> TrainConfig overrides of the default (the ablations of experiments that lost and left
#: the product, grid growth, a sphere start of the SDF and a decaying distortion weight, are dropped;
#: their results stay in bench/results/geometry-*)
ABLATIONS = {
    "default": {},
    "no-opacity": {"opacity_weight": 0.0},  # these three: of the default field (sdf where the images have alpha)
    "no-distortion": {"distortion_weight": 0.0},
    "no-random-bg": {"random_background": False},
    "none (previous release)": {
        "field": "grid",
        "opacity_weight": 0.0,
        "distortion_weight": 0.0,
        "random_background": False,
    },
    "grid-field": {"field": "grid"},  # the density grid fine field (the default before the SDF field)
}


def make_scene(name: str, args) -> Path:
    """The scene's dataset under bench/.cache/geometry/, made by ``python -m datagen`` once."""
    from scene_cache import make_dataset

    out = BENCH / ".cache" / "geometry" / f"{name}-{args.size}px-{args.views}v-{args.test_views}t-s{args.seed}"
    return make_dataset(SCENES[name], out, args)


def run_job(scene: str, data: Path, name: str, overrides: dict, minutes: float, args) -> dict:
    """Train, then score views, depth and both meshes; every number of one table row."""
    import dataclasses

    import torch

    from datagen.dataset import load_dataset
    from eval.commands import PsnrConfig, eval_run
    from nerf.train import train, validate
    from nerf.train.checkpoint import load_run
    from nerf.train.config import TrainConfig
    from nerfkit.mesh import load_mesh

    torch.set_num_threads(args.threads)
    slug = name.split(" ")[0]
    run_dir = BENCH / ".cache" / "geometry" / "runs" / f"{scene}-{slug}-{minutes:g}min"
    fixed = dict(iters=10**6, seed=args.seed, threads=args.threads, val_every=0, ckpt_every=10**6)
    cfg = TrainConfig(data=str(data), out=str(run_dir), minutes=minutes, **fixed, **overrides)
    test = load_dataset(data, splits=("test",), load_depth=False).splits["test"]
    at = {"psnr": None, "step": None}
    cpu0 = os.times()
    every_view = dataclasses.replace(cfg, val_views=test.n)

    def callback(step, wall, model):
        if at["psnr"] is None and wall >= args.psnr_at:  # mean PSNR over every test view
            at["psnr"], at["step"], at["wall"] = (
                validate(model, test, every_view, model.aabb.device, None, step),
                step,
                wall,
            )

    t0 = time.perf_counter()
    result = train(cfg, progress=False, overwrite=True, callback=callback)
    rec = _train_record(scene, name, minutes, result, cpu0, t0, at, args, overrides, run_dir)
    ev = eval_run(PsnrConfig(run=str(run_dir), split="test", save_images=False))
    mean = ev["mean"]
    for k in ("psnr", "ssim", "psnr_masked", "depth_mae_rel", "depth_median_mae_rel", "depth_median_miss"):
        rec[k] = mean.get(k)
    # the same views with anti-aliased edges (4 x 4 rays per edge pixel): how much of the error is
    # thin-ray aliasing against the box-filtered images
    rec["psnr_ss4"] = eval_run(PsnrConfig(run=str(run_dir), split="test", save_images=False, supersample=4))["mean"][
        "psnr"
    ]
    run = load_run(run_dir)
    gt = load_mesh(load_dataset(data, splits=("train",), load_depth=False).mesh_path)
    for method in ("mc", "tsdf"):
        rec[method] = mesh_record(run, gt, method, args.n_points)
    print(
        f"[geometry] {scene}/{name}: {rec['steps']} steps, PSNR {rec['psnr']:.2f} "
        f"(@{args.psnr_at:g}s {rec[f'psnr@{args.psnr_at:g}s'] or float('nan'):.2f}), depth median "
        f"{100 * rec['depth_median_mae_rel']:.2f}% / expected {100 * rec['depth_mae_rel']:.2f}%, "
        f"F@1% mc {rec['mc']['F@1%']:.3f} tsdf {rec['tsdf']['F@1%']:.3f}",
        file=sys.stderr,
        flush=True,
    )
    return rec


def _train_record(scene, name, minutes, result, cpu0, t0, at, args, overrides, run_dir) -> dict:
    """The training columns of a row: steps, speed, CPU use, the PSNR at --psnr-at."""
    cpu1 = os.times()
    rec = {
        "scene": scene,
        "config": name,
        "minutes": minutes,
        "steps": result.step,
        "train_s": result.wall_time,
        "steps_per_s": result.step / max(result.wall_time, 1e-9),
        "cpu_cores_used": ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / max(time.perf_counter() - t0, 1e-9),
        f"psnr@{args.psnr_at:g}s": at["psnr"],
        "overrides": overrides,
    }
    rec["samples_per_ray"] = samples_per_ray(read_metrics(run_dir))
    return rec


def read_metrics(run_dir: Path) -> list[dict]:
    """The records of ``run_dir/metrics.jsonl``, in order."""
    return [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines() if x.strip()]


def samples_per_ray(metrics: list[dict], last: int = 20) -> float:
    """Field evaluations per training ray: the mean of the last ``last`` logged steps."""
    spr = [m["samples_per_ray"] for m in metrics if "samples_per_ray" in m][-last:]
    return sum(spr) / max(1, len(spr))


def fscores(g: dict) -> dict:
    """F@0.5%, F@1% and F@2% of a ``compare_meshes`` result (``eval geometry``'s geometry.json):
    its thresholds keyed by the fraction of the GT diagonal (None where it has no such tau)."""
    f = {round(t["tau_fraction_of_diagonal"], 4): t["fscore"] for t in g["thresholds"]}
    return {"F@0.5%": f.get(0.005), "F@1%": f.get(0.01), "F@2%": f.get(0.02)}


def mesh_record(run, gt, method: str, n_points: int) -> dict:
    """Extract the run's mesh with ``method`` (eval mesh's defaults) and score it against ``gt``."""
    from eval.commands import MeshConfig, mesh_from_run
    from eval.geometry import compare_meshes

    t1 = time.perf_counter()
    mesh = mesh_from_run(run, MeshConfig(run=str(run.run_dir), method=method, progress=False))
    t_mesh = time.perf_counter() - t1
    g = compare_meshes(mesh, gt, n_points=n_points)
    return {
        **fscores(g),
        "F@1%": g["fscore"],
        "precision": g["precision"],
        "recall": g["recall"],
        "chamfer_l1": g["chamfer_l1"],
        "vertices": len(mesh.vertices),
        "faces": len(mesh.faces),
        "extract_s": t_mesh,
        "thresholds": g["thresholds"],
    }


def _fmt(x, spec=".3f", scale=1.0):
    return "-" if x is None else format(x * scale, spec)


def table(rows: list[dict], psnr_key: str) -> str:
    head = (
        "| scene | config | train | steps | PSNR@120s | PSNR end | PSNR end, 4x4 at edges | depth MAE expected "
        "| depth MAE median "
        "| no median | extractor | F@0.5% | F@1% | Chamfer-L1 | vertices | extract s |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        for j, m in enumerate(("mc", "tsdf")):
            g = r[m]
            first = j == 0
            lines.append(
                "| "
                + " | ".join(
                    [
                        r["scene"] if first else "",
                        r["config"] if first else "",
                        f"{r['minutes']:g} min" if first else "",
                        str(r["steps"]) if first else "",
                        _fmt(r.get(psnr_key), ".2f") if first else "",
                        _fmt(r["psnr"], ".2f") if first else "",
                        _fmt(r.get("psnr_ss4"), ".2f") if first else "",
                        (_fmt(r["depth_mae_rel"], ".2f", 100) + "%") if first else "",
                        (_fmt(r["depth_median_mae_rel"], ".2f", 100) + "%") if first else "",
                        (_fmt(r.get("depth_median_miss"), ".2f", 100) + "%") if first else "",
                        m,
                        _fmt(g["F@0.5%"]),
                        _fmt(g["F@1%"]),
                        _fmt(g["chamfer_l1"], ".4f"),
                        str(g["vertices"]),
                        _fmt(g["extract_s"], ".0f"),
                    ]
                )
                + " |"
            )
    return "\n".join(lines)


def plot(rows: list[dict], ablations: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for r in rows:
        for m, ls in (("mc", "-"), ("tsdf", "--")):
            th = r[m]["thresholds"]
            axs[0].plot(
                [100 * t["tau_fraction_of_diagonal"] for t in th],
                [t["fscore"] for t in th],
                ls,
                marker="o",
                label=f"{r['scene']} {m}",
            )
    axs[0].set_xscale("log")
    axs[0].set_xlabel("threshold (% of the GT diagonal)")
    axs[0].set_ylabel("F-score")
    axs[0].set_title(f"default, {rows[0]['minutes']:g} min of training" if rows else "default")
    axs[0].grid(alpha=0.3)
    axs[0].legend(fontsize=7, ncol=2)
    if ablations:
        names = [f"{a['scene']}\n{a['config']}" for a in ablations]
        x = range(len(ablations))
        axs[1].bar([i - 0.2 for i in x], [a["mc"]["F@1%"] for a in ablations], 0.4, label="F@1% (mc)")
        axs[1].bar([i + 0.2 for i in x], [a["tsdf"]["F@1%"] for a in ablations], 0.4, label="F@1% (tsdf)")
        ax2 = axs[1].twinx()
        ax2.plot(list(x), [100 * a["depth_mae_rel"] for a in ablations], "k^-", label="depth MAE %")
        ax2.set_ylabel("expected depth MAE (% of diagonal)")
        axs[1].set_xticks(list(x), names, fontsize=7, rotation=20)
        axs[1].set_ylim(0, 1.05)
        axs[1].set_title(f"ablations, {ablations[0]['minutes']:g} min of training")
        axs[1].legend(loc="lower left", fontsize=7)
        ax2.legend(loc="lower right", fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="primitives,spot,fuze,bob", help="comma-separated: " + ",".join(SCENES))
    ap.add_argument("--minutes", type=float, default=5.0, help="training minutes of the default on every scene")
    ap.add_argument("--psnr-at", type=float, default=120.0, help="training seconds of the intermediate PSNR")
    ap.add_argument("--ablations", default=",".join(ABLATIONS), help="ablations to run ('' = none)")
    ap.add_argument("--ablation-scenes", default="primitives")
    ap.add_argument("--ablation-minutes", type=float, default=2.0)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--test-views", type=int, default=20)
    ap.add_argument("--n-points", type=int, default=200_000, help="surface samples per mesh")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default=str(BENCH / "results" / "geometry"))
    args = ap.parse_args(argv)
    from nerfkit.memory import reuse_freed_memory

    reuse_freed_memory()  # as every command does (nerfkit.cli.run_main): the jobs train in-process
    t_all = time.perf_counter()
    scenes = [s for s in args.scenes.split(",") if s]
    abl = [a for a in args.ablations.split(",") if a]
    for s in scenes + [s for s in args.ablation_scenes.split(",") if s]:
        if s not in SCENES:
            sys.exit(f"--scenes: unknown scene {s!r}; choose from {', '.join(SCENES)}")
    for a in abl:
        if a not in ABLATIONS:
            sys.exit(f"--ablations: unknown {a!r}; choose from {', '.join(ABLATIONS)}")
    rows = [run_job(s, make_scene(s, args), "default", {}, args.minutes, args) for s in scenes]
    ablations = [
        run_job(s, make_scene(s, args), a, ABLATIONS[a], args.ablation_minutes, args)
        for s in args.ablation_scenes.split(",")
        if s and abl
        for a in abl
    ]
    write_results(Path(args.out), rows, ablations, args, argv, time.perf_counter() - t_all)


def run_meta(script: str, argv, threads: int, elapsed_s: float) -> dict:
    """The header of a benchmark's results: command line, date, CPU, cores, torch, threads, time."""
    import torch

    return {
        "command": f"python {script} " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "threads": threads,
        "elapsed_min": elapsed_s / 60.0,
    }


def write_results(out: Path, rows: list, ablations: list, args, argv, elapsed_s: float) -> None:
    """results.json, results.md and geometry.png of the default rows and the ablations."""
    out.mkdir(parents=True, exist_ok=True)
    meta = run_meta("bench/bench_geometry.py", argv, args.threads, elapsed_s)
    (out / "results.json").write_text(json.dumps({"meta": meta, "default": rows, "ablations": ablations}, indent=1))
    key = f"psnr@{args.psnr_at:g}s"
    md = [
        f"# Geometry benchmark\n\n`{meta['command']}`, {meta['date']}, {meta['cpus']} cores, torch "
        f"{meta['torch']}, {meta['elapsed_min']:.0f} min in all. {args.size}x{args.size}, {args.views} "
        f"training / {args.test_views} test views. Depth MAE: inside the mask (alpha > 0.5), % of the GT "
        "diagonal; the median depth where the render has one, 'no median' the share of the mask where its "
        "opacity stays below 0.5; F-score at % of the GT diagonal; both extractors with `eval mesh` defaults.\n",
        "## Default, every scene\n",
        table(rows, key),
    ]
    if ablations:
        md += ["\n## Ablations\n", table(ablations, key)]
    md += ["\n## Training\n", "| scene | config | steps/s | samples/ray | CPU cores used |", "|---|---|---|---|---|"]
    md += [
        f"| {r['scene']} | {r['config']} | {r['steps_per_s']:.2f} | {r['samples_per_ray']:.1f} | "
        f"{r['cpu_cores_used']:.2f} |"
        for r in rows + ablations
    ]
    (out / "results.md").write_text("\n".join(md) + "\n")
    plot(rows, ablations, out / "geometry.png")
    print("\n".join(md))
    print(f"wrote {out}/results.md, results.json, geometry.png")


if __name__ == "__main__":
    main()
