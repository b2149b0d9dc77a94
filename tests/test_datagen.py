"""datagen make-scene: analytic renders, convention round trip, real meshes, determinism."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _datagen_util import MESH_DIR, project, rasterise_silhouette, small_scene

from datagen import scene
from datagen.dataset import load_dataset
from datagen.make_scene import MakeSceneConfig, make_scene
from datagen.presets import build_preset
from datagen.render import Intrinsics, MeshRenderer
from nerfkit.cameras import focal_from_fov, look_at_c2w

TEXTURED = ["spot/spot.obj", "bob/bob_tri.obj", "fuze.ply"]
PLAIN = ["bunny.ply", "fandisk.obj", "teapot.stl"]


# ----------------------------------------------------------------------------- analytic sphere


@pytest.mark.parametrize("direction", [(0.0, 0.0, 1.0), (0.3, -0.8, 0.5)])
def test_sphere_silhouette_area_and_centre_depth(direction):
    meshes = build_preset("sphere")
    meshes = scene.transformed(meshes, scene.normalization(meshes))
    r = float(np.linalg.norm(meshes[0].vertices, axis=1).mean())
    size, fov, d = 64, 40.0, 3.0
    f = focal_from_fov(size, fov)
    k = Intrinsics(size, size, f, f, size / 2, size / 2)
    eye = d * np.asarray(direction) / np.linalg.norm(direction)
    c2w = look_at_c2w(eye[None])[0]
    with MeshRenderer(meshes, k, 0.5, 10.0, supersample=3, outputs=("rgb", "depth")) as rd:
        view = rd.render(c2w)
    alpha = view["rgba"][..., 3]
    disc_radius = f * r / math.sqrt(d**2 - r**2)
    expected_area = math.pi * disc_radius**2
    assert abs(alpha.sum() - expected_area) / expected_area < 0.02
    # the disc is centred on the principal point
    v, u = np.mgrid[0:size, 0:size] + 0.5
    centroid = np.array([(alpha * u).sum(), (alpha * v).sum()]) / alpha.sum()
    assert np.allclose(centroid, [k.cx, k.cy], atol=0.1)
    # centre depth: the 4 pixels around the principal point all see the sphere near d - r
    centre = view["depth"][size // 2 - 1 : size // 2 + 1, size // 2 - 1 : size // 2 + 1]
    assert np.all(np.abs(centre - (d - r)) / (d - r) < 0.01)
    assert np.all(view["depth"][alpha == 0] == 0)


def test_straight_alpha_edges_keep_object_colour(tmp_path):
    """Partly covered pixels keep the object's colour, not a mix with the background."""
    meshes = build_preset("sphere")
    size = 48
    f = focal_from_fov(size, 40.0)
    k = Intrinsics(size, size, f, f, size / 2, size / 2)
    c2w = look_at_c2w(np.array([[0.0, 0.0, 3.5]]))[0]
    views = {}
    for bg in ("white", "black"):
        with MeshRenderer(meshes, k, 0.5, 10.0, 3, ("rgb",), lights="flat", ambient=1.0, background=bg) as rd:
            views[bg] = rd.render(c2w)["rgba"]
    a = views["white"][..., 3]
    edge = (a > 0.1) & (a < 0.9)
    assert edge.sum() > 20
    assert np.allclose(views["white"][edge, :3], views["black"][edge, :3], atol=1e-6)
    assert np.allclose(views["white"][edge, :3], np.array([200, 120, 60]) / 255, atol=0.03)
    assert np.all(views["white"][a == 0, :3] == 1.0) and np.all(views["black"][a == 0, :3] == 0)


# ----------------------------------------------------------------------------- generated dataset


@pytest.fixture(scope="module")
def primitives_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("prim") / "scene"
    cfg = MakeSceneConfig(
        out=str(out),
        preset="primitives",
        views=5,
        val_views=2,
        test_views=2,
        size=64,
        supersample=2,
        outputs="rgb,depth,normal",
        path="orbit",
        path_views=3,
    )
    return make_scene(cfg, progress=False)


def test_layout_and_scene_json(primitives_dataset):
    root = primitives_dataset
    for split, n in (("train", 5), ("val", 2), ("test", 2), ("path", 3)):
        meta = json.loads((root / f"transforms_{split}.json").read_text())
        assert len(meta["frames"]) == n
        for fr in meta["frames"]:
            assert (root / f"{fr['file_path']}.png").is_file()
            assert np.load(root / fr["depth_path"]).dtype == np.float32
            assert (root / fr["normal_path"]).is_file()
    info = json.loads((root / "scene.json").read_text())
    s2w = np.array(info["normalization"]["source_to_world"])
    w2s = np.array(info["normalization"]["world_to_source"])
    assert np.allclose(s2w @ w2s, np.eye(4))
    import trimesh

    gt = trimesh.load(root / "mesh.ply", process=False)
    lo, hi = gt.bounds
    assert np.isclose(np.max(hi - lo), 2.0) and np.allclose((lo + hi) / 2, 0, atol=1e-9)
    aabb = np.array(info["aabb"])
    assert np.all(aabb[0] < lo) and np.all(aabb[1] > hi)
    assert len(np.unique(gt.visual.vertex_colors[:, :3], axis=0)) >= 4  # the 4 part colours
    # every surface point lies between near and far in every view
    ds = load_dataset(root)
    for fr in ds.splits.values():
        for c2w in fr.c2w:
            _, z = project(np.asarray(gt.vertices), c2w, 1, 1, 0, 0)
            assert ds.near < z.min() and z.max() < ds.far


def test_splits_disjoint_and_cameras_look_at_origin(primitives_dataset):
    ds = load_dataset(primitives_dataset)
    centres = np.concatenate([ds.splits[s].c2w[:, :3, 3] for s in ("train", "val", "test")])
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    assert np.all(dist[~np.eye(len(centres), dtype=bool)] > 1e-3)
    for fr in ds.splits.values():
        forward = -fr.c2w[:, :3, 2]
        to_origin = -fr.c2w[:, :3, 3] / np.linalg.norm(fr.c2w[:, :3, 3], axis=1, keepdims=True)
        assert np.allclose(forward, to_origin, atol=1e-5)


def test_mesh_projects_into_alpha_mask(primitives_dataset):
    import trimesh
    from scipy.ndimage import binary_dilation

    root = primitives_dataset
    gt = trimesh.load(root / "mesh.ply", process=False)
    ds = load_dataset(root)
    for split in ("train", "test"):
        fr = ds.splits[split]
        for i in range(fr.n):
            uv, _ = project(np.asarray(gt.vertices), fr.c2w[i], *fr.intrinsics(i))
            alpha = fr.images[i, ..., 3]
            mask = binary_dilation(alpha > 0, structure=np.ones((3, 3), bool))  # allow a pixel
            px = np.floor(uv).astype(int)
            inside = (px >= 0).all(1) & (px[:, 0] < fr.width) & (px[:, 1] < fr.height)
            assert inside.all(), "the object leaves the frame"
            assert mask[px[:, 1], px[:, 0]].all()
            # coverage IoU: robust to the 1/4-step alpha of 2x2 supersampling at the edges
            sil = rasterise_silhouette(uv, np.asarray(gt.faces), fr.width, fr.height, factor=8)
            iou = np.minimum(sil, alpha).sum() / np.maximum(sil, alpha).sum()
            assert iou >= 0.95, f"{split}[{i}]: IoU {iou:.3f}"
            binary = ((sil > 0.5) & (alpha > 0.5)).sum() / ((sil > 0.5) | (alpha > 0.5)).sum()
            assert binary >= 0.93, f"{split}[{i}]: binary IoU {binary:.3f}"


def test_depth_matches_ray_cast_mesh(primitives_dataset):
    """Depth equals the z-depth of mesh.ply hit by our own pinhole rays through pixel centres."""
    import open3d as o3d
    import trimesh

    gt = trimesh.load(primitives_dataset / "mesh.ply", process=False)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.asarray(gt.vertices, np.float32)),
        o3d.core.Tensor(np.asarray(gt.faces, np.uint32)),
    )
    fr = load_dataset(primitives_dataset).splits["train"]
    for i in range(fr.n):
        fx, fy, cx, cy = fr.intrinsics(i)
        v, u = np.mgrid[0 : fr.height, 0 : fr.width] + 0.5
        dirs_cam = np.stack([(u - cx) / fx, -(v - cy) / fy, -np.ones_like(u)], -1)  # z = -1
        c2w = fr.c2w[i].astype(np.float64)
        dirs = dirs_cam @ c2w[:3, :3].T
        rays = np.concatenate([np.broadcast_to(c2w[:3, 3], dirs.shape), dirs], -1)
        t = rc.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))["t_hit"]
        z = t.numpy().reshape(fr.height, fr.width)  # ray parameter = z-depth as dir has z = -1
        full = (fr.images[i, ..., 3] == 1.0) & np.isfinite(z)
        assert full.sum() > 200
        assert np.all(np.isinf(z[fr.images[i, ..., 3] == 0]))  # empty pixels: the ray misses
        err = np.abs(fr.depth[i][full] - z[full]) / z[full]
        assert np.median(err) < 1e-3, f"view {i}: median relative depth error {np.median(err):.4f}"
        assert np.mean(err < 0.01) > 0.95


def test_normals_face_camera_and_are_unit(primitives_dataset):
    from PIL import Image

    root = primitives_dataset
    meta = json.loads((root / "transforms_train.json").read_text())
    fr = meta["frames"][0]
    img = np.asarray(Image.open(root / fr["normal_path"]), np.float64) / 255.0
    c2w = np.array(fr["transform_matrix"])
    a = img[..., 3] == 1.0
    n = img[..., :3][a] * 2 - 1
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=0.03)
    assert np.all(n @ c2w[:3, 2] > -0.05)  # facing the camera (the camera's +z points back)


def test_loader_reads_generated_cameras(primitives_dataset):
    root = primitives_dataset
    ds = load_dataset(root)
    assert ds.kind == "nerfkit" and ds.mesh_path == root / "mesh.ply"
    for split in ("train", "val", "test"):
        meta = json.loads((root / f"transforms_{split}.json").read_text())
        fr = ds.splits[split]
        c2w = np.array([f["transform_matrix"] for f in meta["frames"]], np.float32)
        assert np.array_equal(fr.c2w, c2w)
        assert np.all(fr.fx == np.float32(meta["fl_x"])) and np.all(fr.cy == np.float32(meta["cy"]))
        assert fr.depth is not None and fr.depth.shape == (fr.n, 64, 64)
    info = json.loads((root / "scene.json").read_text())
    assert np.allclose(ds.world_to_source, info["normalization"]["world_to_source"])
    assert np.isclose(ds.near, info["near"]) and np.allclose(ds.aabb, info["aabb"])


# ----------------------------------------------------------------------------- determinism


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_identical_files_different_seed_different_cameras(tmp_path):
    a = make_scene(small_scene(tmp_path / "a", preset="textured", seed=3), progress=False)
    b = make_scene(small_scene(tmp_path / "b", preset="textured", seed=3), progress=False)
    c = make_scene(small_scene(tmp_path / "c", preset="textured", seed=4), progress=False)
    fa, fb, fc = _files(a), _files(b), _files(c)
    assert fa.keys() == fb.keys() and len(fa) > 10
    for name in fa:
        assert fa[name] == fb[name], name
    ca = load_dataset(a).splits["train"].c2w
    cc = load_dataset(c).splits["train"].c2w
    assert not np.allclose(ca, cc)
    assert fa["mesh.ply"] == fc["mesh.ply"]


# ----------------------------------------------------------------------------- real meshes


@pytest.mark.parametrize("name", TEXTURED + PLAIN)
def test_every_real_mesh_renders(tmp_path, name):
    """Unlit (flat, ambient 1) renders: textured meshes show their texture; plain ones one colour."""
    out = make_scene(
        small_scene(
            tmp_path / "s",
            mesh=str(MESH_DIR / name),
            views=2,
            val_views=1,
            test_views=1,
            lights="flat",
            ambient=1.0,
        ),
        progress=False,
    )
    ds = load_dataset(out)
    for fr in ds.splits.values():
        for img in fr.images:
            alpha = img[..., 3]
            assert (alpha > 0).sum() > 0.05 * alpha.size
            inner = img[alpha == 1.0, :3]
            spread = float(inner.std(axis=0).max())
            if name in TEXTURED:
                assert spread > 0.04, f"{name}: texture not visible (std {spread:.3f})"
                assert len(np.unique(np.round(inner * 255), axis=0)) > 20
            else:
                assert spread < 0.01, f"{name}: expected one flat colour (std {spread:.3f})"


def test_real_mesh_lit_render_is_shaded(tmp_path):
    out = make_scene(
        small_scene(tmp_path / "s", mesh=str(MESH_DIR / "teapot.stl"), views=1, val_views=0, test_views=0),
        progress=False,
    )
    img = load_dataset(out, splits=("train",)).splits["train"].images[0]
    inner = img[img[..., 3] == 1.0, :3]
    assert inner.std(axis=0).max() > 0.03


def test_glb_with_several_nodes_keeps_world_transforms(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(1, 1, 1))
    sc = trimesh.Scene()
    sc.add_geometry(box, node_name="left", transform=trimesh.transformations.translation_matrix((-3, 0, 0)))
    sc.add_geometry(
        box,
        node_name="right",
        geom_name="geometry_0",
        transform=trimesh.transformations.translation_matrix((3, 0, 0)),
    )
    path = tmp_path / "two.glb"
    sc.export(path)
    meshes = scene.load_parts(path)
    assert len(meshes) == 2
    lo, hi = scene.mesh_bounds(meshes)
    assert np.allclose(lo, (-3.5, -0.5, -0.5)) and np.allclose(hi, (3.5, 0.5, 0.5))
    s2w = scene.normalization(meshes)
    assert np.allclose(s2w[:3, :3], np.eye(3) * 2 / 7)


def test_vertex_colored_ply_shows_vertex_colors(tmp_path):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4)
    rgb = ((m.vertices + 1) / 2 * 255).astype(np.uint8)
    m.visual.vertex_colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
    m.export(tmp_path / "colored.ply")
    out = make_scene(
        small_scene(
            tmp_path / "s",
            mesh=str(tmp_path / "colored.ply"),
            views=3,
            val_views=0,
            test_views=0,
            lights="flat",
            ambient=1.0,
        ),
        progress=False,
    )
    gt = trimesh.load(out / "mesh.ply", process=False)
    fr = load_dataset(out, splits=("train",)).splits["train"]
    for i in range(fr.n):
        centre = fr.images[i, fr.height // 2, fr.width // 2, :3] * 255
        hit = fr.c2w[i][:3, 3] / np.linalg.norm(fr.c2w[i][:3, 3])  # the unit sphere's near point
        nearest = np.argmin(np.linalg.norm(gt.vertices - hit, axis=1))
        assert np.allclose(centre, gt.visual.vertex_colors[nearest, :3], atol=12), i
