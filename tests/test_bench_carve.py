"""bench/bench_carve.py: the table and its summary on hand-made records, the scores of a known
surface, bad ``--cases``, and (stress) one tiny case end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_carve as bc  # noqa: E402


def _rec(case, hull_f, stereo_f):
    s = {"F@0.5%": 0.5, "P@1%": 0.9, "R@1%": 0.8}
    return {
        "case": case,
        "hull": {**s, "F@1%": hull_f},
        "stereo": {**s, "F@1%": stereo_f},
        "carved_vertices": 10,
        "hull_vertices": 1000,
        "hull_s": 2.0,
        "stereo_s": 5.0,
    }


def test_the_table_reports_worst_median_and_counts():
    text = bc.table([_rec("a:64:30", 0.7, 0.6), _rec("b:64:30", 0.9, 0.95), _rec("c:64:30", 0.8, 0.8)])
    assert "| a:64:30 | 0.500 | 0.700 (0.900 / 0.800) | 0.500 | 0.600 (0.900 / 0.800) | 1.0% | 2.5x |" in text
    assert "worst -0.100, median +0.000, best +0.050 (1 better, 1 worse of 3)" in text


def test_surface_scores_of_the_exact_sphere_are_one():
    import trimesh

    res = 64
    lin = torch.linspace(-1.0, 1.0, res)
    z, y, x = torch.meshgrid(lin, lin, lin, indexing="ij")
    sdf = (x * x + y * y + z * z).sqrt() - 0.7
    gt = trimesh.creation.icosphere(subdivisions=5, radius=0.7)
    got = bc.surface_scores(sdf, np.array([[-1.0] * 3, [1.0] * 3]), gt)
    assert got["F@1%"] > 0.99 and got["F@0.5%"] > 0.95
    shifted = bc.surface_scores(sdf - 0.1, np.array([[-1.0] * 3, [1.0] * 3]), gt)  # radius 0.8: off by 0.1
    assert shifted["F@1%"] < 0.05


@pytest.mark.parametrize("cases", ["cup:64", "nosuch:64:30", "cup:x:30"])
def test_bad_cases_are_refused(cases):
    p = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_carve.py"), "--cases", cases], capture_output=True, text=True
    )
    assert p.returncode != 0 and "--cases" in p.stderr


@pytest.mark.stress
def test_one_tiny_case_end_to_end(tmp_path):
    cmd = [sys.executable, str(ROOT / "bench" / "bench_carve.py"), "--cases", "sphere:32:20", "--res", "48"]
    p = subprocess.run([*cmd, "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    (rec,) = json.loads((tmp_path / "results.json").read_text())
    assert rec["case"] == "sphere:32:20" and rec["hull"]["F@1%"] > 0.8
    assert rec["carved_vertices"] <= 0.01 * rec["hull_vertices"]  # a convex sphere keeps its hull
    assert (tmp_path / "carve.png").stat().st_size > 0 and "sphere:32:20" in (tmp_path / "results.md").read_text()
