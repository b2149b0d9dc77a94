"""``nerf.train.config``: the learning-rate schedule, the presets, and building a config from a dict.

The ``vanilla`` preset is checked against PyTorch3D's NeRF project, ``configs/lego.yaml`` (and the
defaults of its ``NeuralRadianceField``): 8 x 256 trunk, the embedding appended again before layer 5,
10 / 4 harmonic functions, a 128-wide colour head, 64 + 64 samples, 1024 rays, ReLU density,
Adam at lr 5e-4 decayed by 0.1 over 5000 epochs (an epoch = one step per training image),
20000 steps.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from nerf.fields.encoding import harmonic_dim
from nerf.fields.model import NeRFModel
from nerf.render.options import RENDER_KEYS, RenderOptions
from nerf.train.checkpoint import config_from_dict, config_to_dict
from nerf.train.config import (
    DEFAULT_ITERS,
    PRESETS,
    TrainConfig,
    budget_fraction,
    lr_at,
    preset_config,
    resolve_field,
    semi_transparent_share,
)
from nerf.train.resolution import fixed_resolutions
from nerfkit.errors import UserError

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])

# ----------------------------------------------------------------------------- lr schedule


@pytest.mark.parametrize("lr, lr_final, steps", [(1e-3, 1e-4, 3000), (5e-4, 5e-5, 5000), (2e-2, 1e-3, 7)])
def test_lr_at_is_a_pure_exponential(lr, lr_final, steps):
    cfg = TrainConfig(lr=lr, lr_final=lr_final, lr_decay_steps=steps)
    assert lr_at(cfg, 0) == pytest.approx(lr, rel=1e-12)
    assert lr_at(cfg, steps) == pytest.approx(lr_final, rel=1e-12)
    # geometric mean half-way (an exponential, not a linear or step schedule)
    assert lr_at(cfg, steps / 2) == pytest.approx(math.sqrt(lr * lr_final), rel=1e-12)
    # it keeps decaying past lr_decay_steps at the same rate
    assert lr_at(cfg, 2 * steps) == pytest.approx(lr_final**2 / lr, rel=1e-12)
    # constant ratio between equally spaced steps, and a pure function of the step (no state)
    ratios = [lr_at(cfg, s + 1) / lr_at(cfg, s) for s in range(0, 3 * steps, max(1, steps // 5))]
    assert max(ratios) == pytest.approx(min(ratios), rel=1e-9)
    assert ratios[0] < 1.0
    assert [lr_at(cfg, s) for s in (5, 0, 5)] == [lr_at(cfg, 5), lr, lr_at(cfg, 5)]


def test_lr_at_default_schedule_values():
    cfg = TrainConfig()
    assert (cfg.lr, cfg.lr_final, cfg.lr_decay_steps) == (1e-3, 1e-4, 3000)
    assert lr_at(cfg, 1500) == pytest.approx(1e-3 * 0.1**0.5, rel=1e-12)
    # left to the budget without --iters or --minutes: DEFAULT_ITERS steps, the same schedule
    budget = TrainConfig(lr_decay_steps=0)
    assert DEFAULT_ITERS == 3000
    assert [lr_at(budget, s) for s in (0, 1500, 3000)] == pytest.approx([lr_at(cfg, s) for s in (0, 1500, 3000)])


@pytest.mark.parametrize(
    "iters, minutes, step, wall, expected",
    [
        (0, 0.0, 750, 99.0, 0.25),  # neither: DEFAULT_ITERS steps; the clock is not read
        (200, 0.0, 50, 1e6, 0.25),  # --iters: the steps only
        (0, 2.0, 10**6, 30.0, 0.25),  # --minutes: the clock only (no step limit)
        (100, 1.0, 10, 45.0, 0.75),  # both: the nearer end
        (100, 1.0, 90, 6.0, 0.9),
        (100, 0.0, 250, 0.0, 1.0),  # clipped to [0, 1]
        (0, 0.0, 0, 0.0, 0.0),
    ],
)
def test_budget_fraction(iters, minutes, step, wall, expected):
    cfg = TrainConfig(iters=iters, minutes=minutes)
    assert budget_fraction(cfg, step, wall) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("iters", [7, 60, 3000, 20000])
def test_lr_left_to_the_budget_reaches_lr_final_at_its_end(iters):
    cfg = TrainConfig(iters=iters, lr_decay_steps=0)
    lrs = [lr_at(cfg, s) for s in range(0, iters + 1, max(1, iters // 50))]
    assert lrs[0] == pytest.approx(cfg.lr, rel=1e-12)
    assert lr_at(cfg, iters) == pytest.approx(cfg.lr_final, rel=1e-12)
    half = iters // 2  # an exponential in the budget's fraction
    assert lr_at(cfg, half) == pytest.approx(cfg.lr * 0.1 ** (half / iters), rel=1e-12)
    assert all(b < a for a, b in zip(lrs, lrs[1:]))
    # the clock's fraction, when given, decides (--minutes): half-way by the clock at step 0
    timed = TrainConfig(minutes=1.0, lr_decay_steps=0)
    assert lr_at(timed, 0, fraction=budget_fraction(timed, 0, 30.0)) == pytest.approx(math.sqrt(1e-3 * 1e-4))
    # a fixed lr_decay_steps ignores the budget, as before
    fixed = TrainConfig(iters=iters, lr_decay_steps=3000)
    assert lr_at(fixed, 1500, fraction=1.0) == pytest.approx(1e-3 * 0.1**0.5, rel=1e-12)


# ----------------------------------------------------------------------------- presets


def test_preset_field_lists_every_preset():
    choices = next(f for f in dataclasses.fields(TrainConfig) if f.name == "preset").metadata["choices"]
    assert set(choices) == set(PRESETS)
    assert TrainConfig().preset == "default" and PRESETS["default"] == {}


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds(name):
    cfg = preset_config(name)
    assert isinstance(cfg, TrainConfig)
    assert cfg.preset == name
    for key, val in PRESETS[name].items():
        assert getattr(cfg.render if key in RENDER_KEYS else cfg, key) == val, key
    # the fields the preset does not name keep their defaults
    default = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        if f.name not in PRESETS[name] and f.name not in ("preset", "render"):
            assert getattr(cfg, f.name) == getattr(default, f.name), f.name
    for f in dataclasses.fields(RenderOptions):
        if f.name not in PRESETS[name]:
            assert getattr(cfg.render, f.name) == getattr(default.render, f.name), f.name
    # round trip through the run's config.json form
    assert config_from_dict(config_to_dict(cfg), "config.json") == cfg
    # the model builds and gives finite, non-negative densities and colours in [0, 1]
    torch.manual_seed(0)
    cfg, _ = resolve_field(cfg, has_alpha=True)  # "auto": what a dataset with alpha makes of it
    if cfg.field in ("grid", "sdf"):  # keep the dense grids small; the preset's other settings are used
        cfg = dataclasses.replace(cfg, res_density=16, res_color=8, coarse_res_density=8, coarse_res_color=8)
    model = NeRFModel(fixed_resolutions(cfg, 128), AABB, 0.5, 4.0)
    assert (model.occupancy is not None) == cfg.occupancy
    x = torch.rand(64, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    with torch.no_grad():
        for field in (model.coarse, model.fine):
            sigma, rgb = field(x, d)
            assert sigma.shape == (64,) and rgb.shape == (64, 3)
            assert torch.isfinite(sigma).all() and (sigma >= 0).all()
            assert ((rgb >= 0) & (rgb <= 1)).all()


def _pytorch3d_lrs(n_images: int, n_steps: int) -> list[float]:
    """The learning rate of every step of PyTorch3D's NeRF project (``projects/nerf/train_nerf.py``
    with ``configs/lego.yaml``): ``LambdaLR`` with ``lr_lambda(epoch) = gamma ** (epoch /
    lr_scheduler_step_size)``, stepped once at the end of each epoch, an epoch being one step per
    training image (its train loader yields one image per step)."""
    gamma, step_size, lr = 0.1, 5000, 5e-4  # optimizer: lr, lr_scheduler_gamma, lr_scheduler_step_size
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([p], lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda epoch: gamma ** (epoch / step_size))
    lrs = []
    for step in range(n_steps):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()  # (the scheduler warns if it steps before the optimiser)
        if (step + 1) % n_images == 0:
            sched.step()
    return lrs


@pytest.mark.parametrize("n_images", [100, 7])
def test_vanilla_lr_schedule_is_pytorch3ds(n_images):
    """The preset decays per epoch as PyTorch3D does, not per step (100x too fast on lego)."""
    cfg = preset_config("vanilla")
    n = 3 * n_images + 5
    ours = [lr_at(cfg, s, n_images) for s in range(n)]
    assert ours == pytest.approx(_pytorch3d_lrs(n_images, n), rel=1e-9)
    # far into the run: after 5000 epochs the rate has fallen by exactly gamma
    assert lr_at(cfg, 5000 * n_images, n_images) == pytest.approx(5e-5, rel=1e-12)
    assert lr_at(cfg, 5000 * n_images - 1, n_images) > 5e-5
    # the default preset counts steps
    assert lr_at(TrainConfig(), 3000, 100) == pytest.approx(TrainConfig().lr_final, rel=1e-12)


def test_vanilla_matches_pytorch3d_lego():
    cfg = preset_config("vanilla")
    assert cfg.field == "mlp"
    assert (cfg.n_layers, cfg.hidden, cfg.hidden_dir) == (8, 256, 128)
    assert tuple(cfg.skips) == (5,)
    assert (cfg.n_harmonic_xyz, cfg.n_harmonic_dir) == (10, 4)
    assert (cfg.render.n_coarse, cfg.render.n_fine) == (64, 64)
    assert cfg.rays == 1024
    assert cfg.density_act == "relu"
    assert cfg.lr == 5e-4
    # lr_scheduler_gamma 0.1 every lr_scheduler_step_size 5000 (PyTorch3D decays exponentially
    # per epoch as gamma ** (epoch / step_size))
    assert cfg.lr_final == pytest.approx(5e-5) and cfg.lr_decay_steps == 5000 and cfg.lr_decay_unit == "epoch"
    assert cfg.iters == 20000
    # no acceleration tricks: the plain NeRF renderer
    assert not cfg.occupancy and cfg.render.early_stop == 0.0 and cfg.render.color_min_weight == 0.0
    assert cfg.tv_weight == 0.0
    assert cfg.view_dependent

    # the network has PyTorch3D's layer shapes: 63-dim position embedding (10 harmonics, input
    # appended), 27-dim direction embedding, the embedding concatenated before layer 5
    model = NeRFModel(fixed_resolutions(cfg, 128), AABB, 2.0, 6.0)
    f = model.fine
    d_xyz, d_dir = harmonic_dim(3, 10), harmonic_dim(3, 4)
    assert (d_xyz, d_dir) == (63, 27)
    assert len(f.layers) == 8
    shapes = [tuple(layer.weight.shape) for layer in f.layers]
    assert shapes == [(256, 63)] + [(256, 256)] * 4 + [(256, 256 + 63)] + [(256, 256)] * 2
    assert tuple(f.density_head.weight.shape) == (1, 256)
    assert tuple(f.feature.weight.shape) == (256, 256)
    assert tuple(f.color_head[0].weight.shape) == (128, 256 + 27)
    assert tuple(f.color_head[-1].weight.shape) == (3, 128)
    # coarse and fine are two separate networks of the same size
    n = sum(p.numel() for p in f.parameters())
    assert n == sum(p.numel() for p in model.coarse.parameters())
    assert model.coarse.layers[0].weight.data_ptr() != f.layers[0].weight.data_ptr()


def test_unknown_preset_raises_user_error():
    with pytest.raises(UserError) as e:
        preset_config("lego-turbo")
    msg = str(e.value)
    assert "lego-turbo" in msg
    for name in PRESETS:
        assert name in msg


# ----------------------------------------------------------------------------- config from a dict


def test_config_from_dict_accepts_good_values():
    cfg = config_from_dict(
        {
            "iters": 7,
            "lr": 1,
            "skips": [1, 3],
            "view_dependent": False,
            "field": "mlp",
            "minutes": 0.5,
            "lr-final": 1e-5,
        },
        "cfg.json",
    )
    assert cfg.iters == 7
    assert cfg.lr == 1.0 and isinstance(cfg.lr, float)  # an int is a valid float
    assert cfg.skips == (1, 3)
    assert cfg.view_dependent is False
    assert cfg.field == "mlp" and cfg.minutes == 0.5 and cfg.lr_final == 1e-5
    assert cfg.rays == TrainConfig().rays  # untouched fields keep their defaults


def test_config_from_dict_rejects_unknown_keys():
    with pytest.raises(UserError) as e:
        config_from_dict({"iters": 5, "learning_rate": 1e-3}, "cfg.json")
    assert "cfg.json" in str(e.value) and "learning_rate" in str(e.value)


@pytest.mark.parametrize(
    "key, value",
    [
        ("iters", "10"),
        ("iters", 1.5),
        ("iters", None),
        ("lr", "fast"),
        ("lr", True),
        ("field", 3),
        ("data", ["a"]),
        ("view_dependent", "maybe"),
        ("view_dependent", 2),
        pytest.param("iters", True),
        pytest.param("skips", 5),
        pytest.param("skips", "5"),
        pytest.param("skips", ["a"]),
    ],
)
def test_config_from_dict_rejects_wrong_types(key, value):
    with pytest.raises(UserError) as e:
        config_from_dict({key: value}, "cfg.json")
    msg = str(e.value)
    assert "cfg.json" in msg and key in msg


def test_config_from_dict_rejects_values_outside_the_choices():
    with pytest.raises(UserError, match="field"):
        config_from_dict({"field": "hashgrid"}, "cfg.json")


def test_step_limit_follows_minutes_when_iters_is_not_given():
    from nerf.train.config import DEFAULT_ITERS, step_limit

    assert step_limit(TrainConfig()) == DEFAULT_ITERS
    assert step_limit(TrainConfig(minutes=10)) == math.inf  # --minutes 10 means ten minutes
    assert step_limit(TrainConfig(minutes=10, iters=50)) == 50  # both: whichever ends first
    assert step_limit(TrainConfig(iters=7)) == 7


def test_minutes_without_iters_trains_for_the_minutes(cli_dataset, tmp_path):
    """A budget that DEFAULT_ITERS steps of this tiny run would not fill: with --iters left out
    the run goes past DEFAULT_ITERS' share and stops on the clock, not on a step count."""
    import json

    from _badinput_util import TINY_TRAIN, run_main

    flags = [a for i, a in enumerate(TINY_TRAIN) if a != "--iters" and (i == 0 or TINY_TRAIN[i - 1] != "--iters")]
    run = tmp_path / "run"
    p = run_main("nerf", "train", "--data", cli_dataset, "--out", run, *flags, "--minutes", "0.05")
    assert p.returncode == 0, p.stderr
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["time"] >= 0.05 * 60 * 0.95  # the clock ended it
    p = run_main(
        "nerf", "train", "--data", cli_dataset, "--out", tmp_path / "r2", *flags, "--minutes", "1", "--iters", "3"
    )
    assert p.returncode == 0 and "trained 3 steps" in p.stdout, p.stderr


def test_an_old_sdf_checkpoint_loads_its_distance_under_the_new_name():
    """Checkpoints saved before the SDF's parameter was named for what it holds keep loading."""
    cfg = dataclasses.replace(
        TrainConfig(field="sdf"), res_density=8, res_color=4, coarse_res_density=4, coarse_res_color=4
    )
    torch.manual_seed(0)
    saved = NeRFModel(fixed_resolutions(cfg, 128), AABB, 0.5, 4.0)
    with torch.no_grad():
        saved.fine.distance_grid.add_(torch.randn(saved.fine.distance_grid.shape))
    old = {("fine.density_grid" if k == "fine.distance_grid" else k): v for k, v in saved.state_dict().items()}
    assert "fine.density_grid" in old and "fine.distance_grid" not in old
    model = NeRFModel(fixed_resolutions(cfg, 128), AABB, 0.5, 4.0)
    model.load_state_dict(old)
    assert torch.equal(model.fine.distance_grid, saved.fine.distance_grid)


def test_a_run_saved_before_the_density_residual_loads_and_resumes_without_one(tmp_path):
    """config.json and checkpoints written before ``sdf_residual`` existed were built without
    the residual: ``read_run_config`` says so, and resuming them with a residual is refused with
    the field named (the optimiser's groups would not match)."""
    import json

    from nerf.train.checkpoint import ARCH_BEFORE, check_compatible, read_run_config

    assert ARCH_BEFORE == {"sdf_residual": False}
    run = tmp_path / "run"
    run.mkdir()
    old = config_to_dict(TrainConfig(field="sdf"))
    del old["sdf_residual"]
    (run / "config.json").write_text(json.dumps(old))
    assert read_run_config(run).sdf_residual is False
    check_compatible(old, TrainConfig(field="sdf", sdf_residual=False), "ckpt.pt")  # no error
    with pytest.raises(UserError, match=r"ckpt.pt: config.sdf_residual is False in the checkpoint but True now"):
        check_compatible(old, TrainConfig(field="sdf", sdf_residual=True), "ckpt.pt")
    # a run that says what it was built with keeps it
    (run / "config.json").write_text(json.dumps({**old, "sdf_residual": True}))
    assert read_run_config(run).sdf_residual is True


def test_an_old_config_json_loads_with_one_line_per_removed_field(capsys):
    old = config_to_dict(TrainConfig())  # flat render options, as every config.json so far
    old.update(grow_steps=[100, 250], max_val_size=0, sdf_init="hull", grid_lr_scale=100.0, background="random")
    old["random_background"] = False
    cfg = config_from_dict(old, "config.json")
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 5 and all(ln.startswith("config.json: ") for ln in lines)
    assert any(ln.startswith("config.json: grow_steps: removed (grid growth lost") for ln in lines)
    assert cfg.background == "white" and cfg.random_background  # 'random' is random_background
    assert cfg.render == TrainConfig().render
    nested = {k: v for k, v in config_to_dict(cfg).items() if k not in RENDER_KEYS}
    nested["render"] = {"n_fine": 4}
    assert config_from_dict(nested, "config.json").render.n_fine == 4


def test_a_removed_flag_is_an_error_naming_why():
    from nerf.cli import main

    assert main(["train", "--data", "x", "--out", "y", "--grow-steps", "100,250"]) == 2


def _disc_alpha(size=64, radius=20.0, inside=1.0, ss=4):
    """A disc of alpha ``inside`` with an antialiased edge (``ss`` x ``ss`` coverage per pixel)."""
    v, u = torch.meshgrid(torch.arange(size * ss), torch.arange(size * ss), indexing="ij")
    hit = (((u + 0.5) / ss - size / 2) ** 2 + ((v + 0.5) / ss - size / 2) ** 2 < radius**2).float()
    return hit.view(size, ss, size, ss).mean((1, 3)) * inside


def test_semi_transparent_share_ignores_edges_and_wires_and_counts_glass():
    opaque = _disc_alpha()
    assert semi_transparent_share(opaque[None]) == 0.0  # its edge is fractional, one pixel wide
    wire = opaque.clone()
    wire[:, 5] = 0.4  # a sub-pixel rod: one column of fractional alpha
    assert semi_transparent_share(wire[None]) == 0.0
    glass = _disc_alpha(inside=0.3)
    # the whole disc but the ring of pixels at its edge (~2 pi r of ~pi r^2)
    assert 0.8 < semi_transparent_share(glass[None]) < 1.0
    assert semi_transparent_share(torch.stack([opaque, glass])) == pytest.approx(
        0.5 * semi_transparent_share(glass[None]), rel=0.01
    )
    assert semi_transparent_share(torch.zeros(2, 8, 8)) == 0.0  # nothing in the images


def test_auto_takes_the_grid_field_for_semi_transparent_images_and_says_why():
    cfg = TrainConfig()
    sdf, rule = resolve_field(cfg, has_alpha=True, transparent_share=0.01)
    assert sdf.field == "sdf" and rule.startswith("sdf: ") and "1.0%" in rule
    grid, rule = resolve_field(cfg, has_alpha=True, transparent_share=0.3)
    assert grid.field == "grid" and rule.startswith("grid: 30.0%") and "semi-transparent" in rule
    no_alpha, rule = resolve_field(cfg, has_alpha=False)
    assert no_alpha.field == "grid" and "no alpha" in rule
    # a field given is kept, with no rule; a resumed run keeps its own
    assert resolve_field(dataclasses.replace(cfg, field="sdf"), True, transparent_share=0.9) == (
        dataclasses.replace(cfg, field="sdf"),
        None,
    )
    assert resolve_field(cfg, True, saved="sdf", transparent_share=0.9)[0].field == "sdf"
