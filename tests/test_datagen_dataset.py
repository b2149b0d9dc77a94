"""The dataset loader on hand-made original NeRF-synthetic and instant-ngp folders."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

from datagen.dataset import DEFAULT_AABB, DEFAULT_FAR, DEFAULT_NEAR, load_dataset


def _pose(i: int) -> list:
    a = 0.3 * i
    c2w = np.eye(4)
    c2w[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    c2w[:3, 3] = [4 * math.sin(a), 0.5, 4 * math.cos(a)]
    return c2w.tolist()


def _png(path: Path, w: int, h: int, value: int, mode: str = "RGBA") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ch = len(mode)
    Image.fromarray(np.full((h, w, ch), value, np.uint8), mode).save(path)


def test_original_blender_folder(tmp_path):
    angle = 0.6911112070083618  # as in lego/transforms_*.json
    for split, n in (("train", 3), ("val", 1), ("test", 2)):
        frames = []
        for i in range(n):
            _png(tmp_path / split / f"r_{i}.png", 8, 6, 40 + i)
            frames.append(
                {
                    "file_path": f"./{split}/r_{i}",
                    "rotation": 0.012566,
                    "transform_matrix": _pose(i),
                }
            )
        (tmp_path / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": angle, "frames": frames}))
    ds = load_dataset(tmp_path)
    assert ds.kind == "blender"
    tr = ds.splits["train"]
    assert tr.images.shape == (3, 6, 8, 4)
    assert np.allclose(tr.images[1, ..., 0], 41 / 255)
    assert np.allclose(tr.fx, 0.5 * 8 / math.tan(0.5 * angle))
    assert np.allclose(tr.cx, 4.0) and np.allclose(tr.cy, 3.0)
    assert np.allclose(tr.c2w, np.array([_pose(i) for i in range(3)]), atol=1e-6)
    assert ds.splits["test"].n == 2 and ds.splits["val"].n == 1
    assert np.allclose(ds.aabb, DEFAULT_AABB) and (ds.near, ds.far) == (DEFAULT_NEAR, DEFAULT_FAR)
    assert ds.mesh_path is None


def test_instant_ngp_transforms_json(tmp_path):
    frames = []
    for i in range(10):
        _png(tmp_path / "images" / f"{i:04d}.png", 8, 6, 10 * i, mode="RGB")
        frames.append({"file_path": f"images/{i:04d}.png", "transform_matrix": _pose(i)})
    meta = {
        "fl_x": 7.5,
        "fl_y": 7.0,
        "cx": 4.2,
        "cy": 2.9,
        "w": 8,
        "h": 6,
        "aabb_scale": 4,
        "frames": frames,
    }
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path)
    assert ds.kind == "instant-ngp"
    tr, te = ds.splits["train"], ds.splits["test"]
    assert tr.n + te.n == 10 and te.n == 2  # frames 0 and 8 are held out
    assert np.allclose(te.c2w, np.array([_pose(0), _pose(8)]), atol=1e-6)
    assert np.allclose(tr.fx, 7.5) and np.allclose(tr.fy, 7.0) and np.allclose(tr.cx, 4.2)
    assert np.all(tr.images[..., 3] == 1.0)  # RGB images get alpha 1
    # instant-ngp: a cube of side aabb_scale in its unit cube, x_ngp = 0.33 x + 0.5
    assert np.allclose(ds.aabb, [[-2 / 0.33] * 3, [2 / 0.33] * 3])
