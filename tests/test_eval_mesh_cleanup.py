"""Cleaning and colouring extracted meshes (floaters, vertex colours seen from outside) and the
coloured mesh files other tools read back: eval.mesh_cleanup, nerfkit.mesh.export_mesh."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _eval_fields import AABB, CENTRE, R, SphereField, sphere_mesh

from eval.marching_cubes import extract_mesh
from eval.mesh_cleanup import clean_mesh, color_vertices
from nerfkit.errors import UserError
from nerfkit.mesh import export_mesh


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
    m, f = sphere_mesh(res=40, width=0.05)  # smooth enough for accurate normals
    color_vertices(m, f, eps=0.03)
    c = m.visual.vertex_colors[:, :3].astype(np.float64) / 255
    n_true = (m.vertices - np.array(CENTRE)) / R
    # the field shows (1 - dir) / 2 and the query dir is -n: colors encode the outward normal
    assert np.abs(c - (1 + n_true) / 2).max() < 0.06


@pytest.fixture(scope="module")
def colored_ply(tmp_path_factory):
    m, f = sphere_mesh(res=32)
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

    m, _ = sphere_mesh(res=24)
    p = export_mesh(m, tmp_path / f"s{ext}")
    back = trimesh.load(p, force="mesh", process=False)
    assert len(back.faces) == len(m.faces)
    assert abs(back.area - m.area) < 1e-4 * m.area
    with pytest.raises(UserError, match="unsupported mesh extension"):
        export_mesh(m, tmp_path / "s.stl")
