"""Sparse sampling: ray marching through occupied cells, packed samples, packed compositing.

A batch of rays with different numbers of samples is stored *packed* (nerfacc's layout): flat
arrays of all samples, sorted by ray and then by ``t``, with ``ray_indices (n,)`` saying which ray
each sample belongs to. A ray with no samples simply has no entries. nerfacc's packed functions
need CUDA; these are pure PyTorch and run on any device.

Every function here is plain and works on tensors; ``tests/test_nerf_march.py`` checks each one
against a naive per-ray loop or the dense functions of ``nerf.render.volrend``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from nerf.render.volrend import optical_thickness


@dataclass(frozen=True)
class PackedSamples:
    """Samples of ``n_rays`` rays packed flat, sorted by ray and then by ``t``.

    Attributes
    ----------
    ray_indices : (n,) long
        The ray of each sample, non-decreasing.
    t_starts, t_ends : (n,)
        The interval of each sample in the ray parameter (``t_starts < t_ends``).
    t_mid : (n,)
        Where in its interval each sample is taken (the density is constant over the interval).
    n_rays : int
    """

    ray_indices: Tensor
    t_starts: Tensor
    t_ends: Tensor
    t_mid: Tensor
    n_rays: int

    def __len__(self) -> int:
        return int(self.ray_indices.shape[0])

    def select(self, idx: Tensor) -> PackedSamples:
        """The samples at sorted positions ``idx (m,)`` (still packed)."""
        return PackedSamples(self.ray_indices[idx], self.t_starts[idx], self.t_ends[idx], self.t_mid[idx], self.n_rays)

    def counts(self) -> Tensor:
        """Samples per ray, (n_rays,) long."""
        return torch.bincount(self.ray_indices, minlength=self.n_rays)


def march_rays(
    t_near: Tensor,
    t_far: Tensor,
    step: Tensor,
    points_at: Callable[[Tensor, Tensor], Tensor] | None = None,
    occupied: Callable[[Tensor], Tensor] | None = None,
    perturb: bool = False,
    generator: torch.Generator | None = None,
) -> PackedSamples:
    """March every ray from ``t_near`` to ``t_far`` in steps of ``step``; keep occupied samples.

    Ray ``i`` has the intervals ``[t_near_i + k step_i, min(t_near_i + (k + 1) step_i, t_far_i)]``
    for ``k = 0, 1, ...`` while the start is below ``t_far_i``; each sample is taken at the middle
    of its interval, or (``perturb``) at a uniformly random point of it. With ``occupied`` given,
    only the samples whose point lies in an occupied cell are kept.

    Parameters
    ----------
    t_near, t_far : (n_rays,)
        Rays with ``t_far <= t_near`` get no samples.
    step : (n_rays,) > 0
        Step in the ray parameter (a world distance divided by ``|dir|``).
    points_at : callable (m,) ray indices, (m,) t -> (m, 3) world points
        Needed with ``occupied``.
    occupied : callable (m, 3) -> (m,) bool, optional

    Returns
    -------
    PackedSamples
    """
    n_rays = t_near.shape[0]
    length = (t_far - t_near).clamp_min(0)
    n_steps = torch.ceil(length / step).long()
    n_max = int(n_steps.max()) if n_rays else 0
    if n_max == 0:
        empty = t_near.new_zeros(0)
        return PackedSamples(torch.zeros(0, dtype=torch.long, device=t_near.device), empty, empty, empty, n_rays)
    k = torch.arange(n_max, device=t_near.device)
    ray_idx, k_idx = (k[None, :] < n_steps[:, None]).nonzero(as_tuple=True)
    t0 = t_near[ray_idx] + k_idx.to(t_near.dtype) * step[ray_idx]
    t1 = torch.minimum(t0 + step[ray_idx], t_far[ray_idx])
    if perturb:
        r = torch.rand(t0.shape, generator=generator, device=t0.device, dtype=t0.dtype)
    else:
        r = torch.full_like(t0, 0.5)
    tm = t0 + (t1 - t0) * r
    keep = t1 > t0
    if occupied is not None:
        if points_at is None:
            raise ValueError("march_rays: occupied needs points_at")
        keep &= occupied(points_at(ray_idx, tm))
    idx = keep.nonzero().squeeze(1)
    return PackedSamples(ray_idx[idx], t0[idx], t1[idx], tm[idx], n_rays)


def ray_starts(ray_indices: Tensor, n_rays: int) -> tuple[Tensor, Tensor]:
    """First packed position of each ray and its count: two (n_rays,) long tensors."""
    counts = torch.bincount(ray_indices, minlength=n_rays)
    return torch.cumsum(counts, 0) - counts, counts


def rank_in_ray(ray_indices: Tensor, n_rays: int) -> Tensor:
    """Position of each packed sample within its ray (0 for the first): (n,) long."""
    starts, _ = ray_starts(ray_indices, n_rays)
    return torch.arange(ray_indices.shape[0], device=ray_indices.device) - starts[ray_indices]


def exclusive_sum_packed(values: Tensor, ray_indices: Tensor, n_rays: int) -> Tensor:
    """``sum_{j<k} v_j`` over the earlier samples of the same ray: (n,) -> (n,).

    One global cumulative sum in float64 (so that a ray's sum is not lost next to the sums of
    the rays before it) minus its value at each ray's first sample; non-negative for ``v >= 0``.
    """
    if values.shape[0] == 0:
        return values
    cs = torch.cumsum(values.double(), 0) - values.double()
    starts, _ = ray_starts(ray_indices, n_rays)
    first = cs[starts.clamp(max=values.shape[0] - 1)]
    return (cs - first[ray_indices]).clamp_min(0).to(values.dtype)


def render_weights_packed(sigma: Tensor, samples: PackedSamples) -> tuple[Tensor, Tensor]:
    """Compositing weights of packed samples (nerfacc ``render_weight_from_density``).

    sigma : (n,) >= 0. Returns ``weights (n,)`` (``T_k alpha_k``, summing to at most 1 per ray)
    and ``transmittance (n,)`` (before each sample), with the numerics of ``nerf.render.volrend``.
    """
    tau = optical_thickness(sigma, samples.t_ends - samples.t_starts)
    trans = torch.exp(-exclusive_sum_packed(tau, samples.ray_indices, samples.n_rays))
    return trans * -torch.expm1(-tau), trans


def accumulate_packed(weights: Tensor, values: Tensor | None, ray_indices: Tensor, n_rays: int) -> Tensor:
    """Per-ray sum of ``weights (n,)`` times ``values (n, c)`` -> (n_rays, c); opacity (n_rays,) for None."""
    if values is None:
        return weights.new_zeros(n_rays).index_add(0, ray_indices, weights)
    out = values.new_zeros(n_rays, values.shape[-1])
    return out.index_add(0, ray_indices, weights[:, None] * values)


def blur_weights_packed(weights: Tensor, ray_indices: Tensor) -> Tensor:
    """mip-NeRF's blur of a pdf before resampling, on packed samples: each weight becomes the mean
    of its max with the previous and its max with the next sample of the same ray, so the mass of
    a sample spreads into its neighbours (a surface just before the first sample that saw it is
    still resampled).

    weights : (n,), ray_indices : (n,) sorted -> (n,)
    """
    same_prev = torch.zeros_like(ray_indices, dtype=torch.bool)
    same_prev[1:] = ray_indices[1:] == ray_indices[:-1]
    prev = torch.where(same_prev, weights.roll(1), torch.zeros_like(weights))
    same_next = torch.zeros_like(same_prev)
    same_next[:-1] = same_prev[1:]
    nxt = torch.where(same_next, weights.roll(-1), torch.zeros_like(weights))
    return 0.5 * (torch.maximum(prev, weights) + torch.maximum(weights, nxt))


def sample_edges_packed(
    samples: PackedSamples,
    weights: Tensor,
    rays: Tensor,
    n_edges: int,
    deterministic: bool,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Importance-sample interval edges from the packed weights (inverse transform sampling).

    Each ray's weights define a piecewise-constant pdf over its sample intervals (gaps between
    intervals have no mass). The first edge is the start of the ray's first interval of positive
    weight, the last the end of its last one, and the ``n_edges - 2`` inner edges sit at the
    quantiles ``k / (n_edges - 1)``, each jittered uniformly by up to half a stratum when not
    ``deterministic`` (stratified, still sorted).

    Parameters
    ----------
    samples : PackedSamples
    weights : (n,) >= 0 (detached here: no gradient flows through sample positions)
    rays : (m,) long
        The rays to sample; each must have a positive total weight.
    n_edges : int >= 2

    Returns
    -------
    edges : (m, n_edges), sorted along the last axis.
    """
    if n_edges < 2:
        raise ValueError(f"sample_edges_packed: n_edges must be >= 2, got {n_edges}")
    m, dev = rays.shape[0], weights.device
    if m == 0:
        return weights.new_zeros(0, n_edges)
    t0, t1, key_start, key_end, starts, last = _cdf_keys(samples, weights, rays)
    n_inner = n_edges - 2
    q = torch.arange(1, n_inner + 1, device=dev, dtype=torch.float64) / (n_edges - 1)
    q = q.expand(m, n_inner)
    if not deterministic and n_inner > 0:
        r = torch.rand(m, n_inner, generator=generator, device=dev, dtype=torch.float64)
        q = q + (r - 0.5) / (n_edges - 1)
    key = torch.arange(m, device=dev, dtype=torch.float64)[:, None] + q.clamp(1e-12, 1.0 - 1e-12)
    b = torch.searchsorted(key_end, key.reshape(-1), right=True).clamp(max=key_end.shape[0] - 1)
    b = torch.minimum(torch.maximum(b, starts.repeat_interleave(n_inner)), last.repeat_interleave(n_inner))
    frac = ((key.reshape(-1) - key_start[b]) / (key_end[b] - key_start[b]).clamp_min(1e-300)).clamp(0, 1)
    inner = (t0[b] + frac * (t1[b] - t0[b])).view(m, n_inner)
    edges = torch.cat([t0[starts][:, None], inner, t1[last][:, None]], dim=1)
    edges = torch.cummax(edges, dim=1).values  # sorted despite rounding
    return edges.to(samples.t_starts.dtype)


def _cdf_keys(samples: PackedSamples, weights: Tensor, rays: Tensor):
    """The intervals of positive weight of the selected ``rays (m,)``, renumbered ``0..m-1``, with
    one sorted float64 key for all of them: the ray's number plus its cdf at each interval's start
    and end. Returns ``t0, t1, key_start, key_end`` (k,) and each ray's first and last position."""
    m, dev = rays.shape[0], weights.device
    ordinal = torch.full((samples.n_rays,), -1, dtype=torch.long, device=dev)
    ordinal[rays] = torch.arange(m, device=dev)
    w = weights.detach().double()
    keep = ((ordinal[samples.ray_indices] >= 0) & (w > 0)).nonzero().squeeze(1)
    ri, wk = ordinal[samples.ray_indices[keep]], w[keep]  # rays renumbered 0..m-1, sorted
    total = torch.zeros(m, dtype=torch.float64, device=dev).index_add(0, ri, wk)
    if bool((total <= 0).any()):
        raise ValueError("sample_edges_packed: a selected ray has no positive weight")
    cdf_end = (exclusive_sum_packed(wk, ri, m) + wk) / total[ri]
    starts, counts = ray_starts(ri, m)
    last = starts + counts - 1
    cdf_end[last] = 1.0
    key_end = ri.double() + cdf_end
    t0, t1 = samples.t_starts[keep].double(), samples.t_ends[keep].double()
    return t0, t1, key_end - wk / total[ri], key_end, starts, last


def step_for_voxel(dirs: Tensor, voxel_world: float) -> Tensor:
    """The ray-parameter step (n_rays,) that moves ``voxel_world`` world units along ``dirs (n_rays, 3)``."""
    return voxel_world / dirs.norm(dim=-1).clamp_min(1e-12)
