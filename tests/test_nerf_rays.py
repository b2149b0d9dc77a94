"""Pinhole rays (nerf.render.rays): the pinhole model run backwards, box clipping against a naive slab."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerf.render.rays import camera_rays, image_rays, pixel_centres, ray_aabb

DTYPES = [torch.float32, torch.float64]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (QR of a Gaussian matrix, signs fixed, det +1)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def make_c2w(rot: np.ndarray, trans: np.ndarray, dtype=torch.float64) -> torch.Tensor:
    c2w = np.eye(4)
    c2w[:3, :3] = rot
    c2w[:3, 3] = trans
    return torch.as_tensor(c2w, dtype=dtype)


def project(c2w: np.ndarray, fx, fy, cx, cy, xyz_world: np.ndarray):
    """World points (n, 3) -> pixel (u, v) and camera z (the module docstring's pinhole model)."""
    w2c = np.linalg.inv(c2w)
    xyz_cam = xyz_world @ w2c[:3, :3].T + w2c[:3, 3]
    x, y, z = xyz_cam.T
    return fx * x / (-z) + cx, -fy * y / (-z) + cy, z


def naive_slab(o, d, lo, hi, near, far):
    """Per-ray slab method in python floats; a zero direction component keeps the ray in its slab
    for all t if the origin is inside (faces included), else the ray misses."""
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


def test_pixel_centres_row_major():
    u, v = pixel_centres(3, 2)
    assert u.tolist() == [0.5, 1.5, 2.5, 0.5, 1.5, 2.5]
    assert v.tolist() == [0.5, 0.5, 0.5, 1.5, 1.5, 1.5]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed", range(5))
def test_centre_ray_looks_down_minus_z(dtype, seed):
    rng = np.random.default_rng(seed)
    rot, trans = random_rotation(rng), rng.uniform(-10, 10, 3)
    c2w = make_c2w(rot, trans, dtype)
    cx, cy = 31.5, 17.0
    o, d = camera_rays(c2w, 40.0, 55.0, cx, cy, torch.tensor(cx, dtype=dtype), torch.tensor(cy, dtype=dtype))
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(d.double().numpy(), -rot[:, 2], atol=tol)
    np.testing.assert_allclose(o.double().numpy(), trans, atol=tol * 10)
    # off-centre pixels: x right, y up in the camera frame
    _, d_right = camera_rays(
        c2w, 40.0, 55.0, cx, cy, torch.tensor(cx + 40.0, dtype=dtype), torch.tensor(cy, dtype=dtype)
    )
    _, d_down = camera_rays(
        c2w, 40.0, 55.0, cx, cy, torch.tensor(cx, dtype=dtype), torch.tensor(cy + 55.0, dtype=dtype)
    )
    np.testing.assert_allclose(d_right.double().numpy(), rot[:, 0] - rot[:, 2], atol=tol)
    np.testing.assert_allclose(d_down.double().numpy(), -rot[:, 1] - rot[:, 2], atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed", range(6))
def test_camera_rays_invert_the_pinhole_model(dtype, seed):
    rng = np.random.default_rng(seed)
    width, height = int(rng.integers(8, 200)), int(rng.integers(8, 200))
    if width == height:
        width += 3
    fx, fy = rng.uniform(1.0, 1e4, 2) if seed % 2 else rng.uniform(0.5, 2.0, 2) * max(width, height)
    cx, cy = width / 2 + rng.uniform(-3, 3), height / 2 + rng.uniform(-3, 3)
    rot, trans = random_rotation(rng), rng.uniform(-1e3, 1e3, 3) * (seed / 5)
    c2w = make_c2w(rot, trans)
    n = 300
    u = rng.uniform(0, width, n)
    v = rng.uniform(0, height, n)
    t = rng.uniform(0.1, 50.0, n)
    c2w_b = c2w.to(dtype) if seed % 3 else c2w[:3, :4].to(dtype)  # (4, 4) or (3, 4)
    o, d = camera_rays(c2w_b, fx, fy, cx, cy, torch.as_tensor(u, dtype=dtype), torch.as_tensor(v, dtype=dtype))
    assert o.shape == d.shape == (n, 3) and o.dtype == d.dtype == dtype
    pts = o.double().numpy() + t[:, None] * d.double().numpy()
    pu, pv, z = project(c2w.numpy(), fx, fy, cx, cy, pts)
    scale = 1e-9 if dtype == torch.float64 else 1e-4
    np.testing.assert_allclose(z, -t, atol=scale * (1 + np.abs(trans).max()), rtol=scale)
    np.testing.assert_allclose(pu, u, atol=scale * (fx + np.abs(trans).max() * fx / t.min()))
    np.testing.assert_allclose(pv, v, atol=scale * (fy + np.abs(trans).max() * fy / t.min()))


@pytest.mark.parametrize("dtype", DTYPES)
def test_camera_rays_batched_cameras(dtype):
    """Per-ray c2w (n, 4, 4) and per-ray intrinsics broadcast like the training loop uses them."""
    rng = np.random.default_rng(0)
    n = 16
    c2ws = torch.stack([make_c2w(random_rotation(rng), rng.uniform(-5, 5, 3), dtype) for _ in range(n)])
    K = torch.as_tensor(rng.uniform([50, 50, 10, 10], [200, 200, 30, 30], (n, 4)), dtype=dtype)
    u = torch.as_tensor(rng.uniform(0, 40, n), dtype=dtype)
    v = torch.as_tensor(rng.uniform(0, 40, n), dtype=dtype)
    o, d = camera_rays(c2ws, K[:, 0], K[:, 1], K[:, 2], K[:, 3], u, v)
    for i in range(n):
        o1, d1 = camera_rays(c2ws[i], K[i, 0], K[i, 1], K[i, 2], K[i, 3], u[i], v[i])
        torch.testing.assert_close(o[i], o1)
        torch.testing.assert_close(d[i], d1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_image_rays_row_major(dtype):
    rng = np.random.default_rng(1)
    width, height = 7, 5
    c2w = make_c2w(random_rotation(rng), rng.uniform(-2, 2, 3), dtype)
    intr = (9.0, 11.0, 3.4, 2.6)
    o, d = image_rays(c2w, intr, width, height)
    assert o.shape == d.shape == (width * height, 3)
    pts = (o + 2.0 * d).double().numpy()
    pu, pv, z = project(c2w.double().numpy(), *intr, pts)
    iv, iu = np.divmod(np.arange(width * height), width)
    np.testing.assert_allclose(pu, iu + 0.5, atol=1e-4)
    np.testing.assert_allclose(pv, iv + 0.5, atol=1e-4)
    np.testing.assert_allclose(z, -2.0, atol=1e-5)


AABB = torch.tensor([[-1.0, -2.0, -0.5], [1.0, 2.0, 0.5]], dtype=torch.float64)


@pytest.mark.parametrize("dtype", DTYPES)
def test_ray_through_box_centre(dtype):
    aabb = AABB.to(dtype)
    o = torch.tensor([[0.0, 0.0, -5.0], [3.0, 4.0, 0.25], [-7.0, 0.0, 0.0]], dtype=dtype)
    d = torch.tensor([[0.0, 0.0, 2.0], [-3.0, -4.0, -0.25], [0.5, 0.0, 0.0]], dtype=dtype)
    t_near, t_far, hit = ray_aabb(o, d, aabb)
    assert hit.all()
    torch.testing.assert_close(t_near, torch.tensor([2.25, 2 / 3, 12.0], dtype=dtype))
    torch.testing.assert_close(t_far, torch.tensor([2.75, 4 / 3, 16.0], dtype=dtype))
    # near / far clip the interval (scalars and per-ray tensors)
    t_near, t_far, hit = ray_aabb(o, d, aabb, near=2.5, far=15.0)
    assert hit.tolist() == [True, False, True]
    torch.testing.assert_close(t_near, torch.tensor([2.5, 2.5, 12.0], dtype=dtype))
    torch.testing.assert_close(t_far, torch.tensor([2.75, 2.5, 15.0], dtype=dtype))
    t_near, t_far, hit = ray_aabb(
        o,
        d,
        aabb,
        near=torch.tensor([2.6, 0.0, 0.0], dtype=dtype),
        far=torch.tensor([9.0, 1.0, 13.0], dtype=dtype),
    )
    assert hit.all()
    torch.testing.assert_close(t_near, torch.tensor([2.6, 2 / 3, 12.0], dtype=dtype))
    torch.testing.assert_close(t_far, torch.tensor([2.75, 1.0, 13.0], dtype=dtype))


@pytest.mark.parametrize("dtype", DTYPES)
def test_ray_that_misses(dtype):
    aabb = AABB.to(dtype)
    o = torch.tensor(
        [[0.0, 0.0, -5.0], [0.0, 0.0, -5.0], [5.0, 0.0, 0.0], [0.0, 3.0, 0.0], [2.0, 0.0, 0.0]],
        dtype=dtype,
    )
    d = torch.tensor(
        [[0.0, 0.0, -1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        dtype=dtype,
    )
    t_near, t_far, hit = ray_aabb(o, d, aabb)
    assert not hit.any()
    assert torch.equal(t_near, t_far)
    assert torch.isfinite(t_near).all()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_axis_parallel_rays(dtype, sign):
    """Direction components exactly 0 (both signs of zero): finite, correct slab."""
    aabb = AABB.to(dtype)
    z = 0.0 * sign
    o = torch.tensor(
        [
            [0.3, -1.9, -4.0],
            [0.999, 1.999, -4.0],
            [-0.3, 1.0, -0.2],
            [1.5, 0.0, -4.0],
            [0.0, 0.0, 0.0],
        ],
        dtype=dtype,
    )
    d = torch.tensor([[z, z, 1.0], [z, z, 1.0], [1.0, z, z], [z, z, 1.0], [z, 1.0, z]], dtype=dtype)
    t_near, t_far, hit = ray_aabb(o, d, aabb)
    assert torch.isfinite(t_near).all() and torch.isfinite(t_far).all()
    assert hit.tolist() == [True, True, True, False, True]
    torch.testing.assert_close(t_near, torch.tensor([3.5, 3.5, 0.0, t_near[3].item(), 0.0], dtype=dtype))
    torch.testing.assert_close(t_far[[0, 1, 2, 4]], torch.tensor([4.5, 4.5, 1.3, 2.0], dtype=dtype))
    assert t_near[3] == t_far[3]


@pytest.mark.parametrize("dtype", DTYPES)
def test_origins_on_faces_and_inside(dtype):
    """A point on a face counts as inside: rays into the box, along a face, and out of it."""
    aabb = AABB.to(dtype)
    lo, hi = aabb[0].tolist(), aabb[1].tolist()
    rows = []
    for axis in range(3):
        for side, coord in ((-1.0, lo[axis]), (1.0, hi[axis])):
            o = [0.1, 0.2, 0.05]
            o[axis] = coord
            inward = [0.0, 0.0, 0.0]
            inward[axis] = -side
            along = [0.0, 0.0, 0.0]
            along[(axis + 1) % 3] = 1.0  # in the face plane: zero component along the face normal
            outward = [0.3, 0.2, 0.1]
            outward[axis] = side
            # exit distances: inward crosses the box; along hits the next axis' max face
            size = hi[axis] - lo[axis]
            nxt = (axis + 1) % 3
            rows += [
                (o, inward, True, size),
                (o, along, True, hi[nxt] - o[nxt]),
                (o, outward, False, 0.0),
            ]
    o = torch.tensor([r[0] for r in rows], dtype=dtype)
    d = torch.tensor([r[1] for r in rows], dtype=dtype)
    t_near, t_far, hit = ray_aabb(o, d, aabb)
    assert torch.isfinite(t_near).all() and torch.isfinite(t_far).all()
    assert torch.all(t_near <= t_far)
    assert hit.tolist() == [r[2] for r in rows]
    assert torch.all(t_near == 0)
    torch.testing.assert_close(t_far, torch.tensor([r[3] for r in rows], dtype=dtype))
    # origins strictly inside, any direction: the interval starts at near = 0
    g = torch.Generator().manual_seed(0)
    o_in = aabb[0] + (aabb[1] - aabb[0]) * torch.rand(64, 3, generator=g, dtype=torch.float64).to(dtype)
    d_in = torch.randn(64, 3, generator=g, dtype=torch.float64).to(dtype)
    t_near, t_far, hit = ray_aabb(o_in, d_in, aabb)
    assert hit.all() and torch.all(t_near == 0) and torch.all(t_far > 0)
    assert torch.all((o_in + t_far[:, None] * d_in - aabb.mean(0)).abs() <= (aabb[1] - aabb[0]) / 2 * (1 + 1e-5) + 1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_zero_direction_component_near_a_face_is_not_clipped(dtype):
    """An origin inside the slab of a zero direction component, however close to the face,
    stays in that slab for all t: the interval is bounded by the other axes only."""
    aabb = AABB.to(dtype)
    eps = 1e-6 if dtype == torch.float32 else 1e-14
    o = torch.tensor(
        [[1.0 - eps, 0.0, -4.0], [-1.0 + eps, 0.0, -4.0], [1.0, 0.0, -4.0], [-1.0, 0.0, -4.0]],
        dtype=dtype,
    )
    d = torch.tensor([[0.0, 0.0, 1.0]] * 4, dtype=dtype)
    t_near, t_far, hit = ray_aabb(o, d, aabb)
    assert hit.all()
    torch.testing.assert_close(t_near, torch.full((4,), 3.5, dtype=dtype))
    torch.testing.assert_close(t_far, torch.full((4,), 4.5, dtype=dtype))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seed", range(4))
def test_ray_aabb_matches_naive_slab(dtype, seed):
    rng = np.random.default_rng(seed)
    n = 400
    lo = rng.uniform(-5, 0, 3)
    hi = lo + rng.uniform(0.1, 6, 3)
    o = rng.uniform(-10, 10, (n, 3))
    target = rng.uniform(lo - 1, hi + 1, (n, 3))  # aim near the box: about half hit
    d = (target - o) * rng.uniform(0.2, 3.0, (n, 1))
    d[rng.random((n, 3)) < 0.1] = 0.0  # some axis-parallel rays
    d[np.all(d == 0, axis=1)] = [0.0, 0.0, 1.0]
    near = 0.0 if seed % 2 else 0.5
    far = 1e10 if seed % 2 else 4.0
    aabb = torch.as_tensor(np.stack([lo, hi]), dtype=dtype)
    o_t, d_t = torch.as_tensor(o, dtype=dtype), torch.as_tensor(d, dtype=dtype)
    t_near, t_far, hit = ray_aabb(o_t, d_t, aabb, near, far)
    assert torch.isfinite(t_near).all() and torch.isfinite(t_far).all()
    assert torch.all(t_near <= t_far)
    assert torch.equal(hit, t_far > t_near)
    assert torch.equal(t_near[~hit], t_far[~hit])
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    # the reference runs on the same (rounded) inputs
    o64, d64, box = o_t.double().numpy(), d_t.double().numpy(), aabb.double().numpy()
    n_hits = 0
    for i in range(n):
        ref = naive_slab(o64[i], d64[i], box[0], box[1], near, far)
        if ref is None:
            assert not hit[i] or float(t_far[i] - t_near[i]) < tol, i
        elif ref[1] - ref[0] > tol:
            n_hits += 1
            assert hit[i], i
            assert abs(float(t_near[i]) - ref[0]) <= tol * (1 + abs(ref[0])), i
            assert abs(float(t_far[i]) - ref[1]) <= tol * (1 + abs(ref[1])), i
    assert 0.2 * n < n_hits < 0.9 * n


def test_world_to_pixels_inverts_camera_rays():
    """A point at z-depth t along the ray through (u, v) projects back to (u, v) at depth t."""
    from nerf.render.rays import world_to_pixels

    g = torch.Generator().manual_seed(7)
    c2w = torch.eye(4)
    c2w[:3, :3] = torch.linalg.qr(torch.randn(3, 3, generator=g))[0]
    c2w[:3, 3] = torch.tensor([0.3, -1.0, 2.0])
    u = torch.rand(50, generator=g) * 64
    v = torch.rand(50, generator=g) * 48
    t = 0.5 + torch.rand(50, generator=g) * 3
    o, d = camera_rays(c2w, 60.0, 58.0, 31.0, 25.0, u, v)
    pu, pv, z = world_to_pixels(o + t[:, None] * d, c2w, (60.0, 58.0, 31.0, 25.0))
    torch.testing.assert_close(pu, u, atol=1e-3, rtol=0)
    torch.testing.assert_close(pv, v, atol=1e-3, rtol=0)
    torch.testing.assert_close(z, t, atol=1e-4, rtol=1e-4)
