"""The scene of ``datagen make-scene`` in the world frame: its meshes, their instance ids, the
source -> world map and what ``scene.json`` says of where they came from.

``--mesh`` / ``--preset`` is a one-object scene; ``--scene FILE`` places several objects
(:mod:`datagen.scene_file`) and normalises them as one mesh (:mod:`datagen.scene`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.scene_config import MakeSceneConfig


@dataclass
class Geometry:
    """The scene in the world frame and where it came from."""

    meshes: list  # world-frame trimesh parts
    part_ids: list  # instance id of each part (object i of the scene -> i + 1)
    s2w: np.ndarray  # (4, 4) source (one mesh) or scene frame (a scene file) -> world
    source: dict  # scene.json "source"
    objects: list  # scene.json "objects"


def scene_geometry(cfg: MakeSceneConfig) -> Geometry:
    """The world-frame meshes of ``--scene``, or of ``--mesh`` / ``--preset`` (a one-object scene)."""
    from datagen import presets, scene

    if cfg.scene is not None:
        return _with_material(_scene_file_geometry(cfg.scene, cfg.seed), cfg)
    if cfg.mesh is not None:
        meshes = scene.load_parts(cfg.mesh)
        source = {"mesh": str(cfg.mesh), "preset": None}
    else:
        name = cfg.preset or presets.DEFAULT_PRESET
        meshes = presets.build_preset(name)
        source = {"mesh": None, "preset": name}
    _describe(source, meshes)
    s2w = scene.normalization(meshes, up=cfg.up)
    obj = {"id": 1, "mesh": source["mesh"], "preset": source["preset"], "place": "fixed"}
    world = scene.transformed(meshes, s2w)
    return _with_material(Geometry(world, [1] * len(world), s2w, source, [_object_info(obj, meshes, s2w)]), cfg)


def _with_material(geo: Geometry, cfg: MakeSceneConfig) -> Geometry:
    """``--roughness`` / ``--metallic`` / ``--opacity``, where given, replace those of every mesh's
    material (``mesh.metadata["material"]``, :func:`datagen.render.mesh_material`)."""
    from datagen.render import DIFFUSE, set_material

    set_material(geo.meshes, {k: float(getattr(cfg, k)) for k in DIFFUSE if getattr(cfg, k) is not None})
    return geo


def _describe(source: dict, meshes: list) -> dict:
    """Add the bounds and counts of ``meshes`` to ``source``."""
    from datagen import scene

    lo, hi = scene.mesh_bounds(meshes)
    source["bounds"] = [lo.tolist(), hi.tolist()]
    source["n_parts"] = len(meshes)
    source["n_vertices"] = int(sum(len(m.vertices) for m in meshes))
    source["n_faces"] = int(sum(len(m.faces) for m in meshes))
    return source


def _object_info(obj: dict, meshes: list, s2w: np.ndarray) -> dict:
    """One entry of scene.json's ``objects``: id, source, the source -> world 4x4, counts."""
    return {
        **obj,
        "source_to_world": s2w.tolist(),
        "n_parts": len(meshes),
        "n_vertices": int(sum(len(m.vertices) for m in meshes)),
        "n_faces": int(sum(len(m.faces) for m in meshes)),
    }


def _scene_file_geometry(path: str, seed: int) -> Geometry:
    """Objects of a scene file placed (:mod:`datagen.scene_file`), then normalised as one mesh."""
    from datagen import scene, scene_file

    placed = scene_file.place_objects(scene_file.read_scene_file(path), seed)
    in_scene = [m for p in placed for m in scene.transformed(p.meshes, p.source_to_scene)]
    s2w = scene.normalization(in_scene, up="z")
    world, part_ids, objects = [], [], []
    for i, p in enumerate(placed):
        o2w = s2w @ p.source_to_scene
        world += scene.transformed(p.meshes, o2w)
        part_ids += [i + 1] * len(p.meshes)
        mesh = None if p.spec.mesh is None else str(p.spec.mesh)
        obj = {"id": i + 1, "mesh": mesh, "preset": p.spec.preset, "place": p.spec.place}
        objects.append(_object_info(obj, p.meshes, o2w))
    source = _describe({"mesh": None, "preset": None, "scene": str(path)}, in_scene)
    return Geometry(world, part_ids, s2w, source, objects)
