"""The training loop of ``nerf train``: one readable function, :func:`train`."""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from datagen.dataset import Dataset, Frames, load_dataset
from nerf import distributed
from nerf.checkpoint import (
    background_color,
    check_compatible,
    config_to_dict,
    load_latest,
    save_checkpoint,
)
from nerf.config import DEFAULT_ITERS, TrainConfig, distortion_weight_at, lr_at, resolve_field, sdf_width_at, step_limit
from nerf.fields import GridField, SDFGridField
from nerf.logger import NullLogger, check_logger, open_logger
from nerf.model import NeRFModel, grid_resolutions
from nerf.rays import camera_rays
from nerf.renderer import RenderOptions, render_image, render_options, render_rays
from nerf.volrend import distortion_loss, opacity_loss
from nerfkit.atomic import write_text_atomic
from nerfkit.errors import UserError
from nerfkit.image import composite, psnr_from_mse


class TrainingDiverged(UserError):
    """The loss or a parameter became NaN/Inf; the last good checkpoint is kept."""


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    wall_time: float
    last_psnr: float
    val_psnr: float | None


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device: cuda requested but torch sees no CUDA device")
    return torch.device(name)


class _RaySource:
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
    grid: list[torch.nn.Parameter] = []
    sdf: list[torch.nn.Parameter] = []
    other: list[torch.nn.Parameter] = []
    for name, p in model.named_parameters():
        is_sdf = name == "fine.density_grid" and isinstance(model.fine, SDFGridField)
        (sdf if is_sdf else grid if name.endswith("_grid") else other).append(p)
    groups = []
    if grid:
        groups.append({"params": grid, "lr": cfg.lr * cfg.grid_lr_scale, "scale": cfg.grid_lr_scale})
    if sdf:  # the distance grid, in voxels: its own scale
        groups.append({"params": sdf, "lr": cfg.lr * cfg.sdf_lr_scale, "scale": cfg.sdf_lr_scale})
    if other:
        groups.append({"params": other, "lr": cfg.lr, "scale": 1.0})
    kw: dict[str, Any] = dict(betas=(0.9, 0.99), eps=1e-15 if grid else 1e-8)
    try:  # the fused kernel: one pass over each tensor (on the CPU 10x faster than the default loop)
        return torch.optim.Adam(groups, fused=True, **kw)
    except (RuntimeError, TypeError):  # a device or torch without it
        return torch.optim.Adam(groups, foreach=True, **kw)


def _density_for_occupancy(model: NeRFModel):
    def fn(x):
        return torch.maximum(model.fine.density(x), model.coarse.density(x))

    return fn


def update_occupancy(model: NeRFModel, generator: torch.Generator, reduce=None) -> None:
    """Refresh the occupancy grid: from the exact per-cell density bound of grid fields, else by
    sampling one jittered point per cell (the MLP). ``reduce`` combines the ranks' grids (see
    ``OccupancyGrid.update``)."""
    occ = model.occupancy
    assert occ is not None
    if isinstance(model.fine, GridField) and isinstance(model.coarse, GridField):
        r = occ.resolution
        occ.update_from_max(
            torch.maximum(model.fine.cell_max_density(r), model.coarse.cell_max_density(r)), reduce=reduce
        )
    else:
        occ.update(_density_for_occupancy(model), generator=generator, reduce=reduce)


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
            cfg,
            bg,
        )
        mse = float(((out["rgb"] - gt) ** 2).mean())
        psnrs.append(psnr_from_mse(mse))
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            _write_png(out_dir / f"step{step:07d}_view{i:02d}.png", torch.cat([gt, out["rgb"]], dim=1))
        if logger is not None:
            logger.image(f"val/view{i:02d}", torch.cat([gt, out["rgb"]], dim=1), step)
    model.train()
    return float(np.mean(psnrs)) if psnrs else float("nan")


def _rng_state(gen: torch.Generator) -> dict:
    """Every RNG the loop may touch; training itself draws only from ``gen``."""
    return {
        "generator": gen.get_state(),
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(cast(tuple, np.random.get_state())[1].astype(np.int64)),
    }


def _set_rng_state(gen: torch.Generator, state: dict) -> None:
    gen.set_state(state["generator"])
    torch.set_rng_state(state["torch"])
    if "numpy" in state:
        np.random.set_state(("MT19937", np.asarray(state["numpy"], dtype=np.uint32), 624, 0, 0.0))


def _rank_rng(data: dict, rank: int, n_ranks: int) -> dict:
    """This rank's saved RNG states: its own if the run had ``n_ranks`` processes, else rank 0's."""
    ranks = data.get("rng_ranks")
    return ranks[rank] if ranks is not None and len(ranks) == n_ranks else data["rng"]


def _run_config(cfg: TrainConfig, n_ranks: int) -> dict:
    """``config.json``: every field; under torchrun also ``world_size`` and ``backend``."""
    d = config_to_dict(cfg)
    if n_ranks > 1:
        d.update(world_size=n_ranks, backend=distributed.backend())
    return d


def _discard_checkpoint_of(run: Path, step: int) -> None:
    """A checkpoint whose parameters produced a non-finite loss is not a good checkpoint."""
    from nerf.checkpoint import ckpt_dir

    bad = ckpt_dir(run) / f"ckpt_{step:07d}.pt"
    if bad.is_file():
        bad.unlink()


@dataclass
class _Loop:
    """Everything one training run holds, built once by :func:`_prepare` (no two-phase init)."""

    cfg: TrainConfig
    run: Path
    device: torch.device
    n_ranks: int
    rank: int
    main: bool
    local_rays: int
    ds: Dataset
    model: NeRFModel
    opt: torch.optim.Optimizer
    gen: torch.Generator
    src: _RaySource
    options: RenderOptions
    has_alpha: bool
    ray_scale: float
    start_step: int = 0
    wall: float = 0.0
    resumed: bool = False
    logger: NullLogger = NullLogger()  # nerf.logger: opened with metrics.jsonl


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
        if getattr(cfg, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')}: must be positive, got {getattr(cfg, name)}")
    if cfg.minutes < 0:
        raise UserError(f"--minutes: must be >= 0, got {cfg.minutes}")
    if cfg.n_fine_test < 0:
        raise UserError(f"--n-fine-test: must be >= 0 (0 = --n-fine), got {cfg.n_fine_test}")
    if not cfg.march_step > 0:
        raise UserError(f"--march-step: must be positive, got {cfg.march_step}")
    if not cfg.distortion_decay > 0:
        raise UserError(f"--distortion-decay: must be positive, got {cfg.distortion_decay}")
    if cfg.eikonal_weight < 0:
        raise UserError(f"--eikonal-weight: must be >= 0, got {cfg.eikonal_weight}")
    for name in ("sdf_width_start", "sdf_width_end"):
        if not getattr(cfg, name) > 0:
            raise UserError(f"--{name.replace('_', '-')}: must be positive, got {getattr(cfg, name)}")
    if cfg.field == "sdf" and cfg.sampler != "sparse":
        raise UserError(
            "--sampler: the sdf field renders with the sparse sampler only (NeuS's opacity needs interval edges)"
        )


def _saved_field(run: Path) -> str | None:
    """The field a run directory's config.json was trained with (None where there is none)."""
    try:
        field = json.loads((run / "config.json").read_text()).get("field")
    except (OSError, ValueError, AttributeError):
        return None
    return field if isinstance(field, str) else None


RESUME_MODES = ("no", "yes", "auto")


def resume_mode(resume: bool | str) -> str:
    """``False``/``"no"``: a new run; ``True``/``"yes"``: continue from the newest good checkpoint
    (there must be one); ``"auto"``: continue where there is one, else start (what a job that
    torchrun or a scheduler restarts runs every time)."""
    mode = {False: "no", True: "yes"}.get(resume, resume) if isinstance(resume, bool) else str(resume)
    if mode not in RESUME_MODES:
        raise UserError(f"--resume: unknown mode {resume!r} (leave it out, give it alone, or use --resume auto)")
    return mode


def _check_run_dir(run: Path, resume: str, overwrite: bool) -> None:
    if resume == "yes":
        return
    if resume == "auto" and (not run.exists() or (run / "config.json").is_file()):
        return  # our own run (started before, perhaps killed before its first checkpoint) or none
    if run.exists() and any(run.iterdir()) and not overwrite:
        raise UserError(f"{run}: run directory exists and is not empty (use --resume or --overwrite)")
    if overwrite and run.exists() and not (run / "config.json").is_file() and any(run.iterdir()):
        raise UserError(f"{run}: --overwrite refuses to delete a non-empty folder that is not a run (no config.json)")


def _restore(loop: _Loop, mode: str) -> None:
    """Load the newest checkpoint of the run into the model, optimiser and random streams
    (``mode``: see :func:`resume_mode`)."""
    cfg_path = loop.run / "config.json"
    if cfg_path.is_file():
        check_compatible(json.loads(cfg_path.read_text()), loop.cfg, str(cfg_path))
    found = load_latest(loop.run, loop.device)
    if found is None and mode == "yes":
        raise UserError(
            f"{loop.run}: --resume: no checkpoint to resume from (--resume auto starts a run where there is none)"
        )
    if found is None:
        return
    path, data = found
    check_compatible(data.get("config", {}), loop.cfg, str(path))
    loop.model.load_state_dict(data["model"])  # resamples grown grids first: a new optimiser
    loop.opt = make_optimizer(loop.model, loop.cfg)
    fused = [g.get("fused") for g in loop.opt.param_groups]
    loop.opt.load_state_dict(data["optimizer"])
    for g, f in zip(loop.opt.param_groups, fused):  # a checkpoint of another torch keeps our kernel
        g["fused"] = f
    loop.start_step, loop.wall, loop.resumed = int(data["step"]), float(data.get("wall_time", 0.0)), True
    _set_rng_state(loop.gen, _rank_rng(data, loop.rank, loop.n_ranks))
    if loop.rank > 0 and len(data.get("rng_ranks", ())) != loop.n_ranks:  # another world size
        loop.gen.manual_seed(distributed.rank_seed(loop.cfg.seed, loop.rank, loop.start_step))
    if loop.main:
        restart = int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0"))
        again = f"torchrun restart {restart}: " if restart > 0 else ""
        print(f"{again}resuming from {path} (step {loop.start_step})", file=sys.stderr)


def _prepare(cfg: TrainConfig, resume: str, overwrite: bool, progress: bool) -> _Loop:
    """Check the settings, join torchrun's group, load the data, build or restore the model and
    write the run's config; the run directory is touched by rank 0 only."""
    check_config(cfg)
    device = distributed.setup(resolve_device(cfg.device))  # torchrun: join the group (else no-op)
    n_ranks, my_rank = distributed.world_size(), distributed.rank()
    torch.set_num_threads(cfg.threads or distributed.default_threads())
    ds = load_dataset(cfg.data, splits=("train", "val"), load_depth=False, downscale=cfg.downscale)
    frames = ds.splits["train"]
    run = Path(cfg.out)
    _check_run_dir(run, resume, overwrite)
    gen = torch.Generator(device=device)
    gen.manual_seed(distributed.rank_seed(cfg.seed, my_rank))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    # a capture without alpha (every pixel opaque) says nothing about where the object ends
    has_alpha = bool(frames.images[..., 3].min() < 1.0)
    cfg = resolve_field(cfg, has_alpha, _saved_field(run) if resume != "no" else None)
    model = NeRFModel(cfg, ds.aabb, ds.near, ds.far).to(device)
    loop = _Loop(
        cfg,
        run,
        device,
        n_ranks,
        my_rank,
        distributed.is_main(),
        distributed.rays_per_rank(cfg.rays, n_ranks),
        ds,
        model,
        make_optimizer(model, cfg),
        gen,
        _RaySource(frames, device),
        render_options(cfg),
        has_alpha,
        max(float(ds.far - ds.near), 1e-6),
    )
    if resume != "no":
        _restore(loop, resume)
    distributed.broadcast_module(model)  # every rank starts from rank 0's parameters
    distributed.barrier()  # every rank has checked and read the run before rank 0 writes it
    if loop.main:
        _write_run_start(loop, overwrite and resume == "no")
    _carve_and_announce(loop, progress and loop.main)
    return loop


def _write_run_start(loop: _Loop, replace: bool) -> None:
    """Rank 0: the run folder, its ``config.json`` (atomically) and ``metrics.jsonl`` as of the
    start step: a new run starts it afresh; a resumed one drops the lines of steps after its
    checkpoint (logged by the attempt that was killed after it), so every step is logged once."""
    run = loop.run
    if replace and run.exists():
        import shutil

        shutil.rmtree(run)
    run.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run / "config.json", json.dumps(_run_config(loop.cfg, loop.n_ranks), indent=2) + "\n")
    metrics = run / "metrics.jsonl"
    if not loop.resumed:
        metrics.unlink(missing_ok=True)
    elif metrics.is_file():
        kept = [ln for ln in metrics.read_text().splitlines(keepends=True) if _logged_step(ln) <= loop.start_step]
        write_text_atomic(metrics, "".join(kept))


def _logged_step(line: str) -> float:
    """The step of a ``metrics.jsonl`` line; a torn or foreign line counts as after every step."""
    try:
        step = json.loads(line).get("step")
    except (ValueError, AttributeError):
        return float("inf")
    return float(step) if isinstance(step, (int, float)) and not isinstance(step, bool) else float("inf")


def _carve_and_announce(loop: _Loop, verbose: bool) -> None:
    cfg, src, occ = loop.cfg, loop.src, loop.model.occupancy
    if occ is not None and cfg.carve and not loop.resumed:
        kept = occ.carve(src.c2w, src.K, src.rgba[:, 3].view(src.n, src.h, src.w), loop.ds.near)
        if verbose:
            print(f"space carving from the training masks: {100 * kept:.1f}% of the box kept", file=sys.stderr)
    fine = loop.model.fine
    if isinstance(fine, SDFGridField) and cfg.sdf_init == "hull" and loop.has_alpha and not loop.resumed:
        from nerf.hull import visual_hull_sdf

        alpha = src.rgba[:, 3].view(src.n, src.h, src.w)
        sdf = visual_hull_sdf(src.c2w, src.K, alpha, loop.model.aabb, fine.res_density)
        if sdf is not None:
            fine.set_distance(sdf)
        if verbose and sdf is None:
            print(
                "sdf field: the masks' visual hull has no surface on the grid; starting from a sphere", file=sys.stderr
            )
        elif verbose and sdf is not None:
            inside = 100 * float((sdf < 0).float().mean())
            print(
                f"sdf field: starts from the visual hull of the training masks ({inside:.1f}% of the box)",
                file=sys.stderr,
            )
    if verbose and not loop.has_alpha and (cfg.opacity_weight > 0 or cfg.random_background):
        print("the training images have no transparent pixels: opacity loss and random background off", file=sys.stderr)


def _checkpoint(loop: _Loop, step: int) -> None:
    extra = {"rng_ranks": distributed.gather_objects(_rng_state(loop.gen))} if loop.n_ranks > 1 else {}
    if not loop.main:
        return
    ds = loop.ds
    save_checkpoint(
        loop.run,
        step,
        {
            "model": loop.model.state_dict(),
            "optimizer": loop.opt.state_dict(),
            "wall_time": loop.wall,
            "config": config_to_dict(loop.cfg),
            "rng": _rng_state(loop.gen),
            "scene": {"aabb": torch.as_tensor(ds.aabb).tolist(), "near": ds.near, "far": ds.far},
            **extra,
        },
        keep=loop.cfg.keep_ckpts,
    )


def _diverged(loop: _Loop, step: int, ok: bool, why) -> None:
    """Every rank stops together when one saw a non-finite value; the bad checkpoint goes.
    ``why()`` (called only then) says what went wrong."""
    if distributed.all_ranks_true(ok, loop.device):
        return
    if loop.main:
        _discard_checkpoint_of(loop.run, step)
    raise TrainingDiverged(f"step {step}: {why()}; last good checkpoint kept in {loop.run / 'checkpoints'}")


def training_loss(
    out: dict, target: torch.Tensor, alpha: torch.Tensor, loop: _Loop, step: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The fine colour MSE (what PSNR reports) and the total loss: colour of both passes, opacity
    against alpha, distortion of the fine weights, total variation of the density grids."""
    cfg, model = loop.cfg, loop.model
    mse = torch.mean((out["rgb"] - target) ** 2)
    loss = mse + torch.mean((out["rgb_coarse"] - target) ** 2)
    if loop.has_alpha and cfg.opacity_weight > 0:
        loss = loss + cfg.opacity_weight * (
            opacity_loss(out["opacity"], alpha) + opacity_loss(out["opacity_coarse"], alpha)
        )
    if cfg.distortion_weight > 0:
        w = distortion_weight_at(cfg, step, loop.src.n)
        loss = loss + w * distortion_loss(out["weights"], out["edges"], loop.ray_scale)
    if cfg.tv_weight > 0:
        for f in (model.fine, model.coarse):  # the order of the random blocks as before the SDF field
            if isinstance(f, GridField) and not isinstance(f, SDFGridField):
                loss = loss + cfg.tv_weight * f.tv_loss(32, loop.gen)
    if isinstance(model.fine, SDFGridField) and cfg.eikonal_weight > 0:
        loss = loss + cfg.eikonal_weight * model.fine.eikonal_loss(32, loop.gen)
    return mse, loss


def train_step(loop: _Loop, step: int) -> tuple[dict, torch.Tensor, torch.Tensor]:
    """One optimisation step at ``step``: draw rays, render, loss, gradients (averaged over the
    ranks under torchrun), Adam, and the occupancy grid's own schedule. Returns the render, the
    colour MSE and the loss."""
    cfg, model, gen = loop.cfg, loop.model, loop.gen
    for g in loop.opt.param_groups:
        g["lr"] = lr_at(cfg, step, loop.src.n) * g["scale"]
    if isinstance(model.fine, SDFGridField):
        model.fine.width.fill_(sdf_width_at(cfg, step))
    o, d, rgba = loop.src.sample(loop.local_rays, gen)
    if cfg.background == "random" or (cfg.random_background and loop.has_alpha):
        bg = torch.rand(loop.local_rays, 3, generator=gen, device=loop.device)
    else:
        bg = background_color(cfg.background, loop.device)
    err = None
    try:
        out = render_rays(model, o, d, loop.options, background=bg, train=True, generator=gen)
    except FloatingPointError as e:
        err = e
    _diverged(loop, step, err is None, lambda: str(err or "the field returned NaN or Inf on another rank"))
    mse, loss = training_loss(out, composite(rgba, bg), rgba[:, 3], loop, step)
    _diverged(loop, step, bool(torch.isfinite(loss.detach())), lambda: f"loss is {float(loss.detach())}")
    loop.opt.zero_grad(set_to_none=True)
    loss.backward()
    distributed.average_gradients(model.parameters())  # under torchrun; else no-op
    loop.opt.step()
    if step + 1 in cfg.grow_steps:
        grow_grids(loop, step + 1)
    if model.occupancy is not None:
        model.occupancy.update_every_n_steps(
            step + 1,
            lambda: update_occupancy(model, gen, reduce=distributed.max_over_ranks),
            n=cfg.occ_every,
            warmup=cfg.occ_warmup,
        )
    return out, mse, loss


def grow_grids(loop: _Loop, step: int) -> None:
    """Resample both fields' grids to their resolutions at ``step`` and rebuild the optimiser; the
    Adam state of every parameter that kept its tensor (the MLPs) carries over."""
    old = loop.opt
    for coarse, f in ((True, loop.model.coarse), (False, loop.model.fine)):
        if isinstance(f, GridField):
            f.resample(*grid_resolutions(loop.cfg, step, coarse))
    loop.opt = make_optimizer(loop.model, loop.cfg)
    for p in loop.model.parameters():
        if p in old.state:
            loop.opt.state[p] = old.state[p]


class _Progress:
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


def _log_record(loop: _Loop, step: int, out: dict, shown_loss: float, psnr: float) -> dict:
    rec = {
        "step": step,
        "time": round(loop.wall, 3),
        "loss": shown_loss,
        "psnr": psnr,
        "samples_per_ray": float(out["n_evals"].float().mean()),
        "color_per_ray": float(out["n_color"].float().mean()),
        "lr": lr_at(loop.cfg, step, loop.src.n),
    }
    if loop.model.occupancy is not None:
        rec["occupied"] = loop.model.occupancy.occupied_fraction()
    return rec


@dataclass
class _Shown:
    """What the log and the progress bar last showed."""

    psnr: float = float("nan")
    loss: float = float("nan")
    val_psnr: float | None = None


def _log_step(loop: _Loop, step: int, out: dict, mse, loss, dt: float, shown: _Shown, bar, mfh) -> None:
    """After a step: the progress bar, a ``metrics.jsonl`` line every ``log_every`` steps, the
    validation every ``val_every``, a checkpoint every ``ckpt_every``."""
    cfg, val_frames = loop.cfg, loop.ds.splits.get("val")
    show = step % cfg.log_every == 0 or step == step_limit(cfg)
    validating = loop.main and cfg.val_every > 0 and val_frames is not None and step % cfg.val_every == 0
    if show or validating:  # a host sync, only when shown; under torchrun the ranks' mean
        shown_mse, shown.loss = distributed.mean_over_ranks(torch.stack([mse.detach(), loss.detach()])).tolist()
        shown.psnr = psnr_from_mse(shown_mse)
    bar.update(step, dt, **({"loss": f"{shown.loss:.4f}", "psnr": f"{shown.psnr:.2f}"} if show else {}))
    rec = _log_record(loop, step, out, shown.loss, shown.psnr) if step % cfg.log_every == 0 else None
    if validating and val_frames is not None:
        shown.val_psnr = validate(loop.model, val_frames, cfg, loop.device, loop.run / "val", step, loop.logger)
        rec = rec or {"step": step, "time": round(loop.wall, 3), "loss": shown.loss, "psnr": shown.psnr}
        rec["val_psnr"] = shown.val_psnr
    if rec is not None:
        mfh.write(json.dumps(rec) + "\n")
        mfh.flush()
        loop.logger.scalars(rec)
    if step % cfg.ckpt_every == 0:
        _checkpoint(loop, step)


def _finish(loop: _Loop, step: int, mse, shown: _Shown, mfh) -> None:
    """The last PSNR of the training batch, and a validation at the last step if none ran there."""
    cfg, val_frames = loop.cfg, loop.ds.splits.get("val")
    if mse is not None:
        shown.psnr = psnr_from_mse(distributed.mean_over_ranks(mse.detach()).item())
    due = cfg.val_every > 0 and (shown.val_psnr is None or step % cfg.val_every != 0)
    if loop.main and val_frames is not None and due:
        shown.val_psnr = validate(loop.model, val_frames, cfg, loop.device, loop.run / "val", step, loop.logger)
        rec = {"step": step, "time": round(loop.wall, 3), "val_psnr": shown.val_psnr}
        mfh.write(json.dumps(rec) + "\n")
        loop.logger.scalars(rec)


def train(
    cfg: TrainConfig,
    resume: bool | str = False,
    progress: bool = True,
    overwrite: bool = False,
    callback=None,
) -> TrainResult:
    """Train a coarse/fine NeRF on ``cfg.data`` and write the run to ``cfg.out``.

    ``resume``: see :func:`resume_mode`. ``callback(step, wall_time, model)``, if given, is
    called after every step, outside the training clock (benchmarks evaluate there); the model
    is in train mode and must be left so.

    Layout of the run: ``config.json``, ``metrics.jsonl`` (one JSON object per logged step:
    step, time (training seconds, validation excluded), loss, psnr, val_psnr, samples_per_ray
    (field evaluations per training ray, every pass counted), color_per_ray, lr, occupied),
    ``checkpoints/``, ``val/`` (PNG: ground truth | render), and with ``--logger tensorboard``
    ``tensorboard/`` (the same scalars and images as event files, :mod:`nerf.logger`).
    """
    loop = _prepare(cfg, resume_mode(resume), overwrite, progress)
    budget = cfg.minutes * 60.0 if cfg.minutes > 0 else float("inf")
    bar = _Progress(cfg, loop.start_step, loop.wall, progress and loop.main)
    step, mse, shown = loop.start_step, None, _Shown()
    loop.model.train()

    def out_of_time() -> bool:  # rank 0's clock decides for every rank
        return budget < float("inf") and distributed.rank0_decides(loop.wall >= budget, loop.device)

    loop.logger = open_logger(cfg.logger, loop.run, loop.main)
    with open(loop.run / "metrics.jsonl" if loop.main else os.devnull, "a") as mfh:
        try:
            while step < step_limit(cfg) and not out_of_time():
                t0 = time.perf_counter()
                out, mse, loss = train_step(loop, step)
                step += 1
                dt = time.perf_counter() - t0
                loop.wall += dt
                _log_step(loop, step, out, mse, loss, dt, shown, bar, mfh)
                if callback is not None:
                    callback(step, loop.wall, loop.model)
        finally:  # before any error line, so that the bar does not print after it
            bar.close()
        _finish(loop, step, mse, shown, mfh)
    loop.logger.close()
    _checkpoint(loop, step)
    return TrainResult(loop.run, step, loop.wall, shown.psnr, shown.val_psnr)
