"""What every command line shares: the argparse parser class and the entry-point wrapper.

A :class:`~nerfkit.errors.UserError` becomes one ``error: <message>`` line on stderr and exit
status 2, and so does an ``OSError`` that no layer below named (``error: <file>: cannot write or
read (<reason>)``: a full disk, a file-size limit); ``--debug`` anywhere on the command line also
prints its traceback.
"""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from nerfkit.errors import UserError

DEBUG_HELP = "--debug (anywhere on the command line): print the traceback of an error"


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors become one-line :class:`UserError` (exit 2, no usage dump)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("epilog", DEBUG_HELP)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        raise UserError(f"{self.prog}: {message}")


@contextmanager
def flag_errors(flag: str) -> Iterator[None]:
    """The command layer's mapping of a library error to the one-line error of its flag.

    A ``ValueError`` or ``FileNotFoundError`` (whose message says what is wrong) raised inside
    becomes ``UserError("<flag>: <message>")``; a :class:`UserError` passes through unchanged.
    """
    try:
        yield
    except UserError:
        raise
    except (ValueError, FileNotFoundError) as e:
        raise UserError(f"{flag}: {e}") from e


@contextmanager
def file_errors() -> Iterator[None]:
    """Like :func:`flag_errors` for library errors whose message already names their file.

    A ``ValueError`` or ``FileNotFoundError`` raised inside becomes ``UserError(<message>)`` with
    the message unchanged; a :class:`UserError` passes through unchanged.
    """
    try:
        yield
    except UserError:
        raise
    except (ValueError, FileNotFoundError) as e:
        raise UserError(str(e)) from e


def run_main(fn: Callable[[list[str]], int | None], argv: list[str] | None = None) -> int:
    """Run a CLI entry point: a :class:`UserError` becomes one line on stderr and exit status 2.
    Freed memory is kept for reuse from here on (:func:`nerfkit.memory.reuse_freed_memory`)."""
    from nerfkit.memory import reuse_freed_memory

    reuse_freed_memory()
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if debug:
        argv.remove("--debug")
    try:
        rc = fn(argv)
        return int(rc or 0)
    except UserError as e:
        if debug:
            traceback.print_exc()
        msg = " ".join(str(e).split("\n"))
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except OSError as e:  # a write the system refused: disk full, a file-size limit, permissions
        if debug:
            traceback.print_exc()
        if e.strerror is None:  # raised with a message of its own
            msg = " ".join(str(e).split()) or e.__class__.__name__
        else:
            msg = f"{e.filename}: cannot write or read ({e.strerror})" if e.filename else e.strerror
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
