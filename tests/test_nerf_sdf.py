"""The SDF field (NeuS's opacity on a distance grid) against closed forms, naive twins and its
invariants: frontal and grazing rays agree on where the surface is."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _sdf_models import VOXEL, sdf_sphere_model

from eval.mesh_options import RESIDUAL_MESH_LEVEL
from nerf.fields import GridField, SDFGridField
from nerf.fields.encoding import normalize_to_box
from nerf.fields.hull import frames_object, grid_vertices, hull_inside, mesh_inside, visual_hull_sdf
from nerf.fields.sdf import CURVATURE_WEIGHT, EIKONAL_WEIGHT, eikonal_and_curvature
from nerf.fields.trilinear import grid_read
from nerf.render.rays import camera_rays, pixel_centres
from nerf.render.volrend import MAX_TAU, median_depth, render_weights, sdf_interval_thickness
from nerfkit.cameras import look_at_c2w

DTYPES = [torch.float32, torch.float64]


def _naive_thickness(sdf, k):
    """Slow twin in float64: NeuS's alpha = max((Phi_i - Phi_i+1) / Phi_i, 0), tau = -log(1 - alpha)."""
    out = []
    for row in sdf.double().tolist():
        phi = [1.0 / (1.0 + math.exp(-k * s)) for s in row]
        out.append([-math.log1p(-max((a - b) / a, 0.0)) for a, b in zip(phi[:-1], phi[1:])])
    return torch.tensor(out, dtype=torch.float64)


@pytest.mark.parametrize("dtype", DTYPES)
def test_interval_thickness_matches_naive_twin(dtype):
    g = torch.Generator().manual_seed(0)
    sdf = (torch.rand(16, 33, generator=g, dtype=torch.float64) - 0.5) * 4
    tau = sdf_interval_thickness(sdf.to(dtype), 3.0)
    assert tau.dtype == dtype and tau.shape == (16, 32)
    torch.testing.assert_close(tau.double(), _naive_thickness(sdf, 3.0), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("t0", [1.0, 2.37])
@pytest.mark.parametrize("k", [5.0, 50.0])
def test_frontal_ray_is_half_opaque_at_the_zero_level(dtype, t0, k):
    """A ray meeting a plane head-on (sdf = t0 - t): T = 1/2 exactly where the distance is 0,
    and the median depth of the intervals is t0 however sharp the surface."""
    edges = torch.cat([torch.linspace(0.0, t0, 41), torch.linspace(t0, 4.0, 41)[1:]]).to(dtype)[None]
    tau = sdf_interval_thickness(t0 - edges, k)
    sigma = tau / (edges[:, 1:] - edges[:, :-1])
    _, trans, _ = render_weights(sigma, edges[:, 1:] - edges[:, :-1])
    phi0 = 1.0 / (1.0 + math.exp(-k * t0))
    assert float(trans[0, 40]) == pytest.approx(0.5 / phi0, rel=1e-5)
    assert float(median_depth(sigma, edges)[0]) == pytest.approx(t0, abs=1e-5 * t0 + 2.0 / k * (1 - phi0) + 1e-6)


@pytest.mark.parametrize("radius", [1.0, 10.0, 100.0])
@pytest.mark.parametrize("miss", [-0.05, 0.0, 0.05, 0.2])
def test_grazing_ray_opacity_does_not_depend_on_the_chord(radius, miss):
    """A ray whose closest point is ``miss`` from a sphere's surface ends with opacity
    1 - Phi(miss) / Phi(s_0) at any radius: the 10x and 100x longer chords through the surface's
    skin add nothing (the distance grows again after the closest point)."""
    k = 20.0
    rho = radius + miss  # closest distance of the ray to the centre
    half = math.sqrt(max((radius + 1.0) ** 2 - rho**2, 1e-12))
    t = torch.linspace(-half, half, 20001, dtype=torch.float64)
    sdf = torch.sqrt(t * t + rho * rho) - radius
    tau = sdf_interval_thickness(sdf[None], k)
    opacity = 1.0 - math.exp(-float(tau.sum()))
    phi = lambda s: 1.0 / (1.0 + math.exp(-k * s))  # noqa: E731
    expected = 1.0 - phi(miss) / phi(float(sdf[0]))
    assert opacity == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_interval_thickness_extremes_are_finite(dtype):
    sdf = torch.tensor([[1e30, 1e6, 0.0, -1e6, -1e30, -1e30, 1e30]], dtype=dtype, requires_grad=True)
    for k in (1e-6, 1.0, 1e6):
        tau = sdf_interval_thickness(sdf, k)
        tau_d = tau.detach()
        assert bool(torch.isfinite(tau_d).all()) and float(tau_d.min()) >= 0 and float(tau_d.max()) <= MAX_TAU
        (g,) = torch.autograd.grad(tau.sum(), sdf)
        assert bool(torch.isfinite(g).all())


def test_interval_thickness_gradcheck():
    g = torch.Generator().manual_seed(1)
    sdf = ((torch.rand(3, 9, generator=g, dtype=torch.float64) - 0.5) * 2).requires_grad_()
    sdf.data = torch.sort(sdf.data, dim=-1, descending=True).values + 1e-3 * torch.arange(9)  # no ties at the kink
    assert torch.autograd.gradcheck(lambda s: sdf_interval_thickness(s, 2.5), (sdf,))


# ---------------------------------------------------------------------------------------- field


def _field(res=32, width=0.5, residual=False):
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    return SDFGridField(aabb, width=width, res_density=res, res_color=8, color_channels=4, hidden=8, residual=residual)


def test_new_field_is_a_sphere_of_unit_gradient():
    f = _field(res=48)
    # the sphere of 0.8 of the box: zero on it, in voxels elsewhere
    x = torch.tensor([[0.8, 0.0, 0.0], [0.0, -0.8, 0.0], [0.0, 0.0, 0.4]])
    s = f.sdf(x).detach()
    assert abs(float(s[0])) < 0.05 and abs(float(s[1])) < 0.05  # trilinear between vertices of a curved surface
    assert float(s[2]) == pytest.approx(-0.4 * 47 / 2, abs=0.05)
    assert float(f.eikonal_loss().detach()) < 1e-3  # a true distance (the centre's few vertices aside)
    f.set_distance(torch.zeros(48, 48, 48))
    assert float(f.eikonal_loss().detach()) == pytest.approx(1.0, abs=1e-4)


def _naive_eikonal_and_curvature(g, band):
    """Vertex by vertex, in float64: central differences and the 7-point Laplacian."""
    a, b, c = g.shape
    eik, curv, n_band = [], 0.0, 0
    for i in range(1, a - 1):
        for j in range(1, b - 1):
            for k in range(1, c - 1):
                grad = [(g[i + 1, j, k] - g[i - 1, j, k]) / 2, (g[i, j + 1, k] - g[i, j - 1, k]) / 2]
                grad.append((g[i, j, k + 1] - g[i, j, k - 1]) / 2)
                eik.append((math.sqrt(sum(float(x) ** 2 for x in grad)) - 1.0) ** 2)
                lap = sum(float(g[i + d[0], j + d[1], k + d[2]]) for d in _SIX) - 6 * float(g[i, j, k])
                if abs(float(g[i, j, k])) < band:
                    curv += abs(lap)
                    n_band += 1
    return sum(eik) / len(eik), curv / max(n_band, 1)


_SIX = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]


@pytest.mark.parametrize("shape", [(6, 7, 5), (3, 3, 3), (4, 9, 3)])
def test_eikonal_and_curvature_match_a_naive_twin(shape):
    g = torch.randn(shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 2.0
    eik, curv = eikonal_and_curvature(g, band=1.5)
    want_eik, want_curv = _naive_eikonal_and_curvature(g, 1.5)
    assert float(eik) == pytest.approx(want_eik, rel=1e-12)
    assert float(curv) == pytest.approx(want_curv, rel=1e-12)


def test_curvature_of_spheres_planes_and_creases():
    """A sphere's distance has Laplacian 2 / r; a plane's, 0; a crease (the hull's edge where two
    silhouettes' cones meet) costs far more than the smooth surface through it; nothing in the
    band, or too small a block, costs 0 and still has a gradient."""
    lin = torch.arange(40, dtype=torch.float64)
    z, y, x = torch.meshgrid(lin, lin, lin, indexing="ij")
    for r in (8.0, 15.0):
        sphere = ((x - 19.5) ** 2 + (y - 19.5) ** 2 + (z - 19.5) ** 2).sqrt() - r
        eik, curv = eikonal_and_curvature(sphere)
        assert float(curv) == pytest.approx(2.0 / r, rel=0.05)
        assert float(eik) < 1e-3
    plane = (x + 2 * y - 2 * z) / 3.0 - 1.0
    assert float(eikonal_and_curvature(plane)[1]) < 1e-9
    # a 90-degree ridge along z at y = 19.5 (its two planes' distances, the larger), and a plane
    # through it: the ridge's two vertex rows hold Laplacian 1 / sqrt(2), about 2 / 38 of the band
    crease = torch.maximum(x + (y - 19.5), x - (y - 19.5)) / math.sqrt(2) - 25.0
    smooth = x / math.sqrt(2) - 25.0
    assert float(eikonal_and_curvature(crease)[1]) > 0.03 > 1e-9 > float(eikonal_and_curvature(smooth)[1])
    far = torch.full((5, 5, 5), 10.0, requires_grad=True)
    eik, curv = eikonal_and_curvature(far)
    assert float(curv.detach()) == 0.0
    (eik + curv).backward()
    assert far.grad is not None
    tiny = torch.zeros(2, 5, 5, requires_grad=True)
    assert [float(t.detach()) for t in eikonal_and_curvature(tiny)] == [0.0, 0.0]


@pytest.mark.parametrize("residual", [False, True])
def test_cell_max_density_bounds_the_density_in_every_cell(residual):
    f = _field(res=20, residual=residual)
    with torch.no_grad():
        f.distance_grid.add_(torch.randn(f.distance_grid.shape, generator=torch.Generator().manual_seed(2)))
        if residual:
            f.residual_grid.copy_(4 * torch.randn(f.residual_grid.shape, generator=torch.Generator().manual_seed(5)))
    res = 8
    bound = f.cell_max_density(res)  # [ix, iy, iz]
    g = torch.Generator().manual_seed(3)
    x = torch.rand(20000, 3, generator=g) * 2 - 1
    cell = ((x + 1) / 2 * res).long().clamp(max=res - 1)
    dens = f.density(x)
    assert bool((dens <= bound[cell[:, 0], cell[:, 1], cell[:, 2]] * (1 + 1e-5)).all())


@pytest.mark.parametrize("act", ["softplus", "trunc_exp"])
def test_coarse_grid_starts_as_the_fine_fields_density(act):
    """``GridField.start_from_field``: at its vertices the coarse density is the fine SDF's
    density where that is above the coarse grid's start, and the start elsewhere."""
    fine = _field(res=33, width=1.0, residual=True)
    aabb = fine.aabb
    coarse = GridField(aabb, res_density=17, res_color=4, color_channels=4, hidden=8, density_act=act)
    start = float(coarse.density(torch.zeros(1, 3)).detach())
    said = coarse.start_from_field(fine)
    assert "coarse field" in said
    x = grid_vertices(aabb, 17)
    want = torch.maximum(fine.density(x).detach(), torch.tensor(start))
    torch.testing.assert_close(coarse.density(x).detach(), want, rtol=1e-4, atol=1e-6)
    inside, outside = torch.zeros(1, 3), torch.tensor([[0.95, 0.95, 0.95]])
    assert float(coarse.density(inside).detach()) > 100 * start  # inside the fine field's sphere: opaque
    assert float(coarse.density(outside).detach()) == pytest.approx(start, rel=1e-4)  # outside: unchanged


def test_interval_thickness_of_the_field_is_that_of_its_distance():
    f = _field()
    g = torch.Generator().manual_seed(4)
    pts = torch.rand(5, 7, 3, generator=g) * 1.6 - 0.8
    expected = sdf_interval_thickness(f.sdf(pts.reshape(-1, 3)).view(5, 7), 1.0 / f.width)
    torch.testing.assert_close(f.interval_thickness(pts), expected)


@pytest.mark.parametrize("steps", [0, 40])
def test_width_schedule_follows_the_steps_or_the_budget(steps):
    """``width_steps`` > 0: linear over those steps, whatever the budget; 0: over the first
    third of the budget (``fraction`` done), whatever the step; constant after."""
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    f = SDFGridField(aabb, width=1.0, width_end=0.2, width_steps=steps, res_density=8, res_color=4, hidden=8)
    seen = []
    for step, fraction in [(0, 0.0), (10, 1.0 / 6), (20, 0.05), (40, 1.0 / 3), (400, 1.0)]:
        f.on_step(step, fraction)
        seen.append(float(f.width))
    expected = [1.0, 0.8, 0.6, 0.2, 0.2] if steps == 40 else [1.0, 0.6, 0.88, 0.2, 0.2]
    assert seen == pytest.approx(expected, abs=1e-6)


def test_density_residual_adds_to_the_surface_opacity():
    """``residual=True``: the interval's thickness is the surface's plus the residual density at
    its midpoint times its length (a naive twin), starting near 0; its L1 term is in the prior."""
    plain, f = _field(res=24), _field(res=24, residual=True)
    f.load_state_dict({**plain.state_dict(), "residual_grid": f.residual_grid.detach().clone()})
    g = torch.Generator().manual_seed(6)
    edges = torch.sort(torch.rand(9, 12, generator=g) * 3.0, dim=-1).values
    o = torch.tensor([-1.5, 0.1, -0.2]).expand(9, 3)
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.05, 0.1]]) + 0.1 * torch.randn(9, 3, generator=g), dim=-1)
    pts_e = o[:, None] + d[:, None] * edges[..., None]
    mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    pts_m = o[:, None] + d[:, None] * mid[..., None]
    deltas = edges[:, 1:] - edges[:, :-1]
    # at the start the residual is invisible: < 1e-3 of a voxel's optical thickness per voxel
    start = f.interval_density(pts_m, pts_e, deltas) - plain.interval_density(pts_m, pts_e, deltas)
    voxel = 2.0 / 23
    start = start.detach()
    assert bool((start >= 0).all()) and float((start * voxel).max()) < 1e-3
    with torch.no_grad():
        f.residual_grid.copy_(torch.randn(f.residual_grid.shape, generator=g))
    tau = f.interval_density(pts_m, pts_e, deltas) * deltas
    raw = grid_read(f.residual_grid, pts_m.reshape(-1, 3)).view(9, 11)
    naive = (
        plain.interval_thickness(pts_e) + torch.nn.functional.softplus(raw) * 12.0 * deltas
    )  # per world unit: (res / 2) / box half extent
    torch.testing.assert_close(tau, naive, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(
        f.density(pts_m.reshape(-1, 3)),
        plain.density(pts_m.reshape(-1, 3)) + (torch.nn.functional.softplus(raw.reshape(-1)) * 12.0),
    )
    # the L1 term: a denser residual costs more; without a residual the prior is the eikonal term
    with torch.no_grad():  # the losses' values only
        low = float(f.prior_loss(0, None))
        f.residual_grid.add_(3.0)
        assert float(f.prior_loss(0, None)) > low
        eik, curv = eikonal_and_curvature(plain.distance_grid[0, 0])
        assert float(plain.prior_loss(0, None)) == pytest.approx(
            EIKONAL_WEIGHT * float(eik) + CURVATURE_WEIGHT * float(curv), rel=1e-6
        )
    assert any(p is f.residual_grid for grp in f.param_groups() if grp.name == "grid" for p in grp.params)


def _sphere_and_rod(res=48, residual=True):
    """An SDF field (``res^3``, residual grid ``res / 2``) holding a sphere of radius 0.4 and, in
    its residual, a rod along x at y = z = 0.7 (0.5 per voxel within 0.1 of its axis, x in
    [-0.5, 0.5]) that the distance does not show; elsewhere the residual's start (3e-4)."""
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    f = SDFGridField(
        aabb, width=0.5, res_density=res, res_color=res // 2, color_channels=4, hidden=8, residual=residual
    )
    r = grid_vertices(aabb, res).norm(dim=-1).view(res, res, res)
    f.set_distance((r - 0.4) * (res - 1) / 2.0)
    if residual:
        rr = res // 2
        p = grid_vertices(aabb, rr).view(rr, rr, rr, 3)
        rod = ((p[..., 1] - 0.7) ** 2 + (p[..., 2] - 0.7) ** 2).sqrt() < 0.1
        rod &= p[..., 0].abs() <= 0.5
        with torch.no_grad():
            f.residual_grid[0, 0][rod] = math.log(math.expm1(0.5))  # softplus: 0.5 per voxel
    return f.eval()


def test_mesh_density_is_the_union_of_the_surface_and_the_residual():
    """``mesh_density``: the larger of ``density`` and the residual scaled so that the level meets
    the zero level (a naive twin); ``density`` at level 0 or without a residual; the same solid
    where the residual is below the level; the rod, which ``density`` leaves out, above it."""
    f, plain = _sphere_and_rod(), _sphere_and_rod(residual=False)
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(4000, 3, generator=g) * 2 - 1
    pts[:50] = torch.tensor([0.0, 0.7, 0.7]) + 0.01 * torch.randn(50, 3, generator=g)  # on the rod
    level, z, per_world = RESIDUAL_MESH_LEVEL, f.zero_level_density(), float(f._per_world())
    with torch.no_grad():
        dens, res = f.density(pts), f._residual_density(normalize_to_box(pts, f.aabb))
        naive = torch.maximum(dens, res * z / (level * per_world))
        torch.testing.assert_close(f.mesh_density(pts, level), naive)
        torch.testing.assert_close(f.mesh_density(pts, 0.0), dens)
        torch.testing.assert_close(plain.mesh_density(pts, level), plain.density(pts))
        on_rod = f.mesh_density(pts[:50], level)
        assert float(on_rod.min()) > z > float(f.density(pts[:50]).max())  # only the union holds it
        # where the residual is below the level, what is solid (above the zero level) is not changed
        quiet = res < level * per_world
        assert int(quiet.sum()) > 3000 and int((dens[quiet] > z).sum()) > 100
        union = f.mesh_density(pts[quiet], level)
        assert bool((union >= dens[quiet]).all()) and bool(((union > z) == (dens[quiet] > z)).all())


def test_marching_cubes_of_the_sdf_takes_in_the_residuals_rod():
    """``eval mesh --method mc`` of an SDF field: the rod held by the residual alone is in the mesh
    at the default ``--residual-level`` and not at 0; the sphere is the same in both."""
    from types import SimpleNamespace

    from eval.mesh import run_mesh
    from eval.mesh_options import MeshOptions

    f = _sphere_and_rod()
    run = SimpleNamespace(model=SimpleNamespace(fine=f, aabb=f.aabb, occupancy=None))
    opts = dict(method="mc", res=64, colors=False, progress=False, faces=0)
    with_rod = run_mesh(run, MeshOptions(**opts))
    without = run_mesh(run, MeshOptions(**opts, residual_level=0.0))
    for m in (with_rod, without):
        on_sphere = m.vertices[np.linalg.norm(m.vertices, axis=1) < 0.6]
        assert abs(float(np.linalg.norm(on_sphere, axis=1).mean()) - 0.4) < 0.02
    rod = with_rod.vertices[_off_rod_axis(with_rod.vertices) < 0.3]
    assert len(rod) > 50 and rod[:, 0].min() < -0.4 and rod[:, 0].max() > 0.4  # the whole rod
    assert float(_off_rod_axis(rod).max()) < 0.2  # a tube about its axis, not a blob
    assert not (_off_rod_axis(without.vertices) < 0.3).any()


def _off_rod_axis(v: np.ndarray) -> np.ndarray:
    """Distance (n,) of points ``v (n, 3)`` from the axis of :func:`_sphere_and_rod`'s rod."""
    return np.hypot(v[:, 1] - 0.7, v[:, 2] - 0.7)


def test_state_dict_carries_the_width():
    f = _field(width=0.3)
    f.width.fill_(0.25)
    g = _field(width=1.0)
    g.load_state_dict(f.state_dict())
    assert float(g.width) == 0.25


# ----------------------------------------------------------------------------- the visual hull


def _ring_cameras(n=24, dist=4.0):
    """Cameras on a tilted ring looking at the origin (OpenGL axes)."""
    a = 2 * math.pi * np.arange(n) / n
    eyes = dist * np.stack([np.cos(a), np.sin(a), 0.6 * np.sin(3 * a)], axis=-1)
    return _look_at(eyes)


def _look_at(eyes: np.ndarray) -> torch.Tensor:
    """OpenGL camera-to-world (n, 4, 4) float32 at ``eyes (n, 3)`` looking at the origin, z up."""
    return torch.from_numpy(look_at_c2w(eyes)).float()


def _sphere_masks(c2w, radius, size=64, fov=0.7):
    """Binary masks of a sphere at the origin: a pixel is inside when its centre ray hits it."""
    f = 0.5 * size / math.tan(fov / 2)
    u, v = pixel_centres(size, size)
    masks = []
    for m in c2w:
        o, d = camera_rays(m[None], f, f, size / 2, size / 2, u, v)
        d = d / d.norm(dim=-1, keepdim=True)
        closest = torch.linalg.cross(o, d).norm(dim=-1)
        masks.append((closest < radius).float().view(size, size))
    K = torch.tensor([[f, f, size / 2, size / 2]]).expand(len(c2w), 4)
    return torch.stack(masks), K


def test_visual_hull_of_a_sphere_contains_it_tightly():
    c2w = _ring_cameras()
    radius, res = 0.6, 48
    alpha, K = _sphere_masks(c2w, radius)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    sdf = visual_hull_sdf(c2w, K, alpha, aabb, res)
    assert sdf.shape == (res, res, res)
    xyz = grid_vertices(aabb, res)
    r = xyz.norm(dim=-1).view(res, res, res)
    voxel = 2.0 / (res - 1)
    inside = sdf < 0
    # every vertex of the sphere (one pixel's margin) is in the hull, nothing far outside it is
    pixel = 4.0 * math.tan(0.35) * 2 / 64
    assert bool(inside[r < radius - pixel].all())
    assert not bool(inside[r > radius + 0.35].any())  # the hull of a ring of views bulges a little
    # distances in voxels, zero half-way between inside and outside vertices: unit gradient
    assert float(sdf[inside].max()) == pytest.approx(-0.5) and float(sdf[~inside].min()) == pytest.approx(0.5)
    # the deepest vertex: as far from the outside as the sphere (less a pixel) allows
    assert -(radius + 0.35) / voxel <= float(sdf.min()) <= -(radius - pixel) / voxel + 1.5  # no vertex at the centre


def test_visual_hull_of_an_off_centre_box_is_not_mirrored():
    """Masks of an off-centre box from rays through the pixel centres (``nerf.render.rays``): the hull
    holds the box (less a pixel) and none of its mirror images through the origin or the axes
    (a flipped v, swapped u / v or a mirrored camera would put it there)."""
    from nerf.render.rays import ray_aabb

    c2w = _ring_cameras(n=32)
    size, fov = 64, 0.7
    f = 0.5 * size / math.tan(fov / 2)
    box = torch.tensor([[0.15, -0.5, 0.1], [0.55, -0.1, 0.3]])
    u, v = pixel_centres(size, size)
    masks = []
    for m in c2w:
        o, d = camera_rays(m[None], f, f, size / 2, size / 2, u, v)
        _, _, hit = ray_aabb(o, d, box, 0.0, 100.0)
        masks.append(hit.float().view(size, size))
    K = torch.tensor([[f, f, size / 2, size / 2]]).expand(len(c2w), 4)
    pixel = 5.0 * math.tan(fov / 2) * 2 / size
    lin = torch.linspace(0.0, 1.0, 7)
    grid = torch.stack(torch.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3)
    inner = box[0] + pixel + grid * (box[1] - box[0] - 2 * pixel)
    inside = hull_inside(inner, c2w, K, torch.stack(masks))
    assert bool(inside.all())
    for mirror in ([-1, -1, -1], [-1, 1, 1], [1, -1, 1], [1, 1, -1]):
        assert not bool(hull_inside(inner * torch.tensor(mirror), c2w, K, torch.stack(masks)).any()), mirror


def test_unseen_points_are_outside_the_hull():
    c2w = _ring_cameras(n=4)
    alpha = torch.ones(4, 16, 16)  # every view is all object
    K = torch.tensor([[8.0, 8.0, 8.0, 8.0]]).expand(4, 4)
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 50.0]])  # the second projects outside every image
    assert hull_inside(pts, c2w, K, alpha).tolist() == [True, False]


def two_views_and_a_ghost(size: int = 64):
    """A sphere (radius 0.6) seen by camera A from +x and camera B from -y, both framing it, and a
    point in front of the sphere in A's view that lies beside B's frustum (a visual-hull ghost:
    every view that sees it sees the object behind it). Returns c2w, K, alpha, the ghost (1, 3)."""
    c2w = _look_at(np.array([[4.0, 0.0, 0.0], [0.0, -4.0, 0.0]]))
    alpha, K = _sphere_masks(c2w, 0.6, size=size)
    return c2w, K, alpha, torch.tensor([[2.2, 0.0, 0.0]])


def test_frames_object_reads_the_mask_border():
    a = torch.zeros(8, 8)
    a[2:6, 2:6] = 1.0
    assert frames_object(a)
    a[0, 3] = 0.5  # at most 0.5: the silhouette does not reach the border
    assert frames_object(a)
    a[3, -1] = 0.6  # a silhouette that runs out of the image
    assert not frames_object(a)
    assert not frames_object(torch.ones(4, 4))  # no mask: every pixel object


def test_a_view_that_frames_the_object_rules_out_what_lies_beside_it():
    c2w, K, alpha, ghost = two_views_and_a_ghost()
    assert frames_object(alpha[0]) and frames_object(alpha[1])
    centre = torch.zeros(1, 3)
    assert hull_inside(torch.cat([centre, ghost]), c2w, K, alpha).tolist() == [True, False]
    # the ghost is in A's silhouette: seen only by A, as the mask rule alone would keep it
    assert hull_inside(ghost, c2w[:1], K[:1], alpha[:1]).tolist() == [True]
    # B's object runs out of its image: what B does not see may be object, the ghost stays
    cropped = alpha.clone()
    cropped[1, 20:40, -1] = 1.0
    assert not frames_object(cropped[1])
    assert hull_inside(torch.cat([centre, ghost]), c2w, K, cropped).tolist() == [True, True]


def test_grid_vertices_follow_the_fields_layout():
    aabb = torch.tensor([[-1.0, -2.0, 0.0], [1.0, 2.0, 3.0]])
    f = GridField(aabb, res_density=5, res_color=2, color_channels=2, hidden=4)
    with torch.no_grad():
        f.density_grid.copy_(torch.arange(125.0).view(1, 1, 5, 5, 5))
    xyz = grid_vertices(aabb, 5)
    raw = grid_read(f.density_grid, (xyz - aabb.mean(0)) / (0.5 * (aabb[1] - aabb[0])))
    torch.testing.assert_close(raw.squeeze(-1), torch.arange(125.0))


def test_mesh_inside_of_a_closed_sphere_is_the_analytic_ball():
    """Off-centre box and a sphere beside the origin: every grid vertex clear of the surface (by
    more than the icosphere's chord error) is inside exactly when it is nearer the centre than
    the radius."""
    import trimesh

    centre, radius, res = torch.tensor([0.2, -0.3, 0.5]), 0.6, 24
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    mesh.apply_translation(centre.numpy())
    aabb = torch.tensor([[-1.0, -1.5, 0.0], [1.0, 1.0, 1.5]])
    inside = mesh_inside(mesh.vertices, mesh.faces, aabb, res)
    rc = (grid_vertices(aabb, res) - centre).norm(dim=-1).view(res, res, res)
    clear = (rc - radius).abs() > 0.02
    assert inside.shape == (res, res, res) and inside.dtype == torch.bool
    assert torch.equal(inside[clear], (rc < radius)[clear])
    assert int(clear.sum()) > 0.95 * res**3 and bool(inside.any())


def test_start_from_inside_puts_the_zero_level_on_the_mesh():
    """The distance started from a sphere's inside vertices is zero on the sphere to half a voxel
    (the vertex sets' staircase) and about one voxel per voxel across it; a set without a boundary is a
    ValueError naming what it came from."""
    import trimesh

    f, radius = _field(res=40), 0.55
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    said = f.start_from_inside(mesh_inside(mesh.vertices, mesh.faces, f.aabb, 40), "ball.ply")
    assert "ball.ply" in said
    voxel = float(f.aabb[1, 0] - f.aabb[0, 0]) / 39
    dirs = torch.nn.functional.normalize(torch.randn(64, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    on = f.sdf(dirs * radius).detach()
    assert float(on.abs().max()) < 0.75  # voxels
    deeper = f.sdf(dirs * (radius - 4 * voxel)).detach()
    torch.testing.assert_close(on - deeper, torch.full_like(on, 4.0), atol=1.0, rtol=0)  # the staircase at each end
    for empty in (torch.zeros(40, 40, 40, dtype=torch.bool), torch.ones(40, 40, 40, dtype=torch.bool)):
        with pytest.raises(ValueError, match="far.ply"):
            f.start_from_inside(empty, "far.ply")


# ------------------------------------------------------------------------------ in the renderer


def _sphere_model(radius: float, width: float):
    """A model whose fine field is the distance to a sphere at the origin and whose coarse field
    (the proposal) is a density ball one voxel larger; no occupancy grid."""
    return sdf_sphere_model(radius, width, lambda rc: torch.where(rc < radius + VOXEL, 5.0, -10.0), occupancy=False)


@pytest.mark.parametrize("width", [0.1, 0.3])
def test_frontal_depth_and_silhouette_agree_on_the_sphere(width):
    """Rays down -z at lateral offsets rho: the median depth is the sphere's (z-depth
    3 - sqrt(R^2 - rho^2)) and the opacity crosses 0.5 at rho = R, both to a fraction of a voxel."""
    from _render_reference import render_rays

    radius = 0.55
    model, voxel, cfg = _sphere_model(radius, width)
    rho = torch.cat([torch.linspace(0.0, 0.8 * radius, 9), radius + voxel * torch.linspace(-1.0, 1.0, 21)])
    origins = torch.stack([rho, torch.zeros_like(rho), torch.full_like(rho, 3.0)], -1)
    dirs = torch.tensor([0.0, 0.0, -1.0]).expand_as(origins)
    with torch.no_grad():
        out = render_rays(model, origins, dirs, cfg.render, background=torch.ones(3))
    frontal = slice(0, 9)
    truth = 3.0 - torch.sqrt(radius**2 - rho[frontal] ** 2)
    err = (out["depth_median"][frontal] - truth).abs().max() / voxel
    assert float(err) < 0.1
    assert bool(torch.isfinite(out["depth"]).all()) and bool(torch.isfinite(out["rgb"]).all())
    op = out["opacity"][9:]
    crossing = rho[9:][int((op < 0.5).nonzero()[0])]  # the first offset whose opacity falls below 0.5
    assert abs(float(crossing) - radius) / voxel <= 0.1 + 1e-6
