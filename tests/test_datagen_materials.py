"""Materials in datagen: roughness, metalness and opacity per mesh (``mesh.metadata["material"]``,
``make-scene --roughness / --metallic / --opacity``, the ``glossy`` and ``glass`` presets), and the
difference matting that measures the alpha of semi-transparent surfaces."""

from __future__ import annotations

import numpy as np
import pytest
from _datagen_util import project, small_scene

from datagen import scene
from datagen.dataset import load_dataset
from datagen.make_scene import MakeSceneConfig, make_scene
from datagen.presets import build_preset
from datagen.render import DIFFUSE, Intrinsics, MeshRenderer, mesh_material
from datagen.scene_config import validate
from datagen.settings import SettingError
from nerfkit.cameras import focal_from_fov, look_at_c2w

SIZE = 48


def _camera(eye=(0.0, 0.0, 3.5)):
    f = focal_from_fov(SIZE, 40.0)
    return Intrinsics(SIZE, SIZE, f, f, SIZE / 2, SIZE / 2), look_at_c2w(np.asarray([eye], float))[0]


def _sphere(radius=1.0, rgb=(200, 120, 60), **material):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    m.visual.face_colors = np.array([*rgb, 255], np.uint8)
    if material:
        m.metadata["material"] = material
    return m


def _render(meshes, c2w, k, lights="flat", **kw):
    with MeshRenderer(meshes, k, 0.5, 10.0, 3, ("rgb", "depth"), lights=lights, ambient=1.0, **kw) as rd:
        return rd.render(c2w)


def test_a_mesh_without_a_material_is_diffuse_and_a_bad_material_is_refused():
    assert mesh_material(_sphere()) == DIFFUSE
    assert mesh_material(_sphere(roughness=0.2))["roughness"] == 0.2
    for bad in ({"opacity": 0.0}, {"opacity": 1.5}, {"roughness": -0.1}, {"metallic": 2.0}, {"shine": 1.0}):
        with pytest.raises(ValueError, match="material"):
            mesh_material(_sphere(**bad))


@pytest.mark.parametrize("opacity", [0.25, 0.6])
def test_the_alpha_of_a_semi_transparent_sphere_is_its_opacity_and_its_colour_is_kept(opacity):
    """Unlit (flat lights), only the faces towards the camera blend: every pixel inside the disc
    has alpha = opacity and the sphere's colour, on any background; the area is the opaque one's."""
    k, c2w = _camera()
    opaque = _render([_sphere()], c2w, k)["rgba"]
    for bg in ("white", "black"):
        rgba = _render([_sphere(opacity=opacity)], c2w, k, background=bg)["rgba"]
        inside = opaque[..., 3] == 1.0
        assert inside.sum() > 200
        assert np.allclose(rgba[inside, 3], opacity, atol=2.0 / 255)
        assert np.allclose(rgba[inside, :3], np.array([200, 120, 60]) / 255, atol=0.02)
        assert np.all(rgba[opaque[..., 3] == 0, 3] == 0)
        assert abs(rgba[..., 3].sum() - opacity * opaque[..., 3].sum()) < 0.01 * opaque[..., 3].sum()


def test_an_opaque_object_behind_glass_is_opaque_and_seen_through_it():
    """A grey opaque ball inside a red shell of opacity 0.4: alpha 1 where the ball is, and the
    colour there is the shell's blended over the ball's (0.4 red + 0.6 grey)."""
    k, c2w = _camera()
    ball = _render([_sphere(0.5, (100, 100, 100))], c2w, k)["rgba"]
    both = _render([_sphere(0.5, (100, 100, 100)), _sphere(1.0, (250, 0, 0), opacity=0.4)], c2w, k)["rgba"]
    behind = ball[..., 3] == 1.0
    assert behind.sum() > 50
    assert np.allclose(both[behind, 3], 1.0, atol=1.0 / 255)
    expected = 0.4 * np.array([250, 0, 0]) / 255 + 0.6 * np.array([100, 100, 100]) / 255
    assert np.allclose(both[behind, :3], expected, atol=0.02)


def test_matting_an_opaque_scene_gives_the_coverage_render():
    """The two renders' difference is exactly 0 or 1 for opaque surfaces: the matted alpha and
    colour equal the coverage-based ones (the naive twin), edges included."""
    k, c2w = _camera((1.0, -2.0, 2.5))
    meshes = build_preset("primitives")
    meshes = scene.transformed(meshes, scene.normalization(meshes))
    with MeshRenderer(meshes, k, 0.5, 10.0, 3, ("rgb", "depth"), background="white") as rd:
        plain = rd.render(c2w)
        rd._transparent = True
        matted = rd.render(c2w)
    assert 0 < plain["rgba"][..., 3].mean() < 1
    assert np.allclose(matted["rgba"][..., 3], plain["rgba"][..., 3], atol=1e-6)
    covered = plain["rgba"][..., 3] > 0
    assert np.allclose(matted["rgba"][covered, :3], plain["rgba"][covered, :3], atol=1.5 / 255)
    assert np.array_equal(matted["depth"], plain["depth"])


def _surface_colour_spread(meshes, eyes) -> float:
    """The largest difference between the colours that two views give one surface point (points
    the first view's centre pixels see and the second sees unoccluded)."""
    f = focal_from_fov(64, 40.0)
    k = Intrinsics(64, 64, f, f, 32, 32)
    views = []
    for eye in eyes:
        c2w = look_at_c2w(np.asarray([eye], float))[0]
        views.append((c2w, _render(meshes, c2w, k, lights="default", background="black")))
    (c0, v0), (c1, v1) = views
    d0 = v0["depth"]
    ii, jj = np.nonzero((d0 > 0) & (v0["rgba"][..., 3] == 1.0))
    x_cam = np.stack([(jj + 0.5 - 32) / f * d0[ii, jj], -(ii + 0.5 - 32) / f * d0[ii, jj], -d0[ii, jj]], -1)
    xyz = x_cam @ c0[:3, :3].T + c0[:3, 3]
    uv, z = project(xyz, c1, f, f, 32, 32)
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (u >= 0) & (u < 64) & (v >= 0) & (v < 64)
    u, v, z, ii, jj = u[ok], v[ok], z[ok], ii[ok], jj[ok]
    seen = (np.abs(v1["depth"][v, u] - z) < 0.01) & (v1["rgba"][v, u, 3] == 1.0)
    assert seen.sum() > 100
    diff = np.abs(v0["rgba"][ii[seen], jj[seen], :3] - v1["rgba"][v[seen], u[seen], :3]).max(-1)
    return float(np.percentile(diff, 99))


def test_a_glossy_surface_changes_colour_with_the_view_and_a_diffuse_one_does_not():
    """Lights are fixed in the world: a diffuse point has one colour from every view; a glossy
    one (roughness 0.15) carries a highlight that moves with the view."""
    eyes = [(0.0, -3.0, 1.5), (2.2, -2.2, 1.0)]
    assert _surface_colour_spread([_sphere()], eyes) < 0.05
    assert _surface_colour_spread([_sphere(roughness=0.15)], eyes) > 0.2


def test_the_material_flags_reach_every_mesh_and_are_checked(tmp_path):
    cfg = small_scene(tmp_path / "s", preset="sphere", views=2, size=32, opacity=0.5)
    ds = load_dataset(make_scene(cfg, progress=False), ("train",), load_depth=False)
    a = ds.splits["train"].images[..., 3]
    assert np.allclose(a[a > 0.99 * a.max()], 0.5, atol=2.0 / 255) and a.max() < 0.51
    for name, value in (("opacity", 0.0), ("opacity", 1.01), ("roughness", 1.5), ("metallic", -0.5)):
        with pytest.raises(SettingError, match=name):
            validate(MakeSceneConfig(**{name: value}))


def test_the_glossy_and_glass_presets_show_what_they_are_for(tmp_path):
    """glossy: every part is shiny; glass: a large share of the object's pixels is semi-transparent
    and the cube inside is opaque."""
    assert all(mesh_material(m)["roughness"] <= 0.3 for m in build_preset("glossy"))
    cfg = small_scene(tmp_path / "g", preset="glass", views=3, supersample=3)
    ds = load_dataset(make_scene(cfg, progress=False), ("train",), load_depth=False)
    a = ds.splits["train"].images[..., 3]
    fractional = (a > 0.05) & (a < 0.95)
    assert fractional.sum() > 0.5 * (a > 0.05).sum()
    assert (a > 0.99).sum() > 0.1 * (a > 0.05).sum()


@pytest.mark.parametrize(("preset", "field"), [("glass", "grid"), ("glossy", "sdf")])
def test_auto_trains_the_glass_preset_with_the_density_grid_and_writes_the_rule(tmp_path, preset, field):
    """``--field auto`` reads the images: semi-transparent areas take the density grid field, a
    shiny opaque scene the SDF field; config.json says which and why."""
    import json

    from nerf.train import train
    from nerf.train.config import TrainConfig

    cfg = small_scene(tmp_path / "d", preset=preset, size=32)
    data = make_scene(cfg, progress=False)
    run = tmp_path / "run"
    small = dict(res_density=16, res_color=8, coarse_res_density=8, coarse_res_color=8, occ_res=16, rays=256)
    train(TrainConfig(data=str(data), out=str(run), iters=2, val_every=0, threads=1, **small), progress=False)
    saved = json.loads((run / "config.json").read_text())
    assert saved["field"] == field
    assert saved["derived"]["field"].startswith(f"{field}: ") and "semi-transparent" in saved["derived"]["field"]


def test_a_scene_file_gives_each_object_its_material(tmp_path):
    """An object's ``opacity`` (and roughness, metallic) in a scene file reach its meshes only: a
    sphere of opacity 0.4 beside an opaque one."""
    import json

    from datagen.scene_file import load_object, read_scene_file

    scene_file = tmp_path / "scene.json"
    objects = [
        {"preset": "sphere", "translation": [-1.5, 0, 0], "opacity": 0.4, "roughness": 0.2},
        {"preset": "sphere", "translation": [1.5, 0, 0]},
    ]
    scene_file.write_text(json.dumps({"objects": objects}))
    spec = read_scene_file(scene_file)
    glass, plain = (load_object(o, scene_file) for o in spec.objects)
    assert mesh_material(glass[0]) == {"roughness": 0.2, "metallic": 0.0, "opacity": 0.4}
    assert mesh_material(plain[0]) == DIFFUSE
    cfg = small_scene(tmp_path / "d", scene=str(scene_file), views=2, supersample=3)
    a = load_dataset(make_scene(cfg, progress=False), ("train",), load_depth=False).splits["train"].images[..., 3]
    assert np.isclose(a, 0.4, atol=2.0 / 255).sum() > 50 and (a == 1.0).sum() > 50
