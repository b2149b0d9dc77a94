"""The real ``python -m datagen`` CLI in a subprocess: bad inputs fail cleanly on one line."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from _datagen_util import MESH_DIR

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "datagen", *args],
        check=False,
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env=env,
    )


def _empty_glb(path: Path) -> None:
    """A valid glTF binary with one node and no meshes."""
    doc = json.dumps(
        {
            "asset": {"version": "2.0"},
            "scene": 0,
            "scenes": [{"nodes": [0]}],
            "nodes": [{"name": "empty"}],
        }
    ).encode()
    doc += b" " * (-len(doc) % 4)
    chunk = struct.pack("<II", len(doc), 0x4E4F534A) + doc
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(chunk)) + chunk)


def _bad_inputs(tmp: Path) -> dict:
    (tmp / "empty.obj").write_bytes(b"")
    (tmp / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    (tmp / "zero.obj").write_text("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")
    (tmp / "points.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    (tmp / "mesh.xyz").write_text("0 0 0\n")
    (tmp / "oor.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    )
    _empty_glb(tmp / "empty.glb")
    return {
        "missing file": (["--mesh", str(tmp / "nope.obj")], "nope.obj"),
        "unsupported format": (["--mesh", str(tmp / "mesh.xyz")], "mesh.xyz"),
        "empty mesh file": (["--mesh", str(tmp / "empty.obj")], "empty.obj"),
        "NaN vertices": (["--mesh", str(tmp / "nan.obj")], "nan.obj"),
        "zero extent": (["--mesh", str(tmp / "zero.obj")], "zero.obj"),
        "face index out of range": (["--mesh", str(tmp / "oor.ply")], "oor.ply"),
        "points only": (["--mesh", str(tmp / "points.ply")], "points.ply"),
        "GLB without geometry": (["--mesh", str(tmp / "empty.glb")], "empty.glb"),
        "unknown preset": (["--preset", "teapot9"], "--preset"),
        "mesh and preset": (
            ["--preset", "sphere", "--mesh", str(MESH_DIR / "teapot.stl")],
            "--mesh",
        ),
        "size 0": (["--size", "0"], "--size"),
        "views -1": (["--views", "-1"], "--views"),
        "supersample 0": (["--supersample", "0"], "--supersample"),
        "bad outputs": (["--outputs", "rgb,colour"], "--outputs"),
        "not a number": (["--size", "big"], "--size"),
    }


NAMES = [
    "missing file",
    "unsupported format",
    "empty mesh file",
    "NaN vertices",
    "zero extent",
    "face index out of range",
    "points only",
    "GLB without geometry",
    "unknown preset",
    "mesh and preset",
    "size 0",
    "views -1",
    "supersample 0",
    "bad outputs",
    "not a number",
]


ONE_VIEW = ["--size", "16", "--views", "1", "--val-views", "0", "--test-views", "0"]  # the smallest scene


def _assert_one_line_error(proc: subprocess.CompletedProcess, names: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error:"), lines[0]
    assert names in lines[0], lines[0]


@pytest.mark.parametrize("case", NAMES)
def test_bad_input_fails_on_one_line(tmp_path, case):
    args, names = _bad_inputs(tmp_path)[case]
    out = tmp_path / "out"
    small = ONE_VIEW if case not in ("size 0", "views -1", "not a number") else []
    proc = _run("make-scene", *args, "--out", str(out), *small)
    _assert_one_line_error(proc, names)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]  # no temp left


def test_unknown_preset_lists_valid_ones(tmp_path):
    proc = _run("make-scene", "--preset", "nope", "--out", str(tmp_path / "o"))
    for name in ("primitives", "textured", "thin", "sphere"):
        assert name in proc.stderr


def test_existing_out_untouched_without_overwrite(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    small = [
        "--preset",
        "sphere",
        "--out",
        str(out),
        "--size",
        "16",
        "--views",
        "2",
        "--val-views",
        "1",
        "--test-views",
        "1",
        "--quiet",
    ]
    proc = _run("make-scene", *small)
    _assert_one_line_error(proc, "--out")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    proc = _run("make-scene", *small, "--overwrite", "true")
    assert proc.returncode == 0, proc.stderr
    assert not (out / "keep.txt").exists() and (out / "transforms_train.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_make_scene_prints_throughput_and_list_presets(tmp_path):
    out = tmp_path / "o"
    proc = _run(
        "make-scene",
        "--out",
        str(out),
        "--size",
        "16",
        "--views",
        "2",
        "--val-views",
        "1",
        "--test-views",
        "1",
    )
    assert proc.returncode == 0, proc.stderr
    assert "views/s" in proc.stderr and proc.stdout == ""
    assert json.loads((out / "scene.json").read_text())["source"]["preset"] == "primitives"
    proc = _run("list-presets")
    assert proc.returncode == 0
    names = [ln.split()[0] for ln in proc.stdout.splitlines()]
    assert names[:1] == ["primitives"] and {"textured", "thin", "sphere"} <= set(names)


def test_no_opengl_is_one_line_error(tmp_path):
    env = {**os.environ, "PYOPENGL_PLATFORM": "no-such-platform"}
    out = tmp_path / "o"
    proc = _run("make-scene", "--preset", "sphere", "--out", str(out), *ONE_VIEW, env=env)
    _assert_one_line_error(proc, "cannot start OpenGL")
    assert list(tmp_path.iterdir()) == []
