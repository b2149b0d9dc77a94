"""Load a mesh file into world-frame triangle meshes, normalise it, export the ground truth.

Frames: the *source* frame is the mesh file's own units and axes. The *world* frame is the frame
of the cameras: the source rotated so the chosen up axis is world +z, then centred on its
bounding box and scaled so the box's largest side spans [-1, 1]. ``source_to_world`` is that
4x4 similarity; ``world_to_source`` its inverse.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

import nerfkit.mesh
from nerfkit.errors import MeshError

__all__ = [
    "NEUTRAL_GREY",
    "SUPPORTED_EXTS",
    "UP_AXES",
    "export_parts",
    "load_parts",
    "mesh_bounds",
    "normalization",
    "transformed",
    "vertex_colors",
]

SUPPORTED_EXTS = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
NEUTRAL_GREY = (180, 180, 180, 255)

# source up axis -> rotation taking it to world +z
_UP_ROTATIONS = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),  # +y -> +z, +z -> -y
}
UP_AXES = tuple(_UP_ROTATIONS)  # the source axes that may point up: "z", "y"


def load_parts(path: str | Path) -> list:
    """Read a mesh file into a list of triangle meshes in the file's (source) frame.

    Every node of a scene file (GLB/GLTF) is kept with its world transform applied; materials,
    textures and vertex colours are kept.

    Parameters
    ----------
    path : str or Path
        OBJ (+MTL and textures), PLY (vertex colours or a texture), STL, OFF, GLB or GLTF.

    Returns
    -------
    meshes : list of trimesh.Trimesh
        At least one, each with faces, finite vertices and in-range face indices.

    Raises
    ------
    MeshError
        Naming the file: missing or unreadable, unsupported extension, empty, no triangle
        geometry, NaN/Inf vertices, out-of-range face indices, zero extent.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise MeshError(f"{path}: mesh file not found")
    if not path.is_file():
        raise MeshError(f"{path}: not a file")
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTS:
        raise MeshError(
            f"{path}: unsupported mesh format {ext or '(no extension)'!r} (supported: {', '.join(SUPPORTED_EXTS)})"
        )
    try:
        size = path.stat().st_size
        with open(path, "rb"):
            pass
    except OSError as e:
        raise MeshError(f"{path}: cannot read ({e.strerror or e.__class__.__name__})") from None
    if size == 0:
        raise MeshError(f"{path}: file is empty")
    try:
        loaded = trimesh.load(str(path), force="scene", process=False)
    except IndexError as e:
        msg = " ".join(str(e).split())[:200] or "no details"
        if ext == ".obj":  # the OBJ parser indexes the vertices with the faces as it reads
            raise MeshError(f"{path}: faces: vertex index out of range ({msg})") from None
        raise MeshError(f"{path}: cannot read mesh (IndexError: {msg})") from None
    except Exception as e:  # noqa: BLE001 - any parser failure is a bad file
        msg = " ".join(str(e).split())[:200] or "no details"
        raise MeshError(f"{path}: cannot read mesh ({e.__class__.__name__}: {msg})") from None
    meshes = _scene_meshes(loaded, path)
    lo, hi = mesh_bounds(meshes)
    if not np.max(hi - lo) > 0:
        raise MeshError(f"{path}: zero extent (all vertices at one point)")
    return meshes


def _scene_meshes(loaded, path: Path) -> list:
    import trimesh

    if isinstance(loaded, trimesh.Trimesh):
        items = [loaded]
    elif isinstance(loaded, trimesh.Scene):
        if len(loaded.geometry) == 0:
            raise MeshError(f"{path}: no geometry in the file (empty scene)")
        # each node's geometry with the node's world transform applied
        items = []
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry[geom_name]
            if not isinstance(geom, trimesh.Trimesh):
                continue
            g = geom.copy()
            _check_arrays(g, path)
            g.apply_transform(transform)
            items.append(g)
    else:
        items = []
    meshes = []
    for m in items:
        _check_arrays(m, path)
        if len(m.faces) == 0:
            continue
        m.merge_vertices()  # keeps UV seams (merge_tex=False)
        meshes.append(m)
    if not meshes:
        raise MeshError(f"{path}: no triangle faces in the file (points or lines only, or empty)")
    return meshes


def _check_arrays(m, path: Path) -> None:
    v = np.asarray(m.vertices)
    f = np.asarray(m.faces)
    if v.ndim != 2 or v.shape[1] != 3:  # an OBJ line with a missing coordinate parses so
        raise MeshError(f"{path}: vertices: expected 3 coordinates per vertex, got an array of shape {v.shape}")
    bad = ~np.all(np.isfinite(v), axis=1) if len(v) else np.zeros(0, bool)
    if bad.any():
        raise MeshError(f"{path}: vertices: {int(bad.sum())} of {len(v)} have NaN or Inf coordinates")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise MeshError(
            f"{path}: faces: vertex index out of range (indices {int(f.min())}..{int(f.max())}, {len(v)} vertices)"
        )


def mesh_bounds(meshes: list) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of all meshes: ``(lo (3,), hi (3,))`` float64."""
    lo = np.min([np.asarray(m.vertices).min(0) for m in meshes], axis=0)
    hi = np.max([np.asarray(m.vertices).max(0) for m in meshes], axis=0)
    return lo, hi


def normalization(meshes: list, up: str = "z") -> np.ndarray:
    """The 4x4 ``source_to_world`` similarity (see the module docstring).

    Parameters
    ----------
    meshes : list of trimesh.Trimesh
        In the source frame.
    up : {"z", "y"}
        The source axis that becomes world +z.

    Returns
    -------
    source_to_world : (4, 4) float64
        ``x_world = s * R @ x_source + t``; the normalised box is centred and its largest side
        spans [-1, 1].
    """
    if up not in _UP_ROTATIONS:
        raise ValueError(f"up: expected one of {sorted(_UP_ROTATIONS)}, got {up!r}")
    rot = _UP_ROTATIONS[up]
    verts = np.concatenate([np.asarray(m.vertices) for m in meshes]) @ rot.T
    lo, hi = verts.min(0), verts.max(0)
    extent = float(np.max(hi - lo))
    if not extent > 0:
        raise ValueError("meshes have zero extent")
    s = 2.0 / extent
    t = -s * 0.5 * (lo + hi)
    out = np.eye(4)
    out[:3, :3] = s * rot
    out[:3, 3] = t
    return out


def transformed(meshes: list, matrix: np.ndarray) -> list:
    """Copies of ``meshes`` with the 4x4 ``matrix`` applied (visuals kept)."""
    out = []
    for m in meshes:
        c = m.copy()
        c.apply_transform(matrix)
        out.append(c)
    return out


def vertex_colors(m) -> np.ndarray:
    """Per-vertex RGBA colours of a mesh, ``(n_vertices, 4) uint8`` (textures sampled at UVs)."""
    vis = m.visual
    n = len(m.vertices)
    try:
        if vis.kind == "texture":
            c = np.asarray(vis.to_color().vertex_colors)
        elif vis.kind in ("vertex", "face"):
            c = np.asarray(vis.vertex_colors)
        else:
            c = None
    except Exception:  # noqa: BLE001 - a texture without an image: fall back to grey
        c = None
    if c is None or c.shape != (n, 4):
        c = np.tile(np.asarray(NEUTRAL_GREY, np.uint8), (n, 1))
    return c.astype(np.uint8)


def export_parts(meshes: list, path: str | Path) -> None:
    """Write all meshes as one binary PLY with vertex colours and normals (the ground truth
    ``mesh.ply``)."""
    import trimesh

    parts = [
        trimesh.Trimesh(
            vertices=np.asarray(m.vertices, np.float64),
            faces=np.asarray(m.faces),
            vertex_colors=vertex_colors(m),
            process=False,
        )
        for m in meshes
    ]
    merged = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    nerfkit.mesh.export_mesh(merged, path)
