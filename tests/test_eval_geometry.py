"""Geometry metrics on meshes with known distances (concentric / shifted spheres, planes)."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from datagen.dataset import Frames
from eval.geometry import compare_meshes, depth_points
from nerf.train.resolution import fixed_resolutions

N = 20_000
REPO = Path(__file__).resolve().parents[1]


def _sphere(radius=1.0, centre=(0.0, 0.0, 0.0)):
    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    m.apply_translation(centre)
    return m


def test_concentric_spheres_chamfer():
    r = compare_meshes(_sphere(1.0), _sphere(1.1), n_points=N)
    assert r["accuracy"] == pytest.approx(0.1, abs=0.004)
    assert r["completeness"] == pytest.approx(0.1, abs=0.004)
    assert r["chamfer_l1"] == pytest.approx(0.1, abs=0.004)
    assert r["chamfer_l2"] == pytest.approx(0.01, abs=0.001)
    assert r["normal_consistency"] > 0.99
    # tau = 1% of the GT diagonal (2.2 * sqrt 3) = 0.038 < 0.1: nothing is within tau
    assert r["tau"] == pytest.approx(0.01 * 2.2 * np.sqrt(3), rel=0.01)
    assert r["fscore"] == 0.0
    big = compare_meshes(_sphere(1.0), _sphere(1.1), n_points=N, taus=[0.05, 0.2])
    assert [t["fscore"] for t in big["thresholds"]] == [0.0, 1.0]


def test_self_is_perfect():
    m = _sphere(0.7, (0.3, 0.0, -0.2))
    r = compare_meshes(m, m, n_points=N, seed=3)
    assert r["fscore"] == 1.0 and r["precision"] == 1.0 and r["recall"] == 1.0
    assert r["chamfer_l1"] < 1e-9
    assert r["normal_consistency"] == pytest.approx(1.0)
    assert len(r["thresholds"]) == 4
    assert all(t["fscore"] == 1.0 for t in r["thresholds"])


def test_shifted_copy_low_fscore():
    gt = _sphere(1.0)
    shifted = _sphere(1.0, (0.2, 0.0, 0.0))
    r = compare_meshes(shifted, gt, n_points=N, tau=0.05)
    # distance ~ 0.2 |cos theta|: within 0.05 on a band of 1/4 of the area
    assert r["fscore"] < 0.5
    assert r["fscore"] == pytest.approx(0.25, abs=0.05)


def test_half_sphere_precision_vs_recall():
    gt = _sphere(1.0)
    keep = gt.triangles_center[:, 2] > 0
    half = trimesh.Trimesh(gt.vertices, gt.faces[keep], process=False)
    r = compare_meshes(half, gt, n_points=N)
    assert r["precision"] > 0.99
    assert r["recall"] == pytest.approx(0.5, abs=0.03)
    assert r["accuracy"] < r["completeness"]
    # visible-only: only the upper half of the GT was observed
    vis = gt.vertices[gt.vertices[:, 2] > 0.05]
    rv = compare_meshes(half, gt, n_points=N, gt_visible_points=vis, visible_radius=0.05)
    assert rv["recall"] > 0.98 and rv["visible_only"]
    assert rv["n_gt_used"] < 0.6 * N


def test_perpendicular_planes_normals():
    a = trimesh.creation.box(extents=(1.0, 1.0, 1e-3))
    b = a.copy()
    b.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    same = compare_meshes(a, a.copy(), n_points=N)
    cross = compare_meshes(a, b, n_points=N)
    assert same["normal_consistency"] == pytest.approx(1.0)
    assert cross["normal_consistency"] < 0.2


def test_depth_points_back_projects_plane():
    # a camera at (0, 0, 3) looking down -z at the plane z = 1: z-depth 2 everywhere
    h, w = 8, 10
    c2w = np.eye(4, dtype=np.float32)
    c2w[2, 3] = 3.0
    f = Frames(
        images=np.zeros((1, h, w, 4), np.float32),
        c2w=c2w[None],
        fx=np.array([10.0], np.float32),
        fy=np.array([10.0], np.float32),
        cx=np.array([5.0], np.float32),
        cy=np.array([4.0], np.float32),
        depth=np.full((1, h, w), 2.0, np.float32),
        names=["r_0"],
        json_path=Path("t.json"),
    )
    f.depth[0, 0, :] = 0  # no hit: left out
    p = depth_points(f, stride=1)
    assert p.shape == ((h - 1) * w, 3)
    assert np.allclose(p[:, 2], 1.0)
    # pixel (col 9, row 7) centre (9.5, 7.5): x = (9.5 - 5) / 10 * 2, y = -(7.5 - 4) / 10 * 2
    assert np.isclose(p[:, 0].max(), 0.9) and np.isclose(p[:, 1].min(), -0.7)


def _cli(*args):
    """``python -m eval ARGS`` in a subprocess: the real process's exit status and stderr."""
    return subprocess.run([sys.executable, "-m", "eval", *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def _eval(*args):
    """The same command line in this process (``eval.cli.main``): exit status and output, without
    a fresh interpreter and torch import per call (the subprocess path is :func:`_cli`)."""
    from eval.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in args])
    return subprocess.CompletedProcess(["eval", *args], rc, out.getvalue(), err.getvalue())


def test_geometry_cli(tmp_path):
    _sphere(1.0).export(tmp_path / "pred.ply")
    _sphere(1.1).export(tmp_path / "gt.ply")
    p = _eval(
        "geometry",
        "--mesh",
        str(tmp_path / "pred.ply"),
        "--gt",
        str(tmp_path / "gt.ply"),
        "--n-points",
        "5000",
        "--out",
        str(tmp_path / "o"),
    )
    assert p.returncode == 0, p.stderr
    res = json.loads((tmp_path / "o" / "geometry.json").read_text())
    assert res["chamfer_l1"] == pytest.approx(0.1, abs=0.01)
    assert (tmp_path / "o" / "geometry.png").stat().st_size > 1000
    bad = _cli("geometry", "--mesh", str(tmp_path / "nope.ply"), "--gt", str(tmp_path / "gt.ply"))
    assert bad.returncode == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "nope.ply" in lines[0]
    assert "Traceback" not in bad.stderr


# ----------------------------------------------------------------------------- --run path


@pytest.fixture(scope="module")
def ball_run(tmp_path_factory):
    """A tiny sphere dataset and a run whose fine density grid is set to a ball of the GT radius."""
    torch = pytest.importorskip("torch")
    from datagen.dataset import load_dataset
    from nerf.fields.model import NeRFModel
    from nerf.train.checkpoint import config_to_dict, save_checkpoint
    from nerf.train.config import TrainConfig

    root = tmp_path_factory.mktemp("e2e")
    data, run = root / "data", root / "run"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "datagen",
            "make-scene",
            "--preset",
            "sphere",
            "--out",
            str(data),
            "--views",
            "4",
            "--val-views",
            "1",
            "--test-views",
            "2",
            "--size",
            "16",
            "--quiet",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr
    ds = load_dataset(data, load_depth=False)
    gt = trimesh.load(ds.mesh_path, force="mesh")
    centre = gt.bounds.mean(0)
    radius = float(np.linalg.norm(gt.vertices - centre, axis=1).mean())
    # a full-size grid
    cfg = fixed_resolutions(TrainConfig(data=str(data), out=str(run), field="grid", grow_steps=()), 128)
    model = NeRFModel(cfg, torch.as_tensor(ds.aabb), ds.near, ds.far)
    g = model.fine.density_grid
    r = g.shape[-1]
    lo, hi = np.asarray(ds.aabb[0]), np.asarray(ds.aabb[1])
    ax = [np.linspace(lo[d], hi[d], r) for d in range(3)]
    Z, Y, X = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")  # grid axes are (z, y, x)
    dist = np.sqrt((X - centre[0]) ** 2 + (Y - centre[1]) ** 2 + (Z - centre[2]) ** 2)
    with torch.no_grad():
        g.copy_(torch.from_numpy(np.where(dist < radius, 8.0, -10.0)).float()[None, None])
    run.mkdir()
    (run / "config.json").write_text(json.dumps(config_to_dict(cfg)))
    save_checkpoint(
        run,
        7,
        {
            "model": model.state_dict(),
            "wall_time": 1.5,
            "config": config_to_dict(cfg),
            "scene": {"aabb": np.asarray(ds.aabb).tolist(), "near": ds.near, "far": ds.far},
        },
    )
    return run, data, radius, centre


def test_run_mesh_tsdf_default(ball_run, tmp_path):
    """The default extractor (TSDF of the rendered median depth) on a ball of the GT radius."""
    run, data, radius, centre = ball_run
    out = tmp_path / "tsdf.ply"
    p = _eval("mesh", "--run", str(run), "--res", "48", "--progress", "false", "--out", str(out))
    assert p.returncode == 0, p.stderr
    m = trimesh.load(out, process=False)
    d = np.linalg.norm(m.vertices - centre, axis=1)
    assert abs(d.mean() - radius) < 0.05 * radius
    assert m.visual.kind == "vertex" and len(m.faces) > 100


def test_run_mesh_geometry_psnr(ball_run):
    run, data, radius, centre = ball_run
    p = _eval("mesh", "--run", str(run), "--method", "mc", "--res", "48", "--progress", "false")
    assert p.returncode == 0, p.stderr
    m = trimesh.load(run / "mesh.ply", process=False)
    d = np.linalg.norm(m.vertices - centre, axis=1)
    assert abs(d.mean() - radius) < 0.05 * radius
    assert m.visual.kind == "vertex" and m.volume > 0
    q = _eval("geometry", "--run", str(run), "--n-points", "5000")
    assert q.returncode == 0, q.stderr
    res = json.loads((run / "geometry.json").read_text())
    assert res["chamfer_l1"] < 0.03 * res["gt_diagonal"]
    s = _eval("psnr", "--run", str(run), "--split", "test")
    assert s.returncode == 0, s.stderr
    met = json.loads((run / "eval_test" / "metrics.json").read_text())
    assert met["step"] == 7 and met["wall_time"] == 1.5 and len(met["views"]) == 2
    assert 0 < met["mean"]["psnr"] <= 100
    # the rendered ball has the GT radius: depth inside the mask agrees to ~1% of the diagonal
    assert met["mean"]["depth_mae_rel"] < 0.02
    assert met["versions"]["torch"] == torch_version()
    assert len(list((run / "eval_test").glob("*.png"))) == 2


def torch_version():
    import torch

    return torch.__version__
