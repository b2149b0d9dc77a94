"""Property and crash-safety tests of the functional core (hypothesis).

Each property runs twice: a few examples in the default suite (seconds), many more under
``-m stress``. ``derandomize=True`` makes every run draw the same examples.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nerf.render.rays import camera_rays, ray_aabb
from nerf.render.sampling import merge_samples, sample_pdf, stratified_samples
from nerf.render.volrend import composite, render_weights

FAST = settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
STRESS = settings(
    max_examples=500,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

INF = math.inf

# ----------------------------------------------------------------------------- volume rendering

density = st.one_of(
    st.sampled_from([0.0, INF, 1e30, 1e-30, 1e4, 1.0, 3e-4]),
    st.floats(0.0, 1e30, allow_nan=False),
    st.floats(0.0, 10.0, allow_nan=False),
)
interval = st.one_of(
    st.sampled_from([0.0, 1e-10, 1.0, 1e10]),
    st.floats(0.0, 1e10, allow_nan=False),
    st.floats(0.0, 1.0, allow_nan=False),
)


@st.composite
def density_blocks(draw):
    n_rays = draw(st.integers(1, 3))
    n_samples = draw(st.integers(1, 12))
    n = n_rays * n_samples
    sigma = draw(st.lists(density, min_size=n, max_size=n))
    deltas = draw(st.lists(interval, min_size=n, max_size=n))
    return (np.array(sigma).reshape(n_rays, n_samples), np.array(deltas).reshape(n_rays, n_samples))


def _check_render(sigma_np, deltas_np, dtype):
    sigma = torch.as_tensor(sigma_np).to(dtype).requires_grad_(True)
    deltas = torch.as_tensor(deltas_np).to(dtype).requires_grad_(True)
    w, trans, alpha = render_weights(sigma, deltas)
    for x in (w, trans, alpha):
        assert torch.isfinite(x).all()
    assert torch.all(w >= 0)
    assert torch.all(w.sum(-1) <= 1 + 1e-6), w.sum(-1)
    assert torch.all(trans[..., 1:] <= trans[..., :-1]), trans
    assert torch.all((trans >= 0) & (trans <= 1)) and torch.all((alpha >= 0) & (alpha <= 1))
    t_mid = torch.cumsum(deltas.detach(), -1) - 0.5 * deltas.detach()
    rgb = torch.linspace(0, 1, 3 * w.numel(), dtype=dtype).reshape(*w.shape, 3).requires_grad_(True)
    out = composite(w, rgb, t_mid, torch.full((3,), 0.5, dtype=dtype))
    for x in out.values():
        assert torch.isfinite(x).all()
    assert torch.all((out["opacity"] >= 0) & (out["opacity"] <= 1 + 1e-6))
    coef = torch.linspace(-1, 1, w.numel(), dtype=dtype).reshape(w.shape)
    loss = (w * coef).sum() + trans.sum() + alpha.sum() + out["rgb"].sum() + out["opacity"].sum()
    loss = loss + (out["depth"] / (1 + t_mid[:, -1])).sum()
    loss.backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(deltas.grad).all() and torch.isfinite(rgb.grad).all()
    return w.detach()


def _render_properties(block):
    sigma, deltas = block
    w32 = _check_render(sigma, deltas, torch.float32)
    _check_render(sigma, deltas, torch.float64)
    # float32 against float64 on the same (float32-representable) inputs
    s32 = torch.as_tensor(sigma).float()
    d32 = torch.as_tensor(deltas).float()
    w64, _, _ = render_weights(s32.double(), d32.double())
    assert torch.all((w32.double() - w64).abs() <= 1e-5), (w32, w64)
    # bfloat16 field outputs cast to float32 at the renderer boundary
    _check_render(
        torch.as_tensor(sigma).to(torch.bfloat16).float().numpy(),
        torch.as_tensor(deltas).to(torch.bfloat16).float().numpy(),
        torch.float32,
    )


@FAST
@given(density_blocks())
def test_render_weights_properties(block):
    _render_properties(block)


@pytest.mark.stress
@STRESS
@given(density_blocks())
def test_render_weights_properties_stress(block):
    _render_properties(block)


# ----------------------------------------------------------------------------- sampling

pdf_weight = st.one_of(
    st.sampled_from([0.0, 0.0, 1.0, 1e30, 1e-30]),
    st.floats(0.0, 1e30, allow_nan=False),
    st.floats(0.0, 1.0, allow_nan=False),
)
bin_width = st.one_of(st.sampled_from([0.0, 0.0, 1e-6, 1.0]), st.floats(0.0, 100.0, allow_nan=False))


@st.composite
def pdf_cases(draw):
    n_rays = draw(st.integers(1, 3))
    n_bins = draw(st.integers(1, 16))
    kind = draw(st.sampled_from(["any", "zeros", "one_hot", "spikes"]))
    n = n_rays * n_bins
    if kind == "zeros":
        w = np.zeros(n)
    elif kind == "one_hot":
        w = np.zeros(n)
        w[draw(st.integers(0, n - 1))] = draw(st.sampled_from([1.0, 1e30, 1e-30]))
    elif kind == "spikes":
        w = np.array(draw(st.lists(st.sampled_from([0.0, 1e30, 1e-30, 1.0]), min_size=n, max_size=n)))
    else:
        w = np.array(draw(st.lists(pdf_weight, min_size=n, max_size=n)))
    widths = np.array(draw(st.lists(bin_width, min_size=n, max_size=n))).reshape(n_rays, n_bins)
    near = np.array(draw(st.lists(st.floats(-1e3, 1e3), min_size=n_rays, max_size=n_rays)))
    edges = np.concatenate([near[:, None], near[:, None] + np.cumsum(widths, -1)], -1)
    n_samples = draw(st.integers(1, 32))
    deterministic = draw(st.booleans())
    seed = draw(st.integers(0, 2**31 - 1))
    return edges, w.reshape(n_rays, n_bins), n_samples, deterministic, seed


def _sampling_properties(case):
    edges_np, w_np, n_samples, deterministic, seed = case
    for dtype in (torch.float32, torch.float64):
        edges = torch.as_tensor(edges_np).to(dtype)
        edges = torch.cummax(edges, -1).values  # keep them sorted after rounding to float32
        w = torch.as_tensor(w_np).to(dtype)
        t = sample_pdf(edges, w, n_samples, deterministic, generator=torch.Generator().manual_seed(seed))
        assert t.shape == (edges.shape[0], n_samples) and t.dtype == dtype
        assert torch.isfinite(t).all()
        assert torch.all(t[:, 1:] >= t[:, :-1]), (edges, t)
        assert torch.all(t >= edges[:, :1]) and torch.all(t <= edges[:, -1:])
        # merged with coarse samples of the same rays: sorted and bracketed by the new edges
        t_c, _ = stratified_samples(
            edges[:, 0],
            edges[:, -1],
            edges.shape[1] - 1,
            perturb=not deterministic,
            generator=torch.Generator().manual_seed(seed),
        )
        tm, em = merge_samples(t_c, t, edges[:, 0], edges[:, -1])
        assert torch.all(tm[:, 1:] >= tm[:, :-1])
        assert torch.all(em[:, :-1] <= tm) and torch.all(tm <= em[:, 1:])


@FAST
@given(pdf_cases())
def test_sample_pdf_properties(case):
    _sampling_properties(case)


@pytest.mark.stress
@STRESS
@given(pdf_cases())
def test_sample_pdf_properties_stress(case):
    _sampling_properties(case)


# ----------------------------------------------------------------------------- rays and the box


def _rotation(kind, seed):
    rng = np.random.default_rng(seed)
    if kind == "qr":
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
    else:  # axis-parallel: a signed permutation, so the centre ray has two zero components
        q = np.eye(3)[rng.permutation(3)] * rng.choice([-1.0, 1.0], 3)
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _naive_slab(o, d, lo, hi, near=0.0, far=1e10):
    """Per-ray slab method; a zero direction component keeps the ray in its slab for all t if the
    origin is in it (faces included), else the ray misses. (t0, t1) or None."""
    t0, t1 = -math.inf, math.inf
    for a in range(3):
        if d[a] == 0.0:
            if not (lo[a] <= o[a] <= hi[a]):
                return None
            continue
        ta, tb = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
    t0, t1 = max(t0, near), min(t1, far)
    return (t0, t1) if t1 > t0 else None


def _look_at(origin, target):
    """c2w rotation whose -z axis points from origin to target (OpenGL)."""
    f = target - origin
    f = f / np.linalg.norm(f)
    z = -f
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


@st.composite
def camera_cases(draw):
    rot_kind = draw(st.sampled_from(["qr", "axis"]))
    seed = draw(st.integers(0, 2**31 - 1))
    centre = np.array(draw(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3)))
    half = np.array(draw(st.lists(st.floats(1e-3, 1e3), min_size=3, max_size=3)))
    where = draw(st.sampled_from(["outside", "face", "inside", "corner"]))
    rng = np.random.default_rng(seed)
    if where == "outside":
        origin = np.array(draw(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3)))
    elif where == "face":
        origin = centre + half * rng.uniform(-1, 1, 3)
        a = rng.integers(3)
        origin[a] = centre[a] + half[a] * rng.choice([-1.0, 1.0])
    elif where == "inside":
        origin = centre + half * rng.uniform(-0.99, 0.99, 3)
    else:
        origin = centre + half * rng.choice([-1.0, 1.0], 3)
    width = draw(st.integers(1, 64))
    height = draw(st.integers(1, 64).filter(lambda h: h != width))
    fx = draw(st.floats(1.0, 1e4))
    fy = draw(st.floats(1.0, 1e4))
    return {
        "rot_kind": rot_kind,
        "seed": seed,
        "centre": centre,
        "half": half,
        "where": where,
        "origin": origin,
        "width": width,
        "height": height,
        "fx": fx,
        "fy": fy,
    }


def _ray_properties(case):
    rot = _rotation(case["rot_kind"], case["seed"])
    lo, hi = case["centre"] - case["half"], case["centre"] + case["half"]
    width, height, fx, fy = case["width"], case["height"], case["fx"], case["fy"]
    cx, cy = width / 2, height / 2
    rng = np.random.default_rng(case["seed"] + 1)
    u = np.concatenate([[cx, 0.0, width, 0.5], rng.uniform(0, width, 28)])
    v = np.concatenate([[cy, 0.0, height, height - 0.5], rng.uniform(0, height, 28)])
    for dtype in (torch.float32, torch.float64):
        aabb = torch.as_tensor(np.stack([lo, hi])).to(dtype)
        lo_t, hi_t = aabb[0].double().numpy(), aabb[1].double().numpy()
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = rot, case["origin"]
        # a face / corner origin has the same float64 numbers as lo / hi there: equal after rounding
        c2w_t = torch.as_tensor(c2w).to(dtype)
        o, d = camera_rays(c2w_t, fx, fy, cx, cy, torch.as_tensor(u).to(dtype), torch.as_tensor(v).to(dtype))
        if case["rot_kind"] == "axis":
            assert int((d[0] == 0).sum()) == 2  # the centre ray is axis-parallel
        t_near, t_far, hit = ray_aabb(o, d, aabb)
        assert torch.isfinite(t_near).all() and torch.isfinite(t_far).all()
        assert torch.all(t_near <= t_far) and torch.all(t_near >= 0)
        assert torch.equal(hit, t_far > t_near)
        assert torch.equal(t_near[~hit], t_far[~hit])
        o64, d64 = o.double().numpy(), d.double().numpy()
        # the naive slab on the same rounded inputs (zero components handled exactly)
        rel = 1e-9 if dtype == torch.float64 else 1e-3
        scale = 1.0 + max(np.abs(o64).max(), np.abs(lo_t).max(), np.abs(hi_t).max())
        for i in range(o64.shape[0]):
            ref = _naive_slab(o64[i], d64[i], lo_t, hi_t)
            tol = rel * scale * (1.0 + (abs(ref[1]) if ref else 0.0))
            if ref is None:
                assert not hit[i] or float(t_far[i] - t_near[i]) <= tol, (i, o64[i], d64[i])
            elif ref[1] - ref[0] > 2 * tol:
                assert hit[i], (i, o64[i], d64[i], ref)
                assert abs(float(t_near[i]) - ref[0]) <= tol and abs(float(t_far[i]) - ref[1]) <= tol, (i, ref)
        # certain misses: outside the box beyond a face plane and not moving towards it
        away = ((o64 > hi_t) & (d64 >= 0)) | ((o64 < lo_t) & (d64 <= 0))
        assert not hit[torch.as_tensor(away.any(-1))].any()
        # certain hits: strictly inside the box (any direction leaves it at some t > 0)
        inside = np.all((o64 > lo_t) & (o64 < hi_t), -1)
        assert hit[torch.as_tensor(inside)].all()
        # look-at rays from outside: towards the centre hits, the opposite direction misses
        centre = 0.5 * (lo_t + hi_t)
        o_out = centre + (hi_t - lo_t) * rng.choice([-1.0, 1.0], 3) * rng.uniform(0.6, 3.0, 3)
        c2w_la = np.eye(4)
        c2w_la[:3, :3], c2w_la[:3, 3] = _look_at(o_out, centre), o_out
        o2, d2 = camera_rays(
            torch.as_tensor(c2w_la).to(dtype),
            fx,
            fy,
            cx,
            cy,
            torch.tensor(cx, dtype=dtype),
            torch.tensor(cy, dtype=dtype),
        )
        o2, d2 = o2[None], d2[None]
        tn, tf, h = ray_aabb(torch.cat([o2, o2]), torch.cat([d2, -d2]), aabb)
        scale = np.abs(np.concatenate([o_out, centre])).max() + 1.0
        if (hi_t - lo_t).min() > 1e-4 * scale:
            assert bool(h[0]), (tn, tf)
            dist = np.linalg.norm(centre - o_out) / np.linalg.norm(d2[0].double().numpy())
            assert float(tn[0]) <= dist * (1 + 1e-4) and float(tf[0]) >= dist * (1 - 1e-4)
        assert not bool(h[1]) and float(tn[1]) == float(tf[1])


@FAST
@given(camera_cases())
def test_rays_and_box_properties(case):
    _ray_properties(case)


@pytest.mark.stress
@STRESS
@given(camera_cases())
def test_rays_and_box_properties_stress(case):
    _ray_properties(case)
