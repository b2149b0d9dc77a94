"""Training speed with freed memory kept for reuse (``nerfkit.memory``) against the system's malloc.

Each image size gets a dataset of the ``--preset`` scene (made once, cached) and ``nerf train
--iters N`` runs in child processes, alternating ``NERFKIT_MALLOC=system`` (glibc as the system
sets it: large buffers mapped afresh and returned at every free) and the default, ``--repeats``
times each, alone on the machine. Per run: steps/s of the training clock (metrics.jsonl), the
child's kernel time and minor page faults per step and its peak RSS (``getrusage``). The last
loss of the two settings must be identical: the allocator does not change the numbers. Writes
results.md, results.json and malloc.png to ``--out``.

    python bench/bench_malloc.py                      # 128 and 400 px, ~6 min
    python bench/bench_malloc.py --sizes 96 --iters 30 --repeats 1
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench_geometry import read_metrics
from scene_cache import ROOT, make_dataset

BENCH = Path(__file__).resolve().parent
SETTINGS = ("system", "reuse")


def train_once(data: Path, run: Path, iters: int, setting: str, threads: int) -> dict:
    """One ``nerf train --iters`` in a child process; its training steps/s, kernel seconds, minor
    page faults and peak RSS, and its last loss."""
    from nerf.train.checkpoint import read_run_config

    env = dict(os.environ)
    env.pop("NERFKIT_MALLOC", None)
    if setting == "system":
        env["NERFKIT_MALLOC"] = "system"
    cmd = [sys.executable, "-m", "nerf", "train", "--data", data, "--out", run, "--overwrite", "--no-progress"]
    cmd += ["--iters", iters, "--log-every", 1, "--val-every", 0, "--ckpt-every", 10**6, "--threads", threads]
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [str(c) for c in cmd], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    _, status, usage = os.wait4(proc.pid, 0)  # this child's own resource usage
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd)
    rows = read_metrics(run)
    last = rows[-1]
    warm = rows[min(4, len(rows) - 1)]  # steps/s after the first steps (the first occupancy updates)
    steps = last["step"] - warm["step"]
    return {
        "setting": setting,
        "steps_per_s": steps / max(last["time"] - warm["time"], 1e-9),
        "sys_s_per_step": usage.ru_stime / last["step"],  # the whole process: start-up included
        "faults_per_step": usage.ru_minflt / last["step"],
        "peak_rss_mb": usage.ru_maxrss / 1024.0,
        "wall_s": wall,
        "loss": last["loss"],
        "res_density": read_run_config(run).res_density,
    }


def summary(runs: list[dict]) -> dict:
    """Per setting: the median of each measure over the repeats."""
    out = {}
    for s in SETTINGS:
        rs = [r for r in runs if r["setting"] == s]
        keys = ("steps_per_s", "sys_s_per_step", "faults_per_step", "peak_rss_mb")
        out[s] = {k: statistics.median(r[k] for r in rs) for k in keys}
        out[s]["loss"] = rs[-1]["loss"]
    return out


def table(records: list[dict]) -> str:
    lines = [
        "| images | grid | malloc | steps/s | kernel ms / step | page faults / step | peak RSS MB | speed-up "
        "| same last loss |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for rec in records:
        s = rec["summary"]
        ratio = s["reuse"]["steps_per_s"] / s["system"]["steps_per_s"]
        same = "yes" if s["reuse"]["loss"] == s["system"]["loss"] else "NO"
        for name in SETTINGS:
            m = s[name]
            lines.append(
                f"| {rec['size']} px | {rec['res_density']}^3 | {name} | {m['steps_per_s']:.2f} | "
                f"{1000 * m['sys_s_per_step']:.0f} | {m['faults_per_step']:.0f} | {m['peak_rss_mb']:.0f} | "
                f"{f'{ratio:.2f}x' if name == 'reuse' else ''} | {same if name == 'reuse' else ''} |"
            )
    return "\n".join(lines)


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(2.2 * len(records) + 2, 3.6))
    x = np.arange(len(records))
    for i, name in enumerate(SETTINGS):
        ax.bar(x + 0.4 * i, [r["summary"][name]["steps_per_s"] for r in records], 0.4, label=f"malloc: {name}")
    ax.set_xticks(x + 0.2, [f"{r['size']} px ({r['res_density']}^3)" for r in records])
    ax.set_ylabel("training steps / s")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="128,400", help="image sizes in px, comma-separated")
    ap.add_argument("--preset", default="primitives", help="datagen's built-in scene")
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--iters", type=int, default=40, help="training steps of every run")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each setting per size (alternating)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=BENCH / "results" / "malloc")
    ap.add_argument("--cache", type=Path, default=BENCH / ".cache" / "malloc")
    args = ap.parse_args(argv)
    try:
        sizes = [int(v) for v in args.sizes.split(",")]
    except ValueError:
        ap.error(f"--sizes: comma-separated integers, got {args.sizes!r}")
    if not all(s >= 16 for s in sizes):
        ap.error(f"--sizes: each must be >= 16, got {args.sizes!r}")
    if args.iters < 10 or args.repeats < 1:
        ap.error("--iters must be >= 10 and --repeats >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    records = []
    for size in sizes:
        data_args = argparse.Namespace(size=size, views=args.views, test_views=1, seed=0)
        data = make_dataset(["--preset", args.preset], args.cache / f"{args.preset}-{size}px-{args.views}v", data_args)
        runs = []
        for rep in range(args.repeats):
            for setting in SETTINGS:
                r = train_once(data, args.cache / f"run-{size}-{setting}", args.iters, setting, args.threads)
                runs.append(r)
                print(
                    f"[malloc] {size} px, {setting} ({rep + 1}/{args.repeats}): {r['steps_per_s']:.2f} steps/s, "
                    f"{1000 * r['sys_s_per_step']:.0f} ms kernel / step",
                    flush=True,
                )
        records.append({"size": size, "res_density": runs[0]["res_density"], "runs": runs, "summary": summary(runs)})
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = "python bench/bench_malloc.py " + shlex.join(sys.argv[1:] if argv is None else argv)
    md = (
        f"# Training speed and the allocator\n\n{when}, `{cmd}`, {time.perf_counter() - t0:.0f} s.\n\n"
        f"`{args.preset}` preset, {args.views} views, `nerf train --iters {args.iters}` per run (steps/s of the "
        "training clock after step 4; kernel time, page faults and peak RSS of the whole process, start-up "
        f"included), medians of {args.repeats} alternating runs per setting; system: "
        "`NERFKIT_MALLOC=system`; reuse: the default (`nerfkit.memory.reuse_freed_memory`).\n\n" + table(records) + "\n"
    )
    (args.out / "results.md").write_text(md)
    (args.out / "results.json").write_text(json.dumps({"when": when, "command": cmd, "records": records}, indent=1))
    plot(records, args.out / "malloc.png")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
