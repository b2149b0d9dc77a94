"""The command layer of ``python -m eval``: one module per command, its config dataclass and its function.

``eval psnr`` (:mod:`eval.commands.psnr`: :class:`PsnrConfig`, :func:`eval_psnr`,
:func:`eval_run`), ``eval mesh`` (:mod:`eval.commands.mesh`: :class:`MeshConfig`,
:func:`eval_mesh`, :func:`mesh_from_run`), ``eval geometry`` (:mod:`eval.commands.geometry`:
:class:`GeometryConfig`, :func:`eval_geometry`) and ``eval report``
(:mod:`eval.commands.report`: :class:`ReportConfig`, :func:`eval_report`). Every field is a
``--flag`` (:mod:`nerfkit.config`). The commands check their flags, call the library modules
(:mod:`eval.views`, :mod:`eval.mesh`, :mod:`eval.geometry`, :mod:`eval.report`, which take plain
parameters and raise ``ValueError`` / ``FileNotFoundError``), turn those errors into the one-line
error of the flag (:func:`nerfkit.cli.flag_errors`) or of the file
(:func:`nerfkit.cli.file_errors`), print tables and write the result files.
"""

from eval.commands.geometry import GeometryConfig, eval_geometry
from eval.commands.mesh import MeshConfig, eval_mesh, mesh_from_run
from eval.commands.psnr import PsnrConfig, eval_psnr, eval_run
from eval.commands.report import ReportConfig, check_run_dir, eval_report

__all__ = [
    "GeometryConfig",
    "MeshConfig",
    "PsnrConfig",
    "ReportConfig",
    "check_run_dir",
    "eval_geometry",
    "eval_mesh",
    "eval_psnr",
    "eval_report",
    "eval_run",
    "mesh_from_run",
]
