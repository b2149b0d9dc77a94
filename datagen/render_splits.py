"""Rendering the views of ``datagen make-scene`` into the dataset folder: every split's images
(here or in forked worker processes, each with its own OSMesa context) and its transforms JSON
(:mod:`datagen.dataset`)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from datagen import dataset
from datagen.camera_plan import CameraPlan
from datagen.geometry import Geometry
from datagen.scene_config import MakeSceneConfig


@contextmanager
def _deferred_interrupt():
    """Hold back Ctrl-C while inside OpenGL; ``check()`` raises it between views.

    A KeyboardInterrupt raised inside a PyOpenGL call can surface as another exception (or be
    lost). The first SIGINT only sets a flag; a second one interrupts at once.
    """
    state = {"hit": False}

    def check() -> None:
        if state["hit"]:
            raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield check
        return
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        if state["hit"]:
            raise KeyboardInterrupt
        state["hit"] = True

    signal.signal(signal.SIGINT, handler)
    try:
        yield check
    finally:
        signal.signal(signal.SIGINT, previous)
    check()


def _write_view(root: Path, name: str, view: dict, outputs: tuple[str, ...], n_objects: int = 1) -> dict:
    from PIL import Image

    from datagen.render import to_uint8

    frame = {"file_path": name}
    rgba = view["rgba"]
    Image.fromarray(to_uint8(rgba), "RGBA").save(root / f"{name}.png")
    if "depth" in outputs:
        np.save(root / f"{name}_depth.npy", view["depth"].astype(np.float32))
        frame["depth_path"] = f"{name}_depth.npy"
    if "normal" in outputs:
        n = view["normal"]
        rgb = np.where(np.any(n != 0, -1, keepdims=True), (n + 1) / 2, 0.0)
        img = np.concatenate([to_uint8(rgb), to_uint8(rgba[..., 3:])], -1)
        Image.fromarray(img, "RGBA").save(root / f"{name}_normal.png")
        frame["normal_path"] = f"{name}_normal.png"
    if "instance" in outputs:
        dataset.write_instance(root / f"{name}_instance.png", view["instance"], n_objects)
        frame["instance_path"] = f"{name}_instance.png"
    return frame


def render_splits(cfg: MakeSceneConfig, geo: Geometry, plan: CameraPlan, outputs, tmp: Path, progress: bool) -> None:
    """Render every view into ``tmp`` (here or in worker processes), then write each split's
    transforms JSON."""
    from tqdm import tqdm

    from datagen.render import MeshRenderer

    k = plan.intrinsics
    znear = max(0.5 * (plan.radius - plan.r_object), 1e-3)
    zfar = plan.radius + 2.0 * plan.r_box
    renderer_args = (
        geo.meshes,
        k,
        znear,
        zfar,
        cfg.supersample,
        outputs,
        cfg.lights,
        cfg.ambient,
        cfg.background,
        True,
        geo.part_ids,
    )
    n_objects = len(geo.objects)
    jobs = []  # (name, pose) of every view, in file order
    for split, c2w in plan.poses.items():
        (tmp / split).mkdir()
        digits = max(3, len(str(len(c2w) - 1)))
        jobs += [(f"{split}/r_{i:0{digits}d}", pose) for i, pose in enumerate(c2w)]
    workers = min(cfg.workers, len(jobs))
    # one renderer here, or one per worker process; made before the bar: may fail (no GL)
    views = (
        _render_in_processes(workers, renderer_args, tmp, jobs, outputs, n_objects)
        if workers > 1
        else _render_here(MeshRenderer(*renderer_args), tmp, jobs, outputs, n_objects)
    )
    bar = tqdm(
        total=plan.n_views, desc="rendering", unit="view", file=sys.stderr, disable=not progress, dynamic_ncols=True
    )
    frames = {}
    with bar, _deferred_interrupt() as check_interrupt:
        try:
            for name, frame in views:
                frames[name] = frame
                bar.update(1)
                check_interrupt()
        finally:
            views.close()
    for split in plan.poses:
        in_split = [(name, pose) for name, pose in jobs if name.startswith(split + "/")]
        split_frames = [{**frames[name], "transform_matrix": pose} for name, pose in in_split]
        if split in plan.noisy:  # the perturbed pose for the trainer, the rendered one beside it
            for fr, noisy in zip(split_frames, plan.noisy[split], strict=True):
                fr["transform_matrix_true"] = fr["transform_matrix"]
                fr["transform_matrix"] = noisy
        meta = dataset.transforms_json(
            split_frames, k.width, k.height, k.fx, k.fy, k.cx, k.cy, plan.aabb, plan.near, plan.far, "mesh.ply"
        )
        dataset.write_json(tmp / f"transforms_{split}.json", meta)


def _render_here(renderer, root: Path, jobs: list, outputs: tuple[str, ...], n_objects: int):
    """Render and write ``jobs`` ((name, c2w) pairs) with one renderer; yields (name, frame)."""
    with renderer:
        for name, pose in jobs:
            yield name, _write_view(root, name, renderer.render(pose), outputs, n_objects)


_WORKER: dict = {}  # the renderer of a worker process (made on its first view)


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool
    # one rasteriser thread per process (llvmpipe reads this when the first context is made):
    # the processes already use the cores, and threads only contend
    os.environ.setdefault("LP_NUM_THREADS", "1")


def _worker_view(job):
    """In a worker process: render one view with this process's own OSMesa context and write it."""
    from datagen.render import MeshRenderer

    name, pose = job
    if "renderer" not in _WORKER:
        _WORKER["renderer"] = MeshRenderer(*_WORKER["args"])
    view = _WORKER["renderer"].render(pose)
    return name, _write_view(_WORKER["root"], name, view, _WORKER["outputs"], _WORKER["n_objects"])


def _render_in_processes(workers: int, renderer_args: tuple, root: Path, jobs: list, outputs, n_objects: int):
    """Render and write ``jobs`` in ``workers`` forked processes; yields (name, frame) as done.

    The processes are forked (the meshes are not pickled) before any GL context exists in this
    process; each makes its own renderer. A failure in a worker (no GL, a bad texture) is raised
    here; closing the generator stops the pool.
    """
    import multiprocessing as mp

    _WORKER.update(args=renderer_args, root=root, outputs=outputs, n_objects=n_objects)
    ctx = mp.get_context("fork")
    pool = ctx.Pool(workers, initializer=_worker_init)
    try:
        yield from pool.imap_unordered(_worker_view, jobs, chunksize=1)
        pool.close()
        pool.join()
    finally:
        pool.terminate()
        _WORKER.clear()
