"""``nerf.train``: a tiny end-to-end run, the run directory's files, other fields and backgrounds,
the wall-clock budget, and the ``nerf train`` command line (help text, config precedence).

The trained run of ``_tiny_run.trained_run`` is shared (built once per session) with the other
test files through ``tests/conftest.py``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from _badinput_util import run_main
from _render_reference import render_image
from _tiny_run import LOG_EVERY, MLP_SMALL, TINY, TRAIN_STEPS, tiny_config, tiny_dataset, trained_run

from datagen.dataset import load_dataset
from eval.views import mean_metrics, view_metrics
from nerf.render.options import RenderOptions
from nerf.train import train
from nerf.train.checkpoint import config_from_dict, list_checkpoints, load_run, read_checkpoint
from nerf.train.config import PRESETS, TrainConfig
from nerfkit.image import composite as composite_on
from nerfkit.image import psnr_from_mse


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    return tiny_dataset(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory) -> Path:
    return trained_run(tmp_path_factory.getbasetemp())


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def val_psnr_and_baseline(run: Path) -> tuple[float, float]:
    """PSNR of our own renders of every val view on white, and of the best constant colour.

    Both over all val pixels pooled; the best constant image (least squares) is the mean colour.
    """
    r = load_run(run)
    fr = load_dataset(r.data_dir, splits=("val",), load_depth=False).splits["val"]
    bg = torch.ones(3)
    gts, outs = [], []
    for i in range(fr.n):
        gts.append(composite_on(torch.from_numpy(fr.images[i]), bg))
        outs.append(
            render_image(r.model, torch.from_numpy(fr.c2w[i]), fr.intrinsics(i), fr.width, fr.height, r.config, bg)[
                "rgb"
            ]
        )
    gt, out = torch.stack(gts), torch.stack(outs)
    psnr = psnr_from_mse(float(((out - gt) ** 2).mean()))
    const = gt.reshape(-1, 3).mean(0)
    base = psnr_from_mse(float(((gt - const) ** 2).mean()))
    return psnr, base


# ----------------------------------------------------------------------------- end to end


def test_tiny_run_loss_falls(run_dir):
    ms = [m for m in _metrics(run_dir) if "loss" in m]
    assert [m["step"] for m in ms] == list(range(LOG_EVERY, TRAIN_STEPS + 1, LOG_EVERY))
    losses = np.array([m["loss"] for m in ms])
    assert np.isfinite(losses).all()
    # measured: 0.21 at step 10, ~0.002 over the last three lines (a factor of ~100)
    assert losses[-3:].mean() < 0.1 * losses[0], losses.round(4).tolist()
    assert losses[-3:].mean() < 0.01


def test_tiny_run_beats_the_constant_image(run_dir):
    psnr, base = val_psnr_and_baseline(run_dir)
    # measured: ~29.8 dB against a 10.4 dB baseline (a margin of ~19 dB)
    assert psnr - base >= 12.0, (psnr, base)
    assert psnr >= 24.0, (psnr, base)


def test_run_directory_files(run_dir):
    cfg_json = json.loads((run_dir / "config.json").read_text())
    # every field, the render options flat beside the others (their flags' names)
    own = {f.name for f in dataclasses.fields(TrainConfig)} - {"render"}
    # and the rule of each setting left to the data (the tiny run sets every grid resolution)
    assert set(cfg_json) == own | {f.name for f in dataclasses.fields(RenderOptions)} | {"derived"}
    assert list(cfg_json["derived"]) == ["sdf_width_end"]
    cfg = config_from_dict(cfg_json, "config.json")
    assert cfg.iters == TRAIN_STEPS and cfg.rays == TINY["rays"] and cfg.res_density == TINY["res_density"]

    for m in _metrics(run_dir):
        if "loss" not in m:
            continue
        assert {"step", "time", "loss", "psnr", "samples_per_ray"} <= set(m), m
        assert m["time"] >= 0 and math.isfinite(m["psnr"])
        # density pre-pass (early termination) + main pass, coarse and merged fine
        assert 0 < m["samples_per_ray"] <= 2 * TINY["n_coarse"] + 2 * (TINY["n_coarse"] + TINY["n_fine"])
    times = [m["time"] for m in _metrics(run_dir) if "loss" in m]
    assert times == sorted(times)

    ckpts = list_checkpoints(run_dir)
    assert ckpts and ckpts[0].name == f"ckpt_{TRAIN_STEPS:07d}.pt"
    data = read_checkpoint(ckpts[0])
    assert data["step"] == TRAIN_STEPS
    assert data["config"] == {k: v for k, v in cfg_json.items() if k != "derived"}  # the fields, not the rules
    r = load_run(run_dir)
    assert r.step == TRAIN_STEPS and not r.model.training
    assert int(r.model.occupancy.n_updates) > 0


# ----------------------------------------------------------------------------- variants


def test_mlp_field_trains(data_dir, tmp_path):
    cfg = tiny_config(data_dir, tmp_path / "run", iters=40, rays=256, lr=5e-3, log_every=5, **MLP_SMALL)
    res = train(cfg, overwrite=True, progress=False)
    assert res.step == 40
    losses = np.array([m["loss"] for m in _metrics(tmp_path / "run")])
    assert len(losses) == 8 and np.isfinite(losses).all()
    # measured: 0.12 -> 0.034
    assert losses[-2:].mean() < 0.7 * losses[:2].mean(), losses.round(4).tolist()
    model = load_run(tmp_path / "run").model
    assert type(model.fine).__name__ == "NeRFField"
    assert len(model.fine.layers) == 2


def test_random_background_trains(data_dir, tmp_path):
    cfg = tiny_config(data_dir, tmp_path / "run", iters=30, rays=256, log_every=5, random_background=True)
    res = train(cfg, overwrite=True, progress=False)
    assert res.step == 30 and math.isfinite(res.last_psnr)
    losses = np.array([m["loss"] for m in _metrics(tmp_path / "run")])
    assert np.isfinite(losses).all()
    assert losses[-1] < losses[0], losses.round(4).tolist()


def test_minutes_stops_early(data_dir, tmp_path):
    budget_s = 1.2
    cfg = tiny_config(data_dir, tmp_path / "run", iters=10**6, rays=128, minutes=budget_s / 60, log_every=5)
    res = train(cfg, overwrite=True, progress=False)
    assert 0 < res.step < 10**6
    # the loop stops at the first step that ends past the budget
    assert budget_s <= res.wall_time < budget_s + 10.0
    assert list_checkpoints(tmp_path / "run")[0].name == f"ckpt_{res.step:07d}.pt"


# ----------------------------------------------------------------------------- command line


def _help_segments(text: str) -> dict[str, str]:
    """``--flag`` -> its help text (whitespace collapsed) from an argparse help page."""
    body = text.split("options:", 1)[1]
    out: dict[str, list[str]] = {}
    current = None
    for line in body.splitlines():
        m = re.match(r"^  (?:-\w, )?(--[a-z0-9-]+)(.*)$", line)
        if m:
            current = m.group(1)
            out[current] = [m.group(2)]
        elif current is not None:
            out[current].append(line)
    return {k: " ".join(" ".join(v).split()) for k, v in out.items()}


def _train_help() -> str:
    p = run_main("nerf", "train", "--help")
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_train_help_lists_every_field_with_its_default():
    seg = _help_segments(_train_help())
    for f in [*dataclasses.fields(TrainConfig), *dataclasses.fields(RenderOptions)]:
        if f.name == "render":  # its fields are flags of their own
            continue
        flag = "--" + f.name.replace("_", "-")
        assert flag in seg, f"{flag} missing from nerf train --help"
        shown = ",".join(map(str, f.default)) if isinstance(f.default, tuple) else str(f.default)
        text = seg[flag]
        assert f"(default: {shown})" in text, f"{flag}: {text!r}"
        help_words = f.metadata["help"].split()[:3]
        assert " ".join(help_words) in text, f"{flag}: {text!r}"


def test_train_help_shows_no_wrong_default():
    seg = _help_segments(_train_help())
    bad = [flag for flag, text in seg.items() if flag not in ("--config",) and "(default: None)" in text]
    assert not bad, bad


def _config_json(run: Path) -> dict:
    return json.loads((run / "config.json").read_text())


def test_train_cli_precedence(data_dir, tmp_path):
    """defaults <- --preset <- --config FILE <- flags, as written to RUN/config.json."""
    preset = PRESETS["mlp-small"]
    file_cfg = {
        "iters": 1,
        "rays": 64,
        "n_coarse": 8,
        "n_fine": 8,
        "threads": 1,
        "device": "cpu",
        "val_every": 0,
        "hidden": 16,
        "n_layers": 2,
        "skips": [1],
        "lr": 2e-3,
    }
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(file_cfg))
    run = tmp_path / "run"
    p = run_main(
        "nerf",
        "train",
        "--data",
        data_dir,
        "--out",
        run,
        "--preset",
        "mlp-small",
        "--config",
        cfg_file,
        "--lr",
        "3e-3",
        "--n-fine",
        "4",
        "--no-progress",
    )
    assert p.returncode == 0, p.stderr
    c = _config_json(run)
    default = TrainConfig()
    # a flag beats the file
    assert c["lr"] == 3e-3 and c["n_fine"] == 4
    # the file beats the preset
    assert (c["hidden"], c["n_layers"], c["skips"], c["rays"], c["n_coarse"]) == (16, 2, [1], 64, 8)
    assert preset["hidden"] != 16 and preset["rays"] != 64 and preset["n_coarse"] != 8
    # the preset beats the defaults
    assert c["preset"] == "mlp-small" and c["field"] == "mlp"
    for key in ("hidden_dir", "n_harmonic_xyz", "lr_final", "lr_decay_steps", "tv_weight"):
        assert c[key] == preset[key] != getattr(default, key), key
    # the rest are the defaults (the grids' 0, "from the data", resolved for its cameras)
    assert default.res_density == 0 and c["res_density"] > 0 and "res_density" in c["derived"]
    assert c["seed"] == default.seed
    assert c["occ_every"] == default.occ_every and c["log_every"] == default.log_every


def test_train_cli_preset_named_in_the_config_file(data_dir, tmp_path):
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(
        json.dumps(
            {
                "preset": "mlp-small",
                "iters": 1,
                "rays": 64,
                "n_coarse": 8,
                "n_fine": 8,
                "threads": 1,
                "device": "cpu",
                "val_every": 0,
                "hidden": 16,
                "n_layers": 2,
                "skips": [],
            }
        )
    )
    run = tmp_path / "run"
    p = run_main(
        "nerf", "train", "--data", data_dir, "--out", run, "--config", cfg_file, "--hidden-dir", "8", "--no-progress"
    )
    assert p.returncode == 0, p.stderr
    c = _config_json(run)
    assert c["preset"] == "mlp-small" and c["field"] == "mlp"
    assert c["n_harmonic_xyz"] == PRESETS["mlp-small"]["n_harmonic_xyz"]  # from the preset
    assert (c["hidden"], c["skips"], c["hidden_dir"]) == (16, [], 8)  # file, file, flag


def _sphere_depth_metrics(run: Path) -> dict:
    """``eval psnr``'s depth metrics (``eval.views.view_metrics``, averaged over the test views) of
    ``run`` against datagen's analytic depth maps of the unit sphere, relative to the diagonal of
    its bounding box: ``depth_mae_rel`` (expected depth, inside the mask), ``depth_median_mae_rel``
    (where the median exists) and ``depth_median_miss`` (the share of the mask where it does not).
    Every rendered depth is finite."""
    r = load_run(run)
    ds = load_dataset(r.data_dir, splits=("test",), load_depth=True)
    fr = ds.splits["test"]
    views = []
    for i in range(fr.n):
        bg = torch.ones(3)
        out = render_image(r.model, torch.from_numpy(fr.c2w[i]), fr.intrinsics(i), fr.width, fr.height, r.config, bg)
        assert torch.isfinite(out["depth_median"]).all() and torch.isfinite(out["depth"]).all()
        views.append(
            view_metrics(
                out["rgb"].double().numpy(),
                fr.images[i].astype(np.float64),
                bg.double().numpy(),
                pred_depth=out["depth"].numpy(),
                gt_depth=fr.depth[i],
                diagonal=2.0 * math.sqrt(3.0),
                pred_depth_median=out["depth_median"].numpy(),
            )
        )
    return mean_metrics(views)


def test_tiny_run_depth_on_the_sphere(run_dir):
    """A regression guard for the tiny run (32^3 grid, 200 steps), at its measured error: 1.89%
    (expected depth) and 1.92% (median) of the diagonal, nearly all of it a bias from a density
    still growing at 200 steps, with a median everywhere in the mask. The 1% goal is checked on
    the default config by ``test_default_run_depth_on_the_sphere``."""
    m = _sphere_depth_metrics(run_dir)
    assert m["depth_mae_rel"] < 0.025 and m["depth_median_mae_rel"] < 0.025, m
    assert m["depth_median_miss"] < 0.05, m


@pytest.fixture(scope="module")
def sdf_run_dir(data_dir, tmp_path_factory) -> Path:
    """The tiny run's data, grids and 200 steps with the SDF field (its surface narrowed over 150
    steps, as a run of this length needs; the default 1000 leaves a halo one voxel wide)."""
    out = tmp_path_factory.mktemp("sdf") / "run"
    train(
        tiny_config(data_dir, out, iters=TRAIN_STEPS, field="sdf", sdf_width_steps=150), overwrite=True, progress=False
    )
    return out


@pytest.mark.parametrize("coarse_from_fine", [True, False])
def test_sdf_run_starts_its_proposal_on_the_visual_hull(data_dir, tmp_path, coarse_from_fine):
    """``--coarse-from-fine``: after one step the coarse grid's density is the SDF's (which
    starts as the sphere's visual hull) wherever the SDF is opaque; without it the coarse grid
    starts empty everywhere."""
    out = tmp_path / "run"
    cfg = tiny_config(data_dir, out, iters=1, field="sdf", coarse_from_fine=coarse_from_fine)
    train(cfg, overwrite=True, progress=False)
    model = load_run(out).model
    x = torch.rand(4000, 3, generator=torch.Generator().manual_seed(0)) * 2.2 - 1.1
    with torch.no_grad():
        coarse, fine = model.coarse.density(x), model.fine.density(x)
    opaque = fine > 0.5 * float(fine.max())  # inside the hull
    assert 0.2 < float(opaque.float().mean()) < 0.8
    if coarse_from_fine:
        torch.testing.assert_close(coarse[opaque], fine[opaque], rtol=0.3, atol=0.0)
    else:
        assert float(coarse.max()) < 0.05 * float(fine.max())


def test_tiny_sdf_run_depth_on_the_sphere(sdf_run_dir):
    """The SDF field on the tiny run's setting: measured 0.71% (expected) / 0.73% (median) of the
    diagonal, against the density grid's 1.89 / 1.92% (its test above), at 28.9 dB (31.3); with
    the density grids' learning rate for the distance grid (x100) 0.47 / 0.50%. A density
    profile's frontal rays cross T = 0.5 inside the surface that grazing rays see; NeuS's opacity
    puts both on the zero level."""
    m = _sphere_depth_metrics(sdf_run_dir)
    assert m["depth_mae_rel"] < 0.01 and m["depth_median_mae_rel"] < 0.01, m
    assert m["depth_median_miss"] < 0.01 and m["psnr"] > 27.0, m


def test_tiny_sdf_run_sparse_render_matches_its_reference(sdf_run_dir):
    """Every skip of the sparse sampler (occupancy, early stop, colour threshold) on the SDF
    field against the slow twin that evaluates every step: mean colour difference <= 1e-2."""
    from _render_reference import render_rays, render_rays_sparse_reference

    from nerf.render.rays import image_rays

    r = load_run(sdf_run_dir)
    fr = load_dataset(r.data_dir, splits=("val",), load_depth=False).splits["val"]
    o, d = image_rays(torch.from_numpy(fr.c2w[0]), fr.intrinsics(0), fr.width, fr.height)
    opts = r.config.render
    with torch.no_grad():
        fast = render_rays(r.model, o, d, opts, background=torch.ones(3))
        ref = render_rays_sparse_reference(r.model, o, d, opts, torch.ones(3))
    assert float((fast["rgb"] - ref["rgb"]).abs().mean()) <= 1e-2
    hit = (fast["depth_median"] > 0) & (ref["depth_median"] > 0)
    assert float((fast["depth_median"] - ref["depth_median"])[hit].abs().mean()) < 1e-2


@pytest.mark.parametrize("method", ["mc", "tsdf"])
def test_tiny_sdf_run_meshes_to_the_unit_sphere(sdf_run_dir, method):
    """``eval mesh`` of the SDF run, both extractors: one closed surface whose vertices lie on
    the unit sphere (the built-in scene) to a few per cent of its radius."""
    from eval.mesh import MeshOptions, run_mesh

    m = run_mesh(load_run(sdf_run_dir), MeshOptions(method=method, res=64, progress=False))
    r = np.linalg.norm(np.asarray(m.vertices), axis=1)
    assert len(m.faces) > 100 and np.isfinite(r).all()
    assert abs(float(np.median(r)) - 1.0) < 0.02 and float(np.percentile(np.abs(r - 1.0), 95)) < 0.06, (
        float(np.median(r)),
        float(np.percentile(np.abs(r - 1.0), 95)),
    )


@pytest.mark.stress
def test_default_run_depth_on_the_sphere(tmp_path):
    """A short run of the default config (only the step count and the checkpoints set) on the
    built-in sphere, 64x64, 50 views: its expected and median depth are within 1% of the diagonal
    of the analytic depth. Measured with the density grid field, the default before the SDF field
    (expected / median depth, share of the mask without a median): 1.07 / 1.09 / 0.9% after 300
    steps, 0.84 / 0.86 / 1.1% after 600, 0.76 / 0.77 / 1.2% after 1200; about 3 steps/s on 2
    cores. The default now takes the SDF field here (the images have alpha): 0.13 / 0.15 / 0.03%
    after 600 steps, at 35.4 dB test PSNR (the grid field: 33.0)."""
    data = tmp_path / "sphere64"
    p = run_main(
        "datagen", "make-scene", "--preset", "sphere", "--size", "64", "--views", "50", "--val-views", "2",
        "--test-views", "4", "--quiet", "--out", str(data),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    cfg = TrainConfig(data=str(data), out=str(tmp_path / "run"), iters=600, val_every=0, ckpt_every=10**6, device="cpu")
    assert train(cfg, overwrite=True, progress=False).step == 600
    m = _sphere_depth_metrics(tmp_path / "run")
    assert m["depth_mae_rel"] < 0.01 and m["depth_median_mae_rel"] < 0.01, m
    assert m["depth_median_miss"] < 0.02, m


def test_progress_bar_follows_the_limit_that_ends_the_run(data_dir, tmp_path, capsys):
    """Under --minutes the bar counts seconds of the budget (not 0/100000 steps with an ETA of
    hours); without it, steps."""
    train(tiny_config(data_dir, tmp_path / "timed", iters=10**6, minutes=0.05), overwrite=True, progress=True)
    err = capsys.readouterr().err
    assert "/3 s" in err and "1000000" not in err, err[-500:]
    assert "step=" in err  # the steps done are still shown
    train(tiny_config(data_dir, tmp_path / "steps", iters=12), overwrite=True, progress=True)
    err = capsys.readouterr().err
    assert "12/12" in err, err[-500:]


def test_supersampled_eval_and_render_of_the_sphere(run_dir, tmp_path):
    """``eval psnr --supersample 4`` scores the same depths as the centre-ray evaluation and
    other colours (this 200-step run's silhouettes are still soft, so the box filter blurs them
    further: 30.2 dB against 31.3; a sharp run gains, see ``tests/test_nerf_renderer.py`` and the
    README); ``nerf render --supersample 2`` changes only some pixels (the edges)."""
    import imageio.v3 as iio

    from eval.cli import main as eval_main
    from nerf.cli import main as nerf_main

    m = {}
    for k in (1, 4):
        out = tmp_path / f"eval{k}"
        assert eval_main(["psnr", "--run", str(run_dir), "--supersample", str(k), "--out", str(out)]) == 0
        m[k] = json.loads((out / "metrics.json").read_text())
        assert m[k]["supersample"] == k
    for key in ("depth_mae_rel", "depth_median_mae_rel", "depth_median_miss"):
        assert m[4]["mean"][key] == m[1]["mean"][key], key
    assert abs(m[4]["mean"]["psnr"] - m[1]["mean"]["psnr"]) > 0.1, (m[4]["mean"]["psnr"], m[1]["mean"]["psnr"])
    frames = {}
    for k in (1, 2):
        out = tmp_path / f"render{k}"
        argv = ["render", "--run", str(run_dir), "--path", "test", "--out", str(out), "--device", "cpu"]
        assert nerf_main([*argv, "--supersample", str(k)]) == 0
        frames[k] = iio.imread(out / "000.png").astype(int)
    changed = (np.abs(frames[2] - frames[1]).max(-1) > 0).mean()
    assert 0.0 < changed < 0.6, changed
