"""Scoring views (eval.views): a view's image and depth metrics, and ``eval psnr`` on two image folders."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nerfkit.image import PSNR_CAP_DB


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


@pytest.fixture(scope="module")
def two_checkpoint_run(tmp_path_factory) -> Path:
    """A 120-step grid-field run of the tiny sphere with its checkpoints of steps 60 and 120."""
    from _tiny_run import tiny_config, tiny_dataset

    from nerf.train import train

    data = tiny_dataset(tmp_path_factory.getbasetemp())
    run = tmp_path_factory.mktemp("two_ckpt") / "run"
    train(tiny_config(data, run, iters=120, ckpt_every=60, keep_ckpts=5), overwrite=True, progress=False)
    return run


def test_psnr_step_scores_that_checkpoint(two_checkpoint_run, tmp_path):
    """``eval psnr --step N`` renders the run's checkpoint of step N (a training curve on the
    test views, as bench/bench_matrix.py draws it); without it, the newest; a step with no
    checkpoint is a one-line ``--step`` error that lists the steps there and writes nothing."""
    from _badinput_util import assert_user_error, run_cli

    from eval.cli import main as eval_main
    from nerf.train import load_run

    run = two_checkpoint_run
    assert load_run(run, step=60).step == 60 and load_run(run).step == 120
    scores = {}
    for step in (60, 0):
        out = tmp_path / f"eval{step}"
        assert eval_main(["psnr", "--run", str(run), "--step", str(step), "--out", str(out)]) == 0
        m = json.loads((out / "metrics.json").read_text())
        assert m["step"] == (step or 120) and m["checkpoint"].endswith(f"ckpt_{step or 120:07d}.pt")
        scores[step] = m["mean"]["psnr"]
    assert scores[60] != scores[0]  # two models, two scores (a tiny run: still learning)
    p = run_cli("eval", "psnr", "--run", run, "--step", "30", "--out", tmp_path / "eval30")
    assert_user_error(p, "--step", "no checkpoint of step 30", "steps there: 60, 120")
    assert not (tmp_path / "eval30").exists()


def test_mesh_step_extracts_from_that_checkpoint(two_checkpoint_run, tmp_path):
    """``eval mesh --step N`` is the mesh of the checkpoint of step N: the same vertices as an
    extraction from ``load_run(step=N)``, not those of the newest."""
    import trimesh

    from eval.cli import main as eval_main
    from eval.commands.mesh import MeshConfig, mesh_from_run
    from nerf.train import load_run

    run = two_checkpoint_run
    flags = ["--method", "mc", "--res", "32", "--colors", "false", "--progress", "false"]
    opts = MeshConfig(method="mc", res=32, colors=False, progress=False)
    assert eval_main(["mesh", "--run", str(run), "--step", "60", "--out", str(tmp_path / "m60.ply"), *flags]) == 0
    got = np.asarray(trimesh.load(tmp_path / "m60.ply", process=False).vertices)
    at60 = np.asarray(mesh_from_run(load_run(run, step=60), opts).vertices)
    newest = np.asarray(mesh_from_run(load_run(run), opts).vertices)
    assert got.shape == at60.shape and np.allclose(got, at60, atol=1e-5)
    assert got.shape != newest.shape or not np.allclose(got, newest, atol=1e-5)


@pytest.mark.parametrize(("h", "k"), [(32, 8), (64, 4), (96, 3), (100, 3), (200, 2), (256, 1), (400, 1), (8, 8)])
def test_enlarge_for_viewing_repeats_pixels_to_the_viewing_height(h, k):
    from nerfkit.image import enlarge_for_viewing

    img = np.random.default_rng(h).integers(0, 256, (h, 3 * h // 2, 3), dtype=np.uint8)
    big = enlarge_for_viewing(img)
    assert big.shape == (k * h, k * (3 * h // 2), 3) and big.dtype == img.dtype
    assert big.shape[0] >= 256 or k == 8  # at least 256 px tall, unless the factor is capped
    # nearest neighbour: each pixel is a k x k block of itself, nothing new appears
    np.testing.assert_array_equal(big[::k, ::k], img)
    for dy in range(k):
        for dx in range(k):
            np.testing.assert_array_equal(big[dy::k, dx::k], img)


def test_comparison_png_is_the_four_panels_enlarged(tmp_path):
    import imageio.v3 as iio

    from eval.views import comparison_png

    rng = np.random.default_rng(0)
    gt = rng.random((64, 48, 3))
    pred = np.clip(gt + 0.1, 0, 1)
    depth = np.linspace(1, 2, 64 * 48).reshape(64, 48)
    comparison_png(tmp_path / "v.png", gt, pred, depth, np.ones((64, 48)))
    img = iio.imread(tmp_path / "v.png")
    assert img.shape == (256, 4 * 48 * 4, 3)  # 64 px -> 4x: GT | render | error | depth
    small = img[::4, ::4].astype(np.float64) / 255
    np.testing.assert_allclose(small[:, :48], gt, atol=0.5 / 255 + 1e-9)
    np.testing.assert_allclose(small[:, 48:96], pred, atol=0.5 / 255 + 1e-9)
    assert not np.array_equal(small[:, 96:144], small[:, 144:])  # error and depth panels differ
