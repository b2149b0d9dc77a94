"""``eval geometry --points``: point clouds scored against a GT mesh, with analytic cases
(the GT's own samples; samples moved by delta along the normals) and Open3D's point-cloud
distance as the independent reference; the file formats; bad input as one error line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from _badinput_util import assert_user_error, run_cli, run_main, snapshot

from eval.geometry import compare_points, sample_surface
from eval.points import load_points

N = 20_000


def _sphere(radius=1.0):
    return trimesh.creation.icosphere(subdivisions=4, radius=radius)


def _cube():
    return trimesh.creation.box(extents=(2.0, 2.0, 2.0))


def test_gt_samples_score_perfectly():
    gt = _sphere()
    pts, nrm = sample_surface(gt, N, seed=5)
    r = compare_points(pts, None, gt, n_points=N, seed=5)
    assert r["accuracy"] == 0.0 and r["completeness"] == 0.0 and r["chamfer_l1"] == 0.0
    assert r["fscore"] == 1.0 and all(t["fscore"] == 1.0 for t in r["thresholds"])
    assert r["normal_consistency"] is None and r["n_cloud_points"] == N
    assert compare_points(pts, nrm, gt, n_points=N, seed=5)["normal_consistency"] == pytest.approx(1.0)
    # independent samples of the same surface: the mean nearest-neighbour distance of a uniform
    # (Poisson) set of density rho on a surface, 1 / (2 sqrt(rho)), and no point beyond 0.5% of the diagonal
    other, _ = sample_surface(gt, 4 * N, seed=9)
    r = compare_points(other, None, gt, n_points=4 * N, seed=1)
    spacing = 0.5 / np.sqrt(4 * N / gt.area)
    assert r["accuracy"] == pytest.approx(spacing, rel=0.03) and r["completeness"] == pytest.approx(spacing, rel=0.03)
    assert all(t["fscore"] > 0.99 for t in r["thresholds"])


@pytest.mark.parametrize("delta", [0.02, 0.05])
def test_cube_samples_moved_along_normals(delta):
    """The GT's own samples moved out by delta along their face normals: every distance both ways
    is exactly delta (the cube is convex), so F = 1 above delta and 0 below."""
    gt = _cube()
    pts, nrm = sample_surface(gt, N, seed=0)
    taus = [0.5 * delta, 0.9 * delta, 1.1 * delta, 3 * delta]
    r = compare_points(pts + delta * nrm, nrm, gt, n_points=N, seed=0, taus=taus, tau=1.1 * delta)
    assert r["accuracy"] == pytest.approx(delta, rel=1e-9)
    assert r["completeness"] == pytest.approx(delta, rel=1e-9)
    assert r["chamfer_l2"] == pytest.approx(delta**2, rel=1e-9)
    assert [t["fscore"] for t in r["thresholds"]] == [0.0, 0.0, 1.0, 1.0]
    assert r["fscore"] == 1.0 and r["normal_consistency"] == pytest.approx(1.0)


def test_sphere_shell_against_open3d():
    """Independent samples of the unit sphere pushed out to radius 1 + delta: accuracy and
    completeness ~ delta (sampling noise), and both equal Open3D's point-cloud distances."""
    import open3d as o3d

    delta, gt = 0.03, _sphere()
    pts, nrm = sample_surface(gt, N, seed=3)
    cloud = pts + delta * nrm
    r = compare_points(cloud, None, gt, n_points=N, seed=0, taus=[0.5 * delta, 2 * delta])
    assert r["accuracy"] == pytest.approx(delta, abs=0.004)
    assert r["completeness"] == pytest.approx(delta, abs=0.004)
    assert [t["fscore"] for t in r["thresholds"]][0] < 0.05 and r["thresholds"][1]["fscore"] > 0.99
    gp, _ = sample_surface(gt, N, seed=0)

    def pc(a):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))

    d_pg = np.asarray(pc(cloud).compute_point_cloud_distance(pc(gp)))
    d_gp = np.asarray(pc(gp).compute_point_cloud_distance(pc(cloud)))
    assert r["accuracy"] == pytest.approx(d_pg.mean(), rel=1e-9)
    assert r["completeness"] == pytest.approx(d_gp.mean(), rel=1e-9)
    t = 2 * delta
    p, q = np.mean(d_pg < t), np.mean(d_gp < t)
    assert r["thresholds"][1]["fscore"] == pytest.approx(2 * p * q / (p + q), rel=1e-9)


def test_subsample_caps_accuracy_points():
    gt = _sphere()
    pts, _ = sample_surface(gt, 3 * N, seed=2)
    r = compare_points(pts, None, gt, n_points=N, seed=0, return_samples=True)
    assert r["n_pred_used"] == N and r["n_cloud_points"] == 3 * N and r["n_gt_used"] == N
    used = r["samples"][0]
    rows = {tuple(x) for x in pts}
    assert len({tuple(x) for x in used}) == N and all(tuple(x) in rows for x in used)  # distinct cloud points
    # distances to N GT samples: their nearest-neighbour spacing 1 / (2 sqrt(rho))
    assert r["accuracy"] == pytest.approx(0.5 / np.sqrt(N / gt.area), rel=0.05)
    again = compare_points(pts, None, gt, n_points=N, seed=0, return_samples=True)["samples"][0]
    other = compare_points(pts, None, gt, n_points=N, seed=1, return_samples=True)["samples"][0]
    assert np.array_equal(again, used) and not np.array_equal(other, used)


# ----------------------------------------------------------------------------- file formats


def _write_ply(path: Path, columns: dict[str, np.ndarray], binary: bool = True) -> None:
    """A vertex-only PLY written by hand: float32 properties in the order given."""
    n = len(next(iter(columns.values())))
    fmt = "binary_little_endian" if binary else "ascii"
    head = f"ply\nformat {fmt} 1.0\nelement vertex {n}\n"
    head += "".join(f"property float {k}\n" for k in columns) + "end_header\n"
    data = np.stack([np.asarray(v, np.float32) for v in columns.values()], -1)
    if binary:
        path.write_bytes(head.encode() + data.astype("<f4").tobytes())
    else:
        path.write_text(head + "\n".join(" ".join(repr(float(x)) for x in row) for row in data) + "\n")


def _gaussian_splat_ply(path: Path, pts: np.ndarray) -> None:
    """The vertex layout of a 3D Gaussian splatting ``point_cloud.ply`` (normals written as 0)."""
    n = len(pts)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], **{k: np.zeros(n) for k in ("nx", "ny", "nz")}}
    cols.update({f"f_dc_{i}": np.full(n, 0.5) for i in range(3)})
    cols.update({f"f_rest_{i}": np.zeros(n) for i in range(45)})
    cols.update(opacity=np.ones(n), **{f"scale_{i}": np.full(n, -4.0) for i in range(3)})
    cols.update(**{f"rot_{i}": np.full(n, float(i == 0)) for i in range(4)})
    _write_ply(path, cols)


def test_load_formats(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32).astype(np.float64)
    nrm = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    _gaussian_splat_ply(tmp_path / "gs.ply", pts)
    p, n = load_points(tmp_path / "gs.ply")
    assert np.array_equal(p, pts) and n is None  # all-zero normals: none
    _write_ply(tmp_path / "n.ply", {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "nx": 2 * nrm[:, 0],
                                    "ny": 2 * nrm[:, 1], "nz": 2 * nrm[:, 2]}, binary=False)  # fmt: skip
    p, n = load_points(tmp_path / "n.ply")
    assert np.array_equal(p, pts) and np.allclose(n, nrm, atol=1e-6)
    trimesh.PointCloud(pts, colors=rng.integers(0, 255, (50, 4))).export(tmp_path / "c.ply")
    assert np.allclose(load_points(tmp_path / "c.ply")[0], pts)
    np.save(tmp_path / "p.npy", pts)
    assert np.array_equal(load_points(tmp_path / "p.npy")[0], pts)
    np.savetxt(tmp_path / "p.xyz", np.concatenate([pts, rng.integers(0, 255, (50, 3))], 1))  # x y z r g b
    assert np.allclose(load_points(tmp_path / "p.xyz")[0], pts)


# ----------------------------------------------------------------------------- the command


def test_geometry_points_cli(tmp_path):
    gt = _sphere()
    gt.export(tmp_path / "gt.ply")
    pts, _ = sample_surface(gt, 5000, seed=0)
    _gaussian_splat_ply(tmp_path / "point_cloud.ply", pts)
    p = run_main(
        "eval", "geometry", "--points", tmp_path / "point_cloud.ply", "--gt", tmp_path / "gt.ply",
        "--n-points", "5000", "--out", tmp_path / "o",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    res = json.loads((tmp_path / "o" / "geometry.json").read_text())
    # float32 coordinates of the GT's own samples (seed 0): distances ~1e-7
    assert res["fscore"] == 1.0 and res["accuracy"] < 1e-6 and res["normal_consistency"] is None
    assert res["pred_points"] == str(tmp_path / "point_cloud.ply") and "pred_mesh" not in res
    assert (tmp_path / "o" / "geometry.png").stat().st_size > 1000
    assert "no normals" in p.stderr and "normal consistency n/a" in p.stdout


def _bad_files(tmp: Path) -> dict[str, tuple[Path, str]]:
    _write_ply(tmp / "empty.ply", {"x": [], "y": [], "z": []}, binary=False)
    _write_ply(tmp / "nan.ply", {"x": [0.0, np.nan], "y": [0.0, 1.0], "z": [0.0, 2.0]}, binary=False)
    (tmp / "junk.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty")
    np.save(tmp / "flat.npy", np.zeros((4, 2)))
    (tmp / "two.xyz").write_text("1 2\n3 4\n")
    return {
        "empty": (tmp / "empty.ply", "no points"),
        "nan": (tmp / "nan.ply", "1 of 2 points have NaN"),
        "junk": (tmp / "junk.ply", "cannot load PLY"),
        "flat": (tmp / "flat.npy", "expected numbers of shape (n, 3)"),
        "two": (tmp / "two.xyz", "expected x y z"),
        "missing": (tmp / "nope.ply", "not found"),
    }


@pytest.mark.parametrize("case", ["empty", "nan", "junk", "flat", "two", "missing"])
def test_geometry_points_bad_input(tmp_path, case):
    _sphere().export(tmp_path / "gt.ply")
    path, needle = _bad_files(tmp_path)[case]
    before = snapshot(tmp_path)
    p = run_main("eval", "geometry", "--points", path, "--gt", tmp_path / "gt.ply", "--out", tmp_path / "o")
    assert_user_error(p, str(path), needle)
    assert len(p.stderr.strip().splitlines()) == 1
    assert snapshot(tmp_path) == before


def test_geometry_points_exclusive_with_mesh(tmp_path):
    _sphere().export(tmp_path / "gt.ply")
    np.save(tmp_path / "p.npy", np.zeros((3, 3)))
    p = run_cli("eval", "geometry", "--points", tmp_path / "p.npy", "--mesh", tmp_path / "gt.ply", "--gt",
                tmp_path / "gt.ply")  # fmt: skip
    assert_user_error(p, "--points")
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "geometry.json").exists()
