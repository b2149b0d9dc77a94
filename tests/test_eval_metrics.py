"""Image/depth metrics against scikit-image and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eval import metrics
from nerfkit.image import PSNR_CAP_DB


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shape", [(16, 20, 3), (9, 11), (32, 32, 4)])
def test_psnr_matches_skimage(seed, shape):
    from skimage.metrics import peak_signal_noise_ratio

    rng = np.random.default_rng(seed)
    gt = rng.random(shape)
    pred = np.clip(gt + rng.normal(0, 0.05 * (seed + 1), shape), 0, 1)
    ref = peak_signal_noise_ratio(gt, pred, data_range=1)
    assert abs(metrics.psnr(pred, gt) - ref) < 1e-6
    # float32 torch input gives the same value as the float64 of the same float32 numbers
    p32, g32 = pred.astype(np.float32), gt.astype(np.float32)
    ref32 = peak_signal_noise_ratio(g32.astype(np.float64), p32.astype(np.float64), data_range=1)
    assert abs(metrics.psnr(torch.from_numpy(p32), torch.from_numpy(g32)) - ref32) < 1e-6


def test_psnr_closed_form():
    gt = np.zeros((8, 8, 3))
    pred = np.full((8, 8, 3), 0.1)  # MSE 0.01 -> 20 dB
    assert metrics.mse(pred, gt) == pytest.approx(0.01)
    assert metrics.psnr(pred, gt) == pytest.approx(20.0, abs=1e-9)


def test_identical_images_give_cap():
    img = np.random.default_rng(0).random((10, 10, 3))
    assert metrics.psnr(img, img) == PSNR_CAP_DB == 100.0
    assert math.isfinite(metrics.psnr(img, img))
    assert metrics.ssim(img, img) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "pred, gt, match",
    [
        (np.zeros((4, 4, 3)), np.zeros((4, 5, 3)), r"\(4, 4, 3\).*\(4, 5, 3\)"),
        (np.full((4, 4, 3), 1.5), np.zeros((4, 4, 3)), r"\[0, 1\]"),
        (np.full((4, 4, 3), -0.2), np.zeros((4, 4, 3)), r"-0.2"),
        (np.full((4, 4, 3), np.nan), np.zeros((4, 4, 3)), "NaN"),
        (np.zeros((4, 4, 3)), np.full((4, 4, 3), 255.0), "255"),
    ],
)
def test_bad_inputs_raise(pred, gt, match):
    with pytest.raises(ValueError, match=match):
        metrics.psnr(pred, gt)


def test_ssim_matches_skimage_and_drops_with_noise():
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(3)
    gt = rng.random((24, 24, 3))
    pred = np.clip(gt + rng.normal(0, 0.1, gt.shape), 0, 1)
    ref = structural_similarity(gt, pred, channel_axis=-1, data_range=1)
    assert metrics.ssim(pred, gt) == pytest.approx(ref, abs=1e-12)
    assert metrics.ssim(pred, gt) < 0.95
    with pytest.raises(ValueError, match="h, w >= 7"):
        metrics.ssim(np.zeros((5, 5, 3)), np.zeros((5, 5, 3)))


def test_masked_psnr_only_counts_mask():
    gt = np.zeros((6, 6, 3))
    pred = np.zeros((6, 6, 3))
    pred[:3] = 0.1  # error only in the top half
    mask = np.zeros((6, 6), bool)
    mask[:3] = True
    assert metrics.masked_psnr(pred, gt, mask) == pytest.approx(20.0)
    assert metrics.masked_psnr(pred, gt, ~mask) == PSNR_CAP_DB
    assert metrics.psnr(pred, gt) == pytest.approx(10 * math.log10(1 / 0.005))
    assert math.isnan(metrics.masked_psnr(pred, gt, np.zeros((6, 6), bool)))
    with pytest.raises(ValueError, match="mask shape"):
        metrics.masked_psnr(pred, gt, np.ones((5, 6), bool))


def test_view_metrics_depth_scores_expected_and_median_depth():
    """Hand-built 8 x 8 view: GT depth 2 on the 32-pixel foreground (alpha 1), no hit elsewhere.
    The expected depth is scored on the whole foreground; the median only where the render has
    one (> 0), with the rest counted as its miss fraction, not as an error of the whole depth."""
    from eval.views import view_metrics

    gt = np.zeros((8, 8, 4))
    gt[:4, :, 3] = 1.0
    gt_depth = np.where(gt[..., 3] > 0, 2.0, 0.0)
    exp_depth = gt_depth + 0.1 * (gt[..., 3] > 0)  # off by 0.1 everywhere in the foreground
    med = gt_depth.copy()
    med[0, :2] = 2.3  # off by 0.3 on 2 pixels
    med[1, :2] = 0.0  # no median (opacity < 0.5) on 2 pixels
    med[6, 6] = 5.0  # outside the foreground: not scored
    out = view_metrics(np.ones((8, 8, 3)), gt, np.ones(3), exp_depth, gt_depth, 4.0, med)
    assert abs(out["depth_mae"] - 0.1) < 1e-12 and abs(out["depth_mae_rel"] - 0.025) < 1e-12
    assert abs(out["depth_median_mae"] - 0.6 / 30) < 1e-12
    assert abs(out["depth_median_mae_rel"] - 0.6 / 30 / 4) < 1e-12
    assert out["depth_median_miss"] == 2 / 32
    # no median anywhere: undefined error, everything missed
    out = view_metrics(np.ones((8, 8, 3)), gt, np.ones(3), exp_depth, gt_depth, 4.0, np.zeros((8, 8)))
    assert math.isnan(out["depth_median_mae"]) and out["depth_median_miss"] == 1.0


def test_depth_mae_skips_no_hit_and_mask():
    gt = np.array([[1.0, 2.0], [0.0, 4.0]])
    pred = np.array([[1.5, 2.0], [9.0, 3.0]])
    # the 0 (no hit) pixel is left out: (0.5 + 0 + 1) / 3
    assert metrics.depth_mae(pred, gt) == pytest.approx(0.5)
    mask = np.array([[True, False], [True, False]])
    assert metrics.depth_mae(pred, gt, mask) == pytest.approx(0.5)
    assert math.isnan(metrics.depth_mae(pred, np.zeros((2, 2))))
    with pytest.raises(ValueError, match="depth shapes"):
        metrics.depth_mae(pred, np.zeros((3, 2)))


# ----------------------------------------------------------------------------- eval psnr CLI

import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "eval", *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def _write(path, a):
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, a.astype(np.uint8))


@pytest.fixture
def folders(tmp_path):
    """GT RGBA: a 16x16 opaque square on transparency; pred = GT on white, minus 25/255 in one image."""
    rng = np.random.default_rng(0)
    gt = np.zeros((32, 32, 4), np.uint8)
    gt[8:24, 8:24, :3] = rng.integers(60, 200, (16, 16, 3))
    gt[8:24, 8:24, 3] = 255
    on_white = gt[..., :3].copy()
    on_white[gt[..., 3] == 0] = 255
    _write(tmp_path / "gt" / "a.png", gt)
    _write(tmp_path / "gt" / "b.png", gt)
    _write(tmp_path / "pred" / "a.png", on_white)  # identical after compositing on white
    _write(tmp_path / "pred" / "b.png", on_white - 25)  # error 25/255 everywhere
    return tmp_path


def test_psnr_cli_folders(folders):
    p = _cli("psnr", "--pred", str(folders / "pred"), "--gt", str(folders / "gt"), "--out", str(folders / "o"))
    assert p.returncode == 0, p.stderr
    res = json.loads((folders / "o" / "metrics.json").read_text())
    views = {v["name"]: v for v in res["views"]}
    assert views["a.png"]["psnr"] == PSNR_CAP_DB
    expected = 20 * math.log10(255 / 25)
    assert views["b.png"]["psnr"] == pytest.approx(expected, abs=1e-6)
    assert views["b.png"]["psnr_masked"] == pytest.approx(expected, abs=1e-6)
    assert res["mean"]["psnr"] == pytest.approx((100 + expected) / 2, abs=1e-6)
    assert "a.png" in p.stdout and "mean" in p.stdout
    # on black, the transparent GT pixels become 0 while pred has 255 (or 230): PSNR drops
    q = _cli(
        "psnr",
        "--pred",
        str(folders / "pred"),
        "--gt",
        str(folders / "gt"),
        "--background",
        "black",
        "--out",
        str(folders / "k"),
    )
    assert q.returncode == 0, q.stderr
    blk = json.loads((folders / "k" / "metrics.json").read_text())
    assert blk["mean"]["psnr"] < 10
    # the masked PSNR only looks at the foreground: the background choice does not change it
    bv = {v["name"]: v for v in blk["views"]}
    assert bv["b.png"]["psnr_masked"] == pytest.approx(expected, abs=1e-6)


def _one_error_line(p):
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert "Traceback" not in p.stderr
    return lines[0]


def test_psnr_cli_mismatched_names(folders):
    (folders / "pred" / "b.png").rename(folders / "pred" / "c.png")
    line = _one_error_line(_cli("psnr", "--pred", str(folders / "pred"), "--gt", str(folders / "gt")))
    assert "c.png" in line and "b.png" in line


def test_psnr_cli_mismatched_shapes(folders):
    _write(folders / "pred" / "b.png", np.zeros((16, 32, 3)))
    line = _one_error_line(_cli("psnr", "--pred", str(folders / "pred"), "--gt", str(folders / "gt")))
    assert "b.png" in line and "32x16" in line


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--pred", "/nonexistent/p", "--gt", "/nonexistent/g"], "not a folder"),
        (["--pred", "x"], "--gt"),
        (["--run", "/nonexistent/run"], "/nonexistent/run"),
        ([], "--run"),
    ],
)
def test_psnr_cli_bad_inputs(args, needle):
    assert needle in _one_error_line(_cli("psnr", *args))


def test_psnr_cli_unreadable_image(folders):
    (folders / "pred" / "b.png").write_bytes(b"not a png")
    assert "b.png" in _one_error_line(_cli("psnr", "--pred", str(folders / "pred"), "--gt", str(folders / "gt")))
