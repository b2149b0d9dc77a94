"""``nerf.render.march`` (packed samples) against naive per-ray loops and the dense functions of
``nerf.render.volrend``; ``nerf.fields.grid_read`` against ``torch.nn.functional.grid_sample``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from nerf.fields import grid_read
from nerf.fields.occupancy import OccupancyGrid, dilate
from nerf.render.march import (
    PackedSamples,
    accumulate_packed,
    blur_weights_packed,
    exclusive_sum_packed,
    march_rays,
    rank_in_ray,
    render_weights_packed,
    sample_edges_packed,
    step_for_voxel,
)
from nerf.render.volrend import render_weights


def _rays(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    target = torch.rand(n, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8
    d = target - o
    return o, d


def _random_grid(res: int, frac: float, seed: int = 0) -> OccupancyGrid:
    occ = OccupancyGrid(torch.tensor([[-1.0] * 3, [1.0] * 3]), resolution=res)
    g = torch.Generator().manual_seed(seed)
    occ.binary.copy_(torch.rand(res, res, res, generator=g) < frac)
    occ.n_updates += 1
    return occ


def _naive_march(t_near, t_far, step, o, d, occupied, jitter=None):
    """One ray at a time, in Python: the same intervals and sample points as ``march_rays``."""
    rows = []
    for i in range(t_near.shape[0]):
        k = 0
        while True:
            t0 = float(t_near[i]) + k * float(step[i])
            if not t0 < float(t_far[i]):
                break
            t1 = min(t0 + float(step[i]), float(t_far[i]))
            if t1 > t0:
                tm = t0 + 0.5 * (t1 - t0)
                p = o[i] + tm * d[i]
                if occupied is None or bool(occupied(p[None])[0]):
                    rows.append((i, t0, t1, tm))
            k += 1
    return rows


@pytest.mark.parametrize("frac", [1.0, 0.3, 0.0])
def test_march_matches_a_naive_loop(frac):
    o, d = _rays(40)
    occ = _random_grid(8, frac)
    t_near = torch.full((40,), 1.5, dtype=torch.float64) + torch.linspace(0, 0.5, 40, dtype=torch.float64)
    t_far = t_near + torch.linspace(-0.1, 1.5, 40, dtype=torch.float64)  # some rays empty
    step = step_for_voxel(d, 0.05)

    def occupied(p):
        return occ.occupied(p.float())

    s = march_rays(t_near, t_far, step, lambda ri, t: o[ri] + t[:, None] * d[ri], occupied)
    rows = _naive_march(t_near, t_far, step, o, d, occupied)
    assert len(s) == len(rows)
    if rows:
        ref = torch.tensor(rows, dtype=torch.float64)
        assert torch.equal(s.ray_indices, ref[:, 0].long())
        torch.testing.assert_close(s.t_starts, ref[:, 1], atol=1e-12, rtol=0)
        torch.testing.assert_close(s.t_ends, ref[:, 2], atol=1e-12, rtol=0)
        torch.testing.assert_close(s.t_mid, ref[:, 3], atol=1e-12, rtol=0)
    if frac == 0.0:
        assert len(s) == 0


def test_march_samples_are_sorted_and_inside_occupied_cells():
    o, d = _rays(300, seed=3)
    occ = _random_grid(16, 0.2, seed=1)
    t_near = torch.full((300,), 1.0, dtype=torch.float64)
    t_far = torch.full((300,), 5.0, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    s = march_rays(
        t_near,
        t_far,
        step_for_voxel(d, 0.03),
        lambda ri, t: o[ri] + t[:, None] * d[ri],
        lambda p: occ.occupied(p.float()),
        perturb=True,
        generator=g,
    )
    assert len(s) > 1000
    ri = s.ray_indices
    assert bool((ri[1:] >= ri[:-1]).all())
    same = ri[1:] == ri[:-1]
    assert bool((s.t_starts[1:][same] >= s.t_ends[:-1][same] - 1e-12).all())  # sorted, disjoint
    assert bool(((s.t_mid >= s.t_starts) & (s.t_mid <= s.t_ends) & (s.t_starts < s.t_ends)).all())
    pts = o[ri] + s.t_mid[:, None] * d[ri]
    assert bool(occ.occupied(pts.float()).all())


def _packed_example(seed=0, n_rays=7):
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 9, (n_rays,), generator=g)
    counts[2] = 0
    ri = torch.repeat_interleave(torch.arange(n_rays), counts)
    dt = torch.rand(len(ri), generator=g, dtype=torch.float64) * 0.2 + 0.01
    gap = (torch.rand(len(ri), generator=g) < 0.3).double() * 0.3
    t0 = torch.zeros(len(ri), dtype=torch.float64)
    for r in range(n_rays):
        idx = (ri == r).nonzero().squeeze(1)
        t = 1.0
        for i in idx:
            t += float(gap[i])
            t0[i] = t
            t += float(dt[i])
    s = PackedSamples(ri, t0, t0 + dt, t0 + 0.5 * dt, n_rays)
    sigma = torch.rand(len(ri), generator=g, dtype=torch.float64) * 20
    sigma[::5] = 0.0
    return s, sigma, counts


def test_packed_weights_equal_the_dense_ones_per_ray():
    s, sigma, counts = _packed_example()
    w, trans = render_weights_packed(sigma, s)
    rank = rank_in_ray(s.ray_indices, s.n_rays)
    for r in range(s.n_rays):
        m = s.ray_indices == r
        assert int(m.sum()) == int(counts[r])
        assert torch.equal(rank[m], torch.arange(int(counts[r])))
        if m.any():
            wd, td, _ = render_weights(sigma[m], s.t_ends[m] - s.t_starts[m])
            torch.testing.assert_close(w[m], wd, atol=1e-12, rtol=0)
            torch.testing.assert_close(trans[m], td, atol=1e-12, rtol=0)
    opacity = accumulate_packed(w, None, s.ray_indices, s.n_rays)
    assert opacity[2] == 0 and bool((opacity <= 1 + 1e-12).all())
    vals = torch.rand(len(w), 3, dtype=torch.float64)
    acc = accumulate_packed(w, vals, s.ray_indices, s.n_rays)
    for r in range(s.n_rays):
        m = s.ray_indices == r
        torch.testing.assert_close(acc[r], (w[m, None] * vals[m]).sum(0), atol=1e-12, rtol=0)


def test_packed_exclusive_sum_is_exact_after_large_rays():
    """A ray after rays of huge optical thickness keeps its small sums (float64 scan)."""
    ri = torch.tensor([0, 0, 0, 1, 1, 1])
    v = torch.tensor([1e4, 1e4, 1e4, 1e-3, 2e-3, 3e-3])
    ex = exclusive_sum_packed(v, ri, 2)
    torch.testing.assert_close(ex, torch.tensor([0.0, 1e4, 2e4, 0.0, 1e-3, 3e-3]), atol=1e-9, rtol=1e-6)


def test_packed_weights_gradcheck():
    s, sigma, _ = _packed_example(seed=2, n_rays=4)
    sigma = sigma.clamp_min(0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: render_weights_packed(x, s)[0], (sigma,))


def _naive_edges(s, w, ray, n_edges, q_inner):
    """Inverse transform sampling of one ray's piecewise-constant pdf, by a loop."""
    m = (s.ray_indices == ray).nonzero().squeeze(1).tolist()
    bins = [(float(s.t_starts[i]), float(s.t_ends[i]), float(w[i])) for i in m if w[i] > 0]
    total = sum(b[2] for b in bins)
    out = [bins[0][0]]
    for q in q_inner:
        acc = 0.0
        for t0, t1, wi in bins:
            if acc + wi / total > q or (t0, t1, wi) == bins[-1]:
                out.append(t0 + min(max((q - acc) / (wi / total), 0.0), 1.0) * (t1 - t0))
                break
            acc += wi / total
    out.append(bins[-1][1])
    return out


def test_sample_edges_match_a_naive_inverse_cdf():
    s, sigma, counts = _packed_example(seed=4, n_rays=9)
    w, _ = render_weights_packed(sigma, s)
    w = torch.where(w > 1e-3, w, torch.zeros_like(w))
    has = accumulate_packed(w, None, s.ray_indices, s.n_rays) > 0
    rays = has.nonzero().squeeze(1)
    n_edges = 9
    edges = sample_edges_packed(s, w, rays, n_edges, deterministic=True)
    assert edges.shape == (len(rays), n_edges)
    q = [k / (n_edges - 1) for k in range(1, n_edges - 1)]
    for j, r in enumerate(rays.tolist()):
        ref = _naive_edges(s, w, r, n_edges, q)
        np.testing.assert_allclose(edges[j].numpy(), ref, atol=1e-9)
    # jittered: still sorted, with the same end points (the support of the pdf)
    g = torch.Generator().manual_seed(0)
    e = sample_edges_packed(s, w, rays, n_edges, deterministic=False, generator=g)
    assert bool((e[:, 1:] >= e[:, :-1]).all())
    assert torch.equal(e[:, 0], edges[:, 0]) and torch.equal(e[:, -1], edges[:, -1])


def test_sample_edges_rejects_rays_without_weight():
    s, sigma, counts = _packed_example()
    w = torch.zeros(len(s), dtype=torch.float64)
    with pytest.raises(ValueError, match="no positive weight"):
        sample_edges_packed(s, w, torch.tensor([0]), 5, deterministic=True)
    with pytest.raises(ValueError, match="n_edges"):
        sample_edges_packed(s, w, torch.tensor([0]), 1, deterministic=True)


def test_blur_weights_match_mipnerf_per_ray():
    """Packed blur against a per-ray loop of mip-NeRF's formula (0.5 (max(w[k-1], w[k]) +
    max(w[k], w[k+1])), no neighbour across a ray's ends), with one-sample and empty rays."""
    g = torch.Generator().manual_seed(3)
    counts = [5, 1, 0, 7, 2]
    ri = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    w = torch.rand(len(ri), generator=g, dtype=torch.float64)
    w[torch.rand(len(ri), generator=g) < 0.3] = 0.0
    got = blur_weights_packed(w, ri)
    ref, i = [], 0
    for c in counts:
        row = w[i : i + c].tolist()
        for k in range(c):
            left = max(row[k - 1], row[k]) if k > 0 else row[k]
            right = max(row[k], row[k + 1]) if k + 1 < c else row[k]
            ref.append(0.5 * (left + right))
        i += c
    torch.testing.assert_close(got, torch.tensor(ref, dtype=torch.float64), atol=0, rtol=0)
    # a lone spike spreads half its mass into each neighbour of its own ray only
    spike = torch.zeros(6, dtype=torch.float64)
    spike[2] = 1.0
    ri2 = torch.tensor([0, 0, 0, 0, 1, 1])
    assert blur_weights_packed(spike, ri2).tolist() == [0.0, 0.5, 1.0, 0.5, 0.0, 0.0]
    spike = torch.zeros(6, dtype=torch.float64)
    spike[3] = 1.0
    assert blur_weights_packed(spike, ri2).tolist() == [0.0, 0.0, 0.5, 1.0, 0.0, 0.0]


def test_dilate_grows_by_one_cell():
    b = torch.zeros(7, 7, 7, dtype=torch.bool)
    b[3, 3, 3] = True
    d = dilate(b)
    assert int(d.sum()) == 27 and bool(d[2:5, 2:5, 2:5].all())
    b[0, 0, 0] = True  # at the border
    assert int(dilate(b)[:2, :2, :2].sum()) == 8


def test_occupied_box_bounds_every_occupied_cell():
    occ = _random_grid(10, 0.0)
    occ.binary[2, 5, 7] = True
    occ.binary[4, 1, 8] = True
    occ.n_updates += 1
    box = occ.occupied_box()
    cs = 0.2
    torch.testing.assert_close(
        box, torch.tensor([[-1 + 2 * cs, -1 + 1 * cs, -1 + 7 * cs], [-1 + 5 * cs, -1 + 6 * cs, -1 + 9 * cs]])
    )
    occ.binary.fill_(True)
    occ.n_updates += 1
    torch.testing.assert_close(occ.occupied_box(), occ.aabb)


@pytest.mark.parametrize("shape", [(1, 1, 9, 7, 5), (1, 6, 4, 5, 6), (1, 3, 2, 2, 2)])
@pytest.mark.parametrize("split", [1, 3])
def test_grid_read_equals_grid_sample(shape, split):
    g = torch.Generator().manual_seed(0)
    grid = torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True)
    x = torch.rand(7001, 3, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some outside: border
    ref = (
        F.grid_sample(grid, x.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border", align_corners=True)
        .view(shape[1], -1)
        .t()
    )
    (g_ref,) = torch.autograd.grad((ref * ref.detach().sin()).sum(), grid)
    out = grid_read(grid, x, split=split)
    (g_out,) = torch.autograd.grad((out * out.detach().sin()).sum(), grid)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(g_out, g_ref, atol=1e-10, rtol=0)
    assert torch.autograd.gradcheck(lambda gr: grid_read(gr, x[:40], split=split), (grid,))
    with torch.no_grad():
        torch.testing.assert_close(grid_read(grid, x, split=split), ref.detach(), atol=1e-12, rtol=0)


def test_step_for_voxel_moves_one_voxel():
    d = torch.tensor([[0.0, 0.0, -2.0], [3.0, 4.0, 0.0]])
    s = step_for_voxel(d, 0.1)
    torch.testing.assert_close(s * d.norm(dim=-1), torch.full((2,), 0.1))
    assert math.isfinite(float(step_for_voxel(torch.zeros(1, 3), 0.1)[0]))


def test_channels_last_colour_grid_trains_like_a_contiguous_one():
    """The colour grid is stored channels-last; a fused Adam step on it equals one on the same grid
    stored contiguously (gradients keep the parameter's layout)."""
    from nerf.fields import GridField

    aabb = torch.tensor([[-1.0] * 3, [1.0] * 3])
    torch.manual_seed(0)
    a = GridField(aabb, res_density=8, res_color=6, color_channels=5)
    assert a.color_grid.is_contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        a.color_grid.normal_()
    b = GridField(aabb, res_density=8, res_color=6, color_channels=5)
    b.load_state_dict(a.state_dict())
    b.color_grid = torch.nn.Parameter(b.color_grid.detach().contiguous())
    assert b.color_grid.is_contiguous() and torch.equal(a.color_grid, b.color_grid)
    x = torch.rand(5000, 3) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(5000, 3), dim=-1)
    for f in (a, b):
        opt = torch.optim.Adam(f.parameters(), lr=0.1, fused=True)
        f.color(x, dirs).square().mean().backward()
        assert f.color_grid.grad.stride() == f.color_grid.stride()
        opt.step()
    torch.testing.assert_close(a.color_grid, b.color_grid, atol=1e-6, rtol=0)
