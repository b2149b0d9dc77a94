"""The renderers' slow twins (test-only): every sample of every ray evaluated, for the tests that
check that the fast samplers (``nerf.render.sparse``, ``nerf.render.dense``) give the same colours."""

from __future__ import annotations

import dataclasses

import torch
from torch.nn import functional as F

from nerf.render.dense import eval_field_masked
from nerf.render.march import PackedSamples, accumulate_packed, blur_weights_packed, sample_edges_packed, step_for_voxel
from nerf.render.options import RenderOptions, points_at, test_options
from nerf.render.rays import ray_aabb
from nerf.render.sampling import merge_samples, sample_pdf, stratified_samples
from nerf.render.sparse import fine_pass, march_voxel
from nerf.render.volrend import composite, median_depth, render_weights, termination_depth, weight_matters


def render_rays_sparse_reference(model, origins, dirs, options: RenderOptions, background) -> dict:
    """Slow twin of the sparse sampler at test time: every step of every ray evaluated.

    The same march over the whole box (no occupancy grid, no early termination), dense tensors
    and ``nerf.render.volrend``'s dense compositing for the coarse pass, colour everywhere; the fine
    pass resamples from all coarse weights above ``color_min_weight``, as the fast renderer.
    Returns a dict with ``rgb``, ``opacity``, ``depth``, ``depth_median``, ``rgb_coarse``.
    """
    options = test_options(options)
    n_rays = origins.shape[0]
    background = background.expand(n_rays, 3)
    viewdirs = F.normalize(dirs, dim=-1)
    t_near, t_far, hit = ray_aabb(origins, dirs, model.aabb, model.near, model.far)
    t_far = torch.where(hit, t_far, t_near)
    step = step_for_voxel(dirs, options.march_step * march_voxel(model))
    n_steps = torch.ceil((t_far - t_near).clamp_min(0) / step).long()
    k = torch.arange(max(int(n_steps.max()), 1), dtype=t_near.dtype, device=t_near.device)
    t0 = t_near[:, None] + k * step[:, None]
    t1 = torch.minimum(t0 + step[:, None], t_far[:, None])
    valid = (k < n_steps[:, None]) & (t1 > t0)
    tm = 0.5 * (t0 + t1)
    pts = points_at(origins, dirs, tm)
    sigma = model.coarse.density(pts.reshape(-1, 3)).view(tm.shape) * valid
    w_dense, _, _ = render_weights(sigma, (t1 - t0) * valid)
    rgb = model.coarse.color(pts.reshape(-1, 3), viewdirs[:, None].expand_as(pts).reshape(-1, 3)).view(*tm.shape, 3)
    out_c = composite(w_dense, rgb, termination_depth(sigma, t0, t1), background)
    ri, ki = valid.nonzero(as_tuple=True)
    packed = PackedSamples(ri, t0[ri, ki], t1[ri, ki], tm[ri, ki], n_rays)
    w = w_dense[ri, ki]
    w_pdf = torch.where(weight_matters(w, options.color_min_weight), w, torch.zeros_like(w))
    w_pdf = blur_weights_packed(w_pdf, ri)
    fr = (accumulate_packed(w_pdf, None, ri, n_rays) > 0).nonzero().squeeze(1)
    edges = sample_edges_packed(packed, w_pdf, fr, options.n_fine + 1, deterministic=True)
    full = dataclasses.replace(options, color_min_weight=0.0)
    out_f = fine_pass(model.fine, origins[fr], dirs[fr], viewdirs[fr], edges, background[fr], full, True)
    out = {key: out_c[key].index_put((fr,), out_f[key]) for key in ("rgb", "opacity", "depth")}
    out["depth_median"] = origins.new_zeros(n_rays).index_put((fr,), out_f["depth_median"])
    out["rgb_coarse"] = out_c["rgb"]
    return out


def render_rays_dense_reference(model, origins, dirs, options: RenderOptions, background) -> dict:
    """Slow twin of the dense sampler at test time: every sample of every ray is evaluated.

    Same samples (midpoints, fixed quantiles), no box clipping skip, no occupancy, no early
    termination; samples outside the box have density 0 (as the box clip implies).
    """
    options = test_options(options)
    background = background.expand(origins.shape[0], 3)
    t_near, t_far, hit = ray_aabb(origins, dirs, model.aabb, model.near, model.far)
    viewdirs = F.normalize(dirs, dim=-1)
    t_c, edges_c = stratified_samples(t_near, t_far, options.n_coarse, perturb=False)
    pts_c = points_at(origins, dirs, t_c)
    sigma_c, _ = eval_field_masked(model.coarse, pts_c, viewdirs, torch.ones_like(t_c, dtype=torch.bool))
    w_c, _, _ = render_weights(sigma_c * hit[:, None], edges_c[:, 1:] - edges_c[:, :-1])
    t_f = sample_pdf(edges_c, w_c, options.n_fine, deterministic=True)
    t, edges = merge_samples(t_c, t_f, t_near, t_far)
    pts = points_at(origins, dirs, t)
    sigma, rgb = eval_field_masked(model.fine, pts, viewdirs, torch.ones_like(t, dtype=torch.bool))
    sigma = sigma * hit[:, None]
    w, _, _ = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    out = composite(w, rgb, termination_depth(sigma, edges[:, :-1], edges[:, 1:]), background)
    out["depth_median"] = median_depth(sigma, edges)
    return out


def as_dict(result) -> dict:
    """A ``RenderResult`` as the dict the tests index (``rgb_coarse``, ``opacity_coarse``: the
    coarse stage's); fields that are None are left out."""
    d = {f.name: getattr(result, f.name) for f in dataclasses.fields(result) if f.name != "coarse"}
    d = {k: v for k, v in d.items() if v is not None}
    if result.coarse is not None:
        d["rgb_coarse"], d["opacity_coarse"] = result.coarse.rgb, result.coarse.opacity
    return d


def render_rays(*args, **kwargs) -> dict:
    """``nerf.render.render_rays`` as a dict (:func:`as_dict`)."""
    from nerf.render import render_rays as render

    return as_dict(render(*args, **kwargs))


def render_image(model, c2w, intrinsics, width, height, options, *args, **kwargs) -> dict:
    """``nerf.render.render_image`` as a dict; ``options`` may be a run's TrainConfig."""
    from nerf.render import render_image as render

    options = getattr(options, "render", options)
    return as_dict(render(model, c2w, intrinsics, width, height, options, *args, **kwargs))
