"""The sparse sampler (``RenderOptions.sampler = "sparse"``, the default).

The coarse pass marches each ray through the *occupied* cells of the occupancy grid only, at a step
of ``march_step`` fine-grid voxels, producing a ragged set of samples packed flat
(``nerf.render.march``). Their coarse densities are evaluated in growing groups along each ray (4,
8, 16, ... samples), and a ray stops once its transmittance falls below ``early_stop``, or at its
first sample in a cell that the occupancy grid marks as behind the surface
(``OccupancyGrid.behind``: reached with less than ``early_stop`` left; that sample takes the light
left, and at most ``1 / n_fine`` of the fine pass's pdf before the blur). The fine pass draws
``n_fine + 1`` interval edges from the coarse weights (inverse transform sampling; weights at most
``color_min_weight`` count as 0; blurred as mip-NeRF's, each the mean of its max with either
neighbour, so that the fine pass also covers the coarse interval in front of the first one that
turned opaque: the coarser field's surface lags the fine one) and evaluates the fine field on the
``n_fine`` intervals only (``Field.interval_density``: the density at their midpoints, or the SDF's
opacity from their edges). Colour is evaluated only where a sample's weight exceeds
``color_min_weight``. Rays that miss the box of occupied cells, or cross only empty cells, render
the background with no evaluation at all; rays whose coarse weights are all below the threshold
keep their coarse result (no fine pass).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from nerf.render.march import (
    PackedSamples,
    accumulate_packed,
    blur_weights_packed,
    march_rays,
    rank_in_ray,
    render_weights_packed,
    sample_edges_packed,
    step_for_voxel,
)
from nerf.render.options import RenderOptions, RenderResult, field_color, field_density, points_at
from nerf.render.rays import ray_aabb
from nerf.render.volrend import MAX_TAU, composite_intervals, optical_thickness, termination_depth, weight_matters


def active_occupancy(model):
    """The model's occupancy grid once it has been updated, else None (everything occupied)."""
    occ = model.occupancy
    return occ if (occ is not None and int(occ.n_updates) > 0) else None


def march_voxel(model) -> float:
    """World length of one voxel of the fine field's grid (the march step's unit)."""
    extent = float((model.aabb[1] - model.aabb[0]).max())
    res = model.fine.grid_resolution
    if res is None:  # an MLP field has no grid: the occupancy grid's cells, else 1/128 of the box
        res = model.occupancy.resolution if model.occupancy is not None else 128
        return extent / res
    return extent / (res - 1)


def coarse_samples(
    model, origins: Tensor, dirs: Tensor, options: RenderOptions, train: bool, generator: torch.Generator | None = None
) -> PackedSamples:
    """The coarse pass's samples: a march through the occupied cells (all cells before the first
    occupancy update), clipped to the box of occupied cells and to ``[near, far]``."""
    occ = active_occupancy(model)
    box = occ.occupied_box() if occ is not None else model.aabb
    t_near, t_far, hit = ray_aabb(origins, dirs, box, model.near, model.far)
    t_far = torch.where(hit, t_far, t_near)
    step = step_for_voxel(dirs, options.march_step * march_voxel(model))
    return march_rays(
        t_near,
        t_far,
        step,
        lambda ri, t: points_at(origins[ri], dirs[ri], t),
        occ.occupied if occ is not None else None,
        perturb=train,
        generator=generator,
    )


def _until_first_mark(opaque: Tensor, ri: Tensor, rank: Tensor, counts: Tensor) -> tuple[Tensor, Tensor]:
    """The marks ``opaque (n,)`` that rays read and each ray's samples in front of its first one
    ``(n_rays,)``: a ray whose first sample is marked starts inside the solid (a camera or near
    plane in it), where the bound of the marks does not hold, and reads none."""
    starts_marked = torch.zeros_like(counts, dtype=torch.bool)
    starts_marked[ri[opaque & (rank == 0)]] = True
    opaque = opaque & ~starts_marked[ri]
    return opaque, torch.minimum(counts, counts.scatter_reduce(0, ri[opaque], rank[opaque], "amin"))


def densities_until_opaque(
    field, pts: Tensor, samples: PackedSamples, early_stop: float, first: int = 4, opaque: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Evaluate the density along each ray in growing groups, stopping rays that turned opaque.

    Groups of ``first``, ``2 first``, ``4 first``, ... samples of every ray still alive are
    evaluated together; a ray stops after the group where its transmittance falls below
    ``early_stop`` (``early_stop <= 0``: everything at once). The evaluated samples are a prefix
    of each ray, so the result is exact up to that transmittance.

    ``opaque (n,)`` bool, optional, marks samples known to be reached with less than
    ``early_stop`` left (``OccupancyGrid.behind``): a ray ends at its first marked sample, and
    where every sample in front of it was evaluated that sample, not evaluated itself, takes all
    the light left (density ``MAX_TAU / delta``, no gradient). A ray whose first sample is marked
    (it starts inside the solid) reads no mark.

    Parameters
    ----------
    pts : (n, 3) the packed samples' points

    Returns
    -------
    idx : (m,) long, sorted: the samples kept (positions in ``samples``)
    sigma : (m,) their densities (with gradient when enabled, but at the marked samples)
    """
    n = len(samples)
    if (early_stop <= 0 and opaque is None) or n == 0:
        return torch.arange(n, device=pts.device), field_density(field, pts)
    ri, deltas = samples.ray_indices, samples.t_ends - samples.t_starts
    rank = rank_in_ray(ri, samples.n_rays)
    counts = samples.counts()
    if opaque is not None:  # each ray's samples end at its first marked one
        opaque, counts = _until_first_mark(opaque, ri, rank, counts)
    alive = counts > 0
    tau = torch.zeros(samples.n_rays, dtype=torch.float64, device=pts.device)
    parts_idx, parts_sigma = [], []
    lo, size = 0, first
    while True:
        sel = ((rank >= lo) & (rank < lo + size) & (rank < counts[ri]) & alive[ri]).nonzero().squeeze(1)
        if sel.numel() == 0:
            break
        s = field_density(field, pts[sel])
        parts_idx.append(sel)
        parts_sigma.append(s)
        tau.index_add_(0, ri[sel], optical_thickness(s.detach(), deltas[sel]).double())
        lo, size = lo + size, 2 * size
        alive &= counts > lo
        if early_stop > 0:
            alive &= torch.exp(-tau) > early_stop
    if opaque is not None:  # the rays that got to their mark: every earlier sample evaluated
        evaluated = torch.bincount(ri[torch.cat(parts_idx)] if parts_idx else ri[:0], minlength=samples.n_rays)
        at = (opaque & (rank == counts[ri]) & (evaluated[ri] == rank)).nonzero().squeeze(1)
        parts_idx.append(at)
        parts_sigma.append(MAX_TAU / deltas[at].clamp_min(1e-30))
    idx, order = torch.sort(torch.cat(parts_idx))
    return idx, torch.cat(parts_sigma)[order]


def cap_marked_weights(w_pdf: Tensor, marked: Tensor, ray_indices: Tensor, n_rays: int, n_fine: int) -> Tensor:
    """The fine pass's pdf with each ray's marked sample (its last: the light left where the ray
    ended, ``densities_until_opaque``) given at most ``1 / n_fine`` of the mass in front of it
    (before mip-NeRF's blur, which then lifts it to at least half its neighbour's, as it lifts
    the coarse interval behind any surface).

    The fine intervals still reach the mark (the fine surface lies in front of it), but the light
    left there, which a lagging proposal makes large, does not draw the fine samples off the
    surface (all of it at the mark: the demo scene's depth error 0.26% -> 0.31%). A ray with no
    mass in front keeps its mark's.

    w_pdf, marked : (n,) packed, sorted by ray -> (n,)
    """
    front = accumulate_packed(torch.where(marked, torch.zeros_like(w_pdf), w_pdf), None, ray_indices, n_rays)
    cap = front[ray_indices] / n_fine
    return torch.where(marked & (cap > 0), torch.minimum(w_pdf, cap), w_pdf)


def composite_packed(field, pts, viewdirs, samples: PackedSamples, sigma, background, options) -> tuple[Tensor, dict]:
    """Weights, colour where the weight matters, and the per-ray composite of packed samples."""
    w, _ = render_weights_packed(sigma, samples)
    ri, n_rays = samples.ray_indices, samples.n_rays
    cm = weight_matters(w, options.color_min_weight).nonzero().squeeze(1)
    rgb = field_color(field, pts[cm], viewdirs[ri[cm]], options.bf16)
    opacity = accumulate_packed(w, None, ri, n_rays)
    color = accumulate_packed(w[cm], rgb, ri[cm], n_rays) + (1.0 - opacity).clamp_min(0)[:, None] * background
    depth_sum = accumulate_packed(w * termination_depth(sigma, samples.t_starts, samples.t_ends), None, ri, n_rays)
    depth = torch.where(opacity > 1e-6, depth_sum / opacity.clamp_min(1e-6), torch.zeros_like(opacity))
    n_color = torch.bincount(ri[cm], minlength=n_rays)
    return w, {"rgb": color, "opacity": opacity, "depth": depth, "n_color": n_color}


def fine_pass(field, origins, dirs, viewdirs, edges, background, options, with_median) -> dict:
    """Evaluate ``field`` on the intervals ``edges (m, k + 1)`` (``Field.interval_density``) and
    composite them (:func:`nerf.render.volrend.composite_intervals`)."""
    t = 0.5 * (edges[:, 1:] + edges[:, :-1])
    pts = points_at(origins, dirs, t)
    sigma = field.interval_density(pts, points_at(origins, dirs, edges), edges[:, 1:] - edges[:, :-1])

    def color(w):
        sel = weight_matters(w, options.color_min_weight)
        ci, ck = sel.nonzero(as_tuple=True)
        rgb = field_color(field, pts[ci, ck], viewdirs[ci], options.bf16)
        return pts.new_zeros(*sel.shape, 3).index_put((ci, ck), rgb), sel

    return composite_intervals(sigma, edges, color, background, with_median)


def render_rays_sparse(
    model, origins, dirs, options: RenderOptions, *, background, train=False, generator=None
) -> RenderResult:
    """The sparse sampler (module docstring); arguments and result as ``nerf.render.render_rays``."""
    n_rays = origins.shape[0]
    viewdirs = F.normalize(dirs, dim=-1)
    march = coarse_samples(model, origins, dirs, options, train, generator)
    pts_all = points_at(origins[march.ray_indices], dirs[march.ray_indices], march.t_mid)
    occ = active_occupancy(model)
    opaque = occ.is_behind(pts_all) if occ is not None and occ.behind_marks_hold(options.early_stop) else None
    idx, sigma_c = densities_until_opaque(model.coarse, pts_all, march, options.early_stop, opaque=opaque)
    coarse = march.select(idx)
    w_c, out_c = composite_packed(model.coarse, pts_all[idx], viewdirs, coarse, sigma_c, background, options)
    # --- fine pass: intervals resampled from the coarse weights that matter, blurred
    w_pdf = torch.where(weight_matters(w_c, options.color_min_weight), w_c.detach(), torch.zeros_like(w_c))
    marked_c = opaque[idx] if opaque is not None else None  # the coarse samples that were not evaluated
    if marked_c is not None:
        w_pdf = cap_marked_weights(w_pdf, marked_c, coarse.ray_indices, n_rays, options.n_fine)
    w_pdf = blur_weights_packed(w_pdf, coarse.ray_indices)
    has_mass = accumulate_packed(w_pdf, None, coarse.ray_indices, n_rays) > 0
    fr = has_mass.nonzero().squeeze(1)
    edges = sample_edges_packed(coarse, w_pdf, fr, options.n_fine + 1, deterministic=not train, generator=generator)
    out_f = fine_pass(model.fine, origins[fr], dirs[fr], viewdirs[fr], edges, background[fr], options, not train)
    n_coarse = coarse.counts()
    if marked_c is not None:
        n_coarse = n_coarse - torch.bincount(coarse.ray_indices[marked_c], minlength=n_rays)
    n_fine = has_mass.long() * model.fine.interval_evals(options.n_fine)
    zero = torch.zeros_like(n_coarse)
    stage_c = RenderResult(out_c["rgb"], out_c["opacity"], out_c["depth"], n_coarse, out_c["n_color"], zero)
    return RenderResult(
        rgb=out_c["rgb"].index_put((fr,), out_f["rgb"]),
        opacity=out_c["opacity"].index_put((fr,), out_f["opacity"]),
        depth=out_c["depth"].index_put((fr,), out_f["depth"]),
        n_evals=n_coarse + n_fine,
        n_color=out_c["n_color"] + zero.index_put((fr,), out_f["n_color"]),
        n_prepass=zero,
        depth_median=None if train else out_c["depth"].new_zeros(n_rays).index_put((fr,), out_f["depth_median"]),
        weights=out_f["weights"].new_zeros(n_rays, options.n_fine).index_put((fr,), out_f["weights"]),
        edges=edges.new_zeros(n_rays, options.n_fine + 1).index_put((fr,), edges),
        coarse=stage_c,
    )
