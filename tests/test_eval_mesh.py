"""Mesh extraction on analytic density fields (spheres with known area, normals, colors)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from eval.marching_cubes import default_level, density_grid, extract_mesh, marching_cubes_grid
from eval.mesh_cleanup import clean_mesh, color_vertices
from nerfkit.errors import UserError
from nerfkit.mesh import export_mesh

AABB = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
CENTRE = (0.2, -0.1, 0.15)
R = 0.5


class SphereField(nn.Module):
    """Field protocol: a smooth-step ball; rgb = (1 - dir) / 2, so looking along -n shows (1+n)/2."""

    def __init__(self, centre=CENTRE, radius=R, peak=1e3, width=0.01, profile="sigmoid"):
        super().__init__()
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32))
        self.radius, self.peak, self.width, self.profile = radius, peak, width, profile
        self.calls = 0

    def density(self, xyz: torch.Tensor) -> torch.Tensor:
        self.calls += len(xyz)
        d = (xyz - self.centre).norm(dim=-1)
        if self.profile == "exp":  # equals `peak` exactly at d == radius
            return self.peak * torch.exp(((self.radius - d) / self.width).clamp(max=30))
        return self.peak * torch.sigmoid((self.radius - d) / self.width)

    def forward(self, xyz, dirs):
        return self.density(xyz), (1.0 - dirs) / 2.0


def _sphere_mesh(res=64, **kw):
    f = SphereField(**kw)
    return extract_mesh(f.density, AABB, res=res, level=500.0, progress=False), f


def test_sphere_area_watertight_outward_world():
    m, _ = _sphere_mesh()
    assert abs(m.area - 4 * math.pi * R**2) / (4 * math.pi * R**2) < 0.02
    assert m.is_watertight
    assert m.volume > 0
    assert abs(m.volume - 4 / 3 * math.pi * R**3) / (4 / 3 * math.pi * R**3) < 0.03
    rel = m.vertices - np.array(CENTRE)
    assert np.mean(np.sum(m.face_normals * (m.triangles_center - CENTRE), 1)) > 0
    assert np.mean(np.sum(m.vertex_normals * rel, 1)) > 0
    # world coordinates: vertices lie on the off-origin sphere (voxel = 2/63)
    assert np.abs(np.linalg.norm(rel, axis=1) - R).max() < 0.5 * 2 / 63
    assert np.allclose(m.vertices.mean(0), CENTRE, atol=0.01)


def test_default_level_is_ln2_over_voxel():
    res = 48
    voxel = 2.0 / (res - 1)
    assert default_level(AABB, res) == pytest.approx(math.log(2) / voxel)
    lvl = default_level(AABB, res)
    f = SphereField(peak=lvl, width=0.05, profile="exp")  # crosses lvl exactly at d == R
    m = extract_mesh(f.density, AABB, res=res, progress=False)
    d = np.linalg.norm(m.vertices - np.array(CENTRE), axis=1)
    assert abs(d.mean() - R) < 0.01
    # a different level moves the surface: at peak*e the crossing is at R - width
    m2 = extract_mesh(f.density, AABB, res=res, level=lvl * math.e, progress=False)
    d2 = np.linalg.norm(m2.vertices - np.array(CENTRE), axis=1)
    assert abs(d2.mean() - (R - 0.05)) < 0.01


def test_pad_closes_surface_at_box():
    box = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 0.3]])  # cuts the ball at z = 0.3
    f = SphereField()
    closed = extract_mesh(f.density, box, res=48, level=500.0, progress=False)
    assert closed.is_watertight and closed.volume > 0
    assert closed.vertices[:, 2].max() <= 0.3 + 2 * 1.3 / 47
    opened = extract_mesh(f.density, box, res=48, level=500.0, pad=False, progress=False)
    assert not opened.is_watertight


def test_nan_density_is_zero_with_warning():
    f = SphereField()

    def dens(x):
        s = f.density(x)
        s[x[:, 0] < -0.8] = float("nan")  # outside the ball: the surface is unaffected
        return s

    with pytest.warns(RuntimeWarning, match="NaN"):
        m = extract_mesh(dens, AABB, res=40, level=500.0, progress=False)
    assert m.is_watertight
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        extract_mesh(f.density, AABB, res=24, level=500.0, progress=False)  # no warning


@pytest.mark.parametrize(
    "fn, level",
    [
        (lambda x: torch.zeros(len(x)), None),  # empty
        (lambda x: torch.full((len(x),), 7.0), None),  # constant
        (lambda x: torch.full((len(x),), 7.0), 3.0),  # constant above level (pad gives 0..7)
        (SphereField().density, 2e3),  # level above max
    ],
)
def test_no_surface_is_user_error(fn, level):
    with pytest.raises(ValueError, match=r"no surface at level .*density range \["):
        extract_mesh(fn, AABB, res=16, level=level, pad=False, progress=False)


def test_level_at_max_is_user_error():
    grid = np.zeros((8, 8, 8), np.float32)
    grid[3:5, 3:5, 3:5] = 10.0
    axes = [np.linspace(0, 1, 8)] * 3
    with pytest.raises(ValueError, match=r"density range \[0, 10\]"):
        marching_cubes_grid(grid, axes, level=10.0)
    assert len(marching_cubes_grid(grid, axes, level=5.0).faces) > 0


def test_bad_density_shape_and_aabb():
    with pytest.raises(ValueError, match=r"shape \(\d+, 3\)"):
        extract_mesh(lambda x: x, AABB, res=8, progress=False)
    with pytest.raises(ValueError, match="aabb"):
        extract_mesh(SphereField().density, [[0, 0, 0], [0, 1, 1]], res=8, progress=False)


class FakeOccupancy:
    """Occupancy grid protocol: cells within the ball's shell are occupied."""

    def __init__(self, aabb, r=16, centre=CENTRE, radius=R):
        self.aabb = torch.tensor(aabb, dtype=torch.float32)
        self.resolution = r
        c = (np.arange(r) + 0.5) / r * 2 - 1
        X, Y, Z = np.meshgrid(c, c, c, indexing="ij")
        d = np.sqrt((X - centre[0]) ** 2 + (Y - centre[1]) ** 2 + (Z - centre[2]) ** 2)
        self.binary = torch.from_numpy(d < radius)


def test_occupancy_skips_empty_cells_same_surface():
    f_full, f_occ = SphereField(), SphereField()
    full = extract_mesh(f_full.density, AABB, res=48, level=500.0, progress=False)
    occ = extract_mesh(f_occ.density, AABB, res=48, level=500.0, occupancy=FakeOccupancy(AABB), progress=False)
    assert f_full.calls == 48**3
    assert f_occ.calls < 0.5 * 48**3
    assert len(occ.faces) == len(full.faces)
    assert np.allclose(np.sort(occ.vertices, 0), np.sort(full.vertices, 0), atol=1e-6)
    # an occupancy grid that misses the ball (no dilation would reach it) gives no surface
    empty = FakeOccupancy(AABB)
    empty.binary = torch.zeros_like(empty.binary)
    with pytest.raises(ValueError, match="no surface"):
        extract_mesh(SphereField().density, AABB, res=24, level=500.0, occupancy=empty, progress=False)


def test_density_grid_chunks_agree():
    f = SphereField()
    g1, _ = density_grid(f.density, AABB, res=20, chunk=1000, progress=False)
    g2, axes = density_grid(f.density, AABB, res=20, chunk=10**6, progress=False)
    assert np.allclose(g1, g2, rtol=1e-5, atol=1e-3)  # batch size may change float rounding
    i, j, k = 3, 11, 17
    p = torch.tensor([[axes[0][i], axes[1][j], axes[2][k]]], dtype=torch.float32)
    assert g1[i, j, k] == pytest.approx(float(f.density(p)[0]), rel=1e-6)


def _two_balls():
    big = SphereField(centre=(-0.3, 0.0, 0.0), radius=0.5)
    small = SphereField(centre=(0.7, 0.0, 0.0), radius=0.15)
    return lambda x: torch.maximum(big.density(x), small.density(x))


def test_clean_mesh_drops_floaters():
    m = extract_mesh(_two_balls(), AABB, res=48, level=500.0, progress=False)
    assert m.body_count == 2
    largest = clean_mesh(m, keep_largest=True)
    assert largest.body_count == 1 and largest.vertices[:, 0].max() < 0.3
    frac = clean_mesh(m, min_component_fraction=0.2)
    assert len(frac.faces) == len(largest.faces)
    assert clean_mesh(m, min_component_faces=1) is m
    assert clean_mesh(m) is m


def test_vertex_colors_see_outside_along_minus_normal():
    m, f = _sphere_mesh(res=40, width=0.05)  # smooth enough for accurate normals
    color_vertices(m, f, eps=0.03)
    c = m.visual.vertex_colors[:, :3].astype(np.float64) / 255
    n_true = (m.vertices - np.array(CENTRE)) / R
    # the field shows (1 - dir) / 2 and the query dir is -n: colors encode the outward normal
    assert np.abs(c - (1 + n_true) / 2).max() < 0.06


@pytest.fixture(scope="module")
def colored_ply(tmp_path_factory):
    m, f = _sphere_mesh(res=32)
    color_vertices(m, f, eps=0.03)
    path = export_mesh(m, tmp_path_factory.mktemp("mesh") / "sphere.ply")
    return path, m


def test_ply_reads_back_trimesh(colored_ply):
    import trimesh

    path, m = colored_ply
    back = trimesh.load(path, process=False)
    assert back.vertices.shape == m.vertices.shape and np.array_equal(back.faces, m.faces)
    assert np.array_equal(back.visual.vertex_colors, m.visual.vertex_colors)
    header = path.read_bytes()[:400].decode("ascii", "replace")
    assert "property float nx" in header and "property uchar red" in header
    assert np.allclose(back.vertex_normals, m.vertex_normals, atol=1e-4)


def test_ply_reads_back_open3d(colored_ply):
    import open3d as o3d

    path, m = colored_ply
    o = o3d.io.read_triangle_mesh(str(path))
    assert o.has_vertex_colors() and o.has_vertex_normals()
    assert np.asarray(o.vertices).shape == m.vertices.shape
    assert np.allclose(np.asarray(o.vertex_colors), m.visual.vertex_colors[:, :3] / 255, atol=1e-6)
    assert np.allclose(np.asarray(o.vertex_normals), m.vertex_normals, atol=1e-4)


def test_ply_reads_back_pymeshlab(colored_ply):
    pymeshlab = pytest.importorskip("pymeshlab")
    path, m = colored_ply
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    mm = ms.current_mesh()
    assert mm.vertex_number() == len(m.vertices) and mm.face_number() == len(m.faces)
    assert mm.has_vertex_color()
    col = mm.vertex_color_matrix()
    assert np.allclose(col[:, :3], m.visual.vertex_colors[:, :3] / 255, atol=1e-6)
    assert np.allclose(mm.vertex_normal_matrix(), m.vertex_normals, atol=1e-4)


@pytest.mark.parametrize("ext", [".obj", ".glb"])
def test_obj_glb_export(tmp_path, ext):
    import trimesh

    m, _ = _sphere_mesh(res=24)
    p = export_mesh(m, tmp_path / f"s{ext}")
    back = trimesh.load(p, force="mesh", process=False)
    assert len(back.faces) == len(m.faces)
    assert abs(back.area - m.area) < 1e-4 * m.area
    with pytest.raises(UserError, match="unsupported mesh extension"):
        export_mesh(m, tmp_path / "s.stl")


def _one_camera_frames(size=16, dist=4.0):
    from datagen.dataset import Frames

    c2w = np.eye(4, dtype=np.float32)
    c2w[2, 3] = dist  # at +z looking down -z at the origin (OpenGL)
    f = size * 2.0
    images = np.ones((1, size, size, 4), np.float32)  # every pixel of the centre crop hits
    return Frames(
        images=images,
        c2w=c2w[None],
        fx=np.array([f], np.float32),
        fy=np.array([f], np.float32),
        cx=np.array([size / 2], np.float32),
        cy=np.array([size / 2], np.float32),
        depth=None,
        names=["r_0"],
        json_path=None,
    )


class _Box(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("aabb", torch.tensor([[-1.5] * 3, [1.5] * 3]))
        self.register_buffer("near", torch.tensor(0.5))
        self.register_buffer("far", torch.tensor(8.0))


@pytest.mark.parametrize("value", [3.0, 50.0, 2000.0])
def test_calibrated_level_is_the_density_where_rays_turn_opaque(value):
    from eval.mesh import calibrated_level

    # a ball of constant density `value`: every ray that enters becomes opaque inside it, and the
    # density at the transmittance-0.5 crossing is `value` itself
    def density(x):
        return torch.where(x.norm(dim=-1) < 1.0, torch.full_like(x[:, 0], value), torch.zeros_like(x[:, 0]))

    class F(nn.Module):
        def density(self, x):
            return density(x)

    lvl = calibrated_level(_Box(), F(), _one_camera_frames(), n_rays=64, n_samples=512)
    assert lvl == pytest.approx(value, rel=1e-6)


def test_calibrated_level_none_without_opaque_rays():
    from eval.mesh import calibrated_level

    class F(nn.Module):
        def density(self, x):
            return torch.zeros_like(x[:, 0])

    assert calibrated_level(_Box(), F(), _one_camera_frames(), n_rays=16) is None
