"""bench/bench_speed.py's bookkeeping: the CPU column counts the training loop only (not the
start-up before the first step, not the evaluations between steps), and a row's evaluations per
ray are the mean over the second half of the run's metrics."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_speed  # noqa: E402


class FakeCpu:
    """A process CPU clock that the test advances by hand."""

    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_the_start_up_before_the_first_step_is_not_counted():
    cpu = FakeCpu()
    clock = bench_speed.LoopCpu(cpu)
    cpu.t = 30.0  # train() loads the data and carves the hull: 30 CPU seconds before step 1
    clock.step(wall=0.5)
    cpu.t += 2.0 * 10.0  # 10 s of training on 2 cores
    clock.step(wall=10.5)
    assert clock.cpu == pytest.approx(20.0)
    assert clock.utilisation(10.5) == pytest.approx(2.0)


def test_evaluation_between_steps_is_not_counted():
    cpu = FakeCpu()
    clock = bench_speed.LoopCpu(cpu)
    clock.step(wall=0.0)
    cpu.t += 4.0  # training, 2 cores for 2 s
    clock.step(wall=2.0)
    cpu.t += 50.0  # the callback renders the test views (the training clock is stopped)
    clock.resume()
    cpu.t += 4.0
    clock.step(wall=4.0)
    assert clock.cpu == pytest.approx(8.0)
    assert clock.utilisation(4.0) == pytest.approx(2.0)


def test_no_utilisation_before_a_second_step():
    cpu = FakeCpu()
    clock = bench_speed.LoopCpu(cpu)
    assert math.isnan(clock.utilisation(1.0))
    clock.step(wall=1.0)
    assert math.isnan(clock.utilisation(1.0))


def test_summary_reads_the_second_half_of_the_metrics(tmp_path):
    rows = [{"step": s, "loss": 0.1, "samples_per_ray": float(s), "color_per_ray": 1.0} for s in (1, 2, 3, 4)]
    lines = [json.dumps(r) for r in rows]
    lines.insert(2, json.dumps({"step": 2, "val_psnr": 30.0}))  # a validation record has no rates
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n\n")
    res = SimpleNamespace(step=400, wall_time=20.0)
    row = bench_speed._summary({"scene": "s"}, res, 4096, tmp_path, 1.9, [], 31.0)
    assert row["samples_per_ray"] == pytest.approx(3.5)  # steps 3 and 4
    assert row["steps_per_s"] == pytest.approx(20.0)
    assert row["rays_per_s"] == pytest.approx(20.0 * 4096)
    assert row["cpu_util"] == 1.9 and row["final_psnr"] == 31.0
