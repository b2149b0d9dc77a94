"""Encodings of positions and directions: plain functions, no parameters."""

from __future__ import annotations

import torch
from torch import Tensor


def harmonic_frequencies(n_functions: int, omega0: float = 1.0, log_space: bool = True, device=None) -> Tensor:
    """Frequencies of :func:`harmonic_embedding` (PyTorch3D ``HarmonicEmbedding``).

    log_space: ``omega0 * 2**k`` for k in 0..n-1; else linearly spaced in ``[omega0, omega0 * 2**(n-1)]``.
    """
    if log_space:
        f = 2.0 ** torch.arange(n_functions, dtype=torch.float32, device=device)
    else:
        f = torch.linspace(1.0, 2.0 ** (n_functions - 1), n_functions, dtype=torch.float32, device=device)
    return f * omega0


def harmonic_embedding(x: Tensor, frequencies: Tensor, include_input: bool = True) -> Tensor:
    """``[sin(x f), cos(x f), x]`` for every frequency f.

    Parameters
    ----------
    x : (..., d)
    frequencies : (n,)

    Returns
    -------
    (..., d * (2 n + include_input))
        Layout as PyTorch3D: all sines (d x n, frequency fastest), then all cosines, then x.
    """
    xf = (x[..., None] * frequencies).reshape(*x.shape[:-1], -1)
    parts = [torch.sin(xf), torch.cos(xf)]
    if include_input:
        parts.append(x)
    return torch.cat(parts, dim=-1)


def harmonic_dim(d: int, n_functions: int, include_input: bool = True) -> int:
    return d * (2 * n_functions + int(include_input))


def normalize_to_box(xyz: Tensor, aabb: Tensor) -> Tensor:
    """World points to the box's own coordinates in [-1, 1]^3: (..., 3) -> (..., 3).

    Encoding normalised coordinates keeps float32 precision for scenes of any scale.
    """
    centre = 0.5 * (aabb[0] + aabb[1])
    half = 0.5 * (aabb[1] - aabb[0])
    return (xyz - centre) / half


class _TruncExp(torch.autograd.Function):
    """exp with input clamped at 15 (instant-ngp's ``trunc_exp``): finite value and gradient."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=15.0))

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-15.0, 15.0))


def density_activation(raw: Tensor, kind: str) -> Tensor:
    """Raw density to sigma >= 0: ``relu``, ``softplus`` or ``trunc_exp`` (exp clamped at e^15)."""
    if kind == "relu":
        return torch.relu(raw)
    if kind == "softplus":
        return torch.nn.functional.softplus(raw)
    if kind == "trunc_exp":
        return _TruncExp.apply(raw)
    raise ValueError(f"unknown density activation {kind!r} (relu, softplus, trunc_exp)")


def inverse_density_activation(sigma: Tensor, kind: str) -> Tensor:
    """The raw value whose :func:`density_activation` is ``sigma (...) > 0`` (relu: itself;
    softplus: ``log(expm1(sigma))``, computed stably; trunc_exp: ``log(sigma)``, at most 15)."""
    if kind == "relu":
        return sigma
    if kind == "softplus":
        return sigma + torch.log(-torch.expm1(-sigma))
    if kind == "trunc_exp":
        return torch.log(sigma).clamp(max=15.0)
    raise ValueError(f"unknown density activation {kind!r} (relu, softplus, trunc_exp)")


def box_scale(aabb: Tensor) -> Tensor:
    """World units per box unit (the largest half extent of ``aabb (2, 3)``)."""
    return (0.5 * (aabb[1] - aabb[0])).amax()
