"""Render a posed NeRF-synthetic-style dataset from a mesh, a preset or a scene file (``datagen make-scene``).

Layers: this module is the library's entry point, :func:`make_scene`, and the public names of
the modules it calls (one per role):

- :mod:`datagen.scene_config`   :class:`MakeSceneConfig` (the parameter object; its fields are
  also the command's ``--flags``) and :func:`validate`, which raises a
  :class:`~datagen.settings.SettingError` naming the config field
- :mod:`datagen.geometry`       the scene's world-frame meshes (one mesh, a preset, a scene file)
- :mod:`datagen.camera_plan`    intrinsics, framing and the splits' camera poses
- :mod:`datagen.render_splits`  rendering the views (here or in worker processes), the transforms JSONs
- :mod:`datagen.scene_json`     the contents of ``scene.json``
- :mod:`datagen.output`         the atomic output folder

The command layer (:mod:`datagen.cli`) parses the flags, turns a ``SettingError`` into the
one-line error of the flag, and prints the summary line. The output folder follows
:mod:`datagen.dataset` and is written atomically (:func:`datagen.output.written_atomically`): an
existing ``--out`` is left untouched on any error. The same config (seed included) gives
byte-identical files.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from datagen import dataset, scene
from datagen.camera_plan import CameraPlan, framing_fov, intrinsics, plan_cameras
from datagen.geometry import Geometry, scene_geometry
from datagen.output import check_out, written_atomically
from datagen.render_splits import render_splits
from datagen.scene_config import MakeSceneConfig, image_size, parse_outputs, validate
from datagen.scene_json import scene_info
from datagen.settings import SettingError

__all__ = [
    "CameraPlan",
    "Geometry",
    "MakeSceneConfig",
    "SettingError",
    "describe_throughput",
    "framing_fov",
    "image_size",
    "intrinsics",
    "make_scene",
    "parse_outputs",
    "plan_cameras",
    "validate",
]


def make_scene(cfg: MakeSceneConfig, progress: bool = True, stats: dict | None = None) -> Path:
    """Generate the dataset described by ``cfg``; returns the output folder.

    Parameters
    ----------
    cfg : MakeSceneConfig
    progress : bool
        Show a tqdm progress bar on stderr while rendering.
    stats : dict or None
        If given, filled with ``views`` (rendered), ``render_s`` and ``total_s``.

    Raises
    ------
    SettingError
        Invalid settings (naming the config field; ``datagen make-scene`` names the flag).
    UserError
        Bad mesh files (:class:`MeshError`, naming the
        file), an existing ``--out`` without ``--overwrite``, or no OpenGL context.
    """
    t_start = time.perf_counter()
    validate(cfg)
    out = Path(cfg.out)
    check_out(out, cfg.overwrite)
    outputs = parse_outputs(cfg.outputs)
    geo = scene_geometry(cfg)
    plan = plan_cameras(cfg, geo.meshes)
    with written_atomically(out, cfg.overwrite) as tmp:
        scene.export_parts(geo.meshes, tmp / "mesh.ply")
        t_render = time.perf_counter()
        render_splits(cfg, geo, plan, outputs, tmp, progress)
        render_s = time.perf_counter() - t_render
        dataset.write_json(tmp / "scene.json", scene_info(cfg, plan, geo, outputs))
    if stats is not None:
        stats.update(views=plan.n_views, render_s=render_s, total_s=time.perf_counter() - t_start)
    return out


def describe_throughput(stats: dict) -> str:
    """One line: views rendered, seconds and views/s."""
    v, t = stats["views"], stats["render_s"]
    rate = v / t if t > 0 else math.inf
    return f"rendered {v} views in {t:.2f} s ({rate:.1f} views/s); total {stats['total_s']:.2f} s"
