"""The COLMAP text model (what 3DGS's and nerfstudio's COLMAP loaders read)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.dataset import Dataset, write_json
from datagen.export.config import ExportConfig, parse_splits
from datagen.export.views import (
    DEPTH_UNIT,
    View,
    eval_lists,
    export_views,
    has_depth,
    mesh_points,
    splits_json,
    w2c_cv_of,
    write_images,
    write_lines,
)


def rotmat_to_qvec(r: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion ``(qw, qx, qy, qz)`` (Hamilton, scalar first, as COLMAP writes it) of a
    rotation matrix, with ``qw >= 0``."""
    from scipy.spatial.transform import Rotation

    qx, qy, qz, qw = Rotation.from_matrix(r).as_quat()
    q = np.array([qw, qx, qy, qz])
    return -q if qw < 0 else q


def colmap_cameras(views: list[View]) -> tuple[list[int], list[str]]:
    """One PINHOLE camera per distinct ``(w, h, fx, fy, cx, cy)``: each view's CAMERA_ID, and the
    cameras.txt lines ``CAMERA_ID PINHOLE WIDTH HEIGHT fx fy cx cy`` (COLMAP's pixel centres are at
    integer + 0.5, as ours: cx, cy are unchanged)."""
    ids: dict[tuple, int] = {}
    keys = [(v.frames.width, v.frames.height, *v.frames.intrinsics(v.i)) for v in views]
    per_view = [ids.setdefault(key, len(ids) + 1) for key in keys]
    lines = [f"{cid} PINHOLE {w} {h} {fx!r} {fy!r} {cx!r} {cy!r}" for (w, h, fx, fy, cx, cy), cid in ids.items()]
    return per_view, lines


def colmap_image_lines(views: list[View], camera_ids: list[int]) -> list[str]:
    """images.txt: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` (world-to-camera, OpenCV camera
    axes), then an empty POINTS2D line (no 2D observations)."""
    lines = []
    for image_id, (v, cid) in enumerate(zip(views, camera_ids), start=1):
        w2c_cv = w2c_cv_of(v)
        q, t = rotmat_to_qvec(w2c_cv[:3, :3]), w2c_cv[:3, 3]
        nums = " ".join(repr(float(x)) for x in (*q, *t))
        lines += [f"{image_id} {nums} {cid} {v.name}.png", ""]
    return lines


def colmap_point_lines(xyz: np.ndarray, rgb: np.ndarray) -> list[str]:
    """points3D.txt: ``POINT3D_ID X Y Z R G B ERROR`` with ERROR 0 and an empty TRACK[]."""
    return [
        f"{i} {x!r} {y!r} {z!r} {r} {g} {b} 0"
        for i, ((x, y, z), (r, g, b)) in enumerate(zip(xyz.tolist(), rgb.tolist()), start=1)
    ]


def export_colmap(ds: Dataset, mesh_path: Path | None, out: Path, cfg: ExportConfig) -> list[Path]:
    """A COLMAP text model ``sparse/0/{cameras,images,points3D}.txt`` and ``images/`` (what 3DGS's
    and nerfstudio's COLMAP loaders read), ``masks/``, ``depths/``; the splits in ``splits.json``,
    ``{train,val,test}_list.txt`` (nerfstudio) and ``sparse/0/test.txt`` (3DGS). Returns the paths."""
    views, names = export_views(ds, parse_splits(cfg.splits))
    folders = {"rgb": "images", **({"mask": "masks"} if cfg.masks else {})}
    if has_depth(ds, views, cfg.depth):
        folders["depth"] = "depths"
    written = write_images(out, views, folders, cfg, ds)
    sparse = out / "sparse" / "0"
    camera_ids, camera_lines = colmap_cameras(views)
    xyz, rgb = mesh_points(mesh_path, cfg)
    n = len(views)
    written += [
        write_lines(sparse / "cameras.txt", ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"], camera_lines),
        write_lines(
            sparse / "images.txt",
            ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
            + [f"# Number of images: {n}, mean observations per image: 0"],
            colmap_image_lines(views, camera_ids),
        ),
        write_lines(
            sparse / "points3D.txt",
            ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
            + [f"# Number of points: {len(xyz)}, mean track length: 0"],
            colmap_point_lines(xyz, rgb),
        ),
    ]
    lists = eval_lists(names)
    written += [write_lines(out / f"{s}_list.txt", [], [f"{x}.png" for x in lists[s]]) for s in lists]
    if "test" in lists:
        written.append(write_lines(sparse / "test.txt", [], [f"{x}.png" for x in lists["test"]]))
    extra = {"format": "colmap", "points": len(xyz), "depth_unit": DEPTH_UNIT if "depth" in folders else None}
    written.append(write_json(out / "splits.json", splits_json(names, extra)))
    return written


# ----------------------------------------------------------------------------- NeuS / IDR
