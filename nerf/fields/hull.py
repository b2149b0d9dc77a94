"""The visual hull of the training masks as a signed distance: the start of an SDF field.

A grid vertex is inside the hull when every training view that sees it (it projects into the
image, in front of the camera) has alpha above 0.5 there, read bilinearly between pixel centres
so that the silhouette is placed to a fraction of a pixel; vertices no view sees are outside.
A view that frames the whole object (alpha at most 0.5 all along its border: no silhouette
leaves the image) also rules out every vertex outside its frustum, since each point of the
object projects into it: without that rule, the regions that only views seeing the object
behind them reach (just beside another view's frustum) stay solid, and a test view sees them
as floaters.
The signed distance is the Euclidean distance transform of the inside and outside sets (in
voxels, negative inside; its zero level lies half-way between inside and outside vertices). The
hull contains every object the masks show, and concavities that no silhouette reveals are left
for training to carve. :func:`mesh_inside` gives the start from a mesh instead (``--init-mesh``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from nerf.render.rays import world_to_pixels


def grid_vertices(aabb: Tensor, res: int) -> Tensor:
    """World positions (res^3, 3) of a ``res^3`` grid's vertices over ``aabb (2, 3)``, in the
    order of a ``[z, y, x]``-indexed grid (``GridField``'s ``align_corners=True`` layout)."""
    lin = torch.linspace(0.0, 1.0, res, dtype=aabb.dtype, device=aabb.device)
    z, y, x = torch.meshgrid(lin, lin, lin, indexing="ij")
    unit = torch.stack([x, y, z], dim=-1).reshape(-1, 3)
    return aabb[0] + unit * (aabb[1] - aabb[0])


def hull_inside(xyz: Tensor, c2w: Tensor, intrinsics: Tensor, alpha: Tensor) -> Tensor:
    """Which world points (n, 3) lie inside the visual hull of the masks.

    Parameters
    ----------
    c2w : (v, 4, 4) camera-to-world, OpenGL axes (the camera looks down -z)
    intrinsics : (v, 4) fx, fy, cx, cy in pixels (pixel centres at integer + 0.5)
    alpha : (v, h, w) in [0, 1]

    Returns
    -------
    (n,) bool: seen by at least one view, alpha > 0.5 in every view that sees it, and inside
    the frustum of every view that frames the object (:func:`frames_object`).
    """
    n_views, h, w = alpha.shape
    inside = torch.ones(xyz.shape[0], dtype=torch.bool, device=xyz.device)
    seen = torch.zeros_like(inside)
    for i in range(n_views):
        u, v, z = world_to_pixels(xyz, c2w[i], intrinsics[i].tolist())
        ok = (z > 1e-9) & (u >= 0) & (u <= w) & (v >= 0) & (v <= h)
        grid = torch.stack([2 * u / w - 1, 2 * v / h - 1], dim=-1).to(alpha.dtype)
        a = F.grid_sample(alpha[i][None, None], grid[None, None], align_corners=False, padding_mode="border")
        keep = ok & (a.view(-1) > 0.5)  # seen, inside the silhouette
        if not frames_object(alpha[i]):
            keep |= ~ok  # the object may reach out of this view: what it does not see stays
        inside &= keep
        seen |= ok
    return inside & seen


def frames_object(alpha: Tensor) -> bool:
    """Whether a view's mask ``alpha (h, w)`` shows the whole object: at most 0.5 on every border
    pixel, so no silhouette runs out of the image."""
    border = torch.cat([alpha[0], alpha[-1], alpha[:, 0], alpha[:, -1]])
    return bool((border <= 0.5).all())


def visual_hull_sdf(c2w: Tensor, intrinsics: Tensor, alpha: Tensor, aabb: Tensor, res: int) -> Tensor | None:
    """Signed distance to the visual hull at a ``res^3`` grid's vertices over ``aabb``.

    Arguments as :func:`hull_inside`. Returns (res, res, res) float32 indexed ``[z, y, x]``, in
    voxels of the grid (negative inside), or None where the hull has no boundary on the grid (no
    vertex inside, e.g. an object thinner than a voxel, or every vertex inside).
    """
    aabb = torch.as_tensor(aabb, dtype=torch.float32, device=alpha.device)
    inside = hull_inside(grid_vertices(aabb, res), c2w.float(), intrinsics.float(), alpha.float())
    return signed_distance(inside.view(res, res, res))


def signed_distance(inside: Tensor) -> Tensor | None:
    """Signed distance (r, r, r) float32 in voxels (negative inside) of the boolean vertex set
    ``inside (r, r, r)``, on the CPU; None where it has no boundary (all or none inside).

    The distance to the nearest vertex of the other set less half a voxel: +-0.5 on either side
    of the boundary, so the zero level is half-way and the gradient is one voxel per voxel.
    """
    from scipy.ndimage import distance_transform_edt

    ins = inside.cpu().numpy()
    if not ins.any() or ins.all():
        return None
    dist = np.where(ins, 0.5 - distance_transform_edt(ins), distance_transform_edt(~ins) - 0.5)
    return torch.from_numpy(dist.astype(np.float32))


def mesh_inside(vertices: np.ndarray, faces: np.ndarray, aabb: Tensor, res: int, n_rays: int = 3) -> Tensor:
    """Which vertices of the ``res^3`` grid over ``aabb (2, 3)`` lie inside a triangle mesh.

    ``vertices (n, 3)``, ``faces (m, 3)`` in the world frame, a closed surface. Open3D's
    ``RaycastingScene.compute_occupancy``: the parity of a ray's crossings, the majority of
    ``n_rays`` rays per point (a ray through an edge or a vertex can count it twice). Through a
    hole in the mesh the parity is wrong: some points behind it flip.
    Returns (res, res, res) bool indexed ``[z, y, x]``, as :func:`hull_inside` viewed.
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(faces, dtype=np.uint32)),
    )
    pts = grid_vertices(torch.as_tensor(aabb, dtype=torch.float32), res).cpu().numpy()
    occ = scene.compute_occupancy(o3d.core.Tensor.from_numpy(np.ascontiguousarray(pts)), nsamples=n_rays).numpy()
    return torch.from_numpy(occ > 0.5).view(res, res, res)
