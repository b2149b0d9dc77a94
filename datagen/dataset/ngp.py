"""instant-ngp / nerfstudio captures (one ``transforms.json``): the held-out split and the scene
box, near and far that instant-ngp itself would use."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.dataset.frames import read_frames
from datagen.dataset.schema import Frames
from datagen.dataset.validation import frames_list, read_aabb, read_json, read_near_far, read_number
from nerfkit.errors import DatasetError

NGP_SCALE = 0.33  # instant-ngp's NERF_SCALE: the default "scale"
NGP_OFFSET = (0.5, 0.5, 0.5)  # its default "offset"
NGP_NEAR = 0.1  # its training near_distance, in the units of its unit cube


def ngp_scale_offset(meta: dict, where: str) -> tuple[float, np.ndarray]:
    """instant-ngp's map of the file's world into its unit cube: ``x_ngp = x * scale + offset``
    (before its cyclic axis permutation, which does not move a cube centred at 0.5).

    ``scale`` (default 0.33) and ``offset`` (a number or 3 numbers, default 0.5) as in the file;
    an ``aabb`` in the file instead maps that box's centre to 0.5 and its largest side to 1
    (instant-ngp's ``src/nerf_loader.cu``).
    """
    if "aabb" in meta:
        a = read_aabb(meta, where)
        scale = 1.0 / max(float(np.max(a[1] - a[0])), 1e-6)
        return scale, 0.5 - 0.5 * (a[0] + a[1]) * scale
    scale = read_number(meta, "scale", where, positive=True) or NGP_SCALE
    off = meta.get("offset", NGP_OFFSET)
    try:
        offset = np.broadcast_to(np.asarray(off, dtype=np.float64), (3,)).copy()
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: offset: expected a number or [x, y, z], got {off!r}") from None
    if not np.all(np.isfinite(offset)):
        raise DatasetError(f"{where}: offset: expected finite numbers, got {off!r}")
    return float(scale), offset


def ngp_bounds(meta: dict, where: str, c2w: np.ndarray) -> tuple[np.ndarray, float, float]:
    """aabb, near, far of an instant-ngp capture, in the file's own world units.

    instant-ngp traces rays through a cube of side ``aabb_scale`` (default 1) centred at 0.5 in
    its unit-cube frame (``docs/nerf_dataset_tips.md``); this is that cube mapped back with
    :func:`ngp_scale_offset`. ``near`` is its training near distance (0.1 of its units),
    ``far`` the largest distance from a camera centre (``c2w`` (n, 4, 4)) to a box corner;
    ``near`` / ``far`` in the file win.
    """
    scale, offset = ngp_scale_offset(meta, where)
    side = read_number(meta, "aabb_scale", where, positive=True) or 1.0
    lo, hi = (0.5 - side / 2 - offset) / scale, (0.5 + side / 2 - offset) / scale
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    centres = np.asarray(c2w, np.float64)[:, :3, 3]
    reach = float(np.max(np.linalg.norm(centres[:, None] - corners[None], axis=-1)))
    near, far = read_near_far(meta, where, NGP_NEAR / scale, max(reach, NGP_NEAR / scale * 2))
    return np.stack([lo, hi]).astype(np.float32), near, far


def read_ngp_splits(root: Path, splits, load_depth: bool, downscale: int):
    """instant-ngp's one ``transforms.json``: every 8th frame is held out for val and test."""
    jp = root / "transforms.json"
    meta = read_json(jp)
    frames = frames_list(meta, jp)
    held = [f for i, f in enumerate(frames) if i % 8 == 0 and len(frames) > 1]
    train = [f for i, f in enumerate(frames) if not (i % 8 == 0 and len(frames) > 1)]
    parts = {"train": train, "val": held, "test": held}
    out: dict[str, Frames] = {}
    for s in splits:
        if parts.get(s):
            same = s == "test" and "val" in out  # the same held-out frames: read them once
            out[s] = out["val"] if same else read_frames(root, jp, meta, parts[s], load_depth, downscale)
    if not out:
        raise DatasetError(f"{root}: none of the splits {splits} found")
    return out, meta, str(jp)
