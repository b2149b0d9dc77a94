"""Atomic files and folders, and removal of the temporaries of writers that were killed.

A writer makes ``<name>.tmp<sep><PID>`` (a file or a folder) beside its target, then renames it
into place: readers see the old target or the new one, never half of either. A writer killed by
SIGKILL or a power loss leaves its temporary behind; :func:`remove_orphans` removes those whose
process is gone and leaves the temporaries of live processes alone.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (True where we cannot tell, e.g. another user's)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # someone else's process, or we cannot tell: leave its files alone
    return True


def remove_orphans(folder: Path, pattern: str, sep: str) -> list[Path]:
    """Remove the entries of ``folder`` matching ``pattern`` whose writer is gone.

    Each name ends in ``<sep><PID>``; entries of this process, of live processes and names
    without a PID are kept. Folders are removed with their contents. Returns what was removed.
    """
    removed = []
    for p in Path(folder).glob(pattern):
        pid = p.name.rsplit(sep, 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid() or pid_alive(int(pid)):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def fsync_dir(folder: Path) -> None:
    """Flush a folder's entries (a rename into it) to disk where the platform allows."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``).

    Returns False where the platform or file system has no such call (nothing was changed);
    other failures raise ``OSError``.
    """
    import ctypes
    import errno

    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):  # not Linux, or a libc older than glibc 2.28
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(tmp: Path, out: Path, overwrite: bool) -> None:
    """Move the finished folder ``tmp`` to ``out``; an existing ``out`` is replaced only with
    ``overwrite`` (``FileExistsError`` otherwise).

    The replacement is one atomic exchange of the two folders where the system has one (Linux),
    so ``out`` is always complete: a writer killed right after it leaves the old folder under
    ``tmp``'s name, which :func:`remove_orphans` clears. Elsewhere it is two renames via
    ``.NAME.old-PID``, and a failure between them puts the old ``out`` back.
    """
    tmp, out = Path(tmp), Path(out)
    if not out.exists():
        os.replace(tmp, out)
        return
    if not overwrite:
        raise FileExistsError(f"{out} already exists")
    if exchange(tmp, out):
        shutil.rmtree(tmp, ignore_errors=True)  # now the old folder
        return
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through ``.NAME.tmp-PID``, fsync and a rename: a failed write
    (disk full, a file-size limit) leaves the previous ``path`` as it was and no temporary."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:  # a failed write() names no file: name the one that was being written
        if e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` as :func:`write_bytes_atomic` does."""
    write_bytes_atomic(path, text.encode("utf-8"))
