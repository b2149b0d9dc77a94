"""The benchmarks that train in their own process (bench_speed, run_bench, bench_geometry) set the
allocator as every command does (nerfkit.cli.run_main), so that they time what the commands run."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_geometry  # noqa: E402
import bench_speed  # noqa: E402
import run_bench  # noqa: E402


@pytest.fixture
def events(monkeypatch):
    """The order of calls: "reuse" when the allocator is set, "job" when a job runs."""
    import nerfkit.memory

    seen: list[str] = []
    monkeypatch.setattr(nerfkit.memory, "reuse_freed_memory", lambda: seen.append("reuse") or True)
    return seen


def _job_file(tmp_path: Path, job: dict) -> str:
    path = tmp_path / "job.json"
    path.write_text(json.dumps(job))
    return str(path)


def test_bench_speed_worker_sets_it_before_the_job(tmp_path, events, monkeypatch):
    monkeypatch.setattr(bench_speed, "job_nerf", lambda job: events.append("job") or {"ok": 1})
    bench_speed.worker(_job_file(tmp_path, {"config": "sparse"}))
    assert events == ["reuse", "job"]
    assert json.loads((tmp_path / "job.result.json").read_text()) == {"ok": 1}


def test_run_bench_worker_sets_it_before_the_job(tmp_path, events, monkeypatch):
    monkeypatch.setattr(run_bench, "job_train", lambda job: events.append("job") or {"ok": 2})
    result = tmp_path / "out.json"
    run_bench.worker(_job_file(tmp_path, {"kind": "train", "result": str(result)}))
    assert events == ["reuse", "job"]
    assert json.loads(result.read_text()) == {"ok": 2}


def test_bench_geometry_sets_it_before_the_jobs(tmp_path, events, monkeypatch):
    monkeypatch.setattr(bench_geometry, "make_scene", lambda name, args: tmp_path / name)
    monkeypatch.setattr(bench_geometry, "run_job", lambda *a, **k: events.append("job") or {})
    monkeypatch.setattr(bench_geometry, "write_results", lambda *a, **k: events.append("write"))
    bench_geometry.main(["--scenes", "primitives,spot", "--ablations", "", "--out", str(tmp_path)])
    assert events == ["reuse", "job", "job", "write"]
