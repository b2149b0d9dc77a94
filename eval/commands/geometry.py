"""``eval geometry``: its config (:class:`GeometryConfig`) and command (:func:`eval_geometry`):
a predicted mesh, a run's mesh or a point cloud against the ground-truth mesh (:mod:`eval.geometry`)."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval.commands.mesh import mesh_from_run
from eval.geometry import DEFAULT_TAU_FRACTIONS
from eval.mesh_options import MeshOptions
from nerfkit.cli import file_errors, flag_errors
from nerfkit.config import config_field
from nerfkit.errors import UserError
from nerfkit.meta import jsonable


@dataclass
class GeometryConfig:
    """``eval geometry``: compare a predicted mesh (or point cloud) with the ground truth."""

    mesh: str = config_field("", "predicted mesh file (or use --run or --points)")
    gt: str = config_field("", "ground-truth mesh; default: the dataset's mesh_path")
    run: str = config_field("", "run directory: uses RUN/mesh.ply, extracting it if absent")
    data: str = config_field("", "dataset directory; default: the run's dataset")
    out: str = config_field("", "output folder; default: the run dir or the mesh's folder")
    points: str = config_field(
        "",
        "predicted point cloud instead of a mesh, in the GT's frame: .ply (3D Gaussian splatting's point_cloud.ply "
        "too; normals from nx, ny, nz), .npy (n, 3), .xyz/.txt (x y z columns)",
    )
    n_points: int = config_field(
        200_000, "surface samples per mesh; a point cloud's points used at most (a seeded subsample)"
    )
    seed: int = config_field(0, "sampling seed")
    tau_fraction: float = config_field(0.01, "headline F-score tau as a fraction of the GT bbox diagonal")
    tau_fractions: tuple[float, ...] = config_field(
        DEFAULT_TAU_FRACTIONS, "F-score table taus (fractions of the diagonal)"
    )
    visible_only: bool = config_field(False, "count only GT surface seen in the training depth maps")
    depth_stride: int = config_field(4, "pixel stride when back-projecting depth for --visible-only")
    res: int = config_field(256, "grid resolution if the run's mesh must be extracted")


def eval_geometry(cfg: GeometryConfig) -> dict:
    """Run ``eval geometry``: resolve the prediction (a mesh or a point cloud) and the GT mesh,
    compare, write ``geometry.json`` and ``geometry.png``."""
    from eval.geometry import compare_meshes, compare_points, depth_points
    from eval.points import load_points
    from nerfkit.atomic import write_text_atomic
    from nerfkit.mesh import load_mesh

    if sum(map(bool, (cfg.mesh, cfg.run, cfg.points))) != 1:
        raise UserError("give exactly one of --mesh MESH, --run RUN or --points CLOUD")
    if cfg.n_points < 1:
        raise UserError(f"--n-points: must be >= 1, got {cfg.n_points}")
    pred_path, gt_path, out_dir, ds = _resolve_inputs(cfg)
    gt = load_mesh(gt_path)
    if cfg.points:
        with file_errors():
            cloud = load_points(pred_path)
        if cloud[1] is None:
            print(f"{pred_path}: no normals: normal consistency omitted (null)", file=sys.stderr)
    else:
        pred = load_mesh(pred_path)
    diag = float(np.linalg.norm(gt.bounds[1] - gt.bounds[0]))
    kw = dict(n_points=cfg.n_points, taus=[f * diag for f in cfg.tau_fractions], seed=cfg.seed)
    with flag_errors("--visible-only"):
        kw["gt_visible_points"] = depth_points(ds.splits["train"], cfg.depth_stride) if cfg.visible_only else None
        if cfg.points:
            res = compare_points(*cloud, gt, tau=cfg.tau_fraction * diag, return_samples=True, **kw)
        else:
            res = compare_meshes(pred, gt, tau=cfg.tau_fraction * diag, **kw)
    samples = res.pop("samples", None)
    res.update({"pred_points" if cfg.points else "pred_mesh": str(pred_path), "gt_mesh": str(gt_path)})
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / "geometry.json", json.dumps(jsonable(res), indent=2))
    _geometry_picture(out_dir / "geometry.png", pred if not cfg.points else samples, gt, cfg, 2 * res["tau"])
    nc = res["normal_consistency"]
    print(
        f"accuracy {res['accuracy']:.5f}  completeness {res['completeness']:.5f}  "
        f"chamfer-L1 {res['chamfer_l1']:.5f}  F@{res['tau']:.4g} {res['fscore']:.4f}  "
        f"normal consistency {'n/a' if nc is None else f'{nc:.4f}'}"
    )
    print(f"wrote {out_dir / 'geometry.json'} and {out_dir / 'geometry.png'}")
    return res


def _geometry_picture(path: Path, pred, gt, cfg: GeometryConfig, vmax: float) -> None:
    """``geometry.png``: the predicted mesh (or the cloud's ``(points, distances)``) coloured by
    its distance to the GT, beside the GT."""
    from eval.geometry import sample_surface
    from eval.geometry_pictures import render_comparison, render_points_comparison, vertex_distances

    gt_pts, _ = sample_surface(gt, cfg.n_points, cfg.seed)
    if isinstance(pred, tuple):
        render_points_comparison(pred[0], pred[1], gt_pts, path, vmax=vmax)
    else:
        render_comparison(pred, gt, vertex_distances(pred, gt_pts), path, vmax=vmax)


def _resolve_inputs(cfg: GeometryConfig):
    """The predicted mesh (extracted from the run where it has none) or point cloud, the GT mesh, the output
    folder and the dataset (None where neither --data nor --run names one or none is needed)."""
    data_dir = Path(cfg.data) if cfg.data else None
    if cfg.run:
        run_dir = Path(cfg.run)
        mesh_path = run_dir / "mesh.ply"
        if data_dir is None or not mesh_path.is_file():
            from nerf.train.checkpoint import load_run_checked

            run = load_run_checked(run_dir)
            data_dir = data_dir or Path(run.data_dir)
            if not mesh_path.is_file():
                from nerfkit.mesh import export_mesh

                with flag_errors(f"--run {run_dir}"):
                    export_mesh(mesh_from_run(run, MeshOptions(res=cfg.res)), mesh_path)
        out_dir = Path(cfg.out) if cfg.out else run_dir
    else:
        mesh_path = Path(cfg.mesh or cfg.points)
        out_dir = Path(cfg.out) if cfg.out else mesh_path.parent
    ds = None
    if data_dir is not None and (not cfg.gt or cfg.visible_only):
        from datagen.dataset import load_dataset

        ds = load_dataset(data_dir, splits=("train",), load_depth=cfg.visible_only)
    if cfg.gt:
        gt_path = Path(cfg.gt)
    elif ds is not None and ds.mesh_path is not None:
        gt_path = Path(ds.mesh_path)
    else:
        raise UserError("--gt: required (no dataset with a mesh_path to take it from)")
    if cfg.visible_only and ds is None:
        raise UserError("--visible-only: needs the dataset (--data DIR or --run RUN)")
    return mesh_path, gt_path, out_dir, ds


__all__ = ["GeometryConfig", "eval_geometry"]
