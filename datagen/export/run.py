"""``datagen export`` as a library call: check the input, write one format atomically."""

from __future__ import annotations

from pathlib import Path

from datagen.dataset import Dataset, load_dataset
from datagen.export.colmap import export_colmap
from datagen.export.config import ExportConfig, parse_splits, validate
from datagen.export.nerfstudio import export_nerfstudio
from datagen.export.neus import export_neus
from datagen.export.views import export_views, has_depth
from datagen.output import check_out, written_atomically

WRITERS = {"colmap": export_colmap, "neus": export_neus, "nerfstudio": export_nerfstudio}


def _preflight(cfg: ExportConfig) -> tuple[Dataset, Path | None, int]:
    """Everything that can be wrong with the input, checked before anything is written: the
    dataset, the mesh and ``--depth yes``. Returns the dataset, the mesh and the view count."""
    from nerfkit.mesh import load_mesh

    ds = load_dataset(cfg.data, splits=parse_splits(cfg.splits), load_depth=cfg.depth != "no")
    mesh_path = Path(cfg.mesh) if str(cfg.mesh).strip() else ds.mesh_path
    if mesh_path is not None:
        load_mesh(mesh_path)  # a MeshError names the file
    views, _ = export_views(ds, parse_splits(cfg.splits))
    if cfg.format != "neus":
        has_depth(ds, views, cfg.depth)
    return ds, mesh_path, len(views)


def export(cfg: ExportConfig) -> tuple[Path, dict]:
    """Export the dataset ``cfg.data`` as ``cfg.format`` to ``cfg.out``; returns the folder and
    ``{"views", "points", "files", "mesh"}``. Bad input is a ``SettingError`` (by config field)
    or a ``UserError`` (naming the file and field), raised before anything is written; a failed
    write leaves no temporary and an existing ``--out`` untouched."""
    validate(cfg)
    out = Path(cfg.out)
    check_out(out, cfg.overwrite)
    ds, mesh_path, n_views = _preflight(cfg)
    with written_atomically(out, cfg.overwrite) as tmp:
        written = WRITERS[cfg.format](ds, mesh_path, tmp, cfg)
    points = cfg.points if mesh_path is not None and cfg.format != "neus" else 0
    return out, {"views": n_views, "points": points, "files": len(written), "mesh": mesh_path}
