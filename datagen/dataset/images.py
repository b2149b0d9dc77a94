"""The dataset's image files: RGBA images (any PNG mode, JPEG), depth maps and instance masks as
arrays, undistortion and downscaling. See :mod:`datagen.dataset` for the conversions."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from datagen.dataset.schema import IMAGE_EXTS, Camera
from nerfkit.errors import DatasetError
from nerfkit.image import to_rgba
from nerfkit.png16 import PngError, png16_colour_type, read_png16


def read_image(path: Path, where: str) -> np.ndarray:
    """Read an image as float32 RGBA (h, w, 4) in [0, 1]; see the module docstring for conversions."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        if png16_colour_type(path) is not None:
            return read_png16(path)
        with Image.open(path) as im:
            im.load()
            if im.mode == "F":
                raise DatasetError(f"{where}: {path.name}: float images are not supported")
            rgba = _pil_rgba(im)
    except DatasetError:
        raise
    except PngError as e:
        raise DatasetError(f"{where}: cannot read image {path} ({e})") from None
    except FileNotFoundError:
        raise DatasetError(f"{where}: image file not found: {path}") from None
    except IsADirectoryError:
        raise DatasetError(f"{where}: {path} is a directory, not an image") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, zlib.error) as e:
        raise DatasetError(f"{where}: cannot read image {path} ({e.__class__.__name__}: {e})") from None
    return np.ascontiguousarray(rgba, dtype=np.float32)


def _pil_rgba(im) -> np.ndarray:
    """A loaded PIL image (any mode but F) as float32 RGBA (h, w, 4) in [0, 1]."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        grey = np.asarray(im, dtype=np.float64)
        peak = 65535.0 if im.mode.startswith("I;16") or grey.max() > 255 else 255.0
        return to_rgba((grey / peak).astype(np.float32))
    if im.mode not in ("RGBA", "RGB", "L", "LA"):  # palette and the rest
        im = im.convert("RGBA")
    raw = np.asarray(im)
    return to_rgba(raw.astype(np.float32) / (65535.0 if raw.dtype == np.uint16 else 255.0))


def resolve_image(root: Path, file_path: str, where: str) -> Path:
    # instant-ngp writes Windows paths on Windows and reads them everywhere ("\\" -> "/")
    p = root / file_path.replace("\\", "/")
    if p.suffix.lower() in IMAGE_EXTS[:-1] and p.is_file():
        return p
    for ext in (".png", ".jpg", ".jpeg"):
        q = p.with_name(p.name + ext)
        if q.is_file():
            return q
    raise DatasetError(f"{where}: file_path {file_path!r}: image file not found under {root}")


def undistort(img: np.ndarray, cam: Camera) -> np.ndarray:
    """The image a distortion-free pinhole camera with the same intrinsics would take.

    Parameters
    ----------
    img : (h, w, c) float32
    cam : Camera, with OpenCV's ``(k1, k2, p1, p2, k3)``

    Returns
    -------
    (h, w, c) float32, bilinear; pixels whose source lies outside the image repeat the border.
    """
    import cv2

    h, w = img.shape[:2]
    # OpenCV puts pixel centres at integers, we at integer + 0.5
    k = np.array([[cam.fx, 0, cam.cx - 0.5], [0, cam.fy, cam.cy - 0.5], [0, 0, 1]], np.float64)
    dist = np.asarray(cam.distortion, np.float64)
    mx, my = cv2.initUndistortRectifyMap(k, dist, None, k, (w, h), cv2.CV_32FC1)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(img.shape).astype(np.float32, copy=False)


def downscale_image(img: np.ndarray, factor: int, nearest: bool = False) -> np.ndarray:
    """``img`` (h, w, ...) at (h // factor, w // factor): area average, or ``nearest`` (depth)."""
    import cv2

    if factor == 1:
        return img
    h, w = img.shape[:2]
    size = (max(w // factor, 1), max(h // factor, 1))
    out = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)
    return out.reshape(size[1], size[0], *img.shape[2:])


def read_depth(root: Path, fr: dict, shape: tuple[int, int], where: str) -> np.ndarray:
    dp = root / str(fr["depth_path"])
    try:
        d = np.load(dp).astype(np.float32)
    except FileNotFoundError:
        raise DatasetError(f"{where}.depth_path: file not found: {dp}") from None
    except (ValueError, OSError) as e:
        raise DatasetError(f"{where}.depth_path: cannot read {dp} ({e})") from None
    if d.shape != shape:
        raise DatasetError(f"{where}.depth_path: shape {d.shape}, expected {shape}")
    return d


def read_instance(path: Path, where: str = "") -> np.ndarray:
    """An instance mask (8- or 16-bit grey PNG) as ``(h, w) int32`` object ids."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            if im.mode not in ("L", "I;16", "I;16B", "I;16L", "I"):
                raise DatasetError(f"{where}: {path}: expected an 8- or 16-bit grey PNG, got mode {im.mode}")
            return np.asarray(im).astype(np.int32)
    except FileNotFoundError:
        raise DatasetError(f"{where}: file not found: {path}") from None
    except (UnidentifiedImageError, OSError, ValueError, zlib.error) as e:
        raise DatasetError(f"{where}: cannot read {path} ({e.__class__.__name__}: {e})") from None
