"""The 3D view's data: the mesh capped by vertex clustering, the training cameras as frustum
segments, and both as base64 buffers for the page."""

from __future__ import annotations

import base64
import math
from pathlib import Path

import numpy as np


def decimate_vertex_clustering(
    vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, max_faces: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Cap a mesh at ``max_faces`` faces by vertex clustering on a regular grid.

    Vertices in one cell of a cubic grid become their mean (position and colour); faces whose
    corners fall in fewer than three cells are dropped, and duplicates are removed. The cell is
    the smallest (by bisection on its size) that leaves at most ``max_faces`` faces.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    colors : (n, c) uint8 or None
    max_faces : int, >= 1

    Returns
    -------
    vertices (n', 3) float32, faces (m', 3) int64 with m' <= max_faces, colors (n', c) uint8 or None.
    A mesh already within the cap is returned unchanged (as float32 / int64).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) <= max_faces:
        return v.astype(np.float32), f, colors
    lo = v.min(0)
    ext = float(np.max(v.max(0) - lo)) or 1.0
    small, big = ext / 4096, ext / 2
    best = _cluster(v, f, lo, big)
    for _ in range(18):
        mid = math.sqrt(small * big)
        inv, ff = _cluster(v, f, lo, mid)
        if len(ff) <= max_faces:
            big, best = mid, (inv, ff)
        else:
            small = mid
        if big / small < 1.03:
            break
    return _merge_clusters(v, colors, *best)


def _cluster(v: np.ndarray, f: np.ndarray, lo: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Cluster index of each vertex (cells of side ``cell`` from ``lo``) and the faces between
    three different clusters, each once, in their first order."""
    q = np.floor((v - lo) / cell).astype(np.int64)
    n = int(q.max()) + 2
    key = (q[:, 0] * n + q[:, 1]) * n + q[:, 2]
    _, inv = np.unique(key, return_inverse=True)
    ff = inv.reshape(-1)[f]
    ok = (ff[:, 0] != ff[:, 1]) & (ff[:, 1] != ff[:, 2]) & (ff[:, 0] != ff[:, 2])
    ff = ff[ok]
    srt = np.sort(ff, 1)
    if len(inv) and int(inv.max()) < 2**21:  # pack the sorted corners into one int64 key
        _, first = np.unique((srt[:, 0] << 42) | (srt[:, 1] << 21) | srt[:, 2], return_index=True)
    else:
        _, first = np.unique(srt, axis=0, return_index=True)
    return inv.reshape(-1), ff[np.sort(first)]


def _merge_clusters(v: np.ndarray, colors, inv: np.ndarray, ff: np.ndarray):
    """Each used cluster becomes one vertex at the mean position (and colour) of its vertices."""
    k = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=k).astype(np.float64)[:, None]
    pos = np.stack([np.bincount(inv, v[:, d], k) for d in range(3)], 1) / cnt
    col = None
    if colors is not None:
        c = np.asarray(colors, np.float64)
        col = np.stack([np.bincount(inv, c[:, d], k) for d in range(c.shape[1])], 1) / cnt
        col = np.clip(np.round(col), 0, 255).astype(np.uint8)
    used = np.unique(ff)  # drop clusters that no face uses
    remap = np.full(k, -1, np.int64)
    remap[used] = np.arange(len(used))
    return pos[used].astype(np.float32), remap[ff], (col[used] if col is not None else None)


def frustum_segments(c2w: np.ndarray, fx, fy, cx, cy, width: int, height: int, depth: float) -> np.ndarray:
    """Line segments of camera frustums (apex to the four image corners, and the image rectangle).

    Parameters
    ----------
    c2w : (n, 4, 4) float, camera-to-world, OpenGL axes (x right, y up, looking down -z)
    fx, fy, cx, cy : (n,) float, pinhole intrinsics in pixels
    width, height : int
    depth : float
        z-depth (world units) of the drawn image rectangle.

    Returns
    -------
    (n, 8, 2, 3) float32 world-frame segment end points.
    """
    c2w = np.asarray(c2w, np.float64)
    n = len(c2w)
    u = np.array([0.0, width, width, 0.0])
    v = np.array([0.0, 0.0, height, height])
    fx, fy, cx, cy = (np.broadcast_to(np.asarray(a, np.float64), (n,))[:, None] for a in (fx, fy, cx, cy))
    x = (u[None] - cx) / fx * depth
    y = -(v[None] - cy) / fy * depth
    cam = np.stack([x, y, np.full_like(x, -depth)], -1)  # (n, 4, 3)
    corners = np.einsum("nij,nkj->nki", c2w[:, :3, :3], cam) + c2w[:, None, :3, 3]
    apex = np.broadcast_to(c2w[:, None, :3, 3], (n, 4, 3))
    rays = np.stack([apex, corners], 2)
    rect = np.stack([corners, np.roll(corners, -1, axis=1)], 2)
    return np.concatenate([rays, rect], 1).astype(np.float32)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def scene_payload(mesh_path: Path | None, cams: dict | None, max_faces: int) -> dict:
    """Arrays of the 3D view, base64 of little-endian float32 / uint32 / uint8 buffers."""
    out: dict = {"mesh": None, "cameras": None}
    pts = []
    if mesh_path is not None:
        from nerfkit.mesh import load_mesh

        m = load_mesh(mesh_path)
        colors = None
        vc = getattr(m.visual, "vertex_colors", None) if m.visual.kind == "vertex" else None
        if vc is not None and len(vc) == len(m.vertices):
            colors = np.asarray(vc)[:, :3].astype(np.uint8)
        v, f, c = decimate_vertex_clustering(m.vertices, m.faces, colors, max_faces)
        out["mesh"] = {
            "positions": _b64(v.astype("<f4")),
            "faces": _b64(f.astype("<u2" if len(v) < 2**16 else "<u4")),
            "index_bits": 16 if len(v) < 2**16 else 32,
            "colors": _b64(c) if c is not None else None,
            "n_vertices": len(v),
            "n_faces": len(f),
            "n_faces_file": len(m.faces),
        }
        pts.append(v)
    if cams is not None:
        seg = cams["segments"]
        out["cameras"] = {
            "segments": _b64(seg.reshape(-1, 3).astype("<f4")),
            "n": int(seg.shape[0]),
            "n_total": cams["n_total"],
        }
        pts.append(seg.reshape(-1, 3))
        out["up"] = cams["up"].tolist()
    if pts:
        p = np.concatenate(pts, 0).astype(np.float64)
        lo, hi = p.min(0), p.max(0)
        if out["mesh"]:  # orbit and frame the mesh; the cameras are a wheel turn away
            lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
        out["target"] = [float(x) for x in (lo + hi) / 2]
        out["radius"] = float(np.linalg.norm(hi - lo) / 2) or 1.0
    return out


def training_cameras(data_dir: Path, max_cameras: int) -> dict:
    """Frustum segments of the training split of ``data_dir`` (``datagen.dataset.load_dataset``)."""
    from datagen.dataset import load_dataset

    ds = load_dataset(data_dir, splits=("train",), load_depth=False)
    fr = ds.splits["train"]
    idx = np.arange(fr.n)
    if fr.n > max_cameras:
        idx = np.unique(np.linspace(0, fr.n - 1, max_cameras).round().astype(int))
    c2w = fr.c2w[idx].astype(np.float64)
    centre = np.asarray(ds.aabb, np.float64).mean(0)
    dist = float(np.median(np.linalg.norm(c2w[:, :3, 3] - centre, axis=1)))
    seg = frustum_segments(c2w, fr.fx[idx], fr.fy[idx], fr.cx[idx], fr.cy[idx], fr.width, fr.height, depth=0.12 * dist)
    up = fr.c2w[:, :3, 1].mean(0).astype(np.float64)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-3 else np.array([0.0, 0.0, 1.0])
    return {"segments": seg, "n_total": fr.n, "up": up}


__all__ = ["decimate_vertex_clustering", "frustum_segments", "scene_payload", "training_cameras"]
