"""Grid resolutions read from the data: finer grids for images that show finer detail.

The grid fields' resolutions (``res_density``, ``res_color``, ``coarse_res_density``,
``coarse_res_color``, ``occ_res``) default to 0, "from the data": :func:`resolve_resolutions`
makes them concrete for a dataset and says which rule chose each value; ``config.json`` keeps
the values (so a resumed or a copied run has the same grids) and the rules under ``derived``.
A value given by its flag or a config file is kept as it is.

The rule. A training camera at distance ``d`` from the box's centre with focal length ``f``
pixels sees one pixel as ``p = d / f`` world units there: the pixel footprint.

- The fine grid has :data:`VOXELS_PER_FOOTPRINT` vertices per footprint across the box's
  longest side ``L``: ``r_pix = sqrt(2) * L / median(p)`` (a voxel's face diagonal is one
  footprint, so a trilinear read resolves what a pixel does in every direction of the face). A
  finer grid has voxels no ray tells apart (at 64 px a 128^3 grid overfits), a coarser one blurs
  what the images show.
- Few views see each voxel from few rays: the grid keeps at least :data:`MIN_RAYS_PER_VOXEL`
  rays per surface voxel. By Cauchy's projection formula a convex surface has 4 times its mean
  silhouette area, so ``v`` views of ``L / p`` pixels across put about ``(v / 4) * (L / (p
  r))^2`` rays on each surface voxel of an ``r^3`` grid, and ``r <= (L / p) * sqrt(v / (4 *
  MIN_RAYS_PER_VOXEL))``; at 7.5 rays this binds below 60 views.
- No more vertices across than the images have pixels across: where the box fills most of the
  frame, sqrt(2) asks for more (160 for fuze at 128 px), which measured no better in equal time
  with 37% fewer steps (docs/benchmarks.md).
- Never below :data:`MIN_RES` (128): the views together see finer than one pixel (each at its
  own sub-pixel offset), and at 64 px a 64^3 grid lost 3.4 and 3.7 dB of test PSNR at equal
  steps to 128^3 (dent, teapot; docs/benchmarks.md). So the rule raises the grid for large
  images and keeps 128^3 for small ones.
- Rounded to a multiple of 8, at most :data:`MAX_RES` (which bounds the per-step Adam update
  over the dense grids, a cost of ``r^3``).

The other grids follow by the ratios the 128 px default always had (:data:`RATIOS`): colour and
coarse density at half, coarse colour at a quarter, the occupancy grid at the fine grid's.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

MIN_RES = 128  # the rule's floor (a flag may set any resolution from 2 up)
MAX_RES = 256
MIN_RAYS_PER_VOXEL = 7.5
VOXELS_PER_FOOTPRINT = math.sqrt(2.0)
GRID_FIELDS = ("res_density", "res_color", "coarse_res_density", "coarse_res_color", "occ_res")


def pixel_footprint(c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray) -> float:
    """The median over cameras of the world size of one pixel at the box's centre.

    Parameters
    ----------
    c2w : (v, 4, 4) camera-to-world (any camera axes: only the centres are read)
    fx, fy : (v,) focal lengths in pixels
    aabb : (2, 3) the scene box

    Returns
    -------
    float: ``median(|centre_i - box centre| / sqrt(fx_i * fy_i))`` in world units.
    """
    centre = 0.5 * (np.asarray(aabb, np.float64)[0] + np.asarray(aabb, np.float64)[1])
    dist = np.linalg.norm(np.asarray(c2w, np.float64)[:, :3, 3] - centre, axis=-1)
    focal = np.sqrt(np.asarray(fx, np.float64) * np.asarray(fy, np.float64))
    return float(np.median(dist / np.maximum(focal, 1e-12)))


def _round8(x: float) -> int:
    return int(min(MAX_RES, max(MIN_RES, 8 * round(x / 8))))  # the floor wins over the image bound


def grid_resolution(
    c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray, image_px: int = 0
) -> tuple[int, str]:
    """The fine grid's resolution for these training cameras, and the rule that chose it (one
    line for ``config.json``). Arguments as :func:`pixel_footprint`; ``image_px``: the images'
    larger side in pixels, a bound on the grid when positive."""
    box = np.asarray(aabb, np.float64)
    side = float((box[1] - box[0]).max())
    foot = pixel_footprint(c2w, fx, fy, box)
    across = side / max(foot, 1e-12)  # footprints across the box
    by_pixels = VOXELS_PER_FOOTPRINT * across
    n_views = len(c2w)
    by_rays = across * math.sqrt(n_views / (4.0 * MIN_RAYS_PER_VOXEL))
    by_image = float(image_px) if image_px > 0 else float("inf")
    res = _round8(min(by_pixels, by_rays, by_image))
    why = (
        f"box side {side:.4g} / pixel footprint {foot:.4g} at the box centre (median of {n_views} training cameras)"
        f" x {VOXELS_PER_FOOTPRINT:.3g} voxels per footprint = {by_pixels:.1f}"
    )
    if by_rays < min(by_pixels, by_image):
        why += f", capped at {by_rays:.1f} for {MIN_RAYS_PER_VOXEL:g} rays per surface voxel from {n_views} views"
    elif by_image < by_pixels:
        why += f", capped at the images' {image_px} px"
    return res, why + f"; rounded to a multiple of 8 in [{MIN_RES}, {MAX_RES}]"


# each grid's resolution as a fraction of the fine density grid's (the 128 px default's ratios)
RATIOS = {"res_density": 1.0, "res_color": 0.5, "coarse_res_density": 0.5, "coarse_res_color": 0.25, "occ_res": 1.0}


def unset_resolutions(cfg) -> list[str]:
    """The grid resolutions of ``cfg`` left to the data (0), in :data:`GRID_FIELDS` order."""
    return [k for k in GRID_FIELDS if getattr(cfg, k) == 0]


def fixed_resolutions(cfg, res: int):
    """``cfg`` with its unset (0) grid resolutions derived from a fine resolution ``res`` by
    :data:`RATIOS` (at least 8)."""
    unset = {k: max(8, int(round(res * RATIOS[k]))) for k in unset_resolutions(cfg)}
    return dataclasses.replace(cfg, **unset) if unset else cfg


def resolve_resolutions(cfg, c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray, image_px: int = 0):
    """``(cfg, derived)``: ``cfg`` with its unset grid resolutions chosen for these training
    cameras (:func:`grid_resolution`), and ``{field: "value: rule"}`` for each one chosen."""
    unset = unset_resolutions(cfg)
    if not unset:
        return cfg, {}
    if cfg.res_density > 0:  # given: the other grids follow it
        res, why = cfg.res_density, "given"
    else:
        res, why = grid_resolution(c2w, fx, fy, aabb, image_px)
    out = fixed_resolutions(cfg, res)
    derived = {
        k: f"{getattr(out, k)}: " + (why if k == "res_density" else f"res_density {res} x {RATIOS[k]:g}") for k in unset
    }
    return out, derived
