"""Cells behind the SDF's surface: ``Field.hidden_cells``, ``OccupancyGrid.behind`` and the
sparse renderer's coarse pass that ends at the first marked sample (``densities_until_opaque``).

The guarantee under test: a ray from outside reaches a marked cell with less than the early
stop's transmittance left, so ending the coarse pass there changes no render beyond that
transmittance."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from _sdf_models import AABB, VOXEL, sdf_sphere_model

from nerf.fields import SDFGridField
from nerf.fields.occupancy import OccupancyGrid
from nerf.render.march import PackedSamples, march_rays, rank_in_ray, render_weights_packed
from nerf.render.volrend import MAX_TAU, sdf_interval_thickness


def _noisy_sdf_field(res=32, width=0.5, seed=0) -> SDFGridField:
    """A settled SDF field (width at its end) holding an off-centre ellipsoid (semi-axes 0.85,
    0.65, 0.5 about (0.1, -0.05, 0.05); its distance scaled by the smallest axis, so not an exact
    distance) with a smooth bump noise of +-1.5 voxels (|grad| != 1 in places)."""
    f = SDFGridField(AABB, width=width, width_end=width, res_density=res, res_color=8, color_channels=4, hidden=8)
    g = torch.Generator().manual_seed(seed)
    lin = torch.linspace(-1.0, 1.0, res)
    z, y, x = torch.meshgrid(lin, lin, lin, indexing="ij")
    voxel = 2.0 / (res - 1)
    q = (((x - 0.1) / 0.85) ** 2 + ((y + 0.05) / 0.65) ** 2 + ((z - 0.05) / 0.5) ** 2).sqrt()
    sdf = (q - 1.0) * 0.5 / voxel
    for _ in range(6):
        k = torch.randn(3, generator=g) * 3.0
        phase = float(torch.rand((), generator=g)) * 6.28
        sdf = sdf + 0.25 * torch.sin(k[0] * x + k[1] * y + k[2] * z + phase)
    f.set_distance(sdf)
    return f


def _cells_of(points: torch.Tensor, resolution: int) -> torch.Tensor:
    """``[ix, iy, iz]`` (n, 3) of world points in a ``resolution^3`` grid over AABB."""
    u = (points - AABB[0]) / (AABB[1] - AABB[0])
    return (u * resolution).long().clamp(0, resolution - 1)


@pytest.mark.parametrize("transmittance", [1e-2, 1e-4])
@pytest.mark.parametrize("width", [0.2, 0.7])
def test_no_ray_from_outside_sees_past_a_hidden_cell(transmittance, width):
    """Dense random rays from outside the box (steps of 0.05 voxel, NeuS's opacity between each
    pair of points): wherever a ray is inside a hidden cell, the light it has left is below the
    transmittance, on a distance grid that is not an exact distance."""
    res, cells = 64, 32
    f = _noisy_sdf_field(res, width)
    hidden = f.hidden_cells(cells, transmittance)
    assert hidden is not None and 0.002 < float(hidden.float().mean()) < 0.5
    g = torch.Generator().manual_seed(1)
    n_rays = 400
    dirs = torch.nn.functional.normalize(torch.randn(n_rays, 3, generator=g), dim=-1)
    aim = (torch.rand(n_rays, 3, generator=g) - 0.5) * 0.4 + torch.tensor([0.1, -0.05, 0.05])  # at all angles
    origins = aim - 2.0 * dirs  # outside the box (|aim| < 0.7)
    voxel = 2.0 / (res - 1)
    t = torch.arange(0.0, 4.0, 0.05 * voxel)
    pts = origins[:, None] + t[None, :, None] * dirs[:, None]  # (n_rays, k, 3)
    in_box = ((pts >= -1) & (pts <= 1)).all(-1)
    with torch.no_grad():
        s = f.sdf(pts.clamp(-1, 1).reshape(-1, 3)).view(n_rays, -1).double()
    tau = sdf_interval_thickness(s, 1.0 / width)
    trans = torch.exp(-torch.cumsum(tau, dim=-1))  # at each point after the first
    idx = _cells_of(pts[:, 1:].reshape(-1, 3), cells)
    marked = hidden[idx[:, 0], idx[:, 1], idx[:, 2]].view(n_rays, -1) & in_box[:, 1:]
    assert int(marked.any(-1).sum()) > n_rays // 2  # most rays get to a hidden cell
    assert float(trans[marked].max()) < transmittance, float(trans[marked].max())


def test_a_wider_surface_hides_fewer_cells():
    """The depth of the marks follows the width: the cells hidden at width 1 are a subset of
    those hidden at 0.2, and fewer; no transmittance in (0, 1), or a plain density field, hides
    none."""
    f = SDFGridField(AABB, width=1.0, width_end=0.2, width_steps=10, res_density=64, res_color=4, hidden=8)
    wide = f.hidden_cells(16, 1e-4)
    f.on_step(10, 0.0)
    assert float(f.width) == pytest.approx(0.2)
    narrow = f.hidden_cells(16, 1e-4)
    assert wide is not None and narrow is not None
    assert bool(wide.any()) and not bool((wide & ~narrow).any()) and int(narrow.sum()) > int(wide.sum())
    assert f.hidden_cells(16, 0.0) is None and f.hidden_cells(16, 1.0) is None
    widening = SDFGridField(AABB, width=0.2, width_end=1.0, width_steps=10, res_density=64, res_color=4, hidden=8)
    widening.set_distance(f.distance_grid[0, 0].detach())
    assert torch.equal(widening.hidden_cells(16, 1e-4), wide)  # marks that hold until the next update
    from nerf.fields import GridField

    assert GridField(AABB, res_density=8, res_color=4, hidden=8).hidden_cells(8, 1e-4) is None


def _naive_until_mark(sigma_fn, samples, early_stop, opaque, first=4):
    """Per ray, groups of 4, 8, ... samples evaluated while the light left exceeds ``early_stop``,
    ending before the first marked sample, which takes all the light left when every sample in
    front of it was evaluated; a ray whose first sample is marked reads no mark."""
    keep, sig = [], []
    rank = rank_in_ray(samples.ray_indices, samples.n_rays)
    for r in range(samples.n_rays):
        pos = (samples.ray_indices == r).nonzero().squeeze(1)
        marks = [int(rank[p]) for p in pos if bool(opaque[p])]
        if marks and marks[0] == 0:  # starts inside the solid
            marks = []
        stop = marks[0] if marks else len(pos)
        lo, size, tau, done = 0, first, 0.0, False
        while lo < stop and not done:
            for p in pos[lo : min(lo + size, stop)]:
                keep.append(int(p))
                s = float(sigma_fn(p))
                sig.append(s)
                tau += min(s * float(samples.t_ends[p] - samples.t_starts[p]), MAX_TAU)
            lo, size = lo + size, 2 * size
            done = math.exp(-tau) <= early_stop
        if marks and lo >= stop:  # every earlier sample evaluated (even if the light left is below the stop)
            p = pos[stop]
            keep.append(int(p))
            sig.append(MAX_TAU / float(samples.t_ends[p] - samples.t_starts[p]))
    return torch.tensor(keep), torch.tensor(sig)


def test_a_ray_ends_at_its_first_marked_sample_with_all_the_light_left():
    """Against a per-ray loop: the kept samples and their densities; at a reached mark the packed
    weights sum to 1 and no gradient flows to the field from it."""
    from nerf.render.sparse import densities_until_opaque

    g = torch.Generator().manual_seed(0)
    n_rays = 12
    t_near = torch.zeros(n_rays)
    t_far = torch.rand(n_rays, generator=g) * 3 + 0.5
    samples = march_rays(t_near, t_far, torch.full((n_rays,), 0.05))
    n = len(samples)
    pts = torch.rand(n, 3, generator=g) * 2 - 1
    level = torch.nn.Parameter(torch.tensor(0.3))
    dense = (torch.arange(n_rays) % 3 == 0).float()  # every third ray turns opaque by itself
    base = torch.rand(n, generator=g) * 0.2 + 40.0 * dense[samples.ray_indices]

    class Field:
        def density(self, x):
            rows = torch.cdist(x, pts).argmin(dim=1)  # the sample each point is
            return base[rows] * level

    opaque = torch.rand(n, generator=g) < 0.03
    opaque &= samples.ray_indices != 1  # a ray with no mark
    rank = rank_in_ray(samples.ray_indices, n_rays)
    opaque |= (samples.ray_indices == 2) & (rank == 0)  # a ray that starts in a marked cell
    idx, sigma = densities_until_opaque(Field(), pts, samples, 1e-4, opaque=opaque)
    ref_idx, ref_sigma = _naive_until_mark(lambda p: base[p] * 0.3, samples, 1e-4, opaque)
    torch.testing.assert_close(idx, ref_idx)
    torch.testing.assert_close(sigma.detach(), ref_sigma.float(), rtol=1e-5, atol=1e-5)
    kept = samples.select(idx)
    w, _ = render_weights_packed(sigma, kept)
    total = torch.zeros(n_rays).index_add(0, kept.ray_indices, w.detach())
    at = opaque[idx] & (rank[idx] > 0)  # the marks kept (ray 2's first sample is not one)
    reached = torch.zeros(n_rays, dtype=torch.bool)
    reached[kept.ray_indices[at]] = True
    assert bool(reached.any()) and bool((~reached).any()) and not bool(reached[2])
    torch.testing.assert_close(total[reached], torch.ones(int(reached.sum())))
    last = torch.ones(len(kept), dtype=torch.bool)  # the last kept sample of each ray
    last[:-1] = kept.ray_indices[1:] != kept.ray_indices[:-1]
    assert bool(last[at].all())  # a kept mark ends its ray
    assert int((kept.ray_indices == 2).sum()) > 1  # ray 2 marched on
    (grad,) = torch.autograd.grad(sigma[at].sum() + 0 * level, level, allow_unused=False)
    assert float(grad) == 0.0
    # without marks the same call is the early stop alone
    idx0, _ = densities_until_opaque(Field(), pts, samples, 1e-4)
    ref0, _ = _naive_until_mark(lambda p: base[p] * 0.3, samples, 1e-4, torch.zeros(n, dtype=torch.bool))
    torch.testing.assert_close(idx0, ref0)


def test_occupancy_marks_are_kept_held_and_loaded():
    occ = OccupancyGrid(AABB, resolution=8)
    occ.binary.zero_()
    occ.binary[2:6, 2:6, 2:6] = True
    hidden = torch.zeros(8, 8, 8, dtype=torch.bool)
    hidden[1:5, 3:5, 3:5] = True  # partly outside the occupied cells
    occ.mark_behind(hidden, 1e-4)
    assert torch.equal(occ.behind, hidden & occ.binary)
    assert occ.behind_marks_hold(1e-4) and occ.behind_marks_hold(1e-2)
    assert not occ.behind_marks_hold(1e-5)  # a render that asks for more of the light
    for t in (1e-3, 3e-4, 2e-3):  # float32 stores these a little above the float
        occ.mark_behind(hidden, t)
        assert occ.behind_marks_hold(t)
    occ.mark_behind(hidden, 1e-4)
    centre = occ.cell_centres()
    inside = occ.is_behind(centre.reshape(-1, 3)).view(8, 8, 8)
    assert torch.equal(inside, occ.behind)
    assert not bool(occ.is_behind(torch.tensor([[3.0, 0.0, 0.0]])).any())  # outside the box
    # a round trip keeps them; a checkpoint saved before the marks loads with none
    state = occ.state_dict()
    again = OccupancyGrid(AABB, resolution=8)
    again.load_state_dict(state)
    assert torch.equal(again.behind, occ.behind) and float(again.behind_transmittance) == pytest.approx(1e-4)
    old = {k: v for k, v in state.items() if not k.startswith("behind")}
    older = OccupancyGrid(AABB, resolution=8)
    older.load_state_dict(old)
    assert not bool(older.behind.any()) and not older.behind_marks_hold(1e-4)
    occ.mark_behind(None, 1e-4)
    assert not bool(occ.behind.any()) and not occ.behind_marks_hold(1e-4)


def _sphere_model_with_occupancy(radius=0.55, width=0.2):
    """The fine field the distance to a sphere, the coarse field a lagging proposal (a shell of
    softplus(0) per voxel from 3 voxels inside to 1 outside the surface, softplus(-1) deeper: it
    leaves light to run deep into the solid), an occupancy grid of 32^3."""

    def lagging(rc):
        shell = torch.where(rc > radius - 3 * VOXEL, 0.0, -1.0)
        return torch.where(rc < radius + VOXEL, shell, -10.0)

    return sdf_sphere_model(radius, width, lagging, occ_res=32, sdf_width_start=width, sdf_width_end=width)


def test_marks_end_the_coarse_pass_and_leave_the_render_as_it_was():
    """Rays through a sphere from all sides: with the marks of ``update_occupancy`` the image
    (colour, opacity, depth) is the one without them, from well under the coarse evaluations, and
    fewer of the fine intervals lie inside the solid (the light the proposal leaves at a mark does
    not draw them there: ``cap_marked_weights``)."""
    from nerf.render import render_rays
    from nerf.render.rays import ray_aabb
    from nerf.train.setup import update_occupancy

    model, voxel, cfg = _sphere_model_with_occupancy()
    opts = cfg.render
    g = torch.Generator().manual_seed(0)
    n = 600
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    origins = (torch.rand(n, 3, generator=g) - 0.5) * 1.2 - 3.0 * dirs
    bg = torch.ones(3)
    update_occupancy(model, g)  # no early stop given: no marks
    assert not bool(model.occupancy.behind.any())
    with torch.no_grad():
        before = render_rays(model, origins, dirs, opts, background=bg)
        update_occupancy(model, g, early_stop=opts.early_stop)
        assert bool(model.occupancy.behind.any())
        after = render_rays(model, origins, dirs, opts, background=bg)
    hit = before.opacity > 0.5
    assert 0.2 < float(hit.float().mean()) < 0.9
    assert float((after.rgb - before.rgb).abs().max()) < 1e-3
    assert float((after.opacity - before.opacity).abs().max()) < 1e-3
    # depth: |dirs| = 1, so in world units; a fiftieth of a voxel on average
    assert float((after.depth - before.depth)[hit].abs().mean()) < 0.02 * voxel
    coarse_before, coarse_after = before.coarse.n_evals[hit].float(), after.coarse.n_evals[hit].float()
    assert float(coarse_before.mean()) > 20  # the faint proposal: deep into the solid
    assert float(coarse_after.mean()) < 0.6 * float(coarse_before.mean())
    assert bool((after.n_evals <= before.n_evals).all())
    for v in (after.rgb, after.depth, after.opacity):
        assert bool(torch.isfinite(v).all())
    assert bool(ray_aabb(origins, dirs, model.aabb, model.near, model.far)[2].all())
    b, c = (origins * dirs).sum(-1), (origins**2).sum(-1) - 0.55**2
    chord = b * b - c > 0.1**2  # rays well inside the silhouette
    t_hit = -b - (b * b - c).clamp_min(0).sqrt()

    def deep(out):  # the share of the fine edges more than 3 voxels inside the sphere
        return float((out.edges[chord] > t_hit[chord, None] + 3 * voxel).float().mean())

    assert deep(after) < 0.9 * deep(before), (deep(before), deep(after))
    # a render that asks for all the light reads no mark
    exact = dataclasses.replace(opts, early_stop=0.0)
    with torch.no_grad():
        full = render_rays(model, origins, dirs, exact, background=bg)
    assert float(full.coarse.n_evals[hit].float().mean()) >= float(coarse_before.mean())


def test_training_marks_the_cells_behind_the_surface(tmp_path, sphere_dataset):
    """The wiring: a short SDF run leaves marks for the renderer's early stop in its checkpoint,
    inside the occupied cells; the density grid field leaves none."""
    from _tiny_run import tiny_config

    from nerf.train import train
    from nerf.train.checkpoint import load_run

    for field, marked in (("sdf", True), ("grid", False)):
        out = tmp_path / field
        train(tiny_config(sphere_dataset, out, iters=24, field=field), overwrite=True, progress=False)
        run = load_run(out)
        occ = run.model.occupancy
        assert bool(occ.behind.any()) == marked
        if marked:
            assert float(occ.behind_transmittance) == pytest.approx(run.config.render.early_stop)
            assert not bool((occ.behind & ~occ.binary).any())


def test_the_mark_draws_at_most_one_fine_stratum():
    """``cap_marked_weights`` against a per-ray twin: the marked (last) sample keeps at most
    ``1 / n_fine`` of the mass in front of it; a ray with nothing in front keeps its mark's; the
    unmarked samples are untouched. With the cap, the fine edges still end at the mark's end."""
    from nerf.render.march import sample_edges_packed
    from nerf.render.sparse import cap_marked_weights

    ray_indices = torch.tensor([0, 0, 0, 1, 1, 2, 3, 3, 3])
    w = torch.tensor([0.2, 0.3, 0.5, 0.0, 0.9, 0.7, 0.01, 0.02, 0.001])
    marked = torch.tensor([False, False, True, False, True, False, False, False, True])
    n_fine = 4
    got = cap_marked_weights(w, marked, ray_indices, 4, n_fine)
    want = w.clone()
    for r in range(4):
        pos = (ray_indices == r).nonzero().squeeze(1)
        front = float(w[pos][~marked[pos]].sum())
        for p in pos:
            if marked[p] and front > 0:
                want[p] = min(float(w[p]), front / n_fine)
    torch.testing.assert_close(got, want)
    assert float(got[2]) == pytest.approx(0.5 / 4) and float(got[4]) == pytest.approx(0.9)  # no mass in front
    assert float(got[8]) == pytest.approx(0.001)  # under the cap
    t0 = torch.arange(9.0)
    samples = PackedSamples(ray_indices, t0, t0 + 1, t0 + 0.5, 4)
    edges = sample_edges_packed(samples, got, torch.arange(4), n_fine + 1, deterministic=True)
    assert float(edges[0, -1]) == 3.0  # the fine pass still reaches the end of the mark
    assert float((edges[0] > 2.0).sum()) <= 1  # one edge in it
