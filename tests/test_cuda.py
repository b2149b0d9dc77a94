"""The renderer and the training loop on CUDA: finite, and equal to the CPU within tolerance.

Marked ``cuda``; every test skips without a CUDA device (``bench/gpu_check.sh`` runs them on a
machine with an NVIDIA GPU).
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys

import pytest
import torch
from _badinput_util import ROOT, TIMEOUT, env, run_cli
from _render_reference import render_rays

from nerf.fields.model import NeRFModel
from nerf.train.config import TrainConfig
from nerf.train.resolution import fixed_resolutions

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (bench/gpu_check.sh runs these on a GPU)"),
]

TINY = dict(
    rays=256,
    n_coarse=16,
    n_fine=16,
    res_density=32,
    res_color=16,
    coarse_res_density=16,
    coarse_res_color=8,
    occ_res=16,
    val_every=0,
    ckpt_every=10**6,
    threads=1,
)
AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def _rays(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 3.0
    target = torch.rand(n, 3, generator=g) * 1.2 - 0.6
    return o, target - o


def _models(field: str = "grid"):
    kw = dict(TINY, field=field)
    if field == "mlp":
        kw.update(n_layers=2, hidden=32, hidden_dir=16, skips=(), n_harmonic_xyz=4, n_harmonic_dir=2)
    cfg = TrainConfig(**kw)
    torch.manual_seed(0)
    cpu = NeRFModel(fixed_resolutions(cfg, 128), AABB, 1.0, 5.0)
    with torch.no_grad():  # a field that is not empty: densities and colours vary in space
        for p in cpu.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    gpu = NeRFModel(fixed_resolutions(cfg, 128), AABB, 1.0, 5.0).cuda()
    gpu.load_state_dict(cpu.state_dict())
    return cfg, cpu, gpu


@pytest.mark.parametrize("field", ["grid", "mlp"])
def test_render_rays_cuda_matches_cpu(field):
    cfg, cpu, gpu = _models(field)
    o, d = _rays(512)
    bg = torch.ones(3)
    with torch.no_grad():
        a = render_rays(cpu, o, d, cfg, False, bg)
        b = render_rays(gpu, o.cuda(), d.cuda(), cfg, False, bg.cuda())
    for k in ("rgb", "depth", "opacity", "rgb_coarse"):
        assert b[k].is_cuda and torch.isfinite(b[k]).all(), k
        torch.testing.assert_close(b[k].cpu(), a[k], rtol=1e-3, atol=1e-4, msg=k)


def test_train_step_gradients_cuda_match_cpu():
    cfg, cpu, gpu = _models("grid")
    o, d = _rays(256, seed=1)
    target = torch.rand(256, 3, generator=torch.Generator().manual_seed(2))
    grads = []
    for model, dev in ((cpu, "cpu"), (gpu, "cuda")):
        out = render_rays(model, o.to(dev), d.to(dev), cfg, False, torch.ones(3, device=dev))
        t = target.to(dev)
        loss = torch.mean((out["rgb"] - t) ** 2) + torch.mean((out["rgb_coarse"] - t) ** 2)
        loss.backward()
        grads.append({n: p.grad.detach().cpu() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and grads[0]
    for n in grads[0]:
        assert torch.isfinite(grads[1][n]).all(), n
        scale = float(grads[0][n].abs().max()) or 1.0
        torch.testing.assert_close(grads[1][n], grads[0][n], rtol=1e-3, atol=1e-4 * scale, msg=n)


@pytest.fixture(scope="module")
def data16(tmp_path_factory):
    out = tmp_path_factory.mktemp("cuda") / "sphere16"
    p = run_cli(
        "datagen",
        "make-scene",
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
        "--out",
        out,
    )
    assert p.returncode == 0, p.stderr
    return out


def test_training_on_cuda_is_finite_and_stays_on_the_gpu(data16, tmp_path):
    from nerf.train import train
    from nerf.train.checkpoint import load_run

    seen = []

    def check(step, wall, model):
        seen.append(all(p.is_cuda for p in model.parameters()) and model.occupancy.density.is_cuda)

    cfg = TrainConfig(
        **dict(TINY, iters=40, occ_warmup=8, occ_every=8, log_every=10, device="cuda"),
        data=str(data16),
        out=str(tmp_path / "run"),
    )
    res = train(cfg, overwrite=True, progress=False, callback=check)
    assert res.step == 40 and math.isfinite(res.last_psnr) and all(seen)
    r = load_run(tmp_path / "run", device="cuda")
    assert int(r.model.occupancy.n_updates) > 0


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two GPUs")
def test_torchrun_two_gpus_nccl(data16, tmp_path):
    import json

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(port),
        "-m",
        "nerf",
        "train",
        "--data",
        str(data16),
        "--out",
        str(run),
        "--device",
        "cuda",
        "--iters",
        "20",
        "--rays",
        "256",
        "--val-every",
        "0",
        "--no-progress",
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, env=env(), cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["world_size"], cfg["backend"]) == (2, "nccl")
