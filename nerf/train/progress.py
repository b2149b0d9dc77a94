"""The progress bar of ``nerf train``."""

from __future__ import annotations

import sys

from nerf.train.config import TrainConfig, step_limit


class Progress:
    """The progress bar of whichever limit ends the run: seconds under ``--minutes``, else steps."""

    def __init__(self, cfg: TrainConfig, start_step: int, wall: float, enabled: bool):
        from tqdm import tqdm

        self.by_time = cfg.minutes > 0
        total, initial, unit = (
            (round(cfg.minutes * 60.0), min(wall, cfg.minutes * 60.0), "s")
            if self.by_time
            else (int(step_limit(cfg)), start_step, "step")
        )
        fmt = "{l_bar}{bar}| {n:.0f}/{total_fmt} s [{elapsed}<{remaining}{postfix}]" if self.by_time else None
        self.bar = tqdm(
            total=total,
            initial=initial,
            disable=not enabled,
            file=sys.stderr,
            dynamic_ncols=True,
            unit=unit,
            mininterval=0.5,
            bar_format=fmt,
        )
        self.total = total

    def update(self, step: int, dt: float, **postfix) -> None:
        if self.by_time:
            self.bar.update(min(dt, max(0.0, self.total - self.bar.n)))
            postfix = {"step": step, **postfix}
        else:
            self.bar.update(1)
        if postfix:
            self.bar.set_postfix(**postfix, refresh=False)

    def close(self) -> None:
        self.bar.close()
