"""Another method's depth maps, as ``eval psnr --pred DIR --gt DATASET`` reads them.

Beside each predicted image ``NAME.png`` (or ``.jpg``) lies at most one of:

* ``NAME_depth.npy``: float (h, w) depth in scene units; 0, NaN or Inf = no depth there;
* ``NAME_depth.png``: a 16-bit greyscale PNG, depth = value * ``scale`` (scene units per
  step); 0 = no depth there.

Depth is either z-depth (along the camera's -z axis, as ours and the datasets': ``"z"``) or the
distance along the ray from the camera centre (``"ray"``); :func:`ray_to_z` converts the latter
with the GT camera's intrinsics (pixel centres at integer + 0.5, OpenGL camera axes).
Errors are ``ValueError`` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DEPTH_SUFFIXES = ("_depth.npy", "_depth.png")


def is_depth_file(name: str) -> bool:
    """Whether a file name is a depth map by its suffix (``NAME_depth.npy`` / ``NAME_depth.png``)."""
    return name.lower().endswith(DEPTH_SUFFIXES)


def depth_files(images: dict[str, Path]) -> dict[str, Path]:
    """The depth map beside each image that has one, by image file name.

    Parameters
    ----------
    images : image file name -> path (``eval.views.image_files``)

    Raises ``ValueError`` when an image has both a ``.npy`` and a ``.png`` depth map.
    """
    out = {}
    for name, path in images.items():
        found = [path.with_name(path.stem + s) for s in DEPTH_SUFFIXES if path.with_name(path.stem + s).is_file()]
        if len(found) > 1:
            raise ValueError(f"{found[0]} and {found[1]}: two depth maps of {name}; keep one")
        if found:
            out[name] = found[0]
    return out


def _png_header(path: Path) -> tuple[int, int]:
    """(bit depth, colour type) of a PNG file's IHDR; ValueError if it is not a PNG."""
    with open(path, "rb") as fh:
        head = fh.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: not a PNG file")
    return head[24], head[25]


def read_depth_map(path: Path, shape: tuple[int, int], scale: float = 0.0) -> np.ndarray:
    """One predicted depth map as float64 (h, w), 0 where it has no depth.

    Parameters
    ----------
    path : ``NAME_depth.npy`` or ``NAME_depth.png``
    shape : (h, w) the map must have (the GT image's)
    scale : float
        Scene units per PNG step (required for ``.png``, > 0).

    Raises ``ValueError`` naming the file: unreadable, not (h, w), negative values, a PNG that
    is not 16-bit greyscale, a PNG without a scale.
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise ValueError(f"{path}: cannot read .npy ({e})") from None
        if not np.issubdtype(d.dtype, np.number):
            raise ValueError(f"{path}: dtype {d.dtype}, expected numbers")
        d = d.astype(np.float64)
        d[~np.isfinite(d)] = 0.0
    else:
        bits, colour = _png_header(path)
        if bits != 16 or colour != 0:
            raise ValueError(f"{path}: a {bits}-bit PNG of colour type {colour}; expected 16-bit greyscale depth")
        if not scale > 0:
            raise ValueError(f"{path}: a 16-bit PNG depth map needs a scale S > 0 (depth = value * S)")
        from PIL import Image

        try:
            with Image.open(path) as im:
                d = np.asarray(im).astype(np.float64) * float(scale)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: cannot read PNG ({e})") from None
    if d.shape != tuple(shape):
        raise ValueError(f"{path}: depth shape {d.shape}, expected {tuple(shape)} (the image's)")
    if (d < 0).any():
        raise ValueError(f"{path}: {int((d < 0).sum())} negative depth values (expected >= 0, 0 = no depth)")
    return d


def ray_to_z(depth_ray: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Distance along each pixel's ray (h, w) to z-depth (h, w): ``z = r / |d|`` with the ray
    direction ``d = ((u - cx) / fx, -(v - cy) / fy, -1)`` through the pixel centre (u, v);
    0 (no depth) stays 0."""
    h, w = depth_ray.shape
    u = (np.arange(w) + 0.5 - cx) / fx
    v = (np.arange(h) + 0.5 - cy) / fy
    norm = np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)
    return np.asarray(depth_ray, np.float64) / norm


__all__ = [
    "DEPTH_SUFFIXES",
    "depth_files",
    "is_depth_file",
    "ray_to_z",
    "read_depth_map",
]
