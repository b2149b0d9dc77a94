"""The README and docs/ against the code: the quick start runs as written, and every command line
they show uses only flags that the real command-line parsers define.

- ``test_quick_start_runs``: the fenced ``sh`` block right after the README's "Quick start"
  heading, run with bash in a temporary folder (``python`` is this interpreter, the repository
  on ``PYTHONPATH``); it must exit 0 and leave the files it names.
- ``test_command_lines_parse``: every ``datagen`` / ``nerf`` / ``eval`` command in a fenced block
  of README.md or docs/*.md (``python -m X ...``, ``torchrun ... -m nerf ...``, the console
  scripts) is parsed by that command's own parser (``parse_known_args``: no unknown flag, every
  value of the right type and choice, the required flags present).
- ``test_inline_commands_use_real_flags``: the same commands in inline code spans: each ``--flag``
  exists in that subcommand's parser.
- ``test_every_flag_exists``: every ``--flag`` in any code span or block is a flag of some
  nerfkit command, or of the few outside tools the docs show (torchrun, pip, tensorboard, pytest).

The parsers are taken from the commands' ``main`` functions without running them: ``parse_args``
is intercepted and raises with the parser it was called on.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from unittest import mock

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGS = ("datagen", "nerf", "eval")
SUBCOMMANDS = {
    "datagen": ("make-scene", "make-scenes", "export", "list-presets"),
    "nerf": ("train", "render", "view"),
    "eval": ("psnr", "mesh", "geometry", "report"),
}
# flags of the other tools that the docs show next to ours
EXTERNAL_FLAGS = {
    "--nproc_per_node",  # torchrun
    "--nnodes",
    "--node_rank",
    "--master_addr",
    "--master_port",
    "--max-restarts",
    "--rdzv-backend",
    "--rdzv-endpoint",
    "--rdzv-id",
    "--standalone",
    "--no-deps",  # pip
    "--logdir",  # tensorboard
    "--white_background",  # 3DGS's train.py and nerfstudio's loader, named in docs/export.md
    "--eval",
    "--eval-mode",
    "--help",  # every command
    "--debug",  # every command (nerfkit.cli.run_main)
}
# flags that issue 23 removes from nerf train (experiments that lost, fields nothing read): the docs
# must not show them even while the parser still has them
REMOVED_FLAGS = {
    "--grow-steps",
    "--distortion-decay",
    "--sdf-init",
    "--max-val-size",
    "--grid-lr-scale",
    "--sdf-lr-scale",
    "--eikonal-weight",
    "--occ-threshold",
    "--occ-decay",
}
FENCE = re.compile(r"^```([\w-]*)\n(.*?)^```", re.S | re.M)
INLINE = re.compile(r"`([^`\n]+)`")


class _Got(Exception):
    def __init__(self, parser: argparse.ArgumentParser):
        self.parser = parser


def _main_of(prog: str):
    if prog == "datagen":
        from datagen.cli import main
    elif prog == "eval":
        from eval.cli import main
    else:
        from entrypoints import nerf_main as main
    return main


def _subparser(parser: argparse.ArgumentParser, sub: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[sub]
    return parser  # nerf's subcommands build their own parser


_PARSERS: dict[tuple[str, str], argparse.ArgumentParser] = {}


def parser_of(prog: str, sub: str) -> argparse.ArgumentParser:
    """The parser of ``prog sub`` (e.g. ``nerf train``) as the command builds it."""
    if (prog, sub) not in _PARSERS:

        def got(self, *args, **kwargs):
            raise _Got(self)

        with mock.patch.object(argparse.ArgumentParser, "parse_args", got):
            try:
                _main_of(prog)([sub])
            except _Got as g:
                _PARSERS[prog, sub] = _subparser(g.parser, sub)
            else:
                raise AssertionError(f"{prog} {sub}: parse_args was not called")
    return _PARSERS[prog, sub]


def flags_of(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


def all_flags() -> set[str]:
    return set().union(*(flags_of(parser_of(p, s)) for p in PROGS for s in SUBCOMMANDS[p]))


def find_command(tokens: list[str]) -> tuple[str, list[str]] | None:
    """``(prog, [sub, args...])`` of a nerfkit command in a tokenised line, else None:
    ``python -m nerf train ...``, ``torchrun ... -m nerf train ...``, ``nerf eval psnr ...``,
    ``.venv/bin/eval psnr ...``, ``datagen export ...``."""
    for i, tok in enumerate(tokens):
        if tok == "-m" and i + 1 < len(tokens) and tokens[i + 1] in PROGS:
            prog, rest = tokens[i + 1], tokens[i + 2 :]
            break
        if Path(tok).name in PROGS and i + 1 < len(tokens) and (i == 0 or "/" in tok):
            prog, rest = Path(tok).name, tokens[i + 1 :]
            break
    else:
        return None
    if prog == "nerf" and rest[:1] == ["eval"]:
        prog, rest = "eval", rest[1:]
    if not rest or rest[0] not in SUBCOMMANDS[prog]:
        return None
    return prog, rest


def _lines(body: str) -> list[str]:
    return body.replace("\\\n", " ").splitlines()


def shown_commands(kind: str) -> list[tuple[str, str, str, list[str]]]:
    """``(where, line, prog, argv)`` of every command in fenced blocks (``kind="block"``) or in
    inline code spans (``kind="inline"``) of README.md and docs/*.md."""
    found = []
    for path in DOC_FILES:
        text = path.read_text()
        if kind == "block":
            snippets = [
                line for lang, body in FENCE.findall(text) if lang in ("sh", "bash", "") for line in _lines(body)
            ]
        else:
            snippets = INLINE.findall(FENCE.sub("", text))
        for line in snippets:
            try:
                tokens = shlex.split(line, comments=True)
            except ValueError:
                continue
            cmd = find_command(tokens)
            if cmd:
                found.append((path.name, line.strip(), *cmd))
    return found


BLOCK_COMMANDS = shown_commands("block")
INLINE_COMMANDS = shown_commands("inline")


def _ids(commands) -> list[str]:
    return [f"{where}:{i}:{prog} {argv[0]}" for i, (where, _, prog, argv) in enumerate(commands)]


def quick_start() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^#+ Quick start[^\n]*\n(?:(?!#)[^\n]*\n)*?```sh\n(.*?)^```", text, re.S | re.M)
    assert m, 'README.md: no ```sh block after a "Quick start" heading'
    return m.group(1)


def test_commands_are_found():
    blocks, inline = BLOCK_COMMANDS, INLINE_COMMANDS
    assert len(blocks) >= 20 and len(inline) >= 10, (len(blocks), len(inline))
    shown = {(prog, argv[0]) for _, _, prog, argv in blocks + inline}
    assert shown == {(p, s) for p in PROGS for s in SUBCOMMANDS[p]}, "a command the docs never show"


@pytest.mark.parametrize("where,line,prog,argv", BLOCK_COMMANDS, ids=_ids(BLOCK_COMMANDS))
def test_command_lines_parse(where, line, prog, argv):
    from nerfkit.errors import UserError

    parser = parser_of(prog, argv[0])
    try:
        _, unknown = parser.parse_known_args(argv[1:])
    except UserError as e:
        pytest.fail(f"{where}: {line}\n  {e}")
    assert not unknown, f"{where}: {line}\n  unknown to {prog} {argv[0]}: {unknown}"


@pytest.mark.parametrize("where,line,prog,argv", INLINE_COMMANDS, ids=_ids(INLINE_COMMANDS))
def test_inline_commands_use_real_flags(where, line, prog, argv):
    known = flags_of(parser_of(prog, argv[0])) | {"--help", "--debug"}
    used = {t.split("=")[0] for t in argv[1:] if t.startswith("--")}
    assert used <= known, f"{where}: `{line}`: not flags of {prog} {argv[0]}: {sorted(used - known)}"


def test_every_flag_exists():
    known = (all_flags() | EXTERNAL_FLAGS) - REMOVED_FLAGS
    bad = []
    for path in DOC_FILES:
        text = path.read_text()
        code = [body for _, body in FENCE.findall(text)] + INLINE.findall(FENCE.sub("", text))
        for line in (line for snippet in code for line in _lines(snippet)):
            if re.search(r"bench/\w+\.py", line):
                continue  # the benchmarks' own flags (bench/README.md)
            for flag in re.findall(r"(?<![\w-])--[a-z][\w-]*", line):
                if flag not in known:
                    bad.append(f"{path.name}: {flag} in `{line.strip()[:80]}`")
    assert not bad, "flags that no command has:\n" + "\n".join(bad)


def test_parser_check_catches_a_wrong_flag():
    """The check itself: a flag that does not exist and a wrong value are both refused."""
    from nerfkit.errors import UserError

    _, unknown = parser_of("nerf", "train").parse_known_args(["--data", "d", "--no-such-flag", "1"])
    assert unknown == ["--no-such-flag", "1"]
    with pytest.raises(UserError):
        parser_of("eval", "mesh").parse_known_args(["--run", "r", "--method", "nope"])
    assert find_command(shlex.split("torchrun --nproc_per_node 2 -m nerf train --data d")) == (
        "nerf",
        ["train", "--data", "d"],
    )
    assert find_command(shlex.split("nerf eval psnr --run r")) == ("eval", ["psnr", "--run", "r"])


@pytest.mark.slow
def test_quick_start_runs(tmp_path):
    block = quick_start()
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    proc = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", block],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    # every --out the block names exists afterwards
    outs = re.findall(r"--out (\S+)", block)
    assert outs
    for out in outs:
        assert (tmp_path / out).exists(), out
