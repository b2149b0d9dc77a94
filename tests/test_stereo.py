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
    _harmonic_inverse_depth,
    better_half,
    bilinear,
    carved_region,
    consistent_depths,
    fill_ambiguous,
    ncc_cost,
    patch_cost,
    patch_offsets,
    photo_cost,
    project,
    refine_minimum,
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


def fine_texture(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """A pattern that varies within a few pixels (a smooth one is a linear ramp to a small
    patch, which correlates with itself shifted)."""
    g = 0.5 + 0.2 * torch.sin(17 * x) * torch.cos(13 * y) + 0.2 * torch.sin(11 * (x + y))
    return torch.stack([g, g, g], -1)


def plane_views(eyes, size=48, focal=50.0, pattern=texture):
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
        rgb = torch.where(on[:, None], pattern(x[:, 0], x[:, 1]), torch.ones(3))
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


def test_better_half_matches_a_naive_loop():
    g = torch.Generator().manual_seed(8)
    err = torch.rand(60, 6, generator=g, dtype=torch.float64)
    valid = torch.rand(60, 6, generator=g) > 0.4
    for n_best in (0, 2):
        got = better_half(err, valid, n_best)
        for i in range(60):
            ok = sorted(float(e) for e, v in zip(err[i], valid[i]) if v)
            if len(ok) < 2:
                assert torch.isinf(got[i])
                continue
            m = (len(ok) + 1) // 2 if n_best == 0 else min(n_best, len(ok))
            assert float(got[i]) == pytest.approx(sum(ok[:m]) / m, rel=1e-12)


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

    def make(name: str, views: int = 60):
        out = tmp_path_factory.mktemp(name) / "data"
        args = ["--preset", name, "--size", "64", "--views", str(views), "--val-views", "1", "--test-views", "1"]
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


def test_ncc_cost_against_numpy_corrcoef():
    g = torch.Generator().manual_seed(5)
    a, b = torch.rand(40, 9, generator=g, dtype=torch.float64), torch.rand(40, 9, generator=g, dtype=torch.float64)
    ref = torch.tensor([1.0 - np.corrcoef(x, y)[0, 1] for x, y in zip(a.numpy(), b.numpy())], dtype=torch.float64)
    torch.testing.assert_close(ncc_cost(a, b), ref)
    torch.testing.assert_close(ncc_cost(a, 0.3 * a + 0.2), torch.zeros(40, dtype=torch.float64))  # gain, offset
    torch.testing.assert_close(ncc_cost(a, -a), torch.full((40,), 2.0, dtype=torch.float64))
    flat = torch.full((40, 9), 0.5, dtype=torch.float64)
    assert (ncc_cost(a, flat) == 1.0).all() and (ncc_cost(flat, flat) == 1.0).all()  # a flat patch tells nothing


def test_refine_minimum_finds_a_parabola_vertex():
    t = torch.linspace(0.0, 1.0, 11).expand(3, 11)
    vertex = torch.tensor([0.43, 0.71, 0.05])
    cost = (t - vertex[:, None]) ** 2
    best = cost.argmin(-1)
    got = refine_minimum(t, cost, best)
    torch.testing.assert_close(got[:2], vertex[:2])
    # at the first candidate there is no left neighbour: the candidate itself
    cost[2, 0] = -1.0
    assert float(refine_minimum(t, cost, cost.argmin(-1))[2]) == 0.0
    # an infinite neighbour (outside the hull): the candidate itself
    cost = (t - 0.43) ** 2
    cost[:, 5] = float("inf")
    torch.testing.assert_close(refine_minimum(t, cost, cost.argmin(-1)), torch.full((3,), 0.4))


def test_patch_cost_is_least_at_the_true_depth_of_a_textured_plane():
    eyes = [(0.0, 0.0, 3.0), (1.2, 0.0, 2.8), (-1.2, 0.0, 2.8), (0.0, 1.2, 2.8), (0.0, -1.2, 2.8)]
    images, c2w, K = plane_views(eyes, pattern=fine_texture)
    grey = torch.stack([images[..., :3].mean(-1), images[..., 3]], -1)
    w2c = torch.linalg.inv(c2w)
    offs = patch_offsets(1) * 2.0
    u = torch.tensor([20.5, 24.5, 28.5])[:, None] + offs[:, 0]
    v = torch.tensor([22.5, 24.5, 26.5])[:, None] + offs[:, 1]
    o, d = camera_rays(c2w[0], K[0, 0], K[0, 1], K[0, 2], K[0, 3], u, v)  # (3, 9, 3)
    t_true = -o[:, 4, 2] / d[:, 4, 2]  # the centre's z-depth: the patch is fronto-parallel to view 0
    ref = bilinear(grey, torch.zeros_like(u, dtype=torch.long), u, v)[..., 0]
    src = torch.tensor([[1, 2, 3, 4]]).expand(3, 4)
    cost = {dt: patch_cost(o + (t_true + dt)[:, None, None] * d, ref, src, grey, w2c, K) for dt in (-0.3, 0.0, 0.3)}
    assert float(cost[0.0].max()) < 0.05, cost
    for dt in (-0.3, 0.3):
        assert bool((cost[dt] > cost[0.0] + 0.2).all()), (dt, cost[dt], cost[0.0])
    off = o + t_true[:, None, None] * d + torch.tensor([20.0, 0.0, 0.0])  # outside every source image
    assert torch.isinf(patch_cost(off, ref, src, grey, w2c, K)).all()


def _plane_depth_map(c2w, K, size, plane_z=0.0):
    """The exact z-depth ``(size, size)`` of the plane ``z = plane_z`` in the view ``c2w``."""
    j, i = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    o, d = camera_rays(c2w, K[0], K[1], K[2], K[3], i.reshape(-1) + 0.5, j.reshape(-1) + 0.5)
    return ((plane_z - o[:, 2]) / d[:, 2]).view(size, size).double()


def test_fill_ambiguous_recovers_a_plane_from_its_edges():
    """A tilted plane's ambiguous inside is given the plane through its confident edge; a span
    that excludes the plane, or edges on no plane, fill nothing."""
    c2w, K, size = look_at((0.9, -0.6, 2.5)), torch.tensor([30.0, 30.0, 12.0, 12.0]), 24
    depth = _plane_depth_map(c2w, K, size)[None]
    inner = torch.zeros(1, size, size, dtype=torch.bool)
    inner[0, 6:18, 5:19] = True
    edge = torch.zeros_like(inner)
    edge[0, 4:20, 3:21] = True
    edge &= ~inner
    lo, hi = depth - 1.0, depth + 1.0
    got, filled = fill_ambiguous(torch.where(edge, depth, 0), edge, inner, lo, hi, tol=0.01)
    assert filled.equal(inner)
    torch.testing.assert_close(got[inner], depth[inner], atol=1e-6, rtol=0)
    # the images allow only depths nearer than the plane: nothing is filled
    _, filled = fill_ambiguous(torch.where(edge, depth, 0), edge, inner, lo, depth - 0.1, tol=0.01, harmonic=False)
    assert not filled.any()
    # edges at random depths lie on no plane: without the harmonic fallback nothing is filled
    noisy = depth + torch.rand(depth.shape, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    _, filled = fill_ambiguous(torch.where(edge, noisy, 0), edge, inner, lo - 2, hi + 2, tol=0.01, harmonic=False)
    assert not filled.any()
    # no anchor near the region: nothing is filled
    _, filled = fill_ambiguous(depth, torch.zeros_like(edge), inner, lo, hi, tol=0.01)
    assert not filled.any()


def test_harmonic_inverse_depth_matches_jacobi_iterations():
    g = torch.Generator().manual_seed(7)
    mask = np.zeros((9, 11), dtype=bool)
    mask[2:7, 3:9] = True
    mask[4, 8] = False  # an anchor inside the region's box
    anchor = np.zeros_like(mask)
    anchor[1, 3:9], anchor[7, 3:6], anchor[4, 8] = True, True, True  # two sides and a point
    t = 2.0 + torch.rand(mask.shape, generator=g, dtype=torch.float64).numpy()
    got = _harmonic_inverse_depth(mask, anchor, t)
    x = np.where(anchor, 1.0 / t, 0.0)
    for _ in range(5000):  # Jacobi: each region pixel the mean of its neighbours in the region or anchors
        p = np.pad(x, 1)
        known = np.pad(mask | anchor, 1)
        s = sum(np.roll(np.roll(p, dy, 0), dx, 1) for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)))
        n = sum(np.roll(np.roll(known, dy, 0), dx, 1) for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)))
        x = np.where(mask, (s / np.maximum(n, 1))[1:-1, 1:-1], x)
    np.testing.assert_allclose(got, x[mask], rtol=1e-6)


@pytest.mark.stress
def test_stereo_opens_the_cup_down_to_its_flat_bottom(preset_views):
    """The plain cup's inside bottom is one colour, the same from every depth in front of it:
    only the plane through its confident edge (the crease where it meets the wall) places it
    (100 views: with 60 at 64 px too little of the crease is confident, and nothing is filled)."""
    from nerf.fields.hull import visual_hull_sdf

    _, rgba, c2w, K, aabb, to_world = preset_views("cup", views=100)
    res = 96
    voxel = float((aabb[1] - aabb[0]).max()) / (res - 1)
    hull = visual_hull_sdf(c2w, K, rgba[..., 3], aabb, res)
    found = {
        fill: stereo_hull_sdf(rgba, c2w, K, aabb, res, SweepOptions(fill_ambiguous=fill)) for fill in (True, False)
    }
    for r in (0.0, 0.25):  # on the axis and half-way to the inside wall (radius 0.44)
        bottom = to_world @ np.array([r, 0.0, 0.08, 1.0])  # datagen.presets.cup: the inside bottom
        rim = to_world @ np.array([r, 0.0, 0.9, 1.0])
        z_hull = _axis_surface(hull, aabb, bottom[0], bottom[1])
        assert z_hull > rim[2] - 2 * voxel  # the hull's lid
        z_fill = _axis_surface(found[True][0], aabb, bottom[0], bottom[1])
        assert abs(z_fill - bottom[2]) <= 2 * voxel, (r, z_fill, bottom[2], found[True][1])
        if r == 0.0:  # without the fill, the photo hull's cone of solid stands over the bottom
            z_no_fill = _axis_surface(found[False][0], aabb, bottom[0], bottom[1])
            assert z_no_fill > z_fill + 0.25 * (z_hull - bottom[2]), (z_no_fill, z_fill)
