"""``nerf``: train a coarse/fine NeRF (``nerf train``), render a run (``nerf render``), view a run
live in the browser (``nerf view``).

``nerf eval ...`` (the same as ``python -m eval ...``; ``eval`` is also a bash builtin) is
dispatched above this package, by the ``nerf`` console script's module :mod:`entrypoints`, so
that ``nerf`` never imports ``eval``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nerf.render.options import RenderOptions
from nerf.train.config import REMOVED, TrainConfig, preset_config
from nerfkit.cli import OneLineParser, run_main
from nerfkit.config import add_config_args, config_from_args
from nerfkit.errors import UserError


def _train_config(args) -> TrainConfig:
    """defaults <- --preset (or the config file's preset) <- --config <- flags; resuming without
    --preset or --config starts from the run's own config.json instead. A run's config.json
    given as --config loads: its facts of the run (``world_size``, ``backend``) are dropped."""
    from nerf.train.checkpoint import RUN_FACTS, config_from_dict, read_run_json
    from nerf.train.config import config_from_values
    from nerfkit.cli import file_errors
    from nerfkit.config import load_config_file

    base = preset_config(args.preset or "default")
    if args.config is not None:
        values = {k: v for k, v in load_config_file(args.config).items() if k not in RUN_FACTS}
        file_preset = values.get("preset")
        if file_preset and not args.preset:
            try:
                base = preset_config(file_preset)
            except UserError as e:
                raise UserError(f"{args.config}: preset: {str(e).split(': ', 1)[-1]}") from None
        base = config_from_values(values, str(args.config), base=base)
    cfg = _with_flags(args, base)
    if args.resume != "no" and Path(cfg.out, "config.json").is_file() and args.preset is None and args.config is None:
        # resume with the run's own config unless told otherwise; flags still override
        with file_errors():
            saved = config_from_dict(read_run_json(cfg.out), str(Path(cfg.out, "config.json")))
        cfg = _with_flags(args, saved)
    return cfg


def _with_flags(args, base: TrainConfig) -> TrainConfig:
    """``base`` updated with the flags given: TrainConfig's and its RenderOptions'."""
    import dataclasses

    cfg = config_from_args(TrainConfig, args, base=base)
    return dataclasses.replace(cfg, render=config_from_args(RenderOptions, args, base=cfg.render))


class _Removed(argparse.Action):
    """A flag of a removed field: an error that says why and what replaces it."""

    def __call__(self, parser, namespace, values, option_string=None):
        raise UserError(f"{option_string}: removed ({REMOVED[self.dest]})")


def _add_removed_flags(p: argparse.ArgumentParser) -> None:
    for name in REMOVED:
        p.add_argument("--" + name.replace("_", "-"), dest=name, nargs="?", action=_Removed, help=argparse.SUPPRESS)


def _train(argv: list[str]) -> int:
    p = OneLineParser(
        prog="nerf train",
        description="Train a coarse/fine NeRF on a posed dataset. "
        "Precedence: defaults <- --preset <- --config <- flags. "
        "Data-parallel on several processes or machines: torchrun --nproc_per_node N -m nerf train ... "
        "(gloo on CPU, nccl on CUDA; --rays is the global batch; rank 0 writes the run).",
    )
    p.add_argument("--config", type=Path, default=None, help="JSON file of config fields")
    p.add_argument(
        "--resume",
        nargs="?",
        const="yes",
        default="no",
        choices=("yes", "auto"),
        metavar="auto",
        help="continue from the newest good checkpoint in --out (there must be one); --resume auto: "
        "continue where there is one, else start (for jobs that torchrun --max-restarts or a scheduler restarts)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete an existing run directory (one with a config.json) and start afresh",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_args(p, TrainConfig)
    add_config_args(p, RenderOptions)
    _add_removed_flags(p)
    args = p.parse_args(argv)
    cfg = _train_config(args)
    from nerf.train import distributed, train

    # on an error the process exits without leaving the group; torchrun then stops the other ranks
    try:
        res = train(cfg, resume=args.resume, progress=not args.no_progress, overwrite=args.overwrite)
    except RuntimeError as e:  # a collective whose peer died: one line, torchrun does the rest
        msg = " ".join(str(e).split())
        if not distributed.launched_by_torchrun() or not any(k in msg for k in ("gloo", "NCCL", "Connection")):
            raise
        raise UserError(
            f"torchrun: rank {distributed.rank()}: lost the process group, another rank stopped ({msg[:160]}); "
            "with --max-restarts N and --resume auto, torchrun restarts every rank from the newest checkpoint"
        ) from e
    main = distributed.is_main()
    distributed.cleanup()
    if main:
        val = f", val PSNR {res.val_psnr:.2f} dB" if res.val_psnr is not None else ""
        psnr = f"train PSNR {res.last_psnr:.2f} dB{val}"
        print(f"trained {res.step} steps in {res.wall_time:.1f} s ({psnr}) -> {res.run_dir}")
    if distributed.launched_by_torchrun():
        distributed.exit_now(0)  # the interpreter's teardown can abort in gloo's threads
    return 0


def _render(argv: list[str]) -> int:
    p = OneLineParser(
        prog="nerf render", description="Render a trained run's views (PNG colour and depth) and a video."
    )
    p.add_argument("--run", type=Path, required=True, help="run directory")
    p.add_argument(
        "--path", default="test", help="test, val, train, or orbit (a circle around the scene; spiral: its old name)"
    )
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--frames", type=int, default=40, help="orbit: number of frames")
    p.add_argument("--size", type=int, default=0, help="orbit: image size (0 = the dataset's)")
    p.add_argument("--fps", type=int, default=15)
    p.add_argument("--device", default="auto")
    p.add_argument(
        "--supersample",
        type=int,
        default=1,
        help="K > 1: anti-aliased edges, the mean of K x K rays over each edge pixel (default 1)",
    )
    args = p.parse_args(argv)
    from nerf.render_run import render_run

    n, video = render_run(
        args.run, args.path, args.out, args.frames, args.size, args.fps, args.device, args.supersample
    )
    print(f"rendered {n} views -> {args.out} (video {video})")
    return 0


def _view(argv: list[str]) -> int:
    from nerf.view import ViewConfig

    p = OneLineParser(prog="nerf view", description=ViewConfig.__doc__)
    p.add_argument("--config", type=Path, default=None, help="JSON file of config fields")
    add_config_args(p, ViewConfig)
    args = p.parse_args(argv)
    cfg = config_from_args(ViewConfig, args, config_file=args.config)
    import logging

    from nerf.view import view

    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    logging.getLogger("websockets").setLevel(logging.WARNING)

    def ready(url: str) -> None:
        print(f"viewer: {url}  (Ctrl-C stops it)", flush=True)

    n = view(cfg, ready=ready)
    print(f"viewer stopped ({n} renders)", flush=True)
    import os
    import threading

    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        # a server thread that did not stop would keep the process alive after Ctrl-C
        sys.stderr.flush()
        os._exit(0)
    return 0


def _main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: nerf {train,render,view,eval} ...\n\n"
            "  train   train a coarse/fine NeRF on a dataset (nerf train --help)\n"
            "  render  render a trained run's views and a video (nerf render --help)\n"
            "  view    a live browser viewer of a run or a dataset (nerf view --help)\n"
            "  eval    the eval commands: psnr, mesh, geometry (same as python -m eval)"
        )
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "train":
        return _train(rest)
    if cmd == "render":
        return _render(rest)
    if cmd == "view":
        return _view(rest)
    if cmd == "eval":
        raise UserError("nerf eval: python -m nerf does not run eval; use python -m eval (or the nerf console script)")
    raise UserError(f"unknown command {cmd!r}; use train, render, view or eval")


def main(argv: list[str] | None = None) -> int:
    return run_main(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
