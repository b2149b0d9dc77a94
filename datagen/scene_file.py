"""The scene file of ``datagen make-scene --scene FILE``: several objects placed in one frame.

Schema (a JSON object; relative paths are relative to the file; unknown keys are errors)::

    {"objects": [OBJECT, ...],   non-empty; object i (in file order) has instance id i + 1
     "ground": false,            optional: "random" objects rest on the ground plane
     "extent": 2.0}              optional, > 0: half side of the cube "random" centres are drawn in

    OBJECT: exactly one of "mesh" (a file) and "preset" (a built-in scene), and optionally
      "up": "z" | "y"            the mesh axis that points up (default "z")
      "scale": > 0               default 1
      "rotation_deg": [rx, ry, rz]  extrinsic XYZ: about the scene's x, then y, then z axis
      "translation": [x, y, z]   default [0, 0, 0]; not with "place": "random"
      "place": "fixed" | "random"   default "fixed"
      "roughness", "metallic": 0-1  the object's material (default: its own, else 0.9 and 0)
      "opacity": (0, 1]          below 1 the object is semi-transparent (docs/datasets.md)

Frames: each object is first normalised on its own (:func:`datagen.scene.normalization`: up
axis to +z, centred on its bounding box, largest side spanning [-1, 1]), then scaled, rotated
about its centre and translated into the *scene* frame: ``x_scene = t + R @ (scale * x_norm)``.
``make-scene`` then normalises the whole scene into the world box as it does one mesh.

Random placement (:func:`place_objects`): in file order, each ``random`` object's centre is drawn
uniformly in the cube ``[-extent, extent]^3`` (a ``numpy`` generator seeded by ``--seed``) until
its bounding sphere (about its centre, radius ``scale * max |x_norm|``) overlaps the sphere of no
fixed object and of no random object placed before it; after ``MAX_TRIES`` draws it is an
error. With ``"ground": true`` only x and y are drawn and z puts the object's lowest point on
the ground plane: z = the lowest point of the fixed objects (0 when there are none). The ground
is a placement rule only: no plane is rendered or written to the ground-truth mesh.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.render import DIFFUSE
from datagen.scene import UP_AXES
from nerfkit.errors import UserError

MATERIAL_KEYS = tuple(DIFFUSE)  # roughness, metallic, opacity: the keys of a mesh's material
OBJECT_KEYS = ("mesh", "preset", "up", "scale", "rotation_deg", "translation", "place", *MATERIAL_KEYS)
TOP_KEYS = ("objects", "ground", "extent")
PLACE_CHOICES = ("fixed", "random")
UP_CHOICES = UP_AXES
DEFAULT_EXTENT = 2.0
MAX_TRIES = 1000


class SceneFileError(UserError, ValueError):
    """A scene file that cannot be read or does not follow the schema (names file and field)."""


@dataclass
class ObjectSpec:
    """One entry of ``objects``; ``mesh`` is resolved against the scene file's folder."""

    index: int
    mesh: Path | None = None
    preset: str | None = None
    up: str = "z"
    scale: float = 1.0
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    place: str = "fixed"
    material: dict = dataclasses.field(default_factory=dict)  # roughness / metallic / opacity given in the file

    @property
    def field(self) -> str:
        return f"objects[{self.index}]"


@dataclass
class SceneSpec:
    path: Path
    objects: list[ObjectSpec]
    ground: bool = False
    extent: float = DEFAULT_EXTENT


@dataclass
class PlacedObject:
    """An object in the scene frame: its source-frame meshes and the 4x4 ``source_to_scene``."""

    spec: ObjectSpec
    meshes: list
    source_to_scene: np.ndarray  # (4, 4) similarity
    radius: float  # bounding-sphere radius about the centre, scene units

    @property
    def centre(self) -> np.ndarray:
        return self.source_to_scene[:3, 3]


def read_scene_file(path: str | Path) -> SceneSpec:
    """Parse and check a scene file (see the module docstring); errors name the file and field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise SceneFileError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFileError(f"{path}: cannot read ({e.__class__.__name__})") from None
    except json.JSONDecodeError as e:
        raise SceneFileError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None
    if not isinstance(data, dict):
        raise SceneFileError(f"{path}: top level: expected a JSON object")
    _no_unknown(data, TOP_KEYS, path, "")
    objects = data.get("objects")
    if not isinstance(objects, list) or not objects:
        raise SceneFileError(f"{path}: objects: expected a non-empty list of objects")
    ground = data.get("ground", False)
    if not isinstance(ground, bool):
        raise SceneFileError(f"{path}: ground: expected true or false, got {ground!r}")
    extent = _number(data.get("extent", DEFAULT_EXTENT), path, "extent", positive=True)
    specs = [_parse_object(item, i, path) for i, item in enumerate(objects)]
    return SceneSpec(path=path, objects=specs, ground=ground, extent=extent)


def _no_unknown(d: dict, known: tuple[str, ...], path: Path, where: str) -> None:
    for key in d:
        if key not in known:
            raise SceneFileError(f"{path}: {where}{key}: unknown key (valid: {', '.join(known)})")


def _number(v, path: Path, field: str, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SceneFileError(f"{path}: {field}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise SceneFileError(f"{path}: {field}: must be positive, got {v!r}")
    return float(v)


def _vector(v, path: Path, field: str) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise SceneFileError(f"{path}: {field}: expected a list of 3 numbers, got {v!r}")
    x, y, z = (_number(c, path, field) for c in v)
    return x, y, z


def _parse_object(item, i: int, path: Path) -> ObjectSpec:
    from datagen.presets import PRESETS

    where = f"objects[{i}]"
    if not isinstance(item, dict):
        raise SceneFileError(f"{path}: {where}: expected a JSON object")
    _no_unknown(item, OBJECT_KEYS, path, f"{where}.")
    if ("mesh" in item) == ("preset" in item):
        raise SceneFileError(f"{path}: {where}: give exactly one of mesh and preset")
    spec = ObjectSpec(index=i)
    if "mesh" in item:
        if not isinstance(item["mesh"], str) or not item["mesh"].strip():
            raise SceneFileError(f"{path}: {where}.mesh: expected a file name, got {item['mesh']!r}")
        spec.mesh = path.parent / item["mesh"]
    else:
        if item["preset"] not in PRESETS:
            valid = ", ".join(PRESETS)
            raise SceneFileError(f"{path}: {where}.preset: unknown preset {item['preset']!r} (valid: {valid})")
        spec.preset = item["preset"]
    for key, choices in (("up", UP_CHOICES), ("place", PLACE_CHOICES)):
        if key in item:
            if item[key] not in choices:
                raise SceneFileError(f"{path}: {where}.{key}: expected one of {', '.join(choices)}, got {item[key]!r}")
            setattr(spec, key, item[key])
    if "scale" in item:
        spec.scale = _number(item["scale"], path, f"{where}.scale", positive=True)
    if "rotation_deg" in item:
        spec.rotation_deg = _vector(item["rotation_deg"], path, f"{where}.rotation_deg")
    if "translation" in item:
        if spec.place == "random":
            raise SceneFileError(f'{path}: {where}.translation: not with "place": "random" (it is drawn)')
        spec.translation = _vector(item["translation"], path, f"{where}.translation")
    spec.material = _material(item, path, where)
    return spec


def _material(item: dict, path: Path, where: str) -> dict:
    """The object's ``roughness`` / ``metallic`` (in [0, 1]) and ``opacity`` (in (0, 1]) given."""
    from datagen.render import material_problem

    material = {}
    for key in (k for k in MATERIAL_KEYS if k in item):
        value = _number(item[key], path, f"{where}.{key}")
        problem = material_problem(key, value)
        if problem:
            raise SceneFileError(f"{path}: {where}.{key}: {problem}")
        material[key] = value
    return material


def rotation_xyz(angles_deg) -> np.ndarray:
    """Extrinsic XYZ rotation: about x by ``rx``, then y by ``ry``, then z by ``rz`` (degrees).

    Returns ``(3, 3) float64`` ``Rz @ Ry @ Rx`` (right-handed, counter-clockwise looking down
    each axis towards the origin).
    """
    rx, ry, rz = (math.radians(float(a)) for a in angles_deg)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    r_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return r_z @ r_y @ r_x


def load_object(spec: ObjectSpec, path: Path) -> list:
    """The source-frame meshes of one object; a bad mesh file is a :class:`SceneFileError`."""
    from datagen import presets, scene
    from datagen.render import set_material

    if spec.preset is not None:
        meshes = presets.build_preset(spec.preset)
    else:
        try:
            meshes = scene.load_parts(spec.mesh)
        except UserError as e:
            raise SceneFileError(f"{path}: {spec.field}.mesh: cannot load mesh ({e})") from None
    set_material(meshes, spec.material)  # over the preset's own material, key by key
    return meshes


def _local(spec: ObjectSpec, meshes: list) -> tuple[np.ndarray, float, float]:
    """``(4, 4)`` source -> scene map without translation, the bounding radius and lowest z."""
    from datagen import scene

    m = np.diag([spec.scale, spec.scale, spec.scale, 1.0])
    m[:3, :3] = rotation_xyz(spec.rotation_deg) @ m[:3, :3]
    m = m @ scene.normalization(meshes, up=spec.up)
    verts = np.concatenate([np.asarray(x.vertices, np.float64) for x in meshes])
    xyz = verts @ m[:3, :3].T + m[:3, 3]
    return m, float(np.max(np.linalg.norm(xyz, axis=1))), float(xyz[:, 2].min())


def place_objects(spec: SceneSpec, seed: int) -> list[PlacedObject]:
    """Load every object and place it in the scene frame (see the module docstring).

    Returns one :class:`PlacedObject` per entry of ``objects``, in file order. Raises
    :class:`SceneFileError` naming ``objects[i].mesh`` (a file that does not load) or
    ``objects[i].place`` (no free position after ``MAX_TRIES`` draws).
    """
    rng = np.random.default_rng(seed)
    local = []
    for o in spec.objects:
        meshes = load_object(o, spec.path)
        local.append((o, meshes, *_local(o, meshes)))
    fixed = [(np.asarray(o.translation), r) for o, _, _, r, _ in local if o.place == "fixed"]
    lows = [o.translation[2] + low for o, _, _, _, low in local if o.place == "fixed"]
    ground_z = min(lows) if lows else 0.0
    taken = list(fixed)
    placed = []
    for o, meshes, m, r, low in local:
        t = np.asarray(o.translation, np.float64)
        if o.place == "random":
            t = _free_position(rng, spec, o, r, low, ground_z, taken)
            taken.append((t, r))
        m = m.copy()
        m[:3, 3] += t
        placed.append(PlacedObject(spec=o, meshes=meshes, source_to_scene=m, radius=r))
    return placed


def _free_position(rng, spec: SceneSpec, o: ObjectSpec, r: float, low: float, ground_z: float, taken) -> np.ndarray:
    """A centre whose sphere of radius ``r`` misses every sphere in ``taken`` ((centre, radius))."""
    for _ in range(MAX_TRIES):
        t = rng.uniform(-spec.extent, spec.extent, 3)
        if spec.ground:
            t[2] = ground_z - low
        if all(np.linalg.norm(t - c) >= r + rc for c, rc in taken):
            return t
    raise SceneFileError(
        f"{spec.path}: {o.field}.place: no free position found for it after {MAX_TRIES} tries "
        f"(its bounding sphere has radius {r:.3g}; random centres lie in [-{spec.extent:g}, {spec.extent:g}]^3)"
    )
