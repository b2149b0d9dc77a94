"""Sampling along rays: stratified (coarse) and importance (fine) samples.

Samples are described by interval edges in the ray parameter ``t`` (z-depth, see ``nerf.render.rays``):
a ray with ``n`` samples has ``edges (n + 1,)`` and sample points ``t (n,)`` with
``edges[k] <= t[k] <= edges[k + 1]``; the density at ``t[k]`` is taken as constant over the
interval, so ``deltas = diff(edges)`` are finite (no "infinite last interval").
"""

from __future__ import annotations

import torch
from torch import Tensor


def stratified_samples(
    t_near: Tensor, t_far: Tensor, n_samples: int, perturb: bool, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor]:
    """Coarse samples: ``n_samples`` equal bins in ``[t_near, t_far]``.

    Parameters
    ----------
    t_near, t_far : (n_rays,)
    perturb : bool
        True: one uniformly jittered point per bin (training); False: the bin midpoints.

    Returns
    -------
    t : (n_rays, n_samples)
        Sample points, sorted.
    edges : (n_rays, n_samples + 1)
        Bin edges.
    """
    u = torch.linspace(0.0, 1.0, n_samples + 1, device=t_near.device, dtype=t_near.dtype)
    edges = t_near[:, None] + (t_far - t_near)[:, None] * u
    if perturb:
        r = torch.rand(t_near.shape[0], n_samples, device=t_near.device, dtype=t_near.dtype, generator=generator)
    else:
        r = torch.full((t_near.shape[0], n_samples), 0.5, device=t_near.device, dtype=t_near.dtype)
    t = edges[:, :-1] + (edges[:, 1:] - edges[:, :-1]) * r
    return t, edges


def check_weights(weights: Tensor) -> None:
    """Raise ValueError for negative or non-finite weights (importance sampling needs a pdf)."""
    if not torch.isfinite(weights).all():
        raise ValueError(f"importance sampling: weights of shape {tuple(weights.shape)} contain NaN or Inf")
    if (weights < 0).any():
        raise ValueError(f"importance sampling: weights of shape {tuple(weights.shape)} contain negative values")


def sample_pdf(
    edges: Tensor,
    weights: Tensor,
    n_samples: int,
    deterministic: bool,
    generator: torch.Generator | None = None,
    eps: float = 1e-5,
) -> Tensor:
    """Inverse-transform sampling of a piecewise-constant pdf (PyTorch3D ``sample_pdf``).

    Parameters
    ----------
    edges : (n_rays, n_bins + 1)
        Sorted bin edges.
    weights : (n_rays, n_bins)
        Non-negative, finite. ``eps`` is added to each so that all-zero weights give uniform
        samples and zero-width bins are harmless.
    deterministic : bool
        True: evenly spaced quantiles (reproducible); False: uniform random quantiles.

    Returns
    -------
    t : (n_rays, n_samples)
        Sorted samples in ``[edges[:, 0], edges[:, -1]]``, detached (no gradient through the
        sample positions).
    """
    check_weights(weights)
    edges = edges.detach()
    w = weights.detach().to(torch.float64 if edges.dtype == torch.float64 else torch.float32)
    # normalise first so that 1e30 spikes cannot overflow the sum
    w = w / w.amax(dim=-1, keepdim=True).clamp_min(1e-30)
    w = w + eps
    pdf = w / w.sum(dim=-1, keepdim=True)
    cdf = torch.cumsum(pdf, dim=-1).clamp(max=1.0)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], dim=-1)  # (n_rays, n_bins + 1)
    cdf[:, -1] = 1.0
    n_rays = edges.shape[0]
    if deterministic:
        u = torch.linspace(0.0, 1.0, n_samples + 2, device=edges.device, dtype=cdf.dtype)[1:-1]
        u = u.expand(n_rays, n_samples).contiguous()
    else:
        u = torch.rand(n_rays, n_samples, device=edges.device, dtype=cdf.dtype, generator=generator)
        u, _ = torch.sort(u, dim=-1)
    idx = torch.searchsorted(cdf, u, right=True)
    below = (idx - 1).clamp(0, cdf.shape[-1] - 1)
    above = idx.clamp(0, cdf.shape[-1] - 1)
    cdf_lo = torch.gather(cdf, 1, below)
    cdf_hi = torch.gather(cdf, 1, above)
    e = edges.to(cdf.dtype)
    bin_lo = torch.gather(e, 1, below)
    bin_hi = torch.gather(e, 1, above)
    denom = cdf_hi - cdf_lo
    frac = torch.where(denom > 0, (u - cdf_lo) / denom.clamp_min(1e-30), torch.zeros_like(u))
    t = bin_lo + frac.clamp(0, 1) * (bin_hi - bin_lo)
    t = torch.minimum(torch.maximum(t, edges[:, :1].to(t.dtype)), edges[:, -1:].to(t.dtype))
    return t.to(edges.dtype)


def merge_samples(t_coarse: Tensor, t_fine: Tensor, t_near: Tensor, t_far: Tensor) -> tuple[Tensor, Tensor]:
    """Union of coarse and fine sample points, sorted, with edges halfway between neighbours.

    t_coarse : (n_rays, n_c), t_fine : (n_rays, n_f), t_near, t_far : (n_rays,)

    Returns
    -------
    t : (n_rays, n_c + n_f)
    edges : (n_rays, n_c + n_f + 1)
        ``t_near``, the midpoints of consecutive samples, ``t_far``.
    """
    t, _ = torch.sort(torch.cat([t_coarse.detach(), t_fine.detach()], dim=-1), dim=-1)
    return t, edges_from_points(t, t_near, t_far)


def edges_from_points(t: Tensor, t_near: Tensor, t_far: Tensor) -> Tensor:
    """Interval edges around sorted points: (n_rays, n) -> (n_rays, n + 1)."""
    mid = 0.5 * (t[:, 1:] + t[:, :-1])
    return torch.cat([t_near[:, None], mid, t_far[:, None]], dim=-1)
