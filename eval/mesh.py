"""Mesh extraction from a density field: marching cubes on a grid over the scene box (library).

The ``eval mesh`` command (its config, checks and printing) is in :mod:`eval.commands`.

Choices
-------
Grid
    ``res`` points per axis from ``aabb[0]`` to ``aabb[1]`` inclusive, so the voxel size is
    ``(aabb[1] - aabb[0]) / (res - 1)`` per axis. With ``pad=True`` one layer of zero density is
    added on every side, so a surface that touches the box is closed (watertight).
Smoothing
    A trained grid field is noisy at the scale of its voxels (the images constrain the integral of
    the density along rays, not its value at a point), so its iso-surfaces are porous. For a run,
    the sampled grid is smoothed with a Gaussian of ``smooth`` voxels of the field's own density
    grid (0.5 by default), whatever the extraction resolution.
Default level
    For a trained run (``eval mesh --run``), the level is calibrated on the training views, on the
    (smoothed) grid itself: the median, over training rays that hit the object (alpha > 0.99), of
    the density at the first sample where the ray's transmittance falls below
    ``level_transmittance`` (0.95: where the ray starts to meet the surface), see
    :func:`calibrated_level`. A level where rays are already half opaque (0.5) sits inside the
    noisy surface layer and leaves holes through which the outside floods the interior; the
    level where rays start to become opaque closes the outer surface. Without a run (or when no
    ray crosses), it is the density at which one voxel of material has opacity
    ``1 - exp(-sigma * voxel) = 0.5``: ``sigma = ln 2 / voxel``, where ``voxel`` is the mean of the
    three voxel edge lengths (world units) (:func:`default_level`). ``level`` overrides both.
Outer surface
    With ``fill`` (the default for runs) the empty space is flood-filled from outside and every
    region it does not reach is made solid (:func:`fill_interior`): no closed shells inside solid
    objects. Points in cells that the occupancy grid or the space carving calls empty are empty,
    components with fewer than ``min_component_fraction`` of the faces are dropped (floaters) and
    the mesh is decimated to ``faces`` (quadric error, Open3D).
NaN / Inf densities
    NaN and -Inf are treated as 0 (empty) and +Inf as 1e30, with a ``RuntimeWarning`` giving the
    count; the extraction goes on.
No surface
    An empty or constant grid, or a level outside the open interval (min, max) of the grid,
    raises ``ValueError("no surface at level L: density range [a, b] ...")``; the ``eval mesh``
    command (:mod:`eval.commands`) reports it as the one-line error of ``--run``.
Orientation
    Faces are wound so that normals point from high density to low (outward for an object).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import numpy as np

from nerfkit.errors import UserError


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


def calibrated_level(
    model, field, frames, n_rays: int = 8192, n_samples: int = 256, seed: int = 0, transmittance: float = 0.5
) -> float | None:
    """Density at which the field becomes opaque along the training rays (see module docstring).

    Parameters
    ----------
    model : NeRFModel (for ``aabb``, ``near``, ``far``)
    field : anything with ``density(xyz (n, 3)) -> (n,)`` (a field, or :class:`GridDensity`)
    frames : datagen.dataset.Frames of the training split
    transmittance : float
        The crossing whose density is taken (0.5: where rays are half opaque).
    Returns None when no ray's transmittance falls below ``transmittance``.
    """
    import torch

    from nerf.render.rays import camera_rays, ray_aabb
    from nerf.render.volrend import render_transmittance

    dev = model.aabb.device
    alpha = torch.from_numpy(frames.images[..., 3]).reshape(-1)
    cand = (alpha > 0.99).nonzero().squeeze(-1)
    if cand.numel() == 0:
        return None
    g = torch.Generator().manual_seed(seed)
    pick = cand[torch.randperm(cand.numel(), generator=g)[:n_rays]]
    hw = frames.height * frames.width
    img, pix = pick // hw, pick % hw
    u = (pix % frames.width).float() + 0.5
    v = (pix // frames.width).float() + 0.5
    c2w = torch.from_numpy(frames.c2w)[img]
    K = torch.from_numpy(np.stack([frames.fx, frames.fy, frames.cx, frames.cy], -1))[img]
    o, d = camera_rays(c2w, K[:, 0], K[:, 1], K[:, 2], K[:, 3], u, v)
    o, d = o.to(dev), d.to(dev)
    t_near, t_far, hit = ray_aabb(o, d, model.aabb, model.near, model.far)
    edges = t_near[:, None] + (t_far - t_near)[:, None] * torch.linspace(0, 1, n_samples + 1, device=dev)
    t = 0.5 * (edges[:, 1:] + edges[:, :-1])
    with torch.no_grad():
        pts = (o[:, None] + t[..., None] * d[:, None]).reshape(-1, 3)
        sig = torch.cat([field.density(pts[i : i + 2**18]).float() for i in range(0, pts.shape[0], 2**18)])
        sig = torch.nan_to_num(sig, nan=0.0, posinf=1e30).view_as(t) * hit[:, None]
        trans = render_transmittance(sig, edges[:, 1:] - edges[:, :-1])
        below = trans < transmittance
        ok = below.any(-1)
        if not bool(ok.any()):
            return None
        k = below.float().argmax(-1)
        # the first sample past the crossing: the density there is where the surface rises
        s = sig.gather(1, k[:, None]).squeeze(-1)[ok]
        s = s[s > 0]
        if s.numel() == 0:
            return None
        return float(s.median())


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


def _check_aabb(aabb) -> np.ndarray:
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
    oa = _check_aabb(occupancy.aabb)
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

    aabb = _check_aabb(aabb)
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


def fill_interior(grid: np.ndarray, level: float, close: int = 0) -> np.ndarray:
    """Fill every region below ``level`` that is not connected to the grid's border.

    The density inside a solid object is never observed by a camera, so it may be low there,
    and the iso-surface then has closed shells inside the solid. Flood-filling the empty space
    from outside (face-connected points below ``level`` reached from the border) and raising every
    other point to at least ``level`` leaves one surface: the outer one. Points on the outer
    surface keep their values, so the surface is where it was.

    Parameters
    ----------
    grid : (nx, ny, nz) float
    level : float

    Returns
    -------
    (nx, ny, nz) float, a new array; equal to ``grid`` wherever the flood from outside reaches.
    """
    from scipy import ndimage

    empty = grid < level
    core = ndimage.binary_erosion(empty, iterations=close, border_value=1) if close > 0 else empty
    labels, n = ndimage.label(core)  # face connectivity: a pocket is outside only if open
    if n == 0:
        return grid.copy()
    border = np.unique(
        np.concatenate(
            [
                labels[[0, -1]].ravel(),
                labels[:, [0, -1]].ravel(),
                labels[:, :, [0, -1]].ravel(),
            ]
        )
    )
    outside = np.isin(labels, border[border > 0])
    if close > 0:  # grow the outside back into the empty space it was eroded from
        outside = ndimage.binary_dilation(outside, iterations=close, mask=empty)
    out = grid.copy()
    out[empty & ~outside] = max(float(grid.max()), level)
    return out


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
    aabb = _check_aabb(aabb)
    lvl = default_level(aabb, res) if level is None else float(level)
    grid, axes = density_grid(density_fn, aabb, res, chunk, occupancy, progress, device)
    return marching_cubes_grid(grid, axes, lvl, pad=pad, fill=fill)


def clean_mesh(
    mesh,
    keep_largest: bool = False,
    min_component_faces: int = 0,
    min_component_fraction: float = 0.0,
):
    """Drop small connected components (floaters).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    keep_largest : bool
        Keep only the component with the most faces.
    min_component_faces : int
        Drop components with fewer faces than this.
    min_component_fraction : float
        Drop components with fewer than this fraction of all faces.

    Returns
    -------
    trimesh.Trimesh
        A new mesh (unreferenced vertices removed); the input when nothing is dropped.
    """
    import trimesh

    nf = len(mesh.faces)
    if nf == 0 or not (keep_largest or min_component_faces > 0 or min_component_fraction > 0):
        return mesh
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=nf)
    counts = np.bincount(labels)
    if keep_largest:
        keep = labels == int(np.argmax(counts))
    else:
        thresh = max(int(min_component_faces), math.ceil(min_component_fraction * nf))
        keep = counts[labels] >= thresh
    if keep.all():
        return mesh
    if not keep.any():
        raise ValueError(f"cleaning removed every face (largest component has {int(counts.max())} of {nf} faces)")
    out = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    if mesh.visual.kind == "vertex":
        out.visual.vertex_colors = mesh.visual.vertex_colors
    out.remove_unreferenced_vertices()
    return out


def decimate(mesh, n_faces: int):
    """Quadric-error decimation (Open3D's ``simplify_quadric_decimation``) to about ``n_faces``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    n_faces : int
        Target face count (> 0); a mesh with no more faces is returned as it is.

    Returns
    -------
    trimesh.Trimesh without colours (colour the decimated mesh, see :func:`color_vertices`).
    """
    import open3d as o3d
    import trimesh

    if n_faces <= 0:
        raise ValueError(f"n_faces must be positive, got {n_faces}")
    if len(mesh.faces) <= n_faces:
        return mesh
    om = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    om = om.simplify_quadric_decimation(target_number_of_triangles=int(n_faces))
    om.remove_degenerate_triangles()
    om.remove_duplicated_triangles()
    om.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(om.vertices), np.asarray(om.triangles), process=False)


def color_vertices(mesh, field_fn: Callable, eps: float, chunk: int = 2**16, device="cpu"):
    """Vertex colors from a radiance field: the color seen looking at each vertex from outside.

    Queries ``field_fn(v + eps * n, -n)`` where ``n`` is the unit vertex normal.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Modified in place (``visual.vertex_colors`` set, RGBA uint8) and returned.
    field_fn : callable
        ``(xyz_world (N, 3), dirs_world (N, 3) unit) -> (sigma (N,), rgb (N, 3) in [0, 1])``.
    eps : float
        Offset along the normal in world units (e.g. one voxel).
    """
    import torch

    v = np.asarray(mesh.vertices, dtype=np.float64)
    n = np.asarray(mesh.vertex_normals, dtype=np.float64)
    rgb = np.zeros((len(v), 3), np.float32)
    with torch.no_grad():
        for s in range(0, len(v), chunk):
            x = torch.from_numpy((v[s : s + chunk] + eps * n[s : s + chunk]).astype(np.float32))
            d = torch.from_numpy((-n[s : s + chunk]).astype(np.float32))
            _, c = field_fn(x.to(device), d.to(device))
            rgb[s : s + chunk] = c.detach().float().cpu().numpy()
    rgb = np.nan_to_num(rgb, nan=0.0)
    rgba = np.concatenate([rgb, np.ones((len(v), 1), np.float32)], 1)
    mesh.visual.vertex_colors = np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8)
    return mesh


# ----------------------------------------------------------------------------- a trained run


def _pick_field(model, network: str):
    f = getattr(model, network, None)
    if f is None:
        f = getattr(model, "coarse", None)
    if f is None:
        raise ValueError(f"model has no {network!r} field")
    return f


def target_faces(res: int, faces: int) -> int:
    """Faces after decimation: ``faces``, or ``2 res^2`` for -1 (0: no decimation)."""
    return 2 * res * res if faces < 0 else int(faces)


def run_mesh(
    run,
    method: str = "tsdf",
    res: int = 256,
    level: float | None = None,
    network: str = "fine",
    chunk: int = 2**18,
    pad: bool = True,
    use_occupancy: bool = True,
    smooth: float = 0.5,
    level_transmittance: float = 0.95,
    fill: bool = True,
    keep_largest: bool = False,
    min_component_faces: int = 0,
    min_component_fraction: float = 0.01,
    faces: int = -1,
    min_opacity: float = 0.5,
    colors: bool = True,
    progress: bool = True,
    log: Callable[[str], object] | None = None,
):
    """Extract (clean, decimate, colour) the mesh of a loaded run, in world units.

    The parameters are those of ``eval mesh`` (``eval.commands.MeshConfig`` documents each, with
    the same defaults); ``log`` is given the line that reports a calibrated iso-level. Raises
    ``ValueError`` (no surface, no such field) or ``FileNotFoundError`` (tsdf without the run's
    dataset).
    """
    model = run.model
    fld = _pick_field(model, network)
    aabb = model.aabb
    device = aabb.device if hasattr(aabb, "device") else "cpu"
    a = _check_aabb(aabb)
    voxel = float(np.mean((a[1] - a[0]) / (res - 1)))
    if method == "tsdf":
        m = _tsdf_from_run(run, res, min_opacity, progress)
    else:
        opts = dict(chunk=chunk, pad=pad, smooth=smooth, fill=fill, level_transmittance=level_transmittance)
        occ = getattr(model, "occupancy", None) if use_occupancy else None
        m = _mc_from_run(run, fld, res, level, occ, device, progress, log, **opts)
    m = clean_mesh(m, keep_largest, min_component_faces, min_component_fraction)
    n_faces = target_faces(res, faces)
    if n_faces > 0 and len(m.faces) > n_faces:
        m = decimate(m, n_faces)
    if colors:
        color_vertices(m, fld, eps=voxel, device=device)
    return m


def _train_frames(run):
    try:
        return run.dataset().splits["train"]
    except UserError:
        return None  # the dataset moved


def _mc_from_run(run, fld, res, level, occ, device, progress, log, *, chunk, pad, smooth, fill, level_transmittance):
    from scipy import ndimage

    model = run.model
    aabb = _check_aabb(model.aabb)
    grid, axes = density_grid(fld.density, aabb, res, chunk, occ, progress, device)
    if smooth > 0:
        step = np.array([a[1] - a[0] for a in axes])  # extraction voxel per axis
        r = fld.grid_resolution
        voxel = (aabb[1] - aabb[0]) / (r - 1) if r else step
        grid = ndimage.gaussian_filter(grid, smooth * voxel / step, mode="constant", cval=0.0)
    if level is None and fld.zero_level_density() is not None:  # an SDF field: its zero level
        level = fld.zero_level_density()
        if log is not None:
            log(f"iso-level: the SDF field's zero level (density {level:.4g})")
    if level is None:
        frames = _train_frames(run)
        if frames is not None:
            level = calibrated_level(model, GridDensity(grid, axes), frames, transmittance=level_transmittance)
        if level is not None:
            if log is not None:
                log(f"iso-level calibrated on the training views: {level:.4g}")
        else:
            level = default_level(aabb, res)
    return marching_cubes_grid(grid, axes, level, pad=pad, fill=fill)


def _tsdf_from_run(run, res: int, min_opacity: float, progress: bool):
    from eval.tsdf import fuse_depth_maps, render_training_depths

    frames = _train_frames(run)
    if frames is None:
        raise FileNotFoundError(f"{run.data_dir}: tsdf needs the run's training views (dataset not found)")
    views = render_training_depths(run, frames, min_opacity, progress=progress)
    m = fuse_depth_maps(
        views["depths"],
        views["c2w"],
        views["intrinsics"],
        _check_aabb(run.model.aabb),
        res,
        depth_max=float(run.model.far),
        progress=progress,
    )
    if len(m.faces) == 0:
        raise ValueError(f"no surface: no training pixel reaches opacity {min_opacity}")
    return m


__all__ = [
    "clean_mesh",
    "color_vertices",
    "decimate",
    "default_level",
    "density_grid",
    "extract_mesh",
    "fill_interior",
    "marching_cubes_grid",
    "run_mesh",
    "occupancy_mask",
    "target_faces",
]
