"""The run's files as the report reads them: JSON, ``metrics.jsonl`` (a truncated last line
skipped) and the numeric columns of a list of rows."""

from __future__ import annotations

import json
from pathlib import Path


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


__all__ = ["numeric_keys", "read_metrics_jsonl"]
