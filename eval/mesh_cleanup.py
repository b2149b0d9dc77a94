"""Cleaning and colouring an extracted mesh: floaters dropped, decimation, vertex colours (library).

Components with fewer than ``min_component_fraction`` of the faces are dropped (floaters,
:func:`clean_mesh`), the mesh is decimated to ``faces`` (quadric error, Open3D,
:func:`decimate`) and coloured from the radiance field (:func:`color_vertices`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


def clean_mesh(
    mesh,
    keep_largest: bool = False,
    min_component_faces: int = 0,
    min_component_fraction: float = 0.0,
):
    """Drop small connected components (floaters).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    keep_largest : bool
        Keep only the component with the most faces.
    min_component_faces : int
        Drop components with fewer faces than this.
    min_component_fraction : float
        Drop components with fewer than this fraction of all faces.

    Returns
    -------
    trimesh.Trimesh
        A new mesh (unreferenced vertices removed); the input when nothing is dropped.
    """
    import trimesh

    nf = len(mesh.faces)
    if nf == 0 or not (keep_largest or min_component_faces > 0 or min_component_fraction > 0):
        return mesh
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=nf)
    counts = np.bincount(labels)
    if keep_largest:
        keep = labels == int(np.argmax(counts))
    else:
        thresh = max(int(min_component_faces), math.ceil(min_component_fraction * nf))
        keep = counts[labels] >= thresh
    if keep.all():
        return mesh
    if not keep.any():
        raise ValueError(f"cleaning removed every face (largest component has {int(counts.max())} of {nf} faces)")
    out = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    if mesh.visual.kind == "vertex":
        out.visual.vertex_colors = mesh.visual.vertex_colors
    out.remove_unreferenced_vertices()
    return out


def decimate(mesh, n_faces: int):
    """Quadric-error decimation (Open3D's ``simplify_quadric_decimation``) to about ``n_faces``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    n_faces : int
        Target face count (> 0); a mesh with no more faces is returned as it is.

    Returns
    -------
    trimesh.Trimesh without colours (colour the decimated mesh, see :func:`color_vertices`).
    """
    import open3d as o3d
    import trimesh

    if n_faces <= 0:
        raise ValueError(f"n_faces must be positive, got {n_faces}")
    if len(mesh.faces) <= n_faces:
        return mesh
    om = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    om = om.simplify_quadric_decimation(target_number_of_triangles=int(n_faces))
    om.remove_degenerate_triangles()
    om.remove_duplicated_triangles()
    om.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(om.vertices), np.asarray(om.triangles), process=False)


def color_vertices(mesh, field_fn: Callable, eps: float, chunk: int = 2**16, device="cpu"):
    """Vertex colors from a radiance field: the color seen looking at each vertex from outside.

    Queries ``field_fn(v + eps * n, -n)`` where ``n`` is the unit vertex normal.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Modified in place (``visual.vertex_colors`` set, RGBA uint8) and returned.
    field_fn : callable
        ``(xyz_world (N, 3), dirs_world (N, 3) unit) -> (sigma (N,), rgb (N, 3) in [0, 1])``.
    eps : float
        Offset along the normal in world units (e.g. one voxel).
    """
    import torch

    v = np.asarray(mesh.vertices, dtype=np.float64)
    n = np.asarray(mesh.vertex_normals, dtype=np.float64)
    rgb = np.zeros((len(v), 3), np.float32)
    with torch.no_grad():
        for s in range(0, len(v), chunk):
            x = torch.from_numpy((v[s : s + chunk] + eps * n[s : s + chunk]).astype(np.float32))
            d = torch.from_numpy((-n[s : s + chunk]).astype(np.float32))
            _, c = field_fn(x.to(device), d.to(device))
            rgb[s : s + chunk] = c.detach().float().cpu().numpy()
    rgb = np.nan_to_num(rgb, nan=0.0)
    rgba = np.concatenate([rgb, np.ones((len(v), 1), np.float32)], 1)
    mesh.visual.vertex_colors = np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8)
    return mesh


__all__ = ["clean_mesh", "color_vertices", "decimate"]
