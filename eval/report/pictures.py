"""The report's pictures: image files and PNG bytes as ``data:`` URIs, and the training curves."""

from __future__ import annotations

import base64
import io
import math
from pathlib import Path

import numpy as np

from eval.report.run_files import _is_num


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


__all__ = ["curves_png"]
