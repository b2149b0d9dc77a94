"""Image and depth metrics: MSE, PSNR, SSIM, masked PSNR, masked depth error.

All functions take numpy arrays or torch tensors, compute in float64 and return Python floats.

PSNR of identical images
------------------------
``psnr`` is ``10 log10(1 / MSE)`` for images in [0, 1] (data range 1). Identical images have
MSE 0 and an infinite PSNR; we return the finite cap ``nerfkit.image.PSNR_CAP_DB`` = 100 dB instead
(the PSNR of an MSE of 1e-10), so means over views and ``metrics.json`` stay finite. Below that
cap the value equals ``skimage.metrics.peak_signal_noise_ratio(gt, pred, data_range=1)``.

Empty masks
-----------
``masked_psnr`` and ``depth_mae`` return ``nan`` when the mask selects no pixel (callers write
``null`` to JSON).
"""

from __future__ import annotations

import numpy as np

from nerfkit.image import psnr_from_mse

_RANGE_TOL = 1e-6  # values within this of [0, 1] are clipped rather than rejected


def _as_array(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _check_images(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    p = _as_array(pred, "pred")
    g = _as_array(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt shapes differ: pred {p.shape}, gt {g.shape}")
    if p.size == 0:
        raise ValueError(f"empty images: shape {p.shape}")
    for name, a in (("pred", p), ("gt", g)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} of shape {a.shape} has NaN or Inf values")
        lo, hi = float(a.min()), float(a.max())
        if lo < -_RANGE_TOL or hi > 1 + _RANGE_TOL:
            raise ValueError(f"{name} of shape {a.shape} has values in [{lo:.6g}, {hi:.6g}]; expected [0, 1]")
    return np.clip(p, 0.0, 1.0), np.clip(g, 0.0, 1.0)


def mse(pred, gt) -> float:
    """Mean squared error over all pixels and channels.

    Parameters
    ----------
    pred, gt : (h, w, c) or (h, w) float in [0, 1], same shape

    Raises
    ------
    ValueError
        Shapes differ, or values are NaN/Inf or outside [0, 1].
    """
    p, g = _check_images(pred, gt)
    return float(np.mean((p - g) ** 2))


def psnr(pred, gt) -> float:
    """Peak signal-to-noise ratio in dB for images in [0, 1] (data range 1).

    Parameters
    ----------
    pred, gt : (h, w, c) or (h, w) float in [0, 1], same shape

    Returns
    -------
    float
        ``10 log10(1 / MSE)``; identical images give :data:`PSNR_CAP_DB` (100 dB).
    """
    return psnr_from_mse(mse(pred, gt))


def ssim(pred, gt) -> float:
    """Structural similarity (``skimage.metrics.structural_similarity``, data range 1).

    Parameters
    ----------
    pred, gt : (h, w, c) or (h, w) float in [0, 1], same shape, h and w >= 7
        The last axis is the channel axis when the images are 3-D.
    """
    from skimage.metrics import structural_similarity

    p, g = _check_images(pred, gt)
    if p.ndim not in (2, 3) or min(p.shape[:2]) < 7:
        raise ValueError(f"ssim needs (h, w) or (h, w, c) images with h, w >= 7, got {p.shape}")
    channel_axis = -1 if p.ndim == 3 else None
    return float(structural_similarity(g, p, channel_axis=channel_axis, data_range=1.0))


def _check_mask(mask, shape: tuple[int, ...]) -> np.ndarray:
    m = mask.detach().cpu().numpy() if hasattr(mask, "detach") else np.asarray(mask)
    m = m.astype(bool)
    if m.shape != tuple(shape[:2]):
        raise ValueError(f"mask shape {m.shape} does not match image shape {tuple(shape)}")
    return m


def masked_mse(pred, gt, mask) -> float:
    """MSE over the pixels where ``mask`` is true (all channels); nan for an empty mask.

    Parameters
    ----------
    pred, gt : (h, w, c) or (h, w) float in [0, 1]
    mask : (h, w) bool
    """
    p, g = _check_images(pred, gt)
    m = _check_mask(mask, p.shape)
    if not m.any():
        return float("nan")
    return float(np.mean((p[m] - g[m]) ** 2))


def masked_psnr(pred, gt, mask) -> float:
    """PSNR (dB, capped like :func:`psnr`) over the pixels where ``mask`` is true; nan if empty.

    Parameters
    ----------
    pred, gt : (h, w, c) or (h, w) float in [0, 1]
    mask : (h, w) bool
        E.g. the ground-truth foreground ``alpha > 0.5``.
    """
    return psnr_from_mse(masked_mse(pred, gt, mask))


def depth_mae(pred_depth, gt_depth, mask=None) -> float:
    """Mean absolute depth error where ``mask`` is true and the ground truth has a hit.

    Parameters
    ----------
    pred_depth, gt_depth : (h, w) float
        z-depth in scene units; ``gt_depth == 0`` means no hit and is left out.
    mask : (h, w) bool or None
        Extra selection (e.g. foreground alpha > 0.5); None selects every pixel.

    Returns
    -------
    float
        Mean ``|pred - gt|`` in scene units, nan when no pixel is selected.
    """
    p = _as_array(pred_depth, "pred_depth")
    g = _as_array(gt_depth, "gt_depth")
    if p.shape != g.shape or p.ndim != 2:
        raise ValueError(f"depth shapes must be equal (h, w): pred {p.shape}, gt {g.shape}")
    sel = np.isfinite(g) & (g > 0)
    if mask is not None:
        sel &= _check_mask(mask, g.shape)
    if not sel.any():
        return float("nan")
    if not np.all(np.isfinite(p[sel])):
        raise ValueError(f"pred_depth of shape {p.shape} has NaN or Inf values inside the mask")
    return float(np.mean(np.abs(p[sel] - g[sel])))


__all__ = [
    "depth_mae",
    "masked_mse",
    "masked_psnr",
    "mse",
    "psnr",
    "ssim",
]
