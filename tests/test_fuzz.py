"""Fuzzed inputs through the real command lines (hypothesis): every one gets a clean answer.

A mutated dataset (a JSON field of ``transforms_train.json`` given another type, NaN, a huge
number, a huge or duplicated list; a training PNG truncated, replaced by garbage, emptied or
with a flipped byte) for ``nerf train``; mutated PNGs for ``eval psnr --pred/--gt``; mutated
mesh bytes and numbers for ``datagen make-scene --mesh``. The answer is exit 0, or exit 2 with
exactly one ``error:`` line (the last one), never a traceback, and nothing written under ``--out``.

The mutations are those that found the crashes the suite now pins (an ``aabb`` corner times
1e12 overflowed the space carving's integer arithmetic).
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

import pytest
from _badinput_util import ROOT, TINY_TRAIN, run_main
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.stress

FUZZ = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,  # the same cases on every run: a failure here is reproducible
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
MESHES = ROOT / "tests" / "data" / "meshes"


def assert_clean(p, out: Path) -> None:
    """Exit 0, or exit 2 with one ``error:`` line (the last) and nothing at ``out``."""
    ctx = f"\nrc={p.returncode}\nstdout:\n{p.stdout[-1500:]}\nstderr:\n{p.stderr[-3000:]}"
    assert "Traceback" not in p.stderr, ctx
    if p.returncode == 0:
        return
    assert p.returncode == 2, ctx
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], ctx
    assert not out.exists(), ctx


# ----------------------------------------------------------------------------- mutations

ODD_VALUES = [
    None,
    True,
    "x",
    "",
    -1,
    0,
    1e12,
    -1e12,
    math.nan,
    math.inf,
    -math.inf,
    [],
    {},
    [1, 2],
    [[math.nan] * 4] * 4,
    [[1e12] * 3, [1e12] * 3],
]
TOP_KEYS = ["camera_angle_x", "fl_x", "fl_y", "cx", "cy", "w", "h", "aabb", "near", "far", "frames", "depth_type"]
FRAME_KEYS = ["file_path", "transform_matrix", "depth_path"]


def _scaled(v, k: float):
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, (int, float)):
        return v * k
    if isinstance(v, list):
        return [_scaled(x, k) for x in v]
    return v


@st.composite
def json_mutations(draw):
    """(where, how, value): where is a top-level key, ``frames[i].key`` or an element of a
    matrix (``aabb[i][j]``, ``frames[i].transform_matrix[j][k]``)."""
    kind = draw(st.sampled_from(["top", "frame", "aabb", "matrix"]))
    if kind == "top":
        where = draw(st.sampled_from(TOP_KEYS))
    elif kind == "frame":
        where = f"frames[{draw(st.integers(0, 7))}].{draw(st.sampled_from(FRAME_KEYS))}"
    elif kind == "aabb":
        where = f"aabb[{draw(st.integers(0, 1))}][{draw(st.integers(0, 2))}]"
    else:
        row, col = draw(st.integers(0, 3)), draw(st.integers(0, 3))
        where = f"frames[{draw(st.integers(0, 7))}].transform_matrix[{row}][{col}]"
    how = draw(st.sampled_from(["set", "scale", "duplicate", "delete"]))
    value = draw(st.sampled_from(ODD_VALUES)) if how == "set" else draw(st.sampled_from([1e12, -1e-12, 50]))
    return where, how, value


def _locate(meta: dict, where: str):
    """The container and key (or index) that ``where`` names, e.g. ``frames[2].transform_matrix[0][3]``."""
    import re

    target, key = meta, None
    for name, index in re.findall(r"\.?([a-z_]+)|\[(\d+)\]", where):
        if key is not None:
            target = target[key]
        key = name if name else int(index)
    return target, key


def apply_json_mutation(meta: dict, where: str, how: str, value) -> None:
    target, key = _locate(meta, where)
    if isinstance(target, list):  # an element of a matrix: set or scale it
        target[key] = value if how == "set" else _scaled(target[key], value if how == "scale" else 2)
        return
    if how == "delete":
        target.pop(key, None)
    elif how == "set":
        target[key] = value
    elif how == "scale":
        target[key] = _scaled(target.get(key), value)
    elif isinstance(target.get(key), list):  # duplicate: a huge or doubled list
        target[key] = target[key] * (50 if value == 50 else 2)


@st.composite
def png_mutations(draw):
    """(how, where): truncate at a fraction, garbage of a length, empty, flip the byte at a fraction."""
    how = draw(st.sampled_from(["truncate", "garbage", "empty", "flip"]))
    return how, draw(st.floats(0.0, 1.0))


def mutate_bytes(data: bytes, how: str, where: float, seed: int = 0) -> bytes:
    import random

    if how == "empty":
        return b""
    if how == "truncate":
        return data[: int(where * len(data))]
    if how == "garbage":
        rng = random.Random(seed)
        return bytes(rng.randrange(256) for _ in range(int(where * 4096)))
    i = min(int(where * len(data)), len(data) - 1)
    return data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1 :]


# ----------------------------------------------------------------------------- nerf train


@settings(FUZZ, max_examples=40)
@given(json_mutations())
@example(("aabb[0][0]", "scale", 1e12))  # the crash that issue 25 found, with the next one
@example(("aabb[0][1]", "scale", 1e12))
@example(("frames", "duplicate", 50))
@example(("frames[0].transform_matrix[0][3]", "set", math.nan))
def test_nerf_train_on_a_mutated_transforms_json(cli_dataset, mutation):
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(shutil.copytree(cli_dataset, Path(tmp) / "ds"))
        path = ds / "transforms_train.json"
        meta = json.loads(path.read_text())
        apply_json_mutation(meta, *mutation)
        path.write_text(json.dumps(meta))  # NaN and Infinity as Python's json writes them
        out = Path(tmp) / "run"
        p = run_main("nerf", "train", "--data", ds, "--out", out, *TINY_TRAIN, "--iters", "1")
        assert_clean(p, out)


@FUZZ
@given(png_mutations(), st.integers(0, 7))
def test_nerf_train_on_a_mutated_png(cli_dataset, mutation, index):
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(shutil.copytree(cli_dataset, Path(tmp) / "ds"))
        png = ds / "train" / f"r_{index:03d}.png"
        png.write_bytes(mutate_bytes(png.read_bytes(), *mutation, seed=index))
        out = Path(tmp) / "run"
        p = run_main("nerf", "train", "--data", ds, "--out", out, *TINY_TRAIN, "--iters", "1")
        assert_clean(p, out)


# ----------------------------------------------------------------------------- eval psnr


@FUZZ
@given(png_mutations(), st.integers(0, 1), st.booleans())
def test_eval_psnr_folders_with_a_mutated_png(cli_dataset, mutation, index, in_pred):
    with tempfile.TemporaryDirectory() as tmp:
        pred = Path(shutil.copytree(cli_dataset / "test", Path(tmp) / "pred"))
        gt = Path(shutil.copytree(cli_dataset / "test", Path(tmp) / "gt"))
        png = (pred if in_pred else gt) / f"r_{index:03d}.png"
        png.write_bytes(mutate_bytes(png.read_bytes(), *mutation, seed=index))
        out = Path(tmp) / "out"
        p = run_main("eval", "psnr", "--pred", pred, "--gt", gt, "--out", out)
        assert_clean(p, out)


# ----------------------------------------------------------------------------- datagen --mesh

SMALL_SCENE = ["--size", "16", "--views", "2", "--val-views", "0", "--test-views", "0", "--supersample", "1", "--quiet"]
ODD_NUMBERS = ["nan", "-inf", "1e300", "-1e300", "x", "0", ""]


@FUZZ
@given(png_mutations(), st.sampled_from(["teapot.stl", "fandisk.obj", "bunny.ply"]))
def test_datagen_make_scene_on_mutated_mesh_bytes(mutation, name):
    with tempfile.TemporaryDirectory() as tmp:
        mesh = Path(tmp) / name
        mesh.write_bytes(mutate_bytes((MESHES / name).read_bytes(), *mutation))
        out = Path(tmp) / "ds"
        p = run_main("datagen", "make-scene", "--mesh", mesh, "--out", out, *SMALL_SCENE)
        assert_clean(p, out)


@FUZZ
@given(st.integers(0, 10_000), st.sampled_from(ODD_NUMBERS), st.integers(1, 3))
def test_datagen_make_scene_on_an_obj_with_odd_numbers(position, value, count):
    """A vertex coordinate of fandisk.obj replaced by NaN, an infinity, a huge number or text."""
    lines = (MESHES / "fandisk.obj").read_text().splitlines()
    vertices = [i for i, ln in enumerate(lines) if ln.startswith("v ")]
    for k in range(count):
        i = vertices[(position + 97 * k) % len(vertices)]
        parts = lines[i].split()
        parts[1 + (position + k) % 3] = value
        lines[i] = " ".join(parts)
    with tempfile.TemporaryDirectory() as tmp:
        mesh = Path(tmp) / "fandisk.obj"
        mesh.write_text("\n".join(lines) + "\n")
        out = Path(tmp) / "ds"
        p = run_main("datagen", "make-scene", "--mesh", mesh, "--out", out, *SMALL_SCENE)
        assert_clean(p, out)
