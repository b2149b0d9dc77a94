"""Write a posed dataset for other reconstruction methods (``datagen export``): COLMAP, NeuS, nerfstudio.

Layers: this package is the library, one module per role. :class:`ExportConfig`
(:mod:`~datagen.export.config`) is the parameter object of :func:`export`
(:mod:`~datagen.export.run`; its fields are also the command's ``--flags``);
:func:`export_colmap`, :func:`export_neus` and :func:`export_nerfstudio` (one module per format)
each write one format into a folder from a dataset loaded by :func:`datagen.dataset.load_dataset`
(the one package that reads the dataset format) and the ground-truth mesh, and return the paths
they wrote; what they share is in :mod:`~datagen.export.views`. :func:`export` writes into
``.NAME.tmp-PID`` beside ``--out`` and renames it into place when complete (an existing ``--out``
only with ``--overwrite``), as ``datagen make-scene`` does (:mod:`datagen.output`).

Every exported split's cameras stay in the dataset's own world frame (no re-centring or scaling;
NeuS's ``scale_mat`` carries its normalisation). Images are RGB composited on the dataset's
background; masks are ``alpha > mask_threshold`` as 0 / 255; depth maps (z-depth) are 16-bit PNGs
in thousandths of a world unit (nerfstudio's default ``depth_unit_scale_factor`` 1e-3). Camera
frames: ours is OpenGL (x right, y up, looking down -z); COLMAP's and NeuS's (IDR's) is OpenCV
(x right, y down, looking down +z): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``. See docs/export.md.
"""

from __future__ import annotations

from datagen.export.colmap import export_colmap
from datagen.export.config import BACKGROUND_CHOICES, DEPTH_CHOICES, FORMATS, ExportConfig, parse_splits, validate
from datagen.export.nerfstudio import export_nerfstudio
from datagen.export.neus import export_neus
from datagen.export.run import WRITERS, export
from datagen.export.views import DEPTH_UNIT, GL_TO_CV, View, export_views

__all__ = [
    "BACKGROUND_CHOICES",
    "DEPTH_CHOICES",
    "DEPTH_UNIT",
    "FORMATS",
    "GL_TO_CV",
    "WRITERS",
    "ExportConfig",
    "View",
    "export",
    "export_colmap",
    "export_nerfstudio",
    "export_neus",
    "export_views",
    "parse_splits",
    "validate",
]
