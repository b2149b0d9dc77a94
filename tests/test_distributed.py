"""``nerf train`` on several processes (gloo on CPU): two ranks against one, rank 0 alone writes,
resume across world sizes through the real ``torchrun`` command line.

Kept tiny (16x16 images, a few steps, one thread per rank) for 2 shared CPU cores.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _badinput_util import ROOT, TIMEOUT, env, run_cli

from nerf.train import distributed
from nerf.train.checkpoint import list_checkpoints, read_checkpoint

SCENE = [
    "--preset",
    "sphere",
    "--size",
    "16",
    "--views",
    "8",
    "--val-views",
    "1",
    "--test-views",
    "1",
    "--supersample",
    "1",
    "--quiet",
]
TINY = dict(
    iters=8,
    rays=128,
    n_coarse=8,
    n_fine=8,
    res_density=16,
    res_color=8,
    coarse_res_density=8,
    coarse_res_color=4,
    occ_res=8,
    occ_warmup=2,
    occ_every=2,
    val_every=4,
    val_views=1,
    ckpt_every=4,
    log_every=1,
    threads=1,
    device="cpu",
)
TINY_FLAGS = [a for k, v in TINY.items() for a in ("--" + k.replace("_", "-"), str(v))] + ["--no-progress"]


@pytest.fixture(scope="module")
def data16(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist") / "sphere16"
    p = run_cli("datagen", "make-scene", *SCENE, "--out", out)
    assert p.returncode == 0, p.stderr
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- the matched draw


def _patch_matched_draw(rank: int, world: int) -> None:
    """Make a 2-rank run draw what a 1-rank run draws (a test hook, outside the library).

    Every rank seeds its generator with ``--seed`` (one stream everywhere), draws the *global*
    batch and keeps its slice; the renderer's per-ray jitter is switched off (its draws are sized
    by the local batch and cannot be sliced). The background is fixed, so every other draw (the
    TV points, the occupancy jitter) is the same on every rank and in the 1-rank run.
    """
    import nerf.render.dense as dense
    import nerf.render.sparse as sparse
    import nerf.train.setup as setup

    distributed.rank_seed = lambda seed, rank, step=0: seed
    sample = setup.RaySource.sample

    def sliced(self, n_rays, generator):
        o, d, rgba = sample(self, n_rays * world, generator)
        sl = slice(rank * n_rays, (rank + 1) * n_rays)
        return o[sl], d[sl], rgba[sl]

    setup.RaySource.sample = sliced
    strat, pdf = dense.stratified_samples, dense.sample_pdf
    dense.stratified_samples = lambda *a, perturb=True, **k: strat(*a, perturb=False, **k)
    dense.sample_pdf = lambda *a, deterministic=False, **k: pdf(*a, deterministic=True, **k)
    march, edges = sparse.march_rays, sparse.sample_edges_packed
    sparse.march_rays = lambda *a, perturb=True, **k: march(*a, perturb=False, **k)
    sparse.sample_edges_packed = lambda *a, deterministic=False, **k: edges(*a, deterministic=True, **k)


def _forbid_writes_under(run: Path) -> None:
    """Any write into ``run`` from this process fails the test (ranks > 0 must write nothing)."""
    import nerf.train.loop as train_mod
    import nerf.train.setup as setup

    run = Path(run).resolve()

    def inside(p) -> bool:
        try:
            Path(p).resolve().relative_to(run)
            return True
        except ValueError:
            return False

    def guard(fn):
        def wrapped(self, *a, **k):
            assert not inside(self), f"rank > 0 wrote {self}"
            return fn(self, *a, **k)

        return wrapped

    for name in ("write_text", "write_bytes", "mkdir", "unlink", "touch"):
        setattr(pathlib.Path, name, guard(getattr(pathlib.Path, name)))
    real_open, real_rmtree = open, shutil.rmtree

    def guarded_open(file, mode="r", *a, **k):
        assert not (set(mode) & set("wax+") and inside(file)), f"rank > 0 opened {file} ({mode})"
        return real_open(file, mode, *a, **k)

    train_mod.open = guarded_open  # the module's global shadows the builtin
    shutil.rmtree = lambda p, *a, **k: (
        (_ for _ in ()).throw(AssertionError(f"rank > 0 removed {p}")) if inside(p) else real_rmtree(p, *a, **k)
    )

    def no_save(*a, **k):
        raise AssertionError("rank > 0 wrote a checkpoint")

    train_mod.save_checkpoint = no_save
    setup._write_png = no_save


def _rank_main(rank: int, world: int, port: int, cfg_kw: dict, out_dir: str) -> None:
    os.environ.update(
        RANK=str(rank),
        WORLD_SIZE=str(world),
        LOCAL_RANK=str(rank),
        LOCAL_WORLD_SIZE=str(world),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )
    from nerf.train import train
    from nerf.train.config import TrainConfig

    _patch_matched_draw(rank, world)
    if rank > 0:
        _forbid_writes_under(Path(cfg_kw["out"]))
    seen = {}
    res = train(
        TrainConfig(**cfg_kw),
        overwrite=True,
        progress=False,
        callback=lambda step, wall, model: seen.update(model=model),
    )
    torch.save(
        {"state": seen["model"].state_dict(), "step": res.step, "psnr": res.last_psnr}, Path(out_dir) / f"rank{rank}.pt"
    )
    distributed.cleanup()
    distributed.exit_now(0)  # as `nerf train` under torchrun: no teardown, where gloo can abort


@pytest.mark.parametrize("field", ["grid", "sdf"])
def test_two_ranks_match_one_rank_and_only_rank0_writes(field, data16, tmp_path):
    """K steps of batch B on 2 gloo ranks = K steps of batch B on 1 process (float tolerance).

    The SDF field's grids get a looser bound: Adam (eps 1e-15) turns a rounding-level gradient
    (NeuS's clamped interval thickness switching on or off) into a full step of either sign, so
    after 8 steps about 0.7% of the distance and colour vertices differ (at most 0.05 voxel and
    0.003 in the features, measured); the bound is 2% of the vertices, 0.1."""
    import torch.multiprocessing as mp

    # a fixed background: random background colours are drawn per rank from the local batch
    kw = dict(TINY, data=str(data16), random_background=False, field=field)
    one = tmp_path / "one"
    one.mkdir()
    mp.spawn(_rank_main, args=(1, _free_port(), dict(kw, out=str(tmp_path / "run1")), str(one)), nprocs=1)
    two = tmp_path / "two"
    two.mkdir()
    mp.spawn(_rank_main, args=(2, _free_port(), dict(kw, out=str(tmp_path / "run2")), str(two)), nprocs=2)

    ref = torch.load(one / "rank0.pt")
    r0, r1 = torch.load(two / "rank0.pt"), torch.load(two / "rank1.pt")
    assert ref["step"] == r0["step"] == r1["step"] == TINY["iters"]
    for k, v in ref["state"].items():
        # the ranks hold one model: bit-identical parameters, buffers and occupancy grid
        assert torch.equal(r0["state"][k], r1["state"][k]), k
        if v.is_floating_point():
            if field == "sdf" and k.startswith("fine.") and k.endswith("_grid"):  # see the docstring
                diff = (r0["state"][k] - v).abs()
                assert float((diff > 1e-4).float().mean()) < 0.02 and float(diff.max()) < 0.1, k
                continue
            torch.testing.assert_close(r0["state"][k], v, rtol=1e-4, atol=1e-5, equal_nan=True, msg=k)
        else:
            assert torch.equal(r0["state"][k], v), k
    m1 = [json.loads(ln) for ln in (tmp_path / "run1" / "metrics.jsonl").read_text().splitlines()]
    m2 = [json.loads(ln) for ln in (tmp_path / "run2" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in m1] == [m["step"] for m in m2]
    for a, b in zip(m1, m2):
        for key in ("loss", "psnr", "val_psnr"):
            if key in a:
                assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-5), (key, a, b)
    cfg2 = json.loads((tmp_path / "run2" / "config.json").read_text())
    assert cfg2["world_size"] == 2 and cfg2["backend"] == "gloo"
    assert "world_size" not in json.loads((tmp_path / "run1" / "config.json").read_text())


# ----------------------------------------------------------------------------- torchrun CLI


def _torchrun(n: int, *args) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        str(n),
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(_free_port()),
        "-m",
        "nerf",
        *map(str, args),
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, env=env(), cwd=ROOT)


def _metrics(run: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def test_torchrun_cli_resume_across_world_sizes(data16, tmp_path):
    run = tmp_path / "run"
    p = _torchrun(2, "train", "--data", data16, "--out", run, *TINY_FLAGS)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout.count("trained 8 steps") == 1, p.stdout  # rank 0 alone reports
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["world_size"], cfg["backend"], cfg["rays"]) == (2, "gloo", TINY["rays"])
    steps = [m["step"] for m in _metrics(run) if "loss" in m]
    assert steps == list(range(1, 9))  # one line per step: no second writer
    assert [c.name for c in list_checkpoints(run)] == ["ckpt_0000008.pt", "ckpt_0000004.pt"]
    assert len(read_checkpoint(list_checkpoints(run)[0])["rng_ranks"]) == 2
    assert not list((run / "checkpoints").glob(".*"))

    # 2 processes -> 1 process
    p = run_cli("nerf", "train", "--data", data16, "--out", run, "--resume", "--iters", "12", "--no-progress")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resuming from" in p.stderr and "step 8" in p.stderr
    assert "world_size" not in json.loads((run / "config.json").read_text())
    # 1 process -> 2 processes
    p = _torchrun(2, "train", "--data", data16, "--out", run, "--resume", "--iters", "16", "--no-progress")
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stderr.count("resuming from") == 1
    steps = [m["step"] for m in _metrics(run) if "loss" in m]
    assert steps == list(range(1, 17))
    assert read_checkpoint(list_checkpoints(run)[0])["step"] == 16
    assert json.loads((run / "config.json").read_text())["world_size"] == 2


def test_torchrun_minutes_stops_every_rank_at_the_same_step(data16, tmp_path):
    """Rank 0's clock decides; ranks that stopped at different steps would hang in a collective."""
    run = tmp_path / "run"
    p = _torchrun(
        2,
        "train",
        "--data",
        data16,
        "--out",
        run,
        *TINY_FLAGS,
        "--iters",
        "100000",
        "--minutes",
        "0.02",
        "--ckpt-every",
        "100000",
        "--val-every",
        "0",
    )
    assert p.returncode == 0, p.stderr[-3000:]
    last = _metrics(run)[-1]["step"]
    assert 0 < last < 100000
    assert list_checkpoints(run)[0].name == f"ckpt_{last:07d}.pt"


def test_torchrun_rays_must_divide(data16, tmp_path):
    p = _torchrun(2, "train", "--data", data16, "--out", tmp_path / "run", *TINY_FLAGS, "--rays", "127")
    assert p.returncode != 0
    assert "error: --rays: 127 does not divide among 2 processes" in p.stderr
    assert not (tmp_path / "run").exists()


def test_rank_seed_and_helpers_without_torchrun():
    assert distributed.rank_seed(7, 0) == 7
    seeds = {distributed.rank_seed(7, r) for r in range(8)}
    assert len(seeds) == 8 and all(0 <= s < 2**63 for s in seeds)
    assert distributed.rank_seed(7, 1, 100) != distributed.rank_seed(7, 1)
    assert distributed.world_size() == 1 and distributed.rank() == 0 and distributed.is_main()
    x = torch.arange(3.0)
    assert distributed.max_over_ranks(x) is x and distributed.mean_over_ranks(x) is x
    assert distributed.backend_for(torch.device("cpu")) == "gloo"
    assert distributed.backend_for(torch.device("cuda", 0)) == "nccl"
    assert distributed.rays_per_rank(4096, 1) == 4096


def test_exit_now_flushes_and_exits_with_its_code_past_atexit():
    """``exit_now``: what was printed (unflushed, to a pipe) arrives, the code is the exit status,
    and the interpreter's teardown (atexit, where gloo can abort) does not run."""
    code = (
        "import atexit; from nerf.train.distributed import exit_now; "
        "atexit.register(lambda: print('teardown')); print('done', end=''); exit_now(3)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env(), cwd=ROOT, timeout=60)
    assert p.returncode == 3 and p.stdout == "done", (p.returncode, p.stdout, p.stderr[-2000:])
