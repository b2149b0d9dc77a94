"""``eval report``: its config (:class:`ReportConfig`) and command (:func:`eval_report`): the
page of :mod:`eval.report`, written atomically."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from nerfkit.cli import file_errors, flag_errors
from nerfkit.config import config_field
from nerfkit.errors import UserError


@dataclass
class ReportConfig:
    """``eval report``: write one self-contained HTML page of a run (opens from disk, no network)."""

    run: str = config_field("", "run directory")
    out: str = config_field("", "output HTML file; default RUN/report.html")
    spiral: str = config_field("", "folder of a spiral render (video.gif); default RUN/spiral, else RUN/*spiral*/")
    max_faces: int = config_field(50_000, "mesh faces shown in the 3D view at most (decimated above)")
    max_cameras: int = config_field(500, "training cameras drawn as frustums at most (evenly subsampled)")
    progress: bool = config_field(True, "show a progress bar")


def check_run_dir(run_dir: str | Path) -> tuple[Path, dict]:
    """The run's folder and its ``config.json``; UserError if it is not a run directory.

    The report reads files only (no checkpoint is needed), so a run that has just started, with
    a config and nothing else, is a run.
    """
    from nerf.train.checkpoint import read_run_json

    if not str(run_dir):
        raise UserError("--run: required (a run directory)")
    with flag_errors("--run"):
        return Path(run_dir), read_run_json(run_dir)


def eval_report(cfg: ReportConfig) -> Path:
    """Run ``eval report``: write the page to ``cfg.out`` (default ``RUN/report.html``) atomically."""
    from eval.report import build_html
    from nerfkit.atomic import write_text_atomic

    if cfg.max_faces < 1:
        raise UserError(f"--max-faces: must be >= 1, got {cfg.max_faces}")
    if cfg.max_cameras < 0:
        raise UserError(f"--max-cameras: must be >= 0, got {cfg.max_cameras}")
    t0 = time.perf_counter()
    run, run_cfg = check_run_dir(cfg.run)
    out = Path(cfg.out) if cfg.out else run / "report.html"
    if out.is_dir():
        raise UserError(f"--out {out}: is a directory")
    if not out.parent.is_dir():
        raise UserError(f"--out {out}: folder {out.parent} does not exist")
    with file_errors():
        page = build_html(run, run_cfg, cfg.spiral, cfg.max_faces, cfg.max_cameras, cfg.progress)
    write_text_atomic(out, page)
    mb = out.stat().st_size / 2**20
    print(f"wrote {out} ({mb:.2f} MB in {time.perf_counter() - t0:.1f} s)")
    return out


__all__ = ["ReportConfig", "check_run_dir", "eval_report"]
