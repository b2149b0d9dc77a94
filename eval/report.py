"""One self-contained HTML page per run (``RUN/report.html``): the page-building library.

The ``eval report`` command (its config, checks and the atomic write) is in :mod:`eval.commands`.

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

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
import shlex
import time
from pathlib import Path

import numpy as np

from nerfkit.errors import UserError
from nerfkit.meta import versions

ASSETS = Path(__file__).resolve().parent / "assets"
THREE_VERSION = "0.170.0"


# ----------------------------------------------------------------------------- reading the run


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def read_metrics_jsonl(path: Path) -> list[dict]:
    """Lines of ``metrics.jsonl`` as dicts; a truncated last line (training still writing) is
    skipped, a bad line before it is a ValueError with its line number."""
    lines = path.read_text(errors="replace").splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}: line {i + 1}: not valid JSON ({e})") from None
        if not isinstance(r, dict):
            raise ValueError(f"{path}: line {i + 1}: expected a JSON object")
        rows.append(r)
    return rows


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def numeric_keys(rows: list[dict]) -> list[str]:
    """Keys whose values are numbers (or null) in every row that has them, in first-seen order."""
    keys: dict[str, bool] = {}
    for r in rows:
        for k, v in r.items():
            ok = _is_num(v) or v is None
            keys[k] = keys.get(k, True) and ok
    return [k for k, ok in keys.items() if ok and any(_is_num(r.get(k)) for r in rows)]


# ----------------------------------------------------------------------------- mesh and cameras


def decimate_vertex_clustering(
    vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, max_faces: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Cap a mesh at ``max_faces`` faces by vertex clustering on a regular grid.

    Vertices in one cell of a cubic grid become their mean (position and colour); faces whose
    corners fall in fewer than three cells are dropped, and duplicates are removed. The cell is
    the smallest (by bisection on its size) that leaves at most ``max_faces`` faces.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    colors : (n, c) uint8 or None
    max_faces : int, >= 1

    Returns
    -------
    vertices (n', 3) float32, faces (m', 3) int64 with m' <= max_faces, colors (n', c) uint8 or None.
    A mesh already within the cap is returned unchanged (as float32 / int64).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) <= max_faces:
        return v.astype(np.float32), f, colors
    lo = v.min(0)
    ext = float(np.max(v.max(0) - lo)) or 1.0
    small, big = ext / 4096, ext / 2
    best = _cluster(v, f, lo, big)
    for _ in range(18):
        mid = math.sqrt(small * big)
        inv, ff = _cluster(v, f, lo, mid)
        if len(ff) <= max_faces:
            big, best = mid, (inv, ff)
        else:
            small = mid
        if big / small < 1.03:
            break
    return _merge_clusters(v, colors, *best)


def _cluster(v: np.ndarray, f: np.ndarray, lo: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Cluster index of each vertex (cells of side ``cell`` from ``lo``) and the faces between
    three different clusters, each once, in their first order."""
    q = np.floor((v - lo) / cell).astype(np.int64)
    n = int(q.max()) + 2
    key = (q[:, 0] * n + q[:, 1]) * n + q[:, 2]
    _, inv = np.unique(key, return_inverse=True)
    ff = inv.reshape(-1)[f]
    ok = (ff[:, 0] != ff[:, 1]) & (ff[:, 1] != ff[:, 2]) & (ff[:, 0] != ff[:, 2])
    ff = ff[ok]
    srt = np.sort(ff, 1)
    if len(inv) and int(inv.max()) < 2**21:  # pack the sorted corners into one int64 key
        _, first = np.unique((srt[:, 0] << 42) | (srt[:, 1] << 21) | srt[:, 2], return_index=True)
    else:
        _, first = np.unique(srt, axis=0, return_index=True)
    return inv.reshape(-1), ff[np.sort(first)]


def _merge_clusters(v: np.ndarray, colors, inv: np.ndarray, ff: np.ndarray):
    """Each used cluster becomes one vertex at the mean position (and colour) of its vertices."""
    k = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=k).astype(np.float64)[:, None]
    pos = np.stack([np.bincount(inv, v[:, d], k) for d in range(3)], 1) / cnt
    col = None
    if colors is not None:
        c = np.asarray(colors, np.float64)
        col = np.stack([np.bincount(inv, c[:, d], k) for d in range(c.shape[1])], 1) / cnt
        col = np.clip(np.round(col), 0, 255).astype(np.uint8)
    used = np.unique(ff)  # drop clusters that no face uses
    remap = np.full(k, -1, np.int64)
    remap[used] = np.arange(len(used))
    return pos[used].astype(np.float32), remap[ff], (col[used] if col is not None else None)


def frustum_segments(c2w: np.ndarray, fx, fy, cx, cy, width: int, height: int, depth: float) -> np.ndarray:
    """Line segments of camera frustums (apex to the four image corners, and the image rectangle).

    Parameters
    ----------
    c2w : (n, 4, 4) float, camera-to-world, OpenGL axes (x right, y up, looking down -z)
    fx, fy, cx, cy : (n,) float, pinhole intrinsics in pixels
    width, height : int
    depth : float
        z-depth (world units) of the drawn image rectangle.

    Returns
    -------
    (n, 8, 2, 3) float32 world-frame segment end points.
    """
    c2w = np.asarray(c2w, np.float64)
    n = len(c2w)
    u = np.array([0.0, width, width, 0.0])
    v = np.array([0.0, 0.0, height, height])
    fx, fy, cx, cy = (np.broadcast_to(np.asarray(a, np.float64), (n,))[:, None] for a in (fx, fy, cx, cy))
    x = (u[None] - cx) / fx * depth
    y = -(v[None] - cy) / fy * depth
    cam = np.stack([x, y, np.full_like(x, -depth)], -1)  # (n, 4, 3)
    corners = np.einsum("nij,nkj->nki", c2w[:, :3, :3], cam) + c2w[:, None, :3, 3]
    apex = np.broadcast_to(c2w[:, None, :3, 3], (n, 4, 3))
    rays = np.stack([apex, corners], 2)
    rect = np.stack([corners, np.roll(corners, -1, axis=1)], 2)
    return np.concatenate([rays, rect], 1).astype(np.float32)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def scene_payload(mesh_path: Path | None, cams: dict | None, max_faces: int) -> dict:
    """Arrays of the 3D view, base64 of little-endian float32 / uint32 / uint8 buffers."""
    out: dict = {"mesh": None, "cameras": None}
    pts = []
    if mesh_path is not None:
        from nerfkit.mesh import load_mesh

        m = load_mesh(mesh_path)
        colors = None
        vc = getattr(m.visual, "vertex_colors", None) if m.visual.kind == "vertex" else None
        if vc is not None and len(vc) == len(m.vertices):
            colors = np.asarray(vc)[:, :3].astype(np.uint8)
        v, f, c = decimate_vertex_clustering(m.vertices, m.faces, colors, max_faces)
        out["mesh"] = {
            "positions": _b64(v.astype("<f4")),
            "faces": _b64(f.astype("<u2" if len(v) < 2**16 else "<u4")),
            "index_bits": 16 if len(v) < 2**16 else 32,
            "colors": _b64(c) if c is not None else None,
            "n_vertices": len(v),
            "n_faces": len(f),
            "n_faces_file": len(m.faces),
        }
        pts.append(v)
    if cams is not None:
        seg = cams["segments"]
        out["cameras"] = {
            "segments": _b64(seg.reshape(-1, 3).astype("<f4")),
            "n": int(seg.shape[0]),
            "n_total": cams["n_total"],
        }
        pts.append(seg.reshape(-1, 3))
        out["up"] = cams["up"].tolist()
    if pts:
        p = np.concatenate(pts, 0).astype(np.float64)
        lo, hi = p.min(0), p.max(0)
        if out["mesh"]:  # orbit and frame the mesh; the cameras are a wheel turn away
            lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
        out["target"] = [float(x) for x in (lo + hi) / 2]
        out["radius"] = float(np.linalg.norm(hi - lo) / 2) or 1.0
    return out


def training_cameras(data_dir: Path, max_cameras: int) -> dict:
    """Frustum segments of the training split of ``data_dir`` (``datagen.dataset.load_dataset``)."""
    from datagen.dataset import load_dataset

    ds = load_dataset(data_dir, splits=("train",), load_depth=False)
    fr = ds.splits["train"]
    idx = np.arange(fr.n)
    if fr.n > max_cameras:
        idx = np.unique(np.linspace(0, fr.n - 1, max_cameras).round().astype(int))
    c2w = fr.c2w[idx].astype(np.float64)
    centre = np.asarray(ds.aabb, np.float64).mean(0)
    dist = float(np.median(np.linalg.norm(c2w[:, :3, 3] - centre, axis=1)))
    seg = frustum_segments(c2w, fr.fx[idx], fr.fy[idx], fr.cx[idx], fr.cy[idx], fr.width, fr.height, depth=0.12 * dist)
    up = fr.c2w[:, :3, 1].mean(0).astype(np.float64)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-3 else np.array([0.0, 0.0, 1.0])
    return {"segments": seg, "n_total": fr.n, "up": up}


# ----------------------------------------------------------------------------- pictures


def _data_uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def _image_uri(path: Path, shrink_above: int = 0) -> str:
    """``data:`` URI of an image file; a PNG over ``shrink_above`` bytes (0: never) is re-encoded
    with a 256-colour adaptive palette when that makes it smaller (for plots, not renders)."""
    data = path.read_bytes()
    if shrink_above and len(data) > shrink_above and path.suffix.lower() == ".png":
        from PIL import Image

        with Image.open(io.BytesIO(data)) as im:
            buf = io.BytesIO()
            im.convert("RGB").quantize(256).save(buf, format="PNG", optimize=True)
        if buf.tell() < len(data):
            data = buf.getvalue()
    mime = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
    return _data_uri(data, mime.get(path.suffix.lower(), "application/octet-stream"))


def curves_png(rows: list[dict]) -> bytes | None:
    """Loss and train / validation PSNR against step and against training time, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(key, x):
        pts = [(r[x], r[key]) for r in rows if _is_num(r.get(x)) and _is_num(r.get(key)) and math.isfinite(r[key])]
        return (np.array([p[0] for p in pts]), np.array([p[1] for p in pts])) if pts else None

    if not any(series(k, "step") for k in ("loss", "psnr", "val_psnr")):
        return None
    xs = [x for x in ("step", "time") if any(_is_num(r.get(x)) for r in rows)]
    fig, axs = plt.subplots(2, len(xs), figsize=(6.2 * len(xs), 6.4), squeeze=False, constrained_layout=True)
    labels = {"step": "step", "time": "training time (s)"}
    for j, x in enumerate(xs):
        loss = series("loss", x)
        ax = axs[0, j]
        if loss is not None:
            ax.plot(*loss, color="tab:red", lw=1.2)
            if np.all(loss[1] > 0):
                ax.set_yscale("log")
        ax.set_ylabel("loss")
        ax.set_xlabel(labels[x])
        ax.grid(alpha=0.3)
        ax = axs[1, j]
        for key, style in (
            ("psnr", {"color": "tab:blue", "lw": 1.2, "label": "train PSNR"}),
            ("val_psnr", {"color": "tab:green", "marker": "o", "ms": 4, "lw": 1, "label": "validation PSNR"}),
        ):
            s = series(key, x)
            if s is not None:
                ax.plot(*s, **style)
        ax.set_ylabel("PSNR (dB)")
        ax.set_xlabel(labels[x])
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="lower right")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()


# ----------------------------------------------------------------------------- HTML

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


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:0 auto;max-width:1400px;padding:0 16px 40px;color:#222}
h1{margin:16px 0 4px} h2{border-bottom:2px solid #ddd;padding-top:12px} nav a{margin-right:12px}
table{border-collapse:collapse;margin:6px 0} td,th{border:1px solid #ddd;padding:2px 6px;text-align:left;
vertical-align:top} table.kv th{background:#f6f6f6;font-weight:600} .cols{display:flex;gap:24px;flex-wrap:wrap}
.cols>div{flex:1;min-width:320px} .missing{background:#fff4e5;border-left:4px solid #f0a030;padding:6px 10px;
margin:8px 0} code{background:#f3f3f3;padding:1px 4px} img.plot{max-width:100%} img.view{max-width:640px;
width:100%;image-rendering:pixelated} th.sortable{cursor:pointer;background:#eef} th.sorted-asc::after{content:" ▲"}
th.sorted-desc::after{content:" ▼"} .gallery{display:flex;flex-wrap:wrap;gap:8px} figure{margin:0}
.gallery img{height:128px;image-rendering:pixelated} img.spiral{max-width:100%;image-rendering:pixelated}
#view3d-canvas{width:100%;max-width:960px;border:1px solid #ccc;background:#fafafa;display:block}
.note,.hint{color:#666} td.name{white-space:nowrap}
"""

_TABLE_JS = """
(function(){
  function sortTable(table, col, asc){
    var tb = table.tBodies[0], rows = Array.prototype.slice.call(tb.rows);
    rows.sort(function(a, b){
      var x = a.cells[col].getAttribute('data-value'), y = b.cells[col].getAttribute('data-value');
      if (x === null) { x = a.cells[col].textContent; y = b.cells[col].textContent;
        return asc ? x.localeCompare(y) : y.localeCompare(x); }
      var fx = x === '' ? NaN : parseFloat(x), fy = y === '' ? NaN : parseFloat(y);
      if (isNaN(fx) && isNaN(fy)) return 0; if (isNaN(fx)) return 1; if (isNaN(fy)) return -1;
      return asc ? fx - fy : fy - fx;
    });
    rows.forEach(function(r){ tb.appendChild(r); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function(th, i){
      th.classList.remove('sorted-asc', 'sorted-desc');
      if (i === col) th.classList.add(asc ? 'sorted-asc' : 'sorted-desc');
    });
    table.setAttribute('data-sorted', col + (asc ? ' asc' : ' desc'));
  }
  document.querySelectorAll('table.sortable-table').forEach(function(t){
    var ths = t.tHead.rows[0].cells;
    Array.prototype.forEach.call(ths, function(th, i){
      th.classList.add('sortable');
      th.addEventListener('click', function(){ sortTable(t, i, !th.classList.contains('sorted-asc')); });
    });
    var c = parseInt(t.getAttribute('data-sort') || '0', 10);
    if (c > 0) sortTable(t, c, true);  // worst first: lowest PSNR on top
  });
})();
"""

_VIEW_JS = """
(function(){
  var dataEl = document.getElementById('scene-data');
  if (!dataEl) return;
  var status = document.getElementById('view3d-status');
  function blobURL(text){ return URL.createObjectURL(new Blob([text], {type: 'text/javascript'})); }
  function b64(s, Type){ var bin = atob(s), u = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) u[i] = bin.charCodeAt(i); return new Type(u.buffer); }
  var threeURL = blobURL(document.getElementById('three-js').textContent);
  var orbitSrc = document.getElementById('orbit-js').textContent.replace(/from\\s*['"]three['"]/g,
    "from '" + threeURL + "'");
  Promise.all([import(threeURL), import(blobURL(orbitSrc))]).then(function(mods){
    var THREE = mods[0], OrbitControls = mods[1].OrbitControls, data = JSON.parse(dataEl.textContent);
    var canvas = document.getElementById('view3d-canvas'), renderer;
    try { renderer = new THREE.WebGLRenderer({canvas: canvas, antialias: true, preserveDrawingBuffer: true}); }
    catch (e) { status.textContent = 'WebGL is not available in this browser: ' + e.message; return; }
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    var scene = new THREE.Scene(); scene.background = new THREE.Color(0xf4f4f8);
    var up = new THREE.Vector3().fromArray(data.up || [0, 0, 1]).normalize();
    var target = new THREE.Vector3().fromArray(data.target), r = data.radius;
    var camera = new THREE.PerspectiveCamera(40, canvas.width / canvas.height, r * 0.01, r * 100);
    camera.up.copy(up);
    var side = Math.abs(up.z) < 0.9 ? new THREE.Vector3(0, 0, 1) : new THREE.Vector3(1, 0, 0);
    var dir = new THREE.Vector3().crossVectors(up, side).normalize().multiplyScalar(0.8)
      .add(up.clone().multiplyScalar(0.5)).add(side.clone().multiplyScalar(0.6)).normalize();
    camera.position.copy(target).add(dir.multiplyScalar(r * 2.8));
    scene.add(new THREE.HemisphereLight(0xffffff, 0x888888, 1.6));
    var light = new THREE.DirectionalLight(0xffffff, 1.4); camera.add(light); light.position.set(0.3, 1, 0.5);
    scene.add(camera);
    var mesh = null, cams = null, shaded = null, flat = null;
    if (data.mesh) {
      var g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(b64(data.mesh.positions, Float32Array), 3));
      g.setIndex(new THREE.BufferAttribute(b64(data.mesh.faces,
        data.mesh.index_bits === 16 ? Uint16Array : Uint32Array), 1));
      var vc = !!data.mesh.colors;
      if (vc) {
        var c8 = b64(data.mesh.colors, Uint8Array), cf = new Float32Array(c8.length);
        for (var i = 0; i < c8.length; i++) { var s = c8[i] / 255;  // sRGB -> linear
          cf[i] = s <= 0.04045 ? s / 12.92 : Math.pow((s + 0.055) / 1.055, 2.4); }
        g.setAttribute('color', new THREE.BufferAttribute(cf, 3));
      }
      g.computeVertexNormals();
      shaded = new THREE.MeshLambertMaterial({vertexColors: vc, color: vc ? 0xffffff : 0xb0b0c0,
                                              side: THREE.DoubleSide});
      flat = new THREE.MeshBasicMaterial({vertexColors: vc, color: vc ? 0xffffff : 0xb0b0c0,
                                          side: THREE.DoubleSide});
      mesh = new THREE.Mesh(g, shaded); scene.add(mesh);
    }
    if (data.cameras) {
      var cg = new THREE.BufferGeometry();
      cg.setAttribute('position', new THREE.BufferAttribute(b64(data.cameras.segments, Float32Array), 3));
      cams = new THREE.LineSegments(cg, new THREE.LineBasicMaterial({color: 0xd03030}));
      scene.add(cams);
    }
    var controls = new OrbitControls(camera, canvas);
    controls.target.copy(target); controls.update();
    function render(){ renderer.render(scene, camera); }
    function resize(){ var w = canvas.clientWidth, h = Math.round(w * 9 / 16);
      renderer.setSize(w, h, false); camera.aspect = w / h; camera.updateProjectionMatrix(); render(); }
    controls.addEventListener('change', render);
    window.addEventListener('resize', resize);
    function toggle(id, fn){ var el = document.getElementById(id);
      el.addEventListener('change', function(){ fn(el.checked); render(); }); }
    toggle('show-mesh', function(on){ if (mesh) mesh.visible = on; });
    toggle('show-cams', function(on){ if (cams) cams.visible = on; });
    toggle('show-shading', function(on){ if (mesh) mesh.material = on ? shaded : flat; });
    resize();
    status.textContent = 'three.js r' + THREE.REVISION;
    canvas.setAttribute('data-ready', '1');
  }).catch(function(e){ status.textContent = '3D view failed: ' + e; });
})();
"""


def _asset(name: str) -> str:
    text = (ASSETS / name).read_text()
    if "</script" in text.lower():
        raise RuntimeError(f"{name}: contains </script and cannot be inlined")
    return text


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
