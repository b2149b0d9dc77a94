"""``datagen make-scene --workers N`` (same bytes as one process) and ``datagen make-scenes`` on a
local Ray (a bad line fails alone, complete scenes are skipped, a killed task is retried and
leaves nothing half-written). The Ray tests are marked ``ray`` and skip without the extra."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _badinput_util import ROOT, assert_user_error, env, popen_cli, run_cli, snapshot

from datagen.dataset import load_dataset
from nerfkit.errors import DatasetError

MESHES = Path(__file__).parent / "data" / "meshes"
HAVE_RAY = importlib.util.find_spec("ray") is not None
SMALL = {"views": 6, "val_views": 1, "test_views": 1, "size": 16, "supersample": 1}


def _files(root: Path) -> dict:
    return {k: v[2:] for k, v in snapshot(root).items() if v[0] == "file"}  # size and sha1


def test_workers_2_writes_the_bytes_of_workers_1(tmp_path):
    args = [
        "make-scene",
        "--preset",
        "primitives",
        "--size",
        "24",
        "--views",
        "10",
        "--val-views",
        "2",
        "--test-views",
        "2",
        "--supersample",
        "2",
        "--outputs",
        "rgb,depth,normal",
        "--path",
        "orbit",
        "--path-views",
        "3",
        "--quiet",
    ]
    for w in (1, 2):
        p = run_cli("datagen", *args, "--workers", w, "--out", tmp_path / f"w{w}")
        assert p.returncode == 0, p.stderr
    one, two = _files(tmp_path / "w1"), _files(tmp_path / "w2")
    assert len(one) == 1 + 5 + 3 * (10 + 2 + 2 + 3)  # mesh, scene, 4 transforms; png, depth, normal
    assert one == two
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w1", "w2"]  # no temporary folder left


def test_workers_must_be_positive(tmp_path):
    p = run_cli("datagen", "make-scene", "--preset", "sphere", "--workers", "0", "--out", tmp_path / "o")
    assert_user_error(p, "--workers", "must be positive")
    assert not (tmp_path / "o").exists()


def test_make_scenes_without_ray_says_how_to_install(tmp_path):
    fake = tmp_path / "noray" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError(\"No module named 'ray'\")\n")
    (tmp_path / "m.jsonl").write_text(json.dumps({"name": "a", "preset": "sphere"}) + "\n")
    e = env()
    e["PYTHONPATH"] = str(tmp_path / "noray") + os.pathsep + e["PYTHONPATH"]
    p = subprocess.run(
        [sys.executable, "-m", "datagen", "make-scenes", "--manifest", tmp_path / "m.jsonl", "--out", tmp_path / "out"],
        capture_output=True,
        text=True,
        env=e,
        cwd=ROOT,
        timeout=120,
    )
    assert_user_error(p, "needs Ray", 'pip install -e ".[cluster]"')
    assert p.stderr.count("error:") == 1, p.stderr
    assert not (tmp_path / "out").exists()


def _manifest(path: Path, lines: list) -> Path:
    path.write_text("".join((ln if isinstance(ln, str) else json.dumps(ln)) + "\n" for ln in lines))
    return path


@pytest.mark.ray
@pytest.mark.skipif(not HAVE_RAY, reason='Ray is not installed (pip install -e ".[cluster]")')
def test_manifest_bad_lines_fail_alone_and_complete_scenes_are_skipped(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "teapot.stl").write_bytes((MESHES / "teapot.stl").read_bytes())
    man = _manifest(
        tmp_path / "scenes.jsonl",
        [
            {"name": "sphere", "preset": "sphere", **SMALL},
            {"name": "teapot", "mesh": "meshes/teapot.stl", **SMALL, "seed": 3},  # relative to the manifest
            {"name": "zero", "preset": "sphere", **SMALL, "views": 0},
            {"name": "nomesh", "mesh": "meshes/missing.obj", **SMALL},
            "{not json",
        ],
    )
    out = tmp_path / "out"
    p = run_cli("datagen", "make-scenes", "--manifest", man, "--out", out, "--workers", "2", "--quiet", timeout=300)
    assert_user_error(p, "3 of 5 scenes failed")
    err = p.stderr
    assert f"error: {man}:3 (scene 'zero'): views: must be positive, got 0" in err
    assert f"error: {man}:4 (scene 'nomesh'): mesh: " in err and "file not found" in err
    assert f"error: {man}:5: not valid JSON" in err
    assert "ok sphere: 8 views" in err and "ok teapot: 8 views" in err
    assert sorted(x.name for x in out.iterdir()) == ["sphere", "teapot"]
    for name in ("sphere", "teapot"):
        ds = load_dataset(out / name, splits=("train", "val", "test"))
        assert ds.splits["train"].n == 6 and ds.splits["train"].width == 16
    scene = json.loads((out / "teapot" / "scene.json").read_text())
    assert scene["seed"] == 3 and scene["source"]["mesh"].endswith("teapot.stl")
    before = snapshot(out)
    # again: the complete scenes are skipped (no Ray needed), the bad lines fail again
    t0 = time.perf_counter()
    p = run_cli("datagen", "make-scenes", "--manifest", man, "--out", out, "--quiet")
    assert_user_error(p, "3 of 5 scenes failed")
    assert "skipped sphere: complete" in p.stderr and "skipped teapot: complete" in p.stderr
    assert snapshot(out) == before
    assert time.perf_counter() - t0 < 60


@pytest.mark.ray
@pytest.mark.skipif(not HAVE_RAY, reason='Ray is not installed (pip install -e ".[cluster]")')
def test_killed_task_is_retried_and_leaves_nothing_half_written(tmp_path):
    slow = {
        "name": "slow",
        "preset": "sphere",
        "views": 400,
        "val_views": 0,
        "test_views": 0,
        "size": 32,
        "supersample": 2,
    }
    man = _manifest(tmp_path / "m.jsonl", [slow, {"name": "quick", "preset": "sphere", **SMALL}])
    out = tmp_path / "out"
    proc = popen_cli(
        "datagen", "make-scenes", "--manifest", man, "--out", out, "--workers", "2", "--max-retries", "2", "--quiet"
    )
    killed = None
    deadline = time.time() + 240
    try:
        while killed is None and time.time() < deadline and proc.poll() is None:
            for tmp in out.glob(".slow.tmp-*") if out.is_dir() else []:
                if any(tmp.glob("train/r_*.png")):  # mid-render: some views are written
                    killed = int(tmp.name.rsplit("-", 1)[1])
                    os.kill(killed, signal.SIGKILL)
                    # what is on disk now is not a dataset the loader accepts
                    with pytest.raises(DatasetError):
                        load_dataset(out / "slow")
                    break
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None, "never saw the slow scene's temporary folder"
    assert proc.returncode == 0, stderr
    assert "ok slow: 400 views" in stderr and "ok quick" in stderr
    assert sorted(x.name for x in out.iterdir()) == ["quick", "slow"]  # the dead worker's folder is gone
    assert load_dataset(out / "slow", splits=("train",)).splits["train"].n == 400
