"""Marching cubes on analytic density fields (spheres with known area and normals): eval.marching_cubes."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from _eval_fields import AABB, CENTRE, R, SphereField, sphere_mesh

from eval.marching_cubes import default_level, density_grid, extract_mesh, marching_cubes_grid


def test_sphere_area_watertight_outward_world():
    m, _ = sphere_mesh()
    assert abs(m.area - 4 * math.pi * R**2) / (4 * math.pi * R**2) < 0.02
    assert m.is_watertight
    assert m.volume > 0
    assert abs(m.volume - 4 / 3 * math.pi * R**3) / (4 / 3 * math.pi * R**3) < 0.03
    rel = m.vertices - np.array(CENTRE)
    assert np.mean(np.sum(m.face_normals * (m.triangles_center - CENTRE), 1)) > 0
    assert np.mean(np.sum(m.vertex_normals * rel, 1)) > 0
    # world coordinates: vertices lie on the off-origin sphere (voxel = 2/63)
    assert np.abs(np.linalg.norm(rel, axis=1) - R).max() < 0.5 * 2 / 63
    assert np.allclose(m.vertices.mean(0), CENTRE, atol=0.01)


def test_default_level_is_ln2_over_voxel():
    res = 48
    voxel = 2.0 / (res - 1)
    assert default_level(AABB, res) == pytest.approx(math.log(2) / voxel)
    lvl = default_level(AABB, res)
    f = SphereField(peak=lvl, width=0.05, profile="exp")  # crosses lvl exactly at d == R
    m = extract_mesh(f.density, AABB, res=res, progress=False)
    d = np.linalg.norm(m.vertices - np.array(CENTRE), axis=1)
    assert abs(d.mean() - R) < 0.01
    # a different level moves the surface: at peak*e the crossing is at R - width
    m2 = extract_mesh(f.density, AABB, res=res, level=lvl * math.e, progress=False)
    d2 = np.linalg.norm(m2.vertices - np.array(CENTRE), axis=1)
    assert abs(d2.mean() - (R - 0.05)) < 0.01


def test_pad_closes_surface_at_box():
    box = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 0.3]])  # cuts the ball at z = 0.3
    f = SphereField()
    closed = extract_mesh(f.density, box, res=48, level=500.0, progress=False)
    assert closed.is_watertight and closed.volume > 0
    assert closed.vertices[:, 2].max() <= 0.3 + 2 * 1.3 / 47
    opened = extract_mesh(f.density, box, res=48, level=500.0, pad=False, progress=False)
    assert not opened.is_watertight


def test_nan_density_is_zero_with_warning():
    f = SphereField()

    def dens(x):
        s = f.density(x)
        s[x[:, 0] < -0.8] = float("nan")  # outside the ball: the surface is unaffected
        return s

    with pytest.warns(RuntimeWarning, match="NaN"):
        m = extract_mesh(dens, AABB, res=40, level=500.0, progress=False)
    assert m.is_watertight
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        extract_mesh(f.density, AABB, res=24, level=500.0, progress=False)  # no warning


@pytest.mark.parametrize(
    "fn, level",
    [
        (lambda x: torch.zeros(len(x)), None),  # empty
        (lambda x: torch.full((len(x),), 7.0), None),  # constant
        (lambda x: torch.full((len(x),), 7.0), 3.0),  # constant above level (pad gives 0..7)
        (SphereField().density, 2e3),  # level above max
    ],
)
def test_no_surface_is_user_error(fn, level):
    with pytest.raises(ValueError, match=r"no surface at level .*density range \["):
        extract_mesh(fn, AABB, res=16, level=level, pad=False, progress=False)


def test_level_at_max_is_user_error():
    grid = np.zeros((8, 8, 8), np.float32)
    grid[3:5, 3:5, 3:5] = 10.0
    axes = [np.linspace(0, 1, 8)] * 3
    with pytest.raises(ValueError, match=r"density range \[0, 10\]"):
        marching_cubes_grid(grid, axes, level=10.0)
    assert len(marching_cubes_grid(grid, axes, level=5.0).faces) > 0


def test_bad_density_shape_and_aabb():
    with pytest.raises(ValueError, match=r"shape \(\d+, 3\)"):
        extract_mesh(lambda x: x, AABB, res=8, progress=False)
    with pytest.raises(ValueError, match="aabb"):
        extract_mesh(SphereField().density, [[0, 0, 0], [0, 1, 1]], res=8, progress=False)


class FakeOccupancy:
    """Occupancy grid protocol: cells within the ball's shell are occupied."""

    def __init__(self, aabb, r=16, centre=CENTRE, radius=R):
        self.aabb = torch.tensor(aabb, dtype=torch.float32)
        self.resolution = r
        c = (np.arange(r) + 0.5) / r * 2 - 1
        X, Y, Z = np.meshgrid(c, c, c, indexing="ij")
        d = np.sqrt((X - centre[0]) ** 2 + (Y - centre[1]) ** 2 + (Z - centre[2]) ** 2)
        self.binary = torch.from_numpy(d < radius)


def test_occupancy_skips_empty_cells_same_surface():
    f_full, f_occ = SphereField(), SphereField()
    full = extract_mesh(f_full.density, AABB, res=48, level=500.0, progress=False)
    occ = extract_mesh(f_occ.density, AABB, res=48, level=500.0, occupancy=FakeOccupancy(AABB), progress=False)
    assert f_full.calls == 48**3
    assert f_occ.calls < 0.5 * 48**3
    assert len(occ.faces) == len(full.faces)
    assert np.allclose(np.sort(occ.vertices, 0), np.sort(full.vertices, 0), atol=1e-6)
    # an occupancy grid that misses the ball (no dilation would reach it) gives no surface
    empty = FakeOccupancy(AABB)
    empty.binary = torch.zeros_like(empty.binary)
    with pytest.raises(ValueError, match="no surface"):
        extract_mesh(SphereField().density, AABB, res=24, level=500.0, occupancy=empty, progress=False)


def test_density_grid_chunks_agree():
    f = SphereField()
    g1, _ = density_grid(f.density, AABB, res=20, chunk=1000, progress=False)
    g2, axes = density_grid(f.density, AABB, res=20, chunk=10**6, progress=False)
    assert np.allclose(g1, g2, rtol=1e-5, atol=1e-3)  # batch size may change float rounding
    i, j, k = 3, 11, 17
    p = torch.tensor([[axes[0][i], axes[1][j], axes[2][k]]], dtype=torch.float32)
    assert g1[i, j, k] == pytest.approx(float(f.density(p)[0]), rel=1e-6)
