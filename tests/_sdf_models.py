"""An SDF model with an analytic sphere, shared by the renderer tests of the SDF field."""

from __future__ import annotations

from collections.abc import Callable

import torch

AABB = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
VOXEL = 2.0 / 63  # of the 64^3 distance grid over AABB


def sdf_sphere_model(radius: float, width: float, coarse_raw: Callable[[torch.Tensor], torch.Tensor], **cfg_kw):
    """A model whose fine field (64^3, eval mode) is the distance to a sphere of ``radius`` at the
    origin with surface width ``width``, and whose coarse 32^3 density grid holds
    ``coarse_raw(rc)``, ``rc (1, 1, 32, 32, 32)`` the distance of each coarse vertex to the origin.
    ``cfg_kw`` goes to the ``TrainConfig``. Returns ``(model, voxel, cfg)``."""
    from nerf.fields.hull import grid_vertices
    from nerf.fields.model import NeRFModel
    from nerf.train.config import TrainConfig
    from nerf.train.resolution import fixed_resolutions

    cfg = TrainConfig(
        field="sdf", res_density=64, res_color=8, coarse_res_density=32, coarse_res_color=8,
        color_channels=4, grid_hidden=8, **cfg_kw,
    )  # fmt: skip
    model = NeRFModel(fixed_resolutions(cfg, 128), AABB, 0.5, 6.0)
    r = grid_vertices(AABB, 64).norm(dim=-1).view(64, 64, 64)
    model.fine.set_distance((r - radius) / VOXEL)
    model.fine.width.fill_(width)
    rc = grid_vertices(AABB, 32).norm(dim=-1).view(1, 1, 32, 32, 32)
    with torch.no_grad():
        model.coarse.density_grid.copy_(coarse_raw(rc))
    return model.eval(), VOXEL, cfg
