"""The dataset format: the one module that reads, writes and validates posed datasets.

Layout (NeRF-synthetic / "Blender" convention, read by every NeRF trainer)::

    DIR/transforms_{train,val,test}.json
    DIR/{train,val,test}/r_000.png          RGBA, 8-bit, straight alpha
    DIR/{train,val,test}/r_000_depth.npy    float32 (H, W) z-depth, 0 where nothing was hit
    DIR/{train,val,test}/r_000_normal.png   optional, world-frame normals as (n + 1) / 2
    DIR/mesh.ply                            ground-truth mesh in the cameras' world frame
    DIR/scene.json                          generator settings, seed, versions, normalisation

Each transforms JSON holds ``camera_angle_x`` and ``frames`` (``file_path`` relative to DIR,
without extension, and ``transform_matrix``: the 4x4 camera-to-world ``c2w``, OpenGL camera axes:
x right, y up, the camera looks down -z). Ours adds the intrinsics ``fl_x, fl_y, cx, cy, w, h``
(pixels; pixel centres at integer + 0.5), the scene ``aabb`` ``[[xmin, ymin, zmin], [xmax, ymax,
zmax]]``, ``near``, ``far``, ``depth_type`` ("z": distance along the camera's -z axis, not along
the ray) and ``mesh_path``. Per frame, ``depth_path`` (and ``normal_path``) where written.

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

from datagen.errors import DatasetError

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
        raise DatasetError(f"{path}: file not found")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read ({e.__class__.__name__})")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON (line {e.lineno}: {e.msg})")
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
        raise DatasetError(f"{where}: not a 4x4 matrix of numbers")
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
        png16 = _png16_header(path)
        if png16 is not None:
            # 16-bit PNGs: PIL (and imageio, which uses PIL) reduce RGB, RGBA and LA to 8 bits
            return _read_png16(path, where)
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                a = np.asarray(im, dtype=np.float64)
                peak = 65535.0 if mode.startswith("I;16") or a.max() > 255 else 255.0
                g = (a / peak).astype(np.float32)
                rgba = np.stack([g, g, g, np.ones_like(g)], -1)
            elif mode == "F":
                raise DatasetError(f"{where}: {path.name}: float images are not supported")
            else:
                if mode == "P":
                    im = im.convert("RGBA")
                elif mode not in ("RGBA", "RGB", "L", "LA"):
                    im = im.convert("RGBA")
                a = np.asarray(im)
                if a.dtype == np.uint16:
                    a = a.astype(np.float32) / 65535.0
                else:
                    a = a.astype(np.float32) / 255.0
                if a.ndim == 2:
                    a = a[..., None]
                c = a.shape[-1]
                if c == 1:
                    rgba = np.concatenate([a, a, a, np.ones_like(a)], -1)
                elif c == 2:
                    rgba = np.concatenate([a[..., :1]] * 3 + [a[..., 1:]], -1)
                elif c == 3:
                    rgba = np.concatenate([a, np.ones_like(a[..., :1])], -1)
                else:
                    rgba = a[..., :4]
    except DatasetError:
        raise
    except FileNotFoundError:
        raise DatasetError(f"{where}: image file not found: {path}")
    except IsADirectoryError:
        raise DatasetError(f"{where}: {path} is a directory, not an image")
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, zlib.error) as e:
        raise DatasetError(f"{where}: cannot read image {path} ({e.__class__.__name__}: {e})")
    return np.ascontiguousarray(rgba, dtype=np.float32)


_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG16_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> samples per pixel
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
          (0, 1, 1, 2))  # (x0, y0, dx, dy) of each interlace pass


def _png16_header(path: Path):
    """The IHDR colour type of a 16-bit RGB, grey+alpha or RGBA PNG, else None (PIL reads the rest,
    16-bit grey included, without loss)."""
    with open(path, "rb") as fh:
        head = fh.read(33)
    if len(head) >= 26 and head[:8] == _PNG_SIG and head[12:16] == b"IHDR" and head[24] == 16:
        return head[25] if head[25] in (2, 4, 6) else None
    return None


def _unfilter(rows: np.ndarray, bpp: int) -> np.ndarray:
    """Undo the PNG row filters: rows (h, 1 + stride) uint8 with the filter byte first."""
    h, stride = rows.shape[0], rows.shape[1] - 1
    out = np.zeros((h, stride), np.int32)
    prev = np.zeros(stride, np.int32)
    for y in range(h):
        f = int(rows[y, 0])
        line = rows[y, 1:].astype(np.int32)
        if f == 0:
            cur = line
        elif f == 1:  # sub: a running sum along the row, per byte of the pixel
            cur = np.cumsum(line.reshape(-1, bpp), axis=0).reshape(-1) & 255
        elif f == 2:  # up
            cur = (line + prev) & 255
        elif f in (3, 4):  # average, Paeth: sequential along the row
            cur = line.copy()
            for x in range(0, stride, bpp):
                up = prev[x:x + bpp]
                left = cur[x - bpp:x] if x else np.zeros(bpp, np.int32)
                if f == 3:
                    pred = (left + up) >> 1
                else:
                    ul = prev[x - bpp:x] if x else np.zeros(bpp, np.int32)
                    p = left + up - ul
                    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - ul)
                    pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
                cur[x:x + bpp] = (cur[x:x + bpp] + pred) & 255
        else:
            raise ValueError(f"bad PNG filter type {f} in row {y}")
        out[y] = cur
        prev = cur
    return out.astype(np.uint8)


def _read_png16(path: Path, where: str) -> np.ndarray:
    """A 16-bit PNG (grey, RGB, grey+alpha, RGBA) as float32 RGBA, each sample / 65535."""
    import struct

    data = path.read_bytes()
    pos, ihdr, idat = 8, None, []
    while pos + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if len(body) < n:
            raise DatasetError(f"{where}: cannot read image {path} (truncated PNG chunk {kind!r})")
        if kind == b"IHDR":
            ihdr = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + n
    if ihdr is None or len(ihdr) != 13 or not idat:
        raise DatasetError(f"{where}: cannot read image {path} (PNG without IHDR or IDAT)")
    w, h, _, ctype, _, _, interlace = struct.unpack(">IIBBBBB", ihdr)
    ch = _PNG16_CHANNELS[ctype]
    bpp = 2 * ch
    raw = zlib.decompress(b"".join(idat))
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    out = np.zeros((h, w, ch), np.uint16)
    pos = 0
    for x0, y0, dx, dy in passes:
        pw, ph = len(range(x0, w, dx)), len(range(y0, h, dy))
        if pw == 0 or ph == 0:
            continue
        n = ph * (1 + pw * bpp)
        if len(raw) < pos + n:
            raise DatasetError(f"{where}: cannot read image {path} (truncated PNG image data)")
        rows = np.frombuffer(raw, np.uint8, n, pos).reshape(ph, 1 + pw * bpp)
        pos += n
        px = _unfilter(rows, bpp).reshape(ph, pw, ch, 2).astype(np.uint16)
        out[y0::dy, x0::dx] = (px[..., 0] << 8) | px[..., 1]
    a = out.astype(np.float32) / 65535.0
    one = np.ones_like(a[..., :1])
    if ch == 1:
        return np.concatenate([a, a, a, one], -1)
    if ch == 2:
        return np.concatenate([a[..., :1]] * 3 + [a[..., 1:]], -1)
    if ch == 3:
        return np.concatenate([a, one], -1)
    return np.ascontiguousarray(a)


def _read_image_any(path: Path, where: str) -> np.ndarray:
    return read_image(path, where)


def _resolve_image(root: Path, file_path: str, where: str) -> Path:
    if "\\" in file_path:
        raise DatasetError(
            f"{where}: file_path {file_path!r} uses backslashes; use forward slashes"
        )
    p = root / file_path
    if p.suffix.lower() in IMAGE_EXTS[:-1] and p.is_file():
        return p
    for ext in (".png", ".jpg", ".jpeg"):
        q = p.with_name(p.name + ext)
        if q.is_file():
            return q
    raise DatasetError(f"{where}: file_path {file_path!r}: image file not found under {root}")


def _read_frames(root: Path, json_path: Path, meta: dict, frames: list, load_depth: bool) -> Frames:
    jname = json_path.name
    images, c2ws, fxs, fys, cxs, cys, depths, names = [], [], [], [], [], [], [], []
    angle_x = _num(meta, "camera_angle_x", jname, positive=True)
    size = None
    for i, fr in enumerate(frames):
        where = f"{json_path}: frames[{i}]"
        if not isinstance(fr, dict):
            raise DatasetError(f"{where}: expected an object")
        if "file_path" not in fr:
            raise DatasetError(f"{where}: missing key 'file_path'")
        if "transform_matrix" not in fr:
            raise DatasetError(f"{where}: missing key 'transform_matrix'")
        if not isinstance(fr["file_path"], str):
            raise DatasetError(f"{where}.file_path: expected a string")
        c2w = _matrix(fr["transform_matrix"], f"{where}.transform_matrix")
        img_path = _resolve_image(root, fr["file_path"], f"{where}.file_path")
        img = _read_image_any(img_path, f"{where}.file_path")
        h, w = img.shape[:2]
        if size is None:
            size = (h, w)
        elif size != (h, w):
            raise DatasetError(
                f"{where}.file_path: image {img_path.name} is {w}x{h}, others are {size[1]}x{size[0]}"
            )
        # intrinsics: per frame overrides the file-level values
        fm = {**meta, **{k: fr[k] for k in ("fl_x", "fl_y", "cx", "cy", "camera_angle_x") if k in fr}}
        fl_x = _num(fm, "fl_x", where, positive=True)
        ax = _num(fm, "camera_angle_x", where, positive=True) or angle_x
        if fl_x is None:
            if ax is None:
                raise DatasetError(f"{json_path}: missing key 'camera_angle_x' (or 'fl_x')")
            fl_x = 0.5 * w / math.tan(0.5 * ax)
        fl_y = _num(fm, "fl_y", where, positive=True) or fl_x
        cx = _num(fm, "cx", where)
        cy = _num(fm, "cy", where)
        images.append(img)
        c2ws.append(c2w)
        fxs.append(fl_x)
        fys.append(fl_y)
        cxs.append(w / 2.0 if cx is None else cx)
        cys.append(h / 2.0 if cy is None else cy)
        names.append(fr["file_path"])
        if load_depth and "depth_path" in fr:
            dp = root / str(fr["depth_path"])
            try:
                d = np.load(dp).astype(np.float32)
            except FileNotFoundError:
                raise DatasetError(f"{where}.depth_path: file not found: {dp}")
            except (ValueError, OSError) as e:
                raise DatasetError(f"{where}.depth_path: cannot read {dp} ({e})")
            if d.shape != (h, w):
                raise DatasetError(f"{where}.depth_path: shape {d.shape}, expected {(h, w)}")
            depths.append(d)
    if not images:
        raise DatasetError(f"{json_path}: frames: empty list")
    depth = np.stack(depths) if len(depths) == len(images) else None
    return Frames(
        images=np.stack(images),
        c2w=np.stack(c2ws).astype(np.float32),
        fx=np.asarray(fxs, np.float32),
        fy=np.asarray(fys, np.float32),
        cx=np.asarray(cxs, np.float32),
        cy=np.asarray(cys, np.float32),
        depth=depth,
        names=names,
        json_path=json_path,
    )


def _frames_list(meta: dict, json_path: Path) -> list:
    if "frames" not in meta:
        raise DatasetError(f"{json_path}: missing key 'frames'")
    frames = meta["frames"]
    if not isinstance(frames, list):
        raise DatasetError(f"{json_path}: frames: expected a list")
    if not frames:
        raise DatasetError(f"{json_path}: frames: empty list")
    return frames


def _scene_bounds(meta: dict, where: str):
    aabb = meta.get("aabb")
    if aabb is not None:
        try:
            a = np.asarray(aabb, dtype=np.float64)
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: aabb: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]]")
        if a.shape != (2, 3) or not np.all(np.isfinite(a)) or not np.all(a[1] > a[0]):
            raise DatasetError(f"{where}: aabb: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min")
    elif "aabb_scale" in meta:  # instant-ngp: a cube of side aabb_scale around the origin
        s = _num(meta, "aabb_scale", where, positive=True)
        a = np.array([[-s / 2] * 3, [s / 2] * 3])
    else:
        a = np.array(DEFAULT_AABB)
    near = _num(meta, "near", where)
    far = _num(meta, "far", where)
    near = DEFAULT_NEAR if near is None else near
    far = DEFAULT_FAR if far is None else far
    if not (0 <= near < far):
        raise DatasetError(f"{where}: near/far: need 0 <= near < far, got {near}, {far}")
    return a.astype(np.float32), near, far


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
    raise DatasetError(
        f"{root}: not a known dataset format (no transforms_train.json or transforms.json)"
    )


def load_dataset(
    root: str | Path, splits: tuple[str, ...] = SPLITS, load_depth: bool = True
) -> Dataset:
    """Read a dataset folder (ours, original NeRF-synthetic, or instant-ngp JSON).

    Splits that have no JSON are left out (``val`` falls back to ``test`` and vice versa), but
    ``train`` must exist when asked for. Errors are :class:`DatasetError` naming file and field.
    """
    root = Path(root)
    kind = detect_kind(root)
    out: dict[str, Frames] = {}
    first_meta, first_where = None, None
    if kind == "instant-ngp":
        jp = root / "transforms.json"
        meta = _read_json(jp)
        frames = _frames_list(meta, jp)
        held = [f for i, f in enumerate(frames) if i % 8 == 0 and len(frames) > 1]
        train = [f for i, f in enumerate(frames) if not (i % 8 == 0 and len(frames) > 1)]
        parts = {"train": train, "val": held, "test": held}
        for s in splits:
            if parts.get(s):
                out[s] = _read_frames(root, jp, meta, parts[s], load_depth)
        first_meta, first_where = meta, str(jp)
    else:
        for s in splits:
            jp = root / f"transforms_{s}.json"
            if not jp.is_file():
                if s == "train":
                    raise DatasetError(f"{jp}: file not found")
                continue
            meta = _read_json(jp)
            out[s] = _read_frames(root, jp, meta, _frames_list(meta, jp), load_depth)
            if first_meta is None:
                first_meta, first_where = meta, str(jp)
        for a, b in (("val", "test"), ("test", "val")):
            if a in splits and a not in out and b in out:
                out[a] = out[b]
    if first_meta is None:
        raise DatasetError(f"{root}: none of the splits {splits} found")
    aabb, near, far = _scene_bounds(first_meta, first_where)
    mesh_path = None
    if isinstance(first_meta.get("mesh_path"), str):
        mp = root / first_meta["mesh_path"]
        mesh_path = mp if mp.is_file() else None
    w2s = np.eye(4)
    scene_json = root / "scene.json"
    if scene_json.is_file():
        sj = _read_json(scene_json)
        norm = sj.get("normalization", {})
        if "world_to_source" in norm:
            w2s = np.asarray(norm["world_to_source"], dtype=np.float64)
            if w2s.shape != (4, 4) or not np.all(np.isfinite(w2s)):
                raise DatasetError(f"{scene_json}: normalization.world_to_source: expected a finite 4x4 matrix")
    return Dataset(root=root, splits=out, aabb=aabb, near=near, far=far,
                   mesh_path=mesh_path, world_to_source=w2s, kind=kind)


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
    OpenGL) and optionally ``depth_path`` / ``normal_path``.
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
        item["transform_matrix"] = np.asarray(fr["transform_matrix"], dtype=float).tolist()
        meta["frames"].append(item)
    return meta


def write_json(path: Path, data: dict) -> None:
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
