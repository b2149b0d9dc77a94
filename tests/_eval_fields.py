"""Analytic density fields of the eval tests: a smooth-step ball with known area, normals and colours."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from eval.marching_cubes import extract_mesh

AABB = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
CENTRE = (0.2, -0.1, 0.15)
R = 0.5


class SphereField(nn.Module):
    """Field protocol: a smooth-step ball; rgb = (1 - dir) / 2, so looking along -n shows (1+n)/2."""

    def __init__(self, centre=CENTRE, radius=R, peak=1e3, width=0.01, profile="sigmoid"):
        super().__init__()
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32))
        self.radius, self.peak, self.width, self.profile = radius, peak, width, profile
        self.calls = 0

    def density(self, xyz: torch.Tensor) -> torch.Tensor:
        self.calls += len(xyz)
        d = (xyz - self.centre).norm(dim=-1)
        if self.profile == "exp":  # equals `peak` exactly at d == radius
            return self.peak * torch.exp(((self.radius - d) / self.width).clamp(max=30))
        return self.peak * torch.sigmoid((self.radius - d) / self.width)

    def forward(self, xyz, dirs):
        return self.density(xyz), (1.0 - dirs) / 2.0


def sphere_mesh(res=64, **kw):
    """The ``level=500`` surface of a :class:`SphereField` (its ``kw``) at ``res``, and the field."""
    f = SphereField(**kw)
    return extract_mesh(f.density, AABB, res=res, level=500.0, progress=False), f
