"""Whole images: rays in chunks of bounded memory, and supersampling of the edge pixels."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from nerf.render.dense import render_rays_dense
from nerf.render.options import RenderOptions, RenderResult, test_options
from nerf.render.rays import camera_rays, image_rays
from nerf.render.sparse import render_rays_sparse


def render_rays(
    model,
    origins: Tensor,
    dirs: Tensor,
    options: RenderOptions,
    *,
    background: Tensor,
    train: bool = False,
    generator: torch.Generator | None = None,
) -> RenderResult:
    """Render a batch of rays with coarse and fine passes (the sampler of ``options``).

    Parameters
    ----------
    model : NeRFModel
        ``coarse`` and ``fine`` fields, ``aabb``, ``near``, ``far``, ``occupancy`` (or None).
    origins, dirs : (n_rays, 3)
        ``dirs`` need not be unit length; ``t`` is measured in units of ``|dirs|``.
    background : (3,) or (n_rays, 3)
    train : bool
        Jittered samples and random quantiles (True) or midpoints, fixed quantiles and
        ``options.n_fine_test`` fine samples (False).

    Returns
    -------
    RenderResult (``nerf.render.options``): the fine pass's, the coarse one's as its ``coarse``.
    """
    background = background.expand(origins.shape[0], 3)
    if not train:
        options = test_options(options)
    fn = render_rays_sparse if options.sampler == "sparse" else render_rays_dense
    return fn(model, origins, dirs, options, background=background, train=train, generator=generator)


@torch.no_grad()
def render_image(
    model,
    c2w: Tensor,
    intrinsics,
    width: int,
    height: int,
    options: RenderOptions,
    background: Tensor,
    chunk: int | None = None,
    supersample: int = 1,
) -> RenderResult:
    """Render a full image with ``options`` (a run's: ``TrainConfig.render``), in chunks of rays
    (bounded memory for any size).

    ``supersample = k > 1`` anti-aliases edges: at the pixels that :func:`edge_pixels` finds in the
    pixel-centre render, ``rgb`` and ``opacity`` are the mean of a ``k x k`` grid of rays over the
    pixel (a box filter, as datagen's ``--supersample`` makes its images); elsewhere the centre ray
    stands for them. Depths stay the centre ray's (datagen's depth maps are too).

    Returns a RenderResult of images: ``rgb (height, width, 3)``, ``depth``, ``depth_median``,
    ``opacity``, ``n_evals``, ``n_prepass`` and ``n_color``, each ``(height, width)`` (the edge
    pixels' subpixel rays counted), on the model's device; no ``weights``, ``edges`` or ``coarse``.
    """
    chunk = chunk or options.chunk
    origins, dirs = image_rays(c2w.float(), intrinsics, width, height)
    out = _render_chunks(model, origins, dirs, options, background, chunk)
    out = {k: v.view(height, width, *((3,) if k == "rgb" else ())) for k, v in out.items()}
    if supersample > 1:
        _supersample_edges(model, c2w.float(), intrinsics, out, options, background, chunk, supersample)
    return RenderResult(**out)  # type: ignore[arg-type]


_IMAGE_KEYS = ("rgb", "depth", "depth_median", "opacity", "n_evals", "n_prepass", "n_color")


def _render_chunks(model, origins: Tensor, dirs: Tensor, options, background, chunk: int) -> dict[str, Tensor]:
    """:func:`render_rays` over ``(n, 3)`` rays in chunks of ``chunk``: each field of
    ``_IMAGE_KEYS`` as ``(n, ...)``."""
    outs: dict[str, list[Tensor]] = {k: [] for k in _IMAGE_KEYS}
    for i in range(0, origins.shape[0], chunk):
        o = render_rays(model, origins[i : i + chunk], dirs[i : i + chunk], options, background=background)
        for k in _IMAGE_KEYS:
            outs[k].append(getattr(o, k))
    return {k: torch.cat(v) for k, v in outs.items()}


def edge_pixels(opacity: Tensor, depth_median: Tensor, opacity_tol: float = 0.02, depth_tol: float = 0.05) -> Tensor:
    """Pixels whose footprint may straddle a silhouette or a depth step: ``(h, w) bool``.

    A pixel is an edge pixel when, over its 3x3 neighbourhood, the opacity ranges over more than
    ``opacity_tol``, or the median depth (where it exists) over more than ``depth_tol`` of its
    own value. ``opacity, depth_median : (h, w)``.
    """

    def window_max(x: Tensor) -> Tensor:
        return F.max_pool2d(x[None, None], 3, 1, 1)[0, 0]

    has = depth_median > 0
    # max - min over the neighbours with a median (a pixel without one counts as 0 in the max and
    # -inf in the max of -d); only pixels that have one themselves are tested
    d_range = window_max(torch.where(has, depth_median, 0.0)) + window_max(
        torch.where(has, -depth_median, float("-inf"))
    )
    step = has & (d_range > depth_tol * depth_median)
    return (window_max(opacity) + window_max(-opacity) > opacity_tol) | step


def _supersample_edges(model, c2w, intrinsics, out: dict, options, background, chunk: int, k: int) -> None:
    """Replace ``rgb`` and ``opacity`` of :func:`edge_pixels` in ``out`` (an image render) by the
    mean of ``k x k`` rays over each pixel, in place; count their evaluations."""
    rows, cols = edge_pixels(out["opacity"], out["depth_median"]).nonzero(as_tuple=True)
    if rows.numel() == 0:
        return
    c2w = c2w.to(rows.device)
    offs = (torch.arange(k, device=c2w.device, dtype=c2w.dtype) + 0.5) / k
    ou, ov = offs[None, :].expand(k, k).reshape(-1), offs[:, None].expand(k, k).reshape(-1)
    u = (cols.to(c2w.dtype)[:, None] + ou[None]).reshape(-1)
    v = (rows.to(c2w.dtype)[:, None] + ov[None]).reshape(-1)
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    origins, dirs = camera_rays(c2w.unsqueeze(0), fx, fy, cx, cy, u, v)
    sub = _render_chunks(model, origins, dirs, options, background, chunk)
    n = rows.numel()
    out["rgb"][rows, cols] = sub["rgb"].view(n, k * k, 3).mean(1)
    out["opacity"][rows, cols] = sub["opacity"].view(n, k * k).mean(1)
    for key in ("n_evals", "n_prepass", "n_color"):
        out[key][rows, cols] += sub[key].view(n, k * k).sum(1)
