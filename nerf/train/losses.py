"""The training loss of ``nerf train``."""

from __future__ import annotations

import torch

from nerf.render.options import RenderResult
from nerf.render.volrend import distortion_loss, opacity_loss
from nerf.train.config import TrainConfig

TV_CROP = 32  # the regularisers are measured on a random block of this many vertices a side


def training_loss(
    out: RenderResult,
    target: torch.Tensor,
    alpha: torch.Tensor,
    model,
    cfg: TrainConfig,
    generator: torch.Generator,
    has_alpha: bool,
    ray_scale: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The fine colour MSE (what PSNR reports) and the total loss: colour of both passes, opacity
    against alpha, distortion of the fine weights, and each field's regularisers
    (``Field.smoothness_loss`` weighted by ``tv_weight``, then ``Field.prior_loss``).

    ``target (n, 3)``, ``alpha (n,)``; ``ray_scale``: the ray parameter's unit for the distortion
    loss (far - near).
    """
    assert out.coarse is not None and out.weights is not None and out.edges is not None
    mse = torch.mean((out.rgb - target) ** 2)
    loss = mse + torch.mean((out.coarse.rgb - target) ** 2)
    if has_alpha and cfg.opacity_weight > 0:
        loss = loss + cfg.opacity_weight * (opacity_loss(out.opacity, alpha) + opacity_loss(out.coarse.opacity, alpha))
    if cfg.distortion_weight > 0:
        loss = loss + cfg.distortion_weight * distortion_loss(out.weights, out.edges, ray_scale)
    fields = (model.fine, model.coarse)  # the order of the random blocks as before the field protocol
    if cfg.tv_weight > 0:
        for f in fields:
            tv = f.smoothness_loss(TV_CROP, generator)
            if tv is not None:
                loss = loss + cfg.tv_weight * tv
    for f in fields:
        prior = f.prior_loss(TV_CROP, generator)
        if prior is not None:
            loss = loss + prior
    return mse, loss
