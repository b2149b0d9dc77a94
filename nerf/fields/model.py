"""``NeRFModel``: the coarse and fine fields of one run, the scene box, and the occupancy grid."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from nerf.fields.base import FieldBase
from nerf.fields.grid import GridField
from nerf.fields.mlp import NeRFField
from nerf.fields.occupancy import OccupancyGrid
from nerf.fields.sdf import SDFGridField

if TYPE_CHECKING:
    from nerf.train.config import TrainConfig


class NeRFModel(nn.Module):
    """Attributes: ``coarse``, ``fine`` (fields), ``aabb (2, 3)``, ``near``, ``far`` (scalar
    buffers: the dataset's bounds of the ray parameter), ``occupancy`` (OccupancyGrid or None)."""

    aabb: Tensor
    near: Tensor
    far: Tensor
    coarse: FieldBase
    fine: FieldBase
    occupancy: OccupancyGrid | None

    def __init__(self, cfg: TrainConfig, aabb, near: float, far: float):
        super().__init__()
        from nerf.train.resolution import unset_resolutions

        unset = unset_resolutions(cfg)
        if unset:
            raise ValueError(
                f"{unset[0]} 0 depends on the cameras: resolve it first (nerf.train.resolution.resolve_resolutions)"
            )
        aabb = torch.as_tensor(aabb, dtype=torch.float32)
        self.register_buffer("aabb", aabb.clone())
        self.register_buffer("near", torch.tensor(float(near)))
        self.register_buffer("far", torch.tensor(float(far)))
        self.coarse = make_field(cfg, aabb, coarse=True)
        self.fine = make_field(cfg, aabb, coarse=False)
        self.occupancy = OccupancyGrid(aabb, cfg.occ_res) if cfg.occupancy else None

    @property
    def fields(self) -> tuple[FieldBase, FieldBase]:
        """``(coarse, fine)``: the order in which their parameters are registered."""
        return self.coarse, self.fine


def make_field(cfg: TrainConfig, aabb, coarse: bool) -> FieldBase:
    """The coarse or fine field of ``cfg.field`` (the SDF's coarse field stays a density: the
    proposal)."""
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
        kw = dict(
            res_density=cfg.coarse_res_density if coarse else cfg.res_density,
            res_color=cfg.coarse_res_color if coarse else cfg.res_color,
            color_channels=cfg.color_channels,
            hidden=cfg.grid_hidden,
            n_harmonic_dir=cfg.n_harmonic_dir,
            density_act=cfg.density_act,
            view_dependent=cfg.view_dependent,
        )
        if cfg.field == "sdf" and not coarse:
            return SDFGridField(
                aabb,
                width=cfg.sdf_width_start,
                width_end=cfg.sdf_width_end,
                width_steps=cfg.sdf_width_steps,
                stereo_carve=cfg.stereo_carve,
                residual=cfg.sdf_residual,
                **kw,  # type: ignore[arg-type]
            )
        return GridField(aabb, **kw)  # type: ignore[arg-type]
    if cfg.field == "auto":
        raise ValueError("field 'auto' depends on the dataset: resolve it first (nerf.train.config.resolve_field)")
    raise ValueError(f"unknown field {cfg.field!r}")
