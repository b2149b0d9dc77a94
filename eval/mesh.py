"""The mesh of a trained run: calibrated level, marching cubes or TSDF, cleaned and coloured (library).

:func:`run_mesh` takes a loaded run and its :class:`~eval.mesh_options.MeshOptions`; the
``eval mesh`` command (its config, checks and printing) is :mod:`eval.commands.mesh`. The steps
are in :mod:`eval.marching_cubes` (the density grid and its iso-surface), :mod:`eval.flood_fill`
(the outer surface), :mod:`eval.tsdf` (fused depth maps) and :mod:`eval.mesh_cleanup`
(floaters, decimation, colours).

Choices
-------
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
    ray crosses), it is the density at which one voxel of material has opacity 0.5
    (:func:`eval.marching_cubes.default_level`). An SDF field's zero level is its own level.
    ``level`` overrides all of these.
Outer surface
    With ``fill`` (the default) the empty space is flood-filled from outside
    (:func:`eval.flood_fill.fill_interior`); cells that the occupancy grid or the space carving
    calls empty stay empty, components with fewer than ``min_component_fraction`` of the faces
    are dropped (floaters) and the mesh is decimated to ``faces`` (quadric error, Open3D).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from eval.marching_cubes import GridDensity, check_aabb, default_level, density_grid, marching_cubes_grid
from eval.mesh_cleanup import clean_mesh, color_vertices, decimate
from eval.mesh_options import MeshOptions
from nerfkit.errors import UserError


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


def run_mesh(run, options: MeshOptions | None = None, log: Callable[[str], object] | None = None):
    """Extract (clean, decimate, colour) the mesh of a loaded run, in world units.

    ``options`` (:class:`~eval.mesh_options.MeshOptions`, which documents each; default: its
    defaults) are those of ``eval mesh``; ``log`` is given the line that reports a calibrated
    iso-level. Raises ``ValueError`` (no surface, no such field) or ``FileNotFoundError`` (tsdf
    without the run's dataset).
    """
    o = MeshOptions() if options is None else options
    model = run.model
    fld = _pick_field(model, o.network)
    aabb = model.aabb
    device = aabb.device if hasattr(aabb, "device") else "cpu"
    a = check_aabb(aabb)
    voxel = float(np.mean((a[1] - a[0]) / (o.res - 1)))
    if o.method == "tsdf":
        m = _tsdf_from_run(run, o.res, o.min_opacity, o.progress)
    else:
        occ = getattr(model, "occupancy", None) if o.use_occupancy else None
        m = _mc_from_run(run, fld, occ, device, o, log)
    m = clean_mesh(m, o.keep_largest, o.min_component_faces, o.min_component_fraction)
    n_faces = target_faces(o.res, o.faces)
    if n_faces > 0 and len(m.faces) > n_faces:
        m = decimate(m, n_faces)
    if o.colors:
        color_vertices(m, fld, eps=voxel, device=device)
    return m


def _train_frames(run):
    try:
        return run.dataset().splits["train"]
    except UserError:
        return None  # the dataset moved


def _mc_from_run(run, fld, occ, device, o: MeshOptions, log):
    """Marching cubes of the run's (smoothed) density grid at the SDF's, the calibrated or the default level."""
    from scipy import ndimage

    model = run.model
    aabb = check_aabb(model.aabb)
    level = o.level

    def density(xyz):
        return fld.mesh_density(xyz, o.residual_level)

    grid, axes = density_grid(density, aabb, o.res, o.chunk, occ, o.progress, device)
    if o.smooth > 0:
        step = np.array([a[1] - a[0] for a in axes])  # extraction voxel per axis
        r = fld.grid_resolution
        voxel = (aabb[1] - aabb[0]) / (r - 1) if r else step
        grid = ndimage.gaussian_filter(grid, o.smooth * voxel / step, mode="constant", cval=0.0)
    if level is None and fld.zero_level_density() is not None:  # an SDF field: its zero level
        level = fld.zero_level_density()
        if log is not None:
            log(f"iso-level: the SDF field's zero level (density {level:.4g})")
    if level is None:
        frames = _train_frames(run)
        if frames is not None:
            level = calibrated_level(model, GridDensity(grid, axes), frames, transmittance=o.level_transmittance)
        if level is not None:
            if log is not None:
                log(f"iso-level calibrated on the training views: {level:.4g}")
        else:
            level = default_level(aabb, o.res)
    return marching_cubes_grid(grid, axes, level, pad=o.pad, fill=o.fill)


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
        check_aabb(run.model.aabb),
        res,
        depth_max=float(run.model.far),
        progress=progress,
    )
    if len(m.faces) == 0:
        raise ValueError(f"no surface: no training pixel reaches opacity {min_opacity}")
    return m


__all__ = ["MeshOptions", "calibrated_level", "run_mesh", "target_faces"]
