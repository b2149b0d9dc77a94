"""nerfstudio's data format: ``transforms.json`` with masks, depth and a point cloud."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.dataset import Dataset, write_json
from datagen.export.config import ExportConfig, parse_splits
from datagen.export.views import (
    DEPTH_UNIT,
    View,
    c2w_gl_of,
    eval_lists,
    export_views,
    has_depth,
    mesh_points,
    splits_json,
    write_images,
)


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """A binary PLY point cloud: double x, y, z and uchar red, green, blue (what open3d reads)."""
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.zeros(len(xyz), dtype=[("xyz", "<f8", 3), ("rgb", "u1", 3)])
    rec["xyz"], rec["rgb"] = xyz, rgb
    path.write_bytes(header.encode("ascii") + rec.tobytes())
    return path


def _intrinsics_keys(v: View) -> dict:
    fx, fy, cx, cy = v.frames.intrinsics(v.i)
    return {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": v.frames.width, "h": v.frames.height}


def nerfstudio_frames(views: list[View], folders: dict[str, str], shared: bool) -> list[dict]:
    """transforms.json's frames: file_path, transform_matrix (c2w, OpenGL camera axes, as ours),
    mask_path, depth_file_path, and the intrinsics where they are not ``shared`` by all."""
    frames = []
    for v in views:
        fr = {"file_path": f"{folders['rgb']}/{v.name}.png", "transform_matrix": c2w_gl_of(v).tolist()}
        if "mask" in folders:
            fr["mask_path"] = f"{folders['mask']}/{v.name}.png"
        if "depth" in folders:
            fr["depth_file_path"] = f"{folders['depth']}/{v.name}.png"
        frames.append(fr if shared else {**fr, **_intrinsics_keys(v)})
    return frames


def export_nerfstudio(ds: Dataset, mesh_path: Path | None, out: Path, cfg: ExportConfig) -> list[Path]:
    """nerfstudio's data format: ``transforms.json`` (PINHOLE intrinsics, per frame c2w
    ``transform_matrix``, ``mask_path``, ``depth_file_path``; ``{train,val,test}_filenames``),
    ``images/``, ``masks/``, ``depths/`` and ``sparse_pc.ply`` (``ply_file_path``: surface samples
    with colours, splatfacto's initial points). Returns the paths."""
    views, names = export_views(ds, parse_splits(cfg.splits))
    folders = {"rgb": "images", **({"mask": "masks"} if cfg.masks else {})}
    if has_depth(ds, views, cfg.depth):
        folders["depth"] = "depths"
    written = write_images(out, views, folders, cfg, ds)
    keys = [_intrinsics_keys(v) for v in views]
    shared = all(k == keys[0] for k in keys)
    meta: dict = {"camera_model": "PINHOLE", **(keys[0] if shared else {})}
    meta["frames"] = nerfstudio_frames(views, folders, shared)
    for split, items in eval_lists(names).items():
        meta[f"{split}_filenames"] = [f"images/{x}.png" for x in items]
    if "depth" in folders:  # informational: nerfstudio takes it from its flag, whose default is this
        meta["depth_unit_scale_factor"] = DEPTH_UNIT
    xyz, rgb = mesh_points(mesh_path, cfg)
    if len(xyz):
        written.append(write_points_ply(out / "sparse_pc.ply", xyz, rgb))
        meta["ply_file_path"] = "sparse_pc.ply"
    written.append(write_json(out / "transforms.json", meta))
    written.append(write_json(out / "splits.json", splits_json(names, {"format": "nerfstudio"})))
    return written
