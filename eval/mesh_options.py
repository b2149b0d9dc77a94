"""The options of a run's mesh extraction (:func:`eval.mesh.run_mesh`), defined once.

:class:`MeshOptions` is what :func:`eval.mesh.run_mesh` takes; the ``eval mesh`` command's
config (:class:`eval.commands.mesh.MeshConfig`) extends it with the run, the output file and the
units, so each field is one ``--flag`` with its default and help here.
"""

from __future__ import annotations

from dataclasses import dataclass

from nerfkit.config import config_field

# the residual's density per voxel above which the mesh of an SDF field takes it in: a ray across
# two voxels of it (its grid has half the distance grid's resolution, so a wire thinner than a voxel
# spreads over about two) loses 1 - exp(-0.52) = 40% of its light; over 3 voxels away from the
# true surfaces, the residual of a one-minute `thin` run is below 0.001 per voxel at 99.9% of the
# points. 0.09 and 0.5 scored lower on `thin` (docs/benchmarks.md, "Thin parts in the mesh")
RESIDUAL_MESH_LEVEL = 0.26


@dataclass
class MeshOptions:
    """How the mesh of a trained run is extracted, cleaned and coloured (world units)."""

    method: str = config_field(
        "tsdf",
        "tsdf: fuse the rendered median depth of the training views (Open3D; wins in "
        "bench/results/geometry); mc: marching cubes on the density",
        choices=["tsdf", "mc"],
    )
    res: int = config_field(256, "grid points per axis over the model's aabb (tsdf: voxel = box / res)")
    level: float | None = config_field(
        None,
        "density iso-level; default: calibrated on the training views (the density where rays "
        "become opaque), else ln2/voxel",
    )
    network: str = config_field("fine", "which field to extract", choices=["fine", "coarse"])
    chunk: int = config_field(2**18, "points per density query")
    pad: bool = config_field(True, "zero-density border so surfaces close")
    use_occupancy: bool = config_field(True, "query only occupied cells (dilated) when the run has a grid")
    smooth: float = config_field(
        0.5,
        "mc: Gaussian smoothing (sigma) of the density before extraction, in voxels of the field's "
        "density grid (of the extraction grid for MLP fields); 0 = none",
    )
    level_transmittance: float = config_field(
        0.95, "mc: calibrate the level where the training rays' transmittance first falls below this"
    )
    residual_level: float = config_field(
        RESIDUAL_MESH_LEVEL,
        "mc, an SDF field with a density residual: the mesh also takes in where the residual alone "
        "exceeds this density per voxel (rods thinner than a voxel); 0 = the SDF's zero level only",
    )
    fill: bool = config_field(
        True, "mc: outer surface only (flood-fill the empty space from outside; no shells inside solids)"
    )
    keep_largest: bool = config_field(False, "keep only the largest component")
    min_component_faces: int = config_field(0, "drop components with fewer faces")
    min_component_fraction: float = config_field(
        0.01, "drop components with fewer than this fraction of faces (floaters)"
    )
    faces: int = config_field(-1, "quadric decimation (Open3D) to this many faces; -1: 2 * res^2, 0: none")
    min_opacity: float = config_field(0.5, "tsdf: fuse only pixels whose rendered opacity is at least this")
    colors: bool = config_field(True, "vertex colors from the radiance field")
    progress: bool = config_field(True, "show a progress bar")


__all__ = ["MeshOptions"]
