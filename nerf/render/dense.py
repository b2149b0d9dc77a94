"""The dense sampler (``RenderOptions.sampler = "dense"``, PyTorch3D's NeRF).

``n_coarse`` stratified samples over ``[near, far]`` clipped to the box, then ``n_fine``
importance samples merged with them. Work is skipped by *masking* which samples the network
evaluates: rays that miss the box, cells the occupancy grid marks empty, samples behind
transmittance ``early_stop`` (exact for fields whose density is a cheap lookup, through a
density-only pre-pass; for the MLP the fine pass uses the coarse transmittance, an approximation,
and the coarse pass evaluates everything).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from nerf.fields.base import check_finite
from nerf.render.options import RenderOptions, RenderResult, autocast, field_color, field_density, points_at
from nerf.render.rays import ray_aabb
from nerf.render.sampling import merge_samples, sample_pdf, stratified_samples
from nerf.render.sparse import active_occupancy
from nerf.render.volrend import composite_intervals, render_transmittance, weight_matters


def eval_field_masked(field, pts: Tensor, viewdirs: Tensor, mask: Tensor, bf16: bool = False):
    """Evaluate ``field`` (density and colour together) at the masked samples only.

    pts : (n_rays, n_samples, 3), viewdirs : (n_rays, 3) unit, mask : (n_rays, n_samples) bool.
    Returns ``sigma (n_rays, n_samples)`` and ``rgb (n_rays, n_samples, 3)``, 0 where not evaluated.
    """
    n_rays, n_s = mask.shape
    sigma = pts.new_zeros(n_rays, n_s)
    rgb = pts.new_zeros(n_rays, n_s, 3)
    if not bool(mask.any()):
        return sigma, rgb
    ray_idx, s_idx = mask.nonzero(as_tuple=True)
    with autocast(bf16, pts.device):
        s, c = field(pts[ray_idx, s_idx], viewdirs[ray_idx])
    check_finite(s, "density")
    sigma = sigma.index_put((ray_idx, s_idx), s.float())
    rgb = rgb.index_put((ray_idx, s_idx), c.float())
    return sigma, rgb


def _occupied_mask(occ, hit: Tensor, pts: Tensor) -> Tensor:
    mask = hit[:, None].expand(pts.shape[:2]).clone()
    if occ is not None:
        mask &= occ.occupied(pts.reshape(-1, 3)).view_as(mask)
    return mask


def _fine_mask_from_coarse(mask, w_c, edges_c, t, options: RenderOptions):
    """Fields whose density costs a full forward (the MLP): the fine samples in front of the
    coarse pass's transmittance ``early_stop`` at the start of the coarse bin holding each (an
    approximation)."""
    with torch.no_grad():
        trans_edges = torch.cat([w_c.new_ones(w_c.shape[0], 1), 1.0 - torch.cumsum(w_c.detach(), -1)], -1)
        bin_idx = torch.searchsorted(edges_c.contiguous(), t.contiguous(), right=True) - 1
        return mask & (torch.gather(trans_edges, 1, bin_idx.clamp(0, options.n_coarse)) > options.early_stop)


def render_rays_dense(
    model, origins, dirs, options: RenderOptions, *, background, train=False, generator=None
) -> RenderResult:
    """The dense sampler (module docstring); arguments and result as ``nerf.render.render_rays``."""
    t_near, t_far, hit = ray_aabb(origins, dirs, model.aabb, model.near, model.far)
    viewdirs = F.normalize(dirs, dim=-1)
    occ = active_occupancy(model)
    # --- coarse pass: stratified samples in the clipped interval, only in occupied cells
    t_c, edges_c = stratified_samples(t_near, t_far, options.n_coarse, perturb=train, generator=generator)
    pts_c = points_at(origins, dirs, t_c)
    mask_c = _occupied_mask(occ, hit, pts_c)
    out_c = dense_pass(model.coarse, pts_c, viewdirs, mask_c, edges_c, background, options, options.early_stop)
    # --- fine pass: importance samples from the coarse weights, merged with the coarse samples
    assert out_c.weights is not None
    t_f = sample_pdf(edges_c, out_c.weights, options.n_fine, deterministic=not train, generator=generator)
    t, edges = merge_samples(t_c, t_f, t_near, t_far)
    pts = points_at(origins, dirs, t)
    mask = _occupied_mask(occ, hit, pts)
    cheap = model.fine.cheap_density
    if options.early_stop > 0 and not cheap:
        mask = _fine_mask_from_coarse(mask, out_c.weights, edges_c, t, options)
    # fields with a cheap density (the grid): exact early termination from a fine density pre-pass
    early_stop = options.early_stop if cheap else 0.0
    out = dense_pass(model.fine, pts, viewdirs, mask, edges, background, options, early_stop, not train)
    out.n_evals = out_c.n_evals + out.n_evals
    out.n_prepass = out_c.n_prepass + out.n_prepass
    out.n_color = out_c.n_color + out.n_color
    out.coarse = out_c
    return out


def dense_pass(
    field, pts, viewdirs, mask, edges, background, options: RenderOptions, early_stop: float, with_median=False
) -> RenderResult:
    """One pass of the dense sampler: evaluate ``field`` at the masked samples, weights, composite.

    For fields with a cheap density (the grid field), work no output needs is skipped: with
    ``early_stop > 0`` a density pass without gradients first drops the samples behind
    transmittance ``early_stop``; colour is evaluated only where the weight exceeds
    ``options.color_min_weight`` (elsewhere it contributes at most that weight times a colour).

    pts : (n_rays, n, 3), viewdirs : (n_rays, 3), mask : (n_rays, n) bool,
    edges : (n_rays, n + 1). Returns this pass's result (``n_evals`` counting the pre-pass).
    """
    n_pre = torch.zeros_like(mask[:, 0], dtype=torch.long)
    if field.cheap_density and early_stop > 0 and bool(mask.any()):
        n_pre = mask.sum(-1)
        with torch.no_grad():
            ri, si = mask.nonzero(as_tuple=True)
            s0 = pts.new_zeros(mask.shape).index_put((ri, si), field.density(pts[ri, si]).float())
            mask = mask & (render_transmittance(s0, edges[:, 1:] - edges[:, :-1]) > early_stop)
    if field.cheap_density:
        ri, si = mask.nonzero(as_tuple=True)
        sigma = pts.new_zeros(mask.shape).index_put((ri, si), field_density(field, pts[ri, si]))

        def color(w):
            sel = mask & weight_matters(w, options.color_min_weight)
            ci, cs = sel.nonzero(as_tuple=True)
            rgb = field_color(field, pts[ci, cs], viewdirs[ci], options.bf16)
            return pts.new_zeros(*mask.shape, 3).index_put((ci, cs), rgb), sel

    else:
        sigma, rgb_all = eval_field_masked(field, pts, viewdirs, mask, options.bf16)

        def color(w):
            return rgb_all, mask

    out = composite_intervals(sigma, edges, color, background, with_median)
    return RenderResult(
        out["rgb"],
        out["opacity"],
        out["depth"],
        n_evals=n_pre + mask.sum(-1),
        n_color=out["n_color"],
        n_prepass=n_pre,
        depth_median=out.get("depth_median"),
        weights=out["weights"],
        edges=edges,
    )
