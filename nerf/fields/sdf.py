"""The SDF field (``--field sdf``): the grid field with a signed distance for its geometry,
rendered as a NeuS surface."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from nerf.fields.base import ParamGroup, check_finite
from nerf.fields.encoding import normalize_to_box
from nerf.fields.grid import GRID_LR_SCALE, GridField, random_block
from nerf.fields.trilinear import cell_max, grid_read

# the distance grid's learning rate = lr * DISTANCE_LR_SCALE: voxels per Adam step at the start
# (100, as the density grids: a noisier surface; was TrainConfig.sdf_lr_scale, set by no run)
DISTANCE_LR_SCALE = 10.0
# weight of the eikonal loss (was TrainConfig.eikonal_weight, set by no run)
EIKONAL_WEIGHT = 0.1
# weight of the curvature loss (the mean |Laplacian| of the distance, per voxel, within
# CURVATURE_BAND voxels of the surface; docs/benchmarks.md, "Curvature and framing views")
CURVATURE_WEIGHT = 0.003
CURVATURE_BAND = 2.0
# the density residual (``residual=True``): its raw start (softplus(-8) = 3e-4 per voxel, nothing
# seen) and the weight of its L1 term (the mean residual density per voxel): the surface explains
# what it can
RESIDUAL_INIT = -8.0
RESIDUAL_WEIGHT = 1e-3


# sdf_width_steps 0: the surface narrows over this part of the training budget (1000 of the
# 3000 default steps, the fixed schedule before it followed the budget)
WIDTH_BUDGET_FRACTION = 1.0 / 3.0


def width_at(step: int, start: float, end: float, steps: int, fraction: float = 1.0) -> float:
    """The surface thickness at ``step``: linear from ``start`` to ``end`` over ``steps``, then
    constant (``TrainConfig.sdf_width_*``); ``steps`` 0: over the first ``WIDTH_BUDGET_FRACTION``
    of the budget, ``fraction`` of which is done."""
    f = step / steps if steps > 0 else fraction / WIDTH_BUDGET_FRACTION
    f = min(1.0, max(0.0, f))
    return start + f * (end - start)


class SDFGridField(GridField):
    """The grid field with a signed distance for its geometry, rendered as a NeuS surface.

    ``distance_grid`` holds the signed distance to the surface in voxels of the grid (negative
    inside; the eikonal loss keeps its gradient at unit length). The renderer's fine pass takes
    each interval's opacity from the distance at its two ends (:meth:`interval_density`, NeuS's
    unbiased opacity) with ``sharpness = 1 / width``; ``width`` (a buffer, in voxels) is how thick
    the surface is, narrowed by training from ``width`` to ``width_end`` over ``width_steps``
    (0: over the first third of the training budget; :meth:`on_step`). :meth:`density` is what a
    ray that crosses the surface head-on sees, ``sigmoid(-s / width) / width`` per voxel: the
    occupancy grid, the coarse-to-fine bounds and marching cubes use it as any density. With
    ``residual``, a density grid at the colour grid's resolution adds to both (what a surface does
    not explain: sub-voxel thin parts, semi-transparency), kept small by an L1 term
    (:meth:`prior_loss`). The colour grid and MLP are :class:`GridField`'s. A new field holds a
    sphere of 0.8 of the box (:meth:`start_from_masks` replaces it with the visual hull of the
    training masks, carved by plane-sweep stereo where ``stereo_carve``; :meth:`set_distance` with
    any distance).
    """

    needs_interval_edges = True
    width: Tensor

    def __init__(
        self,
        aabb: Tensor,
        *,
        width: float = 1.0,
        width_end: float | None = None,
        width_steps: int = 0,
        stereo_carve: bool = False,
        residual: bool = False,
        residual_weight: float = RESIDUAL_WEIGHT,
        **kwargs,
    ):
        super().__init__(aabb, **kwargs)
        self.stereo_carve = bool(stereo_carve)
        self.residual_weight = float(residual_weight)
        # at the colour grid's resolution (half the distance grid's by default): at the distance
        # grid's, its dense gradient and Adam update cost 15-40% of the steps/s
        r = self.color_grid.shape[-1]
        self.residual_grid = nn.Parameter(torch.full((1, 1, r, r, r), RESIDUAL_INIT)) if residual else None
        self.register_buffer("width", torch.tensor(float(width)))
        self.schedule = (float(width), float(width if width_end is None else width_end), int(width_steps))

    def _init_geometry(self, r: int, density_init: float) -> None:
        lin = torch.linspace(-1.0, 1.0, r)
        z, y, x = torch.meshgrid(lin, lin, lin, indexing="ij")
        sphere = ((x * x + y * y + z * z).sqrt() - 0.8) * (r - 1) / 2
        self.distance_grid = nn.Parameter(sphere.view(1, 1, r, r, r).contiguous())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        old = prefix + "density_grid"  # checkpoints saved before the parameter was named for it
        if old in state_dict and prefix + "distance_grid" not in state_dict:
            state_dict[prefix + "distance_grid"] = state_dict.pop(old)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _frontal_density(self, sdf: Tensor) -> Tensor:
        return torch.sigmoid(-sdf / self.width) / self.width

    def sdf(self, xyz_world: Tensor) -> Tensor:
        """Signed distance (n,) in voxels at world points (n, 3)."""
        return grid_read(self.distance_grid, normalize_to_box(xyz_world, self.aabb)).squeeze(-1)

    def _residual_density(self, x_box: Tensor) -> Tensor | None:
        """The density residual (n,) per world unit at box points ``x_box (n, 3)`` in [-1, 1], or
        None without one."""
        if self.residual_grid is None:
            return None
        return torch.nn.functional.softplus(grid_read(self.residual_grid, x_box).squeeze(-1)) * self._per_world()

    def density(self, xyz_world: Tensor) -> Tensor:
        x = normalize_to_box(xyz_world, self.aabb)  # once, for the distance and the residual
        sigma = self._frontal_density(grid_read(self.distance_grid, x).squeeze(-1)) * self._per_world()
        res = self._residual_density(x)
        return sigma if res is None else sigma + res

    def zero_level_density(self) -> float:
        """:meth:`density` on the zero level (marching cubes' iso-level for this field)."""
        return float(0.5 / self.width * self._per_world())

    def mesh_density(self, xyz_world: Tensor, residual_level: float) -> Tensor:
        """The density (n,) that marching cubes extracts at :meth:`zero_level_density`, at world
        points ``xyz_world (n, 3)``: the union of the SDF's solid and the density residual's.

        :meth:`density`, and where the residual alone exceeds ``residual_level`` per voxel of the
        distance grid, the residual scaled so that this level meets the zero level's density.
        The residual holds what the surface does not show (rods thinner than a voxel, semi-
        transparent parts): without it they are in the views but not in the mesh. ``residual_level
        <= 0`` or no residual: :meth:`density`.
        """
        total = self.density(xyz_world)
        res = self._residual_density(normalize_to_box(xyz_world, self.aabb))
        if res is None or residual_level <= 0:
            return total
        return torch.maximum(total, res * (self.zero_level_density() / (residual_level * self._per_world())))

    def interval_thickness(self, pts_edges: Tensor) -> Tensor:
        """Optical thickness (m, k) of the intervals between the points ``pts_edges (m, k + 1, 3)``
        along each ray (:func:`nerf.render.volrend.sdf_interval_thickness`)."""
        from nerf.render.volrend import sdf_interval_thickness

        m, k1, _ = pts_edges.shape
        return sdf_interval_thickness(self.sdf(pts_edges.reshape(-1, 3)).view(m, k1), 1.0 / self.width)

    def interval_density(self, pts_mid: Tensor, pts_edges: Tensor, deltas: Tensor) -> Tensor:
        """NeuS's opacity from the distance at the edges, as the constant density ``tau / delta``."""
        tau = self.interval_thickness(pts_edges)
        res = self._residual_density(normalize_to_box(pts_mid.reshape(-1, 3), self.aabb))
        if res is not None:
            tau = tau + res.view_as(deltas) * deltas
        check_finite(tau, "density")
        return torch.where(deltas > 0, tau / deltas.clamp_min(1e-30), torch.zeros_like(tau))

    def interval_evals(self, n_intervals: int) -> int:
        return n_intervals + 1  # the edges

    @torch.no_grad()
    def cell_max_density(self, resolution: int) -> Tensor:
        """As :meth:`GridField.cell_max_density`: the density falls with the distance, so its
        maximum over a cell is at the smallest distance, which trilinear reads take at a vertex."""
        bound = self._frontal_density(-cell_max(-self.distance_grid[0, 0], resolution)) * self._per_world()
        if self.residual_grid is not None:  # the sum's maximum is at most the sum of the maxima
            raw = cell_max(self.residual_grid[0, 0], resolution)
            bound = bound + torch.nn.functional.softplus(raw) * self._per_world()
        return bound

    @torch.no_grad()
    def hidden_cells(self, resolution: int, transmittance: float) -> Tensor | None:
        """The cells deeper inside the solid than ``width * log(2 / transmittance)`` voxels at
        every vertex (the wider of the current width and the schedule's last, so that marks made
        now still hold while a widening schedule runs until the next update).

        Why no ray sees past them: NeuS's opacity multiplies a ray's transmittance by
        ``Phi(s_end / w) / Phi(s_start / w)`` where the distance falls and by 1 where it rises
        (``Phi`` the sigmoid), so from a start outside (``Phi >= 1/2``) the light left at a point
        of distance ``s`` is at most ``2 Phi(s / w) < 2 exp(s / w)``, below ``transmittance``
        there; the residual's density only lowers it. Trilinear reads take their largest value at
        a vertex, so the bound holds over the whole cell."""
        if transmittance <= 0 or transmittance >= 1:
            return None
        depth = max(float(self.width), self.schedule[1]) * math.log(2.0 / transmittance)
        return cell_max(self.distance_grid[0, 0], resolution) < -depth

    @torch.no_grad()
    def set_distance(self, sdf_voxels: Tensor) -> None:
        """Replace the distance grid: ``sdf_voxels (r, r, r)`` indexed ``[z, y, x]``, in voxels."""
        self.distance_grid.copy_(sdf_voxels.to(self.distance_grid).view_as(self.distance_grid))

    def start_from_masks(self, c2w: Tensor, intrinsics: Tensor, alpha: Tensor, rgb: Tensor | None = None) -> str:
        """Start from the visual hull of the training masks (``nerf.fields.hull``), where it has a
        surface on the grid, else keep the sphere; with ``stereo_carve`` and the images' colours
        ``rgb (n, h, w, 3)``, the hull carved by plane-sweep stereo (``nerf.fields.stereo``)."""
        if self.stereo_carve and rgb is not None:
            from nerf.fields.stereo import stereo_hull_sdf

            rgba = torch.cat([rgb, alpha[..., None]], dim=-1)
            found = stereo_hull_sdf(rgba, c2w, intrinsics, self.aabb, self.res_density)
            sdf, facts = found if found is not None else (None, {})
        else:
            from nerf.fields.hull import visual_hull_sdf

            sdf, facts = visual_hull_sdf(c2w, intrinsics, alpha, self.aabb, self.res_density), {}
        if sdf is None:
            return "sdf field: the masks' visual hull has no surface on the grid; starting from a sphere"
        self.set_distance(sdf)
        inside = 100 * float((sdf < 0).float().mean())
        said = f"sdf field: starts from the visual hull of the training masks ({inside:.1f}% of the box)"
        if facts:
            carved = 100 * facts["carved_vertices"] / max(1, facts["hull_vertices"])
            said += (
                f"; stereo carved {carved:.1f}% of it ({facts['consistent_pixels']} consistent depths of"
                f" {facts['swept_pixels']} pixels whose hull disagrees with their neighbours)"
            )
        return said

    def start_from_inside(self, inside: Tensor, what: str) -> str:
        """Start from the signed distance of the grid vertices ``inside (r, r, r)`` (bool,
        ``[z, y, x]``, :func:`nerf.fields.hull.mesh_inside`) of ``what``; ValueError where the set
        has no boundary on the grid (nothing or everything inside)."""
        from nerf.fields.hull import signed_distance

        sdf = signed_distance(inside)
        if sdf is None:
            share = "every" if bool(inside.all()) else "no"
            raise ValueError(f"{what} has {share} vertex of the {self.res_density}^3 grid inside it")
        self.set_distance(sdf)
        return f"sdf field: starts from the inside of {what} ({100 * float(inside.float().mean()):.1f}% of the box)"

    def on_step(self, step: int, fraction: float) -> None:
        self.width.fill_(width_at(step, *self.schedule, fraction=fraction))

    def param_groups(self) -> list[ParamGroup]:
        rest = [p for n, p in self.named_parameters() if n not in ("distance_grid", "color_grid", "residual_grid")]
        grids = [self.color_grid] + ([self.residual_grid] if self.residual_grid is not None else [])
        return [
            ParamGroup("grid", grids, GRID_LR_SCALE),
            ParamGroup("distance", [self.distance_grid], DISTANCE_LR_SCALE),
            ParamGroup("mlp", rest, 1.0),
        ]

    def smoothness_loss(self, crop: int, generator) -> None:
        return None  # the distance is kept smooth by the eikonal and curvature terms (prior_loss)

    def prior_loss(self, crop: int, generator) -> Tensor:
        """On a random ``crop^3`` block of the distance grid, ``EIKONAL_WEIGHT`` times the eikonal
        term and ``CURVATURE_WEIGHT`` times the curvature term (:func:`eikonal_and_curvature`); with
        the residual, its L1 term on a random block of it."""
        eikonal, curvature = eikonal_and_curvature(random_block(self.distance_grid[0, 0], crop, generator))
        loss = EIKONAL_WEIGHT * eikonal + CURVATURE_WEIGHT * curvature
        if self.residual_grid is not None and self.residual_weight > 0:
            block = random_block(self.residual_grid[0, 0], crop, generator)
            loss = loss + self.residual_weight * torch.nn.functional.softplus(block).mean()
        return loss

    def eikonal_loss(self, crop: int = 0, generator: torch.Generator | None = None) -> Tensor:
        """Mean of ``(|grad s| - 1)^2`` over the grid's interior vertices (central differences, in
        voxels); ``crop > 0``: on a random ``crop^3`` block, as :meth:`GridField.tv_loss`."""
        return eikonal_and_curvature(random_block(self.distance_grid[0, 0], crop, generator))[0]


def eikonal_and_curvature(g: Tensor, band: float = CURVATURE_BAND) -> tuple[Tensor, Tensor]:
    """The distance grid's two priors on a block ``g (a, b, c)`` of it, in voxels.

    Returns the eikonal term, the mean of ``(|grad s| - 1)^2`` over the block's interior vertices
    (central differences), and the curvature term, the mean ``|Laplacian s|`` (the 7-point
    stencil) over the interior vertices within ``band`` voxels of the surface (``|s| < band``).
    A distance's Laplacian is the sum of its principal curvatures (``2 / r`` on a sphere of
    radius ``r``), so the L1 term smooths ridges and dents that nothing in the images supports and
    leaves the few creases they do. Both are 0 (with a gradient) where the block has no interior
    vertex, or no vertex in the band.
    """
    if min(g.shape) < 3:
        zero = g.sum() * 0.0
        return zero, zero
    c = g[1:-1, 1:-1, 1:-1]
    zp, zm = g[2:, 1:-1, 1:-1], g[:-2, 1:-1, 1:-1]
    yp, ym = g[1:-1, 2:, 1:-1], g[1:-1, :-2, 1:-1]
    xp, xm = g[1:-1, 1:-1, 2:], g[1:-1, 1:-1, :-2]
    gz, gy, gx = 0.5 * (zp - zm), 0.5 * (yp - ym), 0.5 * (xp - xm)
    eikonal = ((torch.sqrt(gx * gx + gy * gy + gz * gz + 1e-12) - 1.0) ** 2).mean()
    laplacian = zp + zm + yp + ym + xp + xm - 6.0 * c
    near = (c.detach().abs() < band).to(g.dtype)
    curvature = (laplacian.abs() * near).sum() / near.sum().clamp_min(1.0)
    return eikonal, curvature
