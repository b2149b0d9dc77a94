"""The checkpoint format: the one module that writes, finds and reads a run's checkpoints.

``RUN/checkpoints/ckpt_0001000.pt`` holds the model, the optimiser, the step, the training wall
time, the config, the scene bounds and every RNG state. A checkpoint is written to a temporary
file in the same directory, flushed and fsynced, then renamed into place, so a crash mid-save never
leaves a truncated file under a checkpoint's name; a truncated or unreadable file found anyway is
skipped with a warning. A write that fails (disk full, a file-size limit) removes its temporary and
raises :class:`CheckpointWriteError`, which names the file and the checkpoint kept. After each
save the newest ``keep`` checkpoints are kept, files under a
checkpoint's name with a higher step than the one just written are removed (strays, or what an
``--overwrite`` replaced), and so are the temporary files of writers that were killed.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch

from nerf.train.config import TrainConfig, config_from_values
from nerfkit.atomic import fsync_dir, remove_orphans
from nerfkit.errors import UserError
from nerfkit.image import background_rgb

FORMAT = "nerfkit-checkpoint-1"
_NAME = re.compile(r"^ckpt_(\d{7,})\.pt$")


def ckpt_dir(run: Path) -> Path:
    return Path(run) / "checkpoints"


def discard_checkpoint(run: Path, step: int) -> None:
    """Remove the checkpoint of ``step`` (one whose parameters produced a non-finite loss is not a
    good checkpoint)."""
    bad = ckpt_dir(run) / f"ckpt_{step:07d}.pt"
    if bad.is_file():
        bad.unlink()


def list_checkpoints(run: Path) -> list[Path]:
    """Checkpoint files of a run, newest (highest step) first; stray files are ignored."""
    d = ckpt_dir(run)
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m and p.is_file():
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found, reverse=True)]


def checkpoint_step(path: Path) -> int:
    """The step of a file that :func:`list_checkpoints` returned."""
    m = _NAME.match(path.name)
    assert m is not None, path
    return int(m.group(1))


def save_checkpoint(run: Path, step: int, state: dict, keep: int = 3) -> Path:
    """Atomically write ``state`` as the checkpoint of ``step``; prune to the newest ``keep``."""
    d = ckpt_dir(run)
    d.mkdir(parents=True, exist_ok=True)
    final = d / f"ckpt_{step:07d}.pt"
    tmp = d / f".ckpt_{step:07d}.pt.tmp{os.getpid()}"
    payload = {"format": FORMAT, "step": int(step), **state}
    buf = io.BytesIO()  # serialised first: a failed write then raises the system's own error
    torch.save(payload, buf)
    try:
        with open(tmp, "wb") as fh:
            fh.write(buf.getbuffer())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    except OSError as e:  # disk full, a file-size limit, permissions
        tmp.unlink(missing_ok=True)
        raise CheckpointWriteError(final, e, list_checkpoints(run)) from e
    fsync_dir(d)
    # the checkpoint just written is the newest: a higher step is a stray or a leftover of the run
    # that --overwrite replaced (load_latest would pick it); then keep the newest ``keep``
    names = list_checkpoints(run)
    newer = [q for q in names if checkpoint_step(q) > step]
    older = [q for q in names if q not in newer]
    for old in newer + older[max(1, keep) :]:
        old.unlink(missing_ok=True)
    remove_orphans(d, ".ckpt_*.pt.tmp*", sep=".tmp")  # of writers killed mid-save
    return final


class CheckpointWriteError(UserError):
    """A checkpoint could not be written: names the file, the reason, and the checkpoint kept."""

    def __init__(self, path: Path, cause: BaseException, kept: list[Path]):
        reason = getattr(cause, "strerror", None) or " ".join(str(cause).split())[:160] or type(cause).__name__
        previous = f"the previous checkpoint {kept[0]} is kept" if kept else "no earlier checkpoint exists"
        super().__init__(f"{path}: cannot write checkpoint ({reason}); training stopped, {previous}")


def read_checkpoint(path: Path, device="cpu") -> dict:
    """Load one checkpoint file; raises ValueError if it is truncated or not ours."""
    try:
        data = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(f"{path}: unreadable checkpoint ({e.__class__.__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    return data


def load_latest(run: Path, device="cpu") -> tuple[Path, dict] | None:
    """The newest checkpoint that loads, skipping (with a warning) any that do not."""
    for p in list_checkpoints(run):
        try:
            return p, read_checkpoint(p, device)
        except ValueError as e:
            warnings.warn(f"skipping {e}", stacklevel=2)
    return None


def config_to_dict(cfg: TrainConfig) -> dict:
    """``config.json``'s object: every field, the render options flat beside the others (their
    flags' names)."""
    d = {k: v for k, v in vars(cfg).items() if k != "render"}
    d.update(dataclasses.asdict(cfg.render))
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# facts about how a run was trained that config.json records besides the fields: under torchrun,
# and the rules that chose the settings left to the data (nerf.train.resolution)
RUN_FACTS = ("world_size", "backend", "derived")


def config_from_dict(d: dict, source: str) -> TrainConfig:
    """A run's ``config.json`` (or a checkpoint's config) as a TrainConfig; RUN_FACTS are dropped."""
    return config_from_values({k: v for k, v in d.items() if k not in RUN_FACTS}, source)


# fields whose change makes a checkpoint unusable (the architecture and the scene)
ARCH_FIELDS = (
    "field",
    "n_layers",
    "hidden",
    "hidden_dir",
    "skips",
    "n_harmonic_xyz",
    "n_harmonic_dir",
    "res_density",
    "res_color",
    "coarse_res_density",
    "coarse_res_color",
    "color_channels",
    "grid_hidden",
    "density_act",
    "view_dependent",
    "occupancy",
    "occ_res",
    "sdf_residual",
)
# what a run saved before an architecture field existed was built with
ARCH_BEFORE = {"sdf_residual": False}


def _with_arch_before(saved: dict) -> dict:
    """A saved config with :data:`ARCH_BEFORE` for the fields it lacks, where it is a whole one
    (it names its ``field``: not the empty config.json of a run killed before its first step)."""
    return {**ARCH_BEFORE, **saved} if "field" in saved else saved


def check_compatible(saved: dict, cfg: TrainConfig, where: str) -> None:
    now = config_to_dict(cfg)
    saved = _with_arch_before(saved)
    for k in ARCH_FIELDS:
        was = saved.get(k, now[k])
        if was != now[k]:
            raise UserError(
                f"{where}: config.{k} is {was!r} in the checkpoint but {now[k]!r} now; incompatible checkpoint"
            )


@dataclass
class Run:
    """A trained run, ready to render: see :func:`load_run`."""

    run_dir: Path
    config: TrainConfig
    model: torch.nn.Module
    step: int
    wall_time: float
    data_dir: Path
    ckpt_path: Path

    @property
    def eval_background(self) -> torch.Tensor:
        return background_color(self.config.background, device=self.model.aabb.device)

    def dataset(self, splits=("train",), load_depth: bool = False, data_dir=None):
        """The run's dataset (or ``data_dir``) as it was trained on: at its ``downscale``."""
        from datagen.dataset import load_dataset

        root = self.data_dir if data_dir is None else data_dir
        return load_dataset(root, splits, load_depth, downscale=self.config.downscale)


def background_color(name: str, device="cpu") -> torch.Tensor:
    """(3,) colour of a fixed background (``TrainConfig.background``)."""
    return torch.tensor(background_rgb(name), device=device)


def read_run_json(run_dir: str | Path) -> dict:
    """A run's ``config.json`` as it is written (a run that has just started has only that).

    Raises ``FileNotFoundError`` (no such folder, or no config.json: not a run) and
    ``ValueError`` (not valid JSON, or not an object), each naming the file.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: run directory does not exist")
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: missing (not a run directory)")
    try:
        saved = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{cfg_path}: not valid JSON ({e})") from None
    if not isinstance(saved, dict):
        raise ValueError(f"{cfg_path}: expected a JSON object of config fields")
    return saved


def read_run_config(run_dir: str | Path) -> TrainConfig:
    """A run's ``config.json`` as a TrainConfig (see :func:`read_run_json` for the errors)."""
    values = _with_arch_before(read_run_json(run_dir))  # an older run: built without what it lacks
    return config_from_dict(values, str(Path(run_dir) / "config.json"))


class NoCheckpointOfStep(FileNotFoundError):
    """A run has checkpoints, but none of the step asked for (its message names those there)."""


def checkpoint_at(run: Path, step: int) -> Path:
    """The checkpoint file of ``step`` in ``run``; :class:`NoCheckpointOfStep` naming the steps
    there when there is none (``FileNotFoundError`` when the run has no checkpoint at all)."""
    found = list_checkpoints(run)
    for p in found:
        if checkpoint_step(p) == step:
            return p
    have = ", ".join(str(checkpoint_step(p)) for p in reversed(found)) or "none"
    error = NoCheckpointOfStep if found else FileNotFoundError
    raise error(f"no checkpoint of step {step} in {ckpt_dir(run)} (steps there: {have})")


def load_run(run_dir: str | Path, device="cpu", step: int = 0) -> Run:
    """Load a run's config and newest good checkpoint (``step > 0``: the checkpoint of that
    step) into a model in eval mode.

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file (see :func:`read_run_config`;
    also: no loadable checkpoint, no checkpoint of ``step``, a checkpoint that does not match
    config.json).
    """
    from nerf.fields.model import NeRFModel

    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    if step > 0:
        at = checkpoint_at(run_dir, step)
        found: tuple[Path, dict] | None = (at, read_checkpoint(at, device))
    else:
        found = load_latest(run_dir, device)
    if found is None:
        raise FileNotFoundError(f"{run_dir}: no loadable checkpoint in {ckpt_dir(run_dir)}")
    path, data = found
    check_compatible(data.get("config", {}), cfg, str(path))
    scene = data["scene"]
    model = NeRFModel(cfg, torch.tensor(scene["aabb"]), scene["near"], scene["far"]).to(device)
    try:
        model.load_state_dict(data["model"])
    except RuntimeError as e:
        msg = str(e).splitlines()[0]
        raise ValueError(f"{path}: model: does not match config.json ({msg})") from None
    model.eval()
    step, wall = int(data["step"]), float(data.get("wall_time", 0.0))
    return Run(run_dir, cfg, model, step, wall, run_data_dir(run_dir, cfg), path)


def run_data_dir(run_dir: str | Path, cfg: TrainConfig) -> Path:
    """The dataset folder a run trained on: ``cfg.data``, a relative one taken from the run
    directory where it exists there, else from the working directory."""
    data_dir = Path(cfg.data)
    if not data_dir.is_absolute() and (Path(run_dir) / data_dir).exists():
        return Path(run_dir) / data_dir
    return data_dir


def load_run_checked(run_dir: str | Path, flag: str = "--run", device="cpu", step: int = 0) -> Run:
    """:func:`load_run` for a command: its errors become the one-line error of ``flag`` (of
    ``--step`` where no checkpoint of ``step`` is there)."""
    from nerfkit.cli import flag_errors

    with flag_errors(flag):
        try:
            return load_run(run_dir, device, step)
        except NoCheckpointOfStep as e:  # the run is there, the step is not
            raise UserError(f"--step: {e}") from e
