"""The training loop of ``nerf train``: one readable function, :func:`train`."""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from datagen.dataset import Dataset, load_dataset
from nerf.fields.model import NeRFModel
from nerf.render.image import render_rays
from nerf.render.options import RenderOptions, RenderResult
from nerf.train import distributed
from nerf.train.checkpoint import (
    background_color,
    check_compatible,
    config_to_dict,
    discard_checkpoint,
    load_latest,
    save_checkpoint,
)
from nerf.train.config import TrainConfig, budget_fraction, lr_at, resolve_field, semi_transparent_share, step_limit
from nerf.train.logger import NullLogger, open_logger
from nerf.train.losses import training_loss
from nerf.train.progress import Progress
from nerf.train.setup import (
    RaySource,
    check_config,
    check_run_dir,
    make_optimizer,
    rank_rng,
    resolve_device,
    resume_mode,
    rng_state,
    saved_field,
    set_rng_state,
    update_occupancy,
    validate,
)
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


def _run_config(cfg: TrainConfig, n_ranks: int, derived: dict) -> dict:
    """``config.json``: every field; under torchrun also ``world_size`` and ``backend``; and
    ``derived``, the rule that chose each setting left to the data."""
    d = config_to_dict(cfg)
    if n_ranks > 1:
        d.update(world_size=n_ranks, backend=distributed.backend())
    if derived:
        d["derived"] = derived
    return d


def _settings_from_data(cfg: TrainConfig, frames, aabb, run: Path) -> tuple[TrainConfig, dict]:
    """The grid resolutions left to the data (``nerf.train.resolution``) and their rules; a
    resumed run has them in its config.json already, with the rules that chose them."""
    from nerf.train.resolution import resolve_resolutions

    image_px = max(frames.width, frames.height)
    cfg, derived = resolve_resolutions(cfg, frames.c2w, frames.fx, frames.fy, aabb, image_px)
    if not derived:
        try:
            saved = json.loads((run / "config.json").read_text()).get("derived")
        except (OSError, ValueError, AttributeError):
            saved = None
        derived = saved if isinstance(saved, dict) else {}
    return cfg, derived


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
    src: RaySource
    options: RenderOptions
    has_alpha: bool
    ray_scale: float
    start_step: int = 0
    wall: float = 0.0
    resumed: bool = False
    lr: float = 0.0  # the base learning rate of the last step
    logger: NullLogger = NullLogger()  # nerf.train.logger: opened with metrics.jsonl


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
    loop.model.load_state_dict(data["model"])
    fused = [g.get("fused") for g in loop.opt.param_groups]
    loop.opt.load_state_dict(data["optimizer"])
    for g, f in zip(loop.opt.param_groups, fused):  # a checkpoint of another torch keeps our kernel
        g["fused"] = f
    loop.start_step, loop.wall, loop.resumed = int(data["step"]), float(data.get("wall_time", 0.0)), True
    set_rng_state(loop.gen, rank_rng(data, loop.rank, loop.n_ranks))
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
    check_run_dir(run, resume, overwrite)
    gen = torch.Generator(device=device)
    gen.manual_seed(distributed.rank_seed(cfg.seed, my_rank))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    # a capture without alpha (every pixel opaque) says nothing about where the object ends
    has_alpha = bool(frames.images[..., 3].min() < 1.0)
    share = semi_transparent_share(frames.images[..., 3]) if has_alpha and cfg.field == "auto" else 0.0
    cfg, field_rule = resolve_field(cfg, has_alpha, saved_field(run) if resume != "no" else None, share)
    if cfg.init_mesh and cfg.field != "sdf":
        raise UserError(
            f"--init-mesh: {cfg.init_mesh} starts an sdf field, and this run trains the {cfg.field} field (--field sdf)"
        )
    cfg, derived = _settings_from_data(cfg, frames, ds.aabb, run)
    if field_rule is not None:
        derived["field"] = field_rule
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
        RaySource(frames, device),
        cfg.render,
        has_alpha,
        max(float(ds.far - ds.near), 1e-6),
    )
    if resume != "no":
        _restore(loop, resume)
    started = _start_from_mesh(loop) if cfg.init_mesh and not loop.resumed else None  # before any write
    distributed.broadcast_module(model)  # every rank starts from rank 0's parameters
    distributed.barrier()  # every rank has checked and read the run before rank 0 writes it
    if loop.main:
        _write_run_start(loop, overwrite and resume == "no", derived)
        grids = {k: v for k, v in derived.items() if k != "field"}
        if progress and grids and not loop.resumed:
            name, rule = next(iter(grids.items()))
            print(f"grids from the data: {name} {rule}", file=sys.stderr)
        if progress and field_rule is not None:
            print(f"--field auto: {field_rule}", file=sys.stderr)
    _carve_space(loop, progress and loop.main)
    _start_fields_from_masks(loop, progress and loop.main, started)
    return loop


def _start_from_mesh(loop: _Loop) -> str:
    """A new run with ``--init-mesh``: the SDF field starts from that mesh's inside
    (``nerf.fields.hull.mesh_inside``); UserError naming the flag and the file where it cannot."""
    from nerf.fields.hull import mesh_inside
    from nerf.fields.sdf import SDFGridField
    from nerfkit.mesh import load_mesh

    path = loop.cfg.init_mesh
    try:
        mesh = load_mesh(path)
    except UserError as e:
        raise UserError(f"--init-mesh: {e}") from None
    mesh.merge_vertices()  # seams of an OBJ's UVs or normals are not holes
    if not mesh.is_watertight and loop.main:
        print(
            f"--init-mesh: {path} is not closed: its inside is read by ray parity, wrong behind a hole", file=sys.stderr
        )
    fine, aabb = loop.model.fine, loop.model.aabb.cpu()
    assert isinstance(fine, SDFGridField), "--init-mesh with another field is refused before the model is made"
    try:  # on the CPU: the signed distance is scipy's, set_distance moves it to the grid's device
        return fine.start_from_inside(mesh_inside(mesh.vertices, mesh.faces, aabb, fine.res_density), path)
    except ValueError as e:
        box = [[round(float(v), 3) for v in corner] for corner in aabb]
        hint = f"the scene box is {box}: is the mesh in the cameras' world frame?"
        raise UserError(f"--init-mesh: {e} ({hint})") from None


def _write_run_start(loop: _Loop, replace: bool, derived: dict) -> None:
    """Rank 0: the run folder, its ``config.json`` (atomically) and ``metrics.jsonl`` as of the
    start step: a new run starts it afresh; a resumed one drops the lines of steps after its
    checkpoint (logged by the attempt that was killed after it), so every step is logged once."""
    run = loop.run
    if replace and run.exists():
        import shutil

        shutil.rmtree(run)
    run.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run / "config.json", json.dumps(_run_config(loop.cfg, loop.n_ranks, derived), indent=2) + "\n")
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


def _carve_space(loop: _Loop, verbose: bool) -> None:
    """A new run: mark empty the occupancy cells that a training view sees as transparent."""
    cfg, src, occ = loop.cfg, loop.src, loop.model.occupancy
    if occ is not None and cfg.carve and not loop.resumed:
        kept = occ.carve(src.c2w, src.K, src.rgba[:, 3].view(src.n, src.h, src.w), loop.ds.near)
        if verbose:
            print(f"space carving from the training masks: {100 * kept:.1f}% of the box kept", file=sys.stderr)


def _start_fields_from_masks(loop: _Loop, verbose: bool, fine_started: str | None = None) -> None:
    """A new run on images with alpha: each field starts from the masks as it says
    (``Field.start_from_masks``: the SDF's visual hull), but a fine field that has started
    already (``fine_started``: what it said, ``--init-mesh``)."""
    src, model, said = loop.src, loop.model, [fine_started]
    if loop.has_alpha and not loop.resumed:
        alpha = src.rgba[:, 3].view(src.n, src.h, src.w)
        rgb = src.rgba[:, :3].view(src.n, src.h, src.w, 3)
        if fine_started is None:
            said[0] = model.fine.start_from_masks(src.c2w, src.K, alpha, rgb)
        if said[0] is not None and loop.cfg.coarse_from_fine:  # the proposal starts on that surface
            said.append(model.coarse.start_from_field(model.fine))
        else:
            said.append(model.coarse.start_from_masks(src.c2w, src.K, alpha, rgb))
    for line in said:
        if verbose and line:
            print(line, file=sys.stderr)
    if verbose and not loop.has_alpha and (loop.cfg.opacity_weight > 0 or loop.cfg.random_background):
        print("the training images have no transparent pixels: opacity loss and random background off", file=sys.stderr)


def _checkpoint(loop: _Loop, step: int) -> None:
    extra = {"rng_ranks": distributed.gather_objects(rng_state(loop.gen))} if loop.n_ranks > 1 else {}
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
            "rng": rng_state(loop.gen),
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
        discard_checkpoint(loop.run, step)
    raise TrainingDiverged(f"step {step}: {why()}; last good checkpoint kept in {loop.run / 'checkpoints'}")


def train_step(loop: _Loop, step: int, fraction: float) -> tuple[RenderResult, torch.Tensor, torch.Tensor]:
    """One optimisation step at ``step``, ``fraction`` of the budget done (the schedules': see
    :func:`nerf.train.config.budget_fraction`): draw rays, render, loss, gradients (averaged over
    the ranks under torchrun), Adam, and the occupancy grid's own schedule. Returns the render,
    the colour MSE and the loss."""
    cfg, model, gen = loop.cfg, loop.model, loop.gen
    loop.lr = lr_at(cfg, step, loop.src.n, fraction)
    for g in loop.opt.param_groups:
        g["lr"] = loop.lr * g["scale"]
    for f in model.fields:
        f.on_step(step, fraction)
    o, d, rgba = loop.src.sample(loop.local_rays, gen)
    if cfg.random_background and loop.has_alpha:
        bg = torch.rand(loop.local_rays, 3, generator=gen, device=loop.device)
    else:
        bg = background_color(cfg.background, loop.device)
    err = None
    try:
        out = render_rays(model, o, d, loop.options, background=bg, train=True, generator=gen)
    except FloatingPointError as e:
        err = e
    _diverged(loop, step, err is None, lambda: str(err or "the field returned NaN or Inf on another rank"))
    mse, loss = training_loss(out, composite(rgba, bg), rgba[:, 3], model, cfg, gen, loop.has_alpha, loop.ray_scale)
    _diverged(loop, step, bool(torch.isfinite(loss.detach())), lambda: f"loss is {float(loss.detach())}")
    loop.opt.zero_grad(set_to_none=True)
    loss.backward()
    distributed.average_gradients(model.parameters())  # under torchrun; else no-op
    loop.opt.step()
    if model.occupancy is not None:
        model.occupancy.update_every_n_steps(
            step + 1,
            lambda: update_occupancy(model, gen, distributed.max_over_ranks, loop.options.early_stop),
            n=cfg.occ_every,
            warmup=cfg.occ_warmup,
        )
    return out, mse, loss


def _log_record(loop: _Loop, step: int, out: RenderResult, shown_loss: float, psnr: float) -> dict:
    rec = {
        "step": step,
        "time": round(loop.wall, 3),
        "loss": shown_loss,
        "psnr": psnr,
        "samples_per_ray": float(out.n_evals.float().mean()),
        "color_per_ray": float(out.n_color.float().mean()),
        "lr": loop.lr,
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


def _log_step(loop: _Loop, step: int, out: RenderResult, mse, loss, dt: float, shown: _Shown, bar, mfh) -> None:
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
    ``tensorboard/`` (the same scalars and images as event files, :mod:`nerf.train.logger`).

    The commands keep freed memory for reuse, a process setting that this function leaves alone;
    a Python caller gets the same speed by calling :func:`nerfkit.reuse_freed_memory` first.
    """
    loop = _prepare(cfg, resume_mode(resume), overwrite, progress)
    budget = cfg.minutes * 60.0 if cfg.minutes > 0 else float("inf")
    bar = Progress(cfg, loop.start_step, loop.wall, progress and loop.main)
    step, mse, shown = loop.start_step, None, _Shown()
    loop.model.train()

    def clock() -> float:  # rank 0's training clock decides the budget and the schedules for every rank
        return distributed.rank0_value(loop.wall, loop.device) if budget < float("inf") else loop.wall

    loop.logger = open_logger(cfg.logger, loop.run, loop.main)
    with open(loop.run / "metrics.jsonl" if loop.main else os.devnull, "a") as mfh:
        try:
            while step < step_limit(cfg):
                wall = clock()
                if wall >= budget:
                    break
                t0 = time.perf_counter()
                out, mse, loss = train_step(loop, step, budget_fraction(cfg, step, wall))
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
