"""Trilinear reads of dense grids, and exact per-cell maxima of what they interpolate (plain
functions on tensors, used by the grid fields)."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F


def grid_read(grid: Tensor, x: Tensor, split: int | None = None) -> Tensor:
    """Trilinear read of ``grid (1, c, d, h, w)`` at normalised coordinates ``x (n, 3)`` -> (n, c).

    As ``F.grid_sample(..., align_corners=True, padding_mode="border")``: ``x[:, 0]`` indexes
    ``w``, ``x[:, 2]`` indexes ``d``. On the CPU two things make it faster (bench/bench_speed.py):

    * PyTorch's CPU ``grid_sampler_3d`` parallelises over the batch dimension only, so one grid of
      batch 1 runs on one core: the points are split into ``split`` (default: the number of torch
      threads) batches over the same grid (``expand``, no copy);
    * its backward fills and reduces a gradient of the full (expanded) grid per call; here the
      backward scatters the 8 corner weights of each point into one gradient (``TrilinearRead``).

    Same values and gradients (tests/test_nerf_march.py checks both against ``grid_sample``).
    """
    if x.is_cuda or x.requires_grad or not (torch.is_grad_enabled() and grid.requires_grad):
        return _grid_sample(grid, x, split)
    return TrilinearRead.apply(grid, x, split)


def _grid_sample(grid: Tensor, x: Tensor, split: int | None) -> Tensor:
    n, c = x.shape[0], grid.shape[1]
    k = split if split is not None else (1 if x.is_cuda else torch.get_num_threads())
    k = max(1, min(int(k), n // 2048))  # small batches: one call
    m = -(-n // k)  # points per batch, the last padded
    xp = torch.cat([x, x.new_zeros(m * k - n, 3)]) if m * k > n else x
    out = F.grid_sample(
        grid.expand(k, -1, -1, -1, -1),
        xp.view(k, m, 1, 1, 3),
        mode="bilinear",
        padding_mode="border",
        align_corners=True,
    )  # (k, c, m, 1, 1)
    return out.view(k, c, m).permute(0, 2, 1).reshape(k * m, c)[:n]


def trilinear_corners(x: Tensor, shape: tuple[int, int, int]) -> tuple[Tensor, Tensor]:
    """Flat indices (n, 8) into a ``(d, h, w)`` grid of the 8 vertices around each point, and their
    trilinear weights (n, 8), for ``x (n, 3)`` in ``[-1, 1]`` (outside: clamped to the border)."""
    d, h, w = shape
    size = torch.tensor([w - 1, h - 1, d - 1], dtype=x.dtype, device=x.device)
    u = torch.minimum(((x + 1) * 0.5 * size).clamp_min(0), size)
    i0 = torch.minimum(u.floor(), (size - 1).clamp_min(0))
    f, i0 = u - i0, i0.long()
    idx, wts = [], []
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                idx.append(((i0[:, 2] + dz) * h + (i0[:, 1] + dy)) * w + (i0[:, 0] + dx))
                wts.append(
                    (f[:, 0] if dx else 1 - f[:, 0])
                    * (f[:, 1] if dy else 1 - f[:, 1])
                    * (f[:, 2] if dz else 1 - f[:, 2])
                )
    return torch.stack(idx, 1), torch.stack(wts, 1)


class TrilinearRead(torch.autograd.Function):
    """``grid_sample`` forward; backward by scattering into one gradient (see :func:`grid_read`).
    Gradients flow to the grid only (the points are data)."""

    @staticmethod
    def forward(ctx, grid: Tensor, x: Tensor, split: int | None) -> Tensor:
        ctx.save_for_backward(x)
        ctx.grid_shape = grid.shape
        ctx.channels_last = grid.dim() == 5 and grid.is_contiguous(memory_format=torch.channels_last_3d)
        return _grid_sample(grid, x, split)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):
        (x,) = ctx.saved_tensors
        _, c, d, h, w = ctx.grid_shape
        idx, wts = trilinear_corners(x, (d, h, w))
        vals = grad_out[:, None, :] * wts[..., None].to(grad_out.dtype)  # (n, 8, c)
        if c == 1:
            g = grad_out.new_zeros(d * h * w).index_add_(0, idx.reshape(-1), vals.reshape(-1))
            return g.view(1, 1, d, h, w), None, None
        g = grad_out.new_zeros(d * h * w, c).index_add_(0, idx.reshape(-1), vals.reshape(-1, c))
        g = g.view(1, d, h, w, c).permute(0, 4, 1, 2, 3)  # channels-last strides, no copy
        return (g if ctx.channels_last else g.contiguous()), None, None


def window_max(values: Tensor, axis: int, n_cells: int) -> Tensor:
    """Max over the grid vertices whose intervals overlap each of ``n_cells`` equal cells.

    ``values`` holds ``r`` vertices along ``axis`` at ``i / (r - 1)`` of the box; cell ``j`` covers
    ``[j, j + 1] / n_cells``, overlapped by the intervals of vertices ``floor(j (r - 1) / n)`` to
    ``ceil((j + 1) (r - 1) / n)``. Returns the same shape with ``n_cells`` along ``axis``
    (contiguous: one gather per vertex offset, on the axis moved first).
    """
    v = values.movedim(axis, 0).contiguous()
    r = v.shape[0]
    j = torch.arange(n_cells, device=values.device)
    lo = torch.div(j * (r - 1), n_cells, rounding_mode="floor")
    hi = torch.div((j + 1) * (r - 1) + n_cells - 1, n_cells, rounding_mode="floor").clamp(max=r - 1)
    out = v[lo]
    for k in range(1, int((hi - lo).max()) + 1):
        out = torch.maximum(out, v[torch.minimum(lo + k, hi)])
    return out.movedim(0, axis).contiguous()


def cell_max(values: Tensor, n_cells: int) -> Tensor:
    """The max of a grid's vertex ``values (r, r, r)``, indexed ``[z, y, x]``, over each cell of an
    ``n_cells^3`` grid over the same box (:func:`window_max` along every axis), indexed
    ``[ix, iy, iz]`` as the occupancy grid's cells."""
    for axis in range(3):
        values = window_max(values, axis, n_cells)
    return values.permute(2, 1, 0).contiguous()
