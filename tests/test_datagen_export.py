"""``datagen export``: COLMAP, NeuS and nerfstudio exports read back by independent readers.

The readers here follow the formats' own documentation and loaders, not the writer's code:

- COLMAP: the text format of https://colmap.github.io/format.html (``cameras.txt``,
  ``images.txt`` two lines per image, ``points3D.txt``), quaternion to rotation by the Hamilton
  formula, and ``pycolmap.Reconstruction`` where pycolmap is installed;
- NeuS: what ``models/dataset.py`` of NeuS does (``P = world_mat @ scale_mat``, ``P[:3, :4]``,
  ``cv2.decomposeProjectionMatrix`` as in IDR's ``load_K_Rt_from_P``; images and masks by
  ``cv2.imread``), in float64 (NeuS casts to float32);
- nerfstudio: what ``nerfstudio_dataparser.py`` and ``data_utils.py`` of nerfstudio do (frames
  sorted by file name, file-level intrinsics, ``{split}_filenames``, masks as 1-channel bool,
  depth by ``cv2.imread(IMREAD_ANYDEPTH) * depth_unit_scale_factor`` (1e-3), the point cloud by
  ``open3d.io.read_point_cloud``); nerfstudio itself is not installed (its dependency tree).

"Ours" is the source dataset's transforms JSONs and PNGs, read with json and PIL.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _badinput_util import assert_user_error, diff_snapshots, edit_json, run_main, snapshot

SPLITS = ("train", "val", "test")
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


# ----------------------------------------------------------------------------- ours


def source_views(ds: Path) -> list[dict]:
    """Every frame of the source dataset: split, stem, c2w (4x4 OpenGL), intrinsics, RGBA, depth."""
    from PIL import Image

    views = []
    for split in SPLITS:
        meta = json.loads((ds / f"transforms_{split}.json").read_text())
        for fr in meta["frames"]:
            fr_meta = {**meta, **fr}
            rgba = np.asarray(Image.open(ds / f"{fr['file_path']}.png").convert("RGBA"), np.float64) / 255
            views.append(
                {
                    "split": split,
                    "name": f"{split}_{Path(fr['file_path']).name}",
                    "c2w": np.asarray(fr["transform_matrix"], np.float64),
                    # the loader's Frames hold intrinsics as float32: exactly these values
                    "k": tuple(float(np.float32(fr_meta[k])) for k in ("fl_x", "fl_y", "cx", "cy")),
                    "wh": (int(meta["w"]), int(meta["h"])),
                    "rgba": rgba,
                    "depth": np.load(ds / fr["depth_path"]) if "depth_path" in fr else None,
                }
            )
    return views


def composite_uint8(rgba: np.ndarray, bg) -> np.ndarray:
    rgb = rgba[..., :3] * rgba[..., 3:] + np.asarray(bg) * (1 - rgba[..., 3:])
    return np.round(rgb * 255).astype(np.int64)


def mesh_distance(mesh_path: Path, pts: np.ndarray) -> np.ndarray:
    """Unsigned distance of ``pts`` to the mesh (open3d's ray-casting scene, not trimesh)."""
    import open3d as o3d
    import trimesh

    m = trimesh.load(mesh_path, process=False)
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices), o3d.utility.Vector3iVector(m.faces))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def assert_pose(c2w_gl: np.ndarray, ours: np.ndarray, what: str) -> None:
    assert np.abs(c2w_gl[:3, :3] - ours[:3, :3]).max() < 1e-6, f"{what}: rotation"
    assert np.abs(c2w_gl[:3, 3] - ours[:3, 3]).max() < 1e-6, f"{what}: centre"


# ----------------------------------------------------------------------------- COLMAP reader


def qvec2rotmat(q) -> np.ndarray:
    """COLMAP's (qw, qx, qy, qz) Hamilton quaternion to a rotation matrix."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _data_lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]


def read_colmap_text(sparse: Path) -> tuple[dict, dict, np.ndarray]:
    """cameras {id: (model, w, h, params)}, images {name: (camera_id, qvec, tvec)}, points (n, 7)
    (xyz, rgb, error) from COLMAP's documented text format."""
    cameras = {}
    for ln in _data_lines(sparse / "cameras.txt"):
        e = ln.split()
        cameras[int(e[0])] = (e[1], int(e[2]), int(e[3]), [float(x) for x in e[4:]])
    images = {}
    lines = _data_lines(sparse / "images.txt")
    for first, second in zip(lines[0::2], lines[1::2]):
        e = first.split()
        assert len(e) == 10 and second.strip() == "", (first, second)
        images[e[9]] = (int(e[8]), [float(x) for x in e[1:5]], np.array([float(x) for x in e[5:8]]))
    pts = [ln.split() for ln in _data_lines(sparse / "points3D.txt") if ln.strip()]
    points = np.array([[float(x) for x in p[1:8]] for p in pts]).reshape(-1, 7)
    assert all(len(p) == 8 for p in pts), "tracks should be empty"
    return cameras, images, points


def colmap_c2w_gl(qvec, tvec) -> np.ndarray:
    """World-to-camera (OpenCV camera axes) to our camera-to-world with OpenGL axes."""
    r_w2c = qvec2rotmat(qvec)
    c2w = np.eye(4)
    c2w[:3, :3] = r_w2c.T @ GL_TO_CV
    c2w[:3, 3] = -r_w2c.T @ tvec
    return c2w


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def exports(cli_dataset, tmp_path_factory) -> dict[str, Path]:
    """The three exports of conftest's ``cli_dataset`` (read-only: tests that change it copy it)."""
    root = tmp_path_factory.mktemp("export")
    out = {}
    for fmt in ("colmap", "neus", "nerfstudio"):
        p = root / fmt
        r = run_main("datagen", "export", "--data", cli_dataset, "--format", fmt, "--out", p, "--points", "3000")
        assert r.returncode == 0, r.stderr
        assert f"-> {p}" in r.stderr
        out[fmt] = p
    return out


# ----------------------------------------------------------------------------- COLMAP


def test_colmap_round_trip(cli_dataset, exports):
    from PIL import Image

    root = exports["colmap"]
    cameras, images, points = read_colmap_text(root / "sparse" / "0")
    views = source_views(cli_dataset)
    assert len(images) == len(views) == 12 and sorted(p.name for p in (root / "images").iterdir()) == sorted(images)
    assert len(cameras) == 1
    for v in views:
        cid, qvec, tvec = images[f"{v['name']}.png"]
        model, w, h, params = cameras[cid]
        assert (model, (w, h), tuple(params)) == ("PINHOLE", v["wh"], v["k"])  # pixel centres at +0.5 in both
        assert_pose(colmap_c2w_gl(qvec, tvec), v["c2w"], v["name"])
        img = np.asarray(Image.open(root / "images" / f"{v['name']}.png"))
        assert img.shape == (h, w, 3)
        assert np.abs(img.astype(np.int64) - composite_uint8(v["rgba"], (1, 1, 1))).max() <= 1
        mask = np.asarray(Image.open(root / "masks" / f"{v['name']}.png"))
        assert np.array_equal(mask > 0, v["rgba"][..., 3] > 0.5) and set(np.unique(mask)) <= {0, 255}
    assert points.shape == (3000, 7)
    assert mesh_distance(cli_dataset / "mesh.ply", points[:, :3]).max() < 1e-5
    assert np.all(points[:, 3:6] == (200, 120, 60))  # the sphere preset's one colour
    splits = json.loads((root / "splits.json").read_text())["splits"]
    for s in SPLITS:
        names = [f"{v['name']}.png" for v in views if v["split"] == s]
        assert [f"{x}.png" for x in splits[s]] == names == (root / f"{s}_list.txt").read_text().split()
    assert (root / "sparse" / "0" / "test.txt").read_text().split() == [f"test_r_{i:03d}.png" for i in range(2)]


def test_colmap_pycolmap(cli_dataset, exports):
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(exports["colmap"] / "sparse" / "0"))
    assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (1, 12, 3000)
    by_name = {im.name: im for im in rec.images.values()}
    for v in source_views(cli_dataset):
        im = by_name[f"{v['name']}.png"]
        r_w2c = np.asarray(im.cam_from_world().rotation.matrix())
        assert np.abs(r_w2c.T @ GL_TO_CV - v["c2w"][:3, :3]).max() < 1e-6
        assert np.abs(np.asarray(im.projection_center()) - v["c2w"][:3, 3]).max() < 1e-6
        cam = rec.cameras[im.camera_id]
        assert (cam.width, cam.height) == v["wh"] and tuple(cam.params) == v["k"]


def test_colmap_distinct_intrinsics_and_split_fallback(cli_dataset, tmp_path):
    """Another focal length in the test split is a second camera; without val, val_list = test's."""
    ds = shutil.copytree(cli_dataset, tmp_path / "ds")
    edit_json(ds / "transforms_test.json", lambda m: m.update(fl_x=50.0, fl_y=51.0))
    out = tmp_path / "colmap"
    r = run_main("datagen", "export", "--data", ds, "--format", "colmap", "--out", out, "--splits", "train,test")
    assert r.returncode == 0, r.stderr
    cameras, images, _ = read_colmap_text(out / "sparse" / "0")
    assert len(cameras) == 2 and len(images) == 10
    for name, (cid, _, _) in images.items():
        expected = [50.0, 51.0] if name.startswith("test_") else [cameras[1][3][0]] * 2
        assert cameras[cid][3][:2] == expected
    assert (out / "val_list.txt").read_text() == (out / "test_list.txt").read_text() != ""


# ----------------------------------------------------------------------------- NeuS


def neus_load_k_rt_from_p(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IDR's ``load_K_Rt_from_P`` as NeuS calls it: (4, 4) intrinsics and (4, 4) c2w pose."""
    import cv2

    k, r, t = cv2.decomposeProjectionMatrix(p)[:3]
    k = k / k[2, 2]
    intrinsics = np.eye(4)
    intrinsics[:3, :3] = k
    pose = np.eye(4)
    pose[:3, :3] = r.transpose()
    pose[:3, 3] = (t[:3] / t[3])[:, 0]
    return intrinsics, pose


def test_neus_round_trip(cli_dataset, exports):
    import cv2
    import trimesh

    root = exports["neus"]
    cams = np.load(root / "cameras_sphere.npz")
    images = sorted((root / "image").glob("*.png"))  # NeuS: sorted(glob('image/*.png'))
    masks = sorted((root / "mask").glob("*.png"))
    views = source_views(cli_dataset)
    assert len(images) == len(masks) == len(views) == 12
    sources = json.loads((root / "splits.json").read_text())["sources"]
    verts = np.asarray(trimesh.load(cli_dataset / "mesh.ply", process=False).vertices)
    by_name = {v["name"]: v for v in views}
    for idx, (img_path, mask_path) in enumerate(zip(images, masks)):
        v = by_name[sources[img_path.name]]
        scale_mat = cams[f"scale_mat_{idx}"]
        intrinsics, pose = neus_load_k_rt_from_p((cams[f"world_mat_{idx}"] @ scale_mat)[:3, :4])
        fx, fy, cx, cy = v["k"]
        assert np.allclose(intrinsics[:3, :3], [[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]], atol=1e-6)
        c2w_gl = np.eye(4)
        c2w_gl[:3, :3] = pose[:3, :3] @ GL_TO_CV
        c2w_gl[:3, 3] = (scale_mat @ np.append(pose[:3, 3], 1))[:3]  # normalised frame -> world
        assert_pose(c2w_gl, v["c2w"], v["name"])
        assert np.linalg.norm(pose[:3, 3]) > 1  # NeuS's camera_outside_sphere
        inside = (np.linalg.inv(scale_mat) @ np.c_[verts, np.ones(len(verts))].T)[:3]
        assert np.linalg.norm(inside, axis=0).max() < 1
        bgr = cv2.imread(str(img_path))  # what NeuS reads (then / 256)
        assert np.abs(bgr[..., ::-1].astype(np.int64) - composite_uint8(v["rgba"], (1, 1, 1))).max() <= 1
        mask = cv2.imread(str(mask_path))[..., :3]
        assert np.array_equal(mask > 0, np.repeat(v["rgba"][..., 3:] > 0.5, 3, -1))
    assert np.allclose(np.linalg.norm(inside, axis=0).max(), 1 / 1.1, atol=1e-6)  # --sphere-padding 1.1


# ----------------------------------------------------------------------------- nerfstudio


def read_nerfstudio(root: Path, split: str) -> list[dict]:
    """The frames of ``split`` as nerfstudio's dataparser selects them (``{split}_filenames``)."""
    import cv2
    from PIL import Image

    meta = json.loads((root / "transforms.json").read_text())
    frames = sorted(meta["frames"], key=lambda f: str(root / f["file_path"]))
    wanted = {str(root / p) for p in meta[f"{split}_filenames"]}
    out = []
    for fr in frames:
        if str(root / fr["file_path"]) not in wanted:
            continue
        f = {**{k: meta[k] for k in ("fl_x", "fl_y", "cx", "cy", "w", "h") if k in meta}, **fr}
        mask = np.asarray(Image.open(root / fr["mask_path"]))
        assert mask.ndim == 2, "nerfstudio: the mask image should have 1 channel"
        depth = cv2.imread(str(root / fr["depth_file_path"]), cv2.IMREAD_ANYDEPTH).astype(np.float32) * 1e-3
        f.update(c2w=np.asarray(fr["transform_matrix"], np.float64), mask=mask.astype(bool), depth=depth)
        out.append(f)
    return out


def test_nerfstudio_round_trip(cli_dataset, exports):
    import open3d as o3d

    root = exports["nerfstudio"]
    meta = json.loads((root / "transforms.json").read_text())
    assert meta["camera_model"] in ("PINHOLE", "OPENCV")
    views = source_views(cli_dataset)
    for split in SPLITS:
        ours = [v for v in views if v["split"] == split]
        theirs = read_nerfstudio(root, split)
        assert [Path(f["file_path"]).stem for f in theirs] == [v["name"] for v in ours]
        for v, f in zip(ours, theirs):
            assert (f["fl_x"], f["fl_y"], f["cx"], f["cy"]) == v["k"] and (f["w"], f["h"]) == v["wh"]
            assert_pose(f["c2w"], v["c2w"], v["name"])
            assert np.array_equal(f["mask"], v["rgba"][..., 3] > 0.5)
            assert np.abs(f["depth"] - v["depth"]).max() <= 0.5e-3 + 1e-6  # millimetres of a world unit
            assert np.array_equal(f["depth"] > 0, v["depth"] > 0)  # 0: no surface, in both
    pcd = o3d.io.read_point_cloud(str(root / meta["ply_file_path"]))
    pts, rgb = np.asarray(pcd.points), np.round(np.asarray(pcd.colors) * 255)
    assert len(pts) == 3000 and mesh_distance(cli_dataset / "mesh.ply", pts).max() < 1e-5
    assert np.all(rgb == (200, 120, 60))


def test_nerfstudio_without_depth(cli_dataset, tmp_path):
    """A dataset without depth maps: --depth auto writes none; --depth yes is an error."""
    ds = shutil.copytree(cli_dataset, tmp_path / "ds")
    for s in SPLITS:
        edit_json(ds / f"transforms_{s}.json", lambda m: [f.pop("depth_path") for f in m["frames"]])
    out = tmp_path / "ns"
    assert run_main("datagen", "export", "--data", ds, "--format", "nerfstudio", "--out", out).returncode == 0
    meta = json.loads((out / "transforms.json").read_text())
    assert not (out / "depths").exists() and all("depth_file_path" not in f for f in meta["frames"])
    before = snapshot(tmp_path)
    flags = ["--data", ds, "--format", "nerfstudio", "--out", tmp_path / "ns2", "--depth", "yes"]
    r = run_main("datagen", "export", *flags)
    assert_user_error(r, "transforms_train.json", "depth_path")
    assert diff_snapshots(before, snapshot(tmp_path)) == []


# ----------------------------------------------------------------------------- bad input and overwrite


@pytest.mark.parametrize(
    "case, needles",
    [
        ("not_a_dataset", ["not a known dataset format"]),
        ("unknown_format", ["--format", "'ply'", "colmap, neus, nerfstudio"]),
        ("out_exists", ["--out", "already exists", "--overwrite"]),
        ("bad_split", ["--splits", "'trian'"]),
        ("missing_mesh", ["nowhere.ply", "mesh file not found"]),
        ("no_data", ["--data", "required"]),
    ],
)
def test_bad_input(cli_dataset, tmp_path, case, needles):
    args = {"data": cli_dataset, "format": "colmap", "out": tmp_path / "out"}
    if case == "not_a_dataset":
        args["data"] = tmp_path / "empty"
        args["data"].mkdir()
        needles = [str(args["data"]), *needles]
    elif case == "unknown_format":
        args["format"] = "ply"
    elif case == "out_exists":
        (tmp_path / "out").mkdir()
        (tmp_path / "out" / "keep.txt").write_text("mine")
    elif case == "no_data":
        args["data"] = ""
    extra = {"bad_split": ["--splits", "train,trian"], "missing_mesh": ["--mesh", tmp_path / "nowhere.ply"]}
    extra = extra.get(case, [])
    before = snapshot(tmp_path)
    flags = [x for k, v in args.items() for x in (f"--{k}", v)]
    assert_user_error(run_main("datagen", "export", *flags, *extra), *needles)
    assert diff_snapshots(before, snapshot(tmp_path)) == []  # nothing written, no temporary left


def test_overwrite_background_masks_points(cli_dataset, tmp_path):
    """--overwrite replaces; --background black composites on black; --masks false, --points 0."""
    from PIL import Image

    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    flags = ["--background", "black", "--masks", "false", "--points", "0", "--overwrite", "true"]
    r = run_main("datagen", "export", "--data", cli_dataset, "--format", "colmap", "--out", out, *flags)
    assert r.returncode == 0, r.stderr
    assert not (out / "old.txt").exists() and not (out / "masks").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert read_colmap_text(out / "sparse" / "0")[2].shape == (0, 7)
    for v in source_views(cli_dataset):
        img = np.asarray(Image.open(out / "images" / f"{v['name']}.png")).astype(np.int64)
        assert np.abs(img - composite_uint8(v["rgba"], (0, 0, 0))).max() <= 1
        assert np.all(img[v["rgba"][..., 3] == 0] == 0)
