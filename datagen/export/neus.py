"""IDR / NeuS: ``cameras_sphere.npz``, ``image/`` and ``mask/``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.dataset import Dataset, write_json
from datagen.export.config import ExportConfig, parse_splits
from datagen.export.views import (
    View,
    background_colour,
    export_views,
    mask_uint8,
    rgb_uint8,
    save_png,
    splits_json,
    w2c_cv_of,
)


def neus_sphere(ds: Dataset, mesh_path: Path | None, padding: float) -> tuple[np.ndarray, float, str]:
    """Centre (3,), radius and source of NeuS's sphere: the GT mesh's bounding sphere (centred on
    its bounding box, through its farthest vertex), else the aabb's circumscribed sphere; times
    ``padding``."""
    from nerfkit.mesh import load_mesh

    if mesh_path is not None:
        verts = np.asarray(load_mesh(mesh_path).vertices, np.float64)
        centre = 0.5 * (verts.min(0) + verts.max(0))
        radius, source = float(np.max(np.linalg.norm(verts - centre, axis=1))), "mesh bounding sphere"
    else:
        lo, hi = np.asarray(ds.aabb, np.float64)
        centre, radius, source = 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo)), "aabb bounding sphere"
    return centre, radius * padding, f"{source} x {padding:g}"


def neus_intrinsics(view: View) -> np.ndarray:
    """(4, 4) K of IDR/NeuS, whose pixel centres are at integers (``linspace(0, W - 1, W)``):
    ours are at integer + 0.5, so cx, cy move by -0.5."""
    fx, fy, cx, cy = view.frames.intrinsics(view.i)
    k = np.eye(4)
    k[0, 0], k[1, 1], k[0, 2], k[1, 2] = fx, fy, cx - 0.5, cy - 0.5
    return k


def export_neus(ds: Dataset, mesh_path: Path | None, out: Path, cfg: ExportConfig) -> list[Path]:
    """IDR/NeuS: ``cameras_sphere.npz`` (``world_mat_i = K @ w2c_cv``; ``scale_mat_i``, the same
    for every i, maps the unit sphere onto a sphere enclosing the object), ``image/000.png`` (RGB)
    and ``mask/000.png`` (0 / 255), numbered in the order of ``splits.json``. Returns the paths."""
    views, names = export_views(ds, parse_splits(cfg.splits))
    digits = max(3, len(str(len(views) - 1)))
    numbered = [View(v.split, f"{k:0{digits}d}", v.frames, v.i) for k, v in enumerate(views)]
    bg = background_colour(ds, cfg.background)
    written = []
    for v in numbered:
        written.append(save_png(out / "image" / f"{v.name}.png", rgb_uint8(v, bg)))
        written.append(save_png(out / "mask" / f"{v.name}.png", mask_uint8(v, cfg.mask_threshold)))
    centre, radius, source = neus_sphere(ds, mesh_path, cfg.sphere_padding)
    scale_mat = np.eye(4)
    scale_mat[:3, :3] *= radius
    scale_mat[:3, 3] = centre
    mats = {}
    for k, v in enumerate(numbered):
        mats[f"world_mat_{k}"] = neus_intrinsics(v) @ w2c_cv_of(v)
        mats[f"scale_mat_{k}"] = scale_mat
    np.savez(out / "cameras_sphere.npz", **mats)
    written.append(out / "cameras_sphere.npz")
    index = {old.name: new.name for old, new in zip(views, numbered)}
    by_split = {s: [f"{index[x]}.png" for x in n] for s, n in names.items()}
    extra = {"format": "neus", "sources": {f"{index[v.name]}.png": v.name for v in views}, "scale_mat": source}
    written.append(write_json(out / "splits.json", splits_json(by_split, extra)))
    return written


# ----------------------------------------------------------------------------- nerfstudio
