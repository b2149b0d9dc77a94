"""``datagen`` command line: ``make-scene``, ``make-scenes``, ``export``, ``list-presets``. Parses, calls the library.

The command layer: flags and config files to :class:`~datagen.make_scene.MakeSceneConfig`, the
library's :class:`~datagen.settings.SettingError` (by config field) to the one-line error of the
flag, and the summary lines on stderr.
"""

from __future__ import annotations

import argparse
import sys

from nerfkit.cli import OneLineParser, run_main
from nerfkit.config import add_config_args, config_from_args
from nerfkit.errors import UserError


def _add_command(sub, name: str, config_cls, quiet: str, **texts) -> None:
    """A sub-command whose flags are the fields of ``config_cls``, with ``--config`` and ``--quiet``."""
    parser = sub.add_parser(name, **texts)
    parser.add_argument("--config", default=None, help="JSON file of config fields (flags win)")
    parser.add_argument("--quiet", action="store_true", help=quiet)
    add_config_args(parser, config_cls)


def _build_parser() -> argparse.ArgumentParser:
    from datagen.export import ExportConfig
    from datagen.make_scenes import MakeScenesConfig
    from datagen.scene_config import MakeSceneConfig

    parser = OneLineParser(prog="datagen", description="Posed synthetic datasets from meshes.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    _add_command(
        sub,
        "make-scene",
        MakeSceneConfig,
        "no progress bar or throughput line",
        help="render a NeRF-synthetic-style dataset",
        description="Render a posed dataset (transforms_*.json, RGBA PNGs, "
        "z-depth .npy, mesh.ply, scene.json) from a mesh or preset.",
    )
    _add_command(
        sub,
        "make-scenes",
        MakeScenesConfig,
        "no progress bar",
        help="one dataset per line of a JSON-lines manifest, each a Ray task",
        description="Make one dataset per manifest line at OUT/<name>/, each as a Ray task "
        "(atomic; a task whose worker dies is retried; complete scenes are skipped). Needs Ray: "
        'pip install -e ".[cluster]".',
    )
    _add_command(
        sub,
        "export",
        ExportConfig,
        "no summary line",
        help="write a dataset for COLMAP / 3DGS, NeuS or nerfstudio",
        description="Write a dataset's splits (cameras in its own world frame, RGB on its background, "
        "masks, depth, GT surface points) as a COLMAP text model, NeuS/IDR cameras_sphere.npz, or a "
        "nerfstudio transforms.json (docs/export.md).",
    )
    sub.add_parser("list-presets", help="list the built-in scenes")
    return parser


def setting_flag_error(e) -> str:
    """The one-line error of a :class:`~datagen.settings.SettingError`, by flag:
    ``--val-views: must be >= 0, got -1``, ``--mesh and --preset: ...``, ``--size x --supersample: ...``."""
    flags = ["--" + f.replace("_", "-") for f in e.fields]
    return f"{(' x ' if e.product else ' and ').join(flags)}: {e.problem}"


def _main(argv: list[str] | None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command == "list-presets":
        from datagen.presets import DEFAULT_PRESET, PRESETS

        width = max(len(n) for n in PRESETS)
        for name, (desc, _) in PRESETS.items():
            mark = " [default]" if name == DEFAULT_PRESET else ""
            print(f"{name:<{width}}  {desc}{mark}")
        return 0
    if args.command == "make-scenes":
        return _make_scenes(args)
    if args.command == "export":
        return _export(args)
    from datagen.make_scene import MakeSceneConfig, describe_throughput, make_scene
    from datagen.settings import SettingError

    cfg = config_from_args(MakeSceneConfig, args, config_file=args.config)
    stats: dict = {}
    try:
        out = make_scene(cfg, progress=not args.quiet, stats=stats)
    except SettingError as e:
        raise UserError(setting_flag_error(e)) from e
    if not args.quiet:
        print(f"{describe_throughput(stats)}; wrote {out}", file=sys.stderr)
    return 0


def _make_scenes(args) -> int:
    from datagen.make_scenes import MakeScenesConfig, make_scenes, summary

    cfg = config_from_args(MakeScenesConfig, args, config_file=args.config)
    jobs = make_scenes(cfg, progress=not args.quiet)
    for line in summary(jobs):
        print(line, file=sys.stderr)
    failed = sum(j.status == "failed" for j in jobs)
    done = sum(j.status == "ok" for j in jobs)
    skipped = sum(j.status == "skipped" for j in jobs)
    print(f"{done} made, {skipped} skipped, {failed} failed -> {cfg.out}", file=sys.stderr)
    if failed:
        raise UserError(f"{cfg.manifest}: {failed} of {len(jobs)} scenes failed (lines above)")
    return 0


def _export(args) -> int:
    from datagen.export import ExportConfig, export
    from datagen.settings import SettingError

    cfg = config_from_args(ExportConfig, args, config_file=args.config)
    try:
        out, info = export(cfg)
    except SettingError as e:
        raise UserError(setting_flag_error(e)) from e
    if not args.quiet:
        points = f", {info['points']} surface points" if info["points"] else ""
        if info["mesh"] is None and cfg.format != "neus":
            points = ", no surface points (the dataset has no mesh: give --mesh; 3DGS needs points)"
        files = f"{info['files']} files"
        print(f"exported {info['views']} views as {cfg.format}{points} ({files}) -> {out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``datagen`` command; returns the exit status."""
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
