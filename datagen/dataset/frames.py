"""Reading one split's frames: each frame's pose, camera (per-frame keys over the file's), image,
depth and instance mask, into :class:`~datagen.dataset.schema.Frames`."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from datagen.dataset.images import downscale_image, read_depth, read_image, read_instance, resolve_image, undistort
from datagen.dataset.schema import DISTORTION_KEYS, Camera, Frames
from datagen.dataset.validation import check_frame, read_matrix, read_number
from nerfkit.errors import DatasetError

INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "camera_angle_x")


def read_camera(meta: dict, fr: dict, w: int, h: int, where: str, json_path: Path) -> Camera:
    """The frame's camera: per-frame keys override the file-level ones."""
    fm = {**meta, **{k: fr[k] for k in (*INTRINSIC_KEYS, *DISTORTION_KEYS) if k in fr}}
    fl_x = read_number(fm, "fl_x", where, positive=True)
    if fl_x is None:
        ax = read_number(fm, "camera_angle_x", where, positive=True)
        if ax is None:
            raise DatasetError(f"{json_path}: missing key 'camera_angle_x' (or 'fl_x')")
        fl_x = 0.5 * w / math.tan(0.5 * ax)
    fl_y = read_number(fm, "fl_y", where, positive=True) or fl_x
    cx, cy = read_number(fm, "cx", where), read_number(fm, "cy", where)
    if fm.get("is_fisheye"):
        raise DatasetError(f"{where}: is_fisheye: fisheye lenses are not supported")
    dist = tuple(read_number(fm, k, where) or 0.0 for k in DISTORTION_KEYS)
    return Camera(fl_x, fl_y, w / 2.0 if cx is None else cx, h / 2.0 if cy is None else cy, dist)


def read_frames(root: Path, json_path: Path, meta: dict, frames: list, load_depth: bool, downscale: int = 1) -> Frames:
    """Read the images, poses and cameras of ``frames``; undistorted, then ``downscale``d."""
    images, c2ws, cams, depths, names, instances, c2ws_true = [], [], [], [], [], [], []
    size = None
    for i, fr in enumerate(frames):
        where = f"{json_path}: frames[{i}]"
        check_frame(fr, where)
        c2w = read_matrix(fr["transform_matrix"], f"{where}.transform_matrix")
        img_path = resolve_image(root, fr["file_path"], f"{where}.file_path")
        img = read_image(img_path, f"{where}.file_path")
        h, w = img.shape[:2]
        if size is None:
            size = (h, w)
        elif size != (h, w):
            raise DatasetError(f"{where}.file_path: image {img_path.name} is {w}x{h}, others are {size[1]}x{size[0]}")
        cam = read_camera(meta, fr, w, h, where, json_path)
        if any(cam.distortion):
            img = undistort(img, cam)
        images.append(downscale_image(img, downscale))
        c2ws.append(c2w)
        cams.append(cam)
        names.append(fr["file_path"])
        if load_depth and "depth_path" in fr:
            depths.append(downscale_image(read_depth(root, fr, (h, w), where), downscale, True))
        if "instance_path" in fr:
            ids = _read_instance_frame(root, fr, (h, w), where).astype(np.float32)  # exact up to 2**24
            instances.append(downscale_image(ids, downscale, True).astype(np.int32))
        if "transform_matrix_true" in fr:
            c2ws_true.append(read_matrix(fr["transform_matrix_true"], f"{where}.transform_matrix_true"))
    if not images or size is None:
        raise DatasetError(f"{json_path}: frames: empty list")
    # pixel-edge coordinates scale with the image: x_small = x * (w_small / w)
    sx, sy = images[0].shape[1] / size[1], images[0].shape[0] / size[0]
    return Frames(
        images=np.stack(images),
        c2w=np.stack(c2ws).astype(np.float32),
        fx=np.asarray([c.fx * sx for c in cams], np.float32),
        fy=np.asarray([c.fy * sy for c in cams], np.float32),
        cx=np.asarray([c.cx * sx for c in cams], np.float32),
        cy=np.asarray([c.cy * sy for c in cams], np.float32),
        depth=np.stack(depths) if len(depths) == len(images) else None,
        names=names,
        json_path=json_path,
        instance=np.stack(instances) if len(instances) == len(images) else None,
        c2w_true=np.stack(c2ws_true).astype(np.float32) if len(c2ws_true) == len(images) else None,
    )


def _read_instance_frame(root: Path, fr: dict, shape: tuple[int, int], where: str) -> np.ndarray:
    if not isinstance(fr["instance_path"], str):
        raise DatasetError(f"{where}.instance_path: expected a string")
    ids = read_instance(root / fr["instance_path"], f"{where}.instance_path")
    if ids.shape != shape:
        raise DatasetError(f"{where}.instance_path: shape {ids.shape}, expected {shape}")
    return ids
