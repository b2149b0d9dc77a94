"""Faults where users lose work: a killed rank under torchrun, a write the disk refuses, and the
leftovers of a writer killed mid-replace.

- ``--resume auto`` starts a run or continues it; plain ``--resume`` needs a checkpoint.
- Two gloo ranks under ``torchrun --max-restarts 1``, rank 1 SIGKILLed after a checkpoint: torchrun
  restarts the group, every rank resumes from the newest checkpoint, the run finishes with every
  step logged once and parameters equal to an uninterrupted run's.
- A checkpoint, a dataset and a mesh whose write fails (``RLIMIT_FSIZE`` in the child, the way a
  full disk fails a write: ``EFBIG``): one ``error:`` line naming the file, the previous file in
  place, no temporary left.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _badinput_util import (
    ROOT,
    TIMEOUT,
    TINY_SCENE,
    TINY_TRAIN,
    assert_user_error,
    copy_tree,
    env,
    make_dataset,
    run_main,
    snapshot,
)
from test_distributed import TINY, _free_port

from nerf.train import checkpoint as ckpt
from nerfkit.atomic import replace_dir

# ----------------------------------------------------------------------------- --resume auto


def _steps_logged(run: Path) -> list[int]:
    return [json.loads(ln)["step"] for ln in (run / "metrics.jsonl").read_text().splitlines()]


def test_resume_auto_starts_then_continues_and_plain_resume_needs_a_checkpoint(cli_dataset, tmp_path):
    run = tmp_path / "run"
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", run, *TINY_TRAIN, "--resume")
    assert_user_error(p, str(run), "--resume: no checkpoint to resume from", "--resume auto")
    assert not run.exists()
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", run, *TINY_TRAIN, "--resume", "auto")
    assert p.returncode == 0, p.stderr
    assert "resuming" not in p.stderr and "trained 5 steps" in p.stdout
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", run, "--resume", "auto", "--iters", "8")
    assert p.returncode == 0, p.stderr
    assert "resuming from" in p.stderr and "(step 5)" in p.stderr
    assert ckpt.load_latest(run)[1]["step"] == 8
    assert _steps_logged(run) == list(range(1, 9))
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", run, "--resume", "sometimes")
    assert_user_error(p, "--resume", "invalid choice")


def test_resume_auto_restarts_a_run_killed_before_its_first_checkpoint(cli_dataset, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}\n")  # what a run killed before its first checkpoint leaves
    (run / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", run, *TINY_TRAIN, "--resume", "auto")
    assert p.returncode == 0, p.stderr
    assert _steps_logged(run) == [1, 2, 3, 4, 5]
    # a folder that is not a run is not taken over
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine\n")
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", other, *TINY_TRAIN, "--resume", "auto")
    assert_user_error(p, str(other), "not empty")
    assert sorted(x.name for x in other.iterdir()) == ["notes.txt"]


def test_resume_drops_the_lines_logged_after_the_checkpoint(cli_dataset, tmp_path):
    """The attempt that was killed logged steps past its last checkpoint; the resumed one logs
    them again: each step must appear once (and a torn last line goes)."""
    run = tmp_path / "run"
    assert run_main("nerf", "train", "--data", cli_dataset, "--out", run, *TINY_TRAIN).returncode == 0
    with open(run / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 6, "loss": 0.5}\n{"step": 7, "loss": 0.4}\n{"step": 8, "lo')
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", run, "--resume", "--iters", "7")
    assert p.returncode == 0, p.stderr
    assert _steps_logged(run) == [1, 2, 3, 4, 5, 6, 7]


def test_a_multi_process_runs_config_json_loads_as_config(cli_dataset, tmp_path):
    src = tmp_path / "src"
    assert run_main("nerf", "train", "--data", cli_dataset, "--out", src, *TINY_TRAIN).returncode == 0
    saved = json.loads((src / "config.json").read_text())
    saved.update(world_size=2, backend="gloo")  # what config.json records under torchrun
    cfg_file = tmp_path / "config.json"
    cfg_file.write_text(json.dumps(saved))
    p = run_main("nerf", "train", "--config", cfg_file, "--out", tmp_path / "again", "--iters", "2")
    assert p.returncode == 0, p.stderr
    again = json.loads((tmp_path / "again" / "config.json").read_text())
    assert again["iters"] == 2 and again["res_density"] == saved["res_density"]
    assert "world_size" not in again


# ----------------------------------------------------------------------------- torchrun restarts

# test_distributed's tiny torchrun run, longer, with a checkpoint every 10 steps
ELASTIC = dict(TINY, iters=40, val_every=0, ckpt_every=10)
ELASTIC_FLAGS = [a for k, v in ELASTIC.items() for a in ("--" + k.replace("_", "-"), str(v))] + ["--no-progress"]


def _elastic_cmd(data: Path, run: Path, rdzv: str) -> list[str]:
    port = str(_free_port())
    where = (
        ["--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{port}"]
        if rdzv == "c10d"
        else ["--master_addr", "127.0.0.1", "--master_port", port]
    )
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--max-restarts",
        "1",
        *where,
        "-m",
        "nerf",
        "train",
        "--data",
        str(data),
        "--out",
        str(run),
        "--resume",
        "auto",
        *ELASTIC_FLAGS,
    ]


def _worker_pid(parent: int, rank: int) -> int | None:
    """The PID of torchrun's worker of ``rank`` (a child of ``parent`` with ``RANK=rank``)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            environ = (d / "environ").read_bytes().split(b"\0") if ppid == parent else []
        except (OSError, ValueError, IndexError):
            continue
        if f"RANK={rank}".encode() in environ:
            return int(d.name)
    return None


def _final_state(run: Path) -> dict:
    data = ckpt.read_checkpoint(ckpt.list_checkpoints(run)[0])
    return {"step": data["step"], "model": data["model"]}


@pytest.fixture(scope="module")
def data16(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("elastic") / "sphere16", "--size", "16")  # the last --size wins


@pytest.mark.stress
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds torchrun's workers through /proc")
@pytest.mark.parametrize("rdzv", ["static", "c10d"])
def test_torchrun_restarts_a_killed_rank_and_the_run_finishes(data16, tmp_path, rdzv):
    """Rank 1 is SIGKILLed once the step-10 checkpoint exists. The restarted group resumes from
    the newest complete checkpoint (10, or 20 if rank 0 wrote it before torchrun stopped it) and
    finishes all 40 steps. Tolerance: none. The checkpoint holds every rank's random streams, the
    gloo all-reduce of two ranks sums in a fixed order, and the steps after the checkpoint are
    redone from the same state, so the final parameters are bit-identical to a run that was never
    interrupted."""
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        _elastic_cmd(data16, killed, rdzv),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
        cwd=ROOT,
    )
    try:
        t0 = time.monotonic()
        while not (killed / "checkpoints" / "ckpt_0000010.pt").exists():
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() - t0 < TIMEOUT, "no checkpoint"
            time.sleep(0.01)
        pid = _worker_pid(proc.pid, 1)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=TIMEOUT)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-4000:]
    assert "torchrun restart 1: resuming from" in err, err[-4000:]
    assert out.count("trained 40 steps") == 1, out
    assert _steps_logged(killed) == list(range(1, 41))  # every step once: no second writer, no repeats
    assert not list((killed / "checkpoints").glob(".*"))

    whole = tmp_path / "whole"
    p = subprocess.run(
        _elastic_cmd(data16, whole, rdzv), capture_output=True, text=True, env=env(), cwd=ROOT, timeout=TIMEOUT
    )
    assert p.returncode == 0, p.stderr[-4000:]
    a, b = _final_state(killed), _final_state(whole)
    assert a["step"] == b["step"] == 40
    assert a["model"].keys() == b["model"].keys()
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k


# ----------------------------------------------------------------------------- disk faults


def _limited(max_bytes: int):
    """preexec_fn: files of this child may not grow past ``max_bytes`` (writes then fail with
    EFBIG, as on a full disk; SIGXFSZ, which would kill the child instead, is ignored)."""

    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))

    return apply


def _run_limited(max_bytes: int, module: str, *args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        env=env(),
        cwd=ROOT,
        preexec_fn=_limited(max_bytes),
    )


def _files(root: Path) -> dict:
    """:func:`snapshot` without the folder's own mtime (a temporary made and removed in it
    changes that, and nothing else)."""
    return {k: v for k, v in snapshot(root).items() if k != "."}


def _sha(p: Path) -> str:
    return hashlib.sha1(p.read_bytes()).hexdigest()


def test_a_checkpoint_that_cannot_be_written_stops_training_and_keeps_the_previous(cli_dataset, tmp_path):
    run = tmp_path / "run"
    assert run_main("nerf", "train", "--data", cli_dataset, "--out", run, *TINY_TRAIN).returncode == 0
    good = ckpt.ckpt_dir(run) / "ckpt_0000005.pt"
    sha = _sha(good)
    resume = ("train", "--data", cli_dataset, "--out", run, "--resume", "--iters", "10")
    p = _run_limited(good.stat().st_size // 2, "nerf", *resume)
    line = assert_user_error(p, str(ckpt.ckpt_dir(run) / "ckpt_0000010.pt"), "cannot write checkpoint", "too large")
    assert f"the previous checkpoint {good} is kept" in line
    assert "training stopped" in line
    assert ckpt.list_checkpoints(run) == [good] and _sha(good) == sha
    assert sorted(x.name for x in ckpt.ckpt_dir(run).iterdir()) == [good.name]  # no temporary
    assert ckpt.load_run(run).step == 5


def test_a_dataset_that_cannot_be_written_leaves_the_previous_one(cli_dataset, tmp_path):
    ds = copy_tree(cli_dataset, tmp_path / "ds")
    before = _files(tmp_path)
    p = _run_limited(4096, "datagen", "make-scene", *TINY_SCENE, "--seed", "7", "--out", ds, "--overwrite", "true")
    assert_user_error(p, "--out: cannot write", "mesh.ply", "too large")
    assert _files(tmp_path) == before  # the old dataset, and no temporary beside it


def test_a_mesh_that_cannot_be_written_leaves_the_previous_one(cli_run, tmp_path):
    out = tmp_path / "mesh.ply"
    args = ("mesh", "--run", cli_run, "--out", out, "--res", "16", "--method", "mc")
    assert run_main("eval", *args).returncode == 0
    before = _files(tmp_path)
    p = _run_limited(out.stat().st_size // 2, "eval", *args, "--res", "24")
    assert_user_error(p, str(out), "cannot write", "too large")
    assert _files(tmp_path) == before


def test_replace_dir_never_leaves_the_target_missing(tmp_path, monkeypatch):
    """Where the system swaps two folders atomically, ``out`` is complete at every moment: the
    only step left after the swap removes the old dataset from the temporary's name (which a
    later run clears as a dead writer's leftover)."""
    out, tmp = tmp_path / "out", tmp_path / ".out.tmp-1"
    out.mkdir()
    (out / "a").write_text("old")
    tmp.mkdir()
    (tmp / "a").write_text("new")
    seen = []
    import shutil

    real = shutil.rmtree

    def spy(path, *a, **kw):
        seen.append((Path(path).name, (out / "a").read_text()))
        return real(path, *a, **kw)

    monkeypatch.setattr(shutil, "rmtree", spy)
    replace_dir(tmp, out, overwrite=True)
    assert (out / "a").read_text() == "new" and not tmp.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out"]
    if sys.platform.startswith("linux"):
        assert seen == [(".out.tmp-1", "new")]  # the swap happened before anything was removed


def test_make_scenes_summary_names_the_failed_scene():
    from datagen.make_scenes import SceneJob, summary

    jobs = [
        SceneJob(name="teapot", source="m.jsonl:2", error="m.jsonl:2: views: must be positive, got 0", status="failed"),
        SceneJob(name="line 3", source="m.jsonl:3", error="m.jsonl:3: not valid JSON", status="failed"),
        SceneJob(name="cup", source="m.jsonl:4", status="ok", detail="8 views"),
    ]
    assert summary(jobs) == [
        "error: m.jsonl:2 (scene 'teapot'): views: must be positive, got 0",
        "error: m.jsonl:3: not valid JSON",
        "ok cup: 8 views",
    ]


def test_a_scene_box_no_grid_can_cover_is_refused_by_name(cli_dataset, tmp_path):
    from _badinput_util import edit_json

    ds = copy_tree(cli_dataset, tmp_path / "ds")

    def huge(meta):
        meta["aabb"][0][0] *= 1e12
        meta["aabb"][0][1] *= 1e12

    edit_json(ds / "transforms_train.json", huge)
    before = snapshot(tmp_path)
    p = run_main("nerf", "train", "--data", ds, "--out", tmp_path / "run", *TINY_TRAIN)
    assert_user_error(p, str(ds / "transforms_train.json"), "aabb:", "no grid can cover it")
    assert snapshot(tmp_path) == before
