"""Mesh files: load one triangle mesh, export one (PLY with vertex colours and normals, OBJ, GLB).

Both raise ``ValueError`` subclasses naming the file (:class:`~nerfkit.errors.MeshError`).
``datagen.scene.load_parts`` reads a scene file as its separate parts; this reads it as one mesh.
"""

from __future__ import annotations

from pathlib import Path

from nerfkit.atomic import write_bytes_atomic
from nerfkit.errors import MeshError

EXPORT_EXTS = (".ply", ".obj", ".glb")


def load_mesh(path: str | Path):
    """Load a triangle mesh file as one ``trimesh.Trimesh``; MeshError naming the file otherwise."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - any loader failure is a bad file
        raise MeshError(f"{path}: cannot load mesh ({e.__class__.__name__}: {e})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0 or not m.area > 0:
        raise MeshError(f"{path}: mesh has no faces (or zero area)")
    return m


def export_mesh(mesh, path: str | Path) -> Path:
    """Write ``mesh`` with vertex normals (and colours where set): PLY (binary), OBJ or GLB.

    The format follows the extension; anything but ``.ply``, ``.obj``, ``.glb`` is a MeshError.
    The file is replaced atomically: a write that fails (``OSError``) leaves the previous one.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in EXPORT_EXTS:
        raise MeshError(f"{path}: unsupported mesh extension {ext!r} (use .ply, .obj or .glb)")
    path.parent.mkdir(parents=True, exist_ok=True)
    _ = mesh.vertex_normals  # computed now so the exporters write them
    if ext == ".ply":
        from trimesh.exchange.ply import export_ply

        data = export_ply(mesh, encoding="binary", vertex_normal=True)
    elif ext == ".obj":
        from trimesh.exchange.obj import export_obj

        data = export_obj(mesh, include_normals=True, include_color=True).encode("utf-8")
    else:
        data = mesh.export(file_type="glb")
    write_bytes_atomic(path, data)  # a failed write keeps the previous file
    return path
