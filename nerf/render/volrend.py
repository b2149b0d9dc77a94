"""Emission-absorption volume rendering: plain functions on tensors.

A ray is cut into intervals ``[t_k, t_k + delta_k]`` of constant density ``sigma_k`` and colour
``c_k``. Then ``alpha_k = 1 - exp(-sigma_k delta_k)``, the transmittance
``T_k = exp(-sum_{j<k} sigma_j delta_j)`` (an exclusive cumulative sum in log space, not a cumprod
of ``1 - alpha``), and ``w_k = T_k alpha_k``. Optical thickness ``sigma delta`` is clamped to
``[0, MAX_TAU]`` so that 0 x inf, inf - inf and exp overflow cannot occur: every output and every
gradient is finite for densities in [0, inf] and intervals in [0, inf). NaN densities are not
accepted here; callers check their field outputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

MAX_TAU = 1e4  # exp(-1e4) == 0 in float32 and float64: an opaque interval


def optical_thickness(sigma: Tensor, deltas: Tensor) -> Tensor:
    """``sigma * delta`` clamped to ``[0, MAX_TAU]``; 0 where ``delta == 0`` (even if sigma is inf),
    ``MAX_TAU`` where sigma is inf and ``delta > 0`` (an infinite density stops all the light over
    any length: read as the largest finite density, a subnormal float32 delta would let it through
    where float64 does not), with no gradient there.

    sigma, deltas : (..., n) -> (..., n)
    """
    deltas = deltas.clamp_min(0)
    inf = torch.isposinf(sigma)
    sigma = torch.where(inf, torch.zeros_like(sigma), sigma).clamp_min(0)  # finite: no inf * 0 in backward
    tau = torch.where(deltas > 0, sigma * deltas, torch.zeros_like(sigma))
    return torch.where(inf & (deltas > 0), torch.full_like(tau, MAX_TAU), tau).clamp(0, MAX_TAU)


def render_transmittance(sigma: Tensor, deltas: Tensor) -> Tensor:
    """Transmittance before each interval, ``T_k = exp(-sum_{j<k} tau_j)``: (..., n)."""
    tau = optical_thickness(sigma, deltas)
    return torch.exp(-_exclusive_sum(tau))


def _exclusive_sum(tau: Tensor) -> Tensor:
    """``sum_{j<k} tau_j`` (..., n): a cumsum of ``[0, tau_0 .. tau_{n-2}]``, non-decreasing.

    Not ``cumsum(tau) - tau``: next to a large tau that difference loses the small ones before it
    to rounding, so T could rise again and the weights sum above 1. Finite because tau <= MAX_TAU.
    """
    return torch.cumsum(torch.cat([torch.zeros_like(tau[..., :1]), tau[..., :-1]], dim=-1), dim=-1)


def render_weights(sigma: Tensor, deltas: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Compositing weights of a dense block of samples.

    Parameters
    ----------
    sigma : (..., n) float
        Densities >= 0 (inf allowed).
    deltas : (..., n) float
        Interval lengths >= 0 in units of the ray parameter.

    Returns
    -------
    weights : (..., n)
        ``T_k alpha_k``; >= 0, summing to at most 1 along the last axis.
    transmittance : (..., n)
        ``T_k``, non-increasing.
    alpha : (..., n)
    """
    tau = optical_thickness(sigma, deltas)
    trans = torch.exp(-_exclusive_sum(tau))
    alpha = -torch.expm1(-tau)
    weights = trans * alpha
    return weights, trans, alpha


def sdf_interval_thickness(sdf: Tensor, sharpness: float | Tensor) -> Tensor:
    """NeuS's opacity of intervals whose ends have signed distances ``sdf``, as optical thickness.

    With ``Phi(s) = sigmoid(sharpness s)`` (the distance positive outside), the interval between
    edges ``k`` and ``k + 1`` has opacity ``max((Phi(s_k) - Phi(s_k+1)) / Phi(s_k), 0)`` (Wang et
    al. 2021, eq. 13), so ``tau_k = max(log Phi(s_k) - log Phi(s_k+1), 0)``: on the way in the
    optical depths telescope. A ray that crosses the zero level has ``T = Phi(0) / Phi(s_0) ~ 0.5``
    there at any angle, and a ray that passes the surface at distance ``d`` ends with opacity
    ``~ sigmoid(-sharpness d)``, however long its chord through the surface's skin: frontal and
    grazing rays agree on where the surface is. A density profile has no such property: grazing
    rays integrate its tail over a long chord, so silhouettes sit outside the depth of frontal
    rays.

    Parameters
    ----------
    sdf : (..., n + 1)
        Signed distance at the interval edges, in units whose product with ``sharpness`` is
        dimensionless.
    sharpness : float or tensor broadcastable to ``(..., 1)``, > 0

    Returns
    -------
    (..., n) in ``[0, MAX_TAU]``; 0 where the distance grows along the ray.
    """
    ls = torch.nn.functional.logsigmoid(sharpness * sdf)
    return (ls[..., :-1] - ls[..., 1:]).clamp(0, MAX_TAU)


def termination_depth(sigma: Tensor, t_starts: Tensor, t_ends: Tensor) -> Tensor:
    """Expected ray parameter of termination inside each interval, given termination there.

    With constant density ``sigma`` over ``[t_k, t_k + delta_k]`` the ray terminates at ``t`` with
    density proportional to ``exp(-sigma (t - t_k))``, whose mean is ``t_k + delta_k g(tau_k)``,
    ``g(tau) = 1 / tau - 1 / (exp(tau) - 1)``: the midpoint for a transparent interval
    (``g -> 1/2``), the interval's start plus ``1 / sigma`` for an opaque one (``g -> 1 / tau``).
    Compositing with these instead of the midpoints gives the expected depth of the same
    piecewise-constant density that the weights come from, without the midpoints' bias of up to
    half an interval behind an opaque surface. No gradient (depth is reported, not trained).

    sigma, t_starts, t_ends : (...) elementwise (a dense block ``(..., n)`` with
    ``edges[..., :-1]`` and ``edges[..., 1:]``, or packed samples ``(n,)``) -> (...)
    """
    with torch.no_grad():
        deltas = (t_ends - t_starts).clamp_min(0)
        tau = optical_thickness(sigma.detach(), deltas)
        small = tau < 1e-2
        big = torch.where(small, torch.ones_like(tau), tau)
        g = torch.where(small, 0.5 - tau / 12.0 + tau**3 / 720.0, 1.0 / big - 1.0 / torch.expm1(big))
        return t_starts + deltas * g.clamp(0.0, 0.5)


def accumulate(weights: Tensor, values: Tensor | None = None) -> Tensor:
    """Sum of ``weights`` (..., n) times ``values`` (..., n, c) over samples -> (..., c).

    With ``values=None``, the opacity ``sum_k w_k`` of shape (...,).
    """
    if values is None:
        return weights.sum(dim=-1)
    return (weights.unsqueeze(-1) * values).sum(dim=-2)


def composite(weights: Tensor, rgb: Tensor, t_depth: Tensor, background: Tensor | None = None) -> dict[str, Tensor]:
    """Colour, depth and opacity of rays.

    Parameters
    ----------
    weights : (n_rays, n_samples)
    rgb : (n_rays, n_samples, 3)
    t_depth : (n_rays, n_samples)
        Ray parameter that the depth gives each sample (z-depth, see ``nerf.render.rays``): the
        interval's midpoint, or :func:`termination_depth` (what the renderers pass).
    background : (3,) or (n_rays, 3), optional
        Composited with weight ``1 - opacity``.

    Returns
    -------
    dict with ``rgb (n_rays, 3)``, ``opacity (n_rays,)`` and ``depth (n_rays,)``: the expected
    depth of the visible surface, ``sum w t / opacity`` (0 where the opacity is below 1e-6).
    """
    opacity = accumulate(weights)
    color = accumulate(weights, rgb)
    if background is not None:
        color = color + (1.0 - opacity).clamp_min(0).unsqueeze(-1) * background
    depth_sum = (weights * t_depth).sum(dim=-1)
    depth = torch.where(opacity > 1e-6, depth_sum / opacity.clamp_min(1e-6), torch.zeros_like(opacity))
    return {"rgb": color, "opacity": opacity, "depth": depth}


def weight_matters(w: Tensor, min_weight: float) -> Tensor:
    """Where a sample's colour is evaluated (bool, ``w``'s shape): its weight exceeds
    ``min_weight`` (``RenderOptions.color_min_weight``; 0 = everywhere)."""
    if min_weight > 0:
        return w.detach() > min_weight
    return torch.ones_like(w, dtype=torch.bool)


def composite_intervals(sigma: Tensor, edges: Tensor, color_fn, background: Tensor, with_median: bool) -> dict:
    """The compositing of both samplers: weights of the intervals, their colour where
    ``color_fn`` evaluates it, and the composite.

    Parameters
    ----------
    sigma : (m, k) constant density over each interval
    edges : (m, k + 1) the intervals' ray parameters
    color_fn : callable
        ``color_fn(weights (m, k)) -> (rgb (m, k, 3), evaluated (m, k) bool)``: the colour, 0 where
        not evaluated (commonly where :func:`weight_matters` is false).
    background : (m, 3)
    with_median : bool
        Also the median depth (without gradient).

    Returns
    -------
    dict with ``rgb (m, 3)``, ``opacity (m,)``, ``depth (m,)`` (:func:`composite`), ``weights
    (m, k)``, ``n_color (m,)`` and with ``with_median`` ``depth_median (m,)``.
    """
    w, _, _ = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    rgb, evaluated = color_fn(w)
    out = composite(w, rgb, termination_depth(sigma, edges[:, :-1], edges[:, 1:]), background)
    if with_median:
        with torch.no_grad():
            out["depth_median"] = median_depth(sigma.detach(), edges)
    out["n_color"] = evaluated.sum(-1)
    out["weights"] = w
    return out


def median_depth(sigma: Tensor, edges: Tensor) -> Tensor:
    """Where the transmittance crosses 0.5: the median of the ray's termination distribution.

    Exact for the piecewise-constant density of the intervals: in the interval ``k`` where the
    optical depth ``tau_<k + tau_k`` first reaches ``ln 2``, the crossing lies at the fraction
    ``(ln 2 - tau_<k) / tau_k`` of the interval.

    Parameters
    ----------
    sigma : (..., n)
    edges : (..., n + 1)
        Sorted interval edges in the ray parameter.

    Returns
    -------
    (...,) the ray parameter of the crossing; 0 where the opacity stays below 0.5.
    """
    ln2 = 0.6931471805599453
    deltas = edges[..., 1:] - edges[..., :-1]
    tau = optical_thickness(sigma, deltas)
    before = _exclusive_sum(tau)
    crossed = (before + tau) >= ln2
    ok = crossed[..., -1] if crossed.shape[-1] else torch.zeros(sigma.shape[:-1], dtype=torch.bool, device=sigma.device)
    k = crossed.to(torch.uint8).argmax(dim=-1, keepdim=True)  # first crossing (0 if none)
    tau_k = tau.gather(-1, k).squeeze(-1)
    frac = ((ln2 - before.gather(-1, k).squeeze(-1)) / tau_k.clamp_min(1e-30)).clamp(0, 1)
    t = edges.gather(-1, k).squeeze(-1) + frac * deltas.gather(-1, k).squeeze(-1)
    return torch.where(ok, t, torch.zeros_like(t))


def opacity_loss(opacity: Tensor, alpha: Tensor) -> Tensor:
    """Mean squared difference between rendered opacity and the images' alpha.

    opacity, alpha : (n_rays,) in [0, 1] -> scalar. Pushes rays through transparent pixels to
    zero density (no fog or floaters where the images see background) and rays through the
    object to full opacity.
    """
    return torch.mean((opacity - alpha) ** 2)


def distortion_loss(weights: Tensor, edges: Tensor, scale: float | Tensor = 1.0) -> Tensor:
    """The distortion loss of mip-NeRF 360 in the O(n) form of DVGOv2, mean over rays.

    ``sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 d_i`` with interval midpoints ``m`` and
    lengths ``d`` in units of ``scale`` (the ray parameter divided by ``scale``, e.g. the scene's
    far - near, so that the loss does not depend on the scene's size). It is smallest when each
    ray's weight sits in one short interval: it pulls the density into a thin surface and removes
    the fog in front of and behind it. The double sum over sorted midpoints is
    ``2 sum_i w_i (m_i W_<i - (wm)_<i)`` with exclusive cumulative sums, so it costs O(n).

    Parameters
    ----------
    weights : (n_rays, n)
    edges : (n_rays, n + 1) sorted
    scale : float or 0-d tensor > 0

    Returns
    -------
    scalar tensor
    """
    s = edges / scale
    mid = 0.5 * (s[..., 1:] + s[..., :-1])
    d = s[..., 1:] - s[..., :-1]
    w_before = _exclusive_sum(weights)
    wm_before = _exclusive_sum(weights * mid)
    bi = 2.0 * (weights * (mid * w_before - wm_before)).sum(dim=-1)
    uni = (weights.pow(2) * d).sum(dim=-1) / 3.0
    return (bi + uni).mean()
