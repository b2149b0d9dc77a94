"""``eval psnr``: score rendered views against a dataset split, or two image folders.

Run mode (``--run RUN``) renders every view of ``--split`` from the run's newest checkpoint,
composites the ground-truth RGBA on the run's eval background (``rgb * a + bg * (1 - a)``) and
writes ``OUT/metrics.json`` and one PNG per view (GT | render | error | depth), default
``OUT = RUN/eval_<split>/``.

Folder mode (``--pred DIR --gt DIR``) matches images by file name; both are composited on
``--background`` (white unless given) where they have alpha. Writes ``metrics.json`` only when
``--out`` is given.

Per view: MSE, PSNR (capped at 100 dB for identical images, see :mod:`eval.metrics`), SSIM,
PSNR inside the GT foreground (alpha > 0.5) and, where the dataset has depth, the mean absolute
depth error inside the foreground (scene units, and as a fraction of the GT mesh's bbox diagonal,
or of the aabb diagonal when there is no GT mesh), for both the expected depth (``depth_mae*``:
``sum w t / opacity``) and the median depth (``depth_median_mae*``: where the transmittance
crosses 0.5, scored where the rendered opacity reaches 0.5; ``depth_median_miss`` is the fraction
of the foreground where it does not, so has no median depth). The PNG's depth panel shows the
median depth. Means skip views where a
value is undefined.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval import metrics
from nerfkit.config import config_field
from nerfkit.errors import UserError
from nerfkit.image import PSNR_CAP_DB, background_rgb, composite, psnr_from_mse
from nerfkit.meta import jsonable, versions

ERROR_VMAX = 0.25
"""Per-pixel RGB error (L2 / sqrt 3) shown at the top of the error heat-map scale."""


@dataclass
class PsnrConfig:
    """``eval psnr``: image metrics of a run's renders (or of two image folders)."""

    run: str = config_field("", "run directory (newest checkpoint is used)")
    data: str = config_field("", "dataset directory; default: the run's dataset")
    split: str = config_field("test", "split to score", choices=["train", "val", "test"])
    out: str = config_field("", "output folder; default RUN/eval_<split>/")
    pred: str = config_field("", "folder of predicted images (folder mode)")
    gt: str = config_field("", "folder of ground-truth images (folder mode)")
    background: str = config_field(
        "",
        "folder mode: composite RGBA on white|black (default white)",
        choices=["", "white", "black"],
    )
    chunk: int = config_field(8192, "rays per render chunk")
    max_views: int = config_field(0, "score only the first N views (0: all)")
    save_images: bool = config_field(True, "write a comparison PNG per view")


def view_metrics(
    pred_rgb, gt_rgba, background, pred_depth=None, gt_depth=None, diagonal: float | None = None, pred_depth_median=None
) -> dict:
    """Metrics of one view.

    Parameters
    ----------
    pred_rgb : (h, w, 3) float in [0, 1]
    gt_rgba : (h, w, 4) float in [0, 1] (or (h, w, 3): no mask, masked PSNR is nan)
    background : (3,) float
    pred_depth, gt_depth : (h, w) float or None
        z-depth; gt 0 = no hit. ``pred_depth`` is the expected depth (``sum w t / opacity``).
    pred_depth_median : (h, w) float or None
        Where the rendered transmittance crosses 0.5, 0 where the opacity stays below 0.5: scored
        where it is positive (``depth_median_mae*``), with ``depth_median_miss`` the fraction of
        the foreground (with a GT hit) where it is 0.
    diagonal : float or None
        Scene size for the relative depth error.
    """
    gt_rgb = composite(gt_rgba, background)
    if pred_rgb.shape != gt_rgb.shape:
        raise ValueError(f"pred shape {pred_rgb.shape} and gt shape {gt_rgb.shape} differ")
    m = metrics.mse(pred_rgb, gt_rgb)
    out = {"mse": m, "psnr": psnr_from_mse(m), "ssim": metrics.ssim(pred_rgb, gt_rgb)}
    mask = gt_rgba[..., 3] > 0.5 if gt_rgba.shape[-1] == 4 else None
    out["psnr_masked"] = metrics.masked_psnr(pred_rgb, gt_rgb, mask) if mask is not None else float("nan")
    if pred_depth is not None and gt_depth is not None:
        mae = metrics.depth_mae(pred_depth, gt_depth, mask)
        out["depth_mae"] = mae
        out["depth_mae_rel"] = mae / diagonal if diagonal else float("nan")
        if pred_depth_median is not None:
            fg = (np.asarray(gt_depth) > 0) & (mask if mask is not None else True)
            hit = np.asarray(pred_depth_median) > 0
            mae = metrics.depth_mae(pred_depth_median, gt_depth, fg & hit)
            out["depth_median_mae"] = mae
            out["depth_median_mae_rel"] = mae / diagonal if diagonal else float("nan")
            out["depth_median_miss"] = float((fg & ~hit).sum() / fg.sum()) if fg.any() else float("nan")
    return out


def _mean(views: list[dict]) -> dict:
    keys = [k for k in views[0] if isinstance(views[0][k], float)]
    out = {}
    for k in keys:
        vals = [v[k] for v in views if isinstance(v.get(k), float) and not math.isnan(v[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    if "mse" in out:  # PSNR of the mean MSE, the other common convention
        out["psnr_of_mean_mse"] = psnr_from_mse(out["mse"])
    return out


def comparison_png(
    path: Path, gt_rgb, pred_rgb, depth=None, opacity=None, depth_range: tuple[float, float] | None = None
) -> None:
    """Write ``GT | render | error heat map | colorised depth`` (each (h, w, 3)) as one PNG."""
    import imageio.v3 as iio
    from matplotlib import colormaps

    err = np.sqrt(np.sum((pred_rgb - gt_rgb) ** 2, -1) / 3.0)
    err_img = colormaps["inferno"](np.clip(err / ERROR_VMAX, 0, 1))[..., :3]
    panels = [gt_rgb, pred_rgb, err_img]
    if depth is not None:
        d = np.asarray(depth, np.float64)
        lo, hi = depth_range if depth_range else (float(d.min()), float(d.max()))
        t = np.clip((d - lo) / max(hi - lo, 1e-12), 0, 1)
        dimg = colormaps["turbo"](t)[..., :3]
        if opacity is not None:  # fade the depth where nothing was hit
            a = np.clip(np.asarray(opacity, np.float64), 0, 1)[..., None]
            dimg = dimg * a + (1 - a)
        panels.append(dimg)
    img = np.concatenate([np.clip(p, 0, 1) for p in panels], 1)
    iio.imwrite(path, np.round(img * 255).astype(np.uint8))


def _print_table(rows: list[tuple[str, dict]], mean: dict) -> None:
    cols = [c for c in ("psnr", "ssim", "psnr_masked", "depth_mae_rel", "depth_median_mae_rel") if c in mean]
    width = max([len(n) for n, _ in rows] + [4])
    print(f"{'view':<{width}}  " + "  ".join(f"{c:>11}" for c in cols))
    for name, r in rows + [("mean", mean)]:
        vals = "  ".join(f"{r.get(c, float('nan')):>11.4f}" for c in cols)
        print(f"{name:<{width}}  {vals}")


# ----------------------------------------------------------------------------- folder mode

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _images(folder: Path, flag: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise UserError(f"{flag} {folder}: not a folder")
    files = {p.name: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}
    if not files:
        raise UserError(f"{flag} {folder}: no .png/.jpg images")
    return files


def compare_folders(pred_dir: Path, gt_dir: Path, background: str = "white") -> list[tuple[str, dict]]:
    """Metrics of each image of ``pred_dir`` against the same-named one in ``gt_dir``."""
    from datagen.dataset import read_image

    pred, gt = _images(pred_dir, "--pred"), _images(gt_dir, "--gt")
    only_p, only_g = sorted(set(pred) - set(gt)), sorted(set(gt) - set(pred))
    if only_p or only_g:
        raise UserError(
            f"--pred {pred_dir} and --gt {gt_dir}: file names differ "
            f"(only in pred: {only_p[:5]}, only in gt: {only_g[:5]})"
        )
    bg = background_rgb(background or "white")
    rows = []
    for name in sorted(gt):
        g = read_image(gt[name], str(gt[name]))
        p = read_image(pred[name], str(pred[name]))
        if p.shape[:2] != g.shape[:2]:
            raise UserError(
                f"{pred[name]}: image size {p.shape[1]}x{p.shape[0]} differs from {gt[name]} {g.shape[1]}x{g.shape[0]}"
            )
        g_has_alpha = bool(np.any(g[..., 3] < 1))
        rows.append((name, view_metrics(composite(p, bg), g if g_has_alpha else g[..., :3], bg)))
    return rows


# ----------------------------------------------------------------------------- run mode


def scene_diagonal(ds) -> float:
    """Diagonal of the GT mesh's bbox (world units) when the dataset has one, else of the aabb."""
    if ds.mesh_path is not None:
        try:
            from nerfkit.mesh import load_mesh

            m = load_mesh(ds.mesh_path)
            return float(np.linalg.norm(m.bounds[1] - m.bounds[0]))
        except UserError:
            pass
    a = np.asarray(ds.aabb, np.float64)
    return float(np.linalg.norm(a[1] - a[0]))


def eval_run(cfg: PsnrConfig) -> dict:
    """Render and score every view of ``cfg.split``; write metrics.json and the PNGs."""
    import torch

    from nerf.checkpoint import load_run_checked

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
    from tqdm import tqdm

    masked = _has_mask(frames, n)
    rows = []
    for i in tqdm(range(n), desc=f"render {cfg.split}", leave=False):
        out = _render_view(run, frames, i, bg_t, cfg.chunk)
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
    mean = _mean([r for _, r in rows])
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


def _render_view(run, frames, i: int, background, chunk: int) -> dict[str, np.ndarray]:
    """View ``i`` of ``frames`` rendered by the run: ``rgb (h, w, 3)`` float64 in [0, 1], and
    ``depth``, ``depth_median``, ``opacity`` (h, w)."""
    import torch

    from nerf.renderer import render_image

    c2w = torch.from_numpy(np.asarray(frames.c2w[i], np.float32))
    out = render_image(
        run.model, c2w, frames.intrinsics(i), frames.width, frames.height, run.config, background, chunk=chunk
    )
    rgb = np.clip(out["rgb"].cpu().numpy().astype(np.float64), 0, 1)
    return {"rgb": rgb, **{k: out[k].cpu().numpy() for k in ("depth", "depth_median", "opacity")}}


def eval_psnr(cfg: PsnrConfig) -> dict:
    """Run ``eval psnr`` in run mode or folder mode (see the module docstring)."""
    folder = bool(cfg.pred or cfg.gt)
    if folder and cfg.run:
        raise UserError("give either --run RUN or --pred DIR --gt DIR, not both")
    if folder:
        if not (cfg.pred and cfg.gt):
            raise UserError("folder mode needs both --pred DIR and --gt DIR")
        rows = compare_folders(Path(cfg.pred), Path(cfg.gt), cfg.background or "white")
        mean = _mean([r for _, r in rows])
        result = {
            "mean": mean,
            "views": [dict(r, name=n) for n, r in rows],
            "pred": cfg.pred,
            "gt": cfg.gt,
            "background": cfg.background or "white",
            "psnr_cap_db": PSNR_CAP_DB,
            "versions": versions("torch", "numpy", "scikit-image", "nerfkit"),
        }
        _print_table(rows, mean)
        if cfg.out:
            Path(cfg.out).mkdir(parents=True, exist_ok=True)
            (Path(cfg.out) / "metrics.json").write_text(json.dumps(jsonable(result), indent=2))
            print(f"wrote {Path(cfg.out) / 'metrics.json'}")
        return result
    if not cfg.run:
        raise UserError("give --run RUN, or --pred DIR --gt DIR")
    if cfg.background:
        raise UserError("--background: only for --pred/--gt; runs use their eval background")
    return eval_run(cfg)
