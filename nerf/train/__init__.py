"""Training: ``config`` (TrainConfig, presets, schedules), ``loop`` (:func:`train`), ``losses``,
``setup`` (rays, optimiser, validation, checks), ``checkpoint`` (the only module that names
checkpoint files; loading a run), ``distributed`` (torchrun), ``logger``, ``progress``."""

from nerf.train.checkpoint import Run, load_run, load_run_checked, read_run_config
from nerf.train.config import PRESETS, TrainConfig, preset_config
from nerf.train.loop import TrainingDiverged, TrainResult, train
from nerf.train.setup import resolve_device, validate

__all__ = [
    "PRESETS",
    "Run",
    "TrainConfig",
    "TrainResult",
    "TrainingDiverged",
    "load_run",
    "load_run_checked",
    "preset_config",
    "read_run_config",
    "resolve_device",
    "train",
    "validate",
]
