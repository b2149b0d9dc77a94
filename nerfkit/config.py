"""Config dataclasses: their fields, their ``--flags``, and JSON config files.

Every command has one dataclass config. Each field is made with :func:`config_field`: a default
and a one-line ``help`` in its metadata; :func:`add_config_args` turns the fields into ``--flags``
(``--rays``, ``--lr-decay``) whose help shows the default, and :func:`config_from_args` builds the
config from defaults, then an optional JSON config file (``--config FILE``), then the flags given.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any

from nerfkit.errors import UserError


def config_field(default: Any, help: str, **metadata: Any) -> Any:
    """A config field with a default and its one-line ``--help`` text (and e.g. ``choices``)."""
    return dataclasses.field(default=default, metadata={"help": help, **metadata})


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _field_type(cls, f: dataclasses.Field):
    hints = typing.get_type_hints(cls)
    t = hints[f.name]
    origin = typing.get_origin(t)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X], X | None
        args = [a for a in typing.get_args(t) if a is not type(None)]
        t = args[0]
    return t


def _parse_bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")


def _parse_tuple_of(elem):
    def parse(s: str):
        parts = [p for p in s.replace(" ", "").split(",") if p]
        try:
            return tuple(elem(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {s!r}") from None

    return parse


def add_config_args(parser: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    """Add one ``--flag`` per field of the dataclass ``cls``; the default is None (= not given)."""
    for f in dataclasses.fields(cls):
        if f.name in skip or f.metadata.get("cli") is False:
            continue
        t = _field_type(cls, f)
        default = (
            f.default
            if f.default is not dataclasses.MISSING
            else (f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        )
        help_text = f.metadata.get("help", "")
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        kw: dict[str, Any] = dict(default=None, help=f"{help_text} (default: {shown})")
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if t is bool:
            kw["type"] = _parse_bool
            kw["metavar"] = "BOOL"
        elif typing.get_origin(t) is tuple:
            elem = typing.get_args(t)[0]
            kw["type"] = _parse_tuple_of(elem)
            kw["metavar"] = "A,B,..."
        elif t in (int, float, str):
            kw["type"] = t
        elif t is Path:
            kw["type"] = Path
        else:
            kw["type"] = str
        parser.add_argument(_flag(f.name), dest=f.name, **kw)


def config_from_dict(cls, values: dict, source: str, base=None):
    """Build ``cls`` from ``base`` (or defaults) updated with ``values``; unknown keys are errors."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = dataclasses.asdict(base) if base is not None else {}
    for key, val in values.items():
        k = key.replace("-", "_")
        if k not in names:
            raise UserError(f"{source}: unknown config key {key!r}")
        t = _field_type(cls, names[k])
        name = getattr(t, "__name__", str(t))
        try:
            if t is bool and not isinstance(val, bool):
                val = _parse_bool(str(val))
            elif typing.get_origin(t) is tuple:
                elem = typing.get_args(t)[0]
                if not isinstance(val, (list, tuple)):
                    raise TypeError
                if not all(isinstance(v, elem) and not isinstance(v, bool) for v in val):
                    raise TypeError
                name = f"a list of {elem.__name__}"
                val = tuple(val)
            elif t is float and isinstance(val, (int, float)) and not isinstance(val, bool):
                val = float(val)
            elif t is Path and isinstance(val, str):
                val = Path(val)
            elif t in (int, float, str) and (not isinstance(val, t) or isinstance(val, bool)):
                raise TypeError
        except (TypeError, argparse.ArgumentTypeError):
            if typing.get_origin(t) is tuple:
                name = f"a list of {typing.get_args(t)[0].__name__}"
            raise UserError(f"{source}: {key}: expected {name}, got {val!r}") from None
        choices = names[k].metadata.get("choices")
        if choices is not None and val not in choices:
            raise UserError(f"{source}: {key}: {val!r} is not one of {', '.join(map(str, choices))}")
        kwargs[k] = val
    return cls(**kwargs)


def load_config_file(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: config file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object of config fields")
    return data


def config_from_args(cls, args: argparse.Namespace, base=None, config_file: Path | None = None):
    """Defaults (or ``base``) <- config file <- flags that were given on the command line."""
    cfg = base if base is not None else cls()
    if config_file is not None:
        cfg = config_from_dict(cls, load_config_file(config_file), str(config_file), base=cfg)
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if getattr(args, f.name, None) is not None}
    return config_from_dict(cls, given, "command line", base=cfg)
