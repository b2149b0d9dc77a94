"""Evaluation of NeRF runs: views, meshes and geometry (``python -m eval``).

Library modules (plain functions; they raise ``ValueError`` / ``FileNotFoundError``):

* views: :mod:`eval.metrics` (PSNR, SSIM, masked and depth errors), :mod:`eval.views` (scoring
  a run's rendered views or two image folders), :mod:`eval.depthmaps` (other methods' depth maps);
* meshes: :mod:`eval.mesh` (the mesh of a trained run, with its :mod:`eval.mesh_options`),
  :mod:`eval.marching_cubes` (density grid and iso-surface), :mod:`eval.flood_fill` (outer
  surface), :mod:`eval.tsdf` (fused depth maps), :mod:`eval.mesh_cleanup` (floaters,
  decimation, colours);
* geometry: :mod:`eval.geometry` (Chamfer, F-score), :mod:`eval.geometry_pictures`
  (``geometry.png``), :mod:`eval.points` (point clouds);
* the report page: :mod:`eval.report`.

The commands (one config dataclass and one function each) are :mod:`eval.commands`, with their own
``__all__``; the command line is :mod:`eval.cli`. The library names below are imported on first
use, so ``import eval`` stays light.
"""

from __future__ import annotations

import importlib

_API = {
    "eval.depthmaps": ("ray_to_z", "read_depth_map"),
    "eval.flood_fill": ("fill_interior",),
    "eval.geometry": ("compare_meshes", "compare_points", "depth_points", "sample_surface"),
    "eval.geometry_pictures": ("render_comparison", "render_points_comparison"),
    "eval.marching_cubes": ("default_level", "density_grid", "extract_mesh", "marching_cubes_grid"),
    "eval.mesh": ("calibrated_level", "run_mesh"),
    "eval.mesh_cleanup": ("clean_mesh", "color_vertices", "decimate"),
    "eval.mesh_options": ("MeshOptions",),
    "eval.metrics": ("depth_mae", "masked_psnr", "mse", "psnr", "ssim"),
    "eval.points": ("load_points",),
    "eval.report": ("build_html",),
    "eval.tsdf": ("fuse_depth_maps", "render_training_depths"),
    "eval.views": ("compare_images", "compare_to_dataset", "mean_metrics", "render_view", "view_metrics"),
}
_MODULE_OF = {name: module for module, names in _API.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    """The public name ``name`` from the module that defines it (imported on first use)."""
    if name not in _MODULE_OF:
        raise AttributeError(f"module 'eval' has no attribute {name!r}")
    return getattr(importlib.import_module(_MODULE_OF[name]), name)
