"""The report's sections (training, views, spiral, geometry, 3D view, config and versions), each
read from the files the other commands write, and the HTML helpers they share."""

from __future__ import annotations

import html
import json
import math
import re
import shlex
import time
from pathlib import Path

from eval.report.assets import THREE_VERSION
from eval.report.pictures import _data_uri, _image_uri, curves_png
from eval.report.run_files import _is_num, _read_json, numeric_keys, read_metrics_jsonl
from eval.report.scene3d import scene_payload, training_cameras
from nerfkit.errors import UserError
from nerfkit.meta import versions

E = html.escape


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.3e}"
    if isinstance(v, (list, tuple, dict)):
        return E(json.dumps(v))
    return E(str(v))


def _kv_table(d: dict, cls: str = "kv") -> str:
    rows = "".join(f"<tr><th>{E(str(k))}</th><td>{_fmt(v)}</td></tr>" for k, v in d.items())
    return f'<table class="{cls}">{rows}</table>'


def _missing(what: str, cmd: str) -> str:
    return (
        f'<div class="missing" data-missing="{E(what)}"><b>missing:</b> {E(what)}. '
        f"Make it with <code>{E(cmd)}</code></div>"
    )


def _cmd(*parts) -> str:
    return " ".join(shlex.quote(str(p)) for p in parts)


def _versions_now() -> dict:
    names = ("nerfkit", "torch", "numpy", "trimesh", "scikit-image", "matplotlib")
    return {**versions(*names), "three.js (3D view)": THREE_VERSION}


def _section_config(run: Path, cfg: dict, scene_versions: dict | None, eval_versions: dict) -> str:
    parts = ["<h2 id='config'>Config and versions</h2>"]
    try:
        from nerf.train.checkpoint import list_checkpoints

        ck = list_checkpoints(run)
    except ImportError:
        ck = []
    info = {
        "run": str(run.resolve()),
        "newest checkpoint": ck[0].name if ck else None,
        "report written": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }
    parts.append(_kv_table(info))
    if not ck:
        parts.append(
            _missing(
                "checkpoint", _cmd("python", "-m", "nerf", "train", "--data", cfg.get("data", "DATA"), "--out", run)
            )
        )
    parts.append("<div class='cols'><div><h3>config.json</h3>" + _kv_table(cfg) + "</div><div>")
    parts.append("<h3>versions (report)</h3>" + _kv_table(_versions_now()))
    for where, vers in eval_versions.items():
        parts.append(f"<h3>versions ({E(where)})</h3>" + _kv_table(vers))
    if scene_versions:
        parts.append("<h3>versions (dataset: scene.json)</h3>" + _kv_table(scene_versions))
    parts.append("</div></div>")
    return "".join(parts)


def _section_training(run: Path, cfg: dict) -> str:
    parts = ["<h2 id='training'>Training</h2>"]
    path = run / "metrics.jsonl"
    rows = read_metrics_jsonl(path) if path.is_file() else []
    png = curves_png(rows) if rows else None
    if png is None:
        parts.append(
            _missing(
                "training metrics (metrics.jsonl)",
                _cmd("python", "-m", "nerf", "train", "--data", cfg.get("data", "DATA"), "--out", run, "--resume"),
            )
        )
    else:
        last = {k: v for k, v in rows[-1].items()}
        vals = [r for r in rows if _is_num(r.get("val_psnr"))]
        if vals and "val_psnr" not in last:
            last["val_psnr (newest)"] = vals[-1]["val_psnr"]
        parts.append("<h3>newest line of metrics.jsonl</h3>" + _kv_table(last))
        parts.append(f'<img class="plot" alt="training curves" src="{_data_uri(png, "image/png")}">')
    val = run / "val"
    pngs = sorted(val.glob("*.png")) if val.is_dir() else []
    if pngs:
        groups: dict[str, list[Path]] = {}
        for p in pngs:
            groups.setdefault(re.sub(r"_view\d+$", "", p.stem), []).append(p)
        newest = max(groups)
        imgs = "".join(
            f'<figure><img src="{_image_uri(p)}" alt="{E(p.name)}"><figcaption>{E(p.name)}</figcaption></figure>'
            for p in groups[newest][:8]
        )
        parts.append(
            f"<h3>newest validation renders ({E(newest)}; ground truth | render)</h3><div class='gallery'>{imgs}</div>"
        )
    return "".join(parts)


def _section_views(run: Path) -> tuple[str, dict]:
    parts = ["<h2 id='views'>Views</h2>"]
    versions = {}
    dirs = sorted(
        (d for d in run.glob("eval_*") if (d / "metrics.json").is_file()), key=lambda d: (d.name != "eval_test", d.name)
    )
    if not any(d.name == "eval_test" for d in dirs):
        parts.append(
            _missing(
                "evaluation of the test views (eval_test/metrics.json)",
                _cmd("python", "-m", "eval", "psnr", "--run", run, "--split", "test"),
            )
        )
    for d in dirs:
        mpath = d / "metrics.json"
        m = _read_json(mpath)
        views = m.get("views") if isinstance(m, dict) else None
        if not isinstance(views, list) or not all(isinstance(v, dict) for v in views):
            raise ValueError(f"{mpath}: views: expected a list of objects")
        if isinstance(m.get("versions"), dict):
            versions[f"{d.name}/metrics.json"] = m["versions"]
        split = m.get("split", d.name[len("eval_") :])
        keys = numeric_keys(views)
        sort_key = "psnr" if "psnr" in keys else (keys[0] if keys else "")
        parts.append(
            f"<h3>{E(str(split))} split: {len(views)} views "
            f"(<code>{E(d.name)}/</code>, step {_fmt(m.get('step'))})</h3>"
        )
        if isinstance(m.get("mean"), dict):
            mean = {k: v for k, v in m["mean"].items() if _is_num(v) or v is None}
            parts.append("<p>mean over views:</p>" + _kv_table(mean, "kv wide"))
        head = "".join(f'<th class="sortable" data-key="{i + 1}">{E(k)}</th>' for i, k in enumerate(keys))
        body = []
        for v in views:
            name = str(v.get("name", ""))
            img = d / f"{Path(name).name}.png"
            pic = (
                f'<img class="view" loading="eager" alt="{E(name)}" src="{_image_uri(img)}">'
                if img.is_file()
                else '<span class="missing-img">no picture</span>'
            )
            cells = "".join(
                f'<td data-value="{v[k] if _is_num(v.get(k)) and math.isfinite(v[k]) else ""}">{_fmt(v.get(k))}</td>'
                for k in keys
            )
            body.append(f"<tr><td class='name'>{E(name)}<br>{pic}</td>{cells}</tr>")
        parts.append(
            f'<p class="hint">Pictures: ground truth | render | error | depth. Click a column to sort '
            f"(sorted by {E(sort_key)}, worst first).</p>"
            f'<table class="views sortable-table" data-sort="{keys.index(sort_key) + 1 if keys else 0}">'
            f"<thead><tr><th>view (GT | render | error | depth)</th>{head}</tr></thead>"
            f"<tbody>{''.join(body)}</tbody></table>"
        )
    return "".join(parts), versions


def _find_spiral(run: Path, spiral: str) -> Path | None:
    if spiral:
        p = Path(spiral)
        p = p / "video.gif" if p.is_dir() else p
        return p if p.is_file() else None
    for cand in [run / "spiral" / "video.gif", *sorted(run.glob("*spiral*/video.gif"))]:
        if cand.is_file():
            return cand
    return None


def _section_spiral(run: Path, spiral: str) -> str:
    parts = ["<h2 id='spiral'>Spiral render</h2>"]
    gif = _find_spiral(run, spiral)
    if gif is None:
        parts.append(
            _missing(
                "spiral render (video.gif)",
                _cmd("python", "-m", "nerf", "render", "--run", run, "--path", "spiral", "--out", run / "spiral"),
            )
        )
    else:
        parts.append(
            f"<p><code>{E(str(gif))}</code> (colour | depth)</p>"
            f'<img class="spiral" alt="spiral render" src="{_image_uri(gif)}">'
        )
    return "".join(parts)


def _section_geometry(run: Path) -> str:
    parts = ["<h2 id='geometry'>Geometry</h2>"]
    gj = run / "geometry.json"
    if not gj.is_file():
        parts.append(
            _missing(
                "geometry metrics (geometry.json, geometry.png)", _cmd("python", "-m", "eval", "geometry", "--run", run)
            )
        )
        return "".join(parts)
    g = _read_json(gj)
    if not isinstance(g, dict):
        raise ValueError(f"{gj}: expected a JSON object")
    scalars = {k: v for k, v in g.items() if not isinstance(v, (list, dict))}
    parts.append(_kv_table(scalars, "kv wide"))
    for k, v in g.items():
        if isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
            cols = list(dict.fromkeys(c for r in v for c in r))
            head = "".join(f"<th>{E(c)}</th>" for c in cols)
            body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in cols) + "</tr>" for r in v)
            parts.append(
                f"<h3>{E(k)}</h3><table class='grid'><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
            )
    png = run / "geometry.png"
    if png.is_file():
        parts.append(f'<img class="plot" alt="geometry.png" src="{_image_uri(png, 200_000)}">')
    return "".join(parts)


def _section_3d(run: Path, cfg: dict, max_faces: int, max_cameras: int) -> str:
    parts = ["<h2 id='view3d'>3D view</h2>"]
    mesh_path = run / "mesh.ply"
    if not mesh_path.is_file():
        parts.append(
            _missing(
                "extracted mesh (mesh.ply)", _cmd("python", "-m", "eval", "mesh", "--run", run, "--out", mesh_path)
            )
        )
        mesh_path = None
    cams, note = None, ""
    data = cfg.get("data")
    if max_cameras == 0:
        pass
    elif isinstance(data, str) and data:
        dd = Path(data)
        if not dd.is_absolute() and (run / dd).exists():
            dd = run / dd
        try:
            cams = training_cameras(dd, max_cameras)
        except UserError as e:
            note = f"training cameras not shown: {e}"
    else:
        note = "training cameras not shown: config.json has no data path"
    if note:
        parts.append(f"<p class='note'>{E(note)}</p>")
    if mesh_path is None and cams is None:
        return "".join(parts)
    payload = scene_payload(mesh_path, cams, max_faces)
    m = payload["mesh"]
    desc = []
    if m:
        dec = f", decimated from {m['n_faces_file']}" if m["n_faces"] < m["n_faces_file"] else ""
        desc.append(f"mesh.ply: {m['n_faces']} faces{dec}, {m['n_vertices']} vertices")
    if payload["cameras"]:
        c = payload["cameras"]
        desc.append(f"{c['n']} of {c['n_total']} training cameras")
    js = json.dumps(payload).replace("</", "<\\/")
    parts.append(
        f"<p>{E('; '.join(desc))}. Drag to orbit, right-drag to pan, wheel to zoom.</p>"
        '<div class="toggles"><label><input type="checkbox" id="show-mesh" checked> mesh</label> '
        '<label><input type="checkbox" id="show-cams" checked> cameras</label> '
        '<label><input type="checkbox" id="show-shading" checked> shading</label> '
        '<span id="view3d-status">loading…</span></div>'
        '<canvas id="view3d-canvas" width="960" height="540"></canvas>'
        f'<script type="application/json" id="scene-data">{js}</script>'
    )
    return "".join(parts)


__all__: list[str] = []
