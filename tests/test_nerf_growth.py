"""Progressive grid growth (``TrainConfig.grow_steps``): the schedule, resampling that keeps the
field, loading a run saved after its grids grew, and the optimiser rebuilt with the MLP's state."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from nerf.config import TrainConfig
from nerf.fields import GridField
from nerf.model import NeRFModel, grid_resolutions

AABB = torch.tensor([[-1.0] * 3, [1.0] * 3])


def test_schedule_halves_once_per_step_ahead():
    cfg = TrainConfig(res_density=128, res_color=64, coarse_res_density=64, coarse_res_color=32, grow_steps=(100, 250))
    assert grid_resolutions(cfg, 0, coarse=False) == (32, 16)
    assert grid_resolutions(cfg, 99, coarse=False) == (32, 16)
    assert grid_resolutions(cfg, 100, coarse=False) == (64, 32)
    assert grid_resolutions(cfg, 250, coarse=False) == (128, 64)
    assert grid_resolutions(cfg, 10**6, coarse=True) == (64, 32)
    assert grid_resolutions(cfg, 0, coarse=True) == (16, 8)
    assert grid_resolutions(dataclasses.replace(cfg, grow_steps=()), 0, coarse=False) == (128, 64)
    assert grid_resolutions(dataclasses.replace(cfg, res_density=4, grow_steps=(1, 2, 3)), 0, coarse=False)[0] == 2


@pytest.mark.parametrize("act", ["softplus", "trunc_exp", "relu"])
def test_resample_keeps_the_density_at_the_old_vertices_and_the_colour(act):
    torch.manual_seed(0)
    f = GridField(AABB, res_density=9, res_color=5, color_channels=4, density_act=act)
    with torch.no_grad():
        f.density_grid.normal_(0.0, 2.0)
        f.color_grid.normal_()
    # the vertices of the 9^3 grid are vertices of the 17^3 grid (align_corners=True)
    i = torch.arange(9, dtype=torch.float32) / 8 * 2 - 1
    x = torch.stack(torch.meshgrid(i, i, i, indexing="ij"), -1).reshape(-1, 3)
    dirs = torch.nn.functional.normalize(torch.randn(len(x), 3), dim=-1)
    with torch.no_grad():
        sig0, rgb0 = f(x, dirs)
        y = torch.rand(2000, 3) * 2 - 1
    f.resample(17, 9)
    assert f.density_grid.shape[-1] == 17 and f.color_grid.shape[-1] == 9 and f.res_density == 17
    assert f.color_grid.is_contiguous(memory_format=torch.channels_last_3d)
    with torch.no_grad():
        sig1, rgb1 = f(x, dirs)
    torch.testing.assert_close(sig1, sig0, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(rgb1, rgb0, rtol=1e-5, atol=1e-6)
    assert bool(torch.isfinite(f.density_grid).all())
    # a smooth field also keeps its values between the old vertices, nearly (the activation of
    # an interpolation is not the interpolation of the activation)
    g = GridField(AABB, res_density=9, res_color=5, density_act=act)
    with torch.no_grad():
        zz, yy, xx = torch.meshgrid(i, i, i, indexing="ij")
        g.density_grid.copy_((1.5 * torch.sin(2 * xx) + yy - 0.5 * zz)[None, None])
        before = g.density(y)
        g.resample(17, 5)
        after = g.density(y)
    assert float((after - before).abs().mean()) < 0.02 * float(before.abs().mean())


@pytest.mark.parametrize("field", ["grid", "sdf"])
def test_model_loads_the_state_of_a_grown_run(field):
    cfg = TrainConfig(
        field=field, res_density=16, res_color=8, coarse_res_density=8, coarse_res_color=4, grow_steps=(5,)
    )
    grown = NeRFModel(cfg, AABB, 1.0, 5.0)
    for coarse, f in ((True, grown.coarse), (False, grown.fine)):
        f.resample(*grid_resolutions(cfg, 5, coarse))
    with torch.no_grad():
        grown.fine.density_grid.normal_()
    fresh = NeRFModel(cfg, AABB, 1.0, 5.0)
    assert fresh.fine.density_grid.shape[-1] == 8
    fresh.load_state_dict(grown.state_dict())
    assert fresh.fine.density_grid.shape[-1] == 16 and fresh.fine.res_density == 16
    assert torch.equal(fresh.fine.density_grid, grown.fine.density_grid)


@pytest.mark.parametrize("field", ["grid", "sdf"])
def test_growing_keeps_the_adam_state_of_the_mlp(field, tmp_path):
    from nerf.train import _Loop, grow_grids, make_optimizer

    cfg = TrainConfig(
        field=field, res_density=16, res_color=8, coarse_res_density=8, coarse_res_color=4, grow_steps=(1,)
    )
    model = NeRFModel(cfg, AABB, 1.0, 5.0)
    opt = make_optimizer(model, cfg)
    x = torch.rand(100, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(100, 3), dim=-1)
    sum(f(x, d)[1].sum() + f.density(x).sum() for f in (model.coarse, model.fine)).backward()
    opt.step()
    mlp = model.fine.color_mlp[0].weight
    state = opt.state[mlp]
    loop = _Loop(
        cfg, tmp_path, torch.device("cpu"), 1, 0, True, 16, None, model, opt, torch.Generator(), None, None, True, 1.0
    )
    grow_grids(loop, 1)
    assert model.fine.density_grid.shape[-1] == 16
    assert loop.opt is not opt and loop.opt.state[mlp] is state
    assert model.fine.density_grid not in loop.opt.state  # a fresh state for the new grid
    grid_params = {id(p) for g in loop.opt.param_groups for p in g["params"]}
    assert id(model.fine.density_grid) in grid_params and id(model.coarse.color_grid) in grid_params
