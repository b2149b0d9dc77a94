"""``datagen make-scenes``: one dataset per line of a JSON-lines manifest, each a Ray task.

A manifest line is one JSON object: ``name`` (the folder under ``--out``), ``mesh`` or
``preset``, and any ``make-scene`` option by its config-field name, e.g.
``{"name": "spot", "mesh": "meshes/spot.obj", "views": 100, "size": 128, "seed": 0}``. A
relative ``mesh`` is relative to the manifest's folder. Every line is checked here, before any
task starts; a bad line fails alone (its ``error:`` line is in the summary) and the rest run.

Each scene is :func:`datagen.make_scene.make_scene` in a Ray task, so it is written as
``make-scene`` writes it: into ``.NAME.tmp-PID`` next to ``DIR/NAME`` and renamed into place
when complete. A task whose worker dies (SIGKILL, a lost node) is re-run by Ray up to
``--max-retries`` times; the retry removes the dead worker's temporary folder. A scene whose
folder exists is complete (the rename is its last step) and is skipped unless ``--overwrite``.

Ray is optional (``pip install -e ".[cluster]"``): ``--ray-address auto|HOST:PORT`` joins a
running cluster (whose nodes need this package installed); without it a local Ray is started in
this process with ``--workers`` CPUs, bound to 127.0.0.1, without a dashboard.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from nerfkit.config import config_field
from nerfkit.errors import UserError

__all__ = [
    "RAY_HINT",
    "MakeScenesConfig",
    "SceneJob",
    "make_scenes",
    "parse_manifest",
    "summary",
]

RAY_HINT = 'datagen make-scenes needs Ray: pip install -e ".[cluster]" (or pip install "ray>=2.10")'
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]*$")


@dataclass
class MakeScenesConfig:
    """Settings of ``datagen make-scenes``; every field is also a ``--flag``."""

    manifest: str = config_field(
        "",
        "JSON-lines file, one scene per line: name, mesh or preset, and any "
        "make-scene option by its field name (relative mesh paths: from the manifest's folder)",
    )
    out: str = config_field("out/scenes", "folder of the datasets: OUT/<name>/")
    ray_address: str = config_field(
        "",
        "join a running Ray cluster: auto or HOST:PORT; empty = start a local Ray in this process with --workers CPUs",
    )
    workers: int = config_field(0, "CPUs of the local Ray, one scene each (0 = all cores)")
    max_retries: int = config_field(3, "times Ray re-runs a scene whose worker process died (SIGKILL, lost node)")
    overwrite: bool = config_field(False, "redo scenes that are already complete")


@dataclass
class SceneJob:
    """One manifest line: its name, where it came from, and its config or its error."""

    name: str
    source: str
    config: object = None  # MakeSceneConfig
    error: str | None = None
    status: str = "pending"  # pending, ok, skipped, failed
    detail: str = ""


def parse_manifest(path: Path, out: Path, overwrite: bool) -> list[SceneJob]:
    """Read and check every line of the manifest; bad lines carry their one-line error.

    Parameters
    ----------
    path : Path
        The JSON-lines manifest.
    out : Path
        Parent folder of the datasets.
    overwrite : bool
        Passed to every scene (redo complete ones).

    Returns
    -------
    One :class:`SceneJob` per non-blank line, in order.
    """
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise UserError(f"{path}: manifest not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read the manifest ({e.__class__.__name__})") from None
    jobs: list[SceneJob] = []
    seen: set[str] = set()
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        job = SceneJob(name=f"line {lineno}", source=f"{path}:{lineno}")
        jobs.append(job)
        _read_line(job, line, Path(path), Path(out), overwrite, seen)
    return jobs


def _read_line(job: SceneJob, line: str, path: Path, out: Path, overwrite: bool, seen: set[str]) -> None:
    """Fill ``job`` from one manifest line: its name and config, or its one-line error."""
    from datagen.scene_config import WHERE_FIELDS, MakeSceneConfig, validate
    from datagen.settings import SettingError
    from nerfkit.config import config_from_dict

    source = job.source
    try:
        values = json.loads(line)
    except json.JSONDecodeError as e:
        job.error = f"{source}: not valid JSON ({e.msg} at column {e.colno})"
        return
    if not isinstance(values, dict):
        job.error = f"{source}: expected a JSON object, got {type(values).__name__}"
        return
    name = values.pop("name", None)
    if not isinstance(name, str) or not _NAME.match(name):
        job.error = f"{source}: name: expected a folder name (letters, digits, _.+-), got {name!r}"
        return
    job.name = name
    if name in seen:
        job.error = f"{source}: name: {name!r} appears on an earlier line"
        return
    seen.add(name)
    here = [k for k in values if k.replace("-", "_") in WHERE_FIELDS]
    if here:
        job.error = f"{source}: {here[0]}: set by make-scenes (OUT/<name>, --overwrite), not per line"
        return
    for key in ("mesh", "scene"):  # relative to the manifest
        if isinstance(values.get(key), str) and not Path(values[key]).is_absolute():
            values[key] = str((path.parent / values[key]).resolve())
    try:
        cfg = config_from_dict(MakeSceneConfig, values, source)
        cfg = dataclasses.replace(cfg, out=str(out.resolve() / name), overwrite=overwrite)
        validate(cfg)
    except SettingError as e:  # "val_views: must be ..." -> "SOURCE: val_views: must be ..."
        job.error = f"{source}: {e}"
        return
    except UserError as e:
        job.error = str(e) if str(e).startswith(source) else f"{source}: {e}"
        return
    for key in ("mesh", "scene"):
        if getattr(cfg, key) is not None and not Path(getattr(cfg, key)).is_file():
            job.error = f"{source}: {key}: {getattr(cfg, key)}: file not found"
            return
    job.config = cfg


def _make_one(cfg) -> dict:
    """The Ray task: one ``make-scene`` (atomic); returns its stats."""
    from datagen.make_scene import make_scene

    out = Path(cfg.out)
    if not cfg.overwrite and out.is_dir():  # an earlier attempt finished just before it died
        return {"views": 0, "render_s": 0.0, "total_s": 0.0, "already": True}
    stats: dict = {}
    make_scene(cfg, progress=False, stats=stats)
    return stats


def _import_ray():
    try:
        import ray
    except ImportError:
        raise UserError(RAY_HINT) from None
    return ray


def _start_ray(ray, cfg: MakeScenesConfig) -> bool:
    """Join ``--ray-address`` or start a local Ray; returns whether this call started it."""
    import logging

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if ray.is_initialized():
        return False
    common = dict(log_to_driver=False, logging_level=logging.WARNING, include_dashboard=False)
    tries = 1 if cfg.ray_address else 3  # a local raylet on a loaded machine can miss Ray's 30 s
    for attempt in range(tries):
        try:
            if cfg.ray_address:
                ray.init(address=cfg.ray_address, **common)
            else:
                ray.init(
                    num_cpus=cfg.workers or os.cpu_count() or 1,
                    _node_ip_address="127.0.0.1",
                    object_store_memory=128 * 2**20,
                    **common,
                )
            return True
        except Exception as e:  # noqa: BLE001 - any failure to join or start is one line
            ray.shutdown()
            if attempt + 1 < tries:
                continue
            where = f"--ray-address: {cfg.ray_address}" if cfg.ray_address else "local Ray"
            raise UserError(f"{where}: cannot start or join Ray ({' '.join(str(e).split())[:200]})") from None
    return True


def _task_error(ray, job: SceneJob, e: Exception) -> str:
    cause = getattr(e, "cause", None)
    if isinstance(e, ray.exceptions.RayTaskError) and isinstance(cause, UserError):
        return f"{job.source}: {' '.join(str(cause).split())}"
    if isinstance(e, ray.exceptions.RayTaskError) and cause is not None:
        return f"{job.source}: {cause.__class__.__name__}: {' '.join(str(cause).split())[:300]}"
    detail = " ".join(str(e).split())[:300] if str(e) else "task failed"
    return f"{job.source}: {e.__class__.__name__}: {detail}"


def make_scenes(cfg: MakeScenesConfig, progress: bool = True) -> list[SceneJob]:
    """Make every scene of the manifest as a Ray task; returns the jobs with their status.

    Scenes already complete are skipped (``overwrite`` redoes them); lines with errors fail
    alone. Ray is started (or joined) only when some scene has to be made; a Ray already
    initialised in this process is used as it is.

    Raises
    ------
    UserError
        No ``--manifest``, an unreadable manifest, bad ``--workers``/``--max-retries``, Ray not
        installed (with how to install it), or Ray that cannot start.
    """
    if not cfg.manifest:
        raise UserError("--manifest: required")
    if cfg.workers < 0:
        raise UserError(f"--workers: must be >= 0, got {cfg.workers}")
    if cfg.max_retries < 0:
        raise UserError(f"--max-retries: must be >= 0, got {cfg.max_retries}")
    ray = _import_ray()
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out: {out} exists and is not a folder")
    jobs = parse_manifest(Path(cfg.manifest), out, cfg.overwrite)
    todo = []
    for job in jobs:
        if job.error is not None:
            job.status = "failed"
        elif not cfg.overwrite and Path(job.config.out).is_dir():
            job.status, job.detail = "skipped", "complete (--overwrite to redo)"
        else:
            todo.append(job)
    if not todo:
        return jobs
    out.mkdir(parents=True, exist_ok=True)
    started = _start_ray(ray, cfg)
    try:
        _run_tasks(ray, cfg, todo, len(jobs), progress)
    finally:
        if started:
            ray.shutdown()
    return jobs


def _run_tasks(ray, cfg: MakeScenesConfig, todo: list[SceneJob], n_jobs: int, progress: bool) -> None:
    """One Ray task per job of ``todo``; each job's status and detail (or error) as it ends."""
    from tqdm import tqdm

    task = ray.remote(num_cpus=1, max_retries=cfg.max_retries)(_make_one)
    pending = {task.remote(job.config): job for job in todo}
    bar = tqdm(
        total=n_jobs,
        initial=n_jobs - len(todo),
        desc="scenes",
        unit="scene",
        file=sys.stderr,
        disable=not progress,
        dynamic_ncols=True,
    )
    with bar:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                job = pending.pop(ref)
                try:
                    stats = ray.get(ref)
                    job.status = "ok"
                    job.detail = (
                        "complete (finished by an earlier attempt)"
                        if stats.get("already")
                        else f"{stats['views']} views in {stats['total_s']:.1f} s"
                    )
                except Exception as e:  # noqa: BLE001 - a scene fails alone
                    job.status, job.error = "failed", _task_error(ray, job, e)
                bar.update(1)


def summary(jobs: list[SceneJob]) -> list[str]:
    """One line per scene: ``ok NAME: ...``, ``skipped NAME: ...`` or ``error: FILE:LINE (scene
    'NAME'): ...`` (the name where the line has a valid one)."""
    lines = []
    for job in jobs:
        if job.status == "failed":
            error = str(job.error)
            named = job.name != f"line {job.source.rsplit(':', 1)[-1]}"
            if named and error.startswith(job.source):
                error = f"{job.source} (scene {job.name!r}){error[len(job.source) :]}"
            lines.append(f"error: {error}")
        else:
            lines.append(f"{job.status} {job.name}: {job.detail}")
    return lines
