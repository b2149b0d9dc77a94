"""The MLP field of Mildenhall et al. (``--field mlp``), as in PyTorch3D's NeRF project.

It works in its box's own coordinates ``[-1, 1]^3`` (``encoding.normalize_to_box``) and outputs
densities per unit of that box divided by the box's half extent, as every field (``nerf.fields``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from nerf.fields.base import FieldBase
from nerf.fields.encoding import (
    box_scale,
    density_activation,
    harmonic_dim,
    harmonic_embedding,
    harmonic_frequencies,
    normalize_to_box,
)


class NeRFField(FieldBase):
    """The MLP of Mildenhall et al. as in PyTorch3D's NeRF project.

    Harmonic embedding of the point (``n_harmonic_xyz`` log-spaced frequencies, input appended),
    an MLP of ``n_layers`` x ``hidden`` with the embedding concatenated again before the layers in
    ``skips``, a density head, and a colour head that takes a feature vector and the embedded view
    direction (``n_harmonic_dir`` frequencies); ``view_dependent=False`` drops the direction input
    for diffuse scenes.
    """

    cheap_density = False  # density() runs the whole trunk
    aabb: Tensor
    freq_xyz: Tensor
    freq_dir: Tensor

    def __init__(
        self,
        aabb: Tensor,
        n_layers: int = 8,
        hidden: int = 256,
        hidden_dir: int = 128,
        skips: tuple[int, ...] = (5,),
        n_harmonic_xyz: int = 10,
        n_harmonic_dir: int = 4,
        density_act: str = "softplus",
        view_dependent: bool = True,
        omega0: float = 1.0,
    ):
        super().__init__()
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).clone())
        self.register_buffer("freq_xyz", harmonic_frequencies(n_harmonic_xyz, omega0))
        self.register_buffer("freq_dir", harmonic_frequencies(n_harmonic_dir, 1.0))
        self.density_act = density_act
        self.view_dependent = view_dependent
        self.skips = tuple(skips)
        d_xyz = harmonic_dim(3, n_harmonic_xyz)
        d_dir = harmonic_dim(3, n_harmonic_dir) if view_dependent else 0
        layers = []
        for i in range(n_layers):
            d_in = d_xyz if i == 0 else hidden
            if i in self.skips and i > 0:
                d_in += d_xyz
            layers.append(nn.Linear(d_in, hidden))
        self.layers = nn.ModuleList(layers)
        self.density_head = nn.Linear(hidden, 1)
        self.feature = nn.Linear(hidden, hidden)
        self.color_head = nn.Sequential(nn.Linear(hidden + d_dir, hidden_dir), nn.ReLU(), nn.Linear(hidden_dir, 3))

    def _trunk(self, xyz_world: Tensor) -> Tensor:
        x = normalize_to_box(xyz_world, self.aabb)
        emb = harmonic_embedding(x, self.freq_xyz)
        h = emb
        for i, layer in enumerate(self.layers):
            if i in self.skips and i > 0:
                h = torch.cat([h, emb], dim=-1)
            h = F.relu(layer(h))
        return h

    def _sigma(self, h: Tensor) -> Tensor:
        raw = self.density_head(h).squeeze(-1).float()
        return density_activation(raw, self.density_act) / box_scale(self.aabb)

    def density(self, xyz_world: Tensor) -> Tensor:
        return self._sigma(self._trunk(xyz_world))

    def color(self, xyz_world: Tensor, dirs_world: Tensor) -> Tensor:
        """rgb (n, 3): the whole network runs again (use ``forward`` for density and colour)."""
        return self(xyz_world, dirs_world)[1]

    def forward(self, xyz_world: Tensor, dirs_world: Tensor) -> tuple[Tensor, Tensor]:
        h = self._trunk(xyz_world)
        sigma = self._sigma(h)
        feat = self.feature(h)
        if self.view_dependent:
            feat = torch.cat([feat, harmonic_embedding(dirs_world.to(feat.dtype), self.freq_dir)], dim=-1)
        rgb = torch.sigmoid(self.color_head(feat).float())
        return sigma, rgb
