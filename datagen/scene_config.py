"""The settings of ``datagen make-scene``: :class:`MakeSceneConfig` and its validation.

:class:`MakeSceneConfig` is the parameter object of :func:`datagen.make_scene.make_scene`
(``make-scenes``' Ray tasks make one per manifest line); its fields are also the command's
``--flags``. :func:`validate` raises :class:`~datagen.settings.SettingError` (a ``ValueError``)
naming the config field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from datagen.cameras import PATHS, SAMPLINGS
from datagen.dataset import BACKGROUNDS, OUTPUTS
from datagen.render import LIGHTS
from datagen.scene import UP_AXES
from datagen.settings import SettingError, check_choice, check_folder_name
from nerfkit.config import config_field

__all__ = [
    "BACKGROUND_CHOICES",
    "LIGHT_CHOICES",
    "OUTPUT_CHOICES",
    "PATH_CHOICES",
    "SAMPLING_CHOICES",
    "SCENE_JSON_LEFT_OUT",
    "UP_CHOICES",
    "WHERE_FIELDS",
    "MakeSceneConfig",
    "image_size",
    "parse_outputs",
    "validate",
]

OUTPUT_CHOICES = OUTPUTS
BACKGROUND_CHOICES = BACKGROUNDS  # what scene.json's "background" may say
LIGHT_CHOICES = LIGHTS
SAMPLING_CHOICES = SAMPLINGS
PATH_CHOICES = ("none", *PATHS)
UP_CHOICES = UP_AXES


@dataclass
class MakeSceneConfig:
    """Settings of one generated scene; every field is also a ``--flag``."""

    mesh: str | None = config_field(None, "mesh file (OBJ+MTL, PLY, STL, OFF, GLB/GLTF); leave out to use --preset")
    preset: str | None = config_field(None, "built-in scene (see `datagen list-presets`); 'primitives' when no --mesh")
    scene: str | None = config_field(
        None, "scene file of several objects (JSON, docs/scenes.md); instead of --mesh / --preset"
    )
    out: str = config_field("out/scene", "output dataset folder")
    views: int = config_field(100, "number of training views")
    val_views: int = config_field(10, "number of validation views")
    test_views: int = config_field(20, "number of test views")
    size: int = config_field(128, "image width and height in pixels")
    width: int | None = config_field(None, "image width in pixels; leave out for --size")
    height: int | None = config_field(None, "image height in pixels; leave out for --size")
    fov: float = config_field(40.0, "horizontal field of view in degrees")
    fov_y: float = config_field(0.0, "vertical field of view in degrees; 0 = square pixels (fl_y = fl_x)")
    focal: float = config_field(
        0.0, "focal length in pixels (fl_x = fl_y); 0 = from --fov; overrides --fov and --fov-y"
    )
    cx: float = config_field(0.0, "principal point: offset in pixels from the image centre, to the right")
    cy: float = config_field(0.0, "principal point: offset in pixels from the image centre, downwards")
    supersample: int = config_field(3, "subsamples per pixel side (anti-aliasing; alpha = subsample coverage)")
    background: str = config_field(
        "white",
        "RGB stored where alpha is 0 and the colour trainers should composite onto: "
        "white|black|transparent (transparent: RGB 0, no preferred colour); the PNG is "
        "RGBA with straight alpha in every case",
    )
    hemisphere: bool = config_field(False, "cameras on the upper (z > 0) hemisphere only")
    sampling: str = config_field("fibonacci", "view directions: fibonacci (spread evenly) or random (uniform)")
    jitter: float = config_field(0.25, "random displacement of Fibonacci directions, as a fraction of their spacing")
    radius: float = config_field(
        0.0, "camera distance from the origin; 0 = chosen from --fov so the object fills about 90%% of the frame"
    )
    up: str = config_field("z", "mesh axis that points up: z or y")
    seed: int = config_field(0, "seed of the camera sampling")
    outputs: str = config_field(
        "rgb,depth", "comma-separated outputs: rgb (required), depth, normal, instance (object ids)"
    )
    pose_noise_deg: float = config_field(
        0.0,
        "std (degrees) of a rotation of each training camera about a random axis; the "
        "transforms hold the perturbed poses, transform_matrix_true the rendered ones",
    )
    pose_noise_frac: float = config_field(
        0.0, "std of each training camera's centre displacement, as a fraction of its distance"
    )
    lights: str = config_field(
        "default",
        "world-fixed lights: default (ambient + 3 directional), single (ambient + 1), "
        "flat (unlit colours and textures)",
    )
    ambient: float = config_field(0.35, "ambient light intensity (default and single lights)")
    roughness: float | None = config_field(
        None, "PBR roughness of every mesh, 0-1 (low: sharp specular highlights); leave out for the mesh's (0.9)"
    )
    metallic: float | None = config_field(None, "PBR metalness of every mesh, 0-1; leave out for the mesh's (0)")
    opacity: float | None = config_field(
        None,
        "opacity of every mesh, in (0, 1]: below 1 the meshes are blended over what lies behind them and "
        "alpha is measured by difference matting (2 renders a view); leave out for the mesh's (1)",
    )
    path: str = config_field("none", "also render a smooth camera path to transforms_path.json: none|orbit|spiral")
    path_views: int = config_field(60, "number of views on --path")
    overwrite: bool = config_field(False, "replace an existing --out (only once the new dataset is complete)")
    workers: int = config_field(
        1,
        "processes that render the views, each with its own OSMesa context; same files "
        "as 1. Pays only with idle cores and 50+ views (1.35x for 80 views at 128 px on 2 idle "
        "cores; no gain on a busy machine: bench/results/scaleout.md); 1 = in this process",
    )


WHERE_FIELDS = ("out", "overwrite")
"""Fields that say where and whether to write, not what: ``make-scenes`` sets them for every line."""
SCENE_JSON_LEFT_OUT = (*WHERE_FIELDS, "workers")
"""Fields left out of ``scene.json``'s settings: the same scene elsewhere (or with other
``--workers``) gives identical files."""


def parse_outputs(text: str) -> tuple[str, ...]:
    """``"rgb,depth"`` -> ``("rgb", "depth")``; unknown names or no rgb are a :class:`SettingError`."""
    items = [s.strip().lower() for s in str(text).split(",") if s.strip()]
    bad = [s for s in items if s not in OUTPUT_CHOICES]
    if bad:
        raise SettingError("outputs", f"unknown output {bad[0]!r} (valid: {', '.join(OUTPUT_CHOICES)})")
    if "rgb" not in items:
        raise SettingError("outputs", "must include rgb (the dataset's images)")
    return tuple(s for s in OUTPUT_CHOICES if s in items)


def validate(cfg: MakeSceneConfig) -> None:
    """Raise a :class:`SettingError` naming the config field for any invalid setting."""
    from datagen.presets import PRESETS
    from datagen.render import DIFFUSE, material_problem

    def positive(name, value):
        if isinstance(value, bool) or not value > 0:
            raise SettingError(name, f"must be positive, got {value}")

    def non_negative(name, value):
        if not value >= 0:
            raise SettingError(name, f"must be >= 0, got {value}")

    for one, other in (("mesh", "preset"), ("scene", "mesh"), ("scene", "preset")):
        if getattr(cfg, one) is not None and getattr(cfg, other) is not None:
            raise SettingError((one, other), "give one of them, not both")
    if cfg.preset is not None:
        check_choice("preset", cfg.preset, tuple(PRESETS))
    for name in ("views", "size", "supersample", "workers"):
        positive(name, getattr(cfg, name))
    for name in ("val_views", "test_views", "ambient", "jitter", "radius"):
        non_negative(name, getattr(cfg, name))
    for name in ("pose_noise_deg", "pose_noise_frac"):
        non_negative(name, getattr(cfg, name))
    for name in DIFFUSE:  # roughness, metallic, opacity
        value = getattr(cfg, name)
        problem = None if value is None else material_problem(name, value)
        if problem:
            raise SettingError(name, problem)
    _validate_camera(cfg)
    check_choice("background", cfg.background, BACKGROUND_CHOICES)
    check_choice("sampling", cfg.sampling, SAMPLING_CHOICES)
    check_choice("lights", cfg.lights, LIGHT_CHOICES)
    check_choice("path", cfg.path, PATH_CHOICES)
    check_choice("up", cfg.up, UP_CHOICES)
    if cfg.path != "none":
        positive("path_views", cfg.path_views)
    parse_outputs(cfg.outputs)
    check_folder_name("out", cfg.out)


def image_size(cfg: MakeSceneConfig) -> tuple[int, int]:
    """``(width, height)`` in pixels: ``--width`` / ``--height``, each ``--size`` when left out."""
    return (cfg.size if cfg.width is None else cfg.width), (cfg.size if cfg.height is None else cfg.height)


def _validate_camera(cfg: MakeSceneConfig) -> None:
    """The image shape and the intrinsics' settings (see :func:`validate`)."""
    for name in ("width", "height"):
        value = getattr(cfg, name)
        if value is not None and (isinstance(value, bool) or not value > 0):
            raise SettingError(name, f"must be positive, got {value}")
    if not 0 < cfg.fov < 180:
        raise SettingError("fov", f"must be between 0 and 180 degrees, got {cfg.fov}")
    if not (cfg.fov_y == 0 or 0 < cfg.fov_y < 180):
        raise SettingError("fov_y", f"must be 0 (square pixels) or between 0 and 180 degrees, got {cfg.fov_y}")
    if not (math.isfinite(cfg.focal) and cfg.focal >= 0):
        raise SettingError("focal", f"must be >= 0 (0 = from --fov), got {cfg.focal}")
    w, h = image_size(cfg)
    for name, side in (("cx", w), ("cy", h)):
        value = getattr(cfg, name)
        if not (math.isfinite(value) and abs(value) < side / 2):
            raise SettingError(name, f"must lie inside the image (|offset| < {side / 2:g} px), got {value}")
    for name, side in (("width" if cfg.width is not None else "size", w), ("height", h)):
        if side * cfg.supersample > 8192:
            name = name if name != "height" or cfg.height is not None else "size"
            raise SettingError((name, "supersample"), f"{side * cfg.supersample} px is over 8192", product=True)
