"""The occupancy grid: cell lookup against a naive twin, updates, and space carving."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nerf.fields.occupancy import OccupancyGrid

AABB = torch.tensor([[-1.0, -2.0, -0.5], [1.0, 2.0, 0.5]])


def test_occupied_matches_naive_lookup():
    g = OccupancyGrid(AABB, resolution=8)
    gen = torch.Generator().manual_seed(0)
    g.binary.copy_(torch.rand(8, 8, 8, generator=gen) > 0.5)
    pts = torch.rand(2000, 3, generator=gen) * 3.0 - 1.5  # some outside the box
    got = g.occupied(pts)
    lo, hi = AABB[0].numpy(), AABB[1].numpy()
    b = g.binary.numpy()
    for p, o in zip(pts.numpy(), got.numpy()):
        inside = bool(np.all(p >= lo) and np.all(p <= hi))
        if not inside:
            assert not o
            continue
        idx = np.minimum(((p - lo) / (hi - lo) * 8).astype(int), 7)
        assert o == b[idx[0], idx[1], idx[2]]


def test_update_marks_dense_cells_and_forgets_with_decay():
    g = OccupancyGrid(AABB, resolution=16, threshold=0.01, decay=0.5)
    ball = lambda x: torch.where(x.norm(dim=-1) < 0.4, 50.0, 0.0)  # noqa: E731
    g.update(ball, generator=torch.Generator().manual_seed(0))
    centres = g.cell_centres().reshape(-1, 3)
    inside = centres.norm(dim=-1) < 0.3
    # a cell whose jittered point fell in the ball, grown by one cell: its centre lies within
    # 0.4 + 1.5 cell diagonals of the ball's centre, nothing beyond
    far = centres.norm(dim=-1) > 0.4 + 1.5 * float(g.cell_size.norm())
    occ = g.binary.reshape(-1)
    assert occ[inside].all() and not occ[far].any()
    ring = (centres.norm(dim=-1) > 0.42) & (centres.norm(dim=-1) < 0.48)  # outside the ball
    assert ring.any() and occ[ring].all()
    # the ball disappears: cells keep decay * old for one update, then fall below the threshold
    for _ in range(12):
        g.update(lambda x: torch.where(x.norm(dim=-1) < 0.4, 1e-6, 0.0), generator=torch.Generator().manual_seed(1))
    assert float(g.density.max()) < 50.0 * 0.5**11


def test_update_never_switches_everything_off():
    g = OccupancyGrid(AABB, resolution=8)
    g.update(lambda x: torch.zeros(x.shape[0]))
    assert g.binary.all()  # an all-zero field keeps the previous (all occupied) grid
    g.update(lambda x: torch.full((x.shape[0],), 1e-6))  # tiny but uniform: threshold = mean
    assert g.binary.any()


def _camera_ring(n=12, dist=4.0, size=48, f=60.0):
    c2w = []
    for i in range(n):
        az = 2 * math.pi * i / n
        el = 0.4 * math.sin(3 * az)
        eye = dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        fwd = -eye / np.linalg.norm(eye)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -fwd, eye
        c2w.append(m)
    c2w = torch.tensor(np.stack(c2w), dtype=torch.float32)
    K = torch.tensor([[f, f, size / 2, size / 2]] * n)
    return c2w, K, size


def _sphere_alpha(c2w, K, size, radius):
    from nerf.render.rays import camera_rays, pixel_centres

    u, v = pixel_centres(size, size)
    alphas = []
    for i in range(c2w.shape[0]):
        o, d = camera_rays(c2w[i][None], *K[i].tolist(), u, v)
        # ray-sphere discriminant: hit where the closest approach is within the radius
        t = -(o * d).sum(-1) / (d * d).sum(-1)
        closest = (o + t[:, None] * d).norm(dim=-1)
        alphas.append((closest < radius).float().view(size, size))
    return torch.stack(alphas)


def test_carving_keeps_every_cell_of_the_object_and_removes_empty_space():
    c2w, K, size = _camera_ring()
    radius = 0.7
    alpha = _sphere_alpha(c2w, K, size, radius)
    g = OccupancyGrid(torch.tensor([[-1.5] * 3, [1.5] * 3]), resolution=32)
    kept = g.carve(c2w, K, alpha, near=2.5)
    centres = g.cell_centres().reshape(-1, 3)
    hull = g.hull.reshape(-1)
    half_diag = float(g.cell_size.norm()) / 2
    touching = centres.norm(dim=-1) < radius + half_diag  # cells that can hold surface
    assert hull[touching].all(), "a cell that holds surface was carved"
    assert not g.binary.reshape(-1)[~hull].any()
    assert kept < 0.4
    assert hull[centres.norm(dim=-1) > 1.4].float().mean() < 0.1
    # update() never brings back a carved cell
    g.update(lambda x: torch.full((x.shape[0],), 100.0))
    assert not g.binary.reshape(-1)[~hull].any()


def test_a_view_that_frames_the_object_carves_what_lies_beside_it():
    """The visual-hull ghost of ``two_views_and_a_ghost`` (in front of the sphere in A's view,
    beside B's frustum) is carved when B frames the object, and kept when B's object runs out of
    its image; the sphere's cells are kept either way."""
    from test_nerf_sdf import two_views_and_a_ghost

    c2w, K, alpha, ghost = two_views_and_a_ghost()
    cropped = alpha.clone()
    cropped[1, 20:40, -1] = 1.0
    for masks, ghost_kept in ((alpha, False), (cropped, True)):
        g = OccupancyGrid(torch.tensor([[-2.5] * 3, [2.5] * 3]), resolution=20)
        g.carve(c2w, K, masks, near=2.5)
        centres = g.cell_centres().reshape(-1, 3)
        hull = g.hull.reshape(-1)
        assert bool(hull[centres.norm(dim=-1) < 0.6 + float(g.cell_size.norm()) / 2].all())
        cell = int(((centres - ghost).norm(dim=-1)).argmin())
        assert bool(hull[cell]) == ghost_kept


def test_carving_with_opaque_views_carves_nothing():
    c2w, K, size = _camera_ring(n=4)
    g = OccupancyGrid(torch.tensor([[-1.5] * 3, [1.5] * 3]), resolution=16)
    assert g.carve(c2w, K, torch.ones(4, size, size), near=2.5) == pytest.approx(1.0)


@pytest.mark.parametrize("res_density,res_cells", [(13, 5), (16, 8), (9, 9), (7, 12)])
def test_grid_cell_max_density_is_the_exact_bound(res_density, res_cells):
    """The per-cell bound of a grid field against its naive twin: the max over the grid vertices
    whose intervals touch the cell; it is never exceeded by the density at points in the cell."""
    from nerf.fields import GridField

    f = GridField(AABB, res_density=res_density)
    gen = torch.Generator().manual_seed(res_density)
    with torch.no_grad():
        f.density_grid.copy_(torch.randn(f.density_grid.shape, generator=gen) * 3)
    bound = f.cell_max_density(res_cells)
    assert bound.shape == (res_cells,) * 3
    lo, hi = AABB[0], AABB[1]
    r = res_density
    vert_u = torch.arange(r, dtype=torch.float64) / (r - 1)  # vertex positions in [0, 1]
    raw = f.density_grid[0, 0].detach().permute(2, 1, 0).double()  # [ix, iy, iz]
    scale = (r / 2.0) / float((0.5 * (hi - lo)).amax())
    for ix in range(res_cells):
        for iy in range(res_cells):
            for iz in range(res_cells):
                sel = []
                for j in (ix, iy, iz):
                    a, b = j / res_cells, (j + 1) / res_cells
                    # vertex i's interval [u_{i-1}, u_{i+1}] overlaps the cell's open interval
                    left = torch.cat([vert_u[:1], vert_u[:-1]])
                    right = torch.cat([vert_u[1:], vert_u[-1:]])
                    sel.append(((left < b - 1e-12) & (right > a + 1e-12)).nonzero().squeeze(-1))
                naive = raw[sel[0]][:, sel[1]][:, :, sel[2]].max()
                want = torch.nn.functional.softplus(naive) * scale
                assert float(bound[ix, iy, iz]) == pytest.approx(float(want), rel=1e-5)
                u = (torch.rand(500, 3, generator=gen) + torch.tensor([ix, iy, iz])) / res_cells
                pts = lo + u * (hi - lo)
                assert float(f.density(pts).detach().max()) <= float(bound[ix, iy, iz]) * (1 + 1e-5)


def test_update_from_max_never_drops_a_cell_that_holds_density():
    from nerf.fields import GridField

    f = GridField(AABB, res_density=32)
    with torch.no_grad():
        f.density_grid.fill_(-30.0)  # empty
        f.density_grid[0, 0, 10:12, 20:22, 5:7] = 8.0  # one dense voxel
    g = OccupancyGrid(AABB, resolution=16, threshold=0.01)
    g.update_from_max(f.cell_max_density(16))
    # every point where the field is dense enough lies in an occupied cell
    gen = torch.Generator().manual_seed(0)
    pts = AABB[0] + torch.rand(200_000, 3, generator=gen) * (AABB[1] - AABB[0])
    dense = f.density(pts) * float(g.cell_size.amax()) > 0.01
    assert dense.sum() > 10
    assert bool(g.occupied(pts[dense]).all())
    assert g.occupied_fraction() < 0.05
