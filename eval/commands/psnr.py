"""``eval psnr``: its config (:class:`PsnrConfig`) and command (:func:`eval_psnr`), run mode
(:func:`eval_run`) and folder mode.

The command checks its flags, calls the library (:mod:`eval.views`, :mod:`eval.depthmaps`),
turns its errors into the one-line error of the flag or the file, prints the table and writes
``metrics.json``.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerfkit.cli import file_errors, flag_errors
from nerfkit.config import config_field
from nerfkit.errors import UserError
from nerfkit.meta import jsonable, versions


@dataclass
class PsnrConfig:
    """``eval psnr``: image metrics of a run's renders (or of two image folders)."""

    run: str = config_field("", "run directory (newest checkpoint is used)")
    step: int = config_field(0, "score the run's checkpoint of this step (0: the newest; nerf train --ckpt-every)")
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

    from eval.views import comparison_png, mean_metrics, render_view, scene_diagonal, view_metrics
    from nerf.train.checkpoint import load_run_checked
    from nerfkit.image import PSNR_CAP_DB, composite

    run = load_run_checked(cfg.run, step=cfg.step)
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
    from eval.views import check_same_names, compare_images, image_files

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
    from eval.views import check_same_names, compare_to_dataset, frame_key, scene_diagonal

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
    from eval.views import mean_metrics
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
    """Run ``eval psnr`` in run mode or folder mode (see :mod:`eval.views`)."""
    folder = bool(cfg.pred or cfg.gt)
    if folder and cfg.run:
        raise UserError("give either --run RUN or --pred DIR --gt DIR, not both")
    if folder:
        if not (cfg.pred and cfg.gt):
            raise UserError("folder mode needs both --pred DIR and --gt DIR")
        if cfg.step:
            raise UserError("--step: only for --run RUN (a run's checkpoint)")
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
    if cfg.step < 0:
        raise UserError(f"--step: must be >= 0 (0: the newest checkpoint), got {cfg.step}")
    return eval_run(cfg)


__all__ = ["PsnrConfig", "eval_psnr", "eval_run"]
