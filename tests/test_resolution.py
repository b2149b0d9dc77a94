"""The grid resolutions read from the data (``nerf.train.resolution``): the documented grid for
stated cameras, the cap for few views, the bounds, flags that win, and the rule in config.json."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from _tiny_run import tiny_config

from nerf.train import train
from nerf.train.config import TrainConfig
from nerf.train.resolution import (
    MAX_RES,
    MIN_COLOR_RES,
    MIN_RES,
    SDF_WIDTH_END,
    color_resolution,
    fixed_resolutions,
    grid_resolution,
    pixel_footprint,
    resolve_resolutions,
    sdf_width_end,
)

BOX = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def ring(n_views: int, distance: float, focal: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(c2w, fx, fy)`` of ``n_views`` cameras at ``distance`` from the origin on a circle."""
    c2w = np.tile(np.eye(4), (n_views, 1, 1))
    t = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    c2w[:, :3, 3] = distance * np.stack([np.cos(t), np.sin(t), 0.3 * np.ones_like(t)], -1) / math.hypot(1, 0.3)
    return c2w, np.full(n_views, focal), np.full(n_views, focal)


def test_the_footprint_is_distance_over_focal_at_the_box_centre():
    c2w, fx, fy = ring(10, 4.0, 100.0)
    assert pixel_footprint(c2w, fx, fy, BOX) == pytest.approx(0.04)
    # the box's centre, not the origin; fx and fy by their geometric mean
    assert pixel_footprint(c2w, fx * 4, fy, BOX + 10.0) == pytest.approx(
        np.median(np.linalg.norm(c2w[:, :3, 3] - 10.0, axis=1)) / 200.0
    )


@pytest.mark.parametrize(
    ("n_views", "focal", "expected"),
    [
        # 100 views at distance 4, f 200: 2 / 0.02 = 100 footprints across the box, sqrt(2) x 100 -> 144
        (100, 200.0, 144),
        # f 300: 212.1 -> 216
        (100, 300.0, 216),
        # 30 views: at most 150 * sqrt(30 / (4 * 7.5)) = 150 for 7.5 rays per surface voxel
        (30, 300.0, 152),
        # 50 footprints (70.7 by the rule): the floor, 128
        (100, 100.0, MIN_RES),
        # a 1000 px camera: the upper bound
        (100, 2000.0, MAX_RES),
    ],
)
def test_the_rule_gives_the_documented_grid_for_stated_cameras(n_views, focal, expected):
    res, why = grid_resolution(*ring(n_views, 4.0, focal), BOX)
    assert res == expected and res % 8 == 0
    assert f"pixel footprint {4.0 / focal:.4g}" in why
    assert ("rays per surface voxel" in why) == (n_views == 30)


def test_the_grid_has_no_more_vertices_across_than_the_images_have_pixels():
    c2w, fx, fy = ring(100, 4.0, 250.0)  # 176.8 by the footprint
    assert grid_resolution(c2w, fx, fy, BOX)[0] == 176
    res, why = grid_resolution(c2w, fx, fy, BOX, image_px=160)
    assert res == 160 and why.endswith("capped at the images' 160 px; rounded to a multiple of 8 in [128, 256]")
    assert grid_resolution(c2w, fx, fy, BOX, image_px=400)[0] == 176  # a larger image does not raise it
    assert grid_resolution(c2w, fx, fy, BOX, image_px=64)[0] == MIN_RES  # the floor wins


def test_datagen_cameras_at_small_sizes_keep_the_128_floor(sphere_dataset):
    """datagen's unit sphere fills its frame: sqrt(2) per footprint asks for about 169 vertices
    at 128 px and 42 at its own 32 px; the floor keeps 128 (and 24 views cap it)."""
    from datagen.dataset import load_dataset

    ds = load_dataset(sphere_dataset, splits=("train",))
    f = ds.splits["train"]
    assert grid_resolution(f.c2w, f.fx, f.fy, ds.aabb, image_px=32)[0] == MIN_RES
    res, why = grid_resolution(f.c2w, f.fx * 8, f.fy * 8, ds.aabb, image_px=256)  # the cameras at 256 px
    by_pixels = float(why.split("voxels per footprint = ")[1].split(",")[0].split(";")[0])
    assert 320 <= by_pixels <= 350 and "rays per surface voxel from 24 views" in why and res < 256


def test_set_values_are_kept_and_the_other_grids_follow_the_fine_one():
    c2w, fx, fy = ring(100, 4.0, 200.0)
    cfg, derived = resolve_resolutions(TrainConfig(), c2w, fx, fy, BOX)
    assert (cfg.res_density, cfg.res_color, cfg.coarse_res_density, cfg.coarse_res_color, cfg.occ_res) == (
        144,
        72,
        72,
        36,
        144,
    )
    grids = {"res_density", "res_color", "coarse_res_density", "coarse_res_color", "occ_res"}
    assert set(derived) == grids | {"sdf_width_end"}
    assert derived["res_density"].startswith("144: box side 2")
    given, derived = resolve_resolutions(TrainConfig(res_density=96, occ_res=50), c2w, fx, fy, BOX)
    assert (given.res_density, given.res_color, given.occ_res) == (96, 48, 50)
    assert (
        "res_density" not in derived and "occ_res" not in derived and derived["res_color"] == "48: res_density 96 x 0.5"
    )
    full = fixed_resolutions(TrainConfig(), 128)
    assert full.sdf_width_end == SDF_WIDTH_END
    assert resolve_resolutions(full, c2w, fx, fy, BOX) == (full, {})


@pytest.mark.parametrize(
    ("focal", "image_px", "res_density", "expected"),
    [
        # f 200: the rule's own 144^3 grid: a fifth of a voxel
        (200.0, 0, 0, 0.2),
        # f 100 (datagen's framing at about 64 px): 70.7 by the pixels, rounded 72; the floor's
        # 128^3 is 1.78x finer: the surface keeps 0.2 of the rule's voxel, 0.356 of the floor's
        (100.0, 0, 0, 0.356),
        # the same cameras' 64 px images bound the grid the pixels ask for at 64: 0.4
        (100.0, 64, 0, 0.4),
        # a given 256^3 grid on cameras that ask for 144: as thick in world units as 0.2 of theirs
        (200.0, 0, 256, 0.356),
        # a coarser given grid is not made thinner than 0.2 of its own voxel
        (200.0, 0, 64, 0.2),
    ],
)
def test_the_sdf_surface_keeps_its_world_thickness_on_a_grid_finer_than_the_pixels(
    focal, image_px, res_density, expected
):
    c2w, fx, fy = ring(100, 4.0, focal)
    cfg, derived = resolve_resolutions(TrainConfig(res_density=res_density), c2w, fx, fy, BOX, image_px)
    assert cfg.sdf_width_end == pytest.approx(expected, abs=1e-9)
    assert derived["sdf_width_end"].startswith(f"{expected}: 0.2 voxels")
    assert ("finer than the pixels" in derived["sdf_width_end"]) == (expected > 0.2)
    res = res_density or cfg.res_density
    assert sdf_width_end(res, c2w, fx, fy, BOX, image_px)[0] == cfg.sdf_width_end
    # in world units the final surface is never thinner than 0.2 of a voxel of the pixels' grid
    free = 8 * round(min(math.sqrt(2) * 2.0 / (4.0 / focal), image_px or math.inf) / 8)
    assert cfg.sdf_width_end / res >= 0.2 / free - 1e-3 / res


@pytest.mark.parametrize(
    ("n_views", "expected"),
    [
        # f 100 at distance 4: 50 footprints across the box. 100 views put 91.3 rays' worth across
        # (50 x sqrt(100 / 30)): the colour grids keep half and a quarter of the 128^3 floor
        (100, (64, 32)),
        # 30 views: 50.0 -> 48, under the floor's 64: the fine colour grid is capped, the coarse keeps 32
        (30, (48, 32)),
        # 8 views: 25.8 -> 24 caps both colour grids
        (8, (24, 24)),
        # 2 views: 12.9, at least MIN_COLOR_RES
        (2, (MIN_COLOR_RES, MIN_COLOR_RES)),
    ],
)
def test_colour_grids_are_no_finer_than_their_rays_pin(n_views, expected):
    c2w, fx, fy = ring(n_views, 4.0, 100.0)
    cfg, derived = resolve_resolutions(TrainConfig(), c2w, fx, fy, BOX, 64)
    assert cfg.res_density == MIN_RES  # the density grid keeps its floor
    assert (cfg.res_color, cfg.coarse_res_color) == expected
    for name, value, ratio in (("res_color", expected[0], 64), ("coarse_res_color", expected[1], 32)):
        assert derived[name].startswith(f"{value}: res_density 128 x ")
        assert ("capped at" in derived[name]) == (value < ratio)
        assert color_resolution(name, 128, c2w, fx, fy, BOX, 64) == (value, derived[name].split(": ", 1)[1])
    # given grids are kept, and a given fine density grid is the one the ratios read
    kept, said = resolve_resolutions(TrainConfig(res_color=64, res_density=96), c2w, fx, fy, BOX, 64)
    assert kept.res_color == 64 and "res_color" not in said
    assert kept.coarse_res_color == min(24, max(MIN_COLOR_RES, 8 * round(50 * math.sqrt(n_views / 30) / 8)))


def test_a_given_sdf_width_is_kept(sphere_dataset):
    c2w, fx, fy = ring(100, 4.0, 100.0)
    cfg, derived = resolve_resolutions(TrainConfig(sdf_width_end=0.5), c2w, fx, fy, BOX, 64)
    assert cfg.sdf_width_end == 0.5 and "sdf_width_end" not in derived


def test_a_model_without_resolutions_says_how_to_get_them():
    from nerf.fields.model import NeRFModel

    with pytest.raises(ValueError, match="res_density 0 depends on the cameras"):
        NeRFModel(TrainConfig(field="grid"), BOX, 0.5, 4.0)


def test_the_run_records_the_rule_and_its_config_loads_back(sphere_dataset, tmp_path):
    """config.json holds the chosen values and ``derived``; ``--config RUN/config.json`` loads
    (``derived`` is a fact of the run, not a field) and gives the same grids."""
    unset = dict(res_density=0, res_color=0, coarse_res_density=0, coarse_res_color=0, occ_res=0)
    run = tmp_path / "run"
    train(tiny_config(sphere_dataset, run, iters=2, **unset), overwrite=True, progress=False)
    saved = json.loads((run / "config.json").read_text())
    assert saved["res_density"] == 128 and saved["occ_res"] == 128
    assert saved["derived"]["res_density"].startswith("128: box side")
    # its few views pin no finer colour than 24^3 (below the floor's 64 and 32)
    assert saved["res_color"] == saved["coarse_res_color"] == 24 and "capped at" in saved["derived"]["res_color"]
    # datagen's 32 px sphere asks for a 32^3 grid (its images bound it): the 128^3 floor's surface ends 4x as thick
    assert saved["sdf_width_end"] == 0.8 and saved["derived"]["sdf_width_end"].startswith(f"{saved['sdf_width_end']}: ")
    from nerf.cli import main

    again = tmp_path / "again"
    assert (
        main(["train", "--config", str(run / "config.json"), "--out", str(again), "--iters", "1", "--no-progress"]) == 0
    )
    reloaded = json.loads((again / "config.json").read_text())
    assert (reloaded["res_density"], reloaded["occ_res"]) == (128, 128) and "derived" not in reloaded
    # resumed, the run keeps its rules in config.json
    train(tiny_config(sphere_dataset, run, iters=3, **unset), resume=True, progress=False)
    assert json.loads((run / "config.json").read_text())["derived"] == saved["derived"]


@pytest.mark.parametrize("value", [-1, 1, 4 * MAX_RES + 1])
def test_a_resolution_out_of_range_is_one_error(sphere_dataset, tmp_path, value):
    from nerfkit.errors import UserError

    with pytest.raises(UserError, match=f"--res-color: must be 0 .from the data. or 2 to {4 * MAX_RES}, got {value}"):
        train(tiny_config(sphere_dataset, tmp_path / "r", iters=1, res_color=value), progress=False)


def test_an_sdf_run_narrows_to_the_width_from_the_data(sphere_dataset, tmp_path):
    """The rule's width is the one the SDF field ends its schedule at (datagen's 32 px sphere on
    the 128^3 floor: 0.8 voxel, not the 0.2 of a grid as coarse as its pixels)."""
    from nerf.train.checkpoint import load_run

    unset = dict(res_density=0, res_color=0, coarse_res_density=0, coarse_res_color=0, occ_res=0)
    run = tmp_path / "sdf"
    train(tiny_config(sphere_dataset, run, iters=3, field="sdf", sdf_width_steps=2, **unset), progress=False)
    saved = json.loads((run / "config.json").read_text())
    assert saved["res_density"] == MIN_RES and saved["sdf_width_end"] == 0.8
    fine = load_run(run).model.fine
    assert fine.schedule[1] == 0.8 and float(fine.width) == pytest.approx(0.8)
