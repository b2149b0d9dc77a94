"""``eval psnr --pred DIR --gt DATASET``: another method's images and depth maps (``.npy``, 16-bit
PNG with a scale, z or ray distance) scored against a dataset split as a run's are: analytic
errors (exact GT, GT + c, quantisation), ray distances from an independent back-projection
(``eval.geometry.depth_points``), and bad input as one error line with nothing written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from _badinput_util import assert_user_error, run_main, snapshot, write_png

from datagen.dataset import load_dataset
from eval.geometry import depth_points
from nerfkit.image import composite

SPLIT = "test"


@pytest.fixture(scope="module")
def frames(cli_dataset):
    return load_dataset(cli_dataset, splits=(SPLIT,), load_depth=True).splits[SPLIT]


def _pred(tmp: Path, frames, depth=None, fmt="npy", scale=1.0) -> Path:
    """Predicted images (the GT on white, 8-bit) and depth maps ``depth(i) -> (h, w)`` in ``fmt``."""
    import imageio.v3 as iio

    out = tmp / "pred"
    out.mkdir()
    for i, name in enumerate(frames.names):
        stem = Path(name).name  # our file_path has no extension: test/r_000 -> r_000.png
        rgb = composite(frames.images[i], np.ones(3))
        iio.imwrite(out / f"{stem}.png", np.round(rgb * 255).astype(np.uint8))
        if depth is not None and fmt == "npy":
            np.save(out / f"{stem}_depth.npy", depth(i))
        elif depth is not None:
            write_png(out / f"{stem}_depth.png", np.round(depth(i) / scale).astype(np.uint16), "L", filters=(0, 1, 4))
    return out


def _psnr(*args) -> tuple[dict, object]:
    p = run_main("eval", "psnr", *args)
    assert p.returncode == 0, p.stderr
    out = Path(args[list(args).index("--out") + 1])
    return json.loads((out / "metrics.json").read_text()), p


def _fg(frames, i):
    """Where a run's depth is scored: GT alpha > 0.5 and a GT hit."""
    return (frames.images[i][..., 3] > 0.5) & (frames.depth[i] > 0)


def test_gt_depth_npy_scores_zero(cli_dataset, frames, tmp_path):
    pred = _pred(tmp_path, frames, lambda i: frames.depth[i])
    res, _ = _psnr("--pred", pred, "--gt", cli_dataset, "--out", tmp_path / "o")
    assert len(res["views"]) == frames.n and res["pred_depth"] == {"type": "z", "scale": 0.0}
    for v in res["views"]:
        assert v["depth_mae"] == 0.0 and v["depth_median_mae"] == 0.0 and v["depth_median_miss"] == 0.0
        assert v["psnr_masked"] > 45  # the GT itself, rounded to 8 bits
    # the dataset's own split folder holds r_000.png and r_000_depth.npy: the same result
    own, _ = _psnr("--pred", cli_dataset / SPLIT, "--gt", cli_dataset, "--out", tmp_path / "own")
    assert [v["depth_mae"] for v in own["views"]] == [0.0] * frames.n


def test_gt_plus_constant_and_relative_error(cli_dataset, frames, tmp_path):
    c = 0.0625
    pred = _pred(tmp_path, frames, lambda i: np.where(frames.depth[i] > 0, frames.depth[i].astype(np.float64) + c, 0))
    res, _ = _psnr("--pred", pred, "--gt", cli_dataset, "--out", tmp_path / "o")
    mesh = trimesh.load(cli_dataset / "mesh.ply", force="mesh")
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    for v in res["views"]:
        assert v["depth_mae"] == pytest.approx(c, rel=1e-9) and v["depth_median_mae"] == pytest.approx(c, rel=1e-9)
        assert v["depth_mae_rel"] == pytest.approx(c / diag, rel=1e-6)
    assert res["mean"]["depth_mae"] == pytest.approx(c, rel=1e-9)


def test_png16_depth_quantisation_error(cli_dataset, frames, tmp_path):
    s = 1e-3  # millimetre-like steps
    pred = _pred(tmp_path, frames, lambda i: frames.depth[i].astype(np.float64), fmt="png", scale=s)
    res, _ = _psnr("--pred", pred, "--gt", cli_dataset, "--pred-depth-scale", s, "--out", tmp_path / "o")
    for i, v in enumerate(res["views"]):
        g = frames.depth[i].astype(np.float64)
        fg = _fg(frames, i)
        expected = np.abs(np.round(g / s) * s - g)[fg].mean()
        assert v["depth_mae"] == pytest.approx(expected, rel=1e-9) and 0 < v["depth_mae"] <= s / 2


def test_ray_distance_converted_to_z(cli_dataset, frames, tmp_path):
    def ray(i):  # |X - camera centre| of each pixel's GT surface point, back-projected independently
        one = type(frames)(**{**frames.__dict__, "depth": frames.depth[i : i + 1], "c2w": frames.c2w[i : i + 1]})
        one.fx, one.fy, one.cx, one.cy = (a[i : i + 1] for a in (frames.fx, frames.fy, frames.cx, frames.cy))
        x = depth_points(one, stride=1)
        r = np.zeros(frames.depth[i].shape)
        r[frames.depth[i] > 0] = np.linalg.norm(x - frames.c2w[i][:3, 3].astype(np.float64), axis=1)
        return r

    pred = _pred(tmp_path, frames, ray)
    res, _ = _psnr("--pred", pred, "--gt", cli_dataset, "--pred-depth-type", "ray", "--out", tmp_path / "o")
    assert all(v["depth_mae"] < 1e-5 for v in res["views"])
    as_z, _ = _psnr("--pred", pred, "--gt", cli_dataset, "--out", tmp_path / "z")  # ray read as z: too far
    assert all(v["depth_mae"] > 1e-3 for v in as_z["views"])


def test_no_depth_maps_scores_images_and_says_so(cli_dataset, frames, tmp_path):
    pred = _pred(tmp_path, frames)
    res, p = _psnr("--pred", pred, "--gt", cli_dataset, "--out", tmp_path / "o")
    assert res["pred_depth"] is None and "depth_mae" not in res["views"][0] and res["views"][0]["psnr"] > 40
    lines = [ln for ln in p.stderr.splitlines() if "depth not scored" in ln]
    assert len(lines) == 1 and str(pred) in lines[0]


def _bad_cases(tmp: Path, frames) -> dict:
    h, w = frames.depth.shape[1:]
    return {
        "wrong size": (lambda i: np.ones((h, w + 1)), "npy", [], "depth shape (32, 33), expected (32, 32)"),
        "no scale": (lambda i: frames.depth[i], "png", [], "--pred-depth-scale: required"),
        "negative": (lambda i: -frames.depth[i], "npy", [], "negative depth values"),
        "bad scale": (lambda i: frames.depth[i], "png", ["--pred-depth-scale", "-1"], "--pred-depth-scale: must be"),
        "8-bit png": (lambda i: frames.depth[i], "png8", ["--pred-depth-scale", "0.01"], "expected 16-bit greyscale"),
        "partial": (lambda i: frames.depth[i], "partial", [], "no depth map beside"),
        "scale, no maps": (None, "none", ["--pred-depth-scale", "0.01"], "--pred-depth-scale: given, but"),
    }


@pytest.mark.parametrize(
    "case", ["wrong size", "no scale", "negative", "bad scale", "8-bit png", "partial", "scale, no maps"]
)
def test_bad_depth_is_one_error_line(cli_dataset, frames, tmp_path, case):
    fn, fmt, extra, needle = _bad_cases(tmp_path, frames)[case]
    pred = _pred(tmp_path, frames, fn, fmt="npy" if fmt in ("npy", "partial") else "png", scale=0.01)
    first = min(pred.glob("*_depth.*"), default=None)
    if fmt == "png8":
        write_png(first, np.zeros(frames.depth.shape[1:], np.uint8), "L")
    if fmt == "partial":
        first.unlink()
    before = snapshot(tmp_path)
    p = run_main("eval", "psnr", "--pred", pred, "--gt", cli_dataset, "--out", tmp_path / "o", *extra)
    line = assert_user_error(p, needle)
    assert len(p.stderr.strip().splitlines()) == 1
    if fmt in ("npy", "png8"):
        assert str(first) in line
    assert snapshot(tmp_path) == before


def test_image_folder_gt_does_not_score_depth(frames, tmp_path):
    pred = _pred(tmp_path, frames, lambda i: frames.depth[i], fmt="png", scale=0.01)
    p = run_main("eval", "psnr", "--pred", pred, "--gt", pred)
    assert p.returncode == 0, p.stderr
    assert "depth maps not scored" in p.stderr
    assert "r_000.png" in p.stdout and "_depth" not in p.stdout  # the depth PNGs are not scored as images
