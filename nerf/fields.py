"""Radiance fields: modules that map world points (and view directions) to density and colour.

Protocol shared by every field (``nerf.renderer.Field``, used by ``eval`` too)::

    field.density(xyz_world)     (n, 3) -> sigma (n,)            >= 0, per world unit
    field(xyz_world, dirs_world) (n, 3), (n, 3) unit -> (sigma (n,), rgb (n, 3) in [0, 1])
    field.color(xyz_world, dirs_world) -> rgb (n, 3)
    field.cheap_density          True where density() is a small part of a full evaluation

Each field works in its box's own coordinates ``[-1, 1]^3`` (``encoding.normalize_to_box``) and
outputs densities per unit of that box, divided by the box's half extent: the same scene at any
scale has the same optical thickness ``sigma * delta``, and float32 encodings keep their precision.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from nerf.encoding import (
    density_activation,
    density_activation_inverse,
    harmonic_dim,
    harmonic_embedding,
    harmonic_frequencies,
    normalize_to_box,
)


def _box_scale(aabb: Tensor) -> Tensor:
    """World units per box unit (the largest half extent)."""
    return (0.5 * (aabb[1] - aabb[0])).amax()


class NeRFField(nn.Module):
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
        return density_activation(raw, self.density_act) / _box_scale(self.aabb)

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


class GridField(nn.Module):
    """A dense voxel-grid field (DVGO / Plenoxels style), pure PyTorch.

    Density: a ``res_density^3`` grid of raw values read with trilinear interpolation, then the
    density activation. Colour: a ``res_color^3`` grid of ``color_channels`` features, read the
    same way, decoded by a small MLP that also takes the embedded view direction unless
    ``view_dependent=False``.
    """

    cheap_density = True  # density() is one trilinear read; colour does not share work with it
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
        r = res_density
        self.density_grid = nn.Parameter(torch.full((1, 1, r, r, r), float(density_init)))
        rc = res_color
        # channels-last: each vertex's features side by side (a trilinear read gathers 8 vertices;
        # the backward scatters into this layout with no transpose; bench/bench_speed.py)
        self.color_grid = nn.Parameter(
            torch.zeros(1, color_channels, rc, rc, rc).contiguous(memory_format=torch.channels_last_3d)
        )
        d_dir = harmonic_dim(3, n_harmonic_dir) if view_dependent else 0
        self.color_mlp = nn.Sequential(nn.Linear(color_channels + d_dir, hidden), nn.ReLU(), nn.Linear(hidden, 3))
        # voxel size in box units, so the density is in box units
        self.res_density = r

    @staticmethod
    def _sample(grid: Tensor, x: Tensor) -> Tensor:
        """Trilinear read of ``grid (1, c, r, r, r)`` at box coordinates ``x (n, 3)`` -> (n, c).

        Grid axes are (z, y, x) as ``grid_sample`` expects; index [..., k, j, i] is the point
        with x = -1 + 2 i / (r - 1) (``align_corners=True``). See :func:`grid_read`.
        """
        return grid_read(grid, x)

    def density(self, xyz_world: Tensor) -> Tensor:
        x = normalize_to_box(xyz_world, self.aabb)
        raw = self._sample(self.density_grid, x).squeeze(-1)
        return density_activation(raw, self.density_act) * (self.res_density / 2.0) / _box_scale(self.aabb)

    def color(self, xyz_world: Tensor, dirs_world: Tensor) -> Tensor:
        """rgb (n, 3) in [0, 1] at world points (n, 3) seen along unit directions (n, 3)."""
        x = normalize_to_box(xyz_world, self.aabb)
        feat = self._sample(self.color_grid, x)
        if self.view_dependent:
            feat = torch.cat([feat, harmonic_embedding(dirs_world.to(feat.dtype), self.freq_dir)], dim=-1)
        return torch.sigmoid(self.color_mlp(feat).float())

    def forward(self, xyz_world: Tensor, dirs_world: Tensor) -> tuple[Tensor, Tensor]:
        return self.density(xyz_world), self.color(xyz_world, dirs_world)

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
        raw = self.density_grid[0, 0]  # (z, y, x)
        for axis in range(3):
            raw = _window_max(raw, axis, resolution)
        raw = raw.permute(2, 1, 0).contiguous()  # -> [ix, iy, iz]
        return density_activation(raw, self.density_act) * (self.res_density / 2.0) / _box_scale(self.aabb)

    @torch.no_grad()
    def resample(self, res_density: int, res_color: int) -> None:
        """Resample the grids to ``res_density^3`` and ``res_color^3`` vertices (DVGO's progressive
        scaling), keeping the field: the density is resampled trilinearly in sigma units (it is
        stored per voxel, so a finer grid needs other raw values for the same sigma; for relu the
        raw values are rescaled, keeping their sign), the colour features trilinearly. The
        parameters are new tensors: rebuild the optimiser after (``nerf.train.grow_grids``)."""
        if res_density != self.res_density:
            ratio = self.res_density / res_density
            size = (res_density,) * 3
            if self.density_act == "relu":
                raw = F.interpolate(self.density_grid, size=size, mode="trilinear", align_corners=True) * ratio
            else:
                sigma = F.interpolate(
                    density_activation(self.density_grid, self.density_act),
                    size=size,
                    mode="trilinear",
                    align_corners=True,
                )
                raw = density_activation_inverse(sigma * ratio, self.density_act)
            self.density_grid = nn.Parameter(raw.contiguous())
            self.res_density = res_density
        if res_color != self.color_grid.shape[-1]:
            c = F.interpolate(self.color_grid.detach(), size=(res_color,) * 3, mode="trilinear", align_corners=True)
            self.color_grid = nn.Parameter(c.contiguous(memory_format=torch.channels_last_3d))

    def _block(self, crop: int, generator: torch.Generator | None) -> Tensor:
        """The density grid ``(r, r, r)``, or a random ``crop^3`` block of it (``0 < crop < r``)."""
        g = self.density_grid[0, 0]
        r = g.shape[0]
        if 0 < crop < r:
            o = torch.randint(0, r - crop + 1, (3,), generator=generator, device=g.device).tolist()
            g = g[o[0] : o[0] + crop, o[1] : o[1] + crop, o[2] : o[2] + crop]
        return g

    def tv_loss(self, crop: int = 0, generator: torch.Generator | None = None) -> Tensor:
        """Total variation of the density grid: mean squared difference of neighbouring voxels.

        ``crop > 0`` measures it on a random ``crop^3`` block (cheap, unbiased in expectation).
        """
        g = self._block(crop, generator)
        dz = (g[1:] - g[:-1]).pow(2).mean()
        dy = (g[:, 1:] - g[:, :-1]).pow(2).mean()
        dx = (g[:, :, 1:] - g[:, :, :-1]).pow(2).mean()
        return dx + dy + dz


class SDFGridField(GridField):
    """The grid field with a signed distance in its density grid, rendered as a NeuS surface.

    ``density_grid`` holds the signed distance to the surface in voxels of the grid (negative
    inside; the eikonal loss keeps its gradient at unit length). The renderer's fine pass takes
    each interval's opacity from the distance at its two ends (:meth:`interval_thickness`, NeuS's
    unbiased opacity) with ``sharpness = 1 / width``; ``width`` (a buffer, in voxels) is how thick
    the surface is, narrowed by training (``TrainConfig.sdf_width_*``). :meth:`density` is what a
    ray that crosses the surface head-on sees, ``sigmoid(-s / width) / width`` per voxel: the
    occupancy grid, the coarse-to-fine bounds and marching cubes use it as any density. The colour
    grid and MLP are :class:`GridField`'s. A new field holds a sphere of 0.8 of the box
    (:meth:`set_distance` replaces it, e.g. with the visual hull of the training masks).
    """

    width: Tensor

    def __init__(self, aabb: Tensor, *, width: float = 1.0, **kwargs):
        super().__init__(aabb, **kwargs)
        r = self.res_density
        lin = torch.linspace(-1.0, 1.0, r)
        z, y, x = torch.meshgrid(lin, lin, lin, indexing="ij")
        with torch.no_grad():
            self.density_grid.copy_(((x * x + y * y + z * z).sqrt() - 0.8) * (r - 1) / 2)
        self.register_buffer("width", torch.tensor(float(width)))

    def _per_world(self) -> float | Tensor:
        return (self.res_density / 2.0) / _box_scale(self.aabb)

    def _frontal_density(self, sdf: Tensor) -> Tensor:
        return torch.sigmoid(-sdf / self.width) / self.width

    def sdf(self, xyz_world: Tensor) -> Tensor:
        """Signed distance (n,) in voxels at world points (n, 3)."""
        return self._sample(self.density_grid, normalize_to_box(xyz_world, self.aabb)).squeeze(-1)

    def density(self, xyz_world: Tensor) -> Tensor:
        return self._frontal_density(self.sdf(xyz_world)) * self._per_world()

    def zero_level_density(self) -> float:
        """:meth:`density` on the zero level (marching cubes' iso-level for this field)."""
        return float(0.5 / self.width * self._per_world())

    def interval_thickness(self, pts_edges: Tensor) -> Tensor:
        """Optical thickness (m, k) of the intervals between the points ``pts_edges (m, k + 1, 3)``
        along each ray (:func:`nerf.volrend.sdf_interval_thickness`)."""
        from nerf.volrend import sdf_interval_thickness

        m, k1, _ = pts_edges.shape
        return sdf_interval_thickness(self.sdf(pts_edges.reshape(-1, 3)).view(m, k1), 1.0 / self.width)

    @torch.no_grad()
    def cell_max_density(self, resolution: int) -> Tensor:
        """As :meth:`GridField.cell_max_density`: the density falls with the distance, so its
        maximum over a cell is at the smallest distance, which trilinear reads take at a vertex."""
        neg = -self.density_grid[0, 0]
        for axis in range(3):
            neg = _window_max(neg, axis, resolution)
        return self._frontal_density(-neg.permute(2, 1, 0).contiguous()) * self._per_world()

    @torch.no_grad()
    def set_distance(self, sdf_voxels: Tensor) -> None:
        """Replace the distance grid: ``sdf_voxels (r, r, r)`` indexed ``[z, y, x]``, in voxels."""
        self.density_grid.copy_(sdf_voxels.to(self.density_grid).view_as(self.density_grid))

    @torch.no_grad()
    def resample(self, res_density: int, res_color: int) -> None:
        """As :meth:`GridField.resample`, the distance rescaled to the new voxels."""
        if res_density != self.res_density:
            ratio = (res_density - 1) / (self.res_density - 1)
            g = F.interpolate(self.density_grid, size=(res_density,) * 3, mode="trilinear", align_corners=True)
            self.density_grid = nn.Parameter((g * ratio).contiguous())
            self.res_density = res_density
        super().resample(res_density, res_color)

    def eikonal_loss(self, crop: int = 0, generator: torch.Generator | None = None) -> Tensor:
        """Mean of ``(|grad s| - 1)^2`` over the grid's interior vertices (central differences, in
        voxels); ``crop > 0``: on a random ``crop^3`` block, as :meth:`GridField.tv_loss`."""
        g = self._block(crop, generator)
        if min(g.shape) < 3:  # no interior vertex
            return g.sum() * 0.0
        gz = 0.5 * (g[2:, 1:-1, 1:-1] - g[:-2, 1:-1, 1:-1])
        gy = 0.5 * (g[1:-1, 2:, 1:-1] - g[1:-1, :-2, 1:-1])
        gx = 0.5 * (g[1:-1, 1:-1, 2:] - g[1:-1, 1:-1, :-2])
        norm = torch.sqrt(gx * gx + gy * gy + gz * gz + 1e-12)
        return ((norm - 1.0) ** 2).mean()


def grid_read(grid: Tensor, x: Tensor, split: int | None = None) -> Tensor:
    """Trilinear read of ``grid (1, c, d, h, w)`` at normalised coordinates ``x (n, 3)`` -> (n, c).

    As ``F.grid_sample(..., align_corners=True, padding_mode="border")``: ``x[:, 0]`` indexes
    ``w``, ``x[:, 2]`` indexes ``d``. On the CPU two things make it faster (bench/bench_speed.py):

    * PyTorch's CPU ``grid_sampler_3d`` parallelises over the batch dimension only, so one grid of
      batch 1 runs on one core: the points are split into ``split`` (default: the number of torch
      threads) batches over the same grid (``expand``, no copy);
    * its backward fills and reduces a gradient of the full (expanded) grid per call; here the
      backward scatters the 8 corner weights of each point into one gradient (``TrilinearRead``).

    Same values and gradients (tests/test_nerf_fields.py checks both against ``grid_sample``).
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


def _window_max(values: Tensor, axis: int, n_cells: int) -> Tensor:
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
