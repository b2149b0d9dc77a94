"""Scoring views: rendered views against a dataset split, or two image folders matched by name (library).

The metric functions (PSNR, SSIM, depth errors) are :mod:`eval.metrics`. The ``eval psnr``
command (its config, the two modes, printing, metrics.json) is :mod:`eval.commands.psnr`; what
it does:

Run mode (``--run RUN``) renders every view of ``--split`` from the run's newest checkpoint,
composites the ground-truth RGBA on the run's eval background (``rgb * a + bg * (1 - a)``) and
writes ``OUT/metrics.json`` and one PNG per view (GT | render | error | depth), default
``OUT = RUN/eval_<split>/``.

Folder mode (``--pred DIR --gt DIR``) matches images by file name; both are composited on
``--background`` (white unless given) where they have alpha. Writes ``metrics.json`` only when
``--out`` is given. With ``--gt`` a dataset folder, the GT is its ``--split``
(:func:`compare_to_dataset`): images matched by the frames' names, masked PSNR from the GT
alpha, and the depth maps beside the predicted images (:mod:`eval.depthmaps`) scored against the
GT depth as a run's depth is.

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

import math
from pathlib import Path

import numpy as np

from eval import metrics
from nerfkit.errors import UserError
from nerfkit.image import background_rgb, composite, enlarge_for_viewing, psnr_from_mse

ERROR_VMAX = 0.25
"""Per-pixel RGB error (L2 / sqrt 3) shown at the top of the error heat-map scale."""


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


def mean_metrics(views: list[dict]) -> dict:
    """Mean of each float metric over the views that define it (NaN where none does)."""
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
    """Write ``GT | render | error heat map | colorised depth`` (each (h, w, 3)) as one PNG,
    enlarged without interpolation to at least 256 px tall (``nerfkit.image.enlarge_for_viewing``)."""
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
    iio.imwrite(path, enlarge_for_viewing(np.round(img * 255).astype(np.uint8)))


# ----------------------------------------------------------------------------- folder mode

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def image_files(folder: Path) -> dict[str, Path]:
    """The ``.png``/``.jpg`` images of ``folder`` by file name, depth maps (``*_depth.png``,
    :mod:`eval.depthmaps`) left out (FileNotFoundError / ValueError)."""
    from eval.depthmaps import is_depth_file

    if not folder.is_dir():
        raise FileNotFoundError("not a folder")
    files = {
        p.name: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES and not is_depth_file(p.name)
    }
    if not files:
        raise ValueError("no .png/.jpg images")
    return files


def check_same_names(pred: dict[str, Path], gt: dict[str, Path]) -> None:
    """ValueError unless both image sets (:func:`image_files`) hold the same file names."""
    only_p, only_g = sorted(set(pred) - set(gt)), sorted(set(gt) - set(pred))
    if only_p or only_g:
        raise ValueError(f"file names differ (only in pred: {only_p[:5]}, only in gt: {only_g[:5]})")


def compare_images(pred: dict[str, Path], gt: dict[str, Path], background: str = "white") -> list[tuple[str, dict]]:
    """Metrics of each image of ``pred`` against the same-named one of ``gt`` (both
    :func:`image_files`, same names); both composited on ``background`` where they have alpha.
    An image of another size is a ``ValueError`` naming both files."""
    from datagen.dataset import read_image

    bg = background_rgb(background or "white")
    rows = []
    for name in sorted(gt):
        g = read_image(gt[name], str(gt[name]))
        p = read_image(pred[name], str(pred[name]))
        if p.shape[:2] != g.shape[:2]:
            raise ValueError(
                f"{pred[name]}: image size {p.shape[1]}x{p.shape[0]} differs from {gt[name]} {g.shape[1]}x{g.shape[0]}"
            )
        g_has_alpha = bool(np.any(g[..., 3] < 1))
        rows.append((name, view_metrics(composite(p, bg), g if g_has_alpha else g[..., :3], bg)))
    return rows


def frame_key(file_path: str) -> str:
    """A dataset frame's ``file_path`` as predicted images are named: the file name without its
    folder and image extension (``./test/r_000`` -> ``r_000``; pred ``r_000.png`` matches)."""
    p = Path(file_path)
    return p.stem if p.suffix.lower() in IMAGE_SUFFIXES else p.name


def compare_to_dataset(
    pred: dict[str, Path],
    frames,
    background: str = "white",
    depth: dict[str, Path] | None = None,
    depth_scale: float = 0.0,
    depth_type: str = "z",
    diagonal: float | None = None,
    masked: bool = True,
) -> list[tuple[str, dict]]:
    """Metrics of another method's images (and depth maps) against a dataset split, as a run's.

    Parameters
    ----------
    pred : :func:`frame_key` of each frame -> its predicted image (same keys as the frames)
    frames : datagen.dataset.Frames
        The GT: RGBA images (composited on ``background``; the alpha > 0.5 foreground is the mask
        of the masked PSNR and of the depth errors when ``masked``), z-depth, cameras.
    depth : :func:`frame_key` -> depth map (:mod:`eval.depthmaps`), or None: images only
    depth_scale, depth_type : the PNG scale, and ``"z"`` or ``"ray"`` (converted with the
        frame's intrinsics)
    diagonal : scene size for the relative depth errors

    The one depth map is scored as both of a run's depths (:func:`view_metrics`): as the
    expected depth (``depth_mae``: every foreground pixel with a GT hit, a missing value counting
    as 0) and as the median depth (``depth_median_mae`` where it has a value,
    ``depth_median_miss`` the fraction where it has none).
    """
    from datagen.dataset import read_image
    from eval.depthmaps import ray_to_z, read_depth_map

    bg = background_rgb(background or "white")
    rows = []
    for i, name in enumerate(frames.names):
        path = pred[frame_key(name)]
        p = read_image(path, str(path))
        if p.shape[:2] != (frames.height, frames.width):
            raise ValueError(
                f"{path}: image size {p.shape[1]}x{p.shape[0]} differs from {frames.json_path} view {name} "
                f"{frames.width}x{frames.height}"
            )
        gt = frames.images[i] if masked else frames.images[i][..., :3]
        pd = gd = None
        if depth is not None and frames.depth is not None:
            pd = read_depth_map(depth[frame_key(name)], (frames.height, frames.width), depth_scale)
            pd = ray_to_z(pd, *frames.intrinsics(i)) if depth_type == "ray" else pd
            gd = frames.depth[i]
        rows.append((path.name, view_metrics(composite(p, bg), gt, bg, pd, gd, diagonal, pd)))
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


def render_view(run, frames, i: int, background, chunk: int, supersample: int = 1) -> dict[str, np.ndarray]:
    """View ``i`` of ``frames`` rendered by the run: ``rgb (h, w, 3)`` float64 in [0, 1], and
    ``depth``, ``depth_median``, ``opacity`` (h, w); ``supersample`` as ``nerf.render.render_image``."""
    import torch

    from nerf.render import render_image

    c2w = torch.from_numpy(np.asarray(frames.c2w[i], np.float32))
    out = render_image(
        run.model,
        c2w,
        frames.intrinsics(i),
        frames.width,
        frames.height,
        run.config.render,
        background,
        chunk=chunk,
        supersample=supersample,
    )
    rgb = np.clip(out.rgb.cpu().numpy().astype(np.float64), 0, 1)
    return {"rgb": rgb, **{k: getattr(out, k).cpu().numpy() for k in ("depth", "depth_median", "opacity")}}


__all__ = [
    "ERROR_VMAX",
    "IMAGE_SUFFIXES",
    "check_same_names",
    "compare_images",
    "compare_to_dataset",
    "comparison_png",
    "frame_key",
    "image_files",
    "mean_metrics",
    "render_view",
    "scene_diagonal",
    "view_metrics",
]
