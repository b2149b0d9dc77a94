"""Reading a dataset folder: :func:`load_dataset` (ours, NeRF-synthetic, instant-ngp), and
``scene.json``'s normalisation and background."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.dataset.frames import read_frames
from datagen.dataset.ngp import ngp_bounds, read_ngp_splits
from datagen.dataset.schema import BACKGROUNDS, SPLITS, Dataset, Frames
from datagen.dataset.validation import check_box_reach, frames_list, read_json, scene_bounds
from nerfkit.errors import DatasetError


def detect_kind(root: Path) -> str:
    """'nerfkit' or 'blender' (per-split JSONs) or 'instant-ngp' (one transforms.json)."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: dataset directory does not exist")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    if (root / "transforms_train.json").is_file():
        return "nerfkit" if (root / "scene.json").is_file() else "blender"
    if (root / "transforms.json").is_file():
        return "instant-ngp"
    raise DatasetError(f"{root}: not a known dataset format (no transforms_train.json or transforms.json)")


def load_dataset(
    root: str | Path,
    splits: tuple[str, ...] = SPLITS,
    load_depth: bool = True,
    downscale: int = 1,
) -> Dataset:
    """Read a dataset folder (ours, original NeRF-synthetic, or instant-ngp JSON).

    Splits that have no JSON are left out (``val`` falls back to ``test`` and vice versa), but
    ``train`` must exist when asked for. Images with lens distortion are undistorted; with
    ``downscale`` N every image is N times smaller (area average; intrinsics scaled to match).
    Errors are :class:`DatasetError` naming file and field.
    """
    root = Path(root)
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise DatasetError(f"{root}: downscale: must be a whole number >= 1, got {downscale!r}")
    kind = detect_kind(root)
    if kind == "instant-ngp":
        out, meta, where = read_ngp_splits(root, splits, load_depth, downscale)
        c2w = np.concatenate([f.c2w for f in out.values()]) if out else np.eye(4)[None]
        aabb, near, far = ngp_bounds(meta, where, c2w)
    else:
        out, meta, where = _read_split_files(root, splits, load_depth, downscale)
        aabb, near, far = scene_bounds(meta, where)
    if out:
        check_box_reach(aabb, far, np.concatenate([f.c2w for f in out.values()])[:, :3, 3], where)
    mesh_path = None
    if isinstance(meta.get("mesh_path"), str):
        mp = root / meta["mesh_path"]
        mesh_path = mp if mp.is_file() else None
    return Dataset(
        root=root,
        splits=out,
        aabb=aabb,
        near=near,
        far=far,
        mesh_path=mesh_path,
        world_to_source=_world_to_source(root),
        kind=kind,
    )


def _read_split_files(root: Path, splits, load_depth: bool, downscale: int):
    """Ours and NeRF-synthetic: one ``transforms_<split>.json`` per split."""
    out: dict[str, Frames] = {}
    first_meta, first_where = None, None
    for s in splits:
        jp = root / f"transforms_{s}.json"
        if not jp.is_file():
            if s == "train":
                raise DatasetError(f"{jp}: file not found")
            continue
        meta = read_json(jp)
        out[s] = read_frames(root, jp, meta, frames_list(meta, jp), load_depth, downscale)
        if first_meta is None:
            first_meta, first_where = meta, str(jp)
    for a, b in (("val", "test"), ("test", "val")):
        if a in splits and a not in out and b in out:
            out[a] = out[b]
    if first_meta is None:
        raise DatasetError(f"{root}: none of the splits {splits} found")
    return out, first_meta, first_where


def _world_to_source(root: Path) -> np.ndarray:
    """``scene.json``'s normalization.world_to_source, identity where there is none."""
    scene_json = root / "scene.json"
    if not scene_json.is_file():
        return np.eye(4)
    norm = read_json(scene_json).get("normalization", {})
    if "world_to_source" not in norm:
        return np.eye(4)
    w2s = np.asarray(norm["world_to_source"], dtype=np.float64)
    if w2s.shape != (4, 4) or not np.all(np.isfinite(w2s)):
        raise DatasetError(f"{scene_json}: normalization.world_to_source: expected a finite 4x4 matrix")
    return w2s


def scene_background(root: str | Path) -> str | None:
    """``scene.json``'s ``background`` (white, black or transparent: the RGB stored under alpha 0),
    None where the dataset has no scene.json or it names none."""
    scene_json = Path(root) / "scene.json"
    if not scene_json.is_file():
        return None
    bg = read_json(scene_json).get("background")
    if bg is not None and bg not in BACKGROUNDS:
        raise DatasetError(f"{scene_json}: background: expected white, black or transparent, got {bg!r}")
    return bg
