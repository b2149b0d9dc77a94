"""The whole report page: its sections in order, the scripts, and the three.js view where there is one."""

from __future__ import annotations

import json
from pathlib import Path

from eval.report.assets import _CSS, _TABLE_JS, _VIEW_JS, _asset
from eval.report.sections import (
    E,
    _section_3d,
    _section_config,
    _section_geometry,
    _section_spiral,
    _section_training,
    _section_views,
)


def _scene_versions(run: Path, data) -> dict | None:
    """The ``versions`` of the run's dataset's scene.json (None where there is none)."""
    if not isinstance(data, str) or not data:
        return None
    sj = Path(data) / "scene.json"
    if not Path(data).is_absolute() and (run / data / "scene.json").is_file():
        sj = run / data / "scene.json"
    if not sj.is_file():
        return None
    try:
        s = json.loads(sj.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return s.get("versions") if isinstance(s, dict) else None


def build_html(
    run: Path, cfg: dict, spiral: str = "", max_faces: int = 50_000, max_cameras: int = 500, progress: bool = True
) -> str:
    """The whole page of the run folder ``run`` with its ``config.json`` ``cfg``, as one string.

    ``spiral``: folder (or file) of a spiral render, empty: searched in the run; ``max_faces``:
    mesh faces shown at most (decimated above); ``max_cameras``: training cameras drawn at most.
    A malformed file is a ``ValueError`` (or :class:`~nerfkit.errors.MeshError`) naming it.
    """
    from tqdm import tqdm

    scene_versions = _scene_versions(run, cfg.get("data"))
    steps = ["views", "training", "spiral", "geometry", "3d", "config"]
    out: dict[str, str] = {}
    bar = tqdm(steps, desc="report", leave=False, disable=not progress)
    for s in bar:
        bar.set_postfix_str(s)
        if s == "views":
            out[s], eval_versions = _section_views(run)
        elif s == "training":
            out[s] = _section_training(run, cfg)
        elif s == "spiral":
            out[s] = _section_spiral(run, spiral)
        elif s == "geometry":
            out[s] = _section_geometry(run)
        elif s == "3d":
            out[s] = _section_3d(run, cfg, max_faces, max_cameras)
        else:
            out[s] = _section_config(run, cfg, scene_versions, eval_versions)
    has3d = 'id="scene-data"' in out["3d"]
    scripts = ""
    if has3d:
        scripts = (
            f'<script type="text/plain" id="three-js">{_asset("three.module.min.js")}</script>'
            f'<script type="text/plain" id="orbit-js">{_asset("OrbitControls.js")}</script>'
            f"<script>{_VIEW_JS}</script>"
        )
    title = f"nerfkit report: {run.resolve().name}"
    anchors = ("training", "views", "spiral", "geometry", "view3d", "config")
    nav = " ".join(f'<a href="#{a}">{"3D view" if a == "view3d" else a}</a>' for a in anchors)
    return (
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        '<link rel="icon" href="data:,">'
        f"<title>{E(title)}</title><style>{_CSS}</style></head><body>"
        f"<h1>{E(title)}</h1><p><code>{E(str(run.resolve()))}</code></p><nav>{nav}</nav>"
        f"{out['training']}{out['views']}{out['spiral']}{out['geometry']}{out['3d']}{out['config']}"
        f"<script>{_TABLE_JS}</script>{scripts}"
        "<p class='note'>three.js r170 (MIT licence, Copyright 2010-2024 three.js authors) is inlined "
        "for the 3D view.</p></body></html>"
    )


__all__ = ["build_html"]
