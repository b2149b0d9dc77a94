"""Stereo carving of the visual hull (``nerf.fields.stereo``) against the hull alone, before training.

For each case (a scene of ``bench_matrix.SCENES`` at a size and view count) the dataset is made
once (``bench/.cache/carve``), and the surface of the hull's signed distance and of the carved one
(marching cubes at level 0 on the grid the SDF field would start from) is compared with the
dataset's ground-truth mesh (``eval.geometry.compare_meshes``: F@0.5%, F@1% of the diagonal,
precision and recall at 1%). Writes ``OUT/results.json``, ``OUT/results.md`` (the table, with
its date and command) and ``OUT/carve.png`` (F@1% of both per case).

    python bench/bench_carve.py                  # the default cases, about 5 minutes
    python bench/bench_carve.py --cases cup:64:100,dent:128:30
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
sys.path.insert(0, str(BENCH))
sys.path.insert(0, str(ROOT))

from bench_matrix import SCENES  # noqa: E402
from scene_cache import make_dataset  # noqa: E402

#: scene:size:views; concave (cup, dent, thin, bunny's ears and neck), convex and textured cases
CASES = (
    "cup:64:100,cup:128:100,dent:64:60,dent:128:30,thin:96:100,bunny:96:60,"
    "teapot:64:100,primitives:128:100,sphere:64:30,textured:96:60,spot:128:60"
)


def surface_scores(sdf, aabb, gt) -> dict:
    """F-scores of the zero level of ``sdf (r, r, r)`` (``[z, y, x]``, negative inside) over
    ``aabb`` against the mesh ``gt``."""
    from eval.geometry import compare_meshes
    from eval.marching_cubes import marching_cubes_grid

    res = sdf.shape[0]
    lo, hi = np.asarray(aabb[0], float), np.asarray(aabb[1], float)
    axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
    mesh = marching_cubes_grid(-sdf.numpy().transpose(2, 1, 0), axes, 0.0, pad=False)  # [z, y, x] -> [x, y, z]
    diag = float(np.linalg.norm(gt.bounds[1] - gt.bounds[0]))
    out = compare_meshes(mesh, gt, n_points=60_000, taus=[0.005 * diag, 0.01 * diag])
    t05, t1 = out["thresholds"]
    return {"F@0.5%": t05["fscore"], "F@1%": t1["fscore"], "P@1%": t1["precision"], "R@1%": t1["recall"]}


def run_case(case: str, res: int, cache: Path) -> dict:
    import torch
    import trimesh

    from datagen.dataset import load_dataset
    from nerf.fields.hull import visual_hull_sdf
    from nerf.fields.stereo import stereo_hull_sdf

    scene, size, views = case.split(":")
    args = SimpleNamespace(size=int(size), views=int(views), test_views=1, seed=0)
    data = make_dataset(SCENES[scene], cache / f"{scene}-{size}px-{views}v", args)
    ds = load_dataset(data, ("train",))
    f = ds.splits["train"]
    rgba, c2w = torch.from_numpy(f.images).float(), torch.from_numpy(f.c2w).float()
    K = torch.from_numpy(np.stack([f.fx, f.fy, f.cx, f.cy], -1)).float()
    aabb = torch.as_tensor(ds.aabb, dtype=torch.float32)
    gt = trimesh.load(ds.mesh_path, force="mesh")
    t0 = time.perf_counter()
    hull = visual_hull_sdf(c2w, K, rgba[..., 3], aabb, res)
    t_hull = time.perf_counter() - t0
    t0 = time.perf_counter()
    carved, facts = stereo_hull_sdf(rgba, c2w, K, aabb, res)
    t_stereo = time.perf_counter() - t0
    rec = {"case": case, "res": res, "hull": surface_scores(hull, aabb, gt), "stereo": surface_scores(carved, aabb, gt)}
    rec.update(facts, hull_s=round(t_hull, 2), stereo_s=round(t_stereo, 2))
    print(
        f"[carve] {case}: F@1% hull {rec['hull']['F@1%']:.3f} stereo {rec['stereo']['F@1%']:.3f}, "
        f"{100 * facts['carved_vertices'] / max(1, facts['hull_vertices']):.1f}% of the hull carved",
        file=sys.stderr,
        flush=True,
    )
    return rec


def table(results: list[dict]) -> str:
    head = "| case | hull F@0.5% | F@1% (P / R) | stereo F@0.5% | F@1% (P / R) | carved | stereo / hull time |"
    rows = [head, "|" + "---|" * 7]
    for r in results:
        h, s = r["hull"], r["stereo"]
        cells = [
            r["case"],
            f"{h['F@0.5%']:.3f}",
            f"{h['F@1%']:.3f} ({h['P@1%']:.3f} / {h['R@1%']:.3f})",
            f"{s['F@0.5%']:.3f}",
            f"{s['F@1%']:.3f} ({s['P@1%']:.3f} / {s['R@1%']:.3f})",
            f"{100 * r['carved_vertices'] / max(1, r['hull_vertices']):.1f}%",
            f"{r['stereo_s'] / max(r['hull_s'], 1e-9):.1f}x",
        ]
        rows.append("| " + " | ".join(cells) + " |")
    d = [r["stereo"]["F@1%"] - r["hull"]["F@1%"] for r in results]
    rows.append("")
    rows.append(
        f"stereo - hull, F@1%: worst {min(d):+.3f}, median {float(np.median(d)):+.3f}, best {max(d):+.3f} "
        f"({sum(x > 0.002 for x in d)} better, {sum(x < -0.002 for x in d)} worse of {len(d)})"
    )
    return "\n".join(rows)


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(len(results))
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(results) + 2), 4), constrained_layout=True)
    ax.bar(x - 0.2, [r["hull"]["F@1%"] for r in results], 0.4, label="visual hull")
    ax.bar(x + 0.2, [r["stereo"]["F@1%"] for r in results], 0.4, label="stereo-carved hull")
    ax.set_xticks(x, [r["case"] for r in results], rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("F@1% before training")
    ax.set_ylim(0, 1.02)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=CASES, help="scene:size:views,... (scenes of bench_matrix.SCENES)")
    ap.add_argument("--res", type=int, default=128, help="grid resolution (the SDF field's at <= 128 px)")
    ap.add_argument("--out", default=str(BENCH / "results" / "carve"))
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    for c in cases:
        parts = c.split(":")
        if len(parts) != 3 or parts[0] not in SCENES or not (parts[1].isdigit() and parts[2].isdigit()):
            raise SystemExit(f"--cases: {c!r} is not scene:size:views with a scene of {', '.join(SCENES)}")
    results = [run_case(c, args.res, BENCH / ".cache" / "carve") for c in cases]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    cmd = "python bench/bench_carve.py" + (f" --cases {args.cases}" if args.cases != CASES else "")
    md = f"# Stereo carving before training ({datetime.date.today()})\n\n`{cmd}`, grid {args.res}^3\n\n"
    (out / "results.md").write_text(md + table(results) + "\n")
    plot(results, out / "carve.png")
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
