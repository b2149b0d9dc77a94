"""The dense voxel-grid field (``--field grid``, DVGO / Plenoxels style), pure PyTorch.

It works in its box's own coordinates ``[-1, 1]^3`` (``encoding.normalize_to_box``) and outputs
densities per unit of that box, divided by the box's half extent: the same scene at any scale has
the same optical thickness ``sigma * delta``, and float32 encodings keep their precision.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from nerf.fields.base import FieldBase, ParamGroup
from nerf.fields.encoding import (
    box_scale,
    density_activation,
    harmonic_dim,
    harmonic_embedding,
    harmonic_frequencies,
    inverse_density_activation,
    normalize_to_box,
)
from nerf.fields.trilinear import cell_max, grid_read

# the grids' learning rate is lr * GRID_LR_SCALE (was TrainConfig.grid_lr_scale, set by no run)
GRID_LR_SCALE = 100.0


class GridField(FieldBase):
    """A dense voxel-grid field.

    Density: a ``res_density^3`` grid of raw values read with trilinear interpolation, then the
    density activation. Colour: a ``res_color^3`` grid of ``color_channels`` features, read the
    same way, decoded by a small MLP that also takes the embedded view direction unless
    ``view_dependent=False``.
    """

    cheap_density = True  # density() is one trilinear read; colour does not share work with it
    adam_eps = 1e-15  # the grids' gradients are tiny: Adam's eps must not swamp them
    aabb: Tensor
    freq_dir: Tensor

    def __init__(
        self,
        aabb: Tensor,
        res_density: int = 128,
        res_color: int = 64,
        color_channels: int = 12,
        hidden: int = 64,
        n_harmonic_dir: int = 2,
        density_act: str = "softplus",
        density_init: float = -4.6,
        view_dependent: bool = True,
    ):
        super().__init__()
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).clone())
        self.register_buffer("freq_dir", harmonic_frequencies(n_harmonic_dir, 1.0))
        self.density_act = density_act
        self.view_dependent = view_dependent
        self.grid_resolution = res_density
        self._init_geometry(res_density, density_init)
        rc = res_color
        # channels-last: each vertex's features side by side (a trilinear read gathers 8 vertices;
        # the backward scatters into this layout with no transpose; bench/bench_speed.py)
        self.color_grid = nn.Parameter(
            torch.zeros(1, color_channels, rc, rc, rc).contiguous(memory_format=torch.channels_last_3d)
        )
        d_dir = harmonic_dim(3, n_harmonic_dir) if view_dependent else 0
        self.color_mlp = nn.Sequential(nn.Linear(color_channels + d_dir, hidden), nn.ReLU(), nn.Linear(hidden, 3))

    def _init_geometry(self, r: int, density_init: float) -> None:
        """The geometry's parameter: the raw density grid ``(1, 1, r, r, r)``."""
        self.density_grid = nn.Parameter(torch.full((1, 1, r, r, r), float(density_init)))

    @property
    def res_density(self) -> int:
        """Vertices per side of the density grid."""
        return int(self.grid_resolution)  # type: ignore[arg-type]

    def _per_world(self) -> Tensor:
        """Density units: per voxel of the grid, in box units, per world unit."""
        return (self.res_density / 2.0) / box_scale(self.aabb)

    def density(self, xyz_world: Tensor) -> Tensor:
        x = normalize_to_box(xyz_world, self.aabb)
        raw = grid_read(self.density_grid, x).squeeze(-1)
        return density_activation(raw, self.density_act) * (self.res_density / 2.0) / box_scale(self.aabb)

    def color(self, xyz_world: Tensor, dirs_world: Tensor) -> Tensor:
        """rgb (n, 3) in [0, 1] at world points (n, 3) seen along unit directions (n, 3)."""
        x = normalize_to_box(xyz_world, self.aabb)
        feat = grid_read(self.color_grid, x)
        if self.view_dependent:
            feat = torch.cat([feat, harmonic_embedding(dirs_world.to(feat.dtype), self.freq_dir)], dim=-1)
        return torch.sigmoid(self.color_mlp(feat).float())

    def forward(self, xyz_world: Tensor, dirs_world: Tensor) -> tuple[Tensor, Tensor]:
        return self.density(xyz_world), self.color(xyz_world, dirs_world)

    def param_groups(self) -> list[ParamGroup]:
        grids = [p for n, p in self.named_parameters() if n.endswith("_grid")]
        rest = [p for n, p in self.named_parameters() if not n.endswith("_grid")]
        return [ParamGroup("grid", grids, GRID_LR_SCALE), ParamGroup("mlp", rest, 1.0)]

    @torch.no_grad()
    def cell_max_density(self, resolution: int) -> Tensor:
        """The largest density anywhere in each cell of a ``resolution^3`` grid over the box.

        The density is a monotone activation of a trilinear interpolation, whose maximum over a
        box is reached at one of the grid vertices in or around it, so this is exact (not an
        estimate from sample points): every vertex whose interval touches the cell counts.

        Returns
        -------
        (resolution, resolution, resolution) indexed ``[ix, iy, iz]``, per world unit.
        """
        raw = cell_max(self.density_grid[0, 0], resolution)  # (z, y, x) -> [ix, iy, iz]
        return density_activation(raw, self.density_act) * (self.res_density / 2.0) / box_scale(self.aabb)

    @torch.no_grad()
    def start_from_field(self, other) -> str:
        """Set the density grid so that :meth:`density` at its vertices is ``other.density``
        there, where that is above this grid's start (the empty space keeps it)."""
        from nerf.fields.hull import grid_vertices

        r = self.res_density
        sigma = torch.cat([other.density(x) for x in grid_vertices(self.aabb, r).split(2**18)])
        floor = density_activation(self.density_grid.detach(), self.density_act).view(-1)
        per_voxel = torch.maximum(sigma.float() / self._per_world(), floor)
        self.density_grid.copy_(inverse_density_activation(per_voxel, self.density_act).view_as(self.density_grid))
        opaque = 100 * float((per_voxel > 1.0).float().mean())
        return f"coarse field: starts as the fine field's density ({opaque:.1f}% of the box over 1 per voxel)"

    def smoothness_loss(self, crop: int, generator) -> Tensor | None:
        return self.tv_loss(crop, generator)

    def tv_loss(self, crop: int = 0, generator: torch.Generator | None = None) -> Tensor:
        """Total variation of the density grid: mean squared difference of neighbouring voxels.

        ``crop > 0`` measures it on a random ``crop^3`` block (cheap, unbiased in expectation).
        """
        g = random_block(self.density_grid[0, 0], crop, generator)
        dz = (g[1:] - g[:-1]).pow(2).mean()
        dy = (g[:, 1:] - g[:, :-1]).pow(2).mean()
        dx = (g[:, :, 1:] - g[:, :, :-1]).pow(2).mean()
        return dx + dy + dz


def random_block(g: Tensor, crop: int, generator: torch.Generator | None) -> Tensor:
    """The grid ``g (r, r, r)``, or a random ``crop^3`` block of it (``0 < crop < r``)."""
    r = g.shape[0]
    if 0 < crop < r:
        o = torch.randint(0, r - crop + 1, (3,), generator=generator, device=g.device).tolist()
        g = g[o[0] : o[0] + crop, o[1] : o[1] + crop, o[2] : o[2] + crop]
    return g
