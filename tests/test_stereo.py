"""Plane-sweep stereo carving of the visual hull (``nerf.fields.stereo``): each op against a naive
or library twin, the cost on an analytic textured plane, and the carving on datagen's concave
``dent`` (which it must open) and convex ``sphere`` (which it must leave alone)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from nerf.fields.stereo import (
    SweepOptions,
    bilinear,
    carved_region,
    consistent_depths,
    photo_cost,
    project,
    smooth_near,
    stereo_hull_sdf,
    view_neighbours,
)
from nerf.render.rays import camera_rays, world_to_pixels


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """c2w (4, 4), OpenGL axes: the camera at ``eye`` looks down its -z at ``target``."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross((0.0, 1.0, 0.0), back)
    right /= np.linalg.norm(right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, np.cross(back, right), back, eye
    return torch.from_numpy(m).float()


def texture(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """A smooth colour pattern on the plane z = 0: ``(..., 3)`` in [0.1, 0.9]."""
    return torch.stack(
        [0.5 + 0.4 * torch.sin(3 * x), 0.5 + 0.4 * torch.cos(2.5 * y), 0.5 + 0.3 * torch.sin(2 * (x + y))], -1
    )


def plane_views(eyes, size=48, focal=50.0):
    """Exact renders of the textured square |x|, |y| < 1.2 on z = 0 (alpha 1 there, 0 outside)."""
    c2w = torch.stack([look_at(e) for e in eyes])
    K = torch.tensor([[focal, focal, size / 2, size / 2]] * len(eyes))
    j, i = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    u, v = i.reshape(-1).float() + 0.5, j.reshape(-1).float() + 0.5
    images = []
    for c in c2w:
        o, d = camera_rays(c, focal, focal, size / 2, size / 2, u, v)
        t = -o[:, 2] / d[:, 2]
        x = o + t[:, None] * d
        on = (x[:, 0].abs() < 1.2) & (x[:, 1].abs() < 1.2) & (t > 0)
        rgb = torch.where(on[:, None], texture(x[:, 0], x[:, 1]), torch.ones(3))
        images.append(torch.cat([rgb, on[:, None].float()], -1).view(size, size, 4))
    return torch.stack(images), c2w, K


def test_view_neighbours_match_a_naive_loop():
    g = torch.Generator().manual_seed(0)
    eyes = torch.randn(12, 3, generator=g)
    c2w = torch.stack([look_at(3 * e / e.norm()) for e in eyes])
    got = view_neighbours(c2w, 4)
    axes = -c2w[:, :3, 2].double()
    for i in range(12):
        angles = [(float(torch.arccos((axes[i] @ axes[j]).clamp(-1, 1))), j) for j in range(12) if j != i]
        assert got[i].tolist() == [j for _, j in sorted(angles)[:4]]
    assert view_neighbours(c2w[:3], 8).shape == (3, 2)  # never more than the other views


def test_project_matches_world_to_pixels():
    g = torch.Generator().manual_seed(1)
    c2w = look_at((1.0, -2.0, 2.5))
    K = torch.tensor([40.0, 45.0, 31.0, 29.0])
    xyz = torch.randn(50, 3, generator=g) * 0.5
    u, v, z = project(xyz, torch.linalg.inv(c2w).expand(50, 4, 4), K.expand(50, 4))
    u2, v2, z2 = world_to_pixels(xyz, c2w, K.tolist())
    torch.testing.assert_close(torch.stack([u, v, z]), torch.stack([u2, v2, z2]), atol=1e-4, rtol=1e-5)


def test_bilinear_matches_grid_sample():
    g = torch.Generator().manual_seed(2)
    images = torch.rand(3, 5, 7, 4, generator=g, dtype=torch.float64)
    view = torch.randint(0, 3, (200,), generator=g)
    u = torch.rand(200, generator=g, dtype=torch.float64) * 9 - 1  # beyond the border too
    v = torch.rand(200, generator=g, dtype=torch.float64) * 7 - 1
    got = bilinear(images, view, u, v)
    for k in range(3):
        m = view == k
        grid = torch.stack([2 * u[m] / 7 - 1, 2 * v[m] / 5 - 1], -1).view(1, 1, -1, 2)
        ref = F.grid_sample(images[k].permute(2, 0, 1)[None], grid, align_corners=False, padding_mode="border")
        torch.testing.assert_close(got[m], ref[0, :, 0].T)


def test_photo_cost_is_least_at_the_true_depth_of_a_textured_plane():
    eyes = [(0.0, 0.0, 3.0), (1.2, 0.0, 2.8), (-1.2, 0.0, 2.8), (0.0, 1.2, 2.8), (0.0, -1.2, 2.8)]
    images, c2w, K = plane_views(eyes)
    w2c = torch.linalg.inv(c2w)
    u = torch.tensor([20.5, 24.5, 28.5])
    v = torch.tensor([22.5, 24.5, 26.5])
    o, d = camera_rays(c2w[0], K[0, 0], K[0, 1], K[0, 2], K[0, 3], u, v)
    t_true = -o[:, 2] / d[:, 2]
    ref = bilinear(images, torch.zeros(3, dtype=torch.long), u, v)[:, :3]
    src = torch.tensor([[1, 2, 3, 4]]).expand(3, 4)
    cost = {
        dt: photo_cost(o + (t_true + dt)[:, None] * d, ref, src, images, w2c, K) for dt in (-0.3, -0.1, 0.0, 0.1, 0.3)
    }
    assert float(cost[0.0].max()) < 0.01
    for dt in (-0.3, -0.1, 0.1, 0.3):
        assert bool((cost[dt] > 10 * cost[0.0] + 0.005).all()), (dt, cost[dt], cost[0.0])
    # a view that shows something else (occluded) is outvoted by the better half
    bad = images.clone()
    bad[4, ..., :3] = torch.rand(bad[4, ..., :3].shape, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(photo_cost(o + t_true[:, None] * d, ref, src, bad, w2c, K), cost[0.0], atol=0.01, rtol=0)
    # fewer than two valid comparisons: no cost
    off = o + t_true[:, None] * d + torch.tensor([20.0, 0.0, 0.0])  # outside every source image
    assert torch.isinf(photo_cost(off, ref, src, images, w2c, K)).all()


def test_consistent_depths_keep_what_the_neighbours_confirm():
    eyes = [(0.0, 0.0, 3.0), (0.8, 0.0, 2.9), (-0.8, 0.0, 2.9)]
    _, c2w, K = plane_views(eyes, size=16, focal=16.0)
    j, i = torch.meshgrid(torch.arange(16), torch.arange(16), indexing="ij")
    depth = torch.zeros(3, 16, 16)
    for k in range(3):
        o, d = camera_rays(c2w[k], K[k, 0], K[k, 1], K[k, 2], K[k, 3], i.reshape(-1) + 0.5, j.reshape(-1) + 0.5)
        depth[k] = (-o[:, 2] / d[:, 2]).view(16, 16)  # the plane's exact z-depth
    wrong = depth.clone()
    wrong[0, 8, 8] += 0.5  # one depth off the plane
    confident = torch.ones(3, 16, 16, dtype=torch.bool)
    nbrs = view_neighbours(c2w, 2)
    opts = SweepOptions(min_consistent=1)
    keep = consistent_depths(wrong, confident, 1, c2w, K, nbrs, voxel=0.05, opts=opts)
    assert not keep[0, 8, 8]
    assert keep[0, 4:12, 4:12].sum() == 63  # every other central pixel is confirmed


def test_carved_region_opens_from_outside_only():
    res = 12
    outside = torch.ones(res, res, res, dtype=torch.bool)
    outside[2:10, 2:10, 2:10] = False  # a solid cube
    carved = torch.zeros_like(outside)
    carved[6:10, 4:8, 4:8] = True  # a pit through the cube's top face (z index 9 is its last layer)
    carved[3:5, 3:5, 3:5] = True  # a bubble inside the solid
    got = carved_region(carved.view(-1), outside.view(-1), res, open_voxels=0).view(res, res, res)
    assert got[6:10, 4:8, 4:8].all() and not got[3:5, 3:5, 3:5].any()
    # a one-voxel spike is noise and goes under the opening
    spike = torch.zeros_like(outside)
    spike[5:10, 6, 6] = True
    assert not carved_region(spike.view(-1), outside.view(-1), res, open_voxels=1).any()


def test_smooth_near_blurs_only_near_the_carved_vertices():
    from scipy.ndimage import gaussian_filter

    g = torch.Generator().manual_seed(4)
    sdf = torch.randn(16, 16, 16, generator=g)
    carved = torch.zeros(16, 16, 16, dtype=torch.bool)
    carved[2, 2, 2] = True
    got = smooth_near(sdf, carved, 1.0, reach=2)
    blurred = torch.from_numpy(gaussian_filter(sdf.numpy(), 1.0))
    torch.testing.assert_close(got[2, 2, 2], blurred[2, 2, 2])
    torch.testing.assert_close(got[2, 2, 4], blurred[2, 2, 4])  # within reach
    torch.testing.assert_close(got[8:, 8:, 8:], sdf[8:, 8:, 8:], rtol=0, atol=0)  # far: unchanged
    assert smooth_near(sdf, torch.zeros_like(carved), 1.0) is sdf


@pytest.fixture(scope="module")
def preset_views(tmp_path_factory):
    from _badinput_util import run_cli

    from datagen.dataset import load_dataset

    def make(name: str):
        out = tmp_path_factory.mktemp(name) / "data"
        args = ["--preset", name, "--size", "64", "--views", "60", "--val-views", "1", "--test-views", "1"]
        p = run_cli("datagen", "make-scene", *args, "--supersample", "2", "--quiet", "--out", out)
        assert p.returncode == 0, p.stderr
        ds = load_dataset(out, splits=("train",))
        f = ds.splits["train"]
        K = torch.from_numpy(np.stack([f.fx, f.fy, f.cx, f.cy], -1)).float()
        to_world = np.asarray(json.loads((out / "scene.json").read_text())["normalization"]["source_to_world"])
        rgba, c2w = torch.from_numpy(f.images).float(), torch.from_numpy(f.c2w).float()
        return out, rgba, c2w, K, torch.tensor(ds.aabb).float(), to_world

    return make


def _axis_surface(sdf: torch.Tensor, aabb: torch.Tensor, x=0.0, y=0.0) -> float:
    """World z of the first inside vertex from the top on the column nearest (x, y)."""
    res = sdf.shape[0]
    ix = int(round(float((x - aabb[0, 0]) / (aabb[1, 0] - aabb[0, 0]) * (res - 1))))
    iy = int(round(float((y - aabb[0, 1]) / (aabb[1, 1] - aabb[0, 1]) * (res - 1))))
    col = sdf[:, iy, ix].flip(0)
    k = int(torch.nonzero(col < 0)[0])
    return float(aabb[1, 2] - k * (aabb[1, 2] - aabb[0, 2]) / (res - 1))


def _dent_geometry(to_world):
    """The dent's bottom on its axis in world z, and the axis's world (x, y) (datagen.presets.dent)."""
    s = float(np.linalg.norm(to_world[:3, 0]))  # source units to world
    centre = to_world[:3, 3]
    return centre[2] + s * 0.40, centre[:2]


@pytest.mark.stress
def test_stereo_opens_the_dent_that_no_silhouette_shows(preset_views):
    from nerf.fields.hull import visual_hull_sdf

    _, rgba, c2w, K, aabb, to_world = preset_views("dent")
    res = 96
    hull = visual_hull_sdf(c2w, K, rgba[..., 3], aabb, res)
    sdf, facts = stereo_hull_sdf(rgba, c2w, K, aabb, res)
    z_true, xy = _dent_geometry(to_world)
    z_hull, z_carved = _axis_surface(hull, aabb, *xy), _axis_surface(sdf, aabb, *xy)
    assert z_hull > z_true + 0.08  # the hull fills the dent
    assert (z_hull - z_carved) >= 0.6 * (z_hull - z_true), (z_hull, z_carved, z_true, facts)
    assert z_carved > z_true - 0.05  # not through the dent's bottom


@pytest.mark.stress
def test_stereo_leaves_a_convex_shape_alone(preset_views):
    _, rgba, c2w, K, aabb, _ = preset_views("sphere")
    sdf, facts = stereo_hull_sdf(rgba, c2w, K, aabb, 64)
    assert facts["carved_vertices"] <= 0.005 * facts["hull_vertices"], facts


@pytest.mark.stress
def test_trained_briefly_the_surface_stays_in_the_dent(preset_views, tmp_path):
    """Issue 22's test: ``nerf train --stereo-carve true`` on the dent, 60 steps: the surface on
    the dent's axis lies at least half-way from the hull into the dent (without: at the hull)."""
    from _badinput_util import run_cli

    from nerf.train.checkpoint import load_run

    data, rgba, c2w, K, aabb, to_world = preset_views("dent")
    z_true, xy = _dent_geometry(to_world)
    found = {}
    for carve in ("true", "false"):
        run = tmp_path / carve
        args = ["--iters", "60", "--res-density", "96", "--stereo-carve", carve, "--threads", "2"]
        p = run_cli("nerf", "train", "--data", data, "--out", run, "--val-every", "0", *args)
        assert p.returncode == 0, p.stderr
        assert ("stereo carved" in p.stderr) == (carve == "true"), p.stderr
        fine = load_run(run).model.fine
        found[carve] = _axis_surface(fine.distance_grid.detach()[0, 0], aabb, *xy)
    z_hull = found["false"]
    assert z_hull > z_true + 0.08, found  # the hull's lid stays without carving
    assert (z_hull - found["true"]) >= 0.5 * (z_hull - z_true), (found, z_true)
