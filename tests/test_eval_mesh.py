"""The mesh of a trained run: the iso-level calibrated on the training rays (eval.mesh)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn


def _one_camera_frames(size=16, dist=4.0):
    from datagen.dataset import Frames

    c2w = np.eye(4, dtype=np.float32)
    c2w[2, 3] = dist  # at +z looking down -z at the origin (OpenGL)
    f = size * 2.0
    images = np.ones((1, size, size, 4), np.float32)  # every pixel of the centre crop hits
    return Frames(
        images=images,
        c2w=c2w[None],
        fx=np.array([f], np.float32),
        fy=np.array([f], np.float32),
        cx=np.array([size / 2], np.float32),
        cy=np.array([size / 2], np.float32),
        depth=None,
        names=["r_0"],
        json_path=None,
    )


class _Box(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("aabb", torch.tensor([[-1.5] * 3, [1.5] * 3]))
        self.register_buffer("near", torch.tensor(0.5))
        self.register_buffer("far", torch.tensor(8.0))


@pytest.mark.parametrize("value", [3.0, 50.0, 2000.0])
def test_calibrated_level_is_the_density_where_rays_turn_opaque(value):
    from eval.mesh import calibrated_level

    # a ball of constant density `value`: every ray that enters becomes opaque inside it, and the
    # density at the transmittance-0.5 crossing is `value` itself
    def density(x):
        return torch.where(x.norm(dim=-1) < 1.0, torch.full_like(x[:, 0], value), torch.zeros_like(x[:, 0]))

    class F(nn.Module):
        def density(self, x):
            return density(x)

    lvl = calibrated_level(_Box(), F(), _one_camera_frames(), n_rays=64, n_samples=512)
    assert lvl == pytest.approx(value, rel=1e-6)


def test_calibrated_level_none_without_opaque_rays():
    from eval.mesh import calibrated_level

    class F(nn.Module):
        def density(self, x):
            return torch.zeros_like(x[:, 0])

    assert calibrated_level(_Box(), F(), _one_camera_frames(), n_rays=16) is None
