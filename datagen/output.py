"""The output folder of ``datagen make-scene`` and ``datagen export``, written atomically.

Everything is written into a temporary folder ``.NAME.tmp-PID`` next to ``--out`` and moved
into place only when complete (:func:`written_atomically`); on any error (or Ctrl-C) the
temporary folder is removed and an existing ``--out`` is left untouched. A run killed outright
(SIGKILL) leaves its temporary folder; the next run on the same ``--out`` removes it.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from nerfkit.atomic import remove_orphans, replace_dir
from nerfkit.errors import UserError

__all__ = [
    "check_out",
    "fresh_tmp",
    "written_atomically",
]


def check_out(out: Path, overwrite: bool) -> None:
    """A :class:`UserError` on ``--out`` where ``out`` cannot be (re)placed: a parent that is a
    file, an existing ``out`` without ``overwrite``, or one that is not a folder."""
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            raise UserError(f"--out: {parent} is not a folder")
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise UserError(f"--out: {out} already exists (use --overwrite to replace it)")
        if not out.is_dir() or out.is_symlink():
            raise UserError(f"--out: {out} exists and is not a folder; not replacing it")


def fresh_tmp(out: Path) -> Path:
    """``.NAME.tmp-PID`` beside ``out`` (not yet made), after removing killed runs' leftovers:
    their ``.NAME.tmp-PID`` (a half-written dataset, or the old one that an atomic exchange of
    :func:`~nerfkit.atomic.replace_dir` swapped out just before the kill) and, once ``out``
    exists, ``.NAME.old-PID`` (only where the system has no atomic exchange: killed between its
    two renames, the old dataset is all there is)."""
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_orphans(out.parent, f".{out.name}.tmp-*", sep="-")
        if out.exists():
            remove_orphans(out.parent, f".{out.name}.old-*", sep="-")
        if tmp.exists():
            shutil.rmtree(tmp)
    except OSError as e:
        raise UserError(f"--out: cannot create {tmp} ({e.strerror or e.__class__.__name__})") from e
    return tmp


@contextmanager
def written_atomically(out: Path, overwrite: bool) -> Iterator[Path]:
    """Yield a fresh temporary folder (:func:`fresh_tmp`) to write into; renamed to ``out`` when
    the block completes (replacing it only with ``overwrite``).

    Any error removes the temporary folder and leaves ``out`` untouched; an ``OSError`` (disk
    full, permissions) becomes a one-line :class:`UserError` naming the file.
    """
    tmp = fresh_tmp(out)
    try:
        tmp.mkdir()
        yield tmp
        try:
            replace_dir(tmp, out, overwrite)
        except FileExistsError:  # appeared while we were writing
            raise UserError(f"--out: {out} already exists (use --overwrite to replace it)") from None
    except OSError as e:  # disk full, permissions: name the file, keep the one-line contract
        shutil.rmtree(tmp, ignore_errors=True)
        raise UserError(f"--out: cannot write {e.filename or tmp} ({e.strerror or e})") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
