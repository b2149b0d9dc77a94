"""What result files record beside their numbers: JSON-safe values and package versions."""

from __future__ import annotations

import math
import platform


def jsonable(x):
    """``x`` with tuples as lists, numpy scalars as Python numbers and NaN/Inf as None (null)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "item") and getattr(x, "shape", None) == ():  # numpy scalar or 0-d array
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def versions(*packages: str) -> dict[str, str | None]:
    """``{"python": ..., name: installed version or None}`` for each distribution name."""
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out
