"""``NeRFModel``: the coarse and fine fields of one run, the scene box, and the occupancy grid."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nerf.config import TrainConfig
from nerf.fields import GridField, NeRFField, SDFGridField
from nerf.occupancy import OccupancyGrid


class NeRFModel(nn.Module):
    """Attributes: ``coarse``, ``fine`` (fields), ``aabb (2, 3)``, ``near``, ``far`` (scalar
    buffers: the dataset's bounds of the ray parameter), ``occupancy`` (OccupancyGrid or None)."""

    aabb: Tensor
    near: Tensor
    far: Tensor
    coarse: GridField | NeRFField
    fine: GridField | NeRFField
    occupancy: OccupancyGrid | None

    def __init__(self, cfg: TrainConfig, aabb, near: float, far: float):
        super().__init__()
        aabb = torch.as_tensor(aabb, dtype=torch.float32)
        self.register_buffer("aabb", aabb.clone())
        self.register_buffer("near", torch.tensor(float(near)))
        self.register_buffer("far", torch.tensor(float(far)))
        self.coarse = make_field(cfg, aabb, coarse=True)
        self.fine = make_field(cfg, aabb, coarse=False)
        self.occupancy = OccupancyGrid(aabb, cfg.occ_res, cfg.occ_threshold, cfg.occ_decay) if cfg.occupancy else None

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As ``nn.Module``'s, after resampling each grid field to the resolution the state holds
        (a run saved after its grids grew, see ``TrainConfig.grow_steps``)."""
        for name in ("coarse", "fine"):
            f = getattr(self, name)
            kd, kc = f"{name}.density_grid", f"{name}.color_grid"
            if hasattr(f, "resample") and kd in state_dict and kc in state_dict:
                f.resample(state_dict[kd].shape[-1], state_dict[kc].shape[-1])
        return super().load_state_dict(state_dict, strict=strict, assign=assign)


def grid_resolutions(cfg: TrainConfig, step: int, coarse: bool) -> tuple[int, int]:
    """Density and colour grid resolutions of a grid field at ``step``: the configured ones halved
    once for every step of ``cfg.grow_steps`` still ahead (at least 2)."""
    ahead = sum(1 for s in cfg.grow_steps if s > step)
    rd = cfg.coarse_res_density if coarse else cfg.res_density
    rc = cfg.coarse_res_color if coarse else cfg.res_color
    return max(2, rd >> ahead), max(2, rc >> ahead)


def make_field(cfg: TrainConfig, aabb, coarse: bool) -> GridField | NeRFField:
    if cfg.field == "mlp":
        return NeRFField(
            aabb,
            n_layers=cfg.n_layers,
            hidden=cfg.hidden,
            hidden_dir=cfg.hidden_dir,
            skips=cfg.skips,
            n_harmonic_xyz=cfg.n_harmonic_xyz,
            n_harmonic_dir=cfg.n_harmonic_dir,
            density_act=cfg.density_act,
            view_dependent=cfg.view_dependent,
        )
    if cfg.field in ("grid", "sdf"):
        res_density, res_color = grid_resolutions(cfg, 0, coarse)
        sdf = cfg.field == "sdf" and not coarse  # the coarse field stays a density: the proposal
        cls = SDFGridField if sdf else GridField
        extra = {"width": cfg.sdf_width_start} if sdf else {}
        return cls(
            aabb,
            **extra,
            res_density=res_density,
            res_color=res_color,
            color_channels=cfg.color_channels,
            hidden=cfg.grid_hidden,
            n_harmonic_dir=cfg.n_harmonic_dir,
            density_act=cfg.density_act,
            view_dependent=cfg.view_dependent,
        )
    if cfg.field == "auto":
        raise ValueError("field 'auto' depends on the dataset: resolve it first (nerf.config.resolve_field)")
    raise ValueError(f"unknown field {cfg.field!r}")
