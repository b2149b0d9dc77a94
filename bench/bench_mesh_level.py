"""Meshes of trained runs at several ``eval mesh --residual-level`` values, and the TSDF beside them.

For each run directory (an SDF run, e.g. the ``default`` runs that ``bench_matrix.py`` caches in
``bench/.cache/matrix/runs/``) this extracts ``eval mesh --method mc --res 192`` at each level of
``--levels`` (0: the SDF's zero level alone, the extraction before the residual was taken in) and,
unless ``--no-tsdf``, ``eval mesh`` with its default method (TSDF fusion at 256), and scores each
with ``eval geometry`` against the run's ground-truth mesh (F@0.5%, F@1% of the diagonal,
precision and recall at 1%, Chamfer-L1). The runs are not retrained: every column is the same
checkpoint. Writes ``OUT/results.json``, ``OUT/results.md`` (the table, with its date and command)
and ``OUT/mesh_level.png`` (F@1% per run and extraction).

    python bench/bench_matrix.py --cells thin:96:100:black,fandisk:96:30:white   # trains, caches
    python bench/bench_mesh_level.py bench/.cache/matrix/runs/*-default-1min
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
sys.path.insert(0, str(ROOT))


def _sh(cmd: list) -> None:
    p = subprocess.run([str(c) for c in cmd], cwd=ROOT, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"exit {p.returncode}: {shlex.join(map(str, cmd))}: {p.stderr.strip()[-500:]}")


def score(run: Path, method: str, level: float | None, gt: Path, out: Path, res: int = 192) -> dict:
    """Extract one mesh of ``run`` into ``out`` (mc: at ``res``) and score it against ``gt``; its record."""
    py = [sys.executable, "-m", "eval"]
    flags = ["--method", "mc", "--res", res, "--residual-level", level] if method == "mc" else []
    t0 = time.perf_counter()
    _sh([*py, "mesh", "--run", run, *flags, "--colors", "false", "--progress", "false", "--out", out])
    seconds = time.perf_counter() - t0
    _sh([*py, "geometry", "--mesh", out, "--gt", gt, "--tau-fractions", "0.005,0.01"])
    geo = json.loads((out.parent / "geometry.json").read_text())
    t05, t1 = geo["thresholds"]
    return {
        "F@0.5%": t05["fscore"],
        "F@1%": t1["fscore"],
        "P@1%": t1["precision"],
        "R@1%": t1["recall"],
        "chamfer_l1": geo["chamfer_l1"],
        "mesh_s": seconds,
    }


def run_record(run: Path, levels: list[float], tsdf: bool, scratch: Path, res: int = 192) -> dict:
    """Every extraction of one run; ``scratch`` holds its meshes."""
    from datagen.dataset.reader import load_dataset
    from nerf.train.checkpoint import checkpoint_step, list_checkpoints, read_run_config, run_data_dir

    cfg = read_run_config(run)
    gt = load_dataset(run_data_dir(run, cfg), splits=("train",), load_depth=False).mesh_path
    if gt is None:
        raise FileNotFoundError(f"{run}: its dataset has no ground-truth mesh (mesh_path)")
    newest = list_checkpoints(run)  # eval mesh extracts the newest
    rec = {"run": str(run), "name": run.name, "field": cfg.field, "steps": checkpoint_step(newest[0]) if newest else 0}
    scratch.mkdir(parents=True, exist_ok=True)
    for level in levels:
        rec[f"mc {level:g}"] = score(run, "mc", level, gt, scratch / f"mc-{level:g}.ply", res)
    if tsdf:
        rec["tsdf"] = score(run, "tsdf", None, gt, scratch / "tsdf.ply")
    return rec


def table(records: list[dict], columns: list[str]) -> str:
    head = "| run | steps | " + " | ".join(f"{c}: F@0.5% / F@1% / Chamfer-L1" for c in columns) + " |"
    lines = [head, "|---|---|" + "---|" * len(columns)]
    for r in records:
        cells = [f"{r[c]['F@0.5%']:.3f} / {r[c]['F@1%']:.3f} / {r[c]['chamfer_l1']:.5f}" for c in columns]
        lines.append(f"| {r['name']} | {r['steps']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(records: list[dict], columns: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(records) + 2), 4))
    x = np.arange(len(records))
    w = 0.8 / len(columns)
    for i, c in enumerate(columns):
        ax.bar(x + i * w, [r[c]["F@1%"] for r in records], w, label=c)
    names = [r["name"].replace("-5t-default-1min", "") for r in records]
    ax.set_xticks(x + 0.4 - w / 2, names, rotation=30, ha="right")
    ax.set_ylabel("F@1%")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="trained SDF run directories")
    ap.add_argument("--levels", default="0,0.09,0.26", help="eval mesh --residual-level values, comma-separated")
    ap.add_argument("--no-tsdf", action="store_true", help="leave out eval mesh's default (TSDF) extraction")
    ap.add_argument("--res", type=int, default=192, help="eval mesh --res of the mc extractions")
    ap.add_argument("--out", type=Path, default=BENCH / "results" / "mesh-level")
    ap.add_argument("--cache", type=Path, default=BENCH / ".cache" / "mesh-level", help="the meshes, per run")
    args = ap.parse_args(argv)
    try:
        levels = [float(v) for v in args.levels.split(",")]
    except ValueError:
        ap.error(f"--levels: comma-separated numbers, got {args.levels!r}")
    if not all(v >= 0 for v in levels):
        ap.error(f"--levels: each must be >= 0, got {args.levels!r}")
    for run in args.runs:
        if not (run / "config.json").is_file():
            ap.error(f"{run}: not a run directory (no config.json)")
    columns = [f"mc {v:g}" for v in levels] + ([] if args.no_tsdf else ["tsdf"])
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    records = []
    for i, run in enumerate(args.runs, 1):
        rec = run_record(run, levels, not args.no_tsdf, args.cache / run.name, args.res)
        records.append(rec)
        scores = ", ".join(f"{c} {rec[c]['F@1%']:.3f}" for c in columns)
        print(f"[mesh-level] {i}/{len(args.runs)} {run.name}: F@1% {scores}", flush=True)
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = "python bench/bench_mesh_level.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    md = (
        (
            f"# Mesh extraction levels\n\n{when}, `{cmd}`, {time.perf_counter() - t0:.0f} s.\n\n"
            f"mc L: `eval mesh --method mc --res {args.res} --residual-level L` (0: the SDF's zero level only); tsdf: "
            "`eval mesh` (its default, TSDF fusion at 256); scored by `eval geometry` against the dataset's mesh "
            "(F at % of its diagonal). Every column is the same checkpoint of each run.\n\n"
        )
        + table(records, columns)
        + "\n"
    )
    (args.out / "results.md").write_text(md)
    (args.out / "results.json").write_text(json.dumps({"date": when, "command": cmd, "runs": records}, indent=1))
    plot(records, columns, args.out / "mesh_level.png")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
