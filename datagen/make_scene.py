"""Render a posed NeRF-synthetic-style dataset from a mesh, a preset or a scene file (``datagen make-scene``).

Layers: this module is the library. :class:`MakeSceneConfig` is the parameter object of
:func:`make_scene` (``make-scenes``' Ray tasks call it with one per manifest line); its fields
are also the command's ``--flags``. :func:`validate` raises :class:`SettingError` (a
``ValueError``) naming the config field; the command layer (:mod:`datagen.cli`) parses the
flags, turns a ``SettingError`` into the one-line error of the flag, and prints the summary line.

The output folder follows :mod:`datagen.dataset`. Everything is written into a temporary folder
``.NAME.tmp-PID`` next to ``--out`` and moved into place only when complete; on any error (or
Ctrl-C) the temporary folder is removed and an existing ``--out`` is left untouched. A run killed
outright (SIGKILL) leaves its temporary folder; the next run on the same ``--out`` removes it. The same config (seed
included) gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen import cameras, dataset
from nerfkit.atomic import remove_orphans, replace_dir
from nerfkit.cameras import camera_radius, focal_from_fov
from nerfkit.errors import UserError
from nerfkit.meta import versions

OUTPUT_CHOICES = ("rgb", "depth", "normal", "instance")
BACKGROUND_CHOICES = ("white", "black", "transparent")
LIGHT_CHOICES = ("default", "flat", "single")
SAMPLING_CHOICES = ("fibonacci", "random")
PATH_CHOICES = ("none", "orbit", "spiral")
UP_CHOICES = ("z", "y")


@dataclass
class MakeSceneConfig:
    """Settings of one generated scene; every field is also a ``--flag``."""

    mesh: str | None = field(
        default=None,
        metadata={"help": "mesh file (OBJ+MTL, PLY, STL, OFF, GLB/GLTF); leave out to use --preset"},
    )
    preset: str | None = field(
        default=None,
        metadata={"help": "built-in scene (see `datagen list-presets`); 'primitives' when no --mesh"},
    )
    scene: str | None = field(
        default=None,
        metadata={"help": "scene file of several objects (JSON, docs/scenes.md); instead of --mesh / --preset"},
    )
    out: str = field(default="out/scene", metadata={"help": "output dataset folder"})
    views: int = field(default=100, metadata={"help": "number of training views"})
    val_views: int = field(default=10, metadata={"help": "number of validation views"})
    test_views: int = field(default=20, metadata={"help": "number of test views"})
    size: int = field(default=128, metadata={"help": "image width and height in pixels"})
    width: int | None = field(default=None, metadata={"help": "image width in pixels; leave out for --size"})
    height: int | None = field(default=None, metadata={"help": "image height in pixels; leave out for --size"})
    fov: float = field(default=40.0, metadata={"help": "horizontal field of view in degrees"})
    fov_y: float = field(
        default=0.0,
        metadata={"help": "vertical field of view in degrees; 0 = square pixels (fl_y = fl_x)"},
    )
    focal: float = field(
        default=0.0,
        metadata={"help": "focal length in pixels (fl_x = fl_y); 0 = from --fov; overrides --fov and --fov-y"},
    )
    cx: float = field(
        default=0.0,
        metadata={"help": "principal point: offset in pixels from the image centre, to the right"},
    )
    cy: float = field(
        default=0.0,
        metadata={"help": "principal point: offset in pixels from the image centre, downwards"},
    )
    supersample: int = field(
        default=3,
        metadata={"help": "subsamples per pixel side (anti-aliasing; alpha = subsample coverage)"},
    )
    background: str = field(
        default="white",
        metadata={
            "help": "RGB stored where alpha is 0 and the colour trainers should composite onto: "
            "white|black|transparent (transparent: RGB 0, no preferred colour); the PNG is "
            "RGBA with straight alpha in every case"
        },
    )
    hemisphere: bool = field(default=False, metadata={"help": "cameras on the upper (z > 0) hemisphere only"})
    sampling: str = field(
        default="fibonacci",
        metadata={"help": "view directions: fibonacci (spread evenly) or random (uniform)"},
    )
    jitter: float = field(
        default=0.25,
        metadata={"help": "random displacement of Fibonacci directions, as a fraction of their spacing"},
    )
    radius: float = field(
        default=0.0,
        metadata={
            "help": "camera distance from the origin; 0 = chosen from --fov so the object fills about 90%% of the frame"
        },
    )
    up: str = field(default="z", metadata={"help": "mesh axis that points up: z or y"})
    seed: int = field(default=0, metadata={"help": "seed of the camera sampling"})
    outputs: str = field(
        default="rgb,depth",
        metadata={"help": "comma-separated outputs: rgb (required), depth, normal, instance (object ids)"},
    )
    pose_noise_deg: float = field(
        default=0.0,
        metadata={
            "help": "std (degrees) of a rotation of each training camera about a random axis; the "
            "transforms hold the perturbed poses, transform_matrix_true the rendered ones"
        },
    )
    pose_noise_frac: float = field(
        default=0.0,
        metadata={"help": "std of each training camera's centre displacement, as a fraction of its distance"},
    )
    lights: str = field(
        default="default",
        metadata={
            "help": "world-fixed lights: default (ambient + 3 directional), single (ambient + 1), "
            "flat (unlit colours and textures)"
        },
    )
    ambient: float = field(default=0.35, metadata={"help": "ambient light intensity (default and single lights)"})
    path: str = field(
        default="none",
        metadata={"help": "also render a smooth camera path to transforms_path.json: none|orbit|spiral"},
    )
    path_views: int = field(default=60, metadata={"help": "number of views on --path"})
    overwrite: bool = field(
        default=False,
        metadata={"help": "replace an existing --out (only once the new dataset is complete)"},
    )
    workers: int = field(
        default=1,
        metadata={
            "help": "processes that render the views, each with its own OSMesa context; same files "
            "as 1. Pays only with idle cores and 50+ views (1.35x for 80 views at 128 px on 2 idle "
            "cores; no gain on a busy machine: bench/results/scaleout.md); 1 = in this process"
        },
    )


class SettingError(ValueError):
    """An invalid setting of :class:`MakeSceneConfig`, by config field name (the library's error).

    ``fields``: the field(s) at fault; ``problem``: what is wrong; ``product``: the problem is of
    the fields' product (``size`` x ``supersample``). ``str()`` is ``"<field>: <problem>"``
    (``"mesh, preset: ..."`` for two fields, the first field for a product), as a manifest line's
    error names it; the command layer (:mod:`datagen.cli`) names the flags instead.
    """

    def __init__(self, fields: str | tuple[str, ...], problem: str, product: bool = False):
        self.fields = (fields,) if isinstance(fields, str) else tuple(fields)
        self.problem = problem
        self.product = product
        super().__init__(f"{self.fields[0] if product else ', '.join(self.fields)}: {problem}")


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

    def positive(name, value):
        if isinstance(value, bool) or not value > 0:
            raise SettingError(name, f"must be positive, got {value}")

    def non_negative(name, value):
        if not value >= 0:
            raise SettingError(name, f"must be >= 0, got {value}")

    def choice(name, value, choices):
        if value not in choices:
            raise SettingError(name, f"unknown value {value!r} (valid: {', '.join(choices)})")

    for one, other in (("mesh", "preset"), ("scene", "mesh"), ("scene", "preset")):
        if getattr(cfg, one) is not None and getattr(cfg, other) is not None:
            raise SettingError((one, other), "give one of them, not both")
    if cfg.preset is not None:
        choice("preset", cfg.preset, tuple(PRESETS))
    for name in ("views", "size", "supersample", "workers"):
        positive(name, getattr(cfg, name))
    for name in ("val_views", "test_views", "ambient", "jitter", "radius"):
        non_negative(name, getattr(cfg, name))
    for name in ("pose_noise_deg", "pose_noise_frac"):
        non_negative(name, getattr(cfg, name))
    _validate_camera(cfg)
    choice("background", cfg.background, BACKGROUND_CHOICES)
    choice("sampling", cfg.sampling, SAMPLING_CHOICES)
    choice("lights", cfg.lights, LIGHT_CHOICES)
    choice("path", cfg.path, PATH_CHOICES)
    choice("up", cfg.up, UP_CHOICES)
    if cfg.path != "none":
        positive("path_views", cfg.path_views)
    parse_outputs(cfg.outputs)
    if not str(cfg.out).strip() or not Path(cfg.out).name or Path(cfg.out).name in (".", ".."):
        raise SettingError("out", f"{cfg.out!r} is not a folder name")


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


@contextmanager
def _deferred_interrupt():
    """Hold back Ctrl-C while inside OpenGL; ``check()`` raises it between views.

    A KeyboardInterrupt raised inside a PyOpenGL call can surface as another exception (or be
    lost). The first SIGINT only sets a flag; a second one interrupts at once.
    """
    state = {"hit": False}

    def check() -> None:
        if state["hit"]:
            raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield check
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        if state["hit"]:
            raise KeyboardInterrupt
        state["hit"] = True

    signal.signal(signal.SIGINT, handler)
    try:
        yield check
    finally:
        signal.signal(signal.SIGINT, previous)
    check()


def _check_out(out: Path, overwrite: bool) -> None:
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            raise UserError(f"--out: {parent} is not a folder")
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise UserError(f"--out: {out} already exists (use --overwrite to replace it)")
        if not out.is_dir() or out.is_symlink():
            raise UserError(f"--out: {out} exists and is not a folder; not replacing it")


@dataclass
class Geometry:
    """The scene in the world frame and where it came from."""

    meshes: list  # world-frame trimesh parts
    part_ids: list  # instance id of each part (object i of the scene -> i + 1)
    s2w: np.ndarray  # (4, 4) source (one mesh) or scene frame (a scene file) -> world
    source: dict  # scene.json "source"
    objects: list  # scene.json "objects"


def _geometry(cfg: MakeSceneConfig) -> Geometry:
    """The world-frame meshes of ``--scene``, or of ``--mesh`` / ``--preset`` (a one-object scene)."""
    from datagen import presets, scene

    if cfg.scene is not None:
        return _scene_file_geometry(cfg.scene, cfg.seed)
    if cfg.mesh is not None:
        meshes = scene.load_mesh(cfg.mesh)
        source = {"mesh": str(cfg.mesh), "preset": None}
    else:
        name = cfg.preset or presets.DEFAULT_PRESET
        meshes = presets.build_preset(name)
        source = {"mesh": None, "preset": name}
    _describe(source, meshes)
    s2w = scene.normalization(meshes, up=cfg.up)
    obj = {"id": 1, "mesh": source["mesh"], "preset": source["preset"], "place": "fixed"}
    world = scene.transformed(meshes, s2w)
    return Geometry(world, [1] * len(world), s2w, source, [_object_info(obj, meshes, s2w)])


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


def _write_view(root: Path, name: str, view: dict, outputs: tuple[str, ...], n_objects: int = 1) -> dict:
    from PIL import Image

    from datagen.render import to_uint8

    frame = {"file_path": name}
    rgba = view["rgba"]
    Image.fromarray(to_uint8(rgba), "RGBA").save(root / f"{name}.png")
    if "depth" in outputs:
        np.save(root / f"{name}_depth.npy", view["depth"].astype(np.float32))
        frame["depth_path"] = f"{name}_depth.npy"
    if "normal" in outputs:
        n = view["normal"]
        rgb = np.where(np.any(n != 0, -1, keepdims=True), (n + 1) / 2, 0.0)
        img = np.concatenate([to_uint8(rgb), to_uint8(rgba[..., 3:])], -1)
        Image.fromarray(img, "RGBA").save(root / f"{name}_normal.png")
        frame["normal_path"] = f"{name}_normal.png"
    if "instance" in outputs:
        dataset.write_instance(root / f"{name}_instance.png", view["instance"], n_objects)
        frame["instance_path"] = f"{name}_instance.png"
    return frame


@dataclass
class CameraPlan:
    """Where the cameras of a scene are and what they see (world units)."""

    radius: float  # camera distance from the origin
    r_object: float  # bounding-sphere radius of the object about the origin
    r_box: float  # bounding-sphere radius of the normalised box
    near: float
    far: float
    aabb: np.ndarray  # (2, 3) scene box, the mesh bounds padded by 5% of the largest side
    intrinsics: object  # datagen.render.Intrinsics
    poses: dict  # split name -> (n, 4, 4) c2w, splits without views left out
    noisy: dict = field(default_factory=dict)  # split name -> (n, 4, 4) perturbed c2w (--pose-noise-*)

    @property
    def n_views(self) -> int:
        return sum(len(c) for c in self.poses.values())


def intrinsics(cfg: MakeSceneConfig):
    """The pinhole camera of ``cfg`` (:class:`datagen.render.Intrinsics`).

    ``fl_x`` from ``--focal`` or else ``--fov`` over the width; ``fl_y`` from ``--focal``, else
    ``--fov-y`` over the height, else ``fl_x`` (square pixels); the principal point is the image
    centre moved by ``--cx`` (right) and ``--cy`` (down) pixels.
    """
    from datagen.render import Intrinsics

    w, h = image_size(cfg)
    fx = cfg.focal if cfg.focal > 0 else focal_from_fov(w, cfg.fov)
    fy = cfg.focal if cfg.focal > 0 else (focal_from_fov(h, cfg.fov_y) if cfg.fov_y > 0 else fx)
    return Intrinsics(w, h, fx, fy, w / 2.0 + cfg.cx, h / 2.0 + cfg.cy)


def framing_fov(cfg: MakeSceneConfig, k) -> float:
    """The field of view (degrees) the object is framed in: ``--fov`` for a square image with the
    principal point at its centre, else twice the narrowest angle from the optical axis to an
    image edge."""
    if k.width == k.height and cfg.focal == 0 and cfg.fov_y == 0 and cfg.cx == 0 and cfg.cy == 0:
        return cfg.fov
    half_x = math.atan(min(k.cx, k.width - k.cx) / k.fx)
    half_y = math.atan(min(k.cy, k.height - k.cy) / k.fy)
    return math.degrees(2.0 * min(half_x, half_y))


def plan_cameras(cfg: MakeSceneConfig, meshes: list) -> CameraPlan:
    """The cameras: the object's bounding sphere (about the origin) fills ~90% of the view (of
    :func:`framing_fov`)."""
    from datagen import scene

    verts = np.concatenate([np.asarray(m.vertices) for m in meshes])
    r_object = float(np.max(np.linalg.norm(verts, axis=1)))
    lo, hi = scene.mesh_bounds(meshes)
    r_box = float(0.5 * np.linalg.norm(hi - lo))
    k = intrinsics(cfg)
    if cfg.radius > 0:
        if cfg.radius <= r_object:
            raise UserError(
                f"--radius: {cfg.radius} puts the cameras inside the object (its bounding "
                f"sphere has radius {r_object:.3f})"
            )
        radius = float(cfg.radius)
    else:
        radius = camera_radius(r_object, framing_fov(cfg, k), fill=0.9)
    pad = 0.05 * float(np.max(hi - lo))
    rng = np.random.default_rng(cfg.seed)
    poses = cameras.split_cameras(
        cfg.views,
        cfg.val_views,
        cfg.test_views,
        radius,
        cfg.hemisphere,
        cfg.sampling,
        cfg.jitter,
        rng,
    )
    if cfg.path != "none":
        poses["path"] = cameras.path_cameras(cfg.path, cfg.path_views, radius, cfg.hemisphere)
    noisy = {}
    if cfg.pose_noise_deg > 0 or cfg.pose_noise_frac > 0:
        noise_rng = np.random.default_rng([cfg.seed, 1])  # its own stream: the cameras stay as without noise
        noisy["train"] = cameras.perturb_poses(poses["train"], cfg.pose_noise_deg, cfg.pose_noise_frac, noise_rng)
    return CameraPlan(
        radius=radius,
        r_object=r_object,
        r_box=r_box,
        near=max(radius - 1.05 * r_box, 0.05 * radius),
        far=radius + 1.05 * r_box,
        aabb=np.stack([lo - pad, hi + pad]),
        intrinsics=k,
        poses={s: c for s, c in poses.items() if len(c)},
        noisy=noisy,
    )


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
    from datagen import scene

    t_start = time.perf_counter()
    validate(cfg)
    out = Path(cfg.out)
    _check_out(out, cfg.overwrite)
    outputs = parse_outputs(cfg.outputs)
    geo = _geometry(cfg)
    plan = plan_cameras(cfg, geo.meshes)
    tmp = _fresh_tmp(out)
    try:
        tmp.mkdir()
        scene.export_mesh(geo.meshes, tmp / "mesh.ply")
        t_render = time.perf_counter()
        _render_splits(cfg, geo, plan, outputs, tmp, progress)
        render_s = time.perf_counter() - t_render
        info = _scene_info(cfg, plan, geo, outputs)
        (tmp / "scene.json").write_text(json.dumps(info, indent=2) + "\n")
        try:
            replace_dir(tmp, out, cfg.overwrite)
        except FileExistsError:  # appeared while we were rendering
            raise UserError(f"--out: {out} already exists (use --overwrite to replace it)") from None
    except OSError as e:  # disk full, permissions: name the file, keep the one-line contract
        shutil.rmtree(tmp, ignore_errors=True)
        where = e.filename or tmp
        raise UserError(f"--out: cannot write {where} ({e.strerror or e})") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if stats is not None:
        stats.update(views=plan.n_views, render_s=render_s, total_s=time.perf_counter() - t_start)
    return out


def _fresh_tmp(out: Path) -> Path:
    """``.NAME.tmp-PID`` beside ``out`` (not yet made), after removing killed runs' leftovers:
    their ``.NAME.tmp-PID`` (a half-written dataset, or the old one that an atomic exchange of
    :func:`~nerfkit.atomic.replace_dir` swapped out just before the kill) and, once ``out``
    exists, ``.NAME.old-PID`` (only where the system has no atomic exchange: killed between its
    two renames, the old dataset is all there is)."""
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_orphans(out.parent, f".{out.name}.tmp-*", sep="-")
        if out.exists():
            remove_orphans(out.parent, f".{out.name}.old-*", sep="-")
        if tmp.exists():
            shutil.rmtree(tmp)
    except OSError as e:
        raise UserError(f"--out: cannot create {tmp} ({e.strerror or e.__class__.__name__})") from e
    return tmp


def _render_splits(cfg, geo: Geometry, plan: CameraPlan, outputs, tmp: Path, progress: bool) -> None:
    """Render every view into ``tmp`` (here or in worker processes), then write each split's
    transforms JSON."""
    from tqdm import tqdm

    from datagen.render import MeshRenderer

    k = plan.intrinsics
    znear = max(0.5 * (plan.radius - plan.r_object), 1e-3)
    zfar = plan.radius + 2.0 * plan.r_box
    renderer_args = (
        geo.meshes,
        k,
        znear,
        zfar,
        cfg.supersample,
        outputs,
        cfg.lights,
        cfg.ambient,
        cfg.background,
        True,
        geo.part_ids,
    )
    n_objects = len(geo.objects)
    jobs = []  # (name, pose) of every view, in file order
    for split, c2w in plan.poses.items():
        (tmp / split).mkdir()
        digits = max(3, len(str(len(c2w) - 1)))
        jobs += [(f"{split}/r_{i:0{digits}d}", pose) for i, pose in enumerate(c2w)]
    workers = min(cfg.workers, len(jobs))
    # one renderer here, or one per worker process; made before the bar: may fail (no GL)
    views = (
        _render_in_processes(workers, renderer_args, tmp, jobs, outputs, n_objects)
        if workers > 1
        else _render_here(MeshRenderer(*renderer_args), tmp, jobs, outputs, n_objects)
    )
    bar = tqdm(
        total=plan.n_views, desc="rendering", unit="view", file=sys.stderr, disable=not progress, dynamic_ncols=True
    )
    frames = {}
    with bar, _deferred_interrupt() as check_interrupt:
        try:
            for name, frame in views:
                frames[name] = frame
                bar.update(1)
                check_interrupt()
        finally:
            views.close()
    for split in plan.poses:
        in_split = [(name, pose) for name, pose in jobs if name.startswith(split + "/")]
        split_frames = [{**frames[name], "transform_matrix": pose} for name, pose in in_split]
        if split in plan.noisy:  # the perturbed pose for the trainer, the rendered one beside it
            for fr, noisy in zip(split_frames, plan.noisy[split], strict=True):
                fr["transform_matrix_true"] = fr["transform_matrix"]
                fr["transform_matrix"] = noisy
        meta = dataset.split_json(
            split_frames, k.width, k.height, k.fx, k.fy, k.cx, k.cy, plan.aabb, plan.near, plan.far, "mesh.ply"
        )
        dataset.write_json(tmp / f"transforms_{split}.json", meta)


def _scene_info(cfg: MakeSceneConfig, plan: CameraPlan, geo: Geometry, outputs) -> dict:
    """The contents of ``scene.json``: settings, source, normalisation, cameras, objects, versions."""
    settings = {
        key: val for key, val in dataclasses.asdict(cfg).items() if key not in ("out", "overwrite", "workers")
    }  # so the same scene elsewhere (or with other --workers) is identical
    k = plan.intrinsics
    s2w = geo.s2w
    what = "the scene frame (objects placed as in the scene file)" if cfg.scene else "source"
    return {
        "generator": "datagen make-scene",
        "settings": settings,
        "seed": cfg.seed,
        "source": geo.source,
        "normalization": {
            "source_to_world": s2w.tolist(),
            "world_to_source": np.linalg.inv(s2w).tolist(),
            "scale": float(np.cbrt(np.linalg.det(s2w[:3, :3]))),
            "up": cfg.up,
            "description": f"world = {what} rotated (up axis -> +z), centred on its bounding "
            "box and scaled so the largest side spans [-1, 1]",
        },
        "objects": geo.objects,
        "camera": {
            "radius": plan.radius,
            "fov_deg": cfg.fov,
            "fl_x": k.fx,
            "fl_y": k.fy,
            "cx": k.cx,
            "cy": k.cy,
            "w": k.width,
            "h": k.height,
            "convention": "opengl",
            "world_up": [0.0, 0.0, 1.0],
            "framing_fov_deg": framing_fov(cfg, k),
        },
        "pose_noise": {
            "rotation_std_deg": cfg.pose_noise_deg,
            "centre_std_frac": cfg.pose_noise_frac,
            "splits": sorted(plan.noisy),
        },
        "bounding_sphere_radius": plan.r_object,
        "near": plan.near,
        "far": plan.far,
        "aabb": plan.aabb.tolist(),
        "background": cfg.background,
        "depth_type": "z",
        "outputs": list(outputs),
        "splits": {s: len(c) for s, c in plan.poses.items()},
        "gl_platform": os.environ.get("PYOPENGL_PLATFORM", ""),
        "versions": versions("nerfkit", "numpy", "trimesh", "pyrender", "PyOpenGL", "pillow"),
    }


def _render_here(renderer, root: Path, jobs: list, outputs: tuple[str, ...], n_objects: int):
    """Render and write ``jobs`` ((name, c2w) pairs) with one renderer; yields (name, frame)."""
    with renderer:
        for name, pose in jobs:
            yield name, _write_view(root, name, renderer.render(pose), outputs, n_objects)


_WORKER: dict = {}  # the renderer of a worker process (made on its first view)


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool
    # one rasteriser thread per process (llvmpipe reads this when the first context is made):
    # the processes already use the cores, and threads only contend
    os.environ.setdefault("LP_NUM_THREADS", "1")


def _worker_view(job):
    """In a worker process: render one view with this process's own OSMesa context and write it."""
    from datagen.render import MeshRenderer

    name, pose = job
    if "renderer" not in _WORKER:
        _WORKER["renderer"] = MeshRenderer(*_WORKER["args"])
    view = _WORKER["renderer"].render(pose)
    return name, _write_view(_WORKER["root"], name, view, _WORKER["outputs"], _WORKER["n_objects"])


def _render_in_processes(workers: int, renderer_args: tuple, root: Path, jobs: list, outputs, n_objects: int):
    """Render and write ``jobs`` in ``workers`` forked processes; yields (name, frame) as done.

    The processes are forked (the meshes are not pickled) before any GL context exists in this
    process; each makes its own renderer. A failure in a worker (no GL, a bad texture) is raised
    here; closing the generator stops the pool.
    """
    import multiprocessing as mp

    _WORKER.update(args=renderer_args, root=root, outputs=outputs, n_objects=n_objects)
    ctx = mp.get_context("fork")
    pool = ctx.Pool(workers, initializer=_worker_init)
    try:
        yield from pool.imap_unordered(_worker_view, jobs, chunksize=1)
        pool.close()
        pool.join()
    finally:
        pool.terminate()
        _WORKER.clear()


def describe_throughput(stats: dict) -> str:
    """One line: views rendered, seconds and views/s."""
    v, t = stats["views"], stats["render_s"]
    rate = v / t if t > 0 else math.inf
    return f"rendered {v} views in {t:.2f} s ({rate:.1f} views/s); total {stats['total_s']:.2f} s"
