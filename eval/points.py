"""Point-cloud files for ``eval geometry --points``: another method's geometry as points.

Formats (by extension):

* ``.ply``: the ``vertex`` element's ``x, y, z`` (binary or ASCII; colours and any other
  properties, e.g. a 3D Gaussian splatting ``point_cloud.ply``'s ``f_dc_*``, ``opacity``,
  ``scale_*``, ``rot_*``, are ignored; a PLY with faces gives its vertices). Normals are read
  from ``nx, ny, nz`` where every point has a finite non-zero one (3D Gaussian splatting writes
  zeros there: no normals).
* ``.npy``: a float array of shape (n, 3).
* ``.xyz``, ``.txt``: whitespace-separated text, one point a line; the first three columns are
  x, y, z (further columns, e.g. colours, are ignored; no normals).

Errors are ``ValueError`` / ``FileNotFoundError`` naming the file and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

POINT_EXTS = (".ply", ".npy", ".xyz", ".txt")


def load_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """A point cloud file as points and (where the file has usable ones) unit normals.

    Returns
    -------
    points : (n, 3) float64, n >= 1, finite
    normals : (n, 3) float64 unit vectors, or None
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: point cloud file not found")
    ext = path.suffix.lower()
    if ext == ".ply":
        pts, nrm, field = _read_ply(path)
    elif ext == ".npy":
        pts, nrm, field = _read_npy(path), None, "array"
    elif ext in (".xyz", ".txt"):
        pts, nrm, field = _read_text(path), None, "columns 1-3"
    else:
        raise ValueError(f"{path}: unsupported point cloud extension {ext!r} (use {', '.join(POINT_EXTS)})")
    if len(pts) == 0:
        raise ValueError(f"{path}: {field}: no points")
    bad = int((~np.isfinite(pts).all(1)).sum())
    if bad:
        raise ValueError(f"{path}: {field}: {bad} of {len(pts)} points have NaN or Inf coordinates")
    return pts, nrm


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None, str]:
    import trimesh

    try:
        geom = trimesh.load(path, file_type="ply", process=False)
    except Exception as e:  # noqa: BLE001 - any loader failure is a bad file
        raise ValueError(f"{path}: cannot load PLY ({e.__class__.__name__}: {e})") from None
    field = "vertex x, y, z"
    if not hasattr(geom, "vertices"):  # an empty PLY loads as an empty Scene
        return np.zeros((0, 3)), None, field
    pts = np.asarray(geom.vertices, np.float64).reshape(-1, 3)
    # trimesh keeps every vertex property: a structured array (binary PLY) or a dict (ASCII)
    raw = geom.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    names = raw.keys() if isinstance(raw, dict) else getattr(getattr(raw, "dtype", None), "names", None) or ()
    if not {"nx", "ny", "nz"} <= set(names):
        return pts, None, field
    nrm = np.stack([np.asarray(raw[k], np.float64).reshape(-1) for k in ("nx", "ny", "nz")], -1)
    if nrm.shape != pts.shape:
        return pts, None, field
    length = np.linalg.norm(nrm, axis=1)
    if not (np.isfinite(length).all() and (length > 1e-12).all()):
        return pts, None, field
    return pts, nrm / length[:, None], field


def _read_npy(path: Path) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: cannot read .npy ({e})") from None
    if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{path}: array: shape {a.shape} dtype {a.dtype}, expected numbers of shape (n, 3)")
    return a.astype(np.float64)


def _read_text(path: Path) -> np.ndarray:
    try:
        a = np.loadtxt(path, ndmin=2, comments="#")
    except (ValueError, OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read point text ({e})") from None
    if a.size == 0:
        return np.zeros((0, 3))
    if a.shape[1] < 3:
        raise ValueError(f"{path}: columns 1-3: {a.shape[1]} columns, expected x y z")
    return a[:, :3].astype(np.float64)


def subsample(points: np.ndarray, normals: np.ndarray | None, n_max: int, seed: int = 0):
    """At most ``n_max`` of ``points (n, 3)`` (and their normals): all of them when there are
    few enough, else a seeded random subset without replacement, in file order."""
    if len(points) <= n_max:
        return points, normals
    idx = np.sort(np.random.default_rng(seed).choice(len(points), int(n_max), replace=False))
    return points[idx], None if normals is None else normals[idx]


__all__ = [
    "POINT_EXTS",
    "load_points",
    "subsample",
]
