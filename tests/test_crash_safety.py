"""Crash safety and determinism of the real commands.

(a) ``nerf train`` killed with SIGKILL at random moments (checkpoint every step) always leaves a
    newest checkpoint that loads and a run that ``--resume`` finishes; stray files in
    ``checkpoints/`` (garbage under a checkpoint's name, a temp file, notes) are skipped.
(b) The same seed gives bit-identical losses and weights on CPU.
(c) Resumed equals uninterrupted, bit for bit.
(d) ``datagen make-scene`` killed (SIGKILL, SIGINT) leaves no ``--out``; a killed run's temporary
    folder is clearly named, never a dataset, and removed by the next run.
(e) A diverging run (``--lr 1e30``) stops with one ``error: step N: ...`` line and keeps the last
    good checkpoint intact.
"""

from __future__ import annotations

import hashlib
import json
import random
import signal
import time
import warnings
from pathlib import Path

import pytest
import torch
from _badinput_util import (
    TINY_TRAIN,
    assert_user_error,
    last_line,
    popen_cli,
    run_cli,
)

from nerf.train import checkpoint as ckpt


def _steps(run: Path) -> list[int]:
    return sorted(int(p.name[5:12]) for p in ckpt.list_checkpoints(run))


def _assert_every_checkpoint_loads(run: Path) -> int:
    """Every file under a checkpoint's name reads (atomic writes); returns the newest step."""
    names = ckpt.list_checkpoints(run)
    assert names, f"no checkpoint in {run}"
    for p in names:
        data = ckpt.read_checkpoint(p)  # raises on a truncated file
        assert data["step"] == int(p.name[5:12])
        assert {"model", "optimizer", "rng", "config", "scene"} <= set(data)
    found = ckpt.load_latest(run)
    assert found is not None
    run_obj = ckpt.load_run(run)  # builds the model and loads the state dict
    assert run_obj.step == found[1]["step"]
    return run_obj.step


def _wait_for(cond, timeout: float, what: str, proc=None):
    t0 = time.monotonic()
    while not cond():
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"process ended (rc {proc.returncode}) before {what}:\n{err[-3000:]}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _kill_loop(data: Path, run: Path, n_kills: int, seed: int) -> int:
    rng = random.Random(seed)
    long_run = [*TINY_TRAIN, "--iters", "100000", "--ckpt-every", "1", "--keep-ckpts", "2"]
    last = 0
    for k in range(n_kills):
        extra = ["--resume"] if k else []
        proc = popen_cli("nerf", "train", "--data", data, "--out", run, *long_run, *extra)
        try:
            # wait for a checkpoint newer than the last one, then kill at a random moment
            _wait_for(lambda last=last: _steps(run) and _steps(run)[-1] > last, 120, "a new checkpoint", proc)
            time.sleep(rng.uniform(0.0, 0.4))
            proc.send_signal(signal.SIGKILL)
        finally:
            proc.kill()
            _, err = proc.communicate(timeout=30)
        assert proc.returncode == -signal.SIGKILL, err[-3000:]
        if k:
            assert f"resuming from {run / 'checkpoints'}" in err, err[-3000:]
        step = _assert_every_checkpoint_loads(run)
        assert step > last
        last = step
    return last


def _finish_with_strays(data: Path, run: Path, last: int) -> None:
    d = ckpt.ckpt_dir(run)
    newest = ckpt.list_checkpoints(run)[0]
    (d / "ckpt_9999999.pt").write_bytes(bytes(random.Random(1).randrange(256) for _ in range(5000)))
    (d / "ckpt_0099999.pt").write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    (d / f".ckpt_{last + 1:07d}.pt.tmp12345").write_bytes(newest.read_bytes()[:1000])
    (d / "notes.txt").write_text("not a checkpoint\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        found = ckpt.load_latest(run)
    assert found is not None and found[1]["step"] == last
    skipped = " ".join(str(w.message) for w in caught)
    assert "ckpt_9999999.pt" in skipped and "ckpt_0099999.pt" in skipped
    target = last + 3
    p = run_cli(
        "nerf",
        "train",
        "--data",
        data,
        "--out",
        run,
        *TINY_TRAIN,
        "--resume",
        "--iters",
        target,
        "--ckpt-every",
        "1",
        "--keep-ckpts",
        "2",
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    assert "skipping" in p.stderr and "ckpt_9999999.pt" in p.stderr, p.stderr[-3000:]
    assert f"resuming from {newest}" in p.stderr, p.stderr[-3000:]
    assert f"trained {target} steps" in p.stdout
    found = ckpt.load_latest(run)
    assert found is not None and found[1]["step"] == target
    assert (d / "notes.txt").read_text() == "not a checkpoint\n"  # other files are left alone
    # files under a checkpoint's name newer than the run, and dead writers' temp files, are gone
    assert _steps(run) == [target - 1, target]
    assert not list(d.glob(".ckpt_*.tmp*"))


def test_kill9_during_checkpoints_fast(cli_dataset, tmp_path):
    run = tmp_path / "run"
    last = _kill_loop(cli_dataset, run, n_kills=2, seed=0)
    _finish_with_strays(cli_dataset, run, last)


@pytest.mark.stress
def test_kill9_during_checkpoints_many(cli_dataset, tmp_path):
    run = tmp_path / "run"
    last = _kill_loop(cli_dataset, run, n_kills=7, seed=1234)
    _finish_with_strays(cli_dataset, run, last)


# ----------------------------------------------------------------------------- determinism


def _tiny_cfg(data: Path, out: Path, **kw):
    from nerf.train.config import TrainConfig

    base = dict(
        data=str(data),
        out=str(out),
        iters=12,
        rays=256,
        n_coarse=16,
        n_fine=16,
        res_density=32,
        res_color=16,
        coarse_res_density=16,
        coarse_res_color=8,
        val_every=0,
        ckpt_every=6,
        threads=1,
        device="cpu",
        log_every=1,
        occ_every=4,
        occ_warmup=4,
    )  # the occupancy grid updates (and skips) in 12 steps
    base.update(kw)
    return TrainConfig(**base)


def _losses(run: Path) -> dict[int, float]:
    out = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if "loss" in rec:
            out[rec["step"]] = rec["loss"]
    return out


def _assert_same_tensors(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), what
    for k in a:
        if isinstance(a[k], torch.Tensor):
            assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), f"{what}: {k} differs"
        elif isinstance(a[k], dict):
            _assert_same_tensors(a[k], b[k], f"{what}.{k}")
        elif isinstance(a[k], list):
            assert len(a[k]) == len(b[k]), f"{what}.{k}"
            for i, (x, y) in enumerate(zip(a[k], b[k])):
                if isinstance(x, dict):
                    _assert_same_tensors(x, y, f"{what}.{k}[{i}]")
                else:
                    assert x == y, f"{what}.{k}[{i}]"
        else:
            assert a[k] == b[k], f"{what}: {k}"


def test_same_seed_same_losses_and_weights(cli_dataset, tmp_path):
    for name in ("a", "b"):
        _train_in_process(_tiny_cfg(cli_dataset, tmp_path / name))
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert len(la) == 12 and la == lb
    _, da = ckpt.load_latest(tmp_path / "a")
    _, db = ckpt.load_latest(tmp_path / "b")
    _assert_same_tensors(da["model"], db["model"], "model")
    _assert_same_tensors(da["optimizer"], db["optimizer"], "optimizer")
    # and a different seed does change them (the test can fail)
    _train_in_process(_tiny_cfg(cli_dataset, tmp_path / "c", seed=1))
    _, dc = ckpt.load_latest(tmp_path / "c")
    assert not torch.equal(da["model"]["fine.color_grid"], dc["model"]["fine.color_grid"])


def _train_in_process(cfg, **kw):
    from nerf.train import train

    n = torch.get_num_threads()
    try:
        return train(cfg, progress=False, **kw)
    finally:
        torch.set_num_threads(n)


def test_resumed_equals_uninterrupted(cli_dataset, tmp_path):
    """A runs 20 steps; B runs 10 and is resumed to 20 through the CLI: bit-identical. (With a
    fixed width schedule: by default the SDF's width follows the budget, which B's first 10
    steps saw as 10; a run killed and resumed on its own budget is the kill loop's test.)"""
    a, b = tmp_path / "a", tmp_path / "b"
    cfg = dict(ckpt_every=5, occ_every=4, occ_warmup=4, iters=20, sdf_width_steps=6)
    _train_in_process(_tiny_cfg(cli_dataset, a, **cfg))
    _train_in_process(_tiny_cfg(cli_dataset, b, **{**cfg, "iters": 10}))
    # the CLI resumes with the run's own config.json; only --iters changes
    p = run_cli("nerf", "train", "--data", cli_dataset, "--out", b, "--resume", "--iters", "20", "--no-progress")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resuming from" in p.stderr and "(step 10)" in p.stderr
    _, da = ckpt.load_latest(a)
    _, db = ckpt.load_latest(b)
    assert da["step"] == db["step"] == 20
    _assert_same_tensors(da["model"], db["model"], "model")
    _assert_same_tensors(da["optimizer"], db["optimizer"], "optimizer")
    la, lb = _losses(a), _losses(b)
    assert sorted(la) == list(range(1, 21))
    assert {s: lb[s] for s in range(11, 21)} == {s: la[s] for s in range(11, 21)}


def test_overwrite_does_not_keep_the_old_runs_checkpoints(cli_dataset, tmp_path):
    """``overwrite`` after a longer run: the newest checkpoint is the new run's, not the old."""
    run = tmp_path / "run"
    _train_in_process(_tiny_cfg(cli_dataset, run, iters=10, ckpt_every=5))
    assert _steps(run) == [5, 10]
    _train_in_process(_tiny_cfg(cli_dataset, run, iters=5, ckpt_every=5), overwrite=True)
    assert _steps(run) == [5]
    assert ckpt.load_run(run).step == 5


# ----------------------------------------------------------------------------- datagen killed

BIG_SCENE = [
    "make-scene",
    "--preset",
    "sphere",
    "--size",
    "96",
    "--views",
    "600",
    "--val-views",
    "0",
    "--test-views",
    "0",
    "--supersample",
    "2",
    "--quiet",
]


def _temps(parent: Path, name: str) -> list[Path]:
    return sorted(parent.glob(f".{name}.*"))


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_datagen_killed_leaves_no_output(sig, tmp_path):
    from datagen.dataset import DatasetError, load_dataset

    out = tmp_path / "scene"
    proc = popen_cli("datagen", *BIG_SCENE, "--out", out)
    try:
        # inside the render loop: the temporary folder has its first rendered view (not only the
        # split folders, made before the renderer starts); signalled at once, so the 600 views
        # cannot all be written first
        _wait_for(
            lambda: any(next(t.joinpath("train").glob("r_*.png"), None) for t in _temps(tmp_path, "scene")),
            120,
            "the temporary folder's first view",
            proc,
        )
        assert proc.poll() is None, "datagen finished before the signal: make BIG_SCENE bigger"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert not out.exists()
    temps = _temps(tmp_path, "scene")
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err
        assert last_line(err) == "error: interrupted" and "Traceback" not in err
        assert temps == []
    else:
        assert proc.returncode == -signal.SIGKILL
        # SIGKILL cannot be caught: the temporary folder stays, clearly named as temporary ...
        assert len(temps) == 1 and temps[0].name == f".scene.tmp-{proc.pid}", temps
        # ... and it is never mistaken for a dataset (no scene.json: written last)
        assert not (temps[0] / "scene.json").exists()
        with pytest.raises(DatasetError):
            load_dataset(tmp_path)
    # the next run on the same --out succeeds and removes the stale temporary folder
    p = run_cli(
        "datagen",
        "make-scene",
        "--preset",
        "sphere",
        "--size",
        "16",
        "--views",
        "2",
        "--val-views",
        "0",
        "--test-views",
        "0",
        "--supersample",
        "1",
        "--quiet",
        "--out",
        out,
    )
    assert p.returncode == 0, p.stderr
    assert load_dataset(out).kind == "nerfkit"
    assert _temps(tmp_path, "scene") == []
    assert sorted(x.name for x in tmp_path.iterdir()) == ["scene"]


# ----------------------------------------------------------------------------- divergence


def _sha(p: Path) -> str:
    return hashlib.sha1(p.read_bytes()).hexdigest()


def test_divergence_stops_with_one_line_and_keeps_the_checkpoint(cli_dataset, tmp_path):
    run = tmp_path / "run"
    _train_in_process(_tiny_cfg(cli_dataset, run, iters=5, ckpt_every=5))  # ckpt_0000005.pt
    good = ckpt.ckpt_dir(run) / "ckpt_0000005.pt"
    sha = _sha(good)
    p = run_cli(
        "nerf",
        "train",
        "--data",
        cli_dataset,
        "--out",
        run,
        *TINY_TRAIN,
        "--resume",
        "--iters",
        "50",
        "--ckpt-every",
        "10",
        "--lr",
        "1e30",
    )
    line = assert_user_error(p, "error: step ", "last good checkpoint", str(ckpt.ckpt_dir(run)))
    step = int(line.split("step ", 1)[1].split(":")[0])
    assert 5 < step < 10, line  # diverged before the next checkpoint
    assert _sha(good) == sha
    assert ckpt.list_checkpoints(run) == [good]
    assert ckpt.load_run(run).step == 5


@pytest.mark.stress
def test_divergence_does_not_leave_a_poisoned_newest_checkpoint(cli_dataset, tmp_path):
    run = tmp_path / "run"
    _train_in_process(_tiny_cfg(cli_dataset, run, iters=5, ckpt_every=5))
    p = run_cli(
        "nerf",
        "train",
        "--data",
        cli_dataset,
        "--out",
        run,
        *TINY_TRAIN,
        "--resume",
        "--iters",
        "50",
        "--ckpt-every",
        "1",
        "--lr",
        "1e30",
    )
    line = assert_user_error(p, "error: step ")
    step = int(line.split("step ", 1)[1].split(":")[0])
    # the newest checkpoint must be older than the parameters that gave a non-finite loss
    assert _steps(run)[-1] < step, (line, _steps(run))
