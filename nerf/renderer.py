"""The coarse/fine renderer: rays -> clipped intervals -> samples -> fields -> composited colour.

Work is skipped where the scene does not need it, always by *masking* which samples the network
evaluates (the evaluated samples are packed into one flat batch, the rest have density 0):

* rays that miss the scene box (``rays.ray_aabb``) get no evaluations and render the background;
* samples in cells the occupancy grid marks empty are not evaluated;
* early ray termination: samples behind the point where the transmittance falls below
  ``cfg.early_stop`` are not evaluated with gradients. Fields whose density is a cheap lookup (the
  grid field) get a density-only pre-pass without gradients in both passes, so termination is
  exact; for the MLP the fine pass uses the coarse pass's transmittance (an approximation) and
  the coarse pass evaluates everything.

``render_rays_reference`` is the slow, obvious twin with no skipping; tests check that both give
the same colours.
"""

from __future__ import annotations

from contextlib import nullcontext

import torch
from torch import Tensor
from torch.nn import functional as F

from nerf.config import TrainConfig
from nerf.rays import image_rays, ray_aabb
from nerf.sampling import merge_samples, sample_pdf, stratified_samples
from nerf.volrend import composite, median_depth, render_transmittance, render_weights


def _autocast(cfg: TrainConfig, device: torch.device):
    if not cfg.bf16:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def has_split_color(field) -> bool:
    """The field has separate ``density`` and ``color`` methods (its colour shares no work)."""
    return callable(getattr(type(field), "color", None))


def eval_field_masked(field, pts: Tensor, viewdirs: Tensor, mask: Tensor, cfg: TrainConfig):
    """Evaluate ``field`` at the masked samples only.

    Parameters
    ----------
    pts : (n_rays, n_samples, 3)
    viewdirs : (n_rays, 3) unit
    mask : (n_rays, n_samples) bool

    Returns
    -------
    sigma : (n_rays, n_samples), 0 where not evaluated
    rgb : (n_rays, n_samples, 3), 0 where not evaluated
    """
    n_rays, n_s = mask.shape
    sigma = pts.new_zeros(n_rays, n_s)
    rgb = pts.new_zeros(n_rays, n_s, 3)
    if not bool(mask.any()):
        return sigma, rgb
    ray_idx, s_idx = mask.nonzero(as_tuple=True)
    with _autocast(cfg, pts.device):
        s, c = field(pts[ray_idx, s_idx], viewdirs[ray_idx])
    _check_finite(s, "density")
    sigma = sigma.index_put((ray_idx, s_idx), s.float())
    rgb = rgb.index_put((ray_idx, s_idx), c.float())
    return sigma, rgb


def _check_finite(x: Tensor, what: str) -> None:
    if not bool(torch.isfinite(x).all()):
        raise FloatingPointError(f"{what}: the field returned NaN or Inf")


def render_rays(
    model,
    origins: Tensor,
    dirs: Tensor,
    cfg: TrainConfig,
    train: bool,
    background: Tensor,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """Render a batch of rays with coarse and fine passes.

    Parameters
    ----------
    origins, dirs : (n_rays, 3)
        ``dirs`` need not be unit length; ``t`` is measured in units of ``|dirs|``.
    train : bool
        Jittered samples and random quantiles (True) or midpoints and fixed quantiles (False).
    background : (3,) or (n_rays, 3)

    Returns
    -------
    dict with ``rgb (n_rays, 3)``, ``rgb_coarse (n_rays, 3)``, ``opacity (n_rays,)``,
    ``opacity_coarse (n_rays,)``, ``depth (n_rays,)`` (expected z-depth where ``dirs`` come from
    ``nerf.rays``), ``depth_median (n_rays,)`` (test time only: where the transmittance crosses
    0.5; 0 where the opacity stays below 0.5), the fine pass's ``weights (n_rays, n)`` and interval ``edges
    (n_rays, n + 1)`` (for the distortion loss), and ``n_evals (n_rays,)``: field evaluations of each ray (coarse + fine, density-only pre-passes
    included) and ``n_prepass (n_rays,)``: how many of those were pre-pass (no gradient).
    """
    n_rays = origins.shape[0]
    t_near, t_far, hit = ray_aabb(origins, dirs, model.aabb, model.near, model.far)
    viewdirs = F.normalize(dirs, dim=-1)
    occ = model.occupancy if (model.occupancy is not None and int(model.occupancy.n_updates) > 0) else None

    # --- coarse pass: stratified samples in the clipped interval, only in occupied cells
    t_c, edges_c = stratified_samples(t_near, t_far, cfg.n_coarse, perturb=train, generator=generator)
    pts_c = origins[:, None] + t_c[..., None] * dirs[:, None]
    mask_c = hit[:, None].expand_as(t_c).clone()
    if occ is not None:
        mask_c &= occ.occupied(pts_c.reshape(-1, 3)).view_as(mask_c)
    w_c, out_c, n_c = shade(model.coarse, pts_c, viewdirs, mask_c, edges_c, t_c, background, cfg, cfg.early_stop)

    # --- fine pass: importance samples from the coarse weights, merged with the coarse samples
    t_f = sample_pdf(edges_c, w_c, cfg.n_fine, deterministic=not train, generator=generator)
    t, edges = merge_samples(t_c, t_f, t_near, t_far)
    pts = origins[:, None] + t[..., None] * dirs[:, None]
    mask = hit[:, None].expand_as(t).clone()
    if occ is not None:
        mask &= occ.occupied(pts.reshape(-1, 3)).view_as(mask)
    fine_split = has_split_color(model.fine)
    if cfg.early_stop > 0 and not fine_split:
        # fields whose density costs a full forward (the MLP): estimate the fine transmittance by
        # the coarse pass's at the start of the coarse bin holding each sample (an approximation)
        with torch.no_grad():
            trans_edges = torch.cat([w_c.new_ones(n_rays, 1), 1.0 - torch.cumsum(w_c.detach(), -1)], -1)
            bin_idx = torch.searchsorted(edges_c.contiguous(), t.contiguous(), right=True) - 1
            bin_idx = bin_idx.clamp(0, cfg.n_coarse)
            mask &= torch.gather(trans_edges, 1, bin_idx) > cfg.early_stop
    # fields with a cheap density (the grid): exact early termination from a fine density pre-pass
    w_f, out, n_f = shade(model.fine, pts, viewdirs, mask, edges, t, background, cfg,
                          cfg.early_stop if fine_split else 0.0, with_median=not train)
    out["weights"], out["edges"] = w_f, edges
    out["rgb_coarse"] = out_c["rgb"]
    out["opacity_coarse"] = out_c["opacity"]
    out["n_evals"] = n_c + n_f
    out["n_prepass"] = out_c["n_prepass"] + out["n_prepass"]
    return out


def shade(field, pts, viewdirs, mask, edges, t_mid, background, cfg: TrainConfig, early_stop: float,
          with_median: bool = False):
    """One pass: evaluate ``field`` at the masked samples, render weights, composite.

    For fields with separate ``density`` and ``color`` (the grid field), work no output needs is
    skipped: with ``early_stop > 0`` a density pass without gradients first drops the samples
    behind transmittance ``early_stop``; colour is evaluated only where the weight exceeds
    ``cfg.color_min_weight`` (elsewhere it contributes at most that weight times a colour).

    pts : (n_rays, n, 3), viewdirs : (n_rays, 3), mask : (n_rays, n) bool,
    edges : (n_rays, n + 1), t_mid : (n_rays, n).
    Returns weights (n_rays, n), the composite dict (with ``depth_median`` when ``with_median``:
    no training loss needs it), and field evaluations per ray (n_rays,), counting the pre-pass.
    """
    deltas = edges[:, 1:] - edges[:, :-1]
    split = has_split_color(field)
    n_pre = torch.zeros_like(mask[:, 0], dtype=torch.long)
    if split and early_stop > 0 and bool(mask.any()):
        n_pre = mask.sum(-1)
        with torch.no_grad():
            ri, si = mask.nonzero(as_tuple=True)
            s0 = pts.new_zeros(mask.shape).index_put((ri, si), field.density(pts[ri, si]).float())
            mask = mask & (render_transmittance(s0, deltas) > early_stop)
    if split:
        sigma = pts.new_zeros(mask.shape)
        if bool(mask.any()):
            ri, si = mask.nonzero(as_tuple=True)
            s = field.density(pts[ri, si]).float()
            _check_finite(s, "density")
            sigma = sigma.index_put((ri, si), s)
        w, _, _ = render_weights(sigma, deltas)
        cmask = mask & (w.detach() > cfg.color_min_weight) if cfg.color_min_weight > 0 else mask
        rgb = pts.new_zeros(*mask.shape, 3)
        if bool(cmask.any()):
            ri, si = cmask.nonzero(as_tuple=True)
            with _autocast(cfg, pts.device):
                c = field.color(pts[ri, si], viewdirs[ri])
            rgb = rgb.index_put((ri, si), c.float())
    else:
        sigma, rgb = eval_field_masked(field, pts, viewdirs, mask, cfg)
        w, _, _ = render_weights(sigma, deltas)
    # evaluations: the density-only pre-pass (if any) plus the main pass
    out = composite(w, rgb, t_mid, background)
    if with_median:
        with torch.no_grad():
            out["depth_median"] = median_depth(sigma.detach(), edges)
    out["n_prepass"] = n_pre
    return w, out, n_pre + mask.sum(-1)


def render_rays_reference(model, origins, dirs, cfg, background):
    """Slow twin of :func:`render_rays` at test time: every sample of every ray is evaluated.

    Same samples (midpoints, fixed quantiles), no box clipping skip, no occupancy, no early
    termination; samples outside the box have density 0 (as the box clip implies).
    """
    t_near, t_far, hit = ray_aabb(origins, dirs, model.aabb, model.near, model.far)
    viewdirs = F.normalize(dirs, dim=-1)
    t_c, edges_c = stratified_samples(t_near, t_far, cfg.n_coarse, perturb=False)
    ones_c = torch.ones_like(t_c, dtype=torch.bool)
    sigma_c, rgb_c = eval_field_masked(model.coarse, origins[:, None] + t_c[..., None] * dirs[:, None], viewdirs, ones_c, cfg)
    sigma_c = sigma_c * hit[:, None]
    w_c, _, _ = render_weights(sigma_c, edges_c[:, 1:] - edges_c[:, :-1])
    t_f = sample_pdf(edges_c, w_c, cfg.n_fine, deterministic=True)
    t, edges = merge_samples(t_c, t_f, t_near, t_far)
    ones = torch.ones_like(t, dtype=torch.bool)
    sigma, rgb = eval_field_masked(model.fine, origins[:, None] + t[..., None] * dirs[:, None], viewdirs, ones, cfg)
    sigma = sigma * hit[:, None]
    w, _, _ = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    out = composite(w, rgb, t, background)
    out["depth_median"] = median_depth(sigma, edges)
    return out


@torch.no_grad()
def render_image(
    model,
    c2w: Tensor,
    intrinsics,
    width: int,
    height: int,
    cfg: TrainConfig,
    background: Tensor,
    chunk: int | None = None,
) -> dict[str, Tensor]:
    """Render a full image in chunks of rays (bounded memory for any size).

    Returns ``rgb (height, width, 3)``, ``depth (height, width)`` (expected z-depth, 0 where
    empty), ``depth_median (height, width)`` (z-depth where the transmittance crosses 0.5, 0 where
    the opacity stays below 0.5), ``opacity (height, width)`` and ``n_evals (height, width)``, on the model's device.
    """
    chunk = chunk or cfg.chunk
    origins, dirs = image_rays(c2w.float(), intrinsics, width, height)
    outs = {"rgb": [], "depth": [], "depth_median": [], "opacity": [], "n_evals": []}
    for i in range(0, origins.shape[0], chunk):
        o = render_rays(model, origins[i : i + chunk], dirs[i : i + chunk], cfg, False, background)
        for k in outs:
            outs[k].append(o[k])
    res = {k: torch.cat(v) for k, v in outs.items()}
    return {
        "rgb": res["rgb"].view(height, width, 3),
        "depth": res["depth"].view(height, width),
        "depth_median": res["depth_median"].view(height, width),
        "opacity": res["opacity"].view(height, width),
        "n_evals": res["n_evals"].view(height, width),
    }
