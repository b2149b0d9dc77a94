"""Shared helpers of the bad-input and crash-safety tests: the real CLIs in a subprocess, a tiny
dataset and run, a tree snapshot (to prove nothing was created or overwritten), a PNG writer."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 180  # seconds per CLI call: generous, the machine is shared and slow

# One torch thread: on 2 shared cores, more threads make the tiny runs 10-20x slower.
TINY_TRAIN = [
    "--iters",
    "5",
    "--rays",
    "256",
    "--n-coarse",
    "16",
    "--n-fine",
    "16",
    "--res-density",
    "32",
    "--res-color",
    "16",
    "--coarse-res-density",
    "16",
    "--coarse-res-color",
    "8",
    "--val-every",
    "0",
    "--ckpt-every",
    "5",
    "--no-progress",
    "--threads",
    "1",
    "--device",
    "cpu",
    "--log-every",
    "1",
]
TINY_SCENE = [
    "--preset",
    "sphere",
    "--size",
    "32",
    "--views",
    "8",
    "--val-views",
    "2",
    "--test-views",
    "2",
    "--supersample",
    "1",
    "--quiet",
]


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.pop("PYTHONWARNINGS", None)
    e["OMP_NUM_THREADS"] = "1"
    return e


def run_cli(module: str, *args, timeout: float = TIMEOUT, cwd=None) -> subprocess.CompletedProcess:
    """``python -m module args...`` with captured text output."""
    return subprocess.run(
        [sys.executable, "-m", module, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env(),
        cwd=cwd or ROOT,
    )


def run_main(module: str, *args) -> subprocess.CompletedProcess:
    """``module.cli.main(args)`` in this process, captured as :func:`run_cli` captures a child.

    The same entry point as ``python -m module`` (whose ``__main__`` only calls it), without a
    fresh interpreter importing torch (about 1.3 s a call on this machine). An exception that
    escapes ``main`` is printed as a traceback with status 1, as Python would; torch's thread
    count (which ``nerf train --threads`` sets) is restored afterwards."""
    import contextlib
    import importlib
    import io
    import traceback

    import torch

    main = importlib.import_module(f"{module}.cli").main
    out, err = io.StringIO(), io.StringIO()
    threads = torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main([str(a) for a in args])
            except SystemExit as e:  # argparse, --help
                rc = e.code if isinstance(e.code, int) else int(e.code is not None)
            except Exception:  # what the interpreter would print, and its status
                traceback.print_exc()
                rc = 1
    finally:
        torch.set_num_threads(threads)
    return subprocess.CompletedProcess([module, *map(str, args)], rc, out.getvalue(), err.getvalue())


def popen_cli(module: str, *args, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", module, *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
        cwd=ROOT,
        **kw,
    )


def make_dataset(out: Path, *extra) -> Path:
    p = run_cli("datagen", "make-scene", *TINY_SCENE, "--out", out, *extra)
    assert p.returncode == 0, p.stderr
    return out


def train_run(data: Path, out: Path, *extra) -> subprocess.CompletedProcess:
    p = run_cli("nerf", "train", "--data", data, "--out", out, *TINY_TRAIN, *extra)
    assert p.returncode == 0, p.stderr
    return p


def snapshot(root: Path) -> dict:
    """Every path under ``root`` (and root itself): kind, mtime_ns, and for files size and sha1."""
    root = Path(root)
    out = {}
    if not root.exists():
        return out
    for p in [root, *sorted(root.rglob("*"))]:
        st = p.lstat()
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.is_dir():
            out[rel] = ("dir", st.st_mtime_ns)
        else:
            out[rel] = ("file", st.st_mtime_ns, st.st_size, hashlib.sha1(p.read_bytes()).hexdigest())
    return out


def diff_snapshots(before: dict, after: dict) -> list[str]:
    lines = [f"created {k}" for k in sorted(set(after) - set(before))]
    lines += [f"removed {k}" for k in sorted(set(before) - set(after))]
    lines += [f"changed {k}" for k in sorted(set(before) & set(after)) if before[k] != after[k]]
    return lines


def last_line(text: str) -> str:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def assert_user_error(proc: subprocess.CompletedProcess, *needles: str, rc: int = 2) -> str:
    """Exit ``rc``, no traceback, last stderr line ``error: ...`` containing every needle."""
    err = proc.stderr
    ctx = f"\nrc={proc.returncode}\nstdout:\n{proc.stdout[-2000:]}\nstderr:\n{err[-4000:]}"
    assert proc.returncode == rc, ctx
    assert "Traceback" not in err, ctx
    line = last_line(err)
    assert line.startswith("error: "), ctx
    for n in needles:
        assert str(n) in line, f"{n!r} not in the error line {line!r}" + ctx
    return line


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def edit_json(path: Path, fn) -> None:
    """Apply ``fn`` to the parsed JSON in place (its return value is ignored) and write it back."""
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data, indent=2))


# ----------------------------------------------------------------------------- PNG writer

_COLOR_TYPES = {"L": 0, "RGB": 2, "P": 3, "LA": 4, "RGBA": 6}


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _filter_row(f: int, line: np.ndarray, prev: np.ndarray, bpp: int) -> np.ndarray:
    x, up = line.astype(np.int32), prev.astype(np.int32)
    left = np.concatenate([np.zeros(bpp, np.int32), x[:-bpp]])
    ul = np.concatenate([np.zeros(bpp, np.int32), up[:-bpp]])
    if f == 0:
        pred = np.zeros_like(x)
    elif f == 1:
        pred = left
    elif f == 2:
        pred = up
    elif f == 3:
        pred = (left + up) >> 1
    else:
        p = left + up - ul
        pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - ul)
        pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
    return ((x - pred) & 255).astype(np.uint8)


def write_png(path: Path, pixels: np.ndarray, mode: str, palette=None, trns=None, filters=(0,)) -> None:
    """A PNG written by hand (independent of PIL and imageio), non-interlaced.

    pixels : (h, w) for L and P, (h, w, c) otherwise; uint8 (bit depth 8) or uint16 (16).
    palette : (n, 3) uint8 for P; trns : (n,) uint8 alpha of the palette entries.
    filters : PNG row filter types (0 none, 1 sub, 2 up, 3 average, 4 Paeth), cycled over rows.
    """
    a = np.asarray(pixels)
    depth = 16 if a.dtype == np.uint16 else 8
    h, w = a.shape[:2]
    rows = np.frombuffer(a.astype(">u2" if depth == 16 else "u1").tobytes(), np.uint8).reshape(h, -1)
    bpp = max(1, rows.shape[1] // w)
    prev = np.zeros(rows.shape[1], np.uint8)
    data = b""
    for i in range(h):
        f = filters[i % len(filters)]
        data += bytes([f]) + _filter_row(f, rows[i], prev, bpp).tobytes()
        prev = rows[i]
    ihdr = struct.pack(">IIBBBBB", w, h, depth, _COLOR_TYPES[mode], 0, 0, 0)
    png = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr)
    if mode == "P":
        png += _chunk(b"PLTE", np.asarray(palette, np.uint8).tobytes())
        if trns is not None:
            png += _chunk(b"tRNS", np.asarray(trns, np.uint8).tobytes())
    png += _chunk(b"IDAT", zlib.compress(data)) + _chunk(b"IEND", b"")
    Path(path).write_bytes(png)
