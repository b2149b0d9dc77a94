"""The dataset format: the one module that reads, writes and validates posed datasets.

Layout (NeRF-synthetic / "Blender" convention, read by every NeRF trainer)::

    DIR/transforms_{train,val,test}.json
    DIR/{train,val,test}/r_000.png          RGBA, 8-bit, straight alpha
    DIR/{train,val,test}/r_000_depth.npy    float32 (H, W) z-depth, 0 where nothing was hit
    DIR/{train,val,test}/r_000_normal.png   optional, world-frame normals as (n + 1) / 2
    DIR/{train,val,test}/r_000_instance.png optional, object ids: 0 = background, object i = i + 1;
                                            8-bit grey up to 255 objects, 16-bit above
    DIR/mesh.ply                            ground-truth mesh in the cameras' world frame
    DIR/scene.json                          generator settings, seed, versions, normalisation

Each transforms JSON holds ``camera_angle_x`` and ``frames`` (``file_path`` relative to DIR,
without extension, and ``transform_matrix``: the 4x4 camera-to-world ``c2w``, OpenGL camera axes:
x right, y up, the camera looks down -z). Ours adds the intrinsics ``fl_x, fl_y, cx, cy, w, h``
(pixels; pixel centres at integer + 0.5), the scene ``aabb`` ``[[xmin, ymin, zmin], [xmax, ymax,
zmax]]``, ``near``, ``far``, ``depth_type`` ("z": distance along the camera's -z axis, not along
the ray) and ``mesh_path``. Per frame, ``depth_path`` (and ``normal_path``, ``instance_path``)
where written, and ``transform_matrix_true`` where ``transform_matrix`` is a perturbed pose (pose
noise for robustness studies: the images were rendered from the true one). Images may be
non-square and the principal point anywhere.

The loader also reads the original NeRF-synthetic scenes (``camera_angle_x`` only, ``file_path``
like ``./train/r_0``; aabb defaults to [-1.5, 1.5]^3, near 2, far 6) and the instant-ngp /
nerfstudio form (one ``transforms.json`` with ``fl_x``, ``cx``, ... ; frames split into
train / val / test: every 8th frame is held out for val and test, the rest train).

Images are returned as float32 RGBA in [0, 1]. Grey, grey+alpha, palette, RGB and 16-bit PNGs are
converted (grey is replicated to RGB, a missing alpha is 1, 16-bit is divided by 65535).
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nerfkit.errors import DatasetError
from nerfkit.image import to_rgba
from nerfkit.png16 import PngError, png16_colour_type, read_png16

SPLITS = ("train", "val", "test")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr", "")
DEFAULT_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))  # original NeRF-synthetic scenes
DEFAULT_NEAR, DEFAULT_FAR = 2.0, 6.0


@dataclass
class Frames:
    """The views of one split.

    Attributes
    ----------
    images : (n, h, w, 4) float32
        RGBA in [0, 1], straight (not premultiplied) alpha.
    c2w : (n, 4, 4) float32
        Camera-to-world, OpenGL camera axes (x right, y up, looking down -z).
    fx, fy, cx, cy : (n,) float32
        Pinhole intrinsics in pixels; pixel (i, j) has its centre at (i + 0.5, j + 0.5).
    depth : (n, h, w) float32 or None
        z-depth (along the camera's -z axis), 0 where the pixel sees no surface.
    names : list of str
        ``file_path`` of each frame as written in the JSON.
    instance : (n, h, w) int32 or None
        Object ids (0 = background) where every frame has an ``instance_path``.
    c2w_true : (n, 4, 4) float32 or None
        The poses the images were rendered from, where every frame has ``transform_matrix_true``
        (``c2w`` is then the perturbed one).
    """

    images: np.ndarray
    c2w: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    depth: np.ndarray | None
    names: list[str]
    json_path: Path
    instance: np.ndarray | None = None
    c2w_true: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def intrinsics(self, i: int) -> tuple[float, float, float, float]:
        return float(self.fx[i]), float(self.fy[i]), float(self.cx[i]), float(self.cy[i])


@dataclass
class Dataset:
    """A posed dataset: splits of frames plus the scene's bounds.

    Attributes
    ----------
    root : Path
    splits : dict of str to Frames
    aabb : (2, 3) float32
        Scene box in world units: ``[min_xyz, max_xyz]``.
    near, far : float
        Ray-parameter bounds (z-depth, see ``nerf.rays``).
    mesh_path : Path or None
        Ground-truth mesh in the world frame, where the dataset has one.
    world_to_source : (4, 4) float64
        Maps world (normalised) coordinates back to the mesh's own units (identity if unknown).
    kind : str
        "nerfkit", "blender" or "instant-ngp".
    """

    root: Path
    splits: dict[str, Frames]
    aabb: np.ndarray
    near: float
    far: float
    mesh_path: Path | None = None
    world_to_source: np.ndarray = field(default_factory=lambda: np.eye(4))
    kind: str = "blender"

    @property
    def scale_to_source(self) -> float:
        """Length in source units of one world unit."""
        return float(np.cbrt(abs(np.linalg.det(self.world_to_source[:3, :3]))))


# ----------------------------------------------------------------------------- reading


def _read_json(path: Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read ({e.__class__.__name__})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: top level: expected a JSON object")
    return data


def _num(meta: dict, key: str, where: str, positive: bool = False) -> float | None:
    if key not in meta:
        return None
    v = meta[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DatasetError(f"{where}: {key}: expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise DatasetError(f"{where}: {key}: must be positive, got {v!r}")
    return float(v)


def _matrix(m, where: str) -> np.ndarray:
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: not a 4x4 matrix of numbers") from None
    if a.shape == (3, 4):
        raise DatasetError(f"{where}: 3x4 matrix; expected 4x4 with last row [0, 0, 0, 1]")
    if a.shape != (4, 4):
        raise DatasetError(f"{where}: expected a 4x4 matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DatasetError(f"{where}: matrix has NaN or Inf entries")
    if not np.allclose(a[3], [0, 0, 0, 1], atol=1e-5):
        raise DatasetError(f"{where}: last row must be [0, 0, 0, 1], got {a[3].tolist()}")
    r = a[:3, :3]
    # rigid up to a uniform scale (some exporters scale the camera); the rotation must be proper
    s = np.cbrt(np.linalg.det(r))
    if not (s > 1e-8) or not np.allclose(r.T @ r / s**2, np.eye(3), atol=1e-3):
        raise DatasetError(f"{where}: rotation part is not a rotation (not rigid)")
    return a


def read_image(path: Path, where: str) -> np.ndarray:
    """Read an image as float32 RGBA (h, w, 4) in [0, 1]; see the module docstring for conversions."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        if png16_colour_type(path) is not None:
            return read_png16(path)
        with Image.open(path) as im:
            im.load()
            if im.mode == "F":
                raise DatasetError(f"{where}: {path.name}: float images are not supported")
            rgba = _pil_rgba(im)
    except DatasetError:
        raise
    except PngError as e:
        raise DatasetError(f"{where}: cannot read image {path} ({e})") from None
    except FileNotFoundError:
        raise DatasetError(f"{where}: image file not found: {path}") from None
    except IsADirectoryError:
        raise DatasetError(f"{where}: {path} is a directory, not an image") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, zlib.error) as e:
        raise DatasetError(f"{where}: cannot read image {path} ({e.__class__.__name__}: {e})") from None
    return np.ascontiguousarray(rgba, dtype=np.float32)


def _pil_rgba(im) -> np.ndarray:
    """A loaded PIL image (any mode but F) as float32 RGBA (h, w, 4) in [0, 1]."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        grey = np.asarray(im, dtype=np.float64)
        peak = 65535.0 if im.mode.startswith("I;16") or grey.max() > 255 else 255.0
        return to_rgba((grey / peak).astype(np.float32))
    if im.mode not in ("RGBA", "RGB", "L", "LA"):  # palette and the rest
        im = im.convert("RGBA")
    raw = np.asarray(im)
    return to_rgba(raw.astype(np.float32) / (65535.0 if raw.dtype == np.uint16 else 255.0))


def _resolve_image(root: Path, file_path: str, where: str) -> Path:
    # instant-ngp writes Windows paths on Windows and reads them everywhere ("\\" -> "/")
    p = root / file_path.replace("\\", "/")
    if p.suffix.lower() in IMAGE_EXTS[:-1] and p.is_file():
        return p
    for ext in (".png", ".jpg", ".jpeg"):
        q = p.with_name(p.name + ext)
        if q.is_file():
            return q
    raise DatasetError(f"{where}: file_path {file_path!r}: image file not found under {root}")


_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "camera_angle_x")
# OpenCV's radial-tangential model, in cv2's order (instant-ngp: "k1 k2 p1 p2" in transforms.json)
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


@dataclass
class Camera:
    """Pinhole intrinsics of one frame in pixels (pixel centres at integer + 0.5), and its lens
    distortion ``(k1, k2, p1, p2, k3)`` in OpenCV's model (all 0: none)."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0,) * 5


def _camera(meta: dict, fr: dict, w: int, h: int, where: str, json_path: Path) -> Camera:
    """The frame's camera: per-frame keys override the file-level ones."""
    fm = {**meta, **{k: fr[k] for k in (*_INTRINSIC_KEYS, *DISTORTION_KEYS) if k in fr}}
    fl_x = _num(fm, "fl_x", where, positive=True)
    if fl_x is None:
        ax = _num(fm, "camera_angle_x", where, positive=True)
        if ax is None:
            raise DatasetError(f"{json_path}: missing key 'camera_angle_x' (or 'fl_x')")
        fl_x = 0.5 * w / math.tan(0.5 * ax)
    fl_y = _num(fm, "fl_y", where, positive=True) or fl_x
    cx, cy = _num(fm, "cx", where), _num(fm, "cy", where)
    if fm.get("is_fisheye"):
        raise DatasetError(f"{where}: is_fisheye: fisheye lenses are not supported")
    dist = tuple(_num(fm, k, where) or 0.0 for k in DISTORTION_KEYS)
    return Camera(fl_x, fl_y, w / 2.0 if cx is None else cx, h / 2.0 if cy is None else cy, dist)


def undistort(img: np.ndarray, cam: Camera) -> np.ndarray:
    """The image a distortion-free pinhole camera with the same intrinsics would take.

    Parameters
    ----------
    img : (h, w, c) float32
    cam : Camera, with OpenCV's ``(k1, k2, p1, p2, k3)``

    Returns
    -------
    (h, w, c) float32, bilinear; pixels whose source lies outside the image repeat the border.
    """
    import cv2

    h, w = img.shape[:2]
    # OpenCV puts pixel centres at integers, we at integer + 0.5
    k = np.array([[cam.fx, 0, cam.cx - 0.5], [0, cam.fy, cam.cy - 0.5], [0, 0, 1]], np.float64)
    dist = np.asarray(cam.distortion, np.float64)
    mx, my = cv2.initUndistortRectifyMap(k, dist, None, k, (w, h), cv2.CV_32FC1)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(img.shape).astype(np.float32, copy=False)


def downscale_image(img: np.ndarray, factor: int, nearest: bool = False) -> np.ndarray:
    """``img`` (h, w, ...) at (h // factor, w // factor): area average, or ``nearest`` (depth)."""
    import cv2

    if factor == 1:
        return img
    h, w = img.shape[:2]
    size = (max(w // factor, 1), max(h // factor, 1))
    out = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)
    return out.reshape(size[1], size[0], *img.shape[2:])


def _read_depth(root: Path, fr: dict, shape: tuple[int, int], where: str) -> np.ndarray:
    dp = root / str(fr["depth_path"])
    try:
        d = np.load(dp).astype(np.float32)
    except FileNotFoundError:
        raise DatasetError(f"{where}.depth_path: file not found: {dp}") from None
    except (ValueError, OSError) as e:
        raise DatasetError(f"{where}.depth_path: cannot read {dp} ({e})") from None
    if d.shape != shape:
        raise DatasetError(f"{where}.depth_path: shape {d.shape}, expected {shape}")
    return d


def read_instance(path: Path, where: str = "") -> np.ndarray:
    """An instance mask (8- or 16-bit grey PNG) as ``(h, w) int32`` object ids."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            if im.mode not in ("L", "I;16", "I;16B", "I;16L", "I"):
                raise DatasetError(f"{where}: {path}: expected an 8- or 16-bit grey PNG, got mode {im.mode}")
            return np.asarray(im).astype(np.int32)
    except FileNotFoundError:
        raise DatasetError(f"{where}: file not found: {path}") from None
    except (UnidentifiedImageError, OSError, ValueError, zlib.error) as e:
        raise DatasetError(f"{where}: cannot read {path} ({e.__class__.__name__}: {e})") from None


def write_instance(path: Path, ids: np.ndarray, n_objects: int) -> None:
    """Write ``ids`` ``(h, w)`` (0 = background, 1..n_objects) as a grey PNG: 8-bit for
    ``n_objects <= 255``, else 16-bit (so every frame of a dataset has the same depth)."""
    from PIL import Image

    ids = np.asarray(ids)
    if n_objects > 65535 or ids.min() < 0 or ids.max() > n_objects:
        raise ValueError(f"instance ids must lie in 0..{n_objects} (<= 65535), got {ids.min()}..{ids.max()}")
    if n_objects <= 255:
        Image.fromarray(ids.astype(np.uint8), "L").save(path)
    else:
        Image.fromarray(ids.astype(np.uint16)).save(path)  # mode I;16


def _check_frame(fr, where: str) -> None:
    if not isinstance(fr, dict):
        raise DatasetError(f"{where}: expected an object")
    for key in ("file_path", "transform_matrix"):
        if key not in fr:
            raise DatasetError(f"{where}: missing key {key!r}")
    if not isinstance(fr["file_path"], str):
        raise DatasetError(f"{where}.file_path: expected a string")


def _read_frames(root: Path, json_path: Path, meta: dict, frames: list, load_depth: bool, downscale: int = 1) -> Frames:
    """Read the images, poses and cameras of ``frames``; undistorted, then ``downscale``d."""
    images, c2ws, cams, depths, names, instances, c2ws_true = [], [], [], [], [], [], []
    size = None
    for i, fr in enumerate(frames):
        where = f"{json_path}: frames[{i}]"
        _check_frame(fr, where)
        c2w = _matrix(fr["transform_matrix"], f"{where}.transform_matrix")
        img_path = _resolve_image(root, fr["file_path"], f"{where}.file_path")
        img = read_image(img_path, f"{where}.file_path")
        h, w = img.shape[:2]
        if size is None:
            size = (h, w)
        elif size != (h, w):
            raise DatasetError(f"{where}.file_path: image {img_path.name} is {w}x{h}, others are {size[1]}x{size[0]}")
        cam = _camera(meta, fr, w, h, where, json_path)
        if any(cam.distortion):
            img = undistort(img, cam)
        images.append(downscale_image(img, downscale))
        c2ws.append(c2w)
        cams.append(cam)
        names.append(fr["file_path"])
        if load_depth and "depth_path" in fr:
            depths.append(downscale_image(_read_depth(root, fr, (h, w), where), downscale, True))
        if "instance_path" in fr:
            ids = _read_instance_frame(root, fr, (h, w), where).astype(np.float32)  # exact up to 2**24
            instances.append(downscale_image(ids, downscale, True).astype(np.int32))
        if "transform_matrix_true" in fr:
            c2ws_true.append(_matrix(fr["transform_matrix_true"], f"{where}.transform_matrix_true"))
    if not images or size is None:
        raise DatasetError(f"{json_path}: frames: empty list")
    # pixel-edge coordinates scale with the image: x_small = x * (w_small / w)
    sx, sy = images[0].shape[1] / size[1], images[0].shape[0] / size[0]
    return Frames(
        images=np.stack(images),
        c2w=np.stack(c2ws).astype(np.float32),
        fx=np.asarray([c.fx * sx for c in cams], np.float32),
        fy=np.asarray([c.fy * sy for c in cams], np.float32),
        cx=np.asarray([c.cx * sx for c in cams], np.float32),
        cy=np.asarray([c.cy * sy for c in cams], np.float32),
        depth=np.stack(depths) if len(depths) == len(images) else None,
        names=names,
        json_path=json_path,
        instance=np.stack(instances) if len(instances) == len(images) else None,
        c2w_true=np.stack(c2ws_true).astype(np.float32) if len(c2ws_true) == len(images) else None,
    )


def _read_instance_frame(root: Path, fr: dict, shape: tuple[int, int], where: str) -> np.ndarray:
    if not isinstance(fr["instance_path"], str):
        raise DatasetError(f"{where}.instance_path: expected a string")
    ids = read_instance(root / fr["instance_path"], f"{where}.instance_path")
    if ids.shape != shape:
        raise DatasetError(f"{where}.instance_path: shape {ids.shape}, expected {shape}")
    return ids


def _frames_list(meta: dict, json_path: Path) -> list:
    if "frames" not in meta:
        raise DatasetError(f"{json_path}: missing key 'frames'")
    frames = meta["frames"]
    if not isinstance(frames, list):
        raise DatasetError(f"{json_path}: frames: expected a list")
    if not frames:
        raise DatasetError(f"{json_path}: frames: empty list")
    return frames


def _aabb(meta: dict, where: str) -> np.ndarray:
    aabb = meta.get("aabb")
    if aabb is None:
        return np.array(DEFAULT_AABB)
    try:
        a = np.asarray(aabb, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: aabb: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]]") from None
    if a.shape != (2, 3) or not np.all(np.isfinite(a)) or not np.all(a[1] > a[0]):
        raise DatasetError(f"{where}: aabb: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min")
    return a


def _near_far(meta: dict, where: str, near=DEFAULT_NEAR, far=DEFAULT_FAR) -> tuple[float, float]:
    n, f = _num(meta, "near", where), _num(meta, "far", where)
    near, far = (near if n is None else n), (far if f is None else f)
    if not (0 <= near < far):
        raise DatasetError(f"{where}: near/far: need 0 <= near < far, got {near}, {far}")
    return near, far


def _scene_bounds(meta: dict, where: str):
    """aabb (2, 3), near, far of ours and the original NeRF-synthetic scenes."""
    near, far = _near_far(meta, where)
    return _aabb(meta, where).astype(np.float32), near, far


NGP_SCALE = 0.33  # instant-ngp's NERF_SCALE: the default "scale"
NGP_OFFSET = (0.5, 0.5, 0.5)  # its default "offset"
NGP_NEAR = 0.1  # its training near_distance, in the units of its unit cube


def ngp_scale_offset(meta: dict, where: str) -> tuple[float, np.ndarray]:
    """instant-ngp's map of the file's world into its unit cube: ``x_ngp = x * scale + offset``
    (before its cyclic axis permutation, which does not move a cube centred at 0.5).

    ``scale`` (default 0.33) and ``offset`` (a number or 3 numbers, default 0.5) as in the file;
    an ``aabb`` in the file instead maps that box's centre to 0.5 and its largest side to 1
    (instant-ngp's ``src/nerf_loader.cu``).
    """
    if "aabb" in meta:
        a = _aabb(meta, where)
        scale = 1.0 / max(float(np.max(a[1] - a[0])), 1e-6)
        return scale, 0.5 - 0.5 * (a[0] + a[1]) * scale
    scale = _num(meta, "scale", where, positive=True) or NGP_SCALE
    off = meta.get("offset", NGP_OFFSET)
    try:
        offset = np.broadcast_to(np.asarray(off, dtype=np.float64), (3,)).copy()
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: offset: expected a number or [x, y, z], got {off!r}") from None
    if not np.all(np.isfinite(offset)):
        raise DatasetError(f"{where}: offset: expected finite numbers, got {off!r}")
    return float(scale), offset


def ngp_bounds(meta: dict, where: str, c2w: np.ndarray) -> tuple[np.ndarray, float, float]:
    """aabb, near, far of an instant-ngp capture, in the file's own world units.

    instant-ngp traces rays through a cube of side ``aabb_scale`` (default 1) centred at 0.5 in
    its unit-cube frame (``docs/nerf_dataset_tips.md``); this is that cube mapped back with
    :func:`ngp_scale_offset`. ``near`` is its training near distance (0.1 of its units),
    ``far`` the largest distance from a camera centre (``c2w`` (n, 4, 4)) to a box corner;
    ``near`` / ``far`` in the file win.
    """
    scale, offset = ngp_scale_offset(meta, where)
    side = _num(meta, "aabb_scale", where, positive=True) or 1.0
    lo, hi = (0.5 - side / 2 - offset) / scale, (0.5 + side / 2 - offset) / scale
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    centres = np.asarray(c2w, np.float64)[:, :3, 3]
    reach = float(np.max(np.linalg.norm(centres[:, None] - corners[None], axis=-1)))
    near, far = _near_far(meta, where, NGP_NEAR / scale, max(reach, NGP_NEAR / scale * 2))
    return np.stack([lo, hi]).astype(np.float32), near, far


MAX_BOX_REACH = 100.0  # how many times the region that the rays reach a scene box may span


def check_box_reach(aabb: np.ndarray, far: float, centres: np.ndarray, where: str) -> None:
    """Refuse a scene box that no grid can cover usefully (a :class:`DatasetError` on ``aabb``).

    Every ray ends within ``far`` of its camera, so all that the images see lies in the box of the
    camera centres padded by ``far``. A scene box more than :data:`MAX_BOX_REACH` times that region
    along an axis (``aabb`` corners of 1e12 on a scene seen from 4 units) would spend every voxel
    of a grid on space no ray reaches, and its sizes overflow the grids' integer arithmetic.

    Parameters
    ----------
    aabb : (2, 3) scene box
    far : float
    centres : (n, 3) camera centres, world frame
    """
    lo = np.min(centres, axis=0) - far
    hi = np.max(centres, axis=0) + far
    side = np.asarray(aabb[1], np.float64) - np.asarray(aabb[0], np.float64)
    reach = hi - lo
    ratio = side / np.maximum(reach, 1e-12)
    if np.any(ratio > MAX_BOX_REACH) or not np.all(np.isfinite(side)):
        axis = int(np.argmax(ratio))
        raise DatasetError(
            f"{where}: aabb: side {side[axis]:.3g} along {'xyz'[axis]} is {ratio[axis]:.3g} times the region the "
            f"cameras' rays reach ({reach[axis]:.3g}: camera centres +- far {far:.3g}); no grid can cover it "
            f"(at most {MAX_BOX_REACH:g} times)"
        )
    if np.any(np.asarray(aabb[0]) > hi) or np.any(np.asarray(aabb[1]) < lo):
        raise DatasetError(f"{where}: aabb: the scene box lies beyond every camera's far distance ({far:.3g})")


def detect_kind(root: Path) -> str:
    """'nerfkit' or 'blender' (per-split JSONs) or 'instant-ngp' (one transforms.json)."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: dataset directory does not exist")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    if (root / "transforms_train.json").is_file():
        return "nerfkit" if (root / "scene.json").is_file() else "blender"
    if (root / "transforms.json").is_file():
        return "instant-ngp"
    raise DatasetError(f"{root}: not a known dataset format (no transforms_train.json or transforms.json)")


def load_dataset(
    root: str | Path,
    splits: tuple[str, ...] = SPLITS,
    load_depth: bool = True,
    downscale: int = 1,
) -> Dataset:
    """Read a dataset folder (ours, original NeRF-synthetic, or instant-ngp JSON).

    Splits that have no JSON are left out (``val`` falls back to ``test`` and vice versa), but
    ``train`` must exist when asked for. Images with lens distortion are undistorted; with
    ``downscale`` N every image is N times smaller (area average; intrinsics scaled to match).
    Errors are :class:`DatasetError` naming file and field.
    """
    root = Path(root)
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise DatasetError(f"{root}: downscale: must be a whole number >= 1, got {downscale!r}")
    kind = detect_kind(root)
    if kind == "instant-ngp":
        out, meta, where = _read_ngp_splits(root, splits, load_depth, downscale)
        c2w = np.concatenate([f.c2w for f in out.values()]) if out else np.eye(4)[None]
        aabb, near, far = ngp_bounds(meta, where, c2w)
    else:
        out, meta, where = _read_split_files(root, splits, load_depth, downscale)
        aabb, near, far = _scene_bounds(meta, where)
    if out:
        check_box_reach(aabb, far, np.concatenate([f.c2w for f in out.values()])[:, :3, 3], where)
    mesh_path = None
    if isinstance(meta.get("mesh_path"), str):
        mp = root / meta["mesh_path"]
        mesh_path = mp if mp.is_file() else None
    return Dataset(
        root=root,
        splits=out,
        aabb=aabb,
        near=near,
        far=far,
        mesh_path=mesh_path,
        world_to_source=_world_to_source(root),
        kind=kind,
    )


def _read_ngp_splits(root: Path, splits, load_depth: bool, downscale: int):
    """instant-ngp's one ``transforms.json``: every 8th frame is held out for val and test."""
    jp = root / "transforms.json"
    meta = _read_json(jp)
    frames = _frames_list(meta, jp)
    held = [f for i, f in enumerate(frames) if i % 8 == 0 and len(frames) > 1]
    train = [f for i, f in enumerate(frames) if not (i % 8 == 0 and len(frames) > 1)]
    parts = {"train": train, "val": held, "test": held}
    out: dict[str, Frames] = {}
    for s in splits:
        if parts.get(s):
            same = s == "test" and "val" in out  # the same held-out frames: read them once
            out[s] = out["val"] if same else _read_frames(root, jp, meta, parts[s], load_depth, downscale)
    if not out:
        raise DatasetError(f"{root}: none of the splits {splits} found")
    return out, meta, str(jp)


def _read_split_files(root: Path, splits, load_depth: bool, downscale: int):
    """Ours and NeRF-synthetic: one ``transforms_<split>.json`` per split."""
    out: dict[str, Frames] = {}
    first_meta, first_where = None, None
    for s in splits:
        jp = root / f"transforms_{s}.json"
        if not jp.is_file():
            if s == "train":
                raise DatasetError(f"{jp}: file not found")
            continue
        meta = _read_json(jp)
        out[s] = _read_frames(root, jp, meta, _frames_list(meta, jp), load_depth, downscale)
        if first_meta is None:
            first_meta, first_where = meta, str(jp)
    for a, b in (("val", "test"), ("test", "val")):
        if a in splits and a not in out and b in out:
            out[a] = out[b]
    if first_meta is None:
        raise DatasetError(f"{root}: none of the splits {splits} found")
    return out, first_meta, first_where


def _world_to_source(root: Path) -> np.ndarray:
    """``scene.json``'s normalization.world_to_source, identity where there is none."""
    scene_json = root / "scene.json"
    if not scene_json.is_file():
        return np.eye(4)
    norm = _read_json(scene_json).get("normalization", {})
    if "world_to_source" not in norm:
        return np.eye(4)
    w2s = np.asarray(norm["world_to_source"], dtype=np.float64)
    if w2s.shape != (4, 4) or not np.all(np.isfinite(w2s)):
        raise DatasetError(f"{scene_json}: normalization.world_to_source: expected a finite 4x4 matrix")
    return w2s


def scene_background(root: str | Path) -> str | None:
    """``scene.json``'s ``background`` (white, black or transparent: the RGB stored under alpha 0),
    None where the dataset has no scene.json or it names none."""
    scene_json = Path(root) / "scene.json"
    if not scene_json.is_file():
        return None
    bg = _read_json(scene_json).get("background")
    if bg is not None and bg not in ("white", "black", "transparent"):
        raise DatasetError(f"{scene_json}: background: expected white, black or transparent, got {bg!r}")
    return bg


# ----------------------------------------------------------------------------- writing


def split_json(
    frames: list[dict],
    width: int,
    height: int,
    fl_x: float,
    fl_y: float,
    cx: float,
    cy: float,
    aabb: np.ndarray,
    near: float,
    far: float,
    mesh_path: str | None,
) -> dict:
    """The transforms JSON of one split (see the module docstring for every key).

    ``frames`` items hold ``file_path`` (relative, no extension), ``transform_matrix`` (4x4 c2w,
    OpenGL) and optionally ``depth_path`` / ``normal_path`` / ``instance_path`` and
    ``transform_matrix_true`` (the rendered pose where ``transform_matrix`` is perturbed).
    """
    meta = {
        "camera_angle_x": 2.0 * math.atan(0.5 * width / fl_x),
        "camera_angle_y": 2.0 * math.atan(0.5 * height / fl_y),
        "fl_x": float(fl_x),
        "fl_y": float(fl_y),
        "cx": float(cx),
        "cy": float(cy),
        "w": int(width),
        "h": int(height),
        "aabb": np.asarray(aabb, dtype=float).tolist(),
        "near": float(near),
        "far": float(far),
        "depth_type": "z",
        "camera_convention": "opengl",
        "frames": [],
    }
    if mesh_path is not None:
        meta["mesh_path"] = mesh_path
    for fr in frames:
        item = dict(fr)
        for key in ("transform_matrix", "transform_matrix_true"):
            if key in fr:
                item[key] = np.asarray(fr[key], dtype=float).tolist()
        meta["frames"].append(item)
    return meta


def write_json(path: Path, data: dict) -> None:
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
