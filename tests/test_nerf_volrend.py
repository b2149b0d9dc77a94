"""Volume rendering (nerf.render.volrend) against nerfacc's pure-PyTorch twin, a loop, closed forms."""

from __future__ import annotations

import math

import pytest
import torch

from nerf.render.volrend import (
    MAX_TAU,
    composite,
    optical_thickness,
    render_transmittance,
    render_weights,
    termination_depth,
)

DTYPES = [torch.float32, torch.float64]


def _random_block(n_rays, n_samples, dtype, seed, sigma_scale=3.0):
    """Random densities (some exactly 0) and sorted interval edges (some zero-width)."""
    g = torch.Generator().manual_seed(seed)
    sigma = torch.rand(n_rays, n_samples, generator=g, dtype=torch.float64) * sigma_scale
    sigma[torch.rand(n_rays, n_samples, generator=g) < 0.2] = 0.0
    widths = torch.rand(n_rays, n_samples, generator=g, dtype=torch.float64) * 0.2
    widths[torch.rand(n_rays, n_samples, generator=g) < 0.1] = 0.0
    near = torch.rand(n_rays, 1, generator=g, dtype=torch.float64) * 2.0
    edges = torch.cat([near, near + torch.cumsum(widths, dim=-1)], dim=-1)
    return sigma.to(dtype), edges.to(dtype)


def _naive_weights(sigma, deltas):
    """Slow twin: a python loop over samples, T_k as a running product of (1 - alpha_j)."""
    sig = sigma.double().tolist()
    dl = deltas.double().tolist()
    w_all, t_all = [], []
    for s_row, d_row in zip(sig, dl):
        trans, w_row, t_row = 1.0, [], []
        for s, d in zip(s_row, d_row):
            alpha = 1.0 - math.exp(-s * d)
            t_row.append(trans)
            w_row.append(trans * alpha)
            trans *= 1.0 - alpha
        w_all.append(w_row)
        t_all.append(t_row)
    return torch.tensor(w_all, dtype=torch.float64), torch.tensor(t_all, dtype=torch.float64)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_weights_match_nerfacc(dtype, seed):
    from nerfacc.volrend import render_transmittance_from_density, render_weight_from_density

    sigma, edges = _random_block(64, 48, dtype, seed)
    t_starts, t_ends = edges[:, :-1], edges[:, 1:]
    w_ref, trans_ref, alpha_ref = render_weight_from_density(t_starts, t_ends, sigma)
    trans_ref2, _ = render_transmittance_from_density(t_starts, t_ends, sigma)
    w, trans, alpha = render_weights(sigma, t_ends - t_starts)
    assert w.dtype == trans.dtype == alpha.dtype == dtype
    torch.testing.assert_close(w, w_ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(trans, trans_ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(trans, trans_ref2, atol=1e-6, rtol=0)
    torch.testing.assert_close(alpha, alpha_ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(render_transmittance(sigma, t_ends - t_starts), trans_ref, atol=1e-6, rtol=0)


@pytest.mark.parametrize("seed", [0, 1])
def test_weight_gradients_match_nerfacc(seed):
    """The fast op and nerfacc's agree with gradients too (float64, no clamping active)."""
    from nerfacc.volrend import accumulate_along_rays, render_weight_from_density

    sigma, edges = _random_block(16, 24, torch.float64, seed)
    sigma = sigma + 0.1  # away from the clamp at 0
    rgb = torch.rand(16, 24, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    t_mid = 0.5 * (edges[:, 1:] + edges[:, :-1])

    def ours(s, c):
        w, _, _ = render_weights(s, edges[:, 1:] - edges[:, :-1])
        out = composite(w, c, t_mid)
        return out["rgb"].sum() + out["opacity"].sum() + (out["depth"] * out["opacity"]).sum()

    def ref(s, c):
        w, _, _ = render_weight_from_density(edges[:, :-1], edges[:, 1:], s)
        return (
            accumulate_along_rays(w, c).sum()
            + accumulate_along_rays(w, None).sum()
            + accumulate_along_rays(w, t_mid[..., None]).sum()
        )

    grads = []
    for fn in (ours, ref):
        s = sigma.clone().requires_grad_(True)
        c = rgb.clone().requires_grad_(True)
        fn(s, c).backward()
        grads.append((s.grad, c.grad))
    torch.testing.assert_close(grads[0][0], grads[1][0], atol=1e-9, rtol=1e-7)
    torch.testing.assert_close(grads[0][1], grads[1][1], atol=1e-9, rtol=1e-7)


def test_gradcheck_render_and_composite():
    g = torch.Generator().manual_seed(3)
    n_rays, n_samples = 3, 6
    sigma = (0.5 + 1.5 * torch.rand(n_rays, n_samples, generator=g, dtype=torch.float64)).requires_grad_(True)
    rgb = torch.rand(n_rays, n_samples, 3, generator=g, dtype=torch.float64).requires_grad_(True)
    deltas = 0.1 + 0.2 * torch.rand(n_rays, n_samples, generator=g, dtype=torch.float64)
    t_mid = 1.0 + torch.cumsum(deltas, dim=-1) - 0.5 * deltas
    background = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)

    def fn(s, c):
        w, trans, alpha = render_weights(s, deltas)
        out = composite(w, c, t_mid, background)
        return w, trans, alpha, out["rgb"], out["opacity"], out["depth"]

    assert torch.autograd.gradcheck(fn, (sigma, rgb), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradgradcheck(fn, (sigma, rgb), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_naive_twin(dtype):
    sigma, edges = _random_block(20, 33, dtype, 7, sigma_scale=10.0)
    deltas = edges[:, 1:] - edges[:, :-1]
    w_ref, t_ref = _naive_weights(sigma, deltas)
    w, trans, alpha = render_weights(sigma, deltas)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    torch.testing.assert_close(w.double(), w_ref, atol=tol, rtol=0)
    torch.testing.assert_close(trans.double(), t_ref, atol=tol, rtol=0)
    torch.testing.assert_close((trans * alpha).double(), w_ref, atol=tol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("step_sigma", [1e10, math.inf])
@pytest.mark.parametrize("depth", [2.37, 4.0, 5.91])
def test_step_density_gives_known_depth_colour_opacity(dtype, step_sigma, depth):
    """PyTorch3D's analytic case: empty before depth D, opaque after, one colour after D."""
    near, far, n = 1.0, 7.0, 128
    edges = torch.linspace(near, far, n + 1, dtype=dtype).expand(4, n + 1)
    t_mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    sigma = torch.where(t_mid >= depth, torch.full_like(t_mid, step_sigma), torch.zeros_like(t_mid))
    colour = torch.tensor([0.1, 0.7, 0.3], dtype=dtype)
    rgb = torch.where((t_mid >= depth)[..., None], colour, torch.tensor([1.0, 0.0, 1.0], dtype=dtype))
    w, trans, _ = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    out = composite(w, rgb, t_mid, background=torch.ones(3, dtype=dtype))
    bin_width = (far - near) / n
    assert torch.all((out["depth"] - depth).abs() <= bin_width)
    torch.testing.assert_close(out["opacity"], torch.ones(4, dtype=dtype), atol=1e-6, rtol=0)
    torch.testing.assert_close(out["rgb"], colour.expand(4, 3), atol=1e-6, rtol=0)
    # transmittance is 1 in front of the surface and 0 behind it
    assert torch.all(trans[t_mid < depth] == 1.0)
    assert torch.all(trans[t_mid > depth + bin_width] == 0.0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("sigma_val", [0.01, 0.3, 1.0, 4.0])
@pytest.mark.parametrize("n_samples", [1, 7, 64])
def test_constant_density_closed_form(dtype, sigma_val, n_samples):
    near, far = 0.5, 3.0
    edges = torch.linspace(near, far, n_samples + 1, dtype=dtype)[None]
    t_mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    sigma = torch.full_like(t_mid, sigma_val)
    w, _, _ = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    out = composite(w, torch.ones(1, n_samples, 3, dtype=dtype), t_mid)
    expected = 1.0 - math.exp(-sigma_val * (far - near))
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    assert abs(out["opacity"].item() - expected) < tol
    torch.testing.assert_close(out["rgb"], torch.full((1, 3), expected, dtype=dtype), atol=tol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_empty_ray_gives_background_and_zero_depth(dtype):
    edges = torch.linspace(2.0, 6.0, 17, dtype=dtype).expand(2, 17)
    t_mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    sigma = torch.zeros(2, 16, dtype=dtype, requires_grad=True)
    rgb = torch.rand(2, 16, 3, dtype=dtype, requires_grad=True)
    bg = torch.tensor([[0.25, 0.5, 0.75], [1.0, 0.0, 0.0]], dtype=dtype)
    w, trans, alpha = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    out = composite(w, rgb, t_mid, bg)
    assert torch.all(w == 0) and torch.all(trans == 1) and torch.all(alpha == 0)
    assert torch.equal(out["rgb"], bg)
    assert torch.equal(out["opacity"], torch.zeros(2, dtype=dtype))
    assert torch.equal(out["depth"], torch.zeros(2, dtype=dtype))
    (out["rgb"].sum() + out["depth"].sum() + out["opacity"].sum()).backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(rgb.grad).all()
    # no background: black
    assert torch.equal(composite(w, rgb, t_mid)["rgb"], torch.zeros(2, 3, dtype=dtype))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("delta", [0.01, 0.5, 2.0])
def test_one_opaque_shell(dtype, delta):
    """kornia's closed form: one shell with sigma * delta = 1 gives opacity 1 - e^-1."""
    n, k = 9, 4
    deltas = torch.full((1, n), delta, dtype=dtype)
    sigma = torch.zeros(1, n, dtype=dtype)
    sigma[0, k] = 1.0 / delta
    t_mid = 1.0 + torch.arange(n, dtype=dtype)[None] * delta
    w, trans, _ = render_weights(sigma, deltas)
    out = composite(w, torch.ones(1, n, 3, dtype=dtype), t_mid, torch.zeros(3, dtype=dtype))
    expected = 1.0 - math.exp(-1.0)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    assert abs(out["opacity"].item() - expected) < tol
    assert abs(w[0, k].item() - expected) < tol
    assert abs(out["depth"].item() - t_mid[0, k].item()) < 10 * tol
    torch.testing.assert_close(
        trans[0, k + 1 :], torch.full((n - k - 1,), math.exp(-1.0), dtype=dtype), atol=tol, rtol=0
    )


def test_two_shells_transmittance():
    """Two shells of thickness a and b: T behind them is e^-(a+b); weights a-shell, then b-shell."""
    a, b = 0.7, 1.9
    sigma = torch.tensor([[0.0, a, 0.0, b, 0.0]], dtype=torch.float64)
    deltas = torch.ones_like(sigma)
    w, trans, _ = render_weights(sigma, deltas)
    expected_w = [0.0, 1 - math.exp(-a), 0.0, math.exp(-a) * (1 - math.exp(-b)), 0.0]
    expected_t = [1.0, 1.0, math.exp(-a), math.exp(-a), math.exp(-a - b)]
    torch.testing.assert_close(w[0], torch.tensor(expected_w, dtype=torch.float64), atol=1e-14, rtol=0)
    torch.testing.assert_close(trans[0], torch.tensor(expected_t, dtype=torch.float64), atol=1e-14, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_optical_thickness_clamps(dtype):
    sigma = torch.tensor([0.0, math.inf, math.inf, 1e30, 2.0, -1.0, 5.0], dtype=dtype)
    deltas = torch.tensor([1e30, 0.0, 1.0, 1e10, 0.5, 1.0, -1.0], dtype=dtype)  # intervals in [0, inf)
    tau = optical_thickness(sigma, deltas)
    expected = torch.tensor([0.0, 0.0, MAX_TAU, MAX_TAU, 1.0, 0.0, 0.0], dtype=dtype)
    assert torch.equal(tau, expected)


@pytest.mark.parametrize("dtype", DTYPES)
def test_extreme_inputs_finite_with_gradients(dtype):
    """0 x inf, inf - inf and overflow cannot occur: inf densities, zero and huge intervals."""
    sigma = torch.tensor(
        [
            [0.0, math.inf, 1.0, math.inf, 1e30],
            [1e-3, 0.0, math.inf, 1e30, 0.0],
            [3e-4, 0.0, 1e30, 1.0, 2.0],
        ],
        dtype=dtype,
        requires_grad=True,
    )
    deltas = torch.tensor(
        [[1.0, 0.0, 1e10, 1.0, 0.0], [1e10, 1e10, 0.0, 1e-10, 1.0], [1.0, 1.0, 1.0, 1.0, 1.0]],
        dtype=dtype,
        requires_grad=True,
    )
    t_mid = torch.cumsum(deltas.detach().clamp_max(10), -1)
    w, trans, alpha = render_weights(sigma, deltas)
    out = composite(w, torch.full((3, 5, 3), 0.5, dtype=dtype), t_mid, torch.ones(3, dtype=dtype))
    for x in (w, trans, alpha, *out.values()):
        assert torch.isfinite(x).all()
    assert torch.all(w >= 0) and torch.all(w.sum(-1) <= 1 + 1e-6)
    assert torch.all(trans[:, 1:] <= trans[:, :-1])
    (w.sum() + trans.sum() + out["rgb"].sum() + out["depth"].sum()).backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(deltas.grad).all()


def test_an_infinite_density_is_opaque_over_a_subnormal_interval_in_float32_as_in_float64():
    """Found by the stress slice's hypothesis search: sigma = inf over a float32-subnormal interval
    (4.5e-44) stopped only 1.5e-5 of the light in float32 (inf read as the largest float32) and
    all of it in float64, with an infinite gradient in the interval's length."""
    weights = {}
    for dtype in DTYPES:
        sigma = torch.tensor([[math.inf, math.inf, 0.0]], dtype=dtype, requires_grad=True)
        deltas = torch.tensor([[4.51586066e-44, 1e-10, 1.0]], dtype=torch.float32).to(dtype).requires_grad_(True)
        w, trans, alpha = render_weights(sigma, deltas)
        (w.sum() + trans.sum() + alpha.sum() + (w * torch.tensor([1.0, -1.0, 0.5], dtype=dtype)).sum()).backward()
        assert torch.isfinite(sigma.grad).all() and torch.isfinite(deltas.grad).all()
        weights[dtype] = w.detach().double()
    torch.testing.assert_close(weights[torch.float32], weights[torch.float64], atol=1e-6, rtol=0)
    assert float(weights[torch.float32][0, 0]) == 1.0


@pytest.mark.parametrize("dtype", DTYPES)
def test_thin_layer_after_thick_layer_sum_of_weights(dtype):
    """A tiny optical thickness before an opaque one: weights sum to <= 1, T non-increasing.

    (An exclusive sum computed as ``cumsum(tau) - tau`` loses the small tau to rounding next to a
    large one, which makes T rise again and the weights sum above 1.)
    """
    sigma = torch.tensor([[3e-4, 0.0, 1e4], [1e-9, 1e-9, 5e3], [0.1, 0.0, MAX_TAU * 10]], dtype=dtype)
    deltas = torch.ones_like(sigma)
    w, trans, _ = render_weights(sigma, deltas)
    assert torch.all(trans[:, 1:] <= trans[:, :-1])
    assert torch.all(w.sum(-1) <= 1 + 1e-6)
    torch.testing.assert_close(trans[:, 2], torch.exp(-(sigma[:, 0] + sigma[:, 1])), atol=1e-7, rtol=0)
    torch.testing.assert_close(render_transmittance(sigma, deltas), trans, atol=0, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_composite_depth_and_background_per_ray(dtype):
    g = torch.Generator().manual_seed(11)
    w = torch.rand(5, 8, generator=g, dtype=dtype) / 8
    w[0] = 0.0
    w[1] = 1e-8  # opacity 8e-8 < 1e-6: depth 0
    rgb = torch.rand(5, 8, 3, generator=g, dtype=dtype)
    t_mid = torch.sort(torch.rand(5, 8, generator=g, dtype=dtype) * 10, -1).values
    bg = torch.rand(5, 3, generator=g, dtype=dtype)
    out = composite(w, rgb, t_mid, bg)
    opacity = w.sum(-1)
    depth = (w * t_mid).sum(-1) / opacity
    depth[:2] = 0.0
    rgb_ref = (w[..., None] * rgb).sum(-2) + (1 - opacity)[:, None] * bg
    torch.testing.assert_close(out["opacity"], opacity)
    torch.testing.assert_close(out["depth"], depth)
    torch.testing.assert_close(out["rgb"], rgb_ref)
    # depth is an expected value of t: inside the sampled range where the opacity is not tiny
    assert torch.all(out["depth"][2:] >= t_mid[2:, 0]) and torch.all(out["depth"][2:] <= t_mid[2:, -1])


def _termination_mean_quadrature(sigma: float, t0: float, t1: float, n: int = 200_000) -> float:
    """Float64 twin of termination_depth for one interval: the mean of t under the termination
    density sigma exp(-sigma (t - t0)) on [t0, t1], by the midpoint rule on n sub-intervals."""
    if t1 <= t0:
        return t0
    t = t0 + (torch.arange(n, dtype=torch.float64) + 0.5) * (t1 - t0) / n
    p = torch.exp(-sigma * (t - t0))
    return float((p * t).sum() / p.sum())


@pytest.mark.parametrize("dtype", DTYPES)
def test_termination_depth_matches_quadrature(dtype):
    sigma, edges = _random_block(3, 12, torch.float64, seed=5, sigma_scale=80.0)
    got = termination_depth(sigma.to(dtype), edges[:, :-1].to(dtype), edges[:, 1:].to(dtype)).double()
    tol = 1e-9 if dtype == torch.float64 else 2e-5
    for r in range(3):
        for k in range(12):
            ref = _termination_mean_quadrature(float(sigma[r, k]), float(edges[r, k]), float(edges[r, k + 1]))
            assert abs(float(got[r, k]) - ref) < tol, (r, k, float(sigma[r, k]))


@pytest.mark.parametrize("dtype", DTYPES)
def test_termination_depth_limits_and_extremes(dtype):
    edges = torch.tensor([[1.0, 1.5, 2.0, 2.0, 3.0, 4.0, 5.0]], dtype=dtype)
    sigma = torch.tensor([[0.0, 1e-9, 7.0, 1e30, math.inf, 1e4]], dtype=dtype)
    got = termination_depth(sigma, edges[:, :-1], edges[:, 1:])[0]
    assert torch.isfinite(got).all()
    assert got[0] == 1.25  # transparent: the midpoint
    assert abs(float(got[1]) - 1.75) < 1e-6
    assert float(got[2]) == 2.0  # zero-width interval: its start
    # opaque: the start, up to delta / MAX_TAU (the optical thickness is clamped there)
    assert abs(float(got[3]) - 2.0) <= 1.01 / MAX_TAU and abs(float(got[4]) - 3.0) <= 1.01 / MAX_TAU
    assert abs(float(got[5]) - (4.0 + 1e-4)) < 1e-6  # t0 + 1 / sigma
    assert torch.all((got >= edges[0, :-1]) & (got <= 0.5 * (edges[0, 1:] + edges[0, :-1])))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n", [4, 16, 128])
def test_step_density_expected_depth_without_midpoint_bias(dtype, n):
    """A density step at an interval edge D, sigma after it: the expected termination depth is
    D + 1 / sigma whatever the interval width (the midpoints would put it half an interval
    behind, at D + delta / 2)."""
    near, far, sig = 1.0, 7.0, 1e3
    edges = torch.linspace(near, far, n + 1, dtype=torch.float64).expand(2, n + 1).contiguous()
    k = n // 2
    d = float(edges[0, k])
    sigma = torch.zeros(2, n, dtype=torch.float64)
    sigma[:, k:] = sig
    w, _, _ = render_weights(sigma.to(dtype), (edges[:, 1:] - edges[:, :-1]).to(dtype))
    out = composite(
        w,
        torch.ones(2, n, 3, dtype=dtype),
        termination_depth(sigma.to(dtype), edges[:, :-1].to(dtype), edges[:, 1:].to(dtype)),
    )
    torch.testing.assert_close(
        out["depth"].double(), torch.full((2,), d + 1 / sig, dtype=torch.float64), atol=2e-5, rtol=0
    )
