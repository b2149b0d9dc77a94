"""Camera placement invariants (property tests) and interrupt safety of make-scene."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from datagen import cameras
from nerfkit.cameras import camera_radius, look_at_c2w

ROOT = Path(__file__).resolve().parents[1]


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 200), st.booleans(), st.floats(0, 1), st.integers(0, 2**31))
def test_fibonacci_directions_are_unit_and_distinct(n, hemisphere, jitter, seed):
    d = cameras.fibonacci_directions(n, hemisphere, jitter, np.random.default_rng(seed))
    assert d.shape == (n, 3)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    if hemisphere:
        assert np.all(d[:, 2] > 0)
    if n > 1:
        dots = d @ d.T - 2 * np.eye(n)
        assert dots.max() < 1 - 1e-9


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 0.1))
def test_look_at_is_rigid_and_looks_at_target(eye):
    c2w = look_at_c2w(np.array([eye]))[0]
    r = c2w[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)
    forward = -r[:, 2]
    assert np.allclose(forward, -np.asarray(eye) / np.linalg.norm(eye), atol=1e-9)
    assert np.allclose(c2w[:3, 3], eye) and np.allclose(c2w[3], [0, 0, 0, 1])
    if abs(forward[2]) < 0.99:
        assert r[2, 0] == 0 or abs(r[2, 0]) < 1e-12  # camera x stays horizontal (world z-up)
        assert r[2, 1] > 0  # and camera y points up


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 300), st.integers(0, 40), st.integers(0, 40))
def test_split_indices_disjoint_and_complete(n_train, n_val, n_test):
    s = cameras.split_indices(n_train, n_val, n_test)
    assert [len(s[k]) for k in ("train", "val", "test")] == [n_train, n_val, n_test]
    allidx = np.concatenate([s["train"], s["val"], s["test"]])
    assert np.array_equal(np.sort(allidx), np.arange(n_train + n_val + n_test))


def test_camera_radius_fills_the_frame():
    r = camera_radius(1.0, 40.0, fill=0.9)
    assert math.isclose(math.asin(1.0 / r), math.radians(18.0))


def test_path_is_smooth_and_closed():
    for kind in ("orbit", "spiral"):
        c = cameras.path_cameras(kind, 60, 4.0, hemisphere=True)[:, :3, 3]
        steps = np.linalg.norm(np.diff(np.concatenate([c, c[:1]]), axis=0), axis=1)
        assert steps.max() < 2.5 * np.median(steps) and np.allclose(np.linalg.norm(c, axis=1), 4.0)
        assert np.all(c[:, 2] > 0)


def test_interrupt_leaves_nothing_behind(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "datagen",
            "make-scene",
            "--out",
            str(out),
            "--size",
            "64",
            "--views",
            "2000",
            "--quiet",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 60
    while time.time() < deadline:  # wait until it is writing views into its temp folder
        tmps = [p for p in tmp_path.iterdir() if p.name.startswith(".out.tmp")]
        if tmps and (tmps[0] / "train").is_dir() and any((tmps[0] / "train").iterdir()):
            break
        time.sleep(0.05)
    else:
        proc.kill()
        raise AssertionError("make-scene never started writing")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines() == ["error: interrupted"]
    assert list(tmp_path.iterdir()) == []
