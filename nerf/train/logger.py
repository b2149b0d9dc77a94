"""Live training logs (``nerf train --logger``): ``metrics.jsonl``'s records, and the validation
images, also as TensorBoard event files in ``RUN/tensorboard/``.

``metrics.jsonl`` stays the run's record; a logger only mirrors it: every numeric field of a
record (all but ``step``) becomes a scalar of the same name at the record's step, and each
validation image (ground truth | render) an image ``val/viewNN``. ``none`` is a logger that does
nothing. Only rank 0 logs (the caller passes ``main``).
"""

from __future__ import annotations

from pathlib import Path

LOGGERS = ("none", "tensorboard")
INSTALL_HINT = 'pip install -e ".[tensorboard]"'


def check_logger(kind: str) -> None:
    """``UserError`` naming ``--logger`` when ``kind`` cannot log here (its package is missing);
    cheap, so that it runs before anything is trained or written."""
    from nerfkit.errors import UserError

    if kind not in LOGGERS:
        raise UserError(f"--logger: {kind!r} is not one of {', '.join(LOGGERS)}")
    if kind == "tensorboard":
        import importlib.util

        if importlib.util.find_spec("tensorboard") is None:
            raise UserError(f"--logger: tensorboard is not installed ({INSTALL_HINT})")


class NullLogger:
    """The ``none`` logger (and every rank but 0): does nothing."""

    def scalars(self, record: dict) -> None:
        """Log the numeric fields of one ``metrics.jsonl`` record at its ``step``."""

    def image(self, tag: str, rgb, step: int) -> None:
        """Log an image: ``rgb (h, w, 3)`` float in [0, 1] (numpy array or tensor)."""

    def close(self) -> None:
        """Flush and close the event files."""


class TensorBoardLogger(NullLogger):
    """Event files under ``log_dir``, written by ``torch.utils.tensorboard.SummaryWriter``."""

    def __init__(self, log_dir: Path):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir))

    def scalars(self, record: dict) -> None:
        step = int(record["step"])
        for key, val in record.items():
            if key != "step" and isinstance(val, (int, float)) and not isinstance(val, bool):
                self.writer.add_scalar(key, float(val), step)
        self.writer.flush()

    def image(self, tag: str, rgb, step: int) -> None:
        import numpy as np

        a = rgb.detach().cpu().numpy() if hasattr(rgb, "detach") else np.asarray(rgb)
        self.writer.add_image(tag, np.clip(a, 0.0, 1.0).astype(np.float32), int(step), dataformats="HWC")
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def open_logger(kind: str, run_dir: Path, main: bool = True) -> NullLogger:
    """The logger ``kind`` (one of :data:`LOGGERS`) of the run ``run_dir``; a :class:`NullLogger`
    for ``none`` and on every rank but the main one."""
    if kind == "none" or not main:
        return NullLogger()
    check_logger(kind)
    return TensorBoardLogger(Path(run_dir) / "tensorboard")
