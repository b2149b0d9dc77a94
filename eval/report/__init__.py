"""One self-contained HTML page per run (``RUN/report.html``): the page-building library.

The ``eval report`` command (its config, checks and the atomic write) is
:mod:`eval.commands.report`. The page is put together in :mod:`eval.report.page`, from its
sections (:mod:`eval.report.sections`), the run's files as read (:mod:`eval.report.run_files`),
the pictures (:mod:`eval.report.pictures`), the 3D view's data (:mod:`eval.report.scene3d`) and
the page's styles, scripts and vendored three.js (:mod:`eval.report.assets`).

The page opens from disk with no network and no server: images are base64 ``data:`` URIs, the
plots are PNGs made with matplotlib, and the 3D view is three.js r170 (vendored under
``eval/assets/``, MIT) inlined as text and imported from ``blob:`` URLs.

Sections, each read generically from the files the other commands write:

* config and versions: ``RUN/config.json``, the newest checkpoint's name, the versions recorded
  by ``eval psnr`` (``eval_<split>/metrics.json``) and by ``datagen`` (``scene.json``), and the
  versions at report time;
* training: loss, train PSNR and validation PSNR against steps and against training time
  (``RUN/metrics.jsonl``), and the newest validation renders (``RUN/val/``);
* views of each evaluated split (``RUN/eval_<split>/metrics.json`` and its PNGs: ground truth |
  render | error | depth), every numeric key of the per-view entries as a sortable column, worst
  PSNR first;
* the spiral render (``video.gif`` of ``nerf render --path spiral``);
* geometry: every scalar of ``RUN/geometry.json``, its tables, and ``geometry.png``;
* a 3D view of ``RUN/mesh.ply`` (vertex colours; decimated by vertex clustering above
  ``max_faces``) and the training cameras as frustums, orbitable with the mouse.

A piece the run does not have yet is shown as missing, with the command that makes it. A
malformed file that is there (bad JSON, a mesh that does not load) is an error naming the file;
the page is written to a temporary file and renamed, so nothing is half-written.
"""

from eval.report.page import build_html
from eval.report.pictures import curves_png
from eval.report.run_files import numeric_keys, read_metrics_jsonl
from eval.report.scene3d import decimate_vertex_clustering, frustum_segments, scene_payload, training_cameras

__all__ = [
    "build_html",
    "curves_png",
    "decimate_vertex_clustering",
    "frustum_segments",
    "numeric_keys",
    "read_metrics_jsonl",
    "scene_payload",
    "training_cameras",
]
