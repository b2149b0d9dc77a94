"""``TrainConfig``: every setting of ``nerf train``, with its default and help, and the presets.

A preset is a dict of overrides on the defaults. The order of precedence is
defaults <- ``--preset`` <- ``--config FILE`` (JSON) <- command-line flags.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from typing import Any

from nerf.render.options import RENDER_KEYS, RenderOptions
from nerfkit.config import config_field as _f

DEFAULT_ITERS = 3000  # the steps of a run given neither --iters nor --minutes


@dataclass(init=False)
class TrainConfig:
    """Every setting of ``nerf train`` but the render options, which ``render`` holds."""

    data: str = _f("", "dataset directory (ours, original NeRF-synthetic, or instant-ngp transforms.json)")
    out: str = _f("", "run directory: config.json, metrics.jsonl, checkpoints/, val/")
    preset: str = _f(
        "default",
        "base configuration: default (sdf or grid field, CPU-sized), vanilla (PyTorch3D lego MLP), mlp-small",
        choices=("default", "vanilla", "mlp-small"),
    )
    iters: int = _f(
        0,
        f"number of training steps, or 0: {DEFAULT_ITERS} without --minutes, as many as --minutes allows with it "
        "(with both, whichever ends first)",
    )
    minutes: float = _f(0.0, "wall-clock budget in minutes (0 = no limit)")
    seed: int = _f(0, "seed of every random stream (rays, samples, backgrounds, init)")
    device: str = _f("auto", "auto, cpu or cuda", choices=("auto", "cpu", "cuda"))
    threads: int = _f(0, "torch CPU threads (0 = number of cores)")
    rays: int = _f(4096, "rays per training step, drawn at random across all training images")
    lr: float = _f(1e-3, "initial learning rate of the MLP parameters (each field scales it for its grids)")
    lr_final: float = _f(
        1e-4, "learning rate reached at step lr_decay_steps (exponential decay, pure function of the step)"
    )
    lr_decay_steps: int = _f(
        3000,
        "steps (or epochs, see lr_decay_unit) over which lr decays to lr_final (continues decaying after); 0 = over "
        "the training budget: lr_final at the last of the --iters steps or of the --minutes, whichever is nearer "
        f"({DEFAULT_ITERS} steps without either; lost 0.4-1.8 dB on 4 of 6 one-minute cells, docs/benchmarks.md)",
    )
    lr_decay_unit: str = _f(
        "step",
        "unit of lr_decay_steps: step, or epoch (one step per training image: PyTorch3D's NeRF steps its scheduler "
        "once per epoch of its one-image batches)",
        choices=("step", "epoch"),
    )
    field: str = _f(
        "auto",
        "field type: auto (sdf where the training images have alpha and few semi-transparent regions, grid where"
        " not), sdf (grid field whose"
        " fine density grid is a signed distance, rendered as NeuS's unbiased surface and started from the visual"
        " hull of the masks), grid (dense voxel density grids + small MLP) or mlp (harmonic embedding MLP)",
        choices=("auto", "sdf", "grid", "mlp"),
    )
    n_layers: int = _f(8, "mlp: layers of the trunk")
    hidden: int = _f(256, "mlp: width of the trunk")
    hidden_dir: int = _f(128, "mlp: width of the colour head")
    skips: tuple[int, ...] = _f((5,), "mlp: layers that take the embedded input again")
    n_harmonic_xyz: int = _f(10, "mlp: harmonic functions of the position")
    n_harmonic_dir: int = _f(4, "harmonic functions of the view direction")
    res_density: int = _f(
        0,
        "grid: resolution of the fine density grid; 0 = from the data: sqrt(2) voxels per training pixel's footprint"
        " at the scene, fewer for few views, at most the image's pixels, in [128, 256] (nerf.train.resolution)",
    )
    res_color: int = _f(
        0, "grid: resolution of the fine colour-feature grid (0 = res_density / 2, at most what the training rays pin)"
    )
    coarse_res_density: int = _f(0, "grid: resolution of the coarse density grid (0 = res_density / 2)")
    coarse_res_color: int = _f(
        0,
        "grid: resolution of the coarse colour-feature grid (0 = res_density / 4, at most what the training rays pin)",
    )
    color_channels: int = _f(12, "grid: feature channels of the colour grid")
    grid_hidden: int = _f(64, "grid: width of the colour MLP")
    tv_weight: float = _f(
        1e-5, "grid: weight of the density grids' total-variation loss (sdf: the coarse one; 0 = off)"
    )
    sdf_width_start: float = _f(1.0, "sdf: thickness of the surface (1 / NeuS's sharpness) at step 0, in voxels")
    sdf_width_end: float = _f(
        0.0,
        "sdf: thickness of the surface from sdf_width_steps on, in voxels; 0 = from the data: 0.2 voxels of the grid "
        "the pixels ask for, more where the grid is finer than that (the 128^3 floor at 64 px; nerf.train.resolution)",
    )
    sdf_width_steps: int = _f(
        0,
        "sdf: steps over which the thickness narrows linearly from start to end; 0 = over the first third of the "
        "training budget (--iters or --minutes, as lr_decay_steps 0; 1000 of the 3000 steps without either)",
    )
    stereo_carve: bool = _f(
        False,
        "sdf: before training, carve the masks' visual hull by plane-sweep stereo (nerf.fields.stereo): opens "
        "concavities no silhouette shows where their shading or texture tells the depth (off: a plain cup's flat "
        "bottom is carved only part of the way, which lowers its F-score; docs/benchmarks.md)",
    )
    init_mesh: str = _f(
        "",
        "sdf: start the distance grid from the inside of this mesh (OBJ/PLY/GLB/STL in the cameras' world frame) "
        "instead of the masks' visual hull: refine another method's mesh, or see how far training gets from the true "
        "shape (the matrix's oracle rows); --field auto then takes sdf",
    )
    sdf_residual: bool = _f(
        True,
        "sdf: a density grid (at res_color) added to the surface's opacity, for what a surface does not explain "
        "(sub-voxel thin parts, semi-transparency, fuzz), kept small by an L1 term; marching cubes sees it too",
    )
    density_act: str = _f(
        "softplus",
        "density activation: relu, softplus or trunc_exp (exp clamped at e^15)",
        choices=("relu", "softplus", "trunc_exp"),
    )
    view_dependent: bool = _f(True, "colour depends on the view direction (false for diffuse scenes)")
    background: str = _f(
        "white",
        "background composited under the images' alpha at evaluation, and in training unless random_background",
        choices=("white", "black"),
    )
    random_background: bool = _f(
        True,
        "train on a random background colour per ray where the images have alpha, so a plain background cannot be "
        "explained by fog (evaluation stays on --background)",
    )
    opacity_weight: float = _f(
        0.1,
        "weight of the opacity loss: mean squared difference between the rendered opacity (coarse and fine) and the "
        "images' alpha; off where the dataset has no alpha (0 = off)",
    )
    distortion_weight: float = _f(
        0.3,
        "weight of mip-NeRF 360's distortion loss on the fine weights (ray parameter in units of far - near; 0 = off)",
    )
    coarse_from_fine: bool = _f(
        False,
        "where the fine field starts from the training masks (the SDF's visual hull), the coarse field's density "
        "starts as the fine field's",
    )
    occupancy: bool = _f(True, "skip empty space with an occupancy grid")
    occ_res: int = _f(0, "occupancy grid resolution (cells per side; 0 = res_density)")
    occ_every: int = _f(8, "update the occupancy grid every N steps")
    carve: bool = _f(
        True, "before training, mark empty the occupancy cells that some training view sees as transparent (alpha 0)"
    )
    occ_warmup: int = _f(16, "steps before the occupancy grid starts skipping")
    val_every: int = _f(500, "validation PSNR and renders every N steps (0 = off)")
    val_views: int = _f(3, "validation views rendered as PNG")
    ckpt_every: int = _f(500, "checkpoint every N steps (and at the end)")
    keep_ckpts: int = _f(3, "number of newest checkpoints kept")
    log_every: int = _f(25, "write a metrics.jsonl line every N steps")
    logger: str = _f(
        "none",
        "live training logs besides metrics.jsonl: none, or tensorboard (its scalars and the validation images as "
        'event files in RUN/tensorboard/; pip install -e ".[tensorboard]")',
        choices=("none", "tensorboard"),
    )
    downscale: int = _f(1, "load every image N times smaller (area average; intrinsics scaled to match)")
    render: RenderOptions = dataclasses.field(
        default_factory=RenderOptions, metadata={"cli": False, "help": "the render options (their own flags)"}
    )

    def __init__(self, **values: Any):
        """The fields by name; the render options as ``render=RenderOptions(...)`` (or its dict),
        or flat by their own names (``n_fine=16``), as the command line and config.json spell them."""
        values = dict(values)
        for key in [k for k in values if k in REMOVED]:
            print(f"TrainConfig: {key}: removed ({REMOVED[key]}); ignored", file=sys.stderr)
            del values[key]
        render = values.pop("render", None)
        render = RenderOptions(**render) if isinstance(render, dict) else (render or RenderOptions())
        flat = {k: values.pop(k) for k in RENDER_KEYS if k in values}
        self.render = dataclasses.replace(render, **flat) if flat else render
        for f in dataclasses.fields(self):
            if f.name != "render":
                setattr(self, f.name, values.pop(f.name) if f.name in values else _default(f))
        if values:
            raise TypeError(f"TrainConfig: unknown field {next(iter(values))!r}")


def _default(f: dataclasses.Field) -> Any:
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


# removed fields: why, and what replaces them (an old config.json that has one loads with one line)
REMOVED = {
    "max_val_size": "never read",
    "grow_steps": "grid growth lost: depth equal or closer without it on every scene, bench/results/geometry-nogrow",
    "sdf_init": "the SDF field starts from the masks' visual hull; a sphere start lost, bench/results/geometry-sdf",
    "distortion_decay": "a decaying distortion weight lost, bench/results/geometry-distortion-decay",
    "grid_lr_scale": "a constant of the grid field, nerf.fields.grid.GRID_LR_SCALE = 100",
    "sdf_lr_scale": "a constant of the SDF field, nerf.fields.sdf.DISTANCE_LR_SCALE = 10",
    "eikonal_weight": "a constant of the SDF field, nerf.fields.sdf.EIKONAL_WEIGHT = 0.1",
    "occ_threshold": "a constant of the occupancy grid, nerf.fields.occupancy.OccupancyGrid's threshold = 0.01",
    "occ_decay": "a constant of the occupancy grid, nerf.fields.occupancy.OccupancyGrid's decay = 0.5",
}


def upgrade_values(values: dict, source: str) -> dict:
    """An old config's values in today's fields: removed ones dropped and ``background: random``
    made ``random_background``, each with one deprecation line on stderr naming ``source``."""
    out: dict = {}
    random = False
    for key, val in values.items():
        k = key.replace("-", "_")
        if k in REMOVED:
            print(f"{source}: {key}: removed ({REMOVED[k]}); ignored", file=sys.stderr)
        elif k == "background" and val == "random":
            print(f"{source}: background: 'random' is random_background (true) on white; loaded so", file=sys.stderr)
            out["background"], random = "white", True
        else:
            out[key] = val
    return {**out, "random_background": True} if random else out


def split_render(values: dict) -> tuple[dict, dict]:
    """``(the TrainConfig fields, the RenderOptions fields)`` of flat or nested ``values``."""
    own = {k: v for k, v in values.items() if k.replace("-", "_") not in (*RENDER_KEYS, "render")}
    render = dict(values.get("render") or {})
    render.update({k: v for k, v in values.items() if k.replace("-", "_") in RENDER_KEYS})
    return own, render


def config_from_values(values: dict, source: str, base: TrainConfig | None = None) -> TrainConfig:
    """``base`` (or the defaults) updated with a config file's ``values`` (flat or nested render
    options; removed fields loaded with a deprecation line, :func:`upgrade_values`)."""
    from nerfkit.config import config_from_dict

    own, render = split_render(upgrade_values(values, source))
    base = base if base is not None else TrainConfig()
    options = config_from_dict(RenderOptions, render, source, base=base.render)
    return config_from_dict(TrainConfig, own, source, base=dataclasses.replace(base, render=options))


PRESETS: dict[str, dict] = {
    # CPU-sized default: dense voxel grids, occupancy grid, early termination.
    "default": {},
    # PyTorch3D's NeRF project, lego configuration (configs/lego.yaml).
    "vanilla": dict(
        field="mlp",
        n_layers=8,
        hidden=256,
        hidden_dir=128,
        skips=(5,),
        n_harmonic_xyz=10,
        n_harmonic_dir=4,
        sampler="dense",
        n_coarse=64,
        n_fine=64,
        rays=1024,
        lr=5e-4,
        lr_final=5e-5,
        lr_decay_steps=5000,
        lr_decay_unit="epoch",
        density_act="relu",
        occupancy=False,
        early_stop=0.0,
        tv_weight=0.0,
        occ_every=16,
        color_min_weight=0.0,
        iters=20000,
        # PyTorch3D trains on the images as they are: none of the geometry terms
        random_background=False,
        opacity_weight=0.0,
        distortion_weight=0.0,
    ),
    # A small MLP NeRF that runs on a CPU (still slow to learn: see bench/).
    "mlp-small": dict(
        field="mlp",
        n_layers=4,
        hidden=128,
        hidden_dir=64,
        skips=(2,),
        n_harmonic_xyz=8,
        n_harmonic_dir=4,
        sampler="dense",
        n_coarse=32,
        n_fine=64,
        occ_res=64,
        rays=1024,
        lr=5e-4,
        lr_final=5e-5,
        lr_decay_steps=10000,
        density_act="softplus",
        tv_weight=0.0,
    ),
}


def preset_config(name: str) -> TrainConfig:
    from nerfkit.errors import UserError

    if name not in PRESETS:
        raise UserError(f"--preset: unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return dataclasses.replace(TrainConfig(), preset=name, **PRESETS[name])


def budget_fraction(cfg: TrainConfig, step: int, wall: float = 0.0) -> float:
    """How far a run at ``step``, after ``wall`` training seconds, is through its budget, in
    [0, 1]: ``step / iters`` and ``wall / (60 minutes)``, the larger of those given; without
    either, ``step / DEFAULT_ITERS``. The schedules left to the budget (``lr_decay_steps`` 0,
    ``sdf_width_steps`` 0) follow it, so that a short run narrows and decays as a long one does;
    with ``--minutes`` it is the clock's (rank 0's under torchrun), hence not bitwise repeatable."""
    parts = []
    if cfg.iters > 0:
        parts.append(step / cfg.iters)
    if cfg.minutes > 0:
        parts.append(wall / (60.0 * cfg.minutes))
    if not parts:
        parts.append(step / DEFAULT_ITERS)
    return min(1.0, max(0.0, max(parts)))


def decay_at(cfg: TrainConfig, step: int, factor: float, n_images: int = 1, fraction: float | None = None) -> float:
    """The training's exponential schedule: ``factor ** (u / lr_decay_steps)``.

    ``u`` is the step, or with ``lr_decay_unit="epoch"`` the number of whole epochs done,
    ``step // n_images`` (PyTorch3D's ``LambdaLR`` is stepped once per epoch, an epoch being one
    step per training image). ``lr_decay_steps`` 0: ``factor ** fraction``, the budget's fraction
    done (:func:`budget_fraction`; from the step alone when ``fraction`` is None).
    """
    if cfg.lr_decay_steps <= 0:
        return factor ** (budget_fraction(cfg, step) if fraction is None else fraction)
    u = step if cfg.lr_decay_unit == "step" else step // max(1, n_images)
    return factor ** (u / cfg.lr_decay_steps)


# field="auto" takes the density grid field where more than this share of the object's pixels
# lies inside semi-transparent regions (:func:`semi_transparent_share`): an SDF is an opaque
# surface (docs/benchmarks.md, "Materials")
SEMI_TRANSPARENT_SHARE = 0.05
# alpha strictly between these is fractional (a pixel's coverage or a surface's transparency)
FRACTIONAL_ALPHA = (0.05, 0.95)


def semi_transparent_share(alpha) -> float:
    """The share of the object's pixels (alpha above 0.05) that lie inside semi-transparent
    regions: fractional alpha (0.05 to 0.95) at the pixel and at its 8 neighbours.

    Opaque objects have fractional alpha only where a pixel covers an edge or a sub-pixel wire,
    a band one or two pixels wide that the 3 x 3 erosion removes (0 to 0.001 on every scene of
    bench/bench_matrix.py's design, 64 to 200 px, the sub-pixel rods of ``thin`` included); glass
    keeps whole areas (0.61 to 0.64 on the ``glass`` preset).

    alpha : (n, h, w) array or tensor in [0, 1] (read one image at a time)
    """
    import numpy as np
    import torch
    from torch.nn import functional as F

    lo, hi = FRACTIONAL_ALPHA
    n_object = n_inside = 0
    for a in alpha:
        a = torch.as_tensor(np.asarray(a, np.float32))
        frac = ((a > lo) & (a < hi)).float()[None, None]
        inside = -F.max_pool2d(-frac, 3, stride=1, padding=1)  # erosion: 1 where all 9 are fractional
        n_object += int((a > lo).sum())
        n_inside += int(inside.sum())
    return n_inside / n_object if n_object else 0.0


def resolve_field(
    cfg: TrainConfig, has_alpha: bool, saved: str | None = None, transparent_share: float = 0.0
) -> tuple[TrainConfig, str | None]:
    """``field="auto"`` made concrete for a dataset, and the rule that chose it (None where the
    field was given or kept): ``sdf`` where its training images have alpha (the SDF field starts
    from the masks' visual hull; from a sphere it cannot split into several objects), the sampler
    is the sparse one and at most :data:`SEMI_TRANSPARENT_SHARE` of the object's pixels are
    semi-transparent (``transparent_share``, :func:`semi_transparent_share`), ``grid`` otherwise;
    ``sdf`` whatever the images where ``init_mesh`` gives its start; a resumed run keeps the
    field it was trained with (``saved``, from its config.json). Other fields are returned as they are."""
    if cfg.field != "auto":
        return cfg, None
    if saved in ("sdf", "grid", "mlp"):
        return dataclasses.replace(cfg, field=saved), None
    if cfg.init_mesh and cfg.render.sampler == "sparse":
        return dataclasses.replace(cfg, field="sdf"), "sdf: --init-mesh starts it from that mesh"
    if not has_alpha:
        return dataclasses.replace(cfg, field="grid"), "grid: the images have no alpha (no masks for the SDF's hull)"
    if cfg.render.sampler != "sparse":
        return dataclasses.replace(cfg, field="grid"), "grid: the SDF field renders through the sparse sampler only"
    share = f"{100 * transparent_share:.1f}% of the object's pixels are semi-transparent"
    if transparent_share > SEMI_TRANSPARENT_SHARE:
        return dataclasses.replace(cfg, field="grid"), f"grid: {share} (over {100 * SEMI_TRANSPARENT_SHARE:g}%)"
    return dataclasses.replace(cfg, field="sdf"), f"sdf: the images have alpha, {share}"


def step_limit(cfg: TrainConfig) -> float:
    """The step at which training stops: ``iters``; for ``iters`` 0, :data:`DEFAULT_ITERS`, or no
    limit (``inf``) when ``minutes`` is set, so that ``--minutes 10`` trains for ten minutes."""
    if cfg.iters > 0:
        return float(cfg.iters)
    return float("inf") if cfg.minutes > 0 else float(DEFAULT_ITERS)


def lr_at(cfg: TrainConfig, step: int, n_images: int = 1, fraction: float | None = None) -> float:
    """Exponential decay: ``lr * (lr_final / lr) ** (u / lr_decay_steps)``, a pure function of
    the step; with ``lr_decay_steps`` 0, of the budget's ``fraction`` done (:func:`decay_at`)."""
    return cfg.lr * decay_at(cfg, step, cfg.lr_final / cfg.lr, n_images, fraction)
