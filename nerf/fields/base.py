"""What every radiance field declares, so that no caller tests a field's class or attributes.

The renderer, the trainer and ``eval`` use a field through :class:`Field` only::

    field.density(xyz_world)     (n, 3) -> sigma (n,)            >= 0, per world unit
    field(xyz_world, dirs_world) (n, 3), (n, 3) unit -> (sigma (n,), rgb (n, 3) in [0, 1])
    field.color(xyz_world, dirs_world) -> rgb (n, 3)
    field.cheap_density          True where density() is a small part of a full evaluation

and what a field needs of the others: its optimiser groups with their learning-rate scales
(:meth:`FieldBase.param_groups`), its regularisers (:meth:`FieldBase.smoothness_loss`,
:meth:`FieldBase.prior_loss`), its per-step schedule (:meth:`FieldBase.on_step`), its start from
the training masks (:meth:`FieldBase.start_from_masks`) or from another field's density
(:meth:`FieldBase.start_from_field`), the opacity of an interval
(:meth:`FieldBase.interval_density`), its grid resolution, per-cell density bound, the cells
no ray sees through (:meth:`FieldBase.hidden_cells`) and the density its mesh is extracted from
(:meth:`FieldBase.mesh_density`).
:class:`FieldBase` gives the defaults of a plain density field.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

from torch import Tensor, nn


class ParamGroup(NamedTuple):
    """Parameters that share a learning rate: ``lr * lr_scale``."""

    name: str
    params: list[nn.Parameter]
    lr_scale: float


def check_finite(x: Tensor, what: str) -> None:
    """Raise ``FloatingPointError`` when ``x`` holds NaN or Inf (``what``: the quantity)."""
    if x.numel() and not bool(x.isfinite().all()):
        raise FloatingPointError(f"{what}: the field returned NaN or Inf")


class Field(Protocol):
    """What the renderer, the trainer and ``eval`` need of a radiance field."""

    cheap_density: bool  # density() costs a small part of a full evaluation (a grid lookup)
    needs_interval_edges: bool  # renders through the sparse sampler's interval edges only (the SDF)
    grid_resolution: int | None  # vertices per side of the density grid (None: no grid)

    def density(self, xyz_world: Tensor) -> Tensor: ...  # (n, 3) -> (n,)

    def color(self, xyz_world: Tensor, dirs_world: Tensor) -> Tensor: ...  # (n, 3), (n, 3) -> (n, 3)

    def __call__(self, xyz_world: Tensor, dirs_world: Tensor) -> tuple[Tensor, Tensor]: ...

    def interval_density(self, pts_mid: Tensor, pts_edges: Tensor, deltas: Tensor) -> Tensor: ...

    def interval_evals(self, n_intervals: int) -> int: ...

    def cell_max_density(self, resolution: int) -> Tensor | None: ...

    def zero_level_density(self) -> float | None: ...

    def mesh_density(self, xyz_world: Tensor, residual_level: float) -> Tensor: ...  # (n, 3) -> (n,)

    def hidden_cells(self, resolution: int, transmittance: float) -> Tensor | None: ...


class FieldBase(nn.Module):
    """The defaults of :class:`Field` for a plain density field (subclasses override)."""

    cheap_density = False
    adam_eps = 1e-8  # the optimiser's eps (the smallest of the model's fields)
    needs_interval_edges = False
    grid_resolution: int | None = None

    def density(self, xyz_world: Tensor) -> Tensor:
        raise NotImplementedError

    def param_groups(self) -> list[ParamGroup]:
        """The optimiser's groups of this field's parameters (default: one, at the base rate)."""
        return [ParamGroup("mlp", list(self.parameters()), 1.0)]

    def smoothness_loss(self, crop: int, generator) -> Tensor | None:
        """The loss that ``TrainConfig.tv_weight`` weighs (the grids' total variation), or None."""
        return None

    def prior_loss(self, crop: int, generator) -> Tensor | None:
        """A loss the field weighs itself (the SDF's eikonal term), or None."""
        return None

    def on_step(self, step: int, fraction: float) -> None:
        """Set the field's own schedule to training step ``step``, ``fraction`` of the budget done
        (``nerf.train.config.budget_fraction``; the SDF's surface width)."""

    def start_from_masks(self, c2w: Tensor, intrinsics: Tensor, alpha: Tensor, rgb: Tensor | None = None) -> str | None:
        """Start the field from the training masks ``alpha (n, h, w)`` (and their colours ``rgb
        (n, h, w, 3)``, straight) seen by cameras ``c2w (n, 4, 4)``, ``intrinsics (n, 4)``;
        returns a line saying what was done, or None."""
        return None

    def start_from_field(self, other: FieldBase) -> str | None:
        """Start the field's density as ``other``'s (the proposal from the surface that the fine
        field started from); returns a line saying what was done, or None (not supported)."""
        return None

    def interval_density(self, pts_mid: Tensor, pts_edges: Tensor, deltas: Tensor) -> Tensor:
        """The constant density ``(m, k)`` over each of ``k`` intervals along ``m`` rays: the
        density at the midpoints ``pts_mid (m, k, 3)``; a field with its own interval opacity (the
        SDF) reads the edges ``pts_edges (m, k + 1, 3)``, ``deltas (m, k)`` the intervals' lengths."""
        m, k = deltas.shape
        if m * k == 0:
            return deltas.new_zeros(m, k)
        sigma = self.density(pts_mid.reshape(-1, 3)).float()
        check_finite(sigma, "density")
        return sigma.view(m, k)

    def interval_evals(self, n_intervals: int) -> int:
        """Points :meth:`interval_density` evaluates for ``n_intervals`` intervals of a ray."""
        return n_intervals

    def cell_max_density(self, resolution: int) -> Tensor | None:
        """The exact largest density in each cell of a ``resolution^3`` grid over the box, indexed
        ``[ix, iy, iz]``; None where the field has no such bound (the occupancy grid samples)."""
        return None

    def zero_level_density(self) -> float | None:
        """The density of the field's surface (marching cubes' iso-level), or None if it has none."""
        return None

    def mesh_density(self, xyz_world: Tensor, residual_level: float) -> Tensor:
        """The density that marching cubes extracts (``eval mesh --method mc``), ``(n, 3) ->
        (n,)``: :meth:`density`; the SDF field adds what its density residual holds above
        ``residual_level`` (:meth:`nerf.fields.sdf.SDFGridField.mesh_density`)."""
        return self.density(xyz_world)

    def hidden_cells(self, resolution: int, transmittance: float) -> Tensor | None:
        """The cells of a ``resolution^3`` grid over the box (bool, indexed ``[ix, iy, iz]``) that
        every ray from outside the surface reaches with less than ``transmittance`` of its light
        left, whatever its path; None where the field cannot bound that (a plain density)."""
        return None
