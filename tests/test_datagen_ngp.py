"""instant-ngp captures: Windows paths, lens undistortion, its scene box conventions, --downscale.

Each test builds a small synthetic capture in the shape of instant-ngp's ``data/nerf/fox``
(one ``transforms.json``, ``fl_x fl_y cx cy k1 k2 p1 p2``, ``aabb_scale``, RGB images).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from datagen.dataset import NGP_NEAR, NGP_SCALE, load_dataset
from nerfkit.errors import DatasetError

cv2 = pytest.importorskip("cv2")

W, H = 96, 64
FX, FY, CX, CY = 80.0, 82.0, 47.3, 31.6
DIST = {"k1": 0.3, "k2": -0.08, "p1": 0.004, "p2": -0.003}


def _pose(i: int, radius: float = 4.0) -> list:
    """An OpenGL camera on a circle looking at the origin."""
    a = 2 * math.pi * i / 10
    eye = np.array([radius * math.cos(a), radius * math.sin(a), 0.5])
    fwd = -eye / np.linalg.norm(eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -fwd, eye
    return m.tolist()


def _capture(root: Path, images: list[np.ndarray], **meta) -> Path:
    """transforms.json with Windows paths ('images\\\\0000.png') and RGB PNGs."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i, img in enumerate(images):
        Image.fromarray(img, "RGB").save(root / "images" / f"{i:04d}.png")
        frames.append({"file_path": f"images\\{i:04d}.png", "transform_matrix": _pose(i)})
    head = {"fl_x": FX, "fl_y": FY, "cx": CX, "cy": CY, "w": float(W), "h": float(H)}
    (root / "transforms.json").write_text(json.dumps({**head, **meta, "frames": frames}))
    return root


def _flat(n: int = 10) -> list[np.ndarray]:
    return [np.full((H, W, 3), 20 * i, np.uint8) for i in range(n)]


def test_windows_paths_load(tmp_path):
    ds = load_dataset(_capture(tmp_path, _flat()))
    tr = ds.splits["train"]
    assert ds.kind == "instant-ngp" and tr.n == 8 and ds.splits["test"].n == 2
    assert tr.names[0] == "images\\0001.png"  # as written in the file
    assert np.allclose(tr.images[0, ..., 0], 20 / 255)  # frame 1 (frame 0 is held out)


def test_windows_paths_in_a_split_file(tmp_path):
    Image.new("RGBA", (8, 8), (255, 0, 0, 255)).save(tmp_path / "r_0.png")
    meta = {"camera_angle_x": 0.7, "frames": [{"file_path": ".\\r_0", "transform_matrix": _pose(0)}]}
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    assert load_dataset(tmp_path).splits["train"].images.shape == (1, 8, 8, 4)


def _dot_pattern() -> np.ndarray:
    """(n, 2) ideal (undistorted) pixel positions, our convention (centres at integer + 0.5)."""
    u, v = np.meshgrid(np.linspace(14, W - 14, 6), np.linspace(12, H - 12, 4))
    return np.stack([u.ravel() + 0.3, v.ravel() + 0.2], -1)


def _distorted_positions(ideal: np.ndarray) -> np.ndarray:
    """Where the distorted camera sees each ideal point: OpenCV's own model (projectPoints)."""
    k = np.array([[FX, 0, CX - 0.5], [0, FY, CY - 0.5], [0, 0, 1]])
    dist = np.array([DIST["k1"], DIST["k2"], DIST["p1"], DIST["p2"], 0.0])
    rays = np.stack([(ideal[:, 0] - CX) / FX, (ideal[:, 1] - CY) / FY, np.ones(len(ideal))], -1)
    px, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, dist)
    return px.reshape(-1, 2) + 0.5


def _blobs(centres: np.ndarray, sigma: float = 1.2) -> np.ndarray:
    """(H, W, 3) uint8: a Gaussian dot at each centre (our pixel convention)."""
    y, x = np.mgrid[0:H, 0:W] + 0.5
    img = np.zeros((H, W))
    for cu, cv in centres:
        img += np.exp(-((x - cu) ** 2 + (y - cv) ** 2) / (2 * sigma**2))
    return np.repeat((np.clip(img, 0, 1) * 255).round().astype(np.uint8)[..., None], 3, -1)


def _centroids(img: np.ndarray, near: np.ndarray, r: int = 4) -> np.ndarray:
    """Intensity centroid of ``img`` (h, w) in a window around each of ``near`` (n, 2)."""
    out = []
    for u, v in near:
        i0, j0 = int(v) - r, int(u) - r
        win = img[i0 : i0 + 2 * r + 1, j0 : j0 + 2 * r + 1]
        y, x = np.mgrid[i0 : i0 + 2 * r + 1, j0 : j0 + 2 * r + 1] + 0.5
        out.append([(win * x).sum() / win.sum(), (win * y).sum() / win.sum()])
    return np.array(out)


def test_undistortion_puts_points_where_opencvs_model_says(tmp_path):
    ideal = _dot_pattern()
    seen = _distorted_positions(ideal)
    assert np.abs(seen - ideal).max() > 1.5  # the lens moves the dots visibly
    _capture(tmp_path, [_blobs(seen)] * 2, **DIST)
    got = load_dataset(tmp_path).splits["train"].images[0, ..., 0]
    err = np.linalg.norm(_centroids(got, ideal) - ideal, axis=-1)
    assert err.max() < 0.2, err
    # without the coefficients the image is left as taken: the dots stay where the lens put them
    _capture(tmp_path / "raw", [_blobs(seen)] * 2)
    raw = load_dataset(tmp_path / "raw").splits["train"].images[0, ..., 0]
    assert np.linalg.norm(_centroids(raw, ideal) - ideal, axis=-1).max() > 1.0


def test_undistortion_keeps_alpha_one(tmp_path):
    _capture(tmp_path, _flat(3), **DIST)
    tr = load_dataset(tmp_path).splits["train"]
    assert np.all(tr.images[..., 3] == 1.0)  # no transparent border: a capture has no alpha


def test_fisheye_is_refused(tmp_path):
    _capture(tmp_path, _flat(2), is_fisheye=True, **DIST)
    with pytest.raises(DatasetError, match="is_fisheye"):
        load_dataset(tmp_path)


def _ngp_cube(side: float) -> tuple[np.ndarray, np.ndarray]:
    """instant-ngp's own statement: rays are traced through [0.5 - side/2, 0.5 + side/2]^3."""
    return np.full(3, 0.5 - side / 2), np.full(3, 0.5 + side / 2)


@pytest.mark.parametrize(
    "meta, scale, offset, side",
    [
        ({}, NGP_SCALE, np.full(3, 0.5), 1.0),  # instant-ngp's defaults
        ({"aabb_scale": 4}, NGP_SCALE, np.full(3, 0.5), 4.0),  # the fox
        ({"aabb_scale": 2, "scale": 0.5, "offset": [0.5, 0.25, 0.75]}, 0.5, np.array([0.5, 0.25, 0.75]), 2.0),
        ({"scale": 0.25, "offset": 0.4}, 0.25, np.full(3, 0.4), 1.0),
    ],
)
def test_scene_box_follows_instant_ngp(tmp_path, meta, scale, offset, side):
    ds = load_dataset(_capture(tmp_path, _flat(3), **meta))
    lo, hi = _ngp_cube(side)
    # the box's corners map onto instant-ngp's cube by x * scale + offset
    assert np.allclose(ds.aabb[0] * scale + offset, lo, atol=1e-5)
    assert np.allclose(ds.aabb[1] * scale + offset, hi, atol=1e-5)
    assert ds.near == pytest.approx(NGP_NEAR / scale)
    corners = np.array([[x, y, z] for x in ds.aabb[:, 0] for y in ds.aabb[:, 1] for z in ds.aabb[:, 2]])
    centres = np.concatenate([f.c2w[:, :3, 3] for f in ds.splits.values()])
    reach = np.linalg.norm(centres[:, None] - corners[None], axis=-1).max()
    assert ds.far == pytest.approx(max(reach, 2 * ds.near), rel=1e-5)


def test_aabb_key_maps_its_box_into_the_unit_cube(tmp_path):
    ds = load_dataset(_capture(tmp_path, _flat(3), aabb=[[-1, 0, 2], [3, 1, 4]], aabb_scale=2))
    # centre (1, 0.5, 3), largest side 4: a cube of side 2 * 4 about the centre
    assert np.allclose(ds.aabb, [[-3, -3.5, -1], [5, 4.5, 7]])


def test_near_far_in_the_file_win(tmp_path):
    ds = load_dataset(_capture(tmp_path, _flat(3), aabb_scale=4, near=0.5, far=30.0))
    assert (ds.near, ds.far) == (0.5, 30.0)


def test_downscale_scales_images_and_intrinsics(tmp_path):
    ideal = _dot_pattern()
    _capture(tmp_path, [_blobs(ideal, sigma=2.0)] * 2)
    full = load_dataset(tmp_path).splits["train"]
    half = load_dataset(tmp_path, downscale=2).splits["train"]
    assert half.images.shape == (1, H // 2, W // 2, 4)
    assert np.allclose([half.fx[0], half.fy[0], half.cx[0], half.cy[0]], [FX / 2, FY / 2, CX / 2, CY / 2])
    assert np.allclose(half.images.mean(), full.images.mean(), atol=1e-3)  # area average
    # each dot is where the scaled camera projects it
    got = _centroids(half.images[0, ..., 0], ideal / 2, r=2)
    assert np.linalg.norm(got - ideal / 2, axis=-1).max() < 0.15


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_downscale_must_be_a_whole_number(tmp_path, bad):
    _capture(tmp_path, _flat(2))
    with pytest.raises(DatasetError, match="downscale"):
        load_dataset(tmp_path, downscale=bad)


def test_a_capture_has_no_mask_for_eval_psnr(tmp_path, capsys):
    from eval.commands.psnr import _has_mask

    frames = load_dataset(_capture(tmp_path, _flat(3))).splits["train"]
    assert not _has_mask(frames, frames.n)
    assert "no transparent pixels: masked PSNR off" in capsys.readouterr().err
    frames.images[0, 0, 0, 3] = 0.0  # one transparent pixel is a mask
    assert _has_mask(frames, frames.n)
