"""Look-at camera poses, focal length from a field of view, and the camera distance that frames
a sphere. ``c2w`` is camera-to-world with OpenGL camera axes (x right, y up, looking down -z);
the world is z-up.
"""

from __future__ import annotations

import math

import numpy as np

WORLD_UP = (0.0, 0.0, 1.0)


def look_at_c2w(eye: np.ndarray, target=(0.0, 0.0, 0.0), up=WORLD_UP) -> np.ndarray:
    """Camera-to-world poses of cameras at ``eye`` looking at ``target``.

    Parameters
    ----------
    eye : (n, 3) float
        Camera centres in the world frame.
    target : (3,) float
        The point every camera looks at.
    up : (3,) float
        World up; a camera looking along it uses the world y axis as up instead.

    Returns
    -------
    c2w : (n, 4, 4) float64
        OpenGL axes: column 0 = camera x (right), 1 = y (up), 2 = z (backwards, the camera
        looks down -z), 3 = the camera centre.
    """
    eye = np.atleast_2d(np.asarray(eye, dtype=np.float64))
    forward = np.asarray(target, dtype=np.float64)[None] - eye
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    up = np.broadcast_to(np.asarray(up, dtype=np.float64), forward.shape).copy()
    right = np.cross(forward, up)
    degenerate = np.linalg.norm(right, axis=1) < 1e-6
    if degenerate.any():
        right[degenerate] = np.cross(forward[degenerate], np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    cam_up = np.cross(right, forward)
    c2w = np.zeros((len(eye), 4, 4))
    c2w[:, :3, 0] = right
    c2w[:, :3, 1] = cam_up
    c2w[:, :3, 2] = -forward
    c2w[:, :3, 3] = eye
    c2w[:, 3, 3] = 1.0
    return c2w


def focal_from_fov(size: int, fov_deg: float) -> float:
    """Focal length in pixels for an image side of ``size`` pixels and a field of view in degrees."""
    return 0.5 * size / math.tan(0.5 * math.radians(fov_deg))


def camera_radius(bound_radius: float, fov_deg: float, fill: float = 0.9) -> float:
    """Camera distance at which a sphere of ``bound_radius`` spans ``fill`` of the field of view.

    The silhouette of a sphere of radius r seen from distance d has the angular radius
    asin(r / d); we set it to ``fill`` times half the field of view.
    """
    half = 0.5 * math.radians(fov_deg) * fill
    return bound_radius / math.sin(half)
