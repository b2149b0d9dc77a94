"""Write a posed dataset for other reconstruction methods (``datagen export``): COLMAP, NeuS, nerfstudio.

Layers: this module is the library. :class:`ExportConfig` is the parameter object of
:func:`export` (its fields are also the command's ``--flags``); :func:`export_colmap`,
:func:`export_neus` and :func:`export_nerfstudio` each write one format into a folder from a
dataset loaded by :func:`datagen.dataset.load_dataset` (the one module that reads the dataset
format) and the ground-truth mesh, and return the paths they wrote. :func:`export` writes into
``.NAME.tmp-PID`` beside ``--out`` and renames it into place when complete (an existing ``--out``
only with ``--overwrite``), as ``datagen make-scene`` does.

Every exported split's cameras stay in the dataset's own world frame (no re-centring or scaling;
NeuS's ``scale_mat`` carries its normalisation). Images are RGB composited on the dataset's
background; masks are ``alpha > mask_threshold`` as 0 / 255; depth maps (z-depth) are 16-bit PNGs
in thousandths of a world unit (nerfstudio's default ``depth_unit_scale_factor`` 1e-3). Camera
frames: ours is OpenGL (x right, y up, looking down -z); COLMAP's and NeuS's (IDR's) is OpenCV
(x right, y down, looking down +z): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``. See docs/export.md.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.dataset import Dataset, Frames
from nerfkit.atomic import replace_dir
from nerfkit.config import config_field
from nerfkit.errors import UserError

FORMATS = ("colmap", "neus", "nerfstudio")
BACKGROUND_CHOICES = ("auto", "white", "black")
DEPTH_CHOICES = ("auto", "yes", "no")
DEPTH_UNIT = 1e-3  # world units per step of a depth PNG: nerfstudio's default depth_unit_scale_factor
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # c2w_cv = c2w_gl @ GL_TO_CV (flips the camera's y and z)
GREY = (128, 128, 128)  # colour of surface points on a mesh without colours


@dataclass
class ExportConfig:
    """Settings of ``datagen export``; every field is also a ``--flag``."""

    data: str = config_field("", "dataset folder (ours, NeRF-synthetic, or instant-ngp/nerfstudio transforms.json)")
    format: str = config_field("colmap", "output format: colmap | neus | nerfstudio")
    out: str = config_field("out/export", "output folder (written beside it, renamed into place when complete)")
    splits: str = config_field("train,val,test", "comma-separated splits to export (splits.json says which is which)")
    mesh: str = config_field("", "ground-truth mesh in the dataset's world frame; empty: the dataset's mesh_path")
    points: int = config_field(100000, "surface samples of the mesh (colmap points3D.txt, nerfstudio sparse_pc.ply)")
    seed: int = config_field(0, "seed of the surface samples")
    background: str = config_field(
        "auto", "colour the RGB images are composited on: auto (scene.json's; white where none) | white | black"
    )
    masks: bool = config_field(True, "write masks (alpha > --mask-threshold as 255, else 0); neus always does")
    mask_threshold: float = config_field(0.5, "alpha above which a mask pixel is foreground")
    depth: str = config_field(
        "auto",
        "16-bit depth PNGs (colmap depths/, nerfstudio depth_file_path): auto (where the dataset has depth) | "
        "yes (an error without) | no",
    )
    sphere_padding: float = config_field(1.1, "neus: scale_mat's radius over the mesh's bounding sphere (aabb's)")
    overwrite: bool = config_field(False, "replace an existing --out (only once the export is complete)")


@dataclass
class View:
    """One exported image: ``frames.images[i]`` of ``split``, written as ``name`` + extension."""

    split: str
    name: str
    frames: Frames
    i: int


# ----------------------------------------------------------------------------- shared


def parse_splits(text: str) -> tuple[str, ...]:
    """``"train,test"`` -> ``("train", "test")``; unknown or no splits are a ``SettingError``."""
    from datagen.dataset import SPLITS
    from datagen.make_scene import SettingError

    items = [s.strip() for s in str(text).split(",") if s.strip()]
    bad = [s for s in items if s not in SPLITS]
    if bad or not items:
        raise SettingError("splits", f"{bad[0] if bad else text!r}: expected some of {', '.join(SPLITS)}")
    return tuple(s for s in SPLITS if s in items)


def export_views(ds: Dataset, splits: tuple[str, ...]) -> tuple[list[View], dict[str, list[str]]]:
    """The views to write, named ``<split>_<file stem>`` (``train_r_000``), and each split's names.

    A split that the loader filled with another's frames (``val`` from ``test``, instant-ngp's
    held-out frames) is written once; both splits list the same names.
    """
    views: list[View] = []
    names: dict[str, list[str]] = {}
    seen: dict[int, str] = {}
    for split in splits:
        if split not in ds.splits:
            continue
        fr = ds.splits[split]
        if id(fr) in seen:
            names[split] = names[seen[id(fr)]]
            continue
        seen[id(fr)] = split
        stems = [Path(n.replace("\\", "/")).name for n in fr.names]
        stems = [Path(s).stem if Path(s).suffix.lower() in (".png", ".jpg", ".jpeg", ".exr") else s for s in stems]
        stems = [s.replace(" ", "_") for s in stems]  # COLMAP's images.txt ends each line with the name
        if len(set(stems)) < len(stems):  # file names repeat within the split (folders): number them
            stems = [f"{i:04d}" for i in range(fr.n)]
        names[split] = [f"{split}_{s}" for s in stems]
        views += [View(split, f"{split}_{s}", fr, i) for i, s in enumerate(stems)]
    return views, names


def eval_lists(names: dict[str, list[str]]) -> dict[str, list[str]]:
    """train / val / test lists for readers that need all three once one is given (nerfstudio):
    val falls back to test and test to val; none without either."""
    out = {s: names[s] for s in ("train", "val", "test") if s in names}
    if "val" in out or "test" in out:
        out.setdefault("val", out.get("test", []))
        out.setdefault("test", out["val"])
    return out


def background_colour(ds: Dataset, name: str) -> tuple[float, float, float]:
    """(3,) RGB in [0, 1] the images are composited on: ``auto`` is the dataset's scene.json
    background (``transparent`` stores RGB 0: black), white where it names none."""
    from datagen.dataset import scene_background
    from nerfkit.image import background_rgb

    if name == "auto":
        name = scene_background(ds.root) or "white"
    return background_rgb(name)


def rgb_uint8(view: View, background) -> np.ndarray:
    """(h, w, 3) uint8: the view's RGBA (straight alpha) composited on ``background``."""
    from datagen.render import to_uint8
    from nerfkit.image import composite

    return to_uint8(composite(view.frames.images[view.i], background))


def mask_uint8(view: View, threshold: float) -> np.ndarray:
    """(h, w) uint8: 255 where alpha > ``threshold``, else 0."""
    return np.where(view.frames.images[view.i][..., 3] > threshold, 255, 0).astype(np.uint8)


def depth_uint16(view: View, path_for_error: Path) -> np.ndarray:
    """(h, w) uint16 z-depth in units of :data:`DEPTH_UNIT` (0: no surface); over 65535 is an error."""
    d = np.round(np.asarray(view.frames.depth[view.i], np.float64) / DEPTH_UNIT)
    if d.max() > 65535:
        raise UserError(
            f"{path_for_error}: depth {d.max() * DEPTH_UNIT:.3f} exceeds the 16-bit PNG range "
            f"(65.535 world units at {DEPTH_UNIT:g} a step); use --depth no"
        )
    return d.astype(np.uint16)


def has_depth(ds: Dataset, views: list[View], mode: str) -> bool:
    """Whether to write depth maps: ``auto`` where every exported split has them; ``yes`` is an
    error naming the split's JSON without them."""
    if mode == "no":
        return False
    missing = [v.frames for v in views if v.frames.depth is None]
    if missing and mode == "yes":
        raise UserError(f"{missing[0].json_path}: frames: no depth_path (--depth yes); use --depth auto or no")
    return not missing


def save_png(path: Path, pixels: np.ndarray) -> Path:
    """An 8-bit grey / RGB or 16-bit grey PNG (from uint8 (h, w[, 3]) or uint16 (h, w))."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(path)
    return path


def write_images(out: Path, views: list[View], folders: dict[str, str], cfg: ExportConfig, ds: Dataset) -> list[Path]:
    """``folders[kind]/<view.name>.png`` for kind ``rgb``, ``mask`` and ``depth`` (those given)."""
    bg = background_colour(ds, cfg.background)
    written = []
    for v in views:
        written.append(save_png(out / folders["rgb"] / f"{v.name}.png", rgb_uint8(v, bg)))
        if "mask" in folders:
            written.append(save_png(out / folders["mask"] / f"{v.name}.png", mask_uint8(v, cfg.mask_threshold)))
        if "depth" in folders:
            p = out / folders["depth"] / f"{v.name}.png"
            written.append(save_png(p, depth_uint16(v, p)))
    return written


def write_json(path: Path, data: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def surface_points(mesh_path: Path, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` seeded samples of the mesh surface, area-uniform: xyz (n, 3) float64 and their
    colours (n, 3) uint8, interpolated from the vertex colours (a texture is sampled at the
    vertices first), face colours, or grey where the mesh has none."""
    import trimesh

    from nerfkit.mesh import load_mesh

    mesh = load_mesh(mesh_path)
    xyz, face, bary = trimesh.sample.sample_surface(mesh, n, return_barycentric=True, seed=seed)
    vis = mesh.visual
    if vis.kind == "texture":
        vis = vis.to_color()
    if vis.kind == "vertex":
        corners = np.asarray(vis.vertex_colors, np.float64)[mesh.faces[face], :3]  # (n, 3 corners, 3)
        rgb = np.einsum("nk,nkc->nc", bary, corners)
    elif vis.kind == "face":
        rgb = np.asarray(vis.face_colors, np.float64)[face, :3]
    else:
        rgb = np.broadcast_to(np.asarray(GREY, np.float64), (len(xyz), 3))
    return np.asarray(xyz, np.float64), np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def mesh_points(mesh_path: Path | None, cfg: ExportConfig) -> tuple[np.ndarray, np.ndarray]:
    """The surface samples, or none (0, 3) without a mesh or with ``--points 0``."""
    if mesh_path is None or cfg.points == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return surface_points(mesh_path, cfg.points, cfg.seed)


def c2w_gl_of(view: View) -> np.ndarray:
    """(4, 4) float64 camera-to-world, OpenGL camera axes, its rotation made orthonormal (the
    loader accepts a uniformly scaled one)."""
    c2w_gl = np.asarray(view.frames.c2w[view.i], np.float64).copy()
    scale = np.cbrt(np.linalg.det(c2w_gl[:3, :3]))
    if abs(scale - 1) > 1e-5:  # not float32 rounding of a rotation: a scaled one
        c2w_gl[:3, :3] /= scale
    return c2w_gl


def w2c_cv_of(view: View) -> np.ndarray:
    """(4, 4) world-to-camera with OpenCV camera axes (x right, y down, looking down +z)."""
    c2w_cv = c2w_gl_of(view) @ GL_TO_CV
    w2c_cv = np.eye(4)
    w2c_cv[:3, :3] = c2w_cv[:3, :3].T
    w2c_cv[:3, 3] = -c2w_cv[:3, :3].T @ c2w_cv[:3, 3]
    return w2c_cv


def splits_json(names: dict[str, list[str]], extra: dict | None = None) -> dict:
    return {"splits": {s: list(n) for s, n in names.items()}, **(extra or {})}


# ----------------------------------------------------------------------------- COLMAP


def rotmat_to_qvec(r: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion ``(qw, qx, qy, qz)`` (Hamilton, scalar first, as COLMAP writes it) of a
    rotation matrix, with ``qw >= 0``."""
    from scipy.spatial.transform import Rotation

    qx, qy, qz, qw = Rotation.from_matrix(r).as_quat()
    q = np.array([qw, qx, qy, qz])
    return -q if qw < 0 else q


def colmap_cameras(views: list[View]) -> tuple[list[int], list[str]]:
    """One PINHOLE camera per distinct ``(w, h, fx, fy, cx, cy)``: each view's CAMERA_ID, and the
    cameras.txt lines ``CAMERA_ID PINHOLE WIDTH HEIGHT fx fy cx cy`` (COLMAP's pixel centres are at
    integer + 0.5, as ours: cx, cy are unchanged)."""
    ids: dict[tuple, int] = {}
    keys = [(v.frames.width, v.frames.height, *v.frames.intrinsics(v.i)) for v in views]
    per_view = [ids.setdefault(key, len(ids) + 1) for key in keys]
    lines = [f"{cid} PINHOLE {w} {h} {fx!r} {fy!r} {cx!r} {cy!r}" for (w, h, fx, fy, cx, cy), cid in ids.items()]
    return per_view, lines


def colmap_image_lines(views: list[View], camera_ids: list[int]) -> list[str]:
    """images.txt: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` (world-to-camera, OpenCV camera
    axes), then an empty POINTS2D line (no 2D observations)."""
    lines = []
    for image_id, (v, cid) in enumerate(zip(views, camera_ids), start=1):
        w2c_cv = w2c_cv_of(v)
        q, t = rotmat_to_qvec(w2c_cv[:3, :3]), w2c_cv[:3, 3]
        nums = " ".join(repr(float(x)) for x in (*q, *t))
        lines += [f"{image_id} {nums} {cid} {v.name}.png", ""]
    return lines


def colmap_point_lines(xyz: np.ndarray, rgb: np.ndarray) -> list[str]:
    """points3D.txt: ``POINT3D_ID X Y Z R G B ERROR`` with ERROR 0 and an empty TRACK[]."""
    return [
        f"{i} {x!r} {y!r} {z!r} {r} {g} {b} 0"
        for i, ((x, y, z), (r, g, b)) in enumerate(zip(xyz.tolist(), rgb.tolist()), start=1)
    ]


def _write_lines(path: Path, header: list[str], lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{s}\n" for s in [*header, *lines]))
    return path


def export_colmap(ds: Dataset, mesh_path: Path | None, out: Path, cfg: ExportConfig) -> list[Path]:
    """A COLMAP text model ``sparse/0/{cameras,images,points3D}.txt`` and ``images/`` (what 3DGS's
    and nerfstudio's COLMAP loaders read), ``masks/``, ``depths/``; the splits in ``splits.json``,
    ``{train,val,test}_list.txt`` (nerfstudio) and ``sparse/0/test.txt`` (3DGS). Returns the paths."""
    views, names = export_views(ds, parse_splits(cfg.splits))
    folders = {"rgb": "images", **({"mask": "masks"} if cfg.masks else {})}
    if has_depth(ds, views, cfg.depth):
        folders["depth"] = "depths"
    written = write_images(out, views, folders, cfg, ds)
    sparse = out / "sparse" / "0"
    camera_ids, camera_lines = colmap_cameras(views)
    xyz, rgb = mesh_points(mesh_path, cfg)
    n = len(views)
    written += [
        _write_lines(sparse / "cameras.txt", ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"], camera_lines),
        _write_lines(
            sparse / "images.txt",
            ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
            + [f"# Number of images: {n}, mean observations per image: 0"],
            colmap_image_lines(views, camera_ids),
        ),
        _write_lines(
            sparse / "points3D.txt",
            ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
            + [f"# Number of points: {len(xyz)}, mean track length: 0"],
            colmap_point_lines(xyz, rgb),
        ),
    ]
    lists = eval_lists(names)
    written += [_write_lines(out / f"{s}_list.txt", [], [f"{x}.png" for x in lists[s]]) for s in lists]
    if "test" in lists:
        written.append(_write_lines(sparse / "test.txt", [], [f"{x}.png" for x in lists["test"]]))
    extra = {"format": "colmap", "points": len(xyz), "depth_unit": DEPTH_UNIT if "depth" in folders else None}
    written.append(write_json(out / "splits.json", splits_json(names, extra)))
    return written


# ----------------------------------------------------------------------------- NeuS / IDR


def neus_sphere(ds: Dataset, mesh_path: Path | None, padding: float) -> tuple[np.ndarray, float, str]:
    """Centre (3,), radius and source of NeuS's sphere: the GT mesh's bounding sphere (centred on
    its bounding box, through its farthest vertex), else the aabb's circumscribed sphere; times
    ``padding``."""
    from nerfkit.mesh import load_mesh

    if mesh_path is not None:
        verts = np.asarray(load_mesh(mesh_path).vertices, np.float64)
        centre = 0.5 * (verts.min(0) + verts.max(0))
        radius, source = float(np.max(np.linalg.norm(verts - centre, axis=1))), "mesh bounding sphere"
    else:
        lo, hi = np.asarray(ds.aabb, np.float64)
        centre, radius, source = 0.5 * (lo + hi), float(0.5 * np.linalg.norm(hi - lo)), "aabb bounding sphere"
    return centre, radius * padding, f"{source} x {padding:g}"


def neus_intrinsics(view: View) -> np.ndarray:
    """(4, 4) K of IDR/NeuS, whose pixel centres are at integers (``linspace(0, W - 1, W)``):
    ours are at integer + 0.5, so cx, cy move by -0.5."""
    fx, fy, cx, cy = view.frames.intrinsics(view.i)
    k = np.eye(4)
    k[0, 0], k[1, 1], k[0, 2], k[1, 2] = fx, fy, cx - 0.5, cy - 0.5
    return k


def export_neus(ds: Dataset, mesh_path: Path | None, out: Path, cfg: ExportConfig) -> list[Path]:
    """IDR/NeuS: ``cameras_sphere.npz`` (``world_mat_i = K @ w2c_cv``; ``scale_mat_i``, the same
    for every i, maps the unit sphere onto a sphere enclosing the object), ``image/000.png`` (RGB)
    and ``mask/000.png`` (0 / 255), numbered in the order of ``splits.json``. Returns the paths."""
    views, names = export_views(ds, parse_splits(cfg.splits))
    digits = max(3, len(str(len(views) - 1)))
    numbered = [View(v.split, f"{k:0{digits}d}", v.frames, v.i) for k, v in enumerate(views)]
    bg = background_colour(ds, cfg.background)
    written = []
    for v in numbered:
        written.append(save_png(out / "image" / f"{v.name}.png", rgb_uint8(v, bg)))
        written.append(save_png(out / "mask" / f"{v.name}.png", mask_uint8(v, cfg.mask_threshold)))
    centre, radius, source = neus_sphere(ds, mesh_path, cfg.sphere_padding)
    scale_mat = np.eye(4)
    scale_mat[:3, :3] *= radius
    scale_mat[:3, 3] = centre
    mats = {}
    for k, v in enumerate(numbered):
        mats[f"world_mat_{k}"] = neus_intrinsics(v) @ w2c_cv_of(v)
        mats[f"scale_mat_{k}"] = scale_mat
    np.savez(out / "cameras_sphere.npz", **mats)
    written.append(out / "cameras_sphere.npz")
    index = {old.name: new.name for old, new in zip(views, numbered)}
    by_split = {s: [f"{index[x]}.png" for x in n] for s, n in names.items()}
    extra = {"format": "neus", "sources": {f"{index[v.name]}.png": v.name for v in views}, "scale_mat": source}
    written.append(write_json(out / "splits.json", splits_json(by_split, extra)))
    return written


# ----------------------------------------------------------------------------- nerfstudio


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> Path:
    """A binary PLY point cloud: double x, y, z and uchar red, green, blue (what open3d reads)."""
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    rec = np.zeros(len(xyz), dtype=[("xyz", "<f8", 3), ("rgb", "u1", 3)])
    rec["xyz"], rec["rgb"] = xyz, rgb
    path.write_bytes(header.encode("ascii") + rec.tobytes())
    return path


def _intrinsics_keys(v: View) -> dict:
    fx, fy, cx, cy = v.frames.intrinsics(v.i)
    return {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": v.frames.width, "h": v.frames.height}


def nerfstudio_frames(views: list[View], folders: dict[str, str], shared: bool) -> list[dict]:
    """transforms.json's frames: file_path, transform_matrix (c2w, OpenGL camera axes, as ours),
    mask_path, depth_file_path, and the intrinsics where they are not ``shared`` by all."""
    frames = []
    for v in views:
        fr = {"file_path": f"{folders['rgb']}/{v.name}.png", "transform_matrix": c2w_gl_of(v).tolist()}
        if "mask" in folders:
            fr["mask_path"] = f"{folders['mask']}/{v.name}.png"
        if "depth" in folders:
            fr["depth_file_path"] = f"{folders['depth']}/{v.name}.png"
        frames.append(fr if shared else {**fr, **_intrinsics_keys(v)})
    return frames


def export_nerfstudio(ds: Dataset, mesh_path: Path | None, out: Path, cfg: ExportConfig) -> list[Path]:
    """nerfstudio's data format: ``transforms.json`` (PINHOLE intrinsics, per frame c2w
    ``transform_matrix``, ``mask_path``, ``depth_file_path``; ``{train,val,test}_filenames``),
    ``images/``, ``masks/``, ``depths/`` and ``sparse_pc.ply`` (``ply_file_path``: surface samples
    with colours, splatfacto's initial points). Returns the paths."""
    views, names = export_views(ds, parse_splits(cfg.splits))
    folders = {"rgb": "images", **({"mask": "masks"} if cfg.masks else {})}
    if has_depth(ds, views, cfg.depth):
        folders["depth"] = "depths"
    written = write_images(out, views, folders, cfg, ds)
    keys = [_intrinsics_keys(v) for v in views]
    shared = all(k == keys[0] for k in keys)
    meta: dict = {"camera_model": "PINHOLE", **(keys[0] if shared else {})}
    meta["frames"] = nerfstudio_frames(views, folders, shared)
    for split, items in eval_lists(names).items():
        meta[f"{split}_filenames"] = [f"images/{x}.png" for x in items]
    if "depth" in folders:  # informational: nerfstudio takes it from its flag, whose default is this
        meta["depth_unit_scale_factor"] = DEPTH_UNIT
    xyz, rgb = mesh_points(mesh_path, cfg)
    if len(xyz):
        written.append(write_points_ply(out / "sparse_pc.ply", xyz, rgb))
        meta["ply_file_path"] = "sparse_pc.ply"
    written.append(write_json(out / "transforms.json", meta))
    written.append(write_json(out / "splits.json", splits_json(names, {"format": "nerfstudio"})))
    return written


WRITERS = {"colmap": export_colmap, "neus": export_neus, "nerfstudio": export_nerfstudio}


# ----------------------------------------------------------------------------- the command


def validate(cfg: ExportConfig) -> None:
    """A :class:`~datagen.make_scene.SettingError` naming the config field for any invalid setting
    (``datagen export`` names the flag)."""
    from datagen.make_scene import SettingError

    def choice(name: str, value, choices) -> None:
        if value not in choices:
            raise SettingError(name, f"unknown value {value!r} (valid: {', '.join(choices)})")

    choice("format", cfg.format, FORMATS)
    choice("background", cfg.background, BACKGROUND_CHOICES)
    choice("depth", cfg.depth, DEPTH_CHOICES)
    if not str(cfg.data).strip():
        raise SettingError("data", "required (the dataset folder to export)")
    if isinstance(cfg.points, bool) or cfg.points < 0:
        raise SettingError("points", f"must be >= 0, got {cfg.points}")
    if not 0 <= cfg.mask_threshold < 1:
        raise SettingError("mask_threshold", f"must be in [0, 1), got {cfg.mask_threshold}")
    if not cfg.sphere_padding >= 1:
        raise SettingError("sphere_padding", f"must be >= 1, got {cfg.sphere_padding}")
    parse_splits(cfg.splits)
    if not str(cfg.out).strip() or not Path(cfg.out).name or Path(cfg.out).name in (".", ".."):
        raise SettingError("out", f"{cfg.out!r} is not a folder name")


def _preflight(cfg: ExportConfig) -> tuple[Dataset, Path | None, int]:
    """Everything that can be wrong with the input, checked before anything is written: the
    dataset, the mesh and ``--depth yes``. Returns the dataset, the mesh and the view count."""
    from datagen.dataset import load_dataset
    from nerfkit.mesh import load_mesh

    ds = load_dataset(cfg.data, splits=parse_splits(cfg.splits), load_depth=cfg.depth != "no")
    mesh_path = Path(cfg.mesh) if str(cfg.mesh).strip() else ds.mesh_path
    if mesh_path is not None:
        load_mesh(mesh_path)  # a MeshError names the file
    views, _ = export_views(ds, parse_splits(cfg.splits))
    if cfg.format != "neus":
        has_depth(ds, views, cfg.depth)
    return ds, mesh_path, len(views)


def export(cfg: ExportConfig) -> tuple[Path, dict]:
    """Export the dataset ``cfg.data`` as ``cfg.format`` to ``cfg.out``; returns the folder and
    ``{"views", "points", "files", "mesh"}``. Bad input is a ``SettingError`` (by config field)
    or a ``UserError`` (naming the file and field), raised before anything is written; a failed
    write leaves no temporary and an existing ``--out`` untouched."""
    from datagen.make_scene import _check_out, _fresh_tmp

    validate(cfg)
    out = Path(cfg.out)
    _check_out(out, cfg.overwrite)
    ds, mesh_path, n_views = _preflight(cfg)
    tmp = _fresh_tmp(out)
    try:
        tmp.mkdir()
        written = WRITERS[cfg.format](ds, mesh_path, tmp, cfg)
        try:
            replace_dir(tmp, out, cfg.overwrite)
        except FileExistsError:  # appeared while we were writing
            raise UserError(f"--out: {out} already exists (use --overwrite to replace it)") from None
    except OSError as e:  # disk full, permissions: name the file, keep the one-line contract
        shutil.rmtree(tmp, ignore_errors=True)
        raise UserError(f"--out: cannot write {e.filename or tmp} ({e.strerror or e})") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    points = cfg.points if mesh_path is not None and cfg.format != "neus" else 0
    return out, {"views": n_views, "points": points, "files": len(written), "mesh": mesh_path}
