"""``NeRFModel``: the coarse and fine fields of one run, the scene box, and the occupancy grid."""

from __future__ import annotations

import torch
from torch import nn

from nerf.config import TrainConfig
from nerf.fields import GridField, NeRFField
from nerf.occupancy import OccupancyGrid


class NeRFModel(nn.Module):
    """Attributes: ``coarse``, ``fine`` (fields), ``aabb (2, 3)``, ``near``, ``far`` (scalar
    buffers: the dataset's bounds of the ray parameter), ``occupancy`` (OccupancyGrid or None)."""

    def __init__(self, cfg: TrainConfig, aabb, near: float, far: float):
        super().__init__()
        aabb = torch.as_tensor(aabb, dtype=torch.float32)
        self.register_buffer("aabb", aabb.clone())
        self.register_buffer("near", torch.tensor(float(near)))
        self.register_buffer("far", torch.tensor(float(far)))
        self.coarse = make_field(cfg, aabb, coarse=True)
        self.fine = make_field(cfg, aabb, coarse=False)
        self.occupancy = OccupancyGrid(aabb, cfg.occ_res, cfg.occ_threshold, cfg.occ_decay) if cfg.occupancy else None


def make_field(cfg: TrainConfig, aabb, coarse: bool) -> nn.Module:
    if cfg.field == "mlp":
        return NeRFField(
            aabb, n_layers=cfg.n_layers, hidden=cfg.hidden, hidden_dir=cfg.hidden_dir,
            skips=cfg.skips, n_harmonic_xyz=cfg.n_harmonic_xyz, n_harmonic_dir=cfg.n_harmonic_dir,
            density_act=cfg.density_act, view_dependent=cfg.view_dependent,
        )
    if cfg.field == "grid":
        return GridField(
            aabb,
            res_density=cfg.coarse_res_density if coarse else cfg.res_density,
            res_color=cfg.coarse_res_color if coarse else cfg.res_color,
            color_channels=cfg.color_channels, hidden=cfg.grid_hidden,
            n_harmonic_dir=cfg.n_harmonic_dir, density_act=cfg.density_act,
            view_dependent=cfg.view_dependent,
        )
    raise ValueError(f"unknown field {cfg.field!r}")
