"""Image helpers shared by training, evaluation and the benchmarks.

Works on numpy arrays and torch tensors alike (only broadcasting arithmetic is used).
"""

from __future__ import annotations

import math

import numpy as np

BACKGROUND_RGB = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}
"""The fixed background colours. A training config may also say ``random`` (random colours in
training, white at evaluation); a dataset may say ``transparent`` (RGB 0 stored under alpha 0)."""

PSNR_CAP_DB = 100.0
"""PSNR of identical images (MSE 0) and the cap of every PSNR: ``10 log10(1 / 1e-10)``."""


def background_rgb(name: str) -> tuple[float, float, float]:
    """(3,) colour of a background name: white, black, random (white: its evaluation colour) or
    transparent (black: the RGB stored under alpha 0); ValueError for any other name."""
    colour = BACKGROUND_RGB.get({"random": "white", "transparent": "black"}.get(name, name))
    if colour is None:
        names = ", ".join([*BACKGROUND_RGB, "random", "transparent"])
        raise ValueError(f"background: {name!r} is not one of {names}")
    return colour


VIEWING_HEIGHT = 256
"""Pictures for people (``eval psnr``'s per-view comparisons) are enlarged to at least this many
pixels tall: a 64 px render is a thumbnail on any screen."""


def enlarge_for_viewing(img: np.ndarray, min_height: int = VIEWING_HEIGHT, max_factor: int = 8) -> np.ndarray:
    """``img (h, w, ...)`` repeated ``k`` times along both axes (nearest neighbour: every pixel
    becomes a ``k x k`` block, nothing is interpolated), ``k`` the smallest integer that makes it
    at least ``min_height`` tall, at most ``max_factor``; 1 (the array itself) from ``min_height``
    up."""
    h = img.shape[0]
    k = min(max_factor, -(-min_height // max(h, 1))) if h < min_height else 1
    return img if k <= 1 else np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def to_rgba(a: np.ndarray) -> np.ndarray:
    """(h, w, c) or (h, w) samples in [0, 1] as (h, w, 4) RGBA: grey is replicated to RGB, a
    missing alpha is 1 (c = 1 grey, 2 grey + alpha, 3 RGB, 4 RGBA; more channels are cut)."""
    if a.ndim == 2:
        a = a[..., None]
    one = np.ones_like(a[..., :1])
    c = a.shape[-1]
    if c == 1:
        return np.concatenate([a, a, a, one], -1)
    if c == 2:
        return np.concatenate([a[..., :1]] * 3 + [a[..., 1:]], -1)
    if c == 3:
        return np.concatenate([a, one], -1)
    return np.ascontiguousarray(a[..., :4])


def composite(rgba, background):
    """RGBA with straight alpha over a background: ``rgb * a + bg * (1 - a)``.

    Parameters
    ----------
    rgba : (..., 4) float array or tensor in [0, 1]; (..., 3) is returned as is
    background : (3,) or (..., 3), same kind as ``rgba`` (or a tuple for numpy)

    Returns
    -------
    (..., 3), same kind and dtype as ``rgba``
    """
    if isinstance(rgba, np.ndarray):  # a tuple or float64 background keeps rgba's dtype
        background = np.asarray(background, rgba.dtype if rgba.dtype.kind == "f" else np.float32)
    if rgba.shape[-1] == 3:
        return rgba
    a = rgba[..., 3:4]
    return rgba[..., :3] * a + background * (1.0 - a)


def psnr_from_mse(mse: float) -> float:
    """``10 log10(1 / mse)`` for images in [0, 1], capped at :data:`PSNR_CAP_DB` (also for
    ``mse == 0``); NaN stays NaN (a NaN render is not a perfect one)."""
    mse = float(mse)
    if math.isnan(mse):
        return float("nan")
    if mse <= 10 ** (-PSNR_CAP_DB / 10):
        return PSNR_CAP_DB
    return float(-10.0 * math.log10(mse))
