#!/usr/bin/env python3
"""Fail on any function longer than a limit (default 60 lines) in the product packages.

A function's length is counted from its ``def`` line (decorators excluded) to its last line,
docstring and comments included, as a reader sees it. Nested functions count within their
parent and on their own.

Usage: python scripts/check_function_length.py [--max 60] [--allow FILE] [PATH ...]

``--allow FILE`` names functions (``path.py:qualname`` a line, ``#`` comments) that may be
longer for now; an entry that is no longer needed is reported too, so the list only shrinks.
Exit status 1 when a function is too long or an allow entry is stale, else 0.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PATHS = ("nerfkit", "datagen", "nerf", "eval", "bench")


def long_functions(path: Path, limit: int) -> list[tuple[str, int, int]]:
    """``(qualname, first line, length)`` of each function in ``path`` over ``limit`` lines."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                name = f"{prefix}{child.name}"
                length = child.end_lineno - child.lineno + 1
                if length > limit:
                    found.append((name, child.lineno, length))
                visit(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(tree, "")
    return found


def read_allow(path: Path | None) -> set[str]:
    if path is None:
        return set()
    lines = (line.split("#", 1)[0].strip() for line in path.read_text().splitlines())
    return {line for line in lines if line}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="*", default=DEFAULT_PATHS, help="files or folders")
    p.add_argument("--max", type=int, default=60, help="longest allowed function, in lines")
    p.add_argument("--allow", type=Path, default=None, help="file of path.py:qualname entries")
    args = p.parse_args(argv)
    allow = read_allow(args.allow)
    files = []
    for name in args.paths:
        q = Path(name) if Path(name).is_absolute() else ROOT / name
        files += sorted(q.rglob("*.py")) if q.is_dir() else [q]
    too_long, allowed, checked = [], set(), set()
    for f in files:
        rel = f.relative_to(ROOT).as_posix() if f.is_relative_to(ROOT) else str(f)
        checked.add(rel)
        for name, line, n in long_functions(f, args.max):
            key = f"{rel}:{name}"
            if key in allow:
                allowed.add(key)
            else:
                too_long.append(f"{rel}:{line}: {name} is {n} lines (max {args.max})")
    stale = sorted(k for k in allow - allowed if k.split(":", 1)[0] in checked)  # of the files read
    for msg in too_long:
        print(msg)
    for key in stale:
        print(f"{args.allow}: {key}: no longer over {args.max} lines; remove it from the list")
    if allowed:
        print(f"({len(allowed)} allowed for now in {args.allow})")
    return 1 if too_long or stale else 0


if __name__ == "__main__":
    sys.exit(main())
