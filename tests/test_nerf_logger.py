"""``nerf train --logger tensorboard``: the event files, read back with TensorBoard's own reader,
hold metrics.jsonl's scalars at its steps and the validation PNGs; without the package the
command stops with one line before it writes anything; old config.json files still load."""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import pytest
from _badinput_util import TINY_TRAIN, assert_user_error, run_main
from _tiny_run import tiny_config

from nerf.train import train


def _events(log_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def test_tensorboard_mirrors_metrics_jsonl(sphere_dataset, tmp_path):
    import imageio.v3 as iio

    run = tmp_path / "run"
    cfg = tiny_config(sphere_dataset, run, iters=5, log_every=2, val_every=3, val_views=1, logger="tensorboard")
    train(cfg, progress=False)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    acc = _events(run / "tensorboard")
    expected: dict[str, dict[int, float]] = {}
    for rec in records:
        for k, v in rec.items():
            if k != "step":
                expected.setdefault(k, {})[rec["step"]] = v
    assert {"loss", "psnr", "lr", "time", "val_psnr"} <= set(expected)
    assert set(acc.Tags()["scalars"]) == set(expected)
    for tag, by_step in expected.items():
        got = {e.step: e.value for e in acc.Scalars(tag)}
        assert set(got) == set(by_step), tag
        for step, v in by_step.items():  # event files store float32
            assert got[step] == pytest.approx(v, rel=1e-6, abs=1e-12), (tag, step)
    assert sorted(expected["val_psnr"]) == [3, 5]  # every val_every, and at the last step
    # the validation images: GT | render at each validation, the very pixels of RUN/val/*.png
    images = acc.Images("val/view00")
    assert [e.step for e in images] == [3, 5]
    for e in images:
        assert (e.height, e.width) == (32, 64)
        png = iio.imread(run / "val" / f"step{e.step:07d}_view00.png")
        tb = iio.imread(io.BytesIO(e.encoded_image_string))[..., :3]
        assert np.abs(tb.astype(int) - png.astype(int)).max() <= 1
    assert json.loads((run / "config.json").read_text())["logger"] == "tensorboard"


def test_no_logger_writes_no_events(sphere_dataset, tmp_path):
    run = tmp_path / "run"
    train(tiny_config(sphere_dataset, run, iters=2, log_every=1), progress=False)
    assert (run / "metrics.jsonl").is_file() and not (run / "tensorboard").exists()


def test_missing_tensorboard_is_one_line(cli_dataset, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # what importlib sees when it is not installed
    out = tmp_path / "run"
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", out, *TINY_TRAIN, "--logger", "tensorboard")
    line = assert_user_error(p)
    assert line == 'error: --logger: tensorboard is not installed (pip install -e ".[tensorboard]")'
    assert len(p.stderr.strip().splitlines()) == 1 and not out.exists()


def test_old_config_json_without_logger_loads():
    from nerf.train.checkpoint import config_from_dict, config_to_dict
    from nerf.train.config import TrainConfig

    old = config_to_dict(TrainConfig(logger="tensorboard"))
    del old["logger"]
    assert config_from_dict(old, "config.json").logger == "none"


def test_only_the_main_rank_logs(tmp_path):
    from nerf.train.logger import NullLogger, TensorBoardLogger, open_logger

    other = open_logger("tensorboard", tmp_path / "a", main=False)
    assert type(other) is NullLogger and not (tmp_path / "a").exists()
    main = open_logger("tensorboard", tmp_path / "b", main=True)
    main.close()
    assert isinstance(main, TensorBoardLogger) and any((tmp_path / "b" / "tensorboard").iterdir())
    assert type(open_logger("none", tmp_path / "c")) is NullLogger and not (tmp_path / "c").exists()
