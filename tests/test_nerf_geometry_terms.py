"""Median depth, opacity loss and distortion loss against hand-computed values and naive twins."""

from __future__ import annotations

import math

import pytest
import torch

from nerf.render.volrend import MAX_TAU, distortion_loss, median_depth, opacity_loss

LN2 = math.log(2.0)


def _naive_distortion(weights, edges, scale=1.0):
    """The double sum of mip-NeRF 360, literally, one ray at a time."""
    out = []
    for w, e in zip(weights, edges):
        s = e / scale
        m = 0.5 * (s[1:] + s[:-1])
        d = s[1:] - s[:-1]
        bi = sum(w[i] * w[j] * abs(m[i] - m[j]) for i in range(len(w)) for j in range(len(w)))
        uni = sum(w[i] ** 2 * d[i] for i in range(len(w))) / 3.0
        out.append(bi + uni)
    return torch.stack(out).mean()


def _naive_median(sigma, edges, n_sub=200000):
    """Transmittance on a fine uniform sub-grid of each ray; first sub-point where T <= 0.5."""
    out = []
    for s, e in zip(sigma.tolist(), edges.tolist()):
        t = torch.linspace(e[0], e[-1], n_sub + 1, dtype=torch.float64)
        k = torch.searchsorted(torch.tensor(e, dtype=torch.float64), t, right=True).clamp(1, len(s)) - 1
        dens = torch.tensor(s, dtype=torch.float64)[k]
        tau = torch.cumsum(dens[:-1] * (t[1:] - t[:-1]), 0)
        hit = (tau >= LN2).nonzero()
        out.append(float(t[1 + hit[0, 0]]) if len(hit) else 0.0)
    return torch.tensor(out, dtype=torch.float64)


def test_distortion_hand_computed():
    # two intervals [0, 1], [1, 2] with half the weight each: bi = 2 * 0.25 * 1, uni = 2 * 0.25 / 3
    w = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    e = torch.tensor([[0.0, 1.0, 2.0]], dtype=torch.float64)
    assert float(distortion_loss(w, e)) == pytest.approx(0.5 + 1.0 / 6.0, abs=1e-12)
    # one interval of length 0.3 with all the weight: only the uniform term, 0.3 / 3
    w1 = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    e1 = torch.tensor([[0.0, 1.0, 1.3, 2.0]], dtype=torch.float64)
    assert float(distortion_loss(w1, e1)) == pytest.approx(0.1, abs=1e-12)
    # scale: lengths are measured in units of scale
    assert float(distortion_loss(w1, e1 * 4.0, scale=4.0)) == pytest.approx(0.1, abs=1e-12)
    # no weight, no loss
    assert float(distortion_loss(torch.zeros(3, 5), torch.linspace(0, 1, 6).expand(3, 6))) == 0.0


def test_distortion_matches_naive_twin():
    g = torch.Generator().manual_seed(0)
    n_rays, n = 7, 9
    edges = torch.sort(torch.rand(n_rays, n + 1, generator=g, dtype=torch.float64) * 5, dim=-1)[0]
    w = torch.rand(n_rays, n, generator=g, dtype=torch.float64)
    w = w / w.sum(-1, keepdim=True) * torch.rand(n_rays, 1, generator=g, dtype=torch.float64)
    assert torch.allclose(distortion_loss(w, edges, 2.5), _naive_distortion(w, edges, 2.5), atol=1e-12)


def test_distortion_gradcheck_float64():
    g = torch.Generator().manual_seed(1)
    edges = torch.sort(torch.rand(3, 6, generator=g, dtype=torch.float64), dim=-1)[0]
    w = torch.rand(3, 5, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w_: distortion_loss(w_, edges, 1.7), (w,))


def test_distortion_prefers_a_concentrated_ray():
    edges = torch.linspace(0, 1, 33, dtype=torch.float64).expand(1, 33)
    spread = torch.full((1, 32), 1.0 / 32, dtype=torch.float64)
    sharp = torch.zeros(1, 32, dtype=torch.float64)
    sharp[0, 10] = 1.0
    assert float(distortion_loss(sharp, edges)) < 0.05 * float(distortion_loss(spread, edges))


def test_opacity_loss_hand_computed_and_gradcheck():
    op = torch.tensor([0.2, 1.0, 0.5], dtype=torch.float64, requires_grad=True)
    alpha = torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64)
    assert float(opacity_loss(op, alpha).detach()) == pytest.approx((0.04 + 0.0 + 0.25) / 3, abs=1e-12)
    (g,) = torch.autograd.grad(opacity_loss(op, alpha), op)
    assert torch.allclose(g, 2 * (op.detach() - alpha) / 3)
    assert torch.autograd.gradcheck(lambda o: opacity_loss(o, alpha), (op,))


def test_median_depth_of_a_step_density():
    # empty until t0, then constant sigma: T = exp(-sigma (t - t0)) crosses 0.5 at t0 + ln2 / sigma
    t0, sig = 1.25, 3.0
    edges = torch.tensor([[0.0, 0.5, t0, 1.5, 2.0, 3.0, 4.0]], dtype=torch.float64)
    sigma = torch.tensor([[0.0, 0.0, sig, sig, sig, sig]], dtype=torch.float64)
    assert float(median_depth(sigma, edges)) == pytest.approx(t0 + LN2 / sig, abs=1e-12)
    # an opaque wall: the crossing is at the wall's front face (tau is clamped to MAX_TAU, so
    # within ln2 / MAX_TAU of the interval's length behind it)
    wall = torch.tensor([[0.0, 0.0, float("inf"), 0.0, 0.0, 0.0]], dtype=torch.float64)
    assert float(median_depth(wall, edges)) == pytest.approx(t0, abs=0.25 * LN2 / MAX_TAU + 1e-12)
    # opacity below 0.5: no median, 0
    thin = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]], dtype=torch.float64)
    assert float(median_depth(thin, edges)) == 0.0


def test_median_depth_matches_naive_twin():
    g = torch.Generator().manual_seed(2)
    n_rays, n = 12, 16
    edges = torch.sort(torch.rand(n_rays, n + 1, generator=g, dtype=torch.float64) * 4 + 1, dim=-1)[0]
    sigma = torch.rand(n_rays, n, generator=g, dtype=torch.float64) * 2.0
    sigma[:4] *= 0.01  # some rays never reach opacity 0.5
    got = median_depth(sigma, edges)
    ref = _naive_median(sigma, edges)
    # the sub-grid's error in tau moves the crossing by d_tau / sigma: loose where sigma is small
    assert torch.allclose(got, ref, atol=5e-4)
    assert (got[:4] == 0).all() == (ref[:4] == 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_median_depth_finite_at_extremes(dtype):
    edges = torch.sort(torch.rand(5, 9, dtype=dtype) * 1e4, dim=-1)[0]
    for sigma in (
        torch.full((5, 8), 1e30, dtype=dtype),
        torch.zeros(5, 8, dtype=dtype),
        torch.full((5, 8), float("inf"), dtype=dtype),
    ):
        d = median_depth(sigma, edges)
        assert torch.isfinite(d).all()
        assert ((d == 0) | ((d >= edges[:, 0]) & (d <= edges[:, -1]))).all()
    # zero-width intervals
    z = torch.ones(2, 5, dtype=dtype)
    assert torch.isfinite(median_depth(torch.ones(2, 4, dtype=dtype) * 1e3, z)).all()
