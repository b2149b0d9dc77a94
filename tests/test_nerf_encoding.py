"""Encodings (nerf.fields.encoding): PyTorch3D's harmonic layout by a hand loop; density activations."""

from __future__ import annotations

import math

import pytest
import torch

from nerf.fields.encoding import (
    density_activation,
    harmonic_dim,
    harmonic_embedding,
    harmonic_frequencies,
    inverse_density_activation,
    normalize_to_box,
)

DTYPES = [torch.float32, torch.float64]


def _loop_embedding(x, freqs, include_input):
    """PyTorch3D ``HarmonicEmbedding`` written out: for each input dim i and frequency k,
    column ``i * n + k`` is sin(x_i f_k); the cosines follow in the same order; then x."""
    d, n = x.shape[-1], len(freqs)
    cols = []
    for fn in (torch.sin, torch.cos):
        for i in range(d):
            for k in range(n):
                cols.append(fn(x[..., i] * float(freqs[k])))
    if include_input:
        cols += [x[..., i] for i in range(d)]
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("n", [1, 4, 10])
@pytest.mark.parametrize("include_input", [True, False])
@pytest.mark.parametrize("log_space", [True, False])
def test_harmonic_embedding_matches_loop(dtype, d, n, include_input, log_space):
    g = torch.Generator().manual_seed(d * 100 + n)
    x = (torch.rand(5, 7, d, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    freqs = harmonic_frequencies(n, omega0=0.7, log_space=log_space)
    emb = harmonic_embedding(x, freqs, include_input)
    assert emb.shape == (5, 7, harmonic_dim(d, n, include_input))
    assert emb.dtype == dtype
    ref = _loop_embedding(x, freqs.double().tolist(), include_input)
    tol = 1e-12 if dtype == torch.float64 else 2e-4  # float32 frequencies up to 2^9 * 0.7
    torch.testing.assert_close(emb, ref, atol=tol, rtol=0)


def test_harmonic_frequencies_pytorch3d():
    torch.testing.assert_close(harmonic_frequencies(4), torch.tensor([1.0, 2.0, 4.0, 8.0]))
    torch.testing.assert_close(harmonic_frequencies(3, omega0=0.5), torch.tensor([0.5, 1.0, 2.0]))
    torch.testing.assert_close(
        harmonic_frequencies(4, omega0=2.0, log_space=False),
        torch.tensor([2.0, 2 * 10 / 3, 2 * 17 / 3, 16.0]),
    )


def test_harmonic_embedding_known_values():
    x = torch.tensor([[0.5, -1.0]])
    emb = harmonic_embedding(x, torch.tensor([1.0, 3.0]))
    s, c = math.sin, math.cos
    expected = [s(0.5), s(1.5), s(-1.0), s(-3.0), c(0.5), c(1.5), c(-1.0), c(-3.0), 0.5, -1.0]
    torch.testing.assert_close(emb, torch.tensor([expected]))


def test_harmonic_dim():
    assert harmonic_dim(3, 10) == 63
    assert harmonic_dim(3, 4, include_input=False) == 24


@pytest.mark.parametrize("dtype", DTYPES)
def test_normalize_to_box(dtype):
    aabb = torch.tensor([[-1.0, 0.0, 2.0], [3.0, 1.0, 10.0]], dtype=dtype)
    pts = torch.stack([aabb[0], aabb[1], aabb.mean(0)])
    out = normalize_to_box(pts, aabb)
    torch.testing.assert_close(out, torch.tensor([[-1.0] * 3, [1.0] * 3, [0.0] * 3], dtype=dtype))


def _extreme_inputs(dtype):
    x = torch.linspace(-1e4, 1e4, 20001, dtype=dtype)
    special = torch.tensor(
        [-1e4, -100.0, -15.0, -1e-3, 0.0, 1e-3, 14.999, 15.0, 15.001, 20.0, 88.0, 710.0, 1e4],
        dtype=dtype,
    )
    return torch.cat([x, special])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", ["relu", "softplus", "trunc_exp"])
def test_density_activation_finite_values_and_gradients(dtype, kind):
    x = _extreme_inputs(dtype).requires_grad_(True)
    sigma = density_activation(x, kind)
    assert sigma.dtype == dtype and sigma.shape == x.shape
    assert torch.isfinite(sigma).all() and torch.all(sigma >= 0)
    (g,) = torch.autograd.grad(sigma.sum(), x, retain_graph=True)
    assert torch.isfinite(g).all() and torch.all(g >= 0)
    # downstream losses scale the gradient; it stays finite there too
    (g2,) = torch.autograd.grad((sigma * 1e3).sum(), x)
    assert torch.isfinite(g2).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_density_activation_values(dtype):
    x = torch.tensor([-3.0, -0.5, 0.0, 0.5, 2.0, 14.0, 15.0, 16.0, 1e4], dtype=dtype)
    torch.testing.assert_close(density_activation(x, "relu"), x.clamp_min(0))
    torch.testing.assert_close(
        density_activation(x, "softplus"),
        torch.log1p(torch.exp(x.clamp_max(50))) + (x - 50).clamp_min(0),
    )
    te = density_activation(x, "trunc_exp")
    torch.testing.assert_close(te, torch.exp(x.clamp_max(15.0)))
    assert te[-1].item() == pytest.approx(math.exp(15.0), rel=1e-6)  # clamped at 15
    assert te[-3].item() == te[-2].item() == te[-1].item()


def test_trunc_exp_gradient_is_exp_inside_the_range():
    x = torch.linspace(-10.0, 14.0, 25, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: density_activation(t, "trunc_exp"), (x,))
    (g,) = torch.autograd.grad(density_activation(x, "trunc_exp").sum(), x)
    torch.testing.assert_close(g, torch.exp(x.detach()))


@pytest.mark.parametrize("kind", ["relu", "softplus", "trunc_exp"])
def test_inverse_density_activation_round_trips(kind):
    sigma = torch.tensor([1e-30, 1e-8, 1e-3, 0.5, 1.0, 7.0, 40.0, 1e3], dtype=torch.float64)
    raw = inverse_density_activation(sigma, kind)
    assert bool(torch.isfinite(raw).all())
    torch.testing.assert_close(density_activation(raw, kind), sigma, rtol=1e-9, atol=0.0)
    sigma32 = sigma[1:].float()  # float32 from 1e-8 (the softplus of -18.4) up
    torch.testing.assert_close(density_activation(inverse_density_activation(sigma32, kind), kind), sigma32)


def test_unknown_activation_raises():
    with pytest.raises(ValueError, match="exp2"):
        density_activation(torch.zeros(3), "exp2")
    with pytest.raises(ValueError, match="exp2"):
        inverse_density_activation(torch.ones(3), "exp2")
