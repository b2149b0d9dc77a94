"""A decoder of 16-bit PNGs: PIL (and imageio, which uses PIL) reduce 16-bit RGB, RGBA and
grey+alpha PNGs to 8 bits; this reads them without loss (grey 16-bit PIL reads itself)."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from nerfkit.image import to_rgba

__all__ = ["PngError", "png16_colour_type", "read_png16"]


class PngError(ValueError):
    """A malformed PNG file (the message says what is wrong)."""


_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG16_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # colour type -> samples per pixel
_ADAM7 = (
    (0, 0, 8, 8),
    (4, 0, 8, 8),
    (0, 4, 4, 8),
    (2, 0, 4, 4),
    (0, 2, 2, 4),
    (1, 0, 2, 2),
    (0, 1, 1, 2),
)  # (x0, y0, dx, dy) of each interlace pass


def png16_colour_type(path: Path) -> int | None:
    """The IHDR colour type of a 16-bit RGB, grey+alpha or RGBA PNG, else None (PIL reads the rest,
    16-bit grey included, without loss)."""
    with open(path, "rb") as fh:
        head = fh.read(33)
    if len(head) >= 26 and head[:8] == _PNG_SIG and head[12:16] == b"IHDR" and head[24] == 16:
        return head[25] if head[25] in (2, 4, 6) else None
    return None


def _unfilter(rows: np.ndarray, bpp: int) -> np.ndarray:
    """Undo the PNG row filters: rows (h, 1 + stride) uint8 with the filter byte first."""
    h, stride = rows.shape[0], rows.shape[1] - 1
    out = np.zeros((h, stride), np.int32)
    prev = np.zeros(stride, np.int32)
    for y in range(h):
        f = int(rows[y, 0])
        line = rows[y, 1:].astype(np.int32)
        if f == 0:
            cur = line
        elif f == 1:  # sub: a running sum along the row, per byte of the pixel
            cur = np.cumsum(line.reshape(-1, bpp), axis=0).reshape(-1) & 255
        elif f == 2:  # up
            cur = (line + prev) & 255
        elif f in (3, 4):  # average, Paeth: sequential along the row
            cur = line.copy()
            for x in range(0, stride, bpp):
                up = prev[x : x + bpp]
                left = cur[x - bpp : x] if x else np.zeros(bpp, np.int32)
                if f == 3:
                    pred = (left + up) >> 1
                else:
                    ul = prev[x - bpp : x] if x else np.zeros(bpp, np.int32)
                    p = left + up - ul
                    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - ul)
                    pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, ul))
                cur[x : x + bpp] = (cur[x : x + bpp] + pred) & 255
        else:
            raise PngError(f"bad PNG filter type {f} in row {y}")
        out[y] = cur
        prev = cur
    return out.astype(np.uint8)


def read_png16(path: Path) -> np.ndarray:
    """A 16-bit PNG (grey, RGB, grey+alpha, RGBA) as float32 RGBA (h, w, 4), each sample / 65535.

    Raises :class:`PngError` for a truncated or malformed file, ``zlib.error`` for bad image data.
    """
    data = path.read_bytes()
    pos, ihdr, idat = 8, None, []
    while pos + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[pos : pos + 8])
        body = data[pos + 8 : pos + 8 + n]
        if len(body) < n:
            raise PngError(f"truncated PNG chunk {kind!r}")
        if kind == b"IHDR":
            ihdr = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + n
    if ihdr is None or len(ihdr) != 13 or not idat:
        raise PngError("PNG without IHDR or IDAT")
    w, h, _, ctype, _, _, interlace = struct.unpack(">IIBBBBB", ihdr)
    ch = _PNG16_CHANNELS[ctype]
    bpp = 2 * ch
    raw = zlib.decompress(b"".join(idat))
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    out = np.zeros((h, w, ch), np.uint16)
    pos = 0
    for x0, y0, dx, dy in passes:
        pw, ph = len(range(x0, w, dx)), len(range(y0, h, dy))
        if pw == 0 or ph == 0:
            continue
        n = ph * (1 + pw * bpp)
        if len(raw) < pos + n:
            raise PngError("truncated PNG image data")
        rows = np.frombuffer(raw, np.uint8, n, pos).reshape(ph, 1 + pw * bpp)
        pos += n
        px = _unfilter(rows, bpp).reshape(ph, pw, ch, 2).astype(np.uint16)
        out[y0::dy, x0::dx] = (px[..., 0] << 8) | px[..., 1]
    return to_rgba(out.astype(np.float32) / 65535.0)
