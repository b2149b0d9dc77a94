"""Shared helpers of the datagen tests: pinhole projection and silhouette rasterisation."""

from __future__ import annotations

import numpy as np

MESH_DIR = __import__("pathlib").Path(__file__).parent / "data" / "meshes"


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
