"""An occupancy grid over the scene box, to skip empty space (nerfacc ``OccGridEstimator`` style).

The grid keeps an exponential moving average of the density at one jittered point per cell; a
cell is occupied when its optical thickness over one cell, ``sigma * cell_size``, exceeds
``min(threshold, mean over cells)`` (all cells are occupied until the first update). Cells are indexed ``[ix, iy, iz]``; cell
``(i, j, k)`` covers ``aabb_min + (i..i+1, j..j+1, k..k+1) * cell_size``.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor, nn


class OccupancyGrid(nn.Module):
    def __init__(self, aabb: Tensor, resolution: int = 64, threshold: float = 0.01, decay: float = 0.95):
        super().__init__()
        self.resolution = int(resolution)
        self.threshold = float(threshold)
        self.decay = float(decay)
        r = self.resolution
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).clone())
        self.register_buffer("density", torch.full((r, r, r), float("nan")))  # nan: not measured
        self.register_buffer("binary", torch.ones((r, r, r), dtype=torch.bool))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.long))

    @property
    def cell_size(self) -> Tensor:
        return (self.aabb[1] - self.aabb[0]) / self.resolution

    def cell_index(self, xyz: Tensor) -> tuple[Tensor, Tensor]:
        """Integer cell index (n, 3) of world points (n, 3), and whether each is inside the box."""
        u = (xyz - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        inside = ((u >= 0) & (u <= 1)).all(dim=-1)
        idx = (u * self.resolution).long().clamp(0, self.resolution - 1)
        return idx, inside

    def occupied(self, xyz: Tensor) -> Tensor:
        """bool (n,): the point lies in an occupied cell inside the box."""
        idx, inside = self.cell_index(xyz)
        return self.binary[idx[:, 0], idx[:, 1], idx[:, 2]] & inside

    def occupied_fraction(self) -> float:
        return float(self.binary.float().mean())

    @torch.no_grad()
    def update(
        self,
        density_fn: Callable[[Tensor], Tensor],
        generator: torch.Generator | None = None,
        chunk: int = 2**17,
    ) -> None:
        """Measure every cell once at a jittered point and refresh ``binary``.

        ``density_fn`` maps world points (n, 3) to sigma (n,) (per world unit).
        """
        r = self.resolution
        dev = self.aabb.device
        ii, jj, kk = torch.meshgrid(*(torch.arange(r, device=dev),) * 3, indexing="ij")
        idx = torch.stack([ii, jj, kk], dim=-1).reshape(-1, 3).float()
        jitter = torch.rand(idx.shape, device=dev, generator=generator)
        xyz = self.aabb[0] + (idx + jitter) * self.cell_size
        sig = torch.cat([density_fn(xyz[i : i + chunk]).float() for i in range(0, xyz.shape[0], chunk)])
        sig = torch.nan_to_num(sig, nan=0.0, posinf=1e10).reshape(r, r, r)
        old = self.density
        new = torch.where(torch.isnan(old), sig, torch.maximum(old * self.decay, sig))
        self.density.copy_(new)
        tau = self.density * self.cell_size.amax()
        # as nerfacc: the threshold is min(threshold, mean), so a field that is still empty
        # everywhere (early in training) never switches every cell off
        thre = torch.clamp(tau.mean(), max=self.threshold)
        self.binary.copy_(tau > thre)
        self.n_updates += 1
