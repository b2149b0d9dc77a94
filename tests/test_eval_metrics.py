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
