"""Sampling along rays (nerf.render.sampling): a naive inverse-transform twin, degenerate pdfs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerf.render.sampling import edges_from_points, merge_samples, sample_pdf, stratified_samples

DTYPES = [torch.float32, torch.float64]


def _naive_sample_pdf(edges, weights, n_samples, eps=1e-5, u=None):
    """Slow twin: per ray, invert the cdf of the piecewise-constant pdf by a linear scan.

    The weights are scaled so that their maximum is 1 before ``eps`` is added (the documented
    overflow guard of ``sample_pdf``); the quantiles are evenly spaced inside (0, 1).
    """
    edges = np.asarray(edges, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if u is None:
        u = np.linspace(0.0, 1.0, n_samples + 2)[1:-1]
    out = np.empty((edges.shape[0], n_samples))
    for r in range(edges.shape[0]):
        w = weights[r] / max(weights[r].max(), 1e-30) + eps
        pdf = w / w.sum()
        cdf = np.concatenate([[0.0], np.cumsum(pdf)])
        cdf[-1] = 1.0
        for j, q in enumerate(u):
            k = 0
            while k + 1 < len(pdf) and cdf[k + 1] <= q:  # bin k holds q: cdf[k] <= q < cdf[k + 1]
                k += 1
            frac = (q - cdf[k]) / (cdf[k + 1] - cdf[k])
            out[r, j] = edges[r, k] + min(max(frac, 0.0), 1.0) * (edges[r, k + 1] - edges[r, k])
    return out


def _random_edges(n_rays, n_bins, dtype, seed, zero_width=False):
    g = torch.Generator().manual_seed(seed)
    widths = torch.rand(n_rays, n_bins, generator=g, dtype=torch.float64) * 0.5
    if zero_width:
        widths[torch.rand(n_rays, n_bins, generator=g) < 0.3] = 0.0
    near = 1.0 + torch.rand(n_rays, 1, generator=g, dtype=torch.float64)
    return torch.cat([near, near + torch.cumsum(widths, -1)], -1).to(dtype)


def _assert_valid(t, edges):
    assert torch.isfinite(t).all()
    assert torch.all(t[:, 1:] >= t[:, :-1]), "samples not sorted"
    assert torch.all(t >= edges[:, :1]) and torch.all(t <= edges[:, -1:])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("zero_width", [False, True])
def test_sample_pdf_matches_naive_twin(dtype, seed, zero_width):
    n_rays, n_bins, n_samples = 12, 24, 40
    edges = _random_edges(n_rays, n_bins, dtype, seed, zero_width)
    g = torch.Generator().manual_seed(100 + seed)
    weights = torch.rand(n_rays, n_bins, generator=g, dtype=torch.float64) ** 3
    weights[torch.rand(n_rays, n_bins, generator=g) < 0.3] = 0.0
    weights[0] = 0.0
    weights = weights.to(dtype)
    t = sample_pdf(edges, weights, n_samples, deterministic=True)
    assert t.shape == (n_rays, n_samples) and t.dtype == dtype
    ref = _naive_sample_pdf(edges.double().numpy(), weights.double().numpy(), n_samples)
    tol = 1e-9 if dtype == torch.float64 else 2e-5
    np.testing.assert_allclose(t.double().numpy(), ref, atol=tol, rtol=0)
    _assert_valid(t, edges)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sample_pdf_all_zero_is_uniform(dtype):
    edges = torch.linspace(2.0, 6.0, 17, dtype=dtype).expand(3, 17)
    t = sample_pdf(edges, torch.zeros(3, 16, dtype=dtype), 9, deterministic=True)
    u = torch.linspace(0, 1, 11, dtype=torch.float64)[1:-1]
    torch.testing.assert_close(t.double(), (2.0 + 4.0 * u).expand(3, 9), atol=1e-5, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("deterministic", [True, False])
@pytest.mark.parametrize("hot", [0, 5, 15])
def test_sample_pdf_one_hot_stays_in_bin(dtype, deterministic, hot):
    edges = _random_edges(4, 16, dtype, 3)
    w = torch.zeros(4, 16, dtype=dtype)
    w[:, hot] = 1.0
    t = sample_pdf(edges, w, 32, deterministic, generator=torch.Generator().manual_seed(0))
    _assert_valid(t, edges)
    # the eps mass outside the hot bin is 15e-5 / (1 + 16e-5): at most a few of 32 samples leave it
    inside = (t >= edges[:, hot : hot + 1]) & (t <= edges[:, hot + 1 : hot + 2])
    assert inside.sum(-1).min() >= (32 if deterministic else 30)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("deterministic", [True, False])
def test_sample_pdf_degenerate_weights(dtype, deterministic):
    n_bins = 12
    edges = _random_edges(6, n_bins, dtype, 5, zero_width=True)
    w = torch.zeros(6, n_bins, dtype=dtype)
    w[1, 3] = 1e30
    w[2, :] = 1e30
    w[3, ::2] = 1e30
    w[3, 1::2] = 1e-30
    w[4, -1] = 1e30
    w[5, 0] = 1e-38 if dtype == torch.float32 else 1e-300
    edges[2, 4:8] = edges[2, 4]  # a run of zero-width bins with the spike weights
    edges[2, 8:] = torch.maximum(edges[2, 8:], edges[2, 4])
    for n in (1, 2, 17, 64):
        t = sample_pdf(edges, w, n, deterministic, generator=torch.Generator().manual_seed(n))
        assert t.shape == (6, n)
        _assert_valid(t, edges)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sample_pdf_zero_width_everything(dtype):
    edges = torch.full((3, 9), 4.25, dtype=dtype)
    w = torch.rand(3, 8, dtype=dtype)
    for det in (True, False):
        t = sample_pdf(edges, w, 10, det)
        assert torch.all(t == 4.25)


@pytest.mark.parametrize(
    "bad",
    [
        lambda w: w.index_fill_(1, torch.tensor([2]), -1e-3),
        lambda w: w.index_fill_(1, torch.tensor([0]), float("nan")),
        lambda w: w.index_fill_(1, torch.tensor([5]), float("inf")),
        lambda w: w.index_fill_(1, torch.tensor([7]), -float("inf")),
    ],
)
def test_sample_pdf_rejects_bad_weights(bad):
    edges = _random_edges(2, 8, torch.float32, 0)
    w = bad(torch.rand(2, 8))
    with pytest.raises(ValueError, match=r"\(2, 8\)"):
        sample_pdf(edges, w, 4, deterministic=True)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sample_pdf_reproducible(dtype):
    edges = _random_edges(5, 10, dtype, 1)
    w = torch.rand(5, 10, dtype=dtype, generator=torch.Generator().manual_seed(2))
    a = sample_pdf(edges, w, 16, deterministic=True)
    b = sample_pdf(edges, w, 16, deterministic=True)
    assert torch.equal(a, b)
    r1 = sample_pdf(edges, w, 16, deterministic=False, generator=torch.Generator().manual_seed(7))
    r2 = sample_pdf(edges, w, 16, deterministic=False, generator=torch.Generator().manual_seed(7))
    r3 = sample_pdf(edges, w, 16, deterministic=False, generator=torch.Generator().manual_seed(8))
    assert torch.equal(r1, r2)
    assert not torch.equal(r1, r3)
    _assert_valid(r1, edges)


def test_sample_pdf_random_mode_follows_pdf():
    """Random quantiles: the share of samples in each bin converges to the pdf."""
    edges = torch.tensor([[0.0, 1.0, 1.5, 4.0, 4.0, 5.0]], dtype=torch.float64)
    w = torch.tensor([[1.0, 0.0, 3.0, 2.0, 4.0]], dtype=torch.float64)
    n = 20000
    t = sample_pdf(edges, w, n, deterministic=False, generator=torch.Generator().manual_seed(0))
    p = (w / w.amax() + 1e-5)[0]
    p = p / p.sum()
    counts = torch.tensor([((t >= edges[0, k]) & (t < edges[0, k + 1])).sum() for k in range(5)], dtype=torch.float64)
    counts[-1] += (t == 5.0).sum()
    observed = counts / n
    expected = p.clone()
    expected[4] += expected[3]  # the zero-width bin at 4.0 has no interior; its mass sits at t = 4.0
    expected[3] = 0.0
    assert torch.all((observed - expected).abs() < 0.015), (observed, expected)
    # within a bin the samples are uniform: the mean of those in [1.5, 4) is ~2.75
    mid = t[(t >= 1.5) & (t < 4.0)]
    assert abs(mid.mean().item() - 2.75) < 0.03


def test_sample_pdf_no_gradient_to_positions():
    edges = _random_edges(3, 8, torch.float64, 0).requires_grad_(True)
    w = torch.rand(3, 8, dtype=torch.float64).requires_grad_(True)
    for det in (True, False):
        t = sample_pdf(edges, w, 5, det)
        assert not t.requires_grad and t.grad_fn is None


@pytest.mark.parametrize("dtype", DTYPES)
def test_stratified_midpoints_and_edges(dtype):
    t_near = torch.tensor([0.0, 2.0, 1e3, 5.0], dtype=dtype)
    t_far = torch.tensor([1.0, 6.0, 1e3 + 1.0, 5.0], dtype=dtype)  # last ray: empty interval
    t, edges = stratified_samples(t_near, t_far, 8, perturb=False)
    assert t.shape == (4, 8) and edges.shape == (4, 9)
    k = torch.arange(8, dtype=torch.float64)
    expected = t_near[:, None].double() + (t_far - t_near)[:, None].double() * (k + 0.5) / 8
    tol = 1e-12 if dtype == torch.float64 else 1e-4
    torch.testing.assert_close(t.double(), expected, atol=tol, rtol=0)
    torch.testing.assert_close(edges[:, 0], t_near, atol=0, rtol=0)
    torch.testing.assert_close(edges[:, -1], t_far, atol=tol, rtol=0)
    torch.testing.assert_close(t, 0.5 * (edges[:, 1:] + edges[:, :-1]), atol=tol, rtol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_stratified_jitter_inside_bins(dtype):
    g = torch.Generator().manual_seed(0)
    t_near = torch.rand(50, generator=g, dtype=dtype) * 3
    t_far = t_near + torch.rand(50, generator=g, dtype=dtype) * 5
    t, edges = stratified_samples(t_near, t_far, 16, perturb=True, generator=torch.Generator().manual_seed(1))
    assert torch.all(t >= edges[:, :-1]) and torch.all(t <= edges[:, 1:])
    assert torch.all(t[:, 1:] >= t[:, :-1])
    # actually jittered (not midpoints), and reproducible with the same generator seed
    t_mid, _ = stratified_samples(t_near, t_far, 16, perturb=False)
    assert (t - t_mid).abs().max() > 1e-3
    t2, _ = stratified_samples(t_near, t_far, 16, perturb=True, generator=torch.Generator().manual_seed(1))
    assert torch.equal(t, t2)
    # the jitter is spread over each bin: relative positions are roughly uniform in [0, 1)
    rel = ((t - edges[:, :-1]) / (edges[:, 1:] - edges[:, :-1])).flatten()
    assert 0.45 < rel.mean().item() < 0.55 and rel.min() < 0.05 and rel.max() > 0.95


@pytest.mark.parametrize("dtype", DTYPES)
def test_merge_samples_sorted_and_bracketed(dtype):
    g = torch.Generator().manual_seed(4)
    t_near = torch.rand(20, generator=g, dtype=dtype)
    t_far = t_near + 1.0 + torch.rand(20, generator=g, dtype=dtype)
    t_c, edges_c = stratified_samples(t_near, t_far, 8, perturb=True, generator=g)
    w = torch.rand(20, 8, generator=g, dtype=dtype)
    t_f = sample_pdf(edges_c, w, 12, deterministic=False, generator=g)
    t_f[0] = t_c[0, 3]  # duplicates of a coarse point
    t, edges = merge_samples(t_c, t_f, t_near, t_far)
    assert t.shape == (20, 20) and edges.shape == (20, 21)
    assert torch.all(t[:, 1:] >= t[:, :-1])
    assert torch.all(edges[:, :-1] <= t) and torch.all(t <= edges[:, 1:])
    assert torch.equal(edges[:, 0], t_near) and torch.equal(edges[:, -1], t_far)
    # the union as a multiset
    assert torch.equal(t, torch.sort(torch.cat([t_c, t_f], -1), -1).values)
    assert not t.requires_grad


def test_edges_from_points_midpoints():
    t = torch.tensor([[1.0, 2.0, 4.0]])
    e = edges_from_points(t, torch.tensor([0.5]), torch.tensor([5.0]))
    assert torch.equal(e, torch.tensor([[0.5, 1.5, 3.0, 5.0]]))


def test_naive_twin_sanity():
    """The twin itself on a case done by hand: two bins [0,1], [1,3] with weights 1 and 3."""
    ref = _naive_sample_pdf([[0.0, 1.0, 3.0]], [[1.0, 3.0]], 3, eps=0.0, u=[0.125, 0.25, 0.625])
    np.testing.assert_allclose(ref, [[0.5, 1.0, 2.0]], atol=1e-12)
    assert math.isclose(float(ref[0, 1]), 1.0)
