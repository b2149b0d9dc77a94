"""bench/bench_malloc.py: the table on hand-made records, bad arguments, and (stress) a tiny run
of both settings end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_malloc as bm  # noqa: E402

SCRIPT = str(ROOT / "bench" / "bench_malloc.py")


def _run(setting, sps, sys_s, faults, loss=0.01):
    return {"setting": setting, "steps_per_s": sps, "sys_s_per_step": sys_s, "faults_per_step": faults,
            "peak_rss_mb": 900.0, "loss": loss}  # fmt: skip


def test_the_summary_takes_medians_and_the_table_the_ratio():
    runs = [_run("system", 2.0, 0.3, 1e5), _run("reuse", 4.0, 0.01, 10), _run("system", 2.4, 0.32, 1.1e5),
            _run("reuse", 4.2, 0.02, 20), _run("system", 2.2, 0.31, 1.2e5), _run("reuse", 4.4, 0.03, 30)]  # fmt: skip
    s = bm.summary(runs)
    assert s["system"]["steps_per_s"] == pytest.approx(2.2) and s["reuse"]["steps_per_s"] == pytest.approx(4.2)
    lines = bm.table([{"size": 400, "res_density": 256, "summary": s}]).splitlines()
    assert lines[2].startswith("| 400 px | 256^3 | system | 2.20 | 310 | 110000 | 900 |")
    assert lines[3] == "| 400 px | 256^3 | reuse | 4.20 | 20 | 20 | 900 | 1.91x | yes |"
    runs[-1]["loss"] = 0.02  # the settings must give the same numbers
    assert bm.table([{"size": 400, "res_density": 256, "summary": bm.summary(runs)}]).endswith("| NO |")


@pytest.mark.parametrize(
    "args, needle",
    [(["--sizes", "64,x"], "--sizes"), (["--sizes", "8"], ">= 16"), (["--iters", "3"], "--iters")],
)
def test_bad_arguments_are_refused(tmp_path, args, needle):
    p = subprocess.run([sys.executable, SCRIPT, "--out", str(tmp_path), *args], capture_output=True, text=True)
    assert p.returncode != 0 and needle in p.stderr


@pytest.mark.stress
def test_both_settings_end_to_end(tmp_path):
    cmd = [SCRIPT, "--sizes", "32", "--views", "4", "--iters", "10", "--repeats", "1"]
    p = subprocess.run([sys.executable, *cmd, "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "c")])
    assert p.returncode == 0
    (rec,) = json.loads((tmp_path / "out" / "results.json").read_text())["records"]
    assert [r["setting"] for r in rec["runs"]] == ["system", "reuse"]
    assert rec["summary"]["system"]["loss"] == rec["summary"]["reuse"]["loss"]
    assert all(r["steps_per_s"] > 0 and r["peak_rss_mb"] > 0 for r in rec["runs"])
    assert (tmp_path / "out" / "malloc.png").stat().st_size > 0
    assert "| 32 px |" in (tmp_path / "out" / "results.md").read_text()
