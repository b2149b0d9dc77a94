"""What a training run is made of besides its loop: the device, the training rays, the optimiser
over the fields' groups, the occupancy update, validation, the random streams, and the checks of
the settings and the run folder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from datagen.dataset import Frames
from nerf.fields.model import NeRFModel
from nerf.render.image import render_image
from nerf.render.options import RENDER_KEYS
from nerf.render.rays import camera_rays
from nerf.train.checkpoint import background_color
from nerf.train.config import DEFAULT_ITERS, TrainConfig
from nerf.train.logger import check_logger
from nerfkit.errors import UserError
from nerfkit.image import composite, psnr_from_mse


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device: cuda requested but torch sees no CUDA device")
    return torch.device(name)


class RaySource:
    """All training pixels, drawn uniformly at random across images."""

    def __init__(self, frames: Frames, device: torch.device):
        self.n, self.h, self.w = frames.n, frames.height, frames.width
        self.rgba = torch.from_numpy(frames.images).to(device).reshape(-1, 4)
        self.c2w = torch.from_numpy(frames.c2w).to(device)
        self.K = torch.from_numpy(np.stack([frames.fx, frames.fy, frames.cx, frames.cy], -1)).to(device)

    def sample(self, n_rays: int, generator: torch.Generator):
        idx = torch.randint(0, self.rgba.shape[0], (n_rays,), generator=generator, device=self.rgba.device)
        img = idx // (self.h * self.w)
        pix = idx % (self.h * self.w)
        u = (pix % self.w).float() + 0.5
        v = (pix // self.w).float() + 0.5
        K = self.K[img]
        o, d = camera_rays(self.c2w[img], K[:, 0], K[:, 1], K[:, 2], K[:, 3], u, v)
        return o, d, self.rgba[idx]


def make_optimizer(model: NeRFModel, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam over the fields' parameter groups (``Field.param_groups``): groups of one name merged,
    coarse field first, in decreasing order of their learning-rate scale."""
    merged: dict[str, tuple[list[torch.nn.Parameter], float]] = {}
    for f in model.fields:
        for g in f.param_groups():
            if g.params:
                merged.setdefault(g.name, ([], g.lr_scale))[0].extend(g.params)
    order = sorted(merged.values(), key=lambda g: -g[1])
    groups = [{"params": ps, "lr": cfg.lr * scale, "scale": scale} for ps, scale in order]
    kw: dict[str, Any] = dict(betas=(0.9, 0.99), eps=min(f.adam_eps for f in model.fields))
    try:  # the fused kernel: one pass over each tensor (on the CPU 10x faster than the default loop)
        return torch.optim.Adam(groups, fused=True, **kw)
    except (RuntimeError, TypeError):  # a device or torch without it
        return torch.optim.Adam(groups, foreach=True, **kw)


def density_for_occupancy(model: NeRFModel):
    def fn(x):
        return torch.maximum(model.fine.density(x), model.coarse.density(x))

    return fn


def update_occupancy(model: NeRFModel, generator: torch.Generator, reduce=None, early_stop: float = 0.0) -> None:
    """Refresh the occupancy grid: from the exact per-cell density bound of grid fields, else by
    sampling one jittered point per cell (the MLP). ``reduce`` combines the ranks' grids (see
    ``OccupancyGrid.update``). With ``early_stop > 0`` (the renderer's), the cells that the fine
    field hides from every ray at that transmittance are marked (``Field.hidden_cells``: the SDF's),
    so that the coarse pass ends there; the fine field is the same on every rank, so are its
    marks."""
    occ = model.occupancy
    assert occ is not None
    fine, coarse = model.fine.cell_max_density(occ.resolution), model.coarse.cell_max_density(occ.resolution)
    if fine is not None and coarse is not None:
        occ.update_from_max(torch.maximum(fine, coarse), reduce=reduce)
    else:
        occ.update(density_for_occupancy(model), generator=generator, reduce=reduce)
    hidden = model.fine.hidden_cells(occ.resolution, early_stop) if early_stop > 0 else None
    occ.mark_behind(hidden, early_stop)


def _write_png(path: Path, rgb: torch.Tensor) -> None:
    import imageio.v3 as iio

    arr = (rgb.clamp(0, 1).cpu().numpy() * 255.0 + 0.5).astype(np.uint8)
    iio.imwrite(path, arr)


def validate(model, frames: Frames, cfg: TrainConfig, device, out_dir: Path | None, step: int, logger=None) -> float:
    """Mean PSNR over the first ``cfg.val_views`` views; PNGs (GT | render) to ``out_dir`` (and ``logger``)."""
    bg = background_color(cfg.background, device)
    psnrs = []
    model.eval()
    for i in range(min(cfg.val_views, frames.n)):
        gt = composite(torch.from_numpy(frames.images[i]).to(device), bg)
        out = render_image(
            model,
            torch.from_numpy(frames.c2w[i]).to(device),
            frames.intrinsics(i),
            frames.width,
            frames.height,
            cfg.render,
            bg,
        )
        mse = float(((out.rgb - gt) ** 2).mean())
        psnrs.append(psnr_from_mse(mse))
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            _write_png(out_dir / f"step{step:07d}_view{i:02d}.png", torch.cat([gt, out.rgb], dim=1))
        if logger is not None:
            logger.image(f"val/view{i:02d}", torch.cat([gt, out.rgb], dim=1), step)
    model.train()
    return float(np.mean(psnrs)) if psnrs else float("nan")


def rng_state(gen: torch.Generator) -> dict:
    """Every RNG the loop may touch; training itself draws only from ``gen``."""
    return {
        "generator": gen.get_state(),
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(cast(tuple, np.random.get_state())[1].astype(np.int64)),
    }


def set_rng_state(gen: torch.Generator, state: dict) -> None:
    gen.set_state(state["generator"])
    torch.set_rng_state(state["torch"])
    if "numpy" in state:
        np.random.set_state(("MT19937", np.asarray(state["numpy"], dtype=np.uint32), 624, 0, 0.0))


def rank_rng(data: dict, rank: int, n_ranks: int) -> dict:
    """This rank's saved RNG states: its own if the run had ``n_ranks`` processes, else rank 0's."""
    ranks = data.get("rng_ranks")
    return ranks[rank] if ranks is not None and len(ranks) == n_ranks else data["rng"]


def check_config(cfg: TrainConfig) -> None:
    """Raise ``UserError`` (naming the flag) for settings no run can use."""
    if not cfg.data:
        raise UserError("--data: required")
    if not cfg.out:
        raise UserError("--out: required")
    check_logger(cfg.logger)
    if cfg.iters < 0:
        raise UserError(f"--iters: must be >= 0 (0 = {DEFAULT_ITERS}, or the --minutes), got {cfg.iters}")
    for name in ("rays", "n_coarse", "n_fine", "chunk", "keep_ckpts", "ckpt_every", "log_every", "occ_every"):
        value = getattr(cfg.render if name in RENDER_KEYS else cfg, name)
        if value <= 0:
            raise UserError(f"--{name.replace('_', '-')}: must be positive, got {value}")
    if cfg.minutes < 0:
        raise UserError(f"--minutes: must be >= 0, got {cfg.minutes}")
    from nerf.train.resolution import GRID_FIELDS, MAX_RES

    for name in GRID_FIELDS:
        value = getattr(cfg, name)
        if not 0 <= value <= 4 * MAX_RES or value == 1:
            raise UserError(f"--{name.replace('_', '-')}: must be 0 (from the data) or 2 to {4 * MAX_RES}, got {value}")
    if cfg.render.n_fine_test < 0:
        raise UserError(f"--n-fine-test: must be >= 0 (0 = --n-fine), got {cfg.render.n_fine_test}")
    if not cfg.render.march_step > 0:
        raise UserError(f"--march-step: must be positive, got {cfg.render.march_step}")
    if not cfg.sdf_width_start > 0:
        raise UserError(f"--sdf-width-start: must be positive, got {cfg.sdf_width_start}")
    if not cfg.sdf_width_end >= 0:
        raise UserError(f"--sdf-width-end: must be positive, or 0 (from the data), got {cfg.sdf_width_end}")
    if cfg.field == "sdf" and cfg.render.sampler != "sparse":
        raise UserError(
            "--sampler: the sdf field renders with the sparse sampler only (NeuS's opacity needs interval edges)"
        )


def saved_field(run: Path) -> str | None:
    """The field a run directory's config.json was trained with (None where there is none)."""
    try:
        kind = json.loads((run / "config.json").read_text()).get("field")
    except (OSError, ValueError, AttributeError):
        return None
    return kind if isinstance(kind, str) else None


RESUME_MODES = ("no", "yes", "auto")


def resume_mode(resume: bool | str) -> str:
    """``False``/``"no"``: a new run; ``True``/``"yes"``: continue from the newest good checkpoint
    (there must be one); ``"auto"``: continue where there is one, else start (what a job that
    torchrun or a scheduler restarts runs every time)."""
    mode = {False: "no", True: "yes"}.get(resume, resume) if isinstance(resume, bool) else str(resume)
    if mode not in RESUME_MODES:
        raise UserError(f"--resume: unknown mode {resume!r} (leave it out, give it alone, or use --resume auto)")
    return mode


def check_run_dir(run: Path, resume: str, overwrite: bool) -> None:
    if resume == "yes":
        return
    if resume == "auto" and (not run.exists() or (run / "config.json").is_file()):
        return  # our own run (started before, perhaps killed before its first checkpoint) or none
    if run.exists() and any(run.iterdir()) and not overwrite:
        raise UserError(f"{run}: run directory exists and is not empty (use --resume or --overwrite)")
    if overwrite and run.exists() and not (run / "config.json").is_file() and any(run.iterdir()):
        raise UserError(f"{run}: --overwrite refuses to delete a non-empty folder that is not a run (no config.json)")
