"""``datagen make-scene --scene``: scenes of several objects, instance masks, non-square images
with an off-centre principal point, pose noise; checked against our own ray casting."""

from __future__ import annotations

import json
import math
import shutil
import zlib
from pathlib import Path

import numpy as np
import pytest
from _badinput_util import assert_user_error, run_cli, run_main, snapshot
from _datagen_util import MESH_DIR, cast_pixel_centres
from PIL import Image

W, H, CX, CY = 64, 48, 3.0, -2.0  # image shape and principal-point offset of the scene tests
SCENE = {
    "objects": [
        {
            "mesh": "meshes/spot/spot.obj",
            "up": "y",
            "translation": [0.4, 0, 0],
            "rotation_deg": [0, 0, 30],
            "scale": 0.6,
        },
        {"preset": "sphere", "place": "random"},
        {"mesh": "meshes/bunny.ply", "place": "random", "scale": 0.8},
    ],
    "ground": False,
}
VIEWS = ["--views", "30", "--val-views", "3", "--test-views", "3"]


def _scene_dir(root: Path, scene: dict) -> Path:
    """``root/scene.json`` with the test meshes copied beside it (paths relative to the file)."""
    (root / "meshes").mkdir(parents=True)
    shutil.copytree(MESH_DIR / "spot", root / "meshes" / "spot")
    shutil.copy(MESH_DIR / "bunny.ply", root / "meshes" / "bunny.ply")
    (root / "scene.json").write_text(json.dumps(scene))
    return root / "scene.json"


def _make(*args) -> None:
    p = run_main("datagen", "make-scene", "--quiet", *args)
    assert p.returncode == 0, p.stderr


@pytest.fixture(scope="module")
def three(tmp_path_factory) -> Path:
    """The three-object scene (textured spot, plain bunny, sphere preset), non-square, off-centre
    principal point, pose noise on the training views, instance masks."""
    root = tmp_path_factory.mktemp("three")
    scene_file = _scene_dir(root / "src", SCENE)
    out = root / "data"
    _make(
        "--scene",
        scene_file,
        "--width",
        W,
        "--height",
        H,
        "--cx",
        CX,
        "--cy",
        CY,
        *VIEWS,
        "--seed",
        3,
        "--outputs",
        "rgb,depth,instance",
        "--pose-noise-deg",
        2,
        "--pose-noise-frac",
        0.01,
        "--out",
        out,
    )
    return out


def _reference_meshes(data: Path) -> list:
    """Each object's source read with trimesh itself and moved by scene.json's source_to_world."""
    import trimesh

    from datagen.presets import build_preset

    meshes = []
    for obj in json.loads((data / "scene.json").read_text())["objects"]:
        if obj["mesh"] is not None:
            m = trimesh.load(obj["mesh"], force="mesh", process=False)
        else:
            m = trimesh.util.concatenate(build_preset(obj["preset"]))
        m = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)
        m.apply_transform(np.asarray(obj["source_to_world"]))
        meshes.append(m)
    return meshes


def test_instances_and_depth_agree_with_ray_casting(three):
    meshes = _reference_meshes(three)
    assert len(meshes) == 3
    inter, union, rel_err, n_frames = np.zeros(4), np.zeros(4), [], 0
    for split in ("train", "val", "test"):
        meta = json.loads((three / f"transforms_{split}.json").read_text())
        assert (meta["w"], meta["h"]) == (W, H)
        assert (meta["cx"], meta["cy"]) == (W / 2 + CX, H / 2 + CY)
        for fr in meta["frames"]:
            c2w = np.asarray(fr.get("transform_matrix_true", fr["transform_matrix"]))  # rendered from
            ref, z_ref = cast_pixel_centres(meshes, c2w, meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"], W, H)
            with Image.open(three / fr["instance_path"]) as im:
                assert im.mode == "L"  # 8-bit up to 255 objects
                got = np.asarray(im).astype(int)
            for k in range(1, 4):
                inter[k] += np.sum((got == k) & (ref == k))
                union[k] += np.sum((got == k) | (ref == k))
            depth = np.load(three / fr["depth_path"])
            assert np.array_equal(depth > 0, ref > 0)  # the same pixels hit something
            both = (ref > 0) & (got == ref)
            rel_err.append(np.abs(depth[both] - z_ref[both]) / z_ref[both])
            n_frames += 1
    iou = inter[1:] / union[1:]
    assert np.all(union[1:] > 20 * n_frames), union  # every object is well seen
    assert np.all(iou >= 0.98), iou
    rel_err = np.concatenate(rel_err)
    assert np.median(rel_err) < 1e-5 and np.quantile(rel_err, 0.99) < 1e-4, (np.median(rel_err), rel_err.max())


def test_scene_json_objects_and_union_mesh(three):
    import trimesh

    info = json.loads((three / "scene.json").read_text())
    objs = info["objects"]
    assert [o["id"] for o in objs] == [1, 2, 3]
    assert [o["place"] for o in objs] == ["fixed", "random", "random"]
    assert objs[1]["preset"] == "sphere" and objs[0]["mesh"].endswith("spot.obj")
    gt = trimesh.load(three / "mesh.ply", process=False)
    assert len(gt.faces) == sum(o["n_faces"] for o in objs)
    ref = _reference_meshes(three)
    lo = np.min([m.bounds[0] for m in ref], 0)
    hi = np.max([m.bounds[1] for m in ref], 0)
    np.testing.assert_allclose(gt.bounds, [lo, hi], atol=1e-5)
    assert np.max(hi - lo) == pytest.approx(2.0, abs=1e-5)  # normalised into the box as one mesh
    # the fixed object: its own normalisation (y up), scale 0.6, 30 degrees about z, at x = 0.4
    spot = ref[0].vertices
    s2w_scene = np.asarray(info["normalization"]["source_to_world"])
    scene_xyz = (spot - s2w_scene[:3, 3]) @ np.linalg.inv(s2w_scene[:3, :3]).T
    c30, s30 = math.cos(math.radians(30)), math.sin(math.radians(30))
    local = (scene_xyz - [0.4, 0, 0]) @ np.array([[c30, -s30, 0], [s30, c30, 0], [0, 0, 1]])  # undo the turn
    assert np.max(np.ptp(local, axis=0)) == pytest.approx(1.2, abs=1e-6)
    np.testing.assert_allclose(0.5 * (local.min(0) + local.max(0)), 0.0, atol=1e-6)
    # the bounding spheres of the three (about their box centres, in the scene frame) do not overlap
    r = [np.max(np.linalg.norm(m.vertices - m.bounding_box.centroid, axis=1)) for m in ref]
    c = [m.bounding_box.centroid for m in ref]
    for i in range(3):
        for j in range(i):
            assert np.linalg.norm(c[i] - c[j]) >= r[i] + r[j] - 1e-6  # world: scaled alike


def test_pose_noise_and_non_square_round_trip(three):
    from datagen.dataset import load_dataset

    clean = three.parent / "clean"
    _make("--scene", three.parent / "src" / "scene.json", "--width", W, "--height", H, "--cx", CX, "--cy", CY,
          *VIEWS, "--seed", 3, "--out", clean)  # fmt: skip
    ds, ref = load_dataset(three), load_dataset(clean)
    tr = ds.splits["train"]
    assert (tr.width, tr.height) == (W, H) and tr.images.shape == (30, H, W, 4)
    f = 0.5 * W / math.tan(math.radians(20.0))  # --fov 40 over the width, square pixels
    np.testing.assert_allclose([tr.fx[0], tr.fy[0], tr.cx[0], tr.cy[0]], [f, f, W / 2 + CX, H / 2 + CY], rtol=1e-6)
    # images rendered from the true poses: those of the same scene without noise
    np.testing.assert_array_equal(tr.images, ref.splits["train"].images)
    np.testing.assert_allclose(tr.c2w_true, ref.splits["train"].c2w, atol=1e-6)
    for s in ("val", "test"):  # held-out views are not perturbed
        assert ds.splits[s].c2w_true is None
        np.testing.assert_allclose(ds.splits[s].c2w, ref.splits[s].c2w, atol=1e-6)
    rel = np.einsum("nji,njk->nik", tr.c2w_true[:, :3, :3], tr.c2w[:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 1.0 < np.sqrt(np.mean(angle**2)) < 3.2  # std 2 degrees (30 draws)
    dist = np.linalg.norm(tr.c2w_true[:, :3, 3], axis=1, keepdims=True)
    shift = (tr.c2w[:, :3, 3] - tr.c2w_true[:, :3, 3]) / dist
    assert 0.006 < np.sqrt(np.mean(shift**2)) < 0.015  # std 0.01 of the distance per coordinate
    # the instance masks load with the frames, the same ids as the files
    with Image.open(three / "train" / "r_004_instance.png") as im:
        np.testing.assert_array_equal(tr.instance[4], np.asarray(im))
    assert ref.splits["train"].instance is None and ref.splits["train"].c2w_true is None
    # the narrower, off-centre side still frames the whole scene: nothing touches the border
    for img in (*tr.images, *ds.splits["val"].images):
        a = img[..., 3]
        assert a[0].max() == a[-1].max() == a[:, 0].max() == a[:, -1].max() == 0


def test_nerf_train_and_eval_geometry(three, tmp_path):
    import trimesh
    from _tiny_run import tiny_config

    from nerf.train import train

    res = train(tiny_config(three, tmp_path / "run", iters=5, log_every=1), overwrite=True, progress=False)
    assert res.step == 5
    pred = trimesh.util.concatenate(_reference_meshes(three))
    pred.export(tmp_path / "pred.ply")
    p = run_main("eval", "geometry", "--mesh", tmp_path / "pred.ply", "--data", three, "--n-points", 4000,
                 "--out", tmp_path / "geo")  # fmt: skip
    assert p.returncode == 0, p.stderr
    geo = json.loads((tmp_path / "geo" / "geometry.json").read_text())
    assert geo["chamfer_l1"] < 1e-3  # the GT mesh.ply is the union of the placed objects


def _placed(objects: list, seed: int, ground: bool = False, extent: float = 2.0, tmp: Path | None = None):
    from datagen.scene_file import SceneSpec, _parse_object, place_objects

    path = Path(tmp or ".") / "s.json"
    specs = [_parse_object(o, i, path) for i, o in enumerate(objects)]
    return place_objects(SceneSpec(path=path, objects=specs, ground=ground, extent=extent), seed)


def _world_spheres(placed) -> list:
    """(centre, radius) of each placed object's vertices (box centre, farthest vertex)."""
    out = []
    for p in placed:
        v = np.concatenate([np.asarray(m.vertices) for m in p.meshes])
        xyz = v @ p.source_to_scene[:3, :3].T + p.source_to_scene[:3, 3]
        c = 0.5 * (xyz.min(0) + xyz.max(0))
        out.append((c, float(np.max(np.linalg.norm(xyz - c, axis=1))), float(xyz[:, 2].min())))
    return out


def test_random_placement_no_overlap_seeded():
    objects = [{"preset": "sphere", "scale": 0.5}] + [{"preset": "primitives", "place": "random", "scale": 0.4}] * 6
    a, b, c = _placed(objects, 1), _placed(objects, 1), _placed(objects, 2)
    spheres = _world_spheres(a)
    for i in range(len(spheres)):
        for j in range(i):
            assert np.linalg.norm(spheres[i][0] - spheres[j][0]) >= spheres[i][1] + spheres[j][1] - 1e-9
    assert all(np.array_equal(p.source_to_scene, q.source_to_scene) for p, q in zip(a, b, strict=True))
    assert not np.allclose(a[3].source_to_scene, c[3].source_to_scene)
    np.testing.assert_allclose(a[0].centre, 0.0, atol=1e-12)  # the fixed one stays
    # on the ground: every random object's lowest point at the fixed object's lowest point
    g = _world_spheres(_placed([{"preset": "sphere", "translation": [0, 0, 0.3]}, *objects[1:]], 5, ground=True))
    np.testing.assert_allclose([low for _, _, low in g], 0.3 - 1.0, atol=1e-9)


def test_rotation_xyz_is_extrinsic_xyz():
    from datagen.scene_file import rotation_xyz

    # about x by 90: y -> z; then about z by 90: x -> y. Extrinsic XYZ on e_y: e_y -> e_z -> e_z
    r = rotation_xyz([90, 0, 90])
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_instance_png_is_16_bit_above_255_objects(tmp_path):
    from datagen.dataset import read_instance, write_instance
    from nerfkit.png16 import _unfilter

    ids = (np.arange(40 * 30).reshape(30, 40) % 301).astype(np.int32)  # 0..300
    write_instance(tmp_path / "big.png", ids, n_objects=300)
    raw = (tmp_path / "big.png").read_bytes()
    assert raw[24:26] == bytes([16, 0])  # IHDR: bit depth 16, grey
    # decoded by hand (not PIL): the IDAT chunks, inflated, unfiltered, big-endian 16-bit
    pos, idat = 8, b""
    while pos < len(raw):
        n = int.from_bytes(raw[pos : pos + 4], "big")
        if raw[pos + 4 : pos + 8] == b"IDAT":
            idat += raw[pos + 8 : pos + 8 + n]
        pos += 12 + n
    rows = _unfilter(np.frombuffer(zlib.decompress(idat), np.uint8).reshape(30, 1 + 80), 2).astype(np.int64)
    np.testing.assert_array_equal(rows[:, 0::2] * 256 + rows[:, 1::2], ids)
    np.testing.assert_array_equal(read_instance(tmp_path / "big.png"), ids)
    small = ids % 256
    write_instance(tmp_path / "small.png", small, n_objects=255)
    assert (tmp_path / "small.png").read_bytes()[24] == 8
    np.testing.assert_array_equal(read_instance(tmp_path / "small.png"), small)
    with pytest.raises(ValueError):
        write_instance(tmp_path / "bad.png", ids, n_objects=299)


def test_one_object_scene_has_objects_entry(tmp_path):
    out = tmp_path / "one"
    _make("--preset", "sphere", "--size", 16, "--views", 2, "--val-views", 0, "--test-views", 0, "--supersample", 1,
          "--outputs", "rgb,instance", "--out", out)  # fmt: skip
    info = json.loads((out / "scene.json").read_text())
    (obj,) = info["objects"]
    assert obj["id"] == 1 and obj["preset"] == "sphere"
    assert obj["source_to_world"] == info["normalization"]["source_to_world"]
    frame = json.loads((out / "transforms_train.json").read_text())["frames"][0]
    ids = np.asarray(Image.open(out / frame["instance_path"]))
    alpha = np.asarray(Image.open(out / (frame["file_path"] + ".png")))[..., 3]
    assert set(np.unique(ids)) == {0, 1} and np.all(alpha[ids == 1] > 0)


def _bad_scenes(tmp: Path) -> dict:
    scene_file = _scene_dir(tmp / "src", SCENE)
    src = scene_file.parent
    (src / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")

    def variant(name, edit):
        data = json.loads(json.dumps(SCENE))
        edit(data)
        (src / name).write_text(json.dumps(data))
        return src / name

    crowd = {"objects": [{"preset": "sphere", "place": "random"}] * 12, "extent": 1.0}
    return {
        "missing mesh": (["--scene", variant("a.json", lambda d: d["objects"][2].update(mesh="nope.ply"))],
                         ["a.json", "objects[2].mesh", "cannot load mesh", "nope.ply"]),
        "broken mesh": (["--scene", variant("b.json", lambda d: d["objects"][0].update(mesh="broken.ply"))],
                        ["b.json", "objects[0].mesh", "cannot load mesh"]),
        "crowded": (["--scene", variant("c.json", lambda d: d.update(crowd))],
                    ["c.json", "objects[", "].place: no free position found for it after 1000 tries"]),
        "unknown key": (["--scene", variant("d.json", lambda d: d["objects"][1].update(sclae=2))],
                        ["d.json", "objects[1].sclae: unknown key"]),
        "mesh and preset": (["--scene", variant("e.json", lambda d: d["objects"][0].update(preset="sphere"))],
                            ["e.json", "objects[0]: give exactly one of mesh and preset"]),
        "bad scale": (["--scene", variant("f.json", lambda d: d["objects"][0].update(scale=0))],
                      ["f.json", "objects[0].scale: must be positive"]),
        "empty objects": (["--scene", variant("g.json", lambda d: d.update(objects=[]))], ["g.json", "objects:"]),
        "opacity 0": (["--scene", variant("h.json", lambda d: d["objects"][1].update(opacity=0))],
                      ["h.json", "objects[1].opacity: must be in (0, 1], got 0.0"]),
        "roughness text": (["--scene", variant("i.json", lambda d: d["objects"][0].update(roughness="low"))],
                           ["i.json", "objects[0].roughness: expected a finite number"]),
        "missing scene": (["--scene", src / "none.json"], ["none.json", "file not found"]),
        "width 0": (["--scene", scene_file, "--width", "0"], ["--width: must be positive, got 0"]),
        "width -5": (["--scene", scene_file, "--width", "-5"], ["--width: must be positive, got -5"]),
        "cx outside": (["--scene", scene_file, "--cx", "70"], ["--cx: must lie inside the image"]),
        "scene and mesh": (["--scene", scene_file, "--mesh", src / "meshes" / "bunny.ply"], ["--scene and --mesh"]),
        "negative noise": (["--scene", scene_file, "--pose-noise-deg", "-1"], ["--pose-noise-deg"]),
    }  # fmt: skip


def test_bad_scene_input_one_line_nothing_written(tmp_path):
    cases = _bad_scenes(tmp_path)
    before = snapshot(tmp_path)
    for name, (args, needles) in cases.items():
        out = tmp_path / "out"
        p = run_cli("datagen", "make-scene", *args, "--size", 32, "--views", 2, "--out", out)
        line = assert_user_error(p, *needles)
        assert len([ln for ln in p.stderr.splitlines() if ln.strip()]) == 1, (name, p.stderr)
        assert line.count("error:") == 1, name
        assert snapshot(tmp_path) == before, f"{name}: something was written"


@pytest.mark.parametrize(
    "flags, fl",
    [
        (["--fov-y", "30"], (0.5 * 40 / math.tan(math.radians(20)), 0.5 * 30 / math.tan(math.radians(15)))),
        (["--focal", "50", "--cy", "4.5"], (50.0, 50.0)),
    ],
)
def test_fov_y_and_focal_render_matches_ray_casting(tmp_path, flags, fl):
    """Non-square pixels (--fov-y) and a focal length in pixels: the written intrinsics are the
    formulas', and the renderer draws what rays through them see."""
    import trimesh

    out = tmp_path / "d"
    _make("--preset", "sphere", "--width", 40, "--height", 30, *flags, "--views", 3, "--val-views", 0,
          "--test-views", 0, "--outputs", "rgb,depth,instance", "--out", out)  # fmt: skip
    meta = json.loads((out / "transforms_train.json").read_text())
    np.testing.assert_allclose([meta["fl_x"], meta["fl_y"]], fl, rtol=1e-12)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)  # the preset, scaled into [-1, 1]
    sphere.apply_transform(np.asarray(json.loads((out / "scene.json").read_text())["objects"][0]["source_to_world"]))
    for fr in meta["frames"]:
        c2w = np.asarray(fr["transform_matrix"])
        ref, z = cast_pixel_centres([sphere], c2w, meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"], 40, 30)
        got = np.asarray(Image.open(out / fr["instance_path"]))
        assert np.sum(got != ref) <= 2 and np.sum(ref) > 100
        depth = np.load(out / fr["depth_path"])
        hit = (ref > 0) & (depth > 0)
        np.testing.assert_allclose(depth[hit], z[hit], rtol=1e-4)
        alpha = np.asarray(Image.open(out / (fr["file_path"] + ".png")))[..., 3]
        assert alpha[0].max() == alpha[-1].max() == alpha[:, 0].max() == alpha[:, -1].max() == 0  # framed


def test_intrinsics_and_framing_fov():
    from datagen.make_scene import MakeSceneConfig, SettingError, framing_fov, intrinsics, validate

    cfg = MakeSceneConfig(size=64, width=80, fov=50.0, cx=-6.0, cy=2.0)
    k = intrinsics(cfg)
    f = 40 / math.tan(math.radians(25))
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (80, 64, f, f, 34.0, 34.0)
    # the narrowest half-angle: 30 px from the principal point to the top or bottom edge
    assert framing_fov(cfg, k) == pytest.approx(2 * math.degrees(math.atan(30 / f)))
    square = MakeSceneConfig(size=64, fov=50.0)
    assert framing_fov(square, intrinsics(square)) == 50.0  # the datasets of earlier versions
    for bad, name in [
        (dict(width=0), "width"),
        (dict(height=-2), "height"),
        (dict(fov_y=180), "fov_y"),
        (dict(focal=-1.0), "focal"),
        (dict(cy=-64.0), "cy"),
        (dict(pose_noise_frac=-0.1), "pose_noise_frac"),
        (dict(width=3000, supersample=3), "width"),
    ]:
        with pytest.raises(SettingError) as e:
            validate(MakeSceneConfig(**bad))
        assert e.value.fields[0] == name, (bad, str(e.value))


def test_optional_int_flags_parse_as_int():
    """``width: int | None`` fields: a flag and a JSON config give an int (nerfkit.config)."""
    import argparse

    from datagen.make_scene import MakeSceneConfig
    from nerfkit.config import add_config_args, config_from_args, config_from_dict

    parser = argparse.ArgumentParser()
    add_config_args(parser, MakeSceneConfig)
    cfg = config_from_args(MakeSceneConfig, parser.parse_args(["--width", "50"]))
    assert cfg.width == 50 and isinstance(cfg.width, int) and cfg.height is None
    assert config_from_dict(MakeSceneConfig, {"height": 20}, "x.json").height == 20
    with pytest.raises(Exception, match="height"):
        config_from_dict(MakeSceneConfig, {"height": "tall"}, "x.json")
