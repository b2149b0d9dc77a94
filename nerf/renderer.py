"""The coarse/fine renderer: rays -> samples -> fields -> composited colour.

Two samplers, both coarse then fine (``RenderOptions.sampler``):

``"sparse"`` (the default for grid fields; ``render_rays_sparse``)
    The coarse pass marches each ray through the *occupied* cells of the occupancy grid only, at
    a step of ``march_step`` fine-grid voxels, producing a ragged set of samples packed flat
    (``nerf.march``). Their coarse densities are evaluated in growing groups along each ray
    (4, 8, 16, ... samples), and a ray stops once its transmittance falls below ``early_stop``.
    The fine pass draws ``n_fine + 1`` interval edges from the coarse weights (inverse transform
    sampling; weights at most ``color_min_weight`` count as 0; blurred as mip-NeRF's, each the
    mean of its max with either neighbour, so that the fine pass also covers the coarse interval
    in front of the first one that turned opaque: the coarser field's surface lags the fine one)
    and evaluates the fine field at the ``n_fine`` interval midpoints only. Colour is evaluated
    only where a sample's weight exceeds ``color_min_weight``. Rays that miss the box of occupied
    cells, or cross only empty cells, render the background with no evaluation at all; rays whose
    coarse weights are all below the threshold keep their coarse result (no fine pass).

``"dense"`` (PyTorch3D's NeRF; ``render_rays_dense``)
    ``n_coarse`` stratified samples over ``[near, far]`` clipped to the box, then ``n_fine``
    importance samples merged with them. Work is skipped by *masking* which samples the network
    evaluates: rays that miss the box, cells the occupancy grid marks empty, samples behind
    transmittance ``early_stop`` (exact for fields whose density is a cheap lookup, through a
    density-only pre-pass; for the MLP the fine pass uses the coarse transmittance, an
    approximation, and the coarse pass evaluates everything).

Each has a slow twin that evaluates every sample (``render_rays_sparse_reference``,
``render_rays_dense_reference``); tests check that the fast renderers give the same colours.

Every renderer returns ``n_evals (n_rays,)``: the points at which a field was evaluated for each
ray, every pass and pre-pass counted, and ``n_color (n_rays,)``: how many of them also had their
colour evaluated.
"""

from __future__ import annotations

import dataclasses
from contextlib import nullcontext
from typing import Protocol

import torch
from torch import Tensor
from torch.nn import functional as F

from nerf.march import (
    PackedSamples,
    accumulate_packed,
    blur_weights_packed,
    march_rays,
    rank_in_ray,
    render_weights_packed,
    sample_edges_packed,
    step_for_voxel,
)
from nerf.rays import camera_rays, image_rays, ray_aabb
from nerf.sampling import merge_samples, sample_pdf, stratified_samples
from nerf.volrend import (
    composite,
    median_depth,
    optical_thickness,
    render_transmittance,
    render_weights,
    termination_depth,
)


class Field(Protocol):
    """What the renderer needs of a radiance field (``nerf.fields``)."""

    cheap_density: bool  # density() costs a small part of a full evaluation (a grid lookup)

    def density(self, xyz_world: Tensor) -> Tensor: ...  # (n, 3) -> (n,)

    def color(self, xyz_world: Tensor, dirs_world: Tensor) -> Tensor: ...  # (n, 3), (n, 3) -> (n, 3)

    def __call__(self, xyz_world: Tensor, dirs_world: Tensor) -> tuple[Tensor, Tensor]: ...


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """How rays are sampled and which work is skipped (see the module docstring)."""

    sampler: str = "sparse"
    n_coarse: int = 64  # dense sampler: stratified samples per ray
    n_fine: int = 16  # fine samples per ray (sparse: resampled intervals; dense: merged)
    n_fine_test: int = 64  # n_fine when rendering with train=False (0 = n_fine)
    march_step: float = 2.0  # sparse sampler: coarse step in voxels of the fine grid
    early_stop: float = 1e-4  # stop a ray once its transmittance falls below this (0 = off)
    color_min_weight: float = 1e-4  # colour only where the weight exceeds this (0 = everywhere)
    bf16: bool = False  # bf16 autocast for the fields' MLPs
    chunk: int = 8192  # rays per chunk in render_image

    def __post_init__(self):
        if self.sampler not in ("sparse", "dense"):
            raise ValueError(f"sampler: must be 'sparse' or 'dense', got {self.sampler!r}")
        for name in ("n_coarse", "n_fine", "chunk"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        if self.n_fine_test < 0:
            raise ValueError(f"n_fine_test: must be >= 0, got {self.n_fine_test}")
        if not self.march_step > 0:
            raise ValueError(f"march_step: must be positive, got {self.march_step}")


def render_options(cfg) -> RenderOptions:
    """The render options of a run's ``TrainConfig``."""
    return RenderOptions(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(RenderOptions)})


def render_rays(
    model,
    origins: Tensor,
    dirs: Tensor,
    options: RenderOptions,
    *,
    background: Tensor,
    train: bool = False,
    generator: torch.Generator | None = None,
) -> dict[str, Tensor]:
    """Render a batch of rays with coarse and fine passes (the sampler of ``options``).

    Parameters
    ----------
    model : NeRFModel
        ``coarse`` and ``fine`` fields, ``aabb``, ``near``, ``far``, ``occupancy`` (or None).
    origins, dirs : (n_rays, 3)
        ``dirs`` need not be unit length; ``t`` is measured in units of ``|dirs|``.
    background : (3,) or (n_rays, 3)
    train : bool
        Jittered samples and random quantiles (True) or midpoints, fixed quantiles and
        ``options.n_fine_test`` fine samples (False).

    Returns
    -------
    dict with ``rgb (n_rays, 3)``, ``rgb_coarse (n_rays, 3)``, ``opacity (n_rays,)``,
    ``opacity_coarse (n_rays,)``, ``depth (n_rays,)`` (expected z-depth where ``dirs`` come from
    ``nerf.rays``), ``depth_median (n_rays,)`` (test time only: where the transmittance crosses
    0.5; 0 where the opacity stays below 0.5), the fine pass's ``weights (n_rays, n)`` and
    interval ``edges (n_rays, n + 1)`` (for the distortion loss; zero rows for rays without a
    fine pass), ``n_evals (n_rays,)`` and ``n_color (n_rays,)``.
    """
    background = background.expand(origins.shape[0], 3)
    if not train:
        options = test_options(options)
    fn = render_rays_sparse if options.sampler == "sparse" else render_rays_dense
    return fn(model, origins, dirs, options, background=background, train=train, generator=generator)


def test_options(options: RenderOptions) -> RenderOptions:
    """The options a test-time render uses: ``n_fine_test`` fine samples (unless 0)."""
    if options.n_fine_test > 0 and options.n_fine_test != options.n_fine:
        return dataclasses.replace(options, n_fine=options.n_fine_test)
    return options


def _autocast(bf16: bool, device: torch.device):
    if not bf16:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def _check_finite(x: Tensor, what: str) -> None:
    if not bool(torch.isfinite(x).all()):
        raise FloatingPointError(f"{what}: the field returned NaN or Inf")


def _density(field, pts: Tensor) -> Tensor:
    if pts.shape[0] == 0:
        return pts.new_zeros(0)
    s = field.density(pts).float()
    _check_finite(s, "density")
    return s


def _color(field, pts: Tensor, viewdirs: Tensor, bf16: bool) -> Tensor:
    if pts.shape[0] == 0:
        return pts.new_zeros(0, 3)
    with _autocast(bf16, pts.device):
        return field.color(pts, viewdirs).float()


def _active_occupancy(model):
    occ = model.occupancy
    return occ if (occ is not None and int(occ.n_updates) > 0) else None


# ============================================================================ the sparse sampler


def march_voxel(model) -> float:
    """World length of one voxel of the fine field's grid (the march step's unit)."""
    extent = float((model.aabb[1] - model.aabb[0]).max())
    res = getattr(model.fine, "res_density", None)
    if res is None:  # an MLP field has no grid: the occupancy grid's cells, else 1/128 of the box
        res = model.occupancy.resolution if model.occupancy is not None else 128
        return extent / res
    return extent / (res - 1)


def coarse_samples(
    model, origins: Tensor, dirs: Tensor, options: RenderOptions, train: bool, generator: torch.Generator | None = None
) -> PackedSamples:
    """The coarse pass's samples: a march through the occupied cells (all cells before the first
    occupancy update), clipped to the box of occupied cells and to ``[near, far]``."""
    occ = _active_occupancy(model)
    box = occ.occupied_box() if occ is not None else model.aabb
    t_near, t_far, hit = ray_aabb(origins, dirs, box, model.near, model.far)
    t_far = torch.where(hit, t_far, t_near)
    step = step_for_voxel(dirs, options.march_step * march_voxel(model))

    def points_at(ray_idx, t):
        return origins[ray_idx] + t[:, None] * dirs[ray_idx]

    return march_rays(
        t_near, t_far, step, points_at, occ.occupied if occ is not None else None, perturb=train, generator=generator
    )


def densities_until_opaque(
    field, pts: Tensor, samples: PackedSamples, early_stop: float, first: int = 4
) -> tuple[Tensor, Tensor]:
    """Evaluate the density along each ray in growing groups, stopping rays that turned opaque.

    Groups of ``first``, ``2 first``, ``4 first``, ... samples of every ray still alive are
    evaluated together; a ray stops after the group where its transmittance falls below
    ``early_stop`` (``early_stop <= 0``: everything at once). The evaluated samples are a prefix
    of each ray, so the result is exact up to that transmittance.

    Parameters
    ----------
    pts : (n, 3) the packed samples' points

    Returns
    -------
    idx : (m,) long, sorted: the evaluated samples (positions in ``samples``)
    sigma : (m,) their densities (with gradient when enabled)
    """
    n = len(samples)
    if early_stop <= 0 or n == 0:
        return torch.arange(n, device=pts.device), _density(field, pts)
    ri, deltas = samples.ray_indices, samples.t_ends - samples.t_starts
    rank = rank_in_ray(ri, samples.n_rays)
    counts = samples.counts()
    alive = counts > 0
    tau = torch.zeros(samples.n_rays, dtype=torch.float64, device=pts.device)
    parts_idx, parts_sigma = [], []
    lo, size = 0, first
    while True:
        sel = ((rank >= lo) & (rank < lo + size) & alive[ri]).nonzero().squeeze(1)
        if sel.numel() == 0:
            break
        s = _density(field, pts[sel])
        parts_idx.append(sel)
        parts_sigma.append(s)
        tau.index_add_(0, ri[sel], optical_thickness(s.detach(), deltas[sel]).double())
        lo, size = lo + size, 2 * size
        alive &= (counts > lo) & (torch.exp(-tau) > early_stop)
    idx, order = torch.sort(torch.cat(parts_idx))
    return idx, torch.cat(parts_sigma)[order]


def _composite_packed(field, pts, viewdirs, samples: PackedSamples, sigma, background, options):
    """Weights, colour where the weight matters, and the per-ray composite of packed samples."""
    w, _ = render_weights_packed(sigma, samples)
    ri, n_rays = samples.ray_indices, samples.n_rays
    cm = (w.detach() > options.color_min_weight).nonzero().squeeze(1)
    rgb = _color(field, pts[cm], viewdirs[ri[cm]], options.bf16)
    opacity = accumulate_packed(w, None, ri, n_rays)
    color = accumulate_packed(w[cm], rgb, ri[cm], n_rays) + (1.0 - opacity).clamp_min(0)[:, None] * background
    depth_sum = accumulate_packed(w * termination_depth(sigma, samples.t_starts, samples.t_ends), None, ri, n_rays)
    depth = torch.where(opacity > 1e-6, depth_sum / opacity.clamp_min(1e-6), torch.zeros_like(opacity))
    n_color = torch.bincount(ri[cm], minlength=n_rays)
    return w, {"rgb": color, "opacity": opacity, "depth": depth, "n_color": n_color}


def _fine_pass(field, origins, dirs, viewdirs, edges, background, options, with_median):
    """Evaluate ``field`` at the midpoints of ``edges (m, k + 1)`` and composite: dense (m, k).

    A field with ``interval_thickness`` (``SDFGridField``) gives each interval's optical thickness
    from its two edges instead, as the constant density ``tau / delta`` over it."""
    t = 0.5 * (edges[:, 1:] + edges[:, :-1])
    pts = origins[:, None] + t[..., None] * dirs[:, None]
    m, k = t.shape
    deltas = edges[:, 1:] - edges[:, :-1]
    if hasattr(field, "interval_thickness"):
        tau = field.interval_thickness(origins[:, None] + edges[..., None] * dirs[:, None])
        _check_finite(tau, "density")
        sigma = torch.where(deltas > 0, tau / deltas.clamp_min(1e-30), torch.zeros_like(tau))
    else:
        sigma = _density(field, pts.reshape(-1, 3)).view(m, k)
    w, _, _ = render_weights(sigma, deltas)
    cmask = w.detach() > options.color_min_weight
    ci, ck = cmask.nonzero(as_tuple=True)
    rgb = pts.new_zeros(m, k, 3).index_put((ci, ck), _color(field, pts[ci, ck], viewdirs[ci], options.bf16))
    out = composite(w, rgb, termination_depth(sigma, edges[:, :-1], edges[:, 1:]), background)
    if with_median:
        with torch.no_grad():
            out["depth_median"] = median_depth(sigma.detach(), edges)
    out["n_color"] = cmask.sum(-1)
    return w, out


def render_rays_sparse(
    model, origins, dirs, options: RenderOptions, *, background, train=False, generator=None
) -> dict[str, Tensor]:
    """The sparse sampler (module docstring); arguments and outputs as :func:`render_rays`."""
    n_rays = origins.shape[0]
    viewdirs = F.normalize(dirs, dim=-1)
    march = coarse_samples(model, origins, dirs, options, train, generator)
    pts_all = origins[march.ray_indices] + march.t_mid[:, None] * dirs[march.ray_indices]
    idx, sigma_c = densities_until_opaque(model.coarse, pts_all, march, options.early_stop)
    coarse = march.select(idx)
    w_c, out_c = _composite_packed(model.coarse, pts_all[idx], viewdirs, coarse, sigma_c, background, options)
    # --- fine pass: intervals resampled from the coarse weights that matter, blurred
    w_pdf = torch.where(w_c.detach() > options.color_min_weight, w_c.detach(), torch.zeros_like(w_c))
    w_pdf = blur_weights_packed(w_pdf, coarse.ray_indices)
    has_mass = accumulate_packed(w_pdf, None, coarse.ray_indices, n_rays) > 0
    fr = has_mass.nonzero().squeeze(1)
    edges = sample_edges_packed(coarse, w_pdf, fr, options.n_fine + 1, deterministic=not train, generator=generator)
    w_f, out_f = _fine_pass(
        model.fine, origins[fr], dirs[fr], viewdirs[fr], edges, background[fr], options, with_median=not train
    )
    out = {key: out_c[key].index_put((fr,), out_f[key]) for key in ("rgb", "opacity", "depth")}
    out["rgb_coarse"], out["opacity_coarse"] = out_c["rgb"], out_c["opacity"]
    out["weights"] = w_f.new_zeros(n_rays, options.n_fine).index_put((fr,), w_f)
    out["edges"] = edges.new_zeros(n_rays, options.n_fine + 1).index_put((fr,), edges)
    if not train:
        out["depth_median"] = out_c["depth"].new_zeros(n_rays).index_put((fr,), out_f["depth_median"])
    n_fine = has_mass.long() * (options.n_fine + int(hasattr(model.fine, "interval_thickness")))  # SDF: the edges
    out["n_evals"] = coarse.counts() + n_fine
    out["n_color"] = out_c["n_color"] + torch.zeros_like(n_fine).index_put((fr,), out_f["n_color"])
    return out


def render_rays_sparse_reference(model, origins, dirs, options: RenderOptions, background) -> dict[str, Tensor]:
    """Slow twin of :func:`render_rays_sparse` at test time: every step of every ray evaluated.

    The same march over the whole box (no occupancy grid, no early termination), dense tensors
    and ``nerf.volrend``'s dense compositing for the coarse pass, colour everywhere; the fine
    pass resamples from all coarse weights above ``color_min_weight``, as the fast renderer.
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
    pts = origins[:, None] + tm[..., None] * dirs[:, None]
    sigma = model.coarse.density(pts.reshape(-1, 3)).view(tm.shape) * valid
    w_dense, _, _ = render_weights(sigma, (t1 - t0) * valid)
    rgb = model.coarse.color(pts.reshape(-1, 3), viewdirs[:, None].expand_as(pts).reshape(-1, 3)).view(*tm.shape, 3)
    out_c = composite(w_dense, rgb, termination_depth(sigma, t0, t1), background)
    ri, ki = valid.nonzero(as_tuple=True)
    packed = PackedSamples(ri, t0[ri, ki], t1[ri, ki], tm[ri, ki], n_rays)
    w = w_dense[ri, ki]
    w_pdf = torch.where(w > options.color_min_weight, w, torch.zeros_like(w))
    w_pdf = blur_weights_packed(w_pdf, ri)
    fr = (accumulate_packed(w_pdf, None, ri, n_rays) > 0).nonzero().squeeze(1)
    edges = sample_edges_packed(packed, w_pdf, fr, options.n_fine + 1, deterministic=True)
    full = dataclasses.replace(options, color_min_weight=0.0)
    _, out_f = _fine_pass(model.fine, origins[fr], dirs[fr], viewdirs[fr], edges, background[fr], full, True)
    out = {key: out_c[key].index_put((fr,), out_f[key]) for key in ("rgb", "opacity", "depth")}
    out["depth_median"] = origins.new_zeros(n_rays).index_put((fr,), out_f["depth_median"])
    out["rgb_coarse"] = out_c["rgb"]
    return out


# ============================================================================ the dense sampler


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
    with _autocast(bf16, pts.device):
        s, c = field(pts[ray_idx, s_idx], viewdirs[ray_idx])
    _check_finite(s, "density")
    sigma = sigma.index_put((ray_idx, s_idx), s.float())
    rgb = rgb.index_put((ray_idx, s_idx), c.float())
    return sigma, rgb


def _occupied_mask(occ, hit: Tensor, pts: Tensor) -> Tensor:
    mask = hit[:, None].expand(pts.shape[:2]).clone()
    if occ is not None:
        mask &= occ.occupied(pts.reshape(-1, 3)).view_as(mask)
    return mask


def render_rays_dense(
    model, origins, dirs, options: RenderOptions, *, background, train=False, generator=None
) -> dict[str, Tensor]:
    """The dense sampler (module docstring); arguments and outputs as :func:`render_rays`."""
    n_rays = origins.shape[0]
    t_near, t_far, hit = ray_aabb(origins, dirs, model.aabb, model.near, model.far)
    viewdirs = F.normalize(dirs, dim=-1)
    occ = _active_occupancy(model)
    # --- coarse pass: stratified samples in the clipped interval, only in occupied cells
    t_c, edges_c = stratified_samples(t_near, t_far, options.n_coarse, perturb=train, generator=generator)
    pts_c = origins[:, None] + t_c[..., None] * dirs[:, None]
    mask_c = _occupied_mask(occ, hit, pts_c)
    w_c, out_c = dense_pass(model.coarse, pts_c, viewdirs, mask_c, edges_c, background, options, options.early_stop)
    # --- fine pass: importance samples from the coarse weights, merged with the coarse samples
    t_f = sample_pdf(edges_c, w_c, options.n_fine, deterministic=not train, generator=generator)
    t, edges = merge_samples(t_c, t_f, t_near, t_far)
    pts = origins[:, None] + t[..., None] * dirs[:, None]
    mask = _occupied_mask(occ, hit, pts)
    cheap = model.fine.cheap_density
    if options.early_stop > 0 and not cheap:
        # fields whose density costs a full forward (the MLP): estimate the fine transmittance by
        # the coarse pass's at the start of the coarse bin holding each sample (an approximation)
        with torch.no_grad():
            trans_edges = torch.cat([w_c.new_ones(n_rays, 1), 1.0 - torch.cumsum(w_c.detach(), -1)], -1)
            bin_idx = torch.searchsorted(edges_c.contiguous(), t.contiguous(), right=True) - 1
            mask &= torch.gather(trans_edges, 1, bin_idx.clamp(0, options.n_coarse)) > options.early_stop
    # fields with a cheap density (the grid): exact early termination from a fine density pre-pass
    w_f, out = dense_pass(
        model.fine,
        pts,
        viewdirs,
        mask,
        edges,
        background,
        options,
        options.early_stop if cheap else 0.0,
        with_median=not train,
    )
    out["weights"], out["edges"] = w_f, edges
    out["rgb_coarse"], out["opacity_coarse"] = out_c["rgb"], out_c["opacity"]
    out["n_evals"] = out_c["n_evals"] + out["n_evals"]
    out["n_prepass"] = out_c["n_prepass"] + out["n_prepass"]
    out["n_color"] = out_c["n_color"] + out["n_color"]
    return out


def dense_pass(
    field,
    pts,
    viewdirs,
    mask,
    edges,
    background,
    options: RenderOptions,
    early_stop: float,
    with_median: bool = False,
):
    """One pass of the dense sampler: evaluate ``field`` at the masked samples, weights, composite.

    For fields with a cheap density (the grid field), work no output needs is skipped: with
    ``early_stop > 0`` a density pass without gradients first drops the samples behind
    transmittance ``early_stop``; colour is evaluated only where the weight exceeds
    ``options.color_min_weight`` (elsewhere it contributes at most that weight times a colour).

    pts : (n_rays, n, 3), viewdirs : (n_rays, 3), mask : (n_rays, n) bool,
    edges : (n_rays, n + 1).
    Returns weights (n_rays, n) and the composite dict (with ``depth_median`` when
    ``with_median``, ``n_evals`` counting the pre-pass, and ``n_color``).
    """
    deltas = edges[:, 1:] - edges[:, :-1]
    n_pre = torch.zeros_like(mask[:, 0], dtype=torch.long)
    if field.cheap_density and early_stop > 0 and bool(mask.any()):
        n_pre = mask.sum(-1)
        with torch.no_grad():
            ri, si = mask.nonzero(as_tuple=True)
            s0 = pts.new_zeros(mask.shape).index_put((ri, si), field.density(pts[ri, si]).float())
            mask = mask & (render_transmittance(s0, deltas) > early_stop)
    if field.cheap_density:
        ri, si = mask.nonzero(as_tuple=True)
        sigma = pts.new_zeros(mask.shape).index_put((ri, si), _density(field, pts[ri, si]))
        w, _, _ = render_weights(sigma, deltas)
        cmask = mask & (w.detach() > options.color_min_weight) if options.color_min_weight > 0 else mask
        ri, si = cmask.nonzero(as_tuple=True)
        rgb = pts.new_zeros(*mask.shape, 3).index_put((ri, si), _color(field, pts[ri, si], viewdirs[ri], options.bf16))
    else:
        sigma, rgb = eval_field_masked(field, pts, viewdirs, mask, options.bf16)
        w, _, _ = render_weights(sigma, deltas)
        cmask = mask
    out = composite(w, rgb, termination_depth(sigma, edges[:, :-1], edges[:, 1:]), background)
    if with_median:
        with torch.no_grad():
            out["depth_median"] = median_depth(sigma.detach(), edges)
    out["n_evals"] = n_pre + mask.sum(-1)
    out["n_prepass"] = n_pre
    out["n_color"] = cmask.sum(-1)
    return w, out


def render_rays_dense_reference(model, origins, dirs, options: RenderOptions, background):
    """Slow twin of :func:`render_rays_dense` at test time: every sample of every ray is evaluated.

    Same samples (midpoints, fixed quantiles), no box clipping skip, no occupancy, no early
    termination; samples outside the box have density 0 (as the box clip implies).
    """
    options = test_options(options)
    background = background.expand(origins.shape[0], 3)
    t_near, t_far, hit = ray_aabb(origins, dirs, model.aabb, model.near, model.far)
    viewdirs = F.normalize(dirs, dim=-1)
    t_c, edges_c = stratified_samples(t_near, t_far, options.n_coarse, perturb=False)
    pts_c = origins[:, None] + t_c[..., None] * dirs[:, None]
    sigma_c, _ = eval_field_masked(model.coarse, pts_c, viewdirs, torch.ones_like(t_c, dtype=torch.bool))
    w_c, _, _ = render_weights(sigma_c * hit[:, None], edges_c[:, 1:] - edges_c[:, :-1])
    t_f = sample_pdf(edges_c, w_c, options.n_fine, deterministic=True)
    t, edges = merge_samples(t_c, t_f, t_near, t_far)
    pts = origins[:, None] + t[..., None] * dirs[:, None]
    sigma, rgb = eval_field_masked(model.fine, pts, viewdirs, torch.ones_like(t, dtype=torch.bool))
    sigma = sigma * hit[:, None]
    w, _, _ = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    out = composite(w, rgb, termination_depth(sigma, edges[:, :-1], edges[:, 1:]), background)
    out["depth_median"] = median_depth(sigma, edges)
    return out


# ============================================================================ whole images


@torch.no_grad()
def render_image(
    model,
    c2w: Tensor,
    intrinsics,
    width: int,
    height: int,
    cfg,
    background: Tensor,
    chunk: int | None = None,
    supersample: int = 1,
) -> dict[str, Tensor]:
    """Render a full image as a run's ``cfg`` (a ``TrainConfig`` or ``RenderOptions``) says, in
    chunks of rays (bounded memory for any size).

    ``supersample = k > 1`` anti-aliases edges: at the pixels that :func:`edge_pixels` finds in the
    pixel-centre render, ``rgb`` and ``opacity`` are the mean of a ``k x k`` grid of rays over the
    pixel (a box filter, as datagen's ``--supersample`` makes its images); elsewhere the centre ray
    stands for them. Depths stay the centre ray's (datagen's depth maps are too).

    Returns ``rgb (height, width, 3)``, ``depth (height, width)`` (expected z-depth, 0 where
    empty), ``depth_median (height, width)`` (z-depth where the transmittance crosses 0.5, 0 where
    the opacity stays below 0.5), ``opacity (height, width)``, ``n_evals (height, width)`` and
    ``n_color (height, width)`` (the edge pixels' subpixel rays added), on the model's device.
    """
    options = cfg if isinstance(cfg, RenderOptions) else render_options(cfg)
    chunk = chunk or options.chunk
    origins, dirs = image_rays(c2w.float(), intrinsics, width, height)
    out = _render_chunks(model, origins, dirs, options, background, chunk)
    out = {k: v.view(height, width, *((3,) if k == "rgb" else ())) for k, v in out.items()}
    if supersample > 1:
        _supersample_edges(model, c2w.float(), intrinsics, out, options, background, chunk, supersample)
    return out


_IMAGE_KEYS = ("rgb", "depth", "depth_median", "opacity", "n_evals", "n_color")


def _render_chunks(model, origins: Tensor, dirs: Tensor, options, background, chunk: int) -> dict[str, Tensor]:
    """:func:`render_rays` over ``(n, 3)`` rays in chunks of ``chunk``: each key of ``_IMAGE_KEYS``
    as ``(n, ...)``."""
    outs: dict[str, list[Tensor]] = {k: [] for k in _IMAGE_KEYS}
    for i in range(0, origins.shape[0], chunk):
        o = render_rays(model, origins[i : i + chunk], dirs[i : i + chunk], options, background=background)
        for k in _IMAGE_KEYS:
            outs[k].append(o[k])
    return {k: torch.cat(v) for k, v in outs.items()}


def edge_pixels(opacity: Tensor, depth_median: Tensor, opacity_tol: float = 0.02, depth_tol: float = 0.05) -> Tensor:
    """Pixels whose footprint may straddle a silhouette or a depth step: ``(h, w) bool``.

    A pixel is an edge pixel when, over its 3x3 neighbourhood, the opacity ranges over more than
    ``opacity_tol``, or the median depth (where it exists) over more than ``depth_tol`` of its
    own value. ``opacity, depth_median : (h, w)``.
    """

    def window_max(x: Tensor) -> Tensor:
        return F.max_pool2d(x[None, None], 3, 1, 1)[0, 0]

    has = depth_median > 0
    # max - min over the neighbours with a median (a pixel without one counts as 0 in the max and
    # -inf in the max of -d); only pixels that have one themselves are tested
    d_range = window_max(torch.where(has, depth_median, 0.0)) + window_max(
        torch.where(has, -depth_median, float("-inf"))
    )
    step = has & (d_range > depth_tol * depth_median)
    return (window_max(opacity) + window_max(-opacity) > opacity_tol) | step


def _supersample_edges(model, c2w, intrinsics, out: dict, options, background, chunk: int, k: int) -> None:
    """Replace ``rgb`` and ``opacity`` of :func:`edge_pixels` in ``out`` (an image render) by the
    mean of ``k x k`` rays over each pixel, in place; count their evaluations."""
    rows, cols = edge_pixels(out["opacity"], out["depth_median"]).nonzero(as_tuple=True)
    if rows.numel() == 0:
        return
    c2w = c2w.to(rows.device)
    offs = (torch.arange(k, device=c2w.device, dtype=c2w.dtype) + 0.5) / k
    ou, ov = offs[None, :].expand(k, k).reshape(-1), offs[:, None].expand(k, k).reshape(-1)
    u = (cols.to(c2w.dtype)[:, None] + ou[None]).reshape(-1)
    v = (rows.to(c2w.dtype)[:, None] + ov[None]).reshape(-1)
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    origins, dirs = camera_rays(c2w.unsqueeze(0), fx, fy, cx, cy, u, v)
    sub = _render_chunks(model, origins, dirs, options, background, chunk)
    n = rows.numel()
    out["rgb"][rows, cols] = sub["rgb"].view(n, k * k, 3).mean(1)
    out["opacity"][rows, cols] = sub["opacity"].view(n, k * k).mean(1)
    for key in ("n_evals", "n_color"):
        out[key][rows, cols] += sub[key].view(n, k * k).sum(1)
