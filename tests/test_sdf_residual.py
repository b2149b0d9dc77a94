"""The SDF field's density residual trained end to end: on sub-voxel thin parts (datagen's
``thin`` preset on a grid coarser than its wires) it must carry what the distance cannot hold."""

from __future__ import annotations

import json

import pytest


@pytest.mark.stress
def test_the_residual_renders_the_thin_parts_a_distance_cannot_hold(tmp_path):
    from _badinput_util import run_cli

    data = tmp_path / "thin"
    args = ["--preset", "thin", "--size", "64", "--views", "40", "--val-views", "3", "--test-views", "1"]
    p = run_cli("datagen", "make-scene", *args, "--supersample", "2", "--quiet", "--out", data)
    assert p.returncode == 0, p.stderr
    val = {}
    for residual in ("true", "false"):
        run = tmp_path / residual
        flags = ["--iters", "200", "--val-every", "200", "--res-density", "64", "--threads", "2", "--no-progress"]
        p = run_cli("nerf", "train", "--data", data, "--out", run, "--sdf-residual", residual, *flags)
        assert p.returncode == 0, p.stderr
        assert json.loads((run / "config.json").read_text())["field"] == "sdf"
        lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
        val[residual] = [ln["val_psnr"] for ln in lines if "val_psnr" in ln][-1]
    assert val["true"] >= val["false"] + 1.0, val
