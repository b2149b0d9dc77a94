"""The command layer of ``python -m eval``: each command's config dataclass and its function.

``eval psnr`` (:class:`PsnrConfig`, :func:`eval_psnr`, :func:`eval_run`), ``eval mesh``
(:class:`MeshConfig`, :func:`eval_mesh`, :func:`mesh_from_run`), ``eval geometry``
(:class:`GeometryConfig`, :func:`eval_geometry`) and ``eval report`` (:class:`ReportConfig`,
:func:`eval_report`). Every field is a ``--flag`` (:mod:`nerfkit.config`). The commands check
their flags, call the library modules (:mod:`eval.psnr`, :mod:`eval.mesh`, :mod:`eval.geometry`,
:mod:`eval.report`, which take plain parameters and raise ``ValueError`` /
``FileNotFoundError``), turn those errors into the one-line error of the flag
(:func:`nerfkit.cli.flag_errors`) or of the file (:func:`nerfkit.cli.file_errors`), print tables
and write the result files.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from eval.geometry import DEFAULT_TAU_FRACTIONS
from nerfkit.cli import file_errors, flag_errors
from nerfkit.config import config_field
from nerfkit.errors import UserError
from nerfkit.meta import jsonable, versions

# ----------------------------------------------------------------------------- eval psnr


@dataclass
class PsnrConfig:
    """``eval psnr``: image metrics of a run's renders (or of two image folders)."""

    run: str = config_field("", "run directory (newest checkpoint is used)")
    data: str = config_field("", "dataset directory; default: the run's dataset")
    split: str = config_field(
        "test", "split to score (of the run's dataset, or of --gt DATASET)", choices=["train", "val", "test"]
    )
    out: str = config_field("", "output folder; default RUN/eval_<split>/")
    pred: str = config_field(
        "", "folder of predicted images (folder mode), with depth maps NAME_depth.npy or NAME_depth.png beside them"
    )
    gt: str = config_field(
        "",
        "folder of ground-truth images, or a dataset folder: its --split's images, alpha (masked PSNR), depth and "
        "cameras (folder mode)",
    )
    pred_depth_scale: float = config_field(
        0.0, "folder mode: depth = value * S for 16-bit PNG depth maps (0: not given; a 0 pixel has no depth)"
    )
    pred_depth_type: str = config_field(
        "z",
        "folder mode: the predicted depth maps hold z (along the camera's -z axis, as ours) or ray (the distance "
        "from the camera centre, converted with the GT cameras)",
        choices=["z", "ray"],
    )
    background: str = config_field(
        "",
        "folder mode: composite RGBA on white|black (default white)",
        choices=["", "white", "black"],
    )
    chunk: int = config_field(8192, "rays per render chunk")
    supersample: int = config_field(
        1,
        "K > 1: at edge pixels (silhouettes, depth steps) the colour is the mean of K x K rays over "
        "the pixel, a box filter as datagen's images; 1: one ray through each pixel centre (the "
        "usual NeRF evaluation). Depth is the centre ray's either way",
    )
    max_views: int = config_field(0, "score only the first N views (0: all)")
    save_images: bool = config_field(True, "write a comparison PNG per view")


def _print_table(rows: list[tuple[str, dict]], mean: dict) -> None:
    cols = [c for c in ("psnr", "ssim", "psnr_masked", "depth_mae_rel", "depth_median_mae_rel") if c in mean]
    width = max([len(n) for n, _ in rows] + [4])
    print(f"{'view':<{width}}  " + "  ".join(f"{c:>11}" for c in cols))
    for name, r in rows + [("mean", mean)]:
        vals = "  ".join(f"{r.get(c, float('nan')):>11.4f}" for c in cols)
        print(f"{name:<{width}}  {vals}")


def eval_run(cfg: PsnrConfig) -> dict:
    """Render and score every view of ``cfg.split``; write metrics.json and the PNGs."""
    import torch
    from tqdm import tqdm

    from eval.psnr import comparison_png, mean_metrics, render_view, scene_diagonal, view_metrics
    from nerf.train.checkpoint import load_run_checked
    from nerfkit.image import PSNR_CAP_DB, composite

    run = load_run_checked(cfg.run)
    data_dir = Path(cfg.data) if cfg.data else Path(run.data_dir)
    ds = run.dataset(splits=(cfg.split,), load_depth=True, data_dir=data_dir)
    if cfg.split not in ds.splits:
        raise UserError(f"{data_dir}: split {cfg.split!r} not found")
    frames = ds.splits[cfg.split]
    out_dir = Path(cfg.out) if cfg.out else Path(cfg.run) / f"eval_{cfg.split}"
    out_dir.mkdir(parents=True, exist_ok=True)
    bg_t = torch.as_tensor(run.eval_background, dtype=torch.float32).reshape(3)
    bg = bg_t.numpy()
    diag = scene_diagonal(ds)
    n = frames.n if cfg.max_views <= 0 else min(frames.n, cfg.max_views)
    masked = _has_mask(frames, n)
    rows = []
    for i in tqdm(range(n), desc=f"render {cfg.split}", leave=False):
        out = render_view(run, frames, i, bg_t, cfg.chunk, cfg.supersample)
        gdepth = frames.depth[i] if frames.depth is not None else None
        gt = frames.images[i] if masked else frames.images[i][..., :3]
        r = view_metrics(out["rgb"], gt, bg, out["depth"], gdepth, diag, out["depth_median"])
        for k in ("depth_mae", "depth_median_mae"):
            if k in r:
                r[k + "_source"] = r[k] * ds.scale_to_source
        name = Path(frames.names[i]).name
        r["name"] = frames.names[i]
        rows.append((name, r))
        if cfg.save_images:
            hits = gdepth[gdepth > 0] if gdepth is not None else np.zeros(0)
            rng = (float(hits.min()), float(hits.max())) if hits.size else (ds.near, ds.far)
            gt_rgb = composite(frames.images[i], bg)
            comparison_png(out_dir / f"{name}.png", gt_rgb, out["rgb"], out["depth_median"], out["opacity"], rng)
    mean = mean_metrics([r for _, r in rows])
    result = {
        "mean": mean,
        "views": [r for _, r in rows],
        "split": cfg.split,
        "data": str(data_dir),
        "run": str(cfg.run),
        "checkpoint": str(getattr(run, "ckpt_path", "")),
        "step": int(run.step),
        "wall_time": float(run.wall_time),
        "background": bg.tolist(),
        "supersample": cfg.supersample,
        "scene_diagonal": diag,
        "psnr_cap_db": PSNR_CAP_DB,
        "versions": versions("torch", "numpy", "scikit-image", "nerfkit"),
    }
    (out_dir / "metrics.json").write_text(json.dumps(jsonable(result), indent=2))
    _print_table(rows, mean)
    print(f"wrote {out_dir / 'metrics.json'}")
    return result


def _has_mask(frames, n: int) -> bool:
    """Whether the first ``n`` views have a foreground mask (some transparent pixel); a capture
    (every pixel opaque) has none, and its masked PSNR is left out with one line saying so."""
    if frames.images[:n, ..., 3].min() < 1.0:
        return True
    print(f"{frames.json_path}: no transparent pixels: masked PSNR off", file=sys.stderr)
    return False


def _eval_folders(cfg: PsnrConfig) -> dict:
    """Folder mode of ``eval psnr``: ``--pred`` against ``--gt``, matched by file name (or against
    the ``--split`` of the dataset ``--gt``)."""
    from eval.depthmaps import depth_files
    from eval.psnr import check_same_names, compare_images, image_files

    with flag_errors(f"--pred {cfg.pred}"):
        pred = image_files(Path(cfg.pred))
        pred_depth = depth_files(pred)
    if _is_dataset(Path(cfg.gt)):
        return _eval_against_dataset(cfg, pred, pred_depth)
    if pred_depth:
        print(f"--gt {cfg.gt}: an image folder, no GT depth or cameras: depth maps not scored", file=sys.stderr)
    with flag_errors(f"--gt {cfg.gt}"):
        gt = image_files(Path(cfg.gt))
    with flag_errors(f"--pred {cfg.pred} and --gt {cfg.gt}"):
        check_same_names(pred, gt)
    with file_errors():
        rows = compare_images(pred, gt, cfg.background or "white")
    return _folder_result(cfg, rows, {})


def _is_dataset(folder: Path) -> bool:
    return (folder / "transforms_train.json").is_file() or (folder / "transforms.json").is_file()


def _eval_against_dataset(cfg: PsnrConfig, pred: dict[str, Path], pred_depth: dict[str, Path]) -> dict:
    """``--pred DIR --gt DATASET``: the images and depth maps of ``DIR`` against ``--split``."""
    from datagen.dataset import load_dataset
    from eval.psnr import check_same_names, compare_to_dataset, frame_key, scene_diagonal

    ds = load_dataset(cfg.gt, splits=(cfg.split,), load_depth=True)
    if cfg.split not in ds.splits:
        raise UserError(f"--gt {cfg.gt}: split {cfg.split!r} not found")
    frames = ds.splits[cfg.split]
    by_key = {Path(name).stem: path for name, path in pred.items()}
    with flag_errors(f"--pred {cfg.pred} and --gt {cfg.gt} (split {cfg.split})"):
        check_same_names(by_key, {frame_key(n): Path(n) for n in frames.names})
    depth = _pred_depth(cfg, pred, pred_depth, frames)
    diag = scene_diagonal(ds)
    with file_errors():
        rows = compare_to_dataset(
            by_key,
            frames,
            cfg.background or "white",
            depth,
            cfg.pred_depth_scale,
            cfg.pred_depth_type,
            diag,
            _has_mask(frames, frames.n),
        )
    for _, r in rows:
        for k in ("depth_mae", "depth_median_mae"):
            if k in r:
                r[k + "_source"] = r[k] * ds.scale_to_source
    scored = {"type": cfg.pred_depth_type, "scale": cfg.pred_depth_scale} if depth else None
    return _folder_result(cfg, rows, {"split": cfg.split, "scene_diagonal": diag, "pred_depth": scored})


def _pred_depth(cfg: PsnrConfig, pred: dict[str, Path], pred_depth: dict[str, Path], frames) -> dict | None:
    """The depth maps to score, by frame key, or None (one line says why), checked as a set:
    every view has one or none does; PNG maps need ``--pred-depth-scale``."""
    if not pred_depth:
        if cfg.pred_depth_scale > 0:
            raise UserError(f"--pred-depth-scale: given, but {cfg.pred} has no NAME_depth.png beside its images")
        print(f"{cfg.pred}: no NAME_depth.npy or NAME_depth.png beside the images: depth not scored", file=sys.stderr)
        return None
    missing = sorted(set(pred) - set(pred_depth))
    if missing:
        raise UserError(f"--pred {cfg.pred}: no depth map beside {missing[:5]} (other views have one: all or none)")
    if any(p.suffix.lower() == ".png" for p in pred_depth.values()) and not cfg.pred_depth_scale > 0:
        raise UserError("--pred-depth-scale: required for 16-bit PNG depth maps (depth = value * S, in scene units)")
    if frames.depth is None:
        print(f"{frames.json_path}: no GT depth maps: depth not scored", file=sys.stderr)
        return None
    return {Path(name).stem: path for name, path in pred_depth.items()}


def _folder_result(cfg: PsnrConfig, rows: list[tuple[str, dict]], extra: dict) -> dict:
    """Folder mode's result: the table, and ``OUT/metrics.json`` when ``--out`` is given."""
    from eval.psnr import mean_metrics
    from nerfkit.atomic import write_text_atomic
    from nerfkit.image import PSNR_CAP_DB

    mean = mean_metrics([r for _, r in rows])
    result = {
        "mean": mean,
        "views": [dict(r, name=n) for n, r in rows],
        "pred": cfg.pred,
        "gt": cfg.gt,
        **extra,
        "background": cfg.background or "white",
        "psnr_cap_db": PSNR_CAP_DB,
        "versions": versions("torch", "numpy", "scikit-image", "nerfkit"),
    }
    _print_table(rows, mean)
    if cfg.out:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        write_text_atomic(Path(cfg.out) / "metrics.json", json.dumps(jsonable(result), indent=2))
        print(f"wrote {Path(cfg.out) / 'metrics.json'}")
    return result


def eval_psnr(cfg: PsnrConfig) -> dict:
    """Run ``eval psnr`` in run mode or folder mode (see :mod:`eval.psnr`)."""
    folder = bool(cfg.pred or cfg.gt)
    if folder and cfg.run:
        raise UserError("give either --run RUN or --pred DIR --gt DIR, not both")
    if folder:
        if not (cfg.pred and cfg.gt):
            raise UserError("folder mode needs both --pred DIR and --gt DIR")
        if not cfg.pred_depth_scale >= 0:
            raise UserError(f"--pred-depth-scale: must be >= 0 (0: not given), got {cfg.pred_depth_scale}")
        return _eval_folders(cfg)
    if not cfg.run:
        raise UserError("give --run RUN, or --pred DIR --gt DIR")
    if cfg.pred_depth_scale or cfg.pred_depth_type != "z":
        raise UserError("--pred-depth-scale, --pred-depth-type: only for --pred/--gt (another method's depth maps)")
    if cfg.background:
        raise UserError("--background: only for --pred/--gt; runs use their eval background")
    if cfg.supersample < 1:
        raise UserError(f"--supersample: must be >= 1, got {cfg.supersample}")
    return eval_run(cfg)


# ----------------------------------------------------------------------------- eval mesh


@dataclass
class MeshConfig:
    """``eval mesh``: extract a colored mesh from a trained run."""

    run: str = config_field("", "run directory (newest checkpoint is used)")
    out: str = config_field("", "output mesh (.ply/.obj/.glb); empty: RUN/mesh.ply")
    method: str = config_field(
        "tsdf",
        "tsdf: fuse the rendered median depth of the training views (Open3D; wins in "
        "bench/results/geometry); mc: marching cubes on the density",
        choices=["tsdf", "mc"],
    )
    res: int = config_field(256, "grid points per axis over the model's aabb (tsdf: voxel = box / res)")
    level: float | None = config_field(
        None,
        "density iso-level; default: calibrated on the training views (the density where rays "
        "become opaque), else ln2/voxel",
    )
    network: str = config_field("fine", "which field to extract", choices=["fine", "coarse"])
    chunk: int = config_field(2**18, "points per density query")
    pad: bool = config_field(True, "zero-density border so surfaces close")
    use_occupancy: bool = config_field(True, "query only occupied cells (dilated) when the run has a grid")
    smooth: float = config_field(
        0.5,
        "mc: Gaussian smoothing (sigma) of the density before extraction, in voxels of the field's "
        "density grid (of the extraction grid for MLP fields); 0 = none",
    )
    level_transmittance: float = config_field(
        0.95, "mc: calibrate the level where the training rays' transmittance first falls below this"
    )
    fill: bool = config_field(
        True, "mc: outer surface only (flood-fill the empty space from outside; no shells inside solids)"
    )
    keep_largest: bool = config_field(False, "keep only the largest component")
    min_component_faces: int = config_field(0, "drop components with fewer faces")
    min_component_fraction: float = config_field(
        0.01, "drop components with fewer than this fraction of faces (floaters)"
    )
    faces: int = config_field(-1, "quadric decimation (Open3D) to this many faces; -1: 2 * res^2, 0: none")
    min_opacity: float = config_field(0.5, "tsdf: fuse only pixels whose rendered opacity is at least this")
    colors: bool = config_field(True, "vertex colors from the radiance field")
    units: str = config_field(
        "world",
        "vertex units: world, or source (dataset.world_to_source)",
        choices=["world", "source"],
    )
    progress: bool = config_field(True, "show a progress bar")


#: the MeshConfig fields that only the command uses (the rest are eval.mesh.run_mesh's parameters)
MESH_COMMAND_FIELDS = ("run", "out", "units")


def mesh_from_run(run, cfg: MeshConfig):
    """:func:`eval.mesh.run_mesh` of a loaded run with the settings of ``cfg`` (world units);
    prints the calibrated iso-level."""
    from eval.mesh import run_mesh

    params = {k: v for k, v in asdict(cfg).items() if k not in MESH_COMMAND_FIELDS}
    return run_mesh(run, **params, log=print)


def eval_mesh(cfg: MeshConfig) -> Path:
    """Run ``eval mesh``: load the run, extract, clean, color, optionally convert units, export."""
    if not cfg.run:
        raise UserError("--run: required (a run directory)")
    if cfg.res < 2:
        raise UserError(f"--res: must be >= 2, got {cfg.res}")
    if cfg.faces < -1:
        raise UserError(f"--faces: must be -1 (auto), 0 (no decimation) or positive, got {cfg.faces}")
    if not 0.0 < cfg.min_opacity <= 1.0:
        raise UserError(f"--min-opacity: must be in (0, 1], got {cfg.min_opacity}")
    if not 0.0 < cfg.level_transmittance < 1.0:
        raise UserError(f"--level-transmittance: must be in (0, 1), got {cfg.level_transmittance}")
    if cfg.smooth < 0:
        raise UserError(f"--smooth: must be >= 0, got {cfg.smooth}")
    from nerf.train.checkpoint import load_run_checked
    from nerfkit.mesh import export_mesh

    run = load_run_checked(cfg.run)
    out = Path(cfg.out) if cfg.out else Path(cfg.run) / "mesh.ply"
    with flag_errors(f"--run {cfg.run}"):
        m = mesh_from_run(run, cfg)
    if cfg.units == "source":
        ds = run.dataset()
        m.apply_transform(np.asarray(ds.world_to_source, dtype=np.float64))
    export_mesh(m, out)
    print(f"wrote {out}: {len(m.vertices)} vertices, {len(m.faces)} faces")
    return out


# ----------------------------------------------------------------------------- eval geometry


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
    from eval.geometry import render_comparison, render_points_comparison, sample_surface, vertex_distances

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
                    export_mesh(mesh_from_run(run, MeshConfig(run=str(run_dir), res=cfg.res)), mesh_path)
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


# ----------------------------------------------------------------------------- eval report


@dataclass
class ReportConfig:
    """``eval report``: write one self-contained HTML page of a run (opens from disk, no network)."""

    run: str = config_field("", "run directory")
    out: str = config_field("", "output HTML file; default RUN/report.html")
    spiral: str = config_field("", "folder of a spiral render (video.gif); default RUN/spiral, else RUN/*spiral*/")
    max_faces: int = config_field(50_000, "mesh faces shown in the 3D view at most (decimated above)")
    max_cameras: int = config_field(500, "training cameras drawn as frustums at most (evenly subsampled)")
    progress: bool = config_field(True, "show a progress bar")


def check_run_dir(run_dir: str | Path) -> tuple[Path, dict]:
    """The run's folder and its ``config.json``; UserError if it is not a run directory.

    The report reads files only (no checkpoint is needed), so a run that has just started, with
    a config and nothing else, is a run.
    """
    from nerf.train.checkpoint import read_run_json

    if not str(run_dir):
        raise UserError("--run: required (a run directory)")
    with flag_errors("--run"):
        return Path(run_dir), read_run_json(run_dir)


def eval_report(cfg: ReportConfig) -> Path:
    """Run ``eval report``: write the page to ``cfg.out`` (default ``RUN/report.html``) atomically."""
    from eval.report import build_html
    from nerfkit.atomic import write_text_atomic

    if cfg.max_faces < 1:
        raise UserError(f"--max-faces: must be >= 1, got {cfg.max_faces}")
    if cfg.max_cameras < 0:
        raise UserError(f"--max-cameras: must be >= 0, got {cfg.max_cameras}")
    t0 = time.perf_counter()
    run, run_cfg = check_run_dir(cfg.run)
    out = Path(cfg.out) if cfg.out else run / "report.html"
    if out.is_dir():
        raise UserError(f"--out {out}: is a directory")
    if not out.parent.is_dir():
        raise UserError(f"--out {out}: folder {out.parent} does not exist")
    with file_errors():
        page = build_html(run, run_cfg, cfg.spiral, cfg.max_faces, cfg.max_cameras, cfg.progress)
    write_text_atomic(out, page)
    mb = out.stat().st_size / 2**20
    print(f"wrote {out} ({mb:.2f} MB in {time.perf_counter() - t0:.1f} s)")
    return out
