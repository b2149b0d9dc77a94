"""``python -m eval {psnr,mesh,geometry,report}``: the evaluation commands (parse, then call)."""

from __future__ import annotations

import argparse
from pathlib import Path

from nerfkit.cli import OneLineParser, run_main
from nerfkit.config import add_config_args, config_from_args

# command: (module of the command layer, config dataclass, function, help)
COMMANDS = {
    "psnr": (
        "eval.commands.psnr",
        "PsnrConfig",
        "eval_psnr",
        "image metrics of a run's renders, or of two image folders",
    ),
    "mesh": (
        "eval.commands.mesh",
        "MeshConfig",
        "eval_mesh",
        "extract a colored mesh from a run (TSDF fusion of rendered depth, or marching cubes)",
    ),
    "geometry": (
        "eval.commands.geometry",
        "GeometryConfig",
        "eval_geometry",
        "Chamfer / F-score of a mesh against the GT",
    ),
    "report": (
        "eval.commands.report",
        "ReportConfig",
        "eval_report",
        "one self-contained HTML page of a run (RUN/report.html)",
    ),
}


def _parser() -> argparse.ArgumentParser:
    import importlib

    p = OneLineParser(prog="eval", description="Evaluate NeRF runs: views and geometry.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for name, (mod, cfg_name, _, help_text) in COMMANDS.items():
        cls = getattr(importlib.import_module(mod), cfg_name)
        sp = sub.add_parser(name, help=help_text, description=cls.__doc__)
        sp.add_argument("--config", type=Path, default=None, help="JSON file of config fields")
        add_config_args(sp, cls)
    return p


def _main(argv: list[str] | None) -> int:
    import importlib

    args = _parser().parse_args(argv)
    mod, cfg_name, fn_name, _ = COMMANDS[args.command]
    m = importlib.import_module(mod)
    cfg = config_from_args(getattr(m, cfg_name), args, config_file=args.config)
    getattr(m, fn_name)(cfg)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``eval`` script; errors print one ``error:`` line and exit 2."""
    return run_main(_main, argv)


__all__ = ["COMMANDS", "main"]


if __name__ == "__main__":
    raise SystemExit(main())
