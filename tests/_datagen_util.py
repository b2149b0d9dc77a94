"""Shared helpers of the datagen tests: pinhole projection and silhouette rasterisation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

MESH_DIR = Path(__file__).parent / "data" / "meshes"


def project(xyz_world: np.ndarray, c2w: np.ndarray, fx, fy, cx, cy) -> tuple[np.ndarray, np.ndarray]:
    """World points to pixel coordinates with OpenGL camera axes (our own pinhole, not the renderer's).

    Returns ``uv (n, 2)`` (u right, v down, pixel centres at integer + 0.5) and ``z (n,)``, the
    z-depth (distance in front of the camera along its -z axis).
    """
    w2c = np.linalg.inv(np.asarray(c2w, np.float64))
    p = xyz_world @ w2c[:3, :3].T + w2c[:3, 3]
    z = -p[:, 2]
    u = cx + fx * p[:, 0] / z
    v = cy - fy * p[:, 1] / z
    return np.stack([u, v], -1), z


def rasterise_silhouette(uv: np.ndarray, faces: np.ndarray, width: int, height: int, factor: int = 4) -> np.ndarray:
    """Coverage in [0, 1] of the union of projected triangles, ``(height, width) float``."""
    from PIL import Image, ImageDraw

    img = Image.new("L", (width * factor, height * factor), 0)
    draw = ImageDraw.Draw(img)
    pts = uv * factor - 0.5  # PIL puts pixel centres at integer coordinates
    for tri in pts[faces]:
        draw.polygon([tuple(p) for p in tri], fill=255)
    a = np.asarray(img, np.float64) / 255.0
    return a.reshape(height, factor, width, factor).mean(axis=(1, 3))


def cast_pixel_centres(
    meshes: list, c2w: np.ndarray, fx, fy, cx, cy, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Exact ray casting of every pixel-centre ray against triangle meshes (our own numpy, not
    the renderer's): the first hit's mesh index + 1 and its z-depth.

    A pixel-centre ray of a pinhole camera meets a triangle in front of it exactly where the
    centre lies inside the projected triangle; the hit's z-depth is that of the triangle's plane
    along the ray. Returns ``label (height, width) int`` (0 = no hit) and ``z (height, width)``
    (inf where no hit).
    """
    best = np.full(width * height, np.inf)
    label = np.zeros(width * height, int)
    for k, m in enumerate(meshes):
        tri = np.asarray(m.vertices, np.float64)[np.asarray(m.faces)]  # (f, 3, 3) world
        uv, z = project(tri.reshape(-1, 3), c2w, fx, fy, cx, cy)
        assert np.all(z > 1e-6), "every vertex must be in front of the camera"
        uv = uv.reshape(-1, 3, 2)
        i0 = np.clip(np.ceil(uv[..., 0].min(1) - 0.5), 0, width).astype(int)
        i1 = np.clip(np.floor(uv[..., 0].max(1) - 0.5), -1, width - 1).astype(int)
        j0 = np.clip(np.ceil(uv[..., 1].min(1) - 0.5), 0, height).astype(int)
        j1 = np.clip(np.floor(uv[..., 1].max(1) - 0.5), -1, height - 1).astype(int)
        nw, nh = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
        count = nw * nh
        face = np.repeat(np.arange(len(tri)), count)
        local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        pi = i0[face] + local % nw[face]
        pj = j0[face] + local // nw[face]
        p = np.stack([pi + 0.5, pj + 0.5], -1)
        a, b, c = uv[face, 0], uv[face, 1], uv[face, 2]

        def edge(p0, p1, q):
            return (p1[:, 0] - p0[:, 0]) * (q[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (q[:, 0] - p0[:, 0])

        e = np.stack([edge(a, b, p), edge(b, c, p), edge(c, a, p)], -1)
        inside = np.all(e >= 0, -1) | np.all(e <= 0, -1)
        face, pi, pj = face[inside], pi[inside], pj[inside]
        w2c = np.linalg.inv(np.asarray(c2w, np.float64))
        cam = tri[face] @ w2c[:3, :3].T + w2c[:3, 3]  # (n, 3, 3) camera frame
        normal = np.cross(cam[:, 1] - cam[:, 0], cam[:, 2] - cam[:, 0])
        d = np.stack([(pi + 0.5 - cx) / fx, -(pj + 0.5 - cy) / fy, -np.ones(len(pi))], -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.sum(normal * cam[:, 0], -1) / np.sum(normal * d, -1)  # z-depth: d has z = -1
        ok = np.isfinite(t) & (t > 0)
        pix = (pj * width + pi)[ok]
        zbuf = np.full(width * height, np.inf)
        np.minimum.at(zbuf, pix, t[ok])
        closer = zbuf < best
        best[closer] = zbuf[closer]
        label[closer] = k + 1
    return label.reshape(height, width), best.reshape(height, width)


def small_scene(out, **kw):
    """A ``MakeSceneConfig`` small enough for a test: 4 / 1 / 1 views of 48 px, 2x2 subsamples,
    written to ``out``; ``kw`` overrides any field."""
    from datagen.make_scene import MakeSceneConfig

    base = {"out": str(out), "views": 4, "val_views": 1, "test_views": 1, "size": 48, "supersample": 2}
    return MakeSceneConfig(**{**base, **kw})
