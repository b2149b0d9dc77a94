"""Marching cubes on a density field: the grid over the scene box, its default level (library).

The mesh of a trained run (calibrated level, cleaning, colours) is :mod:`eval.mesh`; the
``eval mesh`` command is :mod:`eval.commands.mesh`.

Choices
-------
Grid
    ``res`` points per axis from ``aabb[0]`` to ``aabb[1]`` inclusive, so the voxel size is
    ``(aabb[1] - aabb[0]) / (res - 1)`` per axis. With ``pad=True`` one layer of zero density is
    added on every side, so a surface that touches the box is closed (watertight).
Default level
    Without a calibrated level (:func:`eval.mesh.calibrated_level`), it is the density at which
    one voxel of material has opacity ``1 - exp(-sigma * voxel) = 0.5``: ``sigma = ln 2 / voxel``,
    where ``voxel`` is the mean of the three voxel edge lengths (world units)
    (:func:`default_level`). ``level`` overrides it.
Occupancy
    Points in cells that the occupancy grid or the space carving calls empty are empty
    (:func:`occupancy_mask`).
NaN / Inf densities
    NaN and -Inf are treated as 0 (empty) and +Inf as 1e30, with a ``RuntimeWarning`` giving the
    count; the extraction goes on.
No surface
    An empty or constant grid, or a level outside the open interval (min, max) of the grid,
    raises ``ValueError("no surface at level L: density range [a, b] ...")``; the ``eval mesh``
    command reports it as the one-line error of ``--run``.
Orientation
    Faces are wound so that normals point from high density to low (outward for an object).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import numpy as np

from eval.flood_fill import fill_interior


def default_level(aabb, res: int) -> float:
    """``ln 2 / voxel``: the density whose one-voxel opacity is 0.5.

    Parameters
    ----------
    aabb : (2, 3) float
        Grid box in world units.
    res : int
        Grid points per axis.
    """
    aabb = np.asarray(aabb, dtype=np.float64)
    voxel = float(np.mean((aabb[1] - aabb[0]) / (res - 1)))
    return math.log(2.0) / voxel


class GridDensity:
    """Trilinear interpolation of a density grid: ``density(xyz (n, 3) tensor) -> (n,)``.

    ``grid (nx, ny, nz)`` holds the density at the points ``axes[d]`` (evenly spaced, corners
    included, as :func:`density_grid` returns); outside the grid the density is 0.
    """

    def __init__(self, grid: np.ndarray, axes: list[np.ndarray]):
        import torch

        self.grid = torch.from_numpy(np.ascontiguousarray(grid, np.float32)).permute(2, 1, 0)[None, None]
        self.lo = torch.tensor([a[0] for a in axes], dtype=torch.float32)
        self.hi = torch.tensor([a[-1] for a in axes], dtype=torch.float32)

    def density(self, xyz):
        import torch
        from torch.nn import functional as F

        x = xyz.to(self.grid.device, torch.float32)
        u = (x - self.lo) / (self.hi - self.lo) * 2.0 - 1.0
        out = F.grid_sample(
            self.grid, u.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="zeros", align_corners=True
        )
        return out.view(-1)


def check_aabb(aabb) -> np.ndarray:
    """``aabb`` (array or tensor) as a (2, 3) float64 ``[min, max]`` box; ValueError unless finite with max > min."""
    if hasattr(aabb, "detach"):
        aabb = aabb.detach().cpu().numpy()
    a = np.asarray(aabb, dtype=np.float64)
    if a.shape != (2, 3) or not np.all(np.isfinite(a)) or not np.all(a[1] > a[0]):
        raise ValueError(f"aabb must be a finite (2, 3) [min, max] box with max > min, got {a.tolist()}")
    return a


def occupancy_mask(occupancy, axes: list[np.ndarray]) -> np.ndarray:
    """Grid points that can hold surface: inside an occupied cell dilated by one cell.

    Parameters
    ----------
    occupancy : OccupancyGrid
        ``.aabb (2, 3)``, ``.binary (R, R, R)`` bool indexed ``[ix, iy, iz]``.
    axes : list of three (res,) float arrays
        Grid coordinates along x, y, z (world units).

    Returns
    -------
    (res_x, res_y, res_z) bool
    """
    from scipy import ndimage

    b = occupancy.binary
    b = b.detach().cpu().numpy() if hasattr(b, "detach") else np.asarray(b)
    b = ndimage.binary_dilation(b.astype(bool), structure=np.ones((3, 3, 3), bool))
    oa = check_aabb(occupancy.aabb)
    idx, valid = [], []
    for d in range(3):
        r = b.shape[d]
        cell = (oa[1, d] - oa[0, d]) / r
        f = (axes[d] - oa[0, d]) / cell
        ok = (f >= -1e-6) & (f <= r + 1e-6)
        i = np.clip(np.floor(f).astype(np.int64), 0, r - 1)
        idx.append(i)
        valid.append(ok)
    m = b[np.ix_(idx[0], idx[1], idx[2])]
    m &= valid[0][:, None, None] & valid[1][None, :, None] & valid[2][None, None, :]
    hull = getattr(occupancy, "hull", None)
    if hull is not None:  # space carving: cells some training view sees through stay empty
        hull = hull.detach().cpu().numpy() if hasattr(hull, "detach") else np.asarray(hull)
        m &= hull.astype(bool)[np.ix_(idx[0], idx[1], idx[2])]
    return m


def _query(fn: Callable, pts: np.ndarray, device) -> np.ndarray:
    import torch

    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32)).to(device)
        out = fn(x)
    out = out.detach().float().cpu().numpy() if hasattr(out, "detach") else np.asarray(out)
    out = out.reshape(-1) if out.ndim == 2 and out.shape[1] == 1 else out
    if out.shape != (len(pts),):
        raise ValueError(f"density_fn returned shape {out.shape} for {len(pts)} points; expected ({len(pts)},)")
    return out


def density_grid(
    density_fn: Callable,
    aabb,
    res: int = 256,
    chunk: int = 2**18,
    occupancy=None,
    progress: bool = True,
    device="cpu",
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Query the density on a ``res^3`` grid of points over ``aabb`` (corners included).

    Parameters
    ----------
    density_fn : callable
        ``(N, 3) float32 tensor xyz_world -> (N,) sigma``.
    aabb : (2, 3) float
    res : int
        Points per axis (>= 2).
    chunk : int
        Points per call of ``density_fn``.
    occupancy : OccupancyGrid or None
        When given, only points in occupied cells (dilated by one) are queried; others are 0.

    Returns
    -------
    grid : (res, res, res) float32
        Indexed ``[ix, iy, iz]``; NaN/Inf replaced (see the module docstring).
    axes : list of three (res,) float64
    """
    from tqdm import tqdm

    aabb = check_aabb(aabb)
    if int(res) < 2:
        raise ValueError(f"res must be >= 2, got {res}")
    res = int(res)
    axes = [np.linspace(aabb[0, d], aabb[1, d], res) for d in range(3)]
    grid = np.zeros((res, res, res), np.float32)
    if occupancy is not None:
        todo = np.flatnonzero(occupancy_mask(occupancy, axes))
    else:
        todo = None
    n = res**3 if todo is None else len(todo)
    with tqdm(total=n, desc="density", unit="pt", disable=not progress, leave=False) as bar:
        flat = grid.reshape(-1)
        for s in range(0, n, chunk):
            ids = np.arange(s, min(s + chunk, n)) if todo is None else todo[s : s + chunk]
            i, j, k = np.unravel_index(ids, grid.shape)
            pts = np.stack([axes[0][i], axes[1][j], axes[2][k]], -1)
            flat[ids] = _query(density_fn, pts, device)
            bar.update(len(ids))
    bad_nan = ~np.isfinite(grid)
    if bad_nan.any():
        warnings.warn(
            f"density grid has {int(bad_nan.sum())} NaN/Inf values; NaN and -Inf treated as 0, +Inf as 1e30",
            RuntimeWarning,
            stacklevel=2,
        )
        np.nan_to_num(grid, copy=False, nan=0.0, posinf=1e30, neginf=0.0)
    return grid, axes


def marching_cubes_grid(
    grid: np.ndarray,
    axes: list[np.ndarray],
    level: float,
    pad: bool = True,
    fill: bool = False,
    close: int = 0,
):
    """Marching cubes on a density grid, vertices in world coordinates, normals outward.

    Parameters
    ----------
    grid : (nx, ny, nz) float
        Density at the points ``axes[0][i], axes[1][j], axes[2][k]``.
    axes : list of three evenly spaced (n,) float arrays
    level : float
    pad : bool
        Surround the grid with zero density first (closes surfaces at the box).
    fill : bool
        Extract the outer surface only (:func:`fill_interior`): no closed shells inside solids.

    Returns
    -------
    trimesh.Trimesh
    """
    import trimesh
    from skimage.measure import marching_cubes

    spacing = tuple(float(a[1] - a[0]) for a in axes)
    origin = np.array([a[0] for a in axes], dtype=np.float64)
    vol = grid
    if pad:
        vol = np.pad(grid, 1, mode="constant", constant_values=0.0)
        origin = origin - np.array(spacing)
    lo, hi = float(vol.min()), float(vol.max())
    if not (math.isfinite(level) and lo < level < hi):
        raise ValueError(
            f"no surface at level {level:.6g}: density range [{lo:.6g}, {hi:.6g}] "
            "(pass a level inside the range, or check the field/box)"
        )
    if fill:
        vol = fill_interior(vol, level, close)
    try:
        verts, faces, _, _ = marching_cubes(vol, level=level, spacing=spacing, gradient_direction="ascent")
    except (ValueError, RuntimeError) as e:
        raise ValueError(f"no surface at level {level:.6g}: density range [{lo:.6g}, {hi:.6g}] ({e})") from None
    if len(faces) == 0:
        raise ValueError(f"no surface at level {level:.6g}: density range [{lo:.6g}, {hi:.6g}]")
    verts = verts.astype(np.float64) + origin
    return trimesh.Trimesh(verts, faces, process=False)


def extract_mesh(
    density_fn: Callable,
    aabb,
    res: int = 256,
    level: float | None = None,
    chunk: int = 2**18,
    pad: bool = True,
    occupancy=None,
    progress: bool = True,
    device="cpu",
    fill: bool = False,
):
    """Extract the ``level`` iso-surface of a density field over ``aabb``.

    Parameters
    ----------
    density_fn : callable
        ``(N, 3) float32 tensor xyz_world -> (N,) sigma >= 0`` (e.g. ``model.fine.density``).
    aabb : (2, 3) float
        World box ``[min, max]``.
    res : int
        Grid points per axis.
    level : float or None
        Iso-level; None is :func:`default_level` (``ln 2 / voxel``).
    chunk : int
        Points per density call.
    pad : bool
        Add a zero-density border so that surfaces touching the box are closed.
    occupancy : OccupancyGrid or None
        Query only cells that can hold surface (occupied, dilated by one); others are 0.
    progress : bool
        tqdm bar over the density queries.
    fill : bool
        Outer surface only (:func:`fill_interior`).

    Returns
    -------
    trimesh.Trimesh
        Vertices in world coordinates, faces wound so normals point from high to low density.

    Raises
    ------
    ValueError
        No crossing of ``level`` in the grid (message gives the density range).
    """
    aabb = check_aabb(aabb)
    lvl = default_level(aabb, res) if level is None else float(level)
    grid, axes = density_grid(density_fn, aabb, res, chunk, occupancy, progress, device)
    return marching_cubes_grid(grid, axes, lvl, pad=pad, fill=fill)


__all__ = [
    "GridDensity",
    "check_aabb",
    "default_level",
    "density_grid",
    "extract_mesh",
    "marching_cubes_grid",
    "occupancy_mask",
]
