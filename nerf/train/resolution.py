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
coarse density at half, coarse colour at a quarter, the occupancy grid at the fine grid's. The
colour grids are also capped at the few-views bound (rounded to 8, at least
:data:`MIN_COLOR_RES`; :func:`color_resolution`): the floor's argument is one of geometry, and at
64 px with 30 views a 64^3 colour grid is finer than its rays pin.

The SDF field's final surface thickness (``sdf_width_end``, in voxels, 0 = from the data) is
:data:`SDF_WIDTH_END` voxels of the grid the pixels ask for: ``0.2 * max(1, r / r_free)`` voxels
of the chosen ``r^3`` grid, where ``r_free = min(r_pix, image px)``, rounded to a multiple of 8,
is the rule without its floor. Where the floor (or a ``--res-density``) makes the grid finer
than the pixels, the surface keeps its thickness in world units instead of narrowing to a fifth
of a voxel no pixel resolves: at 64 px on the 128^3 floor, 0.2 voxel let the validation PSNR
peak at step 100 and fall by 1-2 dB (docs/benchmarks.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

MIN_RES = 128  # the rule's floor (a flag may set any resolution from 2 up)
MAX_RES = 256
MIN_RAYS_PER_VOXEL = 7.5
MIN_COLOR_RES = 16  # the colour grids' least resolution under the rays-per-voxel cap
SDF_WIDTH_END = 0.2  # voxels of the grid the pixels ask for: the final thickness of the SDF's surface
VOXELS_PER_FOOTPRINT = math.sqrt(2.0)
GRID_FIELDS = ("res_density", "res_color", "coarse_res_density", "coarse_res_color", "occ_res")
DATA_FIELDS = GRID_FIELDS + ("sdf_width_end",)  # every setting whose 0 means "from the data"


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


def _round8(x: float, lo: int = MIN_RES, hi: int = MAX_RES) -> int:
    return int(min(hi, max(lo, 8 * round(x / 8))))  # the floor wins over the image bound


def _rule(c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray, image_px: int = 0) -> dict:
    """The rule's terms: ``side`` and ``foot`` (world units), ``n_views``, and the resolutions
    ``by_pixels``, ``by_rays`` and ``by_image`` (inf without ``image_px``) before the floor."""
    box = np.asarray(aabb, np.float64)
    side = float((box[1] - box[0]).max())
    foot = pixel_footprint(c2w, fx, fy, box)
    across = side / max(foot, 1e-12)  # footprints across the box
    n_views = len(c2w)
    return dict(
        side=side,
        foot=foot,
        n_views=n_views,
        by_pixels=VOXELS_PER_FOOTPRINT * across,
        by_rays=across * math.sqrt(n_views / (4.0 * MIN_RAYS_PER_VOXEL)),
        by_image=float(image_px) if image_px > 0 else float("inf"),
    )


def grid_resolution(
    c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray, image_px: int = 0
) -> tuple[int, str]:
    """The fine grid's resolution for these training cameras, and the rule that chose it (one
    line for ``config.json``). Arguments as :func:`pixel_footprint`; ``image_px``: the images'
    larger side in pixels, a bound on the grid when positive."""
    t = _rule(c2w, fx, fy, aabb, image_px)
    by_pixels, by_rays, by_image = t["by_pixels"], t["by_rays"], t["by_image"]
    res = _round8(min(by_pixels, by_rays, by_image))
    why = (
        f"box side {t['side']:.4g} / pixel footprint {t['foot']:.4g} at the box centre (median of {t['n_views']} "
        f"training cameras) x {VOXELS_PER_FOOTPRINT:.3g} voxels per footprint = {by_pixels:.1f}"
    )
    if by_rays < min(by_pixels, by_image):
        why += f", capped at {by_rays:.1f} for {MIN_RAYS_PER_VOXEL:g} rays per surface voxel from {t['n_views']} views"
    elif by_image < by_pixels:
        why += f", capped at the images' {image_px} px"
    return res, why + f"; rounded to a multiple of 8 in [{MIN_RES}, {MAX_RES}]"


def sdf_width_end(
    res: int, c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray, image_px: int = 0
) -> tuple[float, str]:
    """The SDF surface's final thickness in voxels of an ``res^3`` grid for these cameras, and
    its rule: :data:`SDF_WIDTH_END` voxels of the grid the pixels ask for, ``min(r_pix, image
    px)`` rounded to a multiple of 8 without the floor, never less than :data:`SDF_WIDTH_END`
    voxels of ``res``."""
    t = _rule(c2w, fx, fy, aabb, image_px)
    free = _round8(min(t["by_pixels"], t["by_image"]), lo=8, hi=8 * MAX_RES)  # rounded, no floor
    ratio = max(1.0, res / free)
    width = round(SDF_WIDTH_END * ratio, 3)
    why = f"{SDF_WIDTH_END:g} voxels"
    if ratio > 1.0:
        why += f" x {res} / {free} (the grid is finer than the pixels ask: {t['by_pixels']:.1f} by the footprint"
        why += f", {image_px} px images)" if image_px > 0 else ")"
    return width, why


def color_resolution(
    name: str, res: int, c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray, image_px: int = 0
) -> tuple[int, str]:
    """A colour grid's resolution (``name``: ``res_color`` or ``coarse_res_color``) for an
    ``res^3`` fine grid and these cameras, and its rule: :data:`RATIOS` of ``res``, capped at the
    rays-per-voxel bound (``by_rays``, rounded to 8, at least :data:`MIN_COLOR_RES`). The density
    grid keeps its 128 floor under that bound (the views' sub-pixel offsets pin its geometry); a
    colour grid has no such floor, so with few views it is not finer than its rays can pin."""
    ratio = _by_ratio(name, res)
    t = _rule(c2w, fx, fy, aabb, image_px)
    cap = _round8(t["by_rays"], lo=MIN_COLOR_RES, hi=MAX_RES)
    why = f"res_density {res} x {RATIOS[name]:g}"
    if cap < ratio:
        return cap, why + (
            f" = {ratio}, capped at {t['by_rays']:.1f} for {MIN_RAYS_PER_VOXEL:g} rays per surface voxel"
            f" from {t['n_views']} views"
        )
    return ratio, why


# each grid's resolution as a fraction of the fine density grid's (the 128 px default's ratios)
RATIOS = {"res_density": 1.0, "res_color": 0.5, "coarse_res_density": 0.5, "coarse_res_color": 0.25, "occ_res": 1.0}


def _by_ratio(name: str, res: int) -> int:
    """Grid ``name``'s resolution by :data:`RATIOS` of a fine resolution ``res`` (at least 8)."""
    return max(8, int(round(res * RATIOS[name])))


def unset_resolutions(cfg) -> list[str]:
    """The settings of ``cfg`` left to the data (0), in :data:`DATA_FIELDS` order."""
    return [k for k in DATA_FIELDS if getattr(cfg, k) == 0]


def fixed_resolutions(cfg, res: int):
    """``cfg`` with its unset (0) grid resolutions derived from a fine resolution ``res`` by
    :data:`RATIOS` (at least 8), and an unset ``sdf_width_end`` at :data:`SDF_WIDTH_END` (no
    cameras to read)."""
    unset: dict[str, float] = {k: _by_ratio(k, res) for k in unset_resolutions(cfg) if k in RATIOS}
    if cfg.sdf_width_end == 0:
        unset["sdf_width_end"] = SDF_WIDTH_END
    return dataclasses.replace(cfg, **unset) if unset else cfg


def resolve_resolutions(cfg, c2w: np.ndarray, fx: np.ndarray, fy: np.ndarray, aabb: np.ndarray, image_px: int = 0):
    """``(cfg, derived)``: ``cfg`` with its unset grid resolutions (and SDF width) chosen for these
    training cameras (:func:`grid_resolution`, :func:`sdf_width_end`), and ``{field: "value:
    rule"}`` for each one chosen."""
    unset = unset_resolutions(cfg)
    if not unset:
        return cfg, {}
    if cfg.res_density > 0:  # given: the other grids follow it
        res, why = cfg.res_density, "given"
    else:
        res, why = grid_resolution(c2w, fx, fy, aabb, image_px)
    out, rules = fixed_resolutions(cfg, res), {"res_density": why}
    for k in ("res_color", "coarse_res_color"):
        if getattr(cfg, k) == 0:
            value, rules[k] = color_resolution(k, res, c2w, fx, fy, aabb, image_px)
            out = dataclasses.replace(out, **{k: value})
    if cfg.sdf_width_end == 0:
        width, rules["sdf_width_end"] = sdf_width_end(res, c2w, fx, fy, aabb, image_px)
        out = dataclasses.replace(out, sdf_width_end=width)
    for k in unset:
        if k not in rules:
            rules[k] = f"res_density {res} x {RATIOS[k]:g}"
    derived = {k: f"{getattr(out, k)}: {rules[k]}" for k in unset}
    return out, derived
