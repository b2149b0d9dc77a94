"""bench/bench_mesh_level.py: the table on hand-made records, bad arguments, and (stress) a tiny
SDF run end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_mesh_level as bml  # noqa: E402

SCRIPT = str(ROOT / "bench" / "bench_mesh_level.py")


def _score(f05, f1, cd):
    return {"F@0.5%": f05, "F@1%": f1, "P@1%": 0.9, "R@1%": 0.8, "chamfer_l1": cd, "mesh_s": 1.0}


def test_the_table_has_a_row_per_run_and_a_column_per_extraction():
    recs = [
        {"name": "thin-96", "steps": 760, "mc 0": _score(0.715, 0.736, 0.03628), "tsdf": _score(0.752, 0.771, 0.0325)},
        {"name": "cup-128", "steps": 432, "mc 0": _score(0.688, 0.693, 0.05138), "tsdf": _score(0.689, 0.694, 0.051)},
    ]
    text = bml.table(recs, ["mc 0", "tsdf"])
    lines = text.splitlines()
    assert lines[0] == "| run | steps | mc 0: F@0.5% / F@1% / Chamfer-L1 | tsdf: F@0.5% / F@1% / Chamfer-L1 |"
    assert lines[2] == "| thin-96 | 760 | 0.715 / 0.736 / 0.03628 | 0.752 / 0.771 / 0.03250 |"
    assert len(lines) == 4


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--levels", "0,x"], "--levels"),
        (["--levels", "0,-0.1"], "must be >= 0"),
        ([], "not a run directory"),
    ],
)
def test_bad_arguments_are_refused(tmp_path, args, needle):
    p = subprocess.run([sys.executable, SCRIPT, str(tmp_path), *args], capture_output=True, text=True)
    assert p.returncode != 0 and needle in p.stderr


@pytest.mark.stress
def test_a_tiny_sdf_run_end_to_end(tmp_path):
    from _tiny_run import tiny_config, tiny_dataset

    from nerf.train import train

    run = tmp_path / "sdf_run"
    train(tiny_config(tiny_dataset(tmp_path), run, field="sdf", iters=30), overwrite=True, progress=False)
    cmd = [SCRIPT, str(run), "--levels", "0,0.26", "--no-tsdf", "--res", "48", "--out", str(tmp_path / "out")]
    p = subprocess.run([sys.executable, *cmd, "--cache", str(tmp_path / "c")], text=True)
    assert p.returncode == 0
    (rec,) = json.loads((tmp_path / "out" / "results.json").read_text())["runs"]
    assert rec["steps"] == 30 and set(rec) >= {"mc 0", "mc 0.26"} and "tsdf" not in rec
    for col in ("mc 0", "mc 0.26"):
        assert 0.0 <= rec[col]["F@1%"] <= 1.0 and rec[col]["chamfer_l1"] > 0
    assert (tmp_path / "c" / "sdf_run" / "mc-0.26.ply").stat().st_size > 0
    assert (tmp_path / "out" / "mesh_level.png").stat().st_size > 0
    assert "| sdf_run | 30 |" in (tmp_path / "out" / "results.md").read_text()
