"""End to end: every bad input through the REAL command line fails cleanly.

Each case runs the ``datagen|nerf|eval`` command line (``<module>.cli.main``, which is all that
``python -m <module>`` runs; in-process, to spare each case a fresh interpreter importing torch,
and in a real subprocess for ``SUBPROCESS_CASES``, one or more per module) and asserts: exit status 2,
the last non-empty stderr line is ``error: ...`` naming the file (or flag) and the field, no
``Traceback`` anywhere in stderr, and nothing was created or overwritten (a snapshot of the whole
case directory, inputs and intended output, with mtimes and bytes, is equal before and after).

The documented PNG conversions (grey, grey+alpha, palette, 16-bit) are checked in-process
against values computed by hand from PNGs written by an independent encoder.
"""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest
from _badinput_util import (
    TINY_TRAIN,
    assert_user_error,
    copy_tree,
    diff_snapshots,
    edit_json,
    run_cli,
    run_main,
    snapshot,
    write_png,
)
from PIL import Image

TRAIN_JSON = "transforms_train.json"


# ----------------------------------------------------------------------------- case builders
# Each builder gets the case directory ``tmp`` (a copy of the tiny dataset is at ``tmp / "ds"``)
# and returns (module, argv, needles): the needles must all appear in the one error line.


def _train(tmp, data=None, *extra):
    return ["train", "--data", data or tmp / "ds", "--out", tmp / "run", *TINY_TRAIN, *extra]


def _frames_edit(fn):
    def build(tmp):
        edit_json(tmp / "ds" / TRAIN_JSON, fn)
        return "nerf", _train(tmp)

    return build


def _set_matrix(value, i=0):
    def fn(meta):
        meta["frames"][i]["transform_matrix"] = value

    return fn


def _rot_z(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [[c, -s, 0, 0.1], [s, c, 0, 0.2], [0, 0, 1, 4.0], [0, 0, 0, 1]]


def case_malformed_json(tmp):
    (tmp / "ds" / TRAIN_JSON).write_text('{"camera_angle_x": 0.7, frames: []}')
    return "nerf", _train(tmp), [TRAIN_JSON, "not valid JSON", "line 1"]


def case_truncated_json(tmp):
    p = tmp / "ds" / TRAIN_JSON
    text = p.read_text()
    p.write_text(text[: len(text) // 2])
    return "nerf", _train(tmp), [TRAIN_JSON, "not valid JSON"]


def case_top_level_list(tmp):
    (tmp / "ds" / TRAIN_JSON).write_text("[1, 2, 3]")
    return "nerf", _train(tmp), [TRAIN_JSON, "JSON object"]


def case_missing_frames(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m.pop("frames"))
    return "nerf", _train(tmp), [TRAIN_JSON, "'frames'"]


def case_frames_not_list(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m.update(frames={"a": 1}))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames", "list"]


def case_missing_file_path(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m["frames"][2].pop("file_path"))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[2]", "'file_path'"]


def case_missing_transform_matrix(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m["frames"][1].pop("transform_matrix"))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[1]", "'transform_matrix'"]


def case_matrix_string(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, _set_matrix("identity"))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[0].transform_matrix", "4x4"]


def case_matrix_3x4(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, _set_matrix(_rot_z(30)[:3], i=3))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[3].transform_matrix", "3x4"]


def case_matrix_ragged(tmp):
    m = _rot_z(30)
    m[1] = m[1][:2]
    edit_json(tmp / "ds" / TRAIN_JSON, _set_matrix(m))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[0].transform_matrix", "4x4"]


def case_matrix_nan(tmp):
    m = _rot_z(30)
    m[0][3] = float("nan")
    edit_json(tmp / "ds" / TRAIN_JSON, _set_matrix(m, i=4))  # json writes NaN; Python reads it
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[4].transform_matrix", "NaN"]


def case_matrix_non_rigid(tmp):
    m = _rot_z(30)
    m[0] = [2.0 * v for v in m[0][:3]] + [m[0][3]]  # stretch x only
    edit_json(tmp / "ds" / TRAIN_JSON, _set_matrix(m, i=5))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[5].transform_matrix", "not rigid"]


def case_matrix_reflection(tmp):
    m = _rot_z(30)
    m[2][2] = -1.0  # det -1: a mirror, not a rotation
    edit_json(tmp / "ds" / TRAIN_JSON, _set_matrix(m))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[0].transform_matrix", "rotation"]


def case_empty_frames(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m.update(frames=[]))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames", "empty"]


def case_frame_file_missing(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m["frames"][6].update(file_path="train/r_999"))
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[6].file_path", "train/r_999", "not found"]


def case_mixed_sizes(tmp):
    Image.new("RGBA", (16, 16), (255, 0, 0, 255)).save(tmp / "ds" / "train" / "r_003.png")
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[3].file_path", "r_003.png", "16x16", "32x32"]


def case_truncated_png(tmp):
    p = tmp / "ds" / "train" / "r_002.png"
    b = p.read_bytes()
    p.write_bytes(b[: len(b) // 2])
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[2].file_path", "r_002.png", "cannot read image"]


def case_not_a_png(tmp):
    (tmp / "ds" / "train" / "r_001.png").write_bytes(b"this is not an image\n" * 10)
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[1].file_path", "r_001.png", "cannot read image"]


def case_truncated_png16(tmp):
    p = tmp / "ds" / "train" / "r_004.png"
    write_png(p, np.full((32, 32, 4), 40000, np.uint16), "RGBA")
    b = p.read_bytes()
    p.write_bytes(b[: len(b) - 40])
    return "nerf", _train(tmp), [TRAIN_JSON, "frames[4].file_path", "r_004.png", "cannot read image"]


def case_no_directory(tmp):
    return "nerf", _train(tmp, tmp / "missing"), ["missing", "does not exist"]


def case_data_is_file(tmp):
    (tmp / "afile").write_text("x")
    return "nerf", _train(tmp, tmp / "afile"), ["afile", "not a directory"]


def case_unknown_format(tmp):
    d = tmp / "weird"
    d.mkdir()
    (d / "readme.txt").write_text("not a dataset")
    (d / "images").mkdir()
    return "nerf", _train(tmp, d), ["weird", "not a known dataset format", "transforms_train.json"]


def case_bad_aabb(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m.update(aabb=[[1, 1, 1], [0, 0, 0]]))
    return "nerf", _train(tmp), [TRAIN_JSON, "aabb"]


def case_bad_near_far(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m.update(near=5.0, far=1.0))
    return "nerf", _train(tmp), [TRAIN_JSON, "near/far"]


def case_bad_focal(tmp):
    edit_json(tmp / "ds" / TRAIN_JSON, lambda m: m.update(fl_x=-3.0))
    return "nerf", _train(tmp), [TRAIN_JSON, "fl_x", "positive"]


def case_nerf_unknown_preset(tmp):
    return "nerf", _train(tmp, None, "--preset", "nope"), ["--preset", "'nope'"]


def case_datagen_unknown_preset(tmp):
    return "datagen", ["make-scene", "--preset", "nope", "--out", tmp / "out", "--quiet"], ["--preset", "'nope'"]


def case_config_unknown_key(tmp):
    (tmp / "cfg.json").write_text(json.dumps({"rays": 256, "bogus_key": 1}))
    return "nerf", _train(tmp, None, "--config", tmp / "cfg.json"), ["cfg.json", "'bogus_key'"]


def case_config_wrong_type(tmp):
    (tmp / "cfg.json").write_text(json.dumps({"rays": "many"}))
    return "nerf", _train(tmp, None, "--config", tmp / "cfg.json"), ["cfg.json", "rays", "int"]


def case_config_unknown_preset(tmp):
    (tmp / "cfg.json").write_text(json.dumps({"preset": "nope"}))
    return "nerf", _train(tmp, None, "--config", tmp / "cfg.json"), ["cfg.json", "preset", "'nope'"]


def case_config_not_json(tmp):
    (tmp / "cfg.json").write_text("rays = 3\n")
    return "nerf", _train(tmp, None, "--config", tmp / "cfg.json"), ["cfg.json", "not valid JSON"]


def case_config_missing(tmp):
    return "nerf", _train(tmp, None, "--config", tmp / "nocfg.json"), ["nocfg.json", "not found"]


def case_flag_not_a_number(tmp):
    return "nerf", _train(tmp, None, "--rays", "lots"), ["--rays", "'lots'"]


def case_unknown_flag(tmp):
    return "nerf", _train(tmp, None, "--rayz", "3"), ["--rayz"]


def case_sdf_dense_sampler(tmp):
    return (
        "nerf",
        _train(tmp, None, "--field", "sdf", "--sampler", "dense"),
        ["--sampler", "sdf", "sparse sampler only"],
    )


def _flag_case(flag, value, problem="must be positive"):
    def build(tmp):
        return "nerf", _train(tmp, None, flag, value), [flag, problem, str(value)]

    return build


def _cube_obj(lo: float, hi: float) -> str:
    """A closed cube from ``lo`` to ``hi`` on every axis, as OBJ text (trimesh's box)."""
    import trimesh

    return trimesh.creation.box(bounds=[[lo] * 3, [hi] * 3]).export(file_type="obj")


def _init_mesh_case(name, content: str | bytes | None, needles, *extra):
    """``nerf train --init-mesh TMP/name`` (no such file where ``content`` is None)."""

    def build(tmp):
        p = tmp / name
        if content is not None:
            p.write_bytes(content.encode() if isinstance(content, str) else content)
        return "nerf", _train(tmp, None, "--init-mesh", p, *extra), ["--init-mesh", name, *needles]

    return build


def _make_scene_flag_case(flag, value, *problem):
    """A ``datagen make-scene`` case: the sphere preset with ``flag value``; the error names the
    flag, ``problem`` and the value (as :func:`_flag_case` for ``nerf train``)."""

    def build(tmp):
        argv = ["make-scene", "--preset", "sphere", flag, value, "--out", tmp / "out"]
        return "datagen", argv, [flag, *problem, value]

    return build


def _mesh_case(name, content: bytes | str, needles):
    def build(tmp):
        p = tmp / name
        p.write_bytes(content.encode() if isinstance(content, str) else content)
        return (
            "datagen",
            ["make-scene", "--mesh", p, "--out", tmp / "out", "--size", "16", "--views", "2", "--quiet"],
            [name, *needles],
        )

    return build


def _glb(doc: dict) -> bytes:
    """A binary glTF with a JSON chunk only (trimesh refuses to export an empty scene)."""
    import struct

    j = json.dumps(doc).encode()
    j += b" " * (-len(j) % 4)
    body = struct.pack("<II", len(j), 0x4E4F534A) + j
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


CAMERA_ONLY_GLB = _glb(
    {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "camera", "camera": 0}],
        "cameras": [{"type": "perspective", "perspective": {"yfov": 0.8, "znear": 0.01}}],
    }
)


def case_points_only_glb(tmp):
    import trimesh

    pts = np.random.default_rng(0).random((20, 3))
    (tmp / "points.glb").write_bytes(trimesh.Scene(trimesh.PointCloud(pts)).export(file_type="glb"))
    return (
        "datagen",
        ["make-scene", "--mesh", tmp / "points.glb", "--out", tmp / "out", "--quiet"],
        ["points.glb", "no triangle faces"],
    )


def case_eval_run_no_checkpoint(tmp):
    run = tmp / "run_nockpt"
    run.mkdir()
    (run / "config.json").write_text((tmp / "src_run" / "config.json").read_text())
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "notes.txt").write_text("nothing here")
    return "eval", ["psnr", "--run", run], ["run_nockpt", "no loadable checkpoint"]


def case_eval_run_only_garbage_checkpoint(tmp):
    run = tmp / "run_garbage"
    run.mkdir()
    (run / "config.json").write_text((tmp / "src_run" / "config.json").read_text())
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "ckpt_0000005.pt").write_bytes(b"\x80garbage" * 100)
    return "eval", ["psnr", "--run", run], ["run_garbage", "no loadable checkpoint"]


def case_eval_run_missing(tmp):
    return "eval", ["psnr", "--run", tmp / "no_such_run"], ["no_such_run", "run directory"]


def case_eval_run_not_a_run(tmp):
    (tmp / "plain").mkdir()
    return "eval", ["psnr", "--run", tmp / "plain"], ["config.json", "not a run directory"]


def case_eval_incompatible_config(tmp):
    edit_json(tmp / "src_run" / "config.json", lambda c: c.update(res_density=64))
    return (
        "eval",
        ["psnr", "--run", tmp / "src_run", "--max-views", "1"],
        ["ckpt_0000005.pt", "res_density", "32", "64", "incompatible"],
    )


def case_eval_mesh_incompatible_config(tmp):
    edit_json(tmp / "src_run" / "config.json", lambda c: c.update(coarse_res_color=4))
    return "eval", ["mesh", "--run", tmp / "src_run"], ["coarse_res_color", "incompatible"]


def case_eval_run_config_bad_json(tmp):
    (tmp / "src_run" / "config.json").write_text("{")
    return "eval", ["psnr", "--run", tmp / "src_run"], ["config.json", "not valid JSON"]


def case_eval_unknown_flag(tmp):
    return "eval", ["psnr", "--run", tmp / "src_run", "--bogus"], ["--bogus"]


def case_eval_supersample_0(tmp):
    return "eval", ["psnr", "--run", tmp / "src_run", "--supersample", "0"], ["--supersample", "must be >= 1"]


def case_eval_step_neg(tmp):
    return "eval", ["psnr", "--run", tmp / "src_run", "--step", "-1"], ["--step", "must be >= 0"]


def case_eval_mesh_residual_level_neg(tmp):
    return "eval", ["mesh", "--run", tmp / "src_run", "--residual-level", "-0.1"], ["--residual-level", "must be >= 0"]


def case_eval_mesh_step_missing(tmp):
    return (
        "eval",
        ["mesh", "--run", tmp / "src_run", "--step", "3"],
        ["--step", "no checkpoint of step 3", "steps there"],
    )


def case_eval_step_in_folder_mode(tmp):
    return "eval", ["psnr", "--pred", tmp, "--gt", tmp, "--step", "5"], ["--step", "only for --run"]


def case_render_supersample_neg(tmp):
    return (
        "nerf",
        ["render", "--run", tmp / "src_run", "--out", tmp / "frames", "--supersample", "-2"],
        ["--supersample", "must be >= 1"],
    )


def case_make_scene_out_exists(tmp):
    out = tmp / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    return "datagen", ["make-scene", *_tiny_scene(), "--out", out], ["--out", "out", "already exists", "--overwrite"]


def case_make_scene_out_is_file(tmp):
    (tmp / "out").write_text("a file")
    return "datagen", ["make-scene", *_tiny_scene(), "--out", tmp / "out"], ["--out", "already exists"]


def case_train_out_nonempty(tmp):
    out = tmp / "run"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    return "nerf", _train(tmp), ["run", "not empty", "--resume", "--overwrite"]


def case_resume_incompatible(tmp):
    # resuming with a different architecture must refuse, not silently reinitialise
    return (
        "nerf",
        [
            "train",
            "--data",
            tmp / "ds",
            "--out",
            tmp / "src_run",
            *TINY_TRAIN,
            "--resume",
            "--res-density",
            "48",
            "--iters",
            "8",
        ],
        ["res_density", "incompatible"],
    )


def _tiny_scene():
    return [
        "--preset",
        "sphere",
        "--size",
        "16",
        "--views",
        "2",
        "--val-views",
        "0",
        "--test-views",
        "0",
        "--supersample",
        "1",
        "--quiet",
    ]


CASES = {
    "malformed_json": case_malformed_json,
    "truncated_json": case_truncated_json,
    "top_level_list": case_top_level_list,
    "missing_frames": case_missing_frames,
    "frames_not_list": case_frames_not_list,
    "missing_file_path": case_missing_file_path,
    "missing_transform_matrix": case_missing_transform_matrix,
    "matrix_string": case_matrix_string,
    "matrix_3x4": case_matrix_3x4,
    "matrix_ragged": case_matrix_ragged,
    "matrix_nan": case_matrix_nan,
    "matrix_non_rigid": case_matrix_non_rigid,
    "matrix_reflection": case_matrix_reflection,
    "empty_frames": case_empty_frames,
    "frame_file_missing": case_frame_file_missing,
    "mixed_sizes": case_mixed_sizes,
    "truncated_png": case_truncated_png,
    "not_a_png": case_not_a_png,
    "truncated_png16": case_truncated_png16,
    "no_directory": case_no_directory,
    "data_is_file": case_data_is_file,
    "unknown_format": case_unknown_format,
    "bad_aabb": case_bad_aabb,
    "bad_near_far": case_bad_near_far,
    "bad_focal": case_bad_focal,
    "nerf_unknown_preset": case_nerf_unknown_preset,
    "datagen_unknown_preset": case_datagen_unknown_preset,
    "config_unknown_key": case_config_unknown_key,
    "config_wrong_type": case_config_wrong_type,
    "config_unknown_preset": case_config_unknown_preset,
    "config_not_json": case_config_not_json,
    "config_missing": case_config_missing,
    "flag_not_a_number": case_flag_not_a_number,
    "unknown_flag": case_unknown_flag,
    "rays_0": _flag_case("--rays", 0),
    "rays_neg": _flag_case("--rays", -5),
    "iters_neg": _flag_case("--iters", -1, "must be >= 0"),
    "sdf_width_end_neg": _flag_case("--sdf-width-end", -0.1),
    "sdf_width_start_neg": _flag_case("--sdf-width-start", -1.0),
    "sdf_dense_sampler": case_sdf_dense_sampler,
    "init_mesh_missing": _init_mesh_case("none.ply", None, ["not found"]),
    "init_mesh_garbage": _init_mesh_case("junk.ply", b"\x00\x01garbage" * 20, ["cannot load"]),
    "init_mesh_outside_the_box": _init_mesh_case("far.obj", _cube_obj(50.0, 51.0), ["no vertex", "world frame"]),
    "init_mesh_grid_field": _init_mesh_case("cube.obj", _cube_obj(-0.3, 0.3), ["sdf field", "grid"], "--field", "grid"),
    "make_scene_size_0": _make_scene_flag_case("--size", "0", "positive"),
    "make_scene_views_neg": _make_scene_flag_case("--views", "-1", "positive"),
    "make_scene_val_views_neg": _make_scene_flag_case("--val-views", "-2"),
    "make_scene_opacity_0": _make_scene_flag_case("--opacity", "0", "(0, 1]"),
    "make_scene_roughness_over_1": _make_scene_flag_case("--roughness", "1.5", "[0, 1]"),
    "mesh_empty": _mesh_case("empty.obj", b"", ["empty"]),
    "mesh_nan_vertex": _mesh_case(
        "nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n", ["vertices", "NaN"]
    ),
    "mesh_face_out_of_range_obj": _mesh_case(
        "oor.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", ["faces", "out of range"]
    ),
    "mesh_face_out_of_range_ply": _mesh_case(
        "oor.ply",
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
        ["faces", "out of range"],
    ),
    "mesh_camera_only_glb": _mesh_case("camera.glb", CAMERA_ONLY_GLB, ["no geometry"]),
    "mesh_points_only_glb": case_points_only_glb,
    "mesh_unknown_ext": _mesh_case("mesh.xyz", "1 2 3\n", ["unsupported mesh format"]),
    "mesh_garbage_ply": _mesh_case("junk.ply", b"\x00\x01garbage" * 20, ["cannot read mesh"]),
    "eval_run_no_checkpoint": case_eval_run_no_checkpoint,
    "eval_run_only_garbage_checkpoint": case_eval_run_only_garbage_checkpoint,
    "eval_run_missing": case_eval_run_missing,
    "eval_run_not_a_run": case_eval_run_not_a_run,
    "eval_incompatible_config": case_eval_incompatible_config,
    "eval_mesh_incompatible_config": case_eval_mesh_incompatible_config,
    "eval_run_config_bad_json": case_eval_run_config_bad_json,
    "eval_unknown_flag": case_eval_unknown_flag,
    "eval_supersample_0": case_eval_supersample_0,
    "eval_step_neg": case_eval_step_neg,
    "eval_mesh_residual_level_neg": case_eval_mesh_residual_level_neg,
    "eval_step_in_folder_mode": case_eval_step_in_folder_mode,
    "eval_mesh_step_missing": case_eval_mesh_step_missing,
    "render_supersample_neg": case_render_supersample_neg,
    "make_scene_out_exists": case_make_scene_out_exists,
    "make_scene_out_is_file": case_make_scene_out_is_file,
    "train_out_nonempty": case_train_out_nonempty,
    "resume_incompatible": case_resume_incompatible,
}


# Variants of the cases above: run with ``-m stress`` to keep the default slice short.
STRESS_CASES = {
    "top_level_list",
    "frames_not_list",
    "matrix_ragged",
    "matrix_reflection",
    "not_a_png",
    "truncated_png16",
    "data_is_file",
    "bad_aabb",
    "bad_near_far",
    "bad_focal",
    "config_not_json",
    "config_missing",
    "flag_not_a_number",
    "unknown_flag",
    "rays_neg",
    "iters_neg",
    "make_scene_val_views_neg",
    "mesh_face_out_of_range_ply",
    "mesh_points_only_glb",
    "mesh_unknown_ext",
    "mesh_garbage_ply",
    "eval_run_only_garbage_checkpoint",
    "eval_run_missing",
    "eval_run_not_a_run",
    "eval_mesh_incompatible_config",
    "eval_run_config_bad_json",
    "eval_step_in_folder_mode",
    "eval_mesh_step_missing",
    "eval_unknown_flag",
    "make_scene_out_is_file",
    "config_unknown_preset",
    "resume_incompatible",
}
assert STRESS_CASES <= set(CASES)
# the cases run through ``python -m`` in a child process (the exit status of the interpreter
# itself); every other case calls the same ``main`` in this process
SUBPROCESS_CASES = {"matrix_nan", "truncated_png", "mesh_empty", "eval_run_no_checkpoint", "unknown_flag"}
assert SUBPROCESS_CASES <= set(CASES)
# the cases that read or edit the trained run (TMP/src_run)
NEEDS_RUN = {n for n, case in CASES.items() if "src_run" in inspect.getsource(case)}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.stress) if n in STRESS_CASES else n for n in CASES])
def test_bad_input_fails_cleanly(name, cli_dataset, tmp_path, request):
    copy_tree(cli_dataset, tmp_path / "ds")
    if name in NEEDS_RUN:  # the 13 MB run is copied (and hashed twice) only where a case uses it
        copy_tree(request.getfixturevalue("cli_run"), tmp_path / "src_run")
    module, argv, needles = CASES[name](tmp_path)
    before = snapshot(tmp_path)
    proc = (run_cli if name in SUBPROCESS_CASES else run_main)(module, *argv)
    assert_user_error(proc, *needles)
    changes = diff_snapshots(before, snapshot(tmp_path))
    assert not changes, f"{module} {' '.join(map(str, argv))} changed files: {changes}"


def test_debug_flag_shows_the_traceback(cli_dataset, tmp_path):
    """The counterpart of the contract: ``--debug`` is the only way to get a traceback."""
    edit = copy_tree(cli_dataset, tmp_path / "ds")
    edit_json(edit / TRAIN_JSON, lambda m: m.pop("frames"))
    proc = run_cli("nerf", *_train(tmp_path), "--debug")
    assert proc.returncode == 2
    assert "Traceback" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("error: ")


# ----------------------------------------------------------------------------- PNG conversions


def _expected(px: np.ndarray, mode: str, peak: float) -> np.ndarray:
    f = px.astype(np.float64) / peak
    one = np.ones(px.shape[:2] + (1,))
    if mode == "L":
        return np.concatenate([f[..., None]] * 3 + [one], -1)
    if mode == "LA":
        return np.concatenate([f[..., :1]] * 3 + [f[..., 1:]], -1)
    if mode == "RGB":
        return np.concatenate([f, one], -1)
    return f


PNG_MODES = [(m, bits, flt) for m in ("L", "LA", "RGB", "RGBA") for bits in (8, 16) for flt in ((0,), (0, 1, 2, 3, 4))]


@pytest.mark.parametrize(
    "mode,bits,filters", PNG_MODES, ids=[f"{m}{b}-f{''.join(map(str, f))}" for m, b, f in PNG_MODES]
)
def test_png_modes_are_converted(mode, bits, filters, cli_dataset, tmp_path):
    """Grey is replicated to RGB, a missing alpha is 1, 16-bit is divided by 65535 (not 255)."""
    from datagen.dataset import load_dataset

    ds = copy_tree(cli_dataset, tmp_path / "ds")
    rng = np.random.default_rng(bits * 10 + len(mode))
    peak = 65535 if bits == 16 else 255
    c = {"L": 0, "LA": 2, "RGB": 3, "RGBA": 4}[mode]
    px = rng.integers(0, peak + 1, (32, 32) if c == 0 else (32, 32, c))
    px[0, 0] = peak  # full range, so a wrong divisor shows
    px = px.astype(np.uint16 if bits == 16 else np.uint8)
    write_png(ds / "train" / "r_001.png", px, mode, filters=filters)
    got = load_dataset(ds, splits=("train",), load_depth=False).splits["train"].images[1]
    assert got.dtype == np.float32 and got.shape == (32, 32, 4)
    np.testing.assert_allclose(got, _expected(px, mode, peak), rtol=0, atol=1e-6)


def test_png16_grey_dark_is_divided_by_65535(cli_dataset, tmp_path):
    """A 16-bit grey image whose values all happen to be <= 255 is still 16-bit."""
    from datagen.dataset import load_dataset

    ds = copy_tree(cli_dataset, tmp_path / "ds")
    px = np.random.default_rng(3).integers(0, 256, (32, 32)).astype(np.uint16)
    write_png(ds / "train" / "r_000.png", px, "L")
    got = load_dataset(ds, splits=("train",), load_depth=False).splits["train"].images[0]
    np.testing.assert_allclose(got, _expected(px, "L", 65535.0), rtol=0, atol=1e-6)


@pytest.mark.parametrize("with_trns", [False, True])
def test_png_palette_is_converted(with_trns, cli_dataset, tmp_path):
    from datagen.dataset import load_dataset

    ds = copy_tree(cli_dataset, tmp_path / "ds")
    rng = np.random.default_rng(7)
    pal = rng.integers(0, 256, (16, 3)).astype(np.uint8)
    trns = rng.integers(0, 256, 16).astype(np.uint8) if with_trns else None
    idx = rng.integers(0, 16, (32, 32)).astype(np.uint8)
    write_png(ds / "train" / "r_002.png", idx, "P", palette=pal, trns=trns)
    got = load_dataset(ds, splits=("train",), load_depth=False).splits["train"].images[2]
    alpha = trns[idx] / 255.0 if with_trns else np.ones((32, 32))
    want = np.concatenate([pal[idx] / 255.0, alpha[..., None]], -1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_png16_interlaced_is_converted(tmp_path):
    """Adam7-interlaced 16-bit RGBA, built pass by pass by hand."""
    import struct
    import zlib

    from datagen.dataset import read_image

    rng = np.random.default_rng(11)
    h, w = 11, 13
    px = rng.integers(0, 65536, (h, w, 4)).astype(np.uint16)
    data = b""
    for x0, y0, dx, dy in (
        (0, 0, 8, 8),
        (4, 0, 8, 8),
        (0, 4, 4, 8),
        (2, 0, 4, 4),
        (0, 2, 2, 4),
        (1, 0, 2, 2),
        (0, 1, 1, 2),
    ):
        sub = px[y0::dy, x0::dx]
        if sub.size == 0:
            continue
        for row in sub:
            data += b"\x00" + row.astype(">u2").tobytes()

    def chunk(k, d):
        return struct.pack(">I", len(d)) + k + d + struct.pack(">I", zlib.crc32(k + d))

    png = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 6, 0, 0, 1))
        + chunk(b"IDAT", zlib.compress(data))
        + chunk(b"IEND", b"")
    )
    (tmp_path / "i.png").write_bytes(png)
    got = read_image(tmp_path / "i.png", "i.png")
    np.testing.assert_allclose(got, px / 65535.0, rtol=0, atol=1e-6)
