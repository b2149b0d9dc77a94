"""What every export format shares: the views to write and their names, their pixels (RGB on the
background, masks, 16-bit depth), camera frames, surface samples of the mesh, JSON and text files."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.dataset import IMAGE_EXTS, Dataset, Frames, scene_background
from datagen.export.config import ExportConfig
from nerfkit.errors import UserError

DEPTH_UNIT = 1e-3  # world units per step of a depth PNG: nerfstudio's default depth_unit_scale_factor
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # c2w_cv = c2w_gl @ GL_TO_CV (flips the camera's y and z)
GREY = (128, 128, 128)  # colour of surface points on a mesh without colours


@dataclass
class View:
    """One exported image: ``frames.images[i]`` of ``split``, written as ``name`` + extension."""

    split: str
    name: str
    frames: Frames
    i: int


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
        stems = [Path(s).stem if Path(s).suffix.lower() in IMAGE_EXTS[:-1] else s for s in stems]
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


def write_lines(path: Path, header: list[str], lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{s}\n" for s in [*header, *lines]))
    return path
