"""An occupancy grid over the scene box, to skip empty space (nerfacc ``OccGridEstimator`` style).

The grid keeps a decaying maximum of the density at one jittered point per cell
(``max(decay * old, new)``; nerfacc uses decay 0.95 over 20k steps, a CPU run of a few hundred
steps needs the faster 0.5 so that early fog is forgotten quickly); a
cell is occupied when its optical thickness over one cell, ``sigma * cell_size``, exceeds
``min(threshold, mean over cells)``, grown by one cell (``dilate``); all cells are occupied
until the first update. ``behind`` marks the occupied cells that a ray from outside reaches with
less than ``behind_transmittance`` of its light left, whatever its path (a field's
``hidden_cells``: deep inside an SDF's solid); the sparse renderer ends a coarse ray at the first
such cell. Cells are indexed ``[ix, iy, iz]``; cell
``(i, j, k)`` covers ``aabb_min + (i..i+1, j..j+1, k..k+1) * cell_size``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from nerf.fields.hull import frames_object
from nerf.render.rays import world_to_pixels


class OccupancyGrid(nn.Module):
    aabb: Tensor  # (2, 3)
    density: Tensor  # (r, r, r) decaying max of sigma per cell, NaN until measured
    binary: Tensor  # (r, r, r) bool, occupied (grown by one cell)
    hull: Tensor  # (r, r, r) bool, inside the visual hull of the training masks
    behind: Tensor  # (r, r, r) bool, reached with less than behind_transmittance left (see mark_behind)
    behind_transmittance: Tensor  # () the bound the marks hold for (0: no marks)
    n_updates: Tensor  # () long
    _box: Tensor
    _box_key: tuple[int, int] | None = None

    def __init__(self, aabb: Tensor, resolution: int = 64, threshold: float = 0.01, decay: float = 0.5):
        super().__init__()
        self.resolution = int(resolution)
        self.threshold = float(threshold)
        self.decay = float(decay)
        r = self.resolution
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).clone())
        self.register_buffer("density", torch.full((r, r, r), float("nan")))  # nan: not measured
        self.register_buffer("binary", torch.ones((r, r, r), dtype=torch.bool))
        self.register_buffer("hull", torch.ones((r, r, r), dtype=torch.bool))  # see carve()
        self.register_buffer("behind", torch.zeros((r, r, r), dtype=torch.bool))  # see mark_behind()
        self.register_buffer("behind_transmittance", torch.zeros(()))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.long))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints saved before the marks existed: no cell is marked
        for name in ("behind", "behind_transmittance"):
            if prefix + "density" in state_dict and prefix + name not in state_dict:
                state_dict[prefix + name] = getattr(self, name).clone().zero_()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @property
    def cell_size(self) -> Tensor:
        return (self.aabb[1] - self.aabb[0]) / self.resolution

    def cell_index(self, xyz: Tensor) -> tuple[Tensor, Tensor]:
        """Integer cell index (n, 3) of world points (n, 3), and whether each is inside the box."""
        u = (xyz - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        inside = ((u >= 0) & (u <= 1)).all(dim=-1)
        idx = (u * self.resolution).long().clamp(0, self.resolution - 1)
        return idx, inside

    def _lookup(self, cells: Tensor, xyz: Tensor) -> Tensor:
        """bool (n,): the points ``xyz (n, 3)`` lie inside the box in a cell set in ``cells (r, r, r)``."""
        idx, inside = self.cell_index(xyz)
        return cells[idx[:, 0], idx[:, 1], idx[:, 2]] & inside

    def occupied(self, xyz: Tensor) -> Tensor:
        """bool (n,): the point lies in an occupied cell inside the box."""
        return self._lookup(self.binary, xyz)

    def is_behind(self, xyz: Tensor) -> Tensor:
        """bool (n,): the point lies in a cell marked ``behind`` inside the box."""
        return self._lookup(self.behind, xyz)

    def behind_marks_hold(self, transmittance: float) -> bool:
        """Whether cells are marked for a bound that an early stop at ``transmittance`` accepts
        (``transmittance >= behind_transmittance > 0``): a render that asks for more of the light
        (a smaller early stop, or none) reads no mark."""
        bound = float(self.behind_transmittance)  # float32: 1e-3 is stored as 1.0000000475e-3
        return bound > 0 and transmittance >= bound * (1 - 1e-6) and bool(self.behind.any())

    @torch.no_grad()
    def mark_behind(self, hidden: Tensor | None, transmittance: float) -> None:
        """Store the cells ``hidden (r, r, r)`` (bool, indexed ``[ix, iy, iz]``) that a ray from
        outside reaches with less than ``transmittance`` left (``Field.hidden_cells``), restricted
        to the occupied ones; None or ``transmittance <= 0`` clears the marks."""
        if hidden is None or transmittance <= 0:
            self.behind.zero_()
            self.behind_transmittance.zero_()
            return
        self.behind.copy_(hidden.to(self.behind.device) & self.binary)
        self.behind_transmittance.fill_(float(transmittance))

    def occupied_box(self) -> Tensor:
        """The box (2, 3) around every occupied cell (the whole box while all are occupied).

        Rays are clipped to it: a ray that misses it needs no sample at all. Cached until the
        grid changes.
        """
        key = (int(self.n_updates), self.binary.data_ptr())
        if self._box_key != key:
            r = self.resolution
            lo = torch.zeros(3, dtype=torch.long, device=self.binary.device)
            hi = torch.full((3,), r, dtype=torch.long, device=self.binary.device)
            if bool(self.binary.any()):
                xy, z = self.binary.any(dim=2), self.binary.any(dim=1).any(dim=0)
                for axis, used in enumerate((xy.any(dim=1), xy.any(dim=0), z)):
                    idx = used.nonzero().squeeze(1)
                    lo[axis], hi[axis] = idx[0], idx[-1] + 1
            self._box = torch.stack([self.aabb[0] + lo * self.cell_size, self.aabb[0] + hi * self.cell_size])
            self._box_key = key
        return self._box

    def occupied_fraction(self) -> float:
        return float(self.binary.float().mean())

    def update_every_n_steps(self, step: int, update: Callable[[], None], n: int = 8, warmup: int = 16) -> bool:
        """Run ``update()`` (one of the refreshes below) when ``step`` is due: from ``warmup`` on,
        every ``n`` steps (nerfacc's ``update_every_n_steps``). Returns whether it ran."""
        if step < warmup or step % n != 0:
            return False
        update()
        return True

    @torch.no_grad()
    def update(
        self,
        density_fn: Callable[[Tensor], Tensor],
        generator: torch.Generator | None = None,
        chunk: int = 2**17,
        reduce: Callable[[Tensor], Tensor] | None = None,
    ) -> None:
        """Measure every cell once at a jittered point and refresh ``binary``.

        ``density_fn`` maps world points (n, 3) to sigma (n,) (per world unit). ``reduce``, if
        given, combines the new densities (r, r, r) of every training process before they are
        used (data-parallel training passes an all-reduce max, so all ranks keep one grid).
        """
        r = self.resolution
        dev = self.aabb.device
        ii, jj, kk = torch.meshgrid(*(torch.arange(r, device=dev),) * 3, indexing="ij")
        idx = torch.stack([ii, jj, kk], dim=-1).reshape(-1, 3).float()
        jitter = torch.rand(idx.shape, device=dev, generator=generator)
        xyz = self.aabb[0] + (idx + jitter) * self.cell_size
        sig = torch.cat([density_fn(xyz[i : i + chunk]).float() for i in range(0, xyz.shape[0], chunk)])
        self._refresh(sig.reshape(r, r, r), reduce)

    @torch.no_grad()
    def update_from_max(self, cell_density: Tensor, reduce: Callable[[Tensor], Tensor] | None = None) -> None:
        """Refresh ``binary`` from a bound on the density over each cell (no sampling).

        ``cell_density (r, r, r)`` is the largest density in each cell (e.g.
        ``GridField.cell_max_density``): a cell whose bound is below the threshold cannot hold
        surface, so none is ever switched off by an unlucky sample point. ``reduce`` as in
        :meth:`update`.
        """
        self._refresh(cell_density.float(), reduce)

    def _refresh(self, sig: Tensor, reduce: Callable[[Tensor], Tensor] | None) -> None:
        sig = torch.nan_to_num(sig, nan=0.0, posinf=1e10)
        if reduce is not None:
            sig = reduce(sig)
        old = self.density
        new = torch.where(torch.isnan(old), sig, torch.maximum(old * self.decay, sig))
        self.density.copy_(new)
        tau = self.density * self.cell_size.amax()
        # as nerfacc: the threshold is min(threshold, mean), so a field that is still empty
        # everywhere (early in training) never switches every cell off
        thre = torch.clamp(tau.mean(), max=self.threshold)
        binary = dilate(tau > thre) & self.hull
        if bool(binary.any()):  # a field that is exactly 0 everywhere keeps the previous grid
            self.binary.copy_(binary)
        self.n_updates += 1

    def cell_centres(self) -> Tensor:
        """World coordinates of every cell centre, (r, r, r, 3) indexed [ix, iy, iz]."""
        r = self.resolution
        dev = self.aabb.device
        ar = torch.arange(r, device=dev, dtype=torch.float32) + 0.5
        g = torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij"), dim=-1)
        return self.aabb[0] + g * self.cell_size

    @torch.no_grad()
    def carve(self, c2w: Tensor, intrinsics: Tensor, alpha: Tensor, near: float) -> float:
        """Space carving from the training images' alpha masks (a visual hull).

        A cell is empty when, in some view that sees it, every pixel its projection can touch has
        alpha 0: the masks dilated by the cell's largest projected radius (at ``near``) plus one
        pixel, so no cell that holds surface is ever carved. A view that frames the whole object
        (:func:`nerf.fields.hull.frames_object`) also empties the cells wholly outside its frustum
        (beside it by more than that radius, or behind the camera). Carved cells stay empty for
        the whole run (``update`` keeps them off). Views without transparent pixels carve nothing.

        Parameters
        ----------
        c2w : (n, 4, 4) OpenGL camera-to-world
        intrinsics : (n, 4) fx, fy, cx, cy in pixels
        alpha : (n, h, w) in [0, 1]
        near : float
            Smallest z-depth at which a camera sees the scene.

        Returns
        -------
        The fraction of cells left in the hull.
        """
        import math

        from torch.nn import functional as F

        n, h, w = alpha.shape
        half_diag = float(self.cell_size.norm()) / 2.0
        reach_px = float(intrinsics[:, :2].max()) * half_diag / max(near, 1e-6)
        if not reach_px < max(h, w):  # a cell's projection covers any image: nothing can be carved
            return float(self.hull.float().mean())
        r_px = int(math.ceil(reach_px)) + 1
        k = 2 * r_px + 1
        hull = self.hull.reshape(-1).clone()
        xyz = self.cell_centres().reshape(-1, 3)
        for i in range(n):
            a = alpha[i]
            if bool((a > 0).all()):
                continue
            framed = frames_object(a)
            a = F.max_pool2d(a[None, None].float(), k, stride=1, padding=r_px)[0, 0]
            u, v, z = world_to_pixels(xyz, c2w[i], intrinsics[i].tolist())
            inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            ui = u.clamp(0, w - 1).long()
            vi = v.clamp(0, h - 1).long()
            empty = inside & (a[vi, ui] <= 0)
            if framed:  # every point of the object projects into this view: the rest is empty
                beside = (z > 1e-6) & ((u < -r_px) | (u > w + r_px) | (v < -r_px) | (v > h + r_px))
                empty |= beside | (z < -half_diag)
            hull &= ~empty
        self.hull.copy_(hull.view_as(self.hull))
        self.binary &= self.hull
        self.n_updates += 1
        return float(self.hull.float().mean())


def dilate(binary: Tensor) -> Tensor:
    """Grow a boolean grid (r, r, r) by one cell along every axis (its 26 neighbours), so that a
    sample in the cell next to an occupied one is kept: a step can cross the corner of a cell
    without a sample point inside it. Separable: a 3-wide OR along each axis in turn."""
    out = binary.clone()
    for axis in range(3):
        grown = out.clone()
        n = out.shape[axis]
        grown.narrow(axis, 1, n - 1).logical_or_(out.narrow(axis, 0, n - 1))
        grown.narrow(axis, 0, n - 1).logical_or_(out.narrow(axis, 1, n - 1))
        out = grown
    return out
