"""Scale-out figures of issue #11, in one rerunnable run: prints a table, writes
``bench/results/scaleout.md`` (and ``scaleout.json``).

1. ``nerf train``: 1 process against 2 gloo processes under torchrun, same data, same global batch
   and steps: steps/s, test PSNR (``eval psnr``); and, with every rank drawing its slice of the
   global batch from one stream (the test hook of ``tests/test_distributed.py``), the largest
   difference of the final parameters and of the logged losses.
2. ``datagen make-scene --workers 2`` against ``--workers 1``: views/s, and whether the bytes agree.
3. ``datagen make-scenes`` on a local Ray with 2 CPUs, six meshes, against six ``make-scene`` in a
   row: wall time; then the same manifest with one worker SIGKILLed mid-render (retried).

Usage: .venv/bin/python bench/bench_scaleout.py [--quick]     (about 10 min; --quick about 4)
Timings depend on the machine's load: rerun on a quiet machine before quoting them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_geometry import read_metrics

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
MESHES = Path("/work/shared/data/meshes") if Path("/work/shared/data/meshes").is_dir() else ROOT / "tests/data/meshes"
SIX = [  # (name, mesh relative to MESHES, up axis)
    ("spot", "spot/spot.obj", "y"),
    ("bob", "bob/bob_tri.obj", "y"),
    ("bunny", "bunny.ply", "y"),
    ("fandisk", "fandisk.obj", "z"),
    ("fuze", "fuze.ply", "z"),
    ("teapot", "teapot.stl", "z"),
]


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e["RAY_USAGE_STATS_ENABLED"] = "0"
    return e


def sh(*cmd, check=True, **kw) -> subprocess.CompletedProcess:
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env(), cwd=ROOT, **kw)
    if check and p.returncode != 0:
        raise SystemExit(f"failed ({p.returncode}): {' '.join(map(str, cmd))}\n{p.stderr[-3000:]}")
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tree_diff(a: Path, b: Path) -> str:
    """``same bytes``, or how many files differ and by at most how much (8-bit levels for PNGs)."""
    import numpy as np
    from PIL import Image

    names = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file())
    if names != sorted(str(p.relative_to(b)) for p in b.rglob("*") if p.is_file()):
        return "different files"
    bad = [n for n in names if (a / n).read_bytes() != (b / n).read_bytes()]
    if not bad:
        return "same bytes"
    worst = 0
    for n in bad:
        if n.endswith(".png"):
            x = np.asarray(Image.open(a / n), np.int32)
            y = np.asarray(Image.open(b / n), np.int32)
            worst = max(worst, int(np.abs(x - y).max()))
    return f"{len(bad)} of {len(names)} files differ (PNG: at most {worst}/255)"


def tree_hash(root: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + p.read_bytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- 1. training

TRAIN = {}  # --train-steps, --train-rays


def train_runs(tmp: Path, quick: bool) -> dict:
    """nerf train on 1 process against torchrun on 2: speed and test PSNR, then the matched draw."""
    data = tmp / "prim64"
    scene = "--preset primitives --size 64 --views 60 --val-views 2 --test-views 10 --quiet"
    sh(PY, "-m", "datagen", "make-scene", *scene.split(), "--out", data)
    steps, rays = (100, 2048) if quick else (300, 4096)
    steps, rays = TRAIN.get("steps") or steps, TRAIN.get("rays") or rays
    res = {"steps": steps, "rays": rays, "scene": "primitives 64 px, 60 train / 10 test views"}
    for n in (1, 2):
        res[n] = _timed_train(tmp / f"train{n}", data, n, steps, rays)
    res["matched"] = _matched_draw(tmp, data, quick)
    return res


def _timed_train(run: Path, data: Path, n: int, steps: int, rays: int) -> dict:
    """``nerf train`` on ``n`` processes (1: two threads; 2: torchrun, one thread each)."""
    common = ["--data", data, "--iters", steps, "--rays", rays, "--val-every", 0, "--ckpt-every", 10**6]
    common += ["--log-every", 25, "--device", "cpu", "--no-progress", "--overwrite"]
    t0 = time.perf_counter()
    if n == 1:
        sh(PY, "-m", "nerf", "train", "--out", run, *common, "--threads", 2)
    else:
        launch = ["-m", "torch.distributed.run", "--nproc_per_node", 2, "--master_addr", "127.0.0.1"]
        sh(PY, *launch, "--master_port", free_port(), "-m", "nerf", "train", "--out", run, *common, "--threads", 1)
    launch_s = time.perf_counter() - t0
    last = [r for r in read_metrics(run) if "loss" in r][-1]
    sh(PY, "-m", "eval", "psnr", "--run", run, "--split", "test", "--save-images", "false")
    psnr = json.loads((run / "eval_test" / "metrics.json").read_text())["mean"]["psnr"]
    return {"train_s": last["time"], "steps_s": last["step"] / last["time"], "test_psnr": psnr, "command_s": launch_s}


def _matched_draw(tmp: Path, data: Path, quick: bool) -> dict:
    """The matched draw: 2 ranks against 1, parameters and losses."""
    sys.path.insert(0, str(ROOT / "tests"))
    import torch
    import torch.multiprocessing as mp
    from test_distributed import _rank_main  # the test hook: one stream, global draw, sliced

    k, mrays = (10, 1024) if quick else (50, 2048)
    # a fixed background: random background colours are drawn per rank from the local batch
    kw = dict(data=str(data), iters=k, rays=mrays, val_every=0, ckpt_every=10**6, log_every=1)
    kw.update(random_background=False, threads=1, device="cpu", occ_warmup=4, occ_every=4)
    outs = {}
    for n in (1, 2):
        d = tmp / f"matched{n}"
        d.mkdir()
        mp.spawn(_rank_main, args=(n, free_port(), dict(kw, out=str(tmp / f"mrun{n}")), str(d)), nprocs=n)
        outs[n] = torch.load(d / "rank0.pt")
    diff = max(
        float((outs[1]["state"][key].float() - outs[2]["state"][key].float()).abs().max())
        for key in outs[1]["state"]
        if outs[1]["state"][key].is_floating_point()
    )
    l1 = [r["loss"] for r in read_metrics(tmp / "mrun1")]
    l2 = [r["loss"] for r in read_metrics(tmp / "mrun2")]
    rel = max(abs(a - b) / abs(a) for a, b in zip(l1, l2))
    return {
        "steps": k,
        "rays": mrays,
        "max_param_diff": diff,
        "max_rel_loss_diff": rel,
        "final_loss_1": l1[-1],
        "final_loss_2": l2[-1],
    }


# ----------------------------------------------------------------------------- 2. datagen workers


def datagen_workers(tmp: Path, quick: bool) -> dict:
    views = 50 if quick else 100
    res = {"views": views + 10 + 20, "scene": f"primitives 128 px, supersample 3, {views}/10/20 views"}
    for _rep in range(2):
        for w in (1, 2):
            out = tmp / f"dg{w}"
            shutil.rmtree(out, ignore_errors=True)
            p = sh(
                PY,
                "-m",
                "datagen",
                "make-scene",
                "--preset",
                "primitives",
                "--views",
                views,
                "--workers",
                w,
                "--out",
                out,
            )
            line = p.stderr.strip().splitlines()[-1]  # rendered N views in S s (R views/s); total T s
            rate = float(line.split("(")[1].split(" views/s")[0])
            res.setdefault(w, []).append(rate)
    res["same_bytes"] = tree_diff(tmp / "dg1", tmp / "dg2")
    return res


# ----------------------------------------------------------------------------- 3. make-scenes on Ray


def _manifest(path: Path, views: int) -> Path:
    lines = [
        {
            "name": n,
            "mesh": str(MESHES / m),
            "up": up,
            "views": views,
            "val_views": 10,
            "test_views": 10,
            "size": 128,
            "seed": 0,
        }
        for n, m, up in SIX
    ]
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def ray_scenes(tmp: Path, quick: bool) -> dict:
    views = 40 if quick else 100
    man = _manifest(tmp / "six.jsonl", views)
    res = {"scenes": len(SIX), "views_each": views + 20}
    t0 = time.perf_counter()
    for line in man.read_text().splitlines():
        c = json.loads(line)
        scene = ["--mesh", c["mesh"], "--up", c["up"], "--views", views, "--val-views", 10, "--test-views", 10]
        sh(PY, "-m", "datagen", "make-scene", *scene, "--size", 128, "--quiet", "--out", tmp / "seq" / c["name"])
    res["sequential_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sh(PY, "-m", "datagen", "make-scenes", "--manifest", man, "--out", tmp / "ray", "--workers", 2, "--quiet")
    res["ray_s"] = time.perf_counter() - t0
    res["same_bytes"] = "; ".join(f"{n}: {tree_diff(tmp / 'seq' / n, tmp / 'ray' / n)}" for n, _, _ in SIX)
    # the same manifest, the first scene's worker SIGKILLed mid-render
    out = tmp / "ray_kill"
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [PY, "-m", "datagen", "make-scenes", "--manifest", str(man), "--out", str(out), "--workers", "2", "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
        cwd=ROOT,
    )
    killed = None
    while killed is None and proc.poll() is None and time.perf_counter() - t0 < 300:
        for d in out.glob(".spot.tmp-*") if out.is_dir() else []:
            if any(d.glob("train/r_*.png")):
                killed = int(d.name.rsplit("-", 1)[1])
                os.kill(killed, signal.SIGKILL)
                break
        time.sleep(0.05)
    _, err = proc.communicate(timeout=600)
    res["kill"] = {
        "killed_pid": killed,
        "rc": proc.returncode,
        "wall_s": time.perf_counter() - t0,
        "complete": sorted(p.name for p in out.iterdir()) == sorted(n for n, _, _ in SIX),
        "same_bytes": tree_diff(out / "spot", tmp / "seq" / "spot"),
        "summary": [ln for ln in err.splitlines() if ln.startswith(("ok", "error"))][:8],
    }
    return res


# ----------------------------------------------------------------------------- report


def report(r: dict) -> str:
    t, dg, ry = r["train"], r["datagen"], r["ray"]
    m = t["matched"]
    dg1, dg2 = max(dg[1]), max(dg[2])
    lines = [
        "# Scale-out figures (issue #11)",
        "",
        f"Machine: {os.cpu_count()} cores, torch {r['torch']}, {r['date']}. Load: {r['load']}.",
        "Rerun: `.venv/bin/python bench/bench_scaleout.py` (this file and `scaleout.json`); "
        f"arguments of this run: `{' '.join(sys.argv[1:])}`.",
        "",
        "| what | 1 process | 2 processes | ratio (2 / 1) | notes |",
        "|---|---|---|---|---|",
        f"| nerf train, steps/s ({t['steps']} steps x {t['rays']} rays, {t['scene']}) | {t[1]['steps_s']:.2f} | "
        f"{t[2]['steps_s']:.2f} | {t[2]['steps_s'] / t[1]['steps_s']:.2f} | "
        "1 process 2 threads; torchrun 2 x 1 thread, gloo |",
        f"| nerf train, test PSNR after the same steps (dB) | {t[1]['test_psnr']:.2f} | {t[2]['test_psnr']:.2f} | "
        f"diff {t[2]['test_psnr'] - t[1]['test_psnr']:+.2f} dB | target: within 0.5 dB |",
        f"| nerf train, matched draw: {m['steps']} steps x {m['rays']} rays | loss {m['final_loss_1']:.6f} | "
        f"loss {m['final_loss_2']:.6f} | max rel. loss diff {m['max_rel_loss_diff']:.1e} | "
        f"max abs parameter diff {m['max_param_diff']:.1e} |",
        f"| datagen make-scene, views/s ({dg['scene']}) | {dg1:.1f} | {dg2:.1f} | {dg2 / dg1:.2f} | "
        f"--workers 1 vs 2, best of 2; files: {dg['same_bytes']} |",
        f"| datagen, {ry['scenes']} meshes x {ry['views_each']} views: wall s | {ry['sequential_s']:.1f} "
        f"(6 x make-scene) | {ry['ray_s']:.1f} (make-scenes, local Ray, 2 CPUs) | "
        f"{ry['sequential_s'] / ry['ray_s']:.2f}x faster | includes Ray's start; "
        f"files vs make-scene: {ry['same_bytes']} |",
        f"| make-scenes, spot's worker SIGKILLed mid-render | | {ry['kill']['wall_s']:.1f} s, "
        f"exit {ry['kill']['rc']} | | "
        f"all 6 complete: {ry['kill']['complete']}; retried spot vs make-scene: {ry['kill']['same_bytes']} |",
        "",
        "Summary of the killed run: " + "; ".join(ry["kill"]["summary"]),
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps and views (about 4 min)")
    ap.add_argument("--only", default="train,datagen,ray", help="comma-separated parts to run")
    ap.add_argument("--train-steps", type=int, default=0, help="training steps (0: 300, --quick 100)")
    ap.add_argument("--train-rays", type=int, default=0, help="global batch (0: 4096, --quick 2048)")
    args = ap.parse_args()
    TRAIN.update(steps=args.train_steps, rays=args.train_rays)
    import torch

    res = {
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load": "load average {:.2f} {:.2f} {:.2f} at the start".format(*os.getloadavg()),
    }
    with tempfile.TemporaryDirectory(prefix="bench_scaleout_") as d:
        tmp = Path(d)
        parts = args.only.split(",")
        for name, fn in (("train", train_runs), ("datagen", datagen_workers), ("ray", ray_scenes)):
            if name in parts:
                t0 = time.perf_counter()
                try:
                    res[name] = fn(tmp, args.quick)
                except (Exception, SystemExit) as e:  # keep the other parts' figures
                    res[name + "_error"] = str(e)[-2000:]
                print(f"[{name}] {time.perf_counter() - t0:.0f} s", file=sys.stderr)
                out = ROOT / "bench" / "results"
                out.mkdir(parents=True, exist_ok=True)
                (out / "scaleout.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
    if all(k in res for k in ("train", "datagen", "ray")):
        text = report(res)
        out = ROOT / "bench" / "results"
        (out / "scaleout.md").write_text(text)
        print(text)
    else:
        print(json.dumps(res, indent=2, default=str))


if __name__ == "__main__":
    main()
