"""Data-parallel training under ``torchrun``: plain functions around ``torch.distributed``.

``torchrun --nproc_per_node N -m nerf train ...`` starts N processes with ``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK`` and ``LOCAL_WORLD_SIZE`` (and ``MASTER_ADDR``/``MASTER_PORT``)
in their environment. :func:`setup` joins the process group from those variables, with the
backend chosen from the device (gloo on CPU, nccl on CUDA); without them (a plain
``nerf train``) nothing is initialised and every helper here is the identity, so a 1-process run
is unchanged.

How the ranks stay one model:

* the model is built from the same ``--seed`` on every rank and rank 0's parameters and buffers
  are broadcast once at the start (:func:`broadcast_module`);
* each rank draws ``--rays / world_size`` rays from its own stream (:func:`rank_seed`);
* after ``backward`` the gradients are averaged over the ranks with one all-reduce of a flat
  buffer (:func:`average_gradients`): with equal shares, the mean of the per-rank mean losses is
  the global mean loss, so this is the gradient of the 1-process loss on the same rays;
* the occupancy grid's new densities are combined with an all-reduce max
  (:func:`max_over_ranks`) before they are thresholded, so every rank keeps the same grid;
* the training clock is rank 0's, broadcast (:func:`rank0_value`): the stop of ``--minutes`` and
  the schedules that follow the budget are the same on every rank; and a non-finite loss
  anywhere stops every rank at the same step (:func:`all_ranks_true`).
"""

from __future__ import annotations

import hashlib
import os
import sys
from typing import NoReturn

import torch
import torch.distributed as dist

from nerfkit.errors import UserError


def launched_by_torchrun() -> bool:
    """True when the environment holds torchrun's variables for more than one process."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1 and "RANK" in os.environ


def backend_for(device: torch.device) -> str:
    """``nccl`` for CUDA devices, ``gloo`` otherwise."""
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


def setup(device: torch.device) -> torch.device:
    """Join torchrun's process group (if launched by it) and return this rank's device.

    On CUDA each process takes the GPU ``LOCAL_RANK``. Without torchrun's variables nothing
    happens and ``device`` is returned unchanged.
    """
    if not launched_by_torchrun() or dist.is_initialized():
        return local_device(device)
    device = local_device(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    try:
        _init_group(backend_for(device))
    except (RuntimeError, ValueError) as e:
        raise UserError(f"torchrun: cannot join the process group ({' '.join(str(e).split())[:200]})") from None
    return device


def _init_group(backend: str) -> None:
    """Join the group; after a torchrun restart, under keys of its own in the agent's store.

    torchrun ``--max-restarts`` restarts every rank when one dies. With ``--rdzv-backend c10d``
    each round has a fresh store, but the static rendezvous (``--master-addr``) keeps the first
    round's store, whose gloo addresses are those of the dead processes: the restarted ranks
    would connect to them. A prefix per restart (``TORCHELASTIC_RESTART_COUNT``) keeps the
    rounds apart.
    """
    restart = int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") or 0)
    if restart == 0:
        dist.init_process_group(backend=backend)
        return
    from torch.distributed import rendezvous

    store, rank, world = next(rendezvous("env://"))
    store = dist.PrefixStore(f"nerfkit/restart-{restart}", store)
    dist.init_process_group(backend=backend, store=store, rank=rank, world_size=world)


def local_device(device: torch.device) -> torch.device:
    """``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun; other devices are unchanged."""
    device = torch.device(device)
    if device.type == "cuda" and device.index is None and launched_by_torchrun():
        n = torch.cuda.device_count()
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if local >= n:
            raise UserError(f"--device: cuda: LOCAL_RANK {local} but only {n} GPU(s) on this node")
        return torch.device("cuda", local)
    return device


def cleanup() -> None:
    """Leave the process group (if one was joined), once every rank is here.

    The barrier keeps rank 0 (which hosts the rendezvous store) from exiting while another
    rank still talks to it.
    """
    if dist.is_initialized():
        try:
            dist.barrier()
        finally:
            dist.destroy_process_group()


def exit_now(code: int = 0) -> NoReturn:
    """End this rank's process with ``code`` now, without the interpreter's teardown.

    For a rank whose work is done and whose group is left (:func:`cleanup`). In the teardown,
    gloo's threads are sometimes destroyed while still joinable, and the process then aborts
    ("terminate called without an active exception", SIGABRT; pytorch/pytorch#179291): a run
    that had written its last checkpoint failed under torchrun (seen twice in about ten runs of
    the test suite).
    Everything this package writes is closed by then (atomic checkpoint and config writes,
    metrics and logger files closed by ``train``); standard output and error are flushed here.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def world_size() -> int:
    """Number of processes training the model (1 without torchrun)."""
    return dist.get_world_size() if dist.is_initialized() else 1


def rank() -> int:
    """This process's global rank (0 without torchrun)."""
    return dist.get_rank() if dist.is_initialized() else 0


def is_main() -> bool:
    """Rank 0: the only process that writes the run directory."""
    return rank() == 0


def backend() -> str | None:
    """The process group's backend (``gloo``, ``nccl``), or None without one."""
    return dist.get_backend() if dist.is_initialized() else None


def default_threads() -> int:
    """CPU threads per process: the cores divided among the processes of this node."""
    per_node = int(os.environ.get("LOCAL_WORLD_SIZE", "1")) if launched_by_torchrun() else 1
    return max(1, (os.cpu_count() or 1) // max(1, per_node))


def rank_seed(seed: int, rank: int, step: int = 0) -> int:
    """Seed of rank ``rank``'s generator: ``seed`` itself for rank 0, a hash otherwise.

    Parameters
    ----------
    seed : int
        The run's ``--seed``.
    rank : int
        Global rank.
    step : int
        0 at the start of a run; the step of the checkpoint when a run is resumed with another
        number of processes (ranks > 0 then have no saved stream and start a fresh one).

    Returns
    -------
    int in [0, 2**63), distinct across ranks, a pure function of (seed, rank, step).
    """
    if rank == 0 and step == 0:
        return int(seed)
    digest = hashlib.sha256(f"nerfkit-rank-seed:{int(seed)}:{int(rank)}:{int(step)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def rays_per_rank(rays: int, n_ranks: int) -> int:
    """This rank's share of the global batch ``rays``; it must divide evenly."""
    if rays % n_ranks:
        raise UserError(f"--rays: {rays} does not divide among {n_ranks} processes (use a multiple of {n_ranks})")
    return rays // n_ranks


def broadcast_module(module: torch.nn.Module, src: int = 0) -> None:
    """Copy rank ``src``'s parameters and buffers to every rank (in place)."""
    if world_size() == 1:
        return
    with torch.no_grad():
        for t in [*module.parameters(), *module.buffers()]:
            dist.broadcast(t.data, src)


def average_gradients(params) -> None:
    """Replace every gradient by its mean over the ranks (one all-reduce of a flat buffer).

    A parameter that has no gradient on some rank (``None``: no sample of that rank reached it)
    counts as 0 there; it has no gradient after the call only when no rank had one, so every rank
    steps the optimiser on the same parameters with the same gradients.

    Parameters
    ----------
    params : iterable of torch.nn.Parameter
    """
    n = world_size()
    if n == 1:
        return
    params = [p for p in params if p.requires_grad]
    if not params:
        return
    dev = params[0].device
    flat = torch.cat(
        [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).float() for p in params]
        + [torch.tensor([float(p.grad is not None) for p in params], device=dev)]
    )
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    has = flat[-len(params) :] > 0
    has_list = has.tolist()
    flat = flat[: -len(params)] / n
    i = 0
    for p, h in zip(params, has_list):
        k = p.numel()
        g = flat[i : i + k].view_as(p).to(p.dtype)
        # a gradient in the parameter's own memory layout (the colour grids are channels-last):
        # the fused optimisers step over raw memory
        p.grad = (g if p.is_contiguous() else torch.empty_like(p).copy_(g)) if h else None
        i += k


def max_over_ranks(x: torch.Tensor) -> torch.Tensor:
    """Elementwise maximum of ``x`` over the ranks (``x`` itself with one process)."""
    if world_size() == 1:
        return x
    x = x.contiguous().clone()
    dist.all_reduce(x, op=dist.ReduceOp.MAX)
    return x


def mean_over_ranks(x: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over the ranks (``x`` itself with one process)."""
    if world_size() == 1:
        return x
    x = x.detach().float().contiguous().clone()
    dist.all_reduce(x, op=dist.ReduceOp.SUM)
    return x / world_size()


def all_ranks_true(flag: bool, device: torch.device) -> bool:
    """True when ``flag`` holds on every rank (``flag`` itself with one process)."""
    if world_size() == 1:
        return bool(flag)
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def rank0_value(value: float, device: torch.device) -> float:
    """Rank 0's ``value`` on every rank (``value`` itself with one process)."""
    if world_size() == 1:
        return float(value)
    t = torch.tensor([float(value)], dtype=torch.float64, device=device)
    dist.broadcast(t, 0)
    return float(t.item())


def gather_objects(obj):
    """A list of every rank's ``obj`` on every rank (``[obj]`` with one process)."""
    if world_size() == 1:
        return [obj]
    out = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def barrier() -> None:
    """Wait for every rank (nothing with one process)."""
    if world_size() > 1:
        dist.barrier()
