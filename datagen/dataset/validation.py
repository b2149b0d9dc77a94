"""Validation of the dataset files' contents: JSON, numbers, pose matrices, frames, the scene box,
near / far; every error a :class:`~nerfkit.errors.DatasetError` naming the file and field."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from datagen.dataset.schema import DEFAULT_AABB, DEFAULT_FAR, DEFAULT_NEAR
from nerfkit.errors import DatasetError


def read_json(path: Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read ({e.__class__.__name__})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: top level: expected a JSON object")
    return data


def read_number(meta: dict, key: str, where: str, positive: bool = False) -> float | None:
    if key not in meta:
        return None
    v = meta[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DatasetError(f"{where}: {key}: expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise DatasetError(f"{where}: {key}: must be positive, got {v!r}")
    return float(v)


def read_matrix(m, where: str) -> np.ndarray:
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: not a 4x4 matrix of numbers") from None
    if a.shape == (3, 4):
        raise DatasetError(f"{where}: 3x4 matrix; expected 4x4 with last row [0, 0, 0, 1]")
    if a.shape != (4, 4):
        raise DatasetError(f"{where}: expected a 4x4 matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DatasetError(f"{where}: matrix has NaN or Inf entries")
    if not np.allclose(a[3], [0, 0, 0, 1], atol=1e-5):
        raise DatasetError(f"{where}: last row must be [0, 0, 0, 1], got {a[3].tolist()}")
    r = a[:3, :3]
    # rigid up to a uniform scale (some exporters scale the camera); the rotation must be proper
    s = np.cbrt(np.linalg.det(r))
    if not (s > 1e-8) or not np.allclose(r.T @ r / s**2, np.eye(3), atol=1e-3):
        raise DatasetError(f"{where}: rotation part is not a rotation (not rigid)")
    return a


def check_frame(fr, where: str) -> None:
    if not isinstance(fr, dict):
        raise DatasetError(f"{where}: expected an object")
    for key in ("file_path", "transform_matrix"):
        if key not in fr:
            raise DatasetError(f"{where}: missing key {key!r}")
    if not isinstance(fr["file_path"], str):
        raise DatasetError(f"{where}.file_path: expected a string")


def frames_list(meta: dict, json_path: Path) -> list:
    if "frames" not in meta:
        raise DatasetError(f"{json_path}: missing key 'frames'")
    frames = meta["frames"]
    if not isinstance(frames, list):
        raise DatasetError(f"{json_path}: frames: expected a list")
    if not frames:
        raise DatasetError(f"{json_path}: frames: empty list")
    return frames


def read_aabb(meta: dict, where: str) -> np.ndarray:
    aabb = meta.get("aabb")
    if aabb is None:
        return np.array(DEFAULT_AABB)
    try:
        a = np.asarray(aabb, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: aabb: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]]") from None
    if a.shape != (2, 3) or not np.all(np.isfinite(a)) or not np.all(a[1] > a[0]):
        raise DatasetError(f"{where}: aabb: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min")
    return a


def read_near_far(meta: dict, where: str, near=DEFAULT_NEAR, far=DEFAULT_FAR) -> tuple[float, float]:
    n, f = read_number(meta, "near", where), read_number(meta, "far", where)
    near, far = (near if n is None else n), (far if f is None else f)
    if not (0 <= near < far):
        raise DatasetError(f"{where}: near/far: need 0 <= near < far, got {near}, {far}")
    return near, far


def scene_bounds(meta: dict, where: str):
    """aabb (2, 3), near, far of ours and the original NeRF-synthetic scenes."""
    near, far = read_near_far(meta, where)
    return read_aabb(meta, where).astype(np.float32), near, far


MAX_BOX_REACH = 100.0  # how many times the region that the rays reach a scene box may span


def check_box_reach(aabb: np.ndarray, far: float, centres: np.ndarray, where: str) -> None:
    """Refuse a scene box that no grid can cover usefully (a :class:`DatasetError` on ``aabb``).

    Every ray ends within ``far`` of its camera, so all that the images see lies in the box of the
    camera centres padded by ``far``. A scene box more than :data:`MAX_BOX_REACH` times that region
    along an axis (``aabb`` corners of 1e12 on a scene seen from 4 units) would spend every voxel
    of a grid on space no ray reaches, and its sizes overflow the grids' integer arithmetic.

    Parameters
    ----------
    aabb : (2, 3) scene box
    far : float
    centres : (n, 3) camera centres, world frame
    """
    lo = np.min(centres, axis=0) - far
    hi = np.max(centres, axis=0) + far
    side = np.asarray(aabb[1], np.float64) - np.asarray(aabb[0], np.float64)
    reach = hi - lo
    ratio = side / np.maximum(reach, 1e-12)
    if np.any(ratio > MAX_BOX_REACH) or not np.all(np.isfinite(side)):
        axis = int(np.argmax(ratio))
        raise DatasetError(
            f"{where}: aabb: side {side[axis]:.3g} along {'xyz'[axis]} is {ratio[axis]:.3g} times the region the "
            f"cameras' rays reach ({reach[axis]:.3g}: camera centres +- far {far:.3g}); no grid can cover it "
            f"(at most {MAX_BOX_REACH:g} times)"
        )
    if np.any(np.asarray(aabb[0]) > hi) or np.any(np.asarray(aabb[1]) < lo):
        raise DatasetError(f"{where}: aabb: the scene box lies beyond every camera's far distance ({far:.3g})")
