"""Rays from pinhole cameras, and their intersection with the scene's box.

Camera frame: OpenGL axes (x right, y up, the camera looks down -z); ``c2w`` maps camera to world.
Pixel (u, v), u to the right and v down from the top-left corner, has its centre at
(u + 0.5, v + 0.5). The direction of a ray is **not** unit length: it is
``c2w[:3, :3] @ ((u + 0.5 - cx) / fx, -(v + 0.5 - cy) / fy, -1)``, so the ray parameter ``t`` of a
point ``o + t d`` is its **z-depth** (distance along the camera's -z axis), the quantity stored in
the datasets' depth maps and bounded by their ``near`` / ``far``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def pixel_centres(width: int, height: int, device=None) -> tuple[Tensor, Tensor]:
    """Pixel-centre coordinates of a full image, row-major.

    Returns
    -------
    u, v : (height * width,) float32
        x (right) and y (down) image coordinates of each pixel centre.
    """
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=torch.float32) + 0.5,
        torch.arange(width, device=device, dtype=torch.float32) + 0.5,
        indexing="ij",
    )
    return u.reshape(-1), v.reshape(-1)


def camera_rays(
    c2w: Tensor, fx: Tensor | float, fy: Tensor | float, cx: Tensor | float, cy: Tensor | float, u: Tensor, v: Tensor
) -> tuple[Tensor, Tensor]:
    """Rays through image points.

    Parameters
    ----------
    c2w : (..., 4, 4) or (..., 3, 4)
        Camera-to-world, OpenGL axes; broadcast against ``u``.
    fx, fy, cx, cy : (...,) or scalars
        Intrinsics in pixels.
    u, v : (...,)
        Image coordinates (pixel centres are at integer + 0.5).

    Returns
    -------
    origins : (..., 3)
    dirs : (..., 3)
        Not unit length: ``t`` along them is z-depth (see the module docstring).
    """
    d_cam = torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones_like(u)], dim=-1)
    rot = c2w[..., :3, :3]
    dirs = (rot @ d_cam.unsqueeze(-1)).squeeze(-1)
    origins = c2w[..., :3, 3].expand_as(dirs)
    return origins, dirs


def world_to_pixels(xyz: Tensor, c2w: Tensor, intrinsics) -> tuple[Tensor, Tensor, Tensor]:
    """Project world points into one camera: the inverse of :func:`camera_rays`.

    Parameters
    ----------
    xyz : (n, 3) world points
    c2w : (4, 4) camera-to-world, OpenGL axes
    intrinsics : fx, fy, cx, cy in pixels

    Returns
    -------
    u, v : (n,) image coordinates (pixel centres at integer + 0.5); meaningless where z <= 0
    z : (n,) z-depth (> 0 in front of the camera)
    """
    w2c = torch.linalg.inv(c2w.double()).to(xyz.dtype)
    p = xyz @ w2c[:3, :3].T + w2c[:3, 3]
    z = -p[:, 2]
    fx, fy, cx, cy = (float(k) for k in intrinsics)
    zs = torch.where(z > 0, z, torch.ones_like(z))
    return fx * p[:, 0] / zs + cx, -fy * p[:, 1] / zs + cy, z


def image_rays(c2w: Tensor, intrinsics, width: int, height: int) -> tuple[Tensor, Tensor]:
    """All rays of one image, row-major: origins and dirs of shape (height * width, 3)."""
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    u, v = pixel_centres(width, height, device=c2w.device)
    u, v = u.to(c2w.dtype), v.to(c2w.dtype)
    return camera_rays(c2w.unsqueeze(0), fx, fy, cx, cy, u, v)


def ray_aabb(
    origins: Tensor, dirs: Tensor, aabb: Tensor, near: float | Tensor = 0.0, far: float | Tensor = 1e10
) -> tuple[Tensor, Tensor, Tensor]:
    """Clip rays to an axis-aligned box and to [near, far] (slab method).

    Safe for direction components that are exactly 0 and for origins on a face or inside the
    box (a point on a face counts as inside).

    Parameters
    ----------
    origins, dirs : (n, 3)
    aabb : (2, 3)
        ``[min_xyz, max_xyz]``.

    Returns
    -------
    t_near, t_far : (n,)
        The clipped interval; ``t_near == t_far`` where the ray misses.
    hit : (n,) bool
        ``t_far > t_near``.
    """
    tiny = 1e-12
    zero = dirs.abs() < tiny
    inv = 1.0 / torch.where(zero, torch.ones_like(dirs), dirs)
    t0 = (aabb[0] - origins) * inv
    t1 = (aabb[1] - origins) * inv
    # a (near-)zero component: the ray stays in that slab for all t if its origin is in it (faces
    # included), and misses otherwise
    in_slab = (origins >= aabb[0]) & (origins <= aabb[1])
    inf = torch.full_like(t0, float("inf"))
    lo = torch.where(zero, torch.where(in_slab, -inf, torch.zeros_like(t0)), torch.minimum(t0, t1))
    hi = torch.where(zero, torch.where(in_slab, inf, -inf), torch.maximum(t0, t1))
    tmin = lo.amax(dim=-1)
    tmax = hi.amin(dim=-1)
    near_t = torch.as_tensor(near, dtype=origins.dtype, device=origins.device)
    far_t = torch.as_tensor(far, dtype=origins.dtype, device=origins.device)
    t_near = torch.maximum(tmin, near_t)
    t_far = torch.minimum(tmax, far_t)
    hit = t_far > t_near
    t_far = torch.where(hit, t_far, t_near)
    return t_near, t_far, hit
