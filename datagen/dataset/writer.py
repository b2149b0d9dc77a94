"""Writing the dataset format: a split's transforms JSON, JSON files, instance masks."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def write_instance(path: Path, ids: np.ndarray, n_objects: int) -> None:
    """Write ``ids`` ``(h, w)`` (0 = background, 1..n_objects) as a grey PNG: 8-bit for
    ``n_objects <= 255``, else 16-bit (so every frame of a dataset has the same depth)."""
    from PIL import Image

    ids = np.asarray(ids)
    if n_objects > 65535 or ids.min() < 0 or ids.max() > n_objects:
        raise ValueError(f"instance ids must lie in 0..{n_objects} (<= 65535), got {ids.min()}..{ids.max()}")
    if n_objects <= 255:
        Image.fromarray(ids.astype(np.uint8), "L").save(path)
    else:
        Image.fromarray(ids.astype(np.uint16)).save(path)  # mode I;16


def transforms_json(
    frames: list[dict],
    width: int,
    height: int,
    fl_x: float,
    fl_y: float,
    cx: float,
    cy: float,
    aabb: np.ndarray,
    near: float,
    far: float,
    mesh_path: str | None,
) -> dict:
    """The transforms JSON of one split (see the module docstring for every key).

    ``frames`` items hold ``file_path`` (relative, no extension), ``transform_matrix`` (4x4 c2w,
    OpenGL) and optionally ``depth_path`` / ``normal_path`` / ``instance_path`` and
    ``transform_matrix_true`` (the rendered pose where ``transform_matrix`` is perturbed).
    """
    meta = {
        "camera_angle_x": 2.0 * math.atan(0.5 * width / fl_x),
        "camera_angle_y": 2.0 * math.atan(0.5 * height / fl_y),
        "fl_x": float(fl_x),
        "fl_y": float(fl_y),
        "cx": float(cx),
        "cy": float(cy),
        "w": int(width),
        "h": int(height),
        "aabb": np.asarray(aabb, dtype=float).tolist(),
        "near": float(near),
        "far": float(far),
        "depth_type": "z",
        "camera_convention": "opengl",
        "frames": [],
    }
    if mesh_path is not None:
        meta["mesh_path"] = mesh_path
    for fr in frames:
        item = dict(fr)
        for key in ("transform_matrix", "transform_matrix_true"):
            if key in fr:
                item[key] = np.asarray(fr[key], dtype=float).tolist()
        meta["frames"].append(item)
    return meta


def write_json(path: Path, data: dict) -> Path:
    """``data`` as indented JSON with a final newline (its folder made where missing); returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path
