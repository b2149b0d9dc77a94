"""``eval mesh`` gives the outer surface a person wants: no inner shells, decimated, and a TSDF
extractor; each against ground truth the code does not produce (analytic spheres)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from datagen.cameras import fibonacci_directions
from eval.flood_fill import fill_interior
from eval.marching_cubes import extract_mesh
from eval.mesh_cleanup import clean_mesh, decimate
from eval.tsdf import fuse_depth_maps
from nerfkit.cameras import look_at_c2w

AABB = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def _shells(x: torch.Tensor) -> torch.Tensor:
    """Two nested dense shells, r in [0.70, 0.78] and [0.35, 0.42], empty elsewhere: what a NeRF
    leaves inside a solid whose interior no camera sees."""
    r = x.norm(dim=-1)
    outer = (r > 0.70) & (r < 0.78)
    inner = (r > 0.35) & (r < 0.42)
    return torch.where(outer | inner, torch.tensor(1e3), torch.tensor(0.0))


def _smooth_shells(x: torch.Tensor) -> torch.Tensor:
    r = x.norm(dim=-1)
    bump = lambda a, b: torch.sigmoid((r - a) / 0.01) * torch.sigmoid((b - r) / 0.01)  # noqa: E731
    return 1e3 * (bump(0.70, 0.78) + bump(0.35, 0.42))


@pytest.mark.parametrize("field", [_shells, _smooth_shells])
def test_nested_shells_extract_to_the_outer_sphere_only(field):
    plain = extract_mesh(field, AABB, res=96, level=500.0, progress=False)
    outer = extract_mesh(field, AABB, res=96, level=500.0, progress=False, fill=True)
    # without the fill: four spheres (both faces of both shells)
    assert len(plain.split(only_watertight=False)) == 4
    parts = outer.split(only_watertight=False)
    assert len(parts) == 1
    area = 4 * math.pi * 0.78**2
    if field is _smooth_shells:  # a binary field gives a staircase, whose area is larger
        assert abs(outer.area - area) / area < 0.02
    assert outer.is_watertight and outer.volume > 0
    r = np.linalg.norm(outer.vertices, axis=1)
    assert abs(r.mean() - 0.78) < 2.0 / 95  # within a voxel


def test_fill_keeps_open_pockets_and_outer_values():
    g = np.zeros((12, 12, 12), np.float32)
    g[2:10, 2:10, 2:10] = 10.0
    g[4:8, 4:8, 4:8] = 0.0  # a closed cavity
    g[5:7, 5:7, 0:3] = 0.0  # a dent from outside, not connected to the cavity
    out = fill_interior(g, 5.0)
    assert (out[4:8, 4:8, 4:8] >= 5.0).all()  # cavity filled
    assert (out[5:7, 5:7, 0:2] == 0.0).all()  # the dent reaches the border: outside
    touched = out != g
    assert not touched[g >= 5.0].any()  # nothing above the level changes
    # no cavity: unchanged
    assert np.array_equal(fill_interior(np.zeros((4, 4, 4), np.float32), 1.0), np.zeros((4, 4, 4)))


def test_decimate_to_target_faces_keeps_the_shape():
    ball = lambda x: 1e3 * torch.sigmoid((0.6 - x.norm(dim=-1)) / 0.01)  # noqa: E731
    m = extract_mesh(ball, AABB, res=96, level=500.0, progress=False)
    assert len(m.faces) > 20_000
    d = decimate(m, 4000)
    assert 3600 <= len(d.faces) <= 4000
    assert d.is_watertight
    assert abs(d.area - m.area) / m.area < 0.01
    r = np.linalg.norm(d.vertices, axis=1)
    assert np.abs(r - 0.6).max() < 0.01
    # normals still outward
    assert d.volume > 0
    assert decimate(d, 10**6) is d
    with pytest.raises(ValueError):
        decimate(d, 0)


def test_clean_drops_small_components_only():
    two = lambda x: (
        1e3
        * (
            torch.sigmoid((0.5 - x.norm(dim=-1)) / 0.01)  # noqa: E731
            + torch.sigmoid((0.06 - (x - torch.tensor([0.8, 0.8, 0.8])).norm(dim=-1)) / 0.01)
        )
    )
    m = extract_mesh(two, AABB, res=96, level=500.0, progress=False)
    assert len(m.split(only_watertight=False)) == 2
    c = clean_mesh(m, min_component_fraction=0.05)
    assert len(c.split(only_watertight=False)) == 1
    assert abs(c.area - 4 * math.pi * 0.25) / (4 * math.pi * 0.25) < 0.02


def sphere_depth_maps(c2w: np.ndarray, size: int, f: float, r: float, centre=(0.0, 0.0, 0.0)):
    """Analytic z-depth of a sphere seen by pinhole cameras (OpenGL axes, pixel centres +0.5)."""
    centre = np.asarray(centre, np.float64)
    v, u = np.mgrid[0:size, 0:size] + 0.5
    d_cam = np.stack([(u - size / 2) / f, -(v - size / 2) / f, -np.ones_like(u)], -1)
    out = []
    for pose in c2w:
        d = d_cam @ pose[:3, :3].T
        o = pose[:3, 3] - centre
        a = (d * d).sum(-1)
        b = 2 * (d * o).sum(-1)
        c = o @ o - r * r
        disc = b * b - 4 * a * c
        t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
        out.append(t)  # t is z-depth: the camera-frame direction has z = -1
    return np.stack(out).astype(np.float32)


def test_tsdf_fusion_of_analytic_sphere_depth_gives_its_radius():
    r, res, size, f = 0.8, 128, 256, 300.0
    centre = np.array([0.1, -0.05, 0.0])
    c2w = look_at_c2w(centre + 3.0 * fibonacci_directions(100), centre)
    depths = sphere_depth_maps(c2w, size, f, r, centre)
    K = np.tile([f, f, size / 2, size / 2], (len(c2w), 1))
    aabb = np.array([[-1.2] * 3, [1.2] * 3])
    voxel = 2.4 / res
    colors = np.broadcast_to(np.array([0.2, 0.6, 0.9], np.float32), (*depths.shape, 3))
    m = fuse_depth_maps(depths, c2w, K, aabb, res, colors=colors)  # truncation: 3 voxels
    rad = np.linalg.norm(m.vertices - centre, axis=1)
    assert abs(rad.mean() - r) < 0.01 * voxel
    assert np.abs(rad - r).max() < 0.5 * voxel
    assert len(m.split(only_watertight=False)) == 1
    c = np.asarray(m.visual.vertex_colors)[:, :3].astype(float) / 255
    assert np.abs(c - [0.2, 0.6, 0.9]).max() < 2 / 255
    # only what the cameras see is fused: from one camera, a cap, not a sphere
    cap = fuse_depth_maps(depths[:1], c2w[:1], K[:1], aabb, res)
    assert 0 < cap.area < 0.6 * m.area
