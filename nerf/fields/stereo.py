"""Carving the visual hull by multi-view stereo: what the silhouettes cannot show.

The visual hull fills every concavity that no silhouette reveals (the inside of a cup, a dent in
a ball), and an SDF grid started there cannot move its surface that far: each vertex moves a
fraction of a voxel per step, and only while the surface is within a voxel of it. This module
finds those surfaces before training, by a plane sweep along each training pixel's ray:

1. **Photo-consistency.** A point on a diffuse surface under fixed lights has the same colour in
   every view that sees it. A candidate point is projected into the pixel's ``n_neighbours``
   nearest views (by the angle between optical axes) and scored on the better half of the valid
   comparisons (in front of the camera, inside the image, on an alpha > 0.5 pixel), so that
   views that do not see it (occluded) do not count, as in multi-view stereo: by its colour
   (:func:`photo_cost`, the mean absolute difference) and by a fronto-parallel patch around it
   (:func:`patch_cost`, one minus the normalised cross-correlation of grey values), which scores
   an edge or a texture where single colours match at many depths.
2. **Sweep** (:func:`sweep_depths`): ``n_depths`` candidates inside the hull along each ray of
   an object pixel whose hull entry disagrees in colour with its neighbours. A depth is
   *confident* where its patch is textured and its least patch cost is good and either at the
   hull's entry or deeper and clearly better than the entry (refined between candidates:
   :func:`refine_minimum`), or where its least colour cost is deeper than the entry, clearly
   better, good, and reached over a short part of the ray. A pixel whose patch is flat and whose
   colour matches over a long part of the ray is *ambiguous*: the images allow any depth in the
   span of its near-least colour cost.
3. **Consistency** (:func:`consistent_depths`): a confident depth is kept where at least
   ``min_consistent`` neighbours have a confident depth that agrees with it (within ``margin``
   voxels), as multi-view stereo filters its depth maps.
4. **Fill** (:func:`fill_ambiguous`): each region of ambiguous pixels gets the plane through
   the kept depths deeper than the hull on its edge (the inside bottom of a cup, bounded by the
   crease where it meets the wall), else their harmonic interpolation with every kept depth on
   its edge, where that lies in each pixel's span; the filled depths pass step 3 again with the
   kept ones. A flat bottom of one colour looks the same from every depth in front of it, so
   photo-consistency alone leaves a cone of solid over it (the photo hull); its edges do not.
5. **Carving** (:func:`carve_hull`, :func:`carved_region`): a hull vertex in front of a kept
   depth (by more than ``margin`` voxels) in at least ``min_votes`` views, and in more views than
   it lies behind one, is outside; that set is opened by ``open_voxels`` (spikes) and kept only
   where it connects to the outside (no bubbles inside the solid). The signed distance is taken
   of what is left (:func:`nerf.fields.hull.signed_distance`) and blurred by ``smooth_voxels``
   near what was carved (:func:`smooth_near`: the carved surface is a staircase of voxels).

What it does not carve: the inside walls of a plain cup. Their shading varies only around the
cup, which a small patch sees as a ramp (that matches itself shifted), so they keep the hull's
air beside them (docs/benchmarks.md; ``TrainConfig.stereo_carve`` is off by default).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


def view_neighbours(c2w: Tensor, n_neighbours: int) -> Tensor:
    """Each view's nearest views by the angle between their optical axes.

    ``c2w (v, 4, 4)``, OpenGL axes (the camera looks down its -z). Returns ``(v, m)`` long
    indices, ``m = min(n_neighbours, v - 1)``, nearest first, never the view itself.
    """
    axes = -c2w[:, :3, 2]
    axes = axes / axes.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos = axes @ axes.T
    cos.fill_diagonal_(-2.0)
    m = min(n_neighbours, c2w.shape[0] - 1)
    return cos.topk(m, dim=-1).indices


def project(xyz: Tensor, w2c: Tensor, intrinsics: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """World points into per-point cameras.

    ``xyz (..., 3)``, ``w2c (..., 4, 4)`` world-to-camera (OpenGL axes), ``intrinsics (..., 4)``
    fx, fy, cx, cy. Returns ``u, v, z (...)`` as :func:`nerf.render.rays.world_to_pixels`:
    pixel centres at integer + 0.5, ``z`` the z-depth (> 0 in front; u, v meaningless else).
    """
    p = (w2c[..., :3, :3] @ xyz.unsqueeze(-1)).squeeze(-1) + w2c[..., :3, 3]
    z = -p[..., 2]
    zs = torch.where(z > 1e-6, z, torch.ones_like(z))
    fx, fy, cx, cy = intrinsics.unbind(-1)
    return fx * p[..., 0] / zs + cx, -fy * p[..., 1] / zs + cy, z


def bilinear(images: Tensor, view: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """Bilinear reads of ``images (n_views, h, w, c)`` at ``u, v (...)`` in image ``view (...)``.

    Pixel centres at integer + 0.5; clamped to the outermost centres (as ``grid_sample`` with
    ``align_corners=False, padding_mode="border"``). Returns ``(..., c)``.
    """
    _, h, w, c = images.shape
    x = (u - 0.5).clamp(0, w - 1)
    y = (v - 0.5).clamp(0, h - 1)
    x0 = x.floor().clamp(max=max(w - 2, 0)).long()
    y0 = y.floor().clamp(max=max(h - 2, 0)).long()
    fx = (x - x0).unsqueeze(-1)
    fy = (y - y0).unsqueeze(-1)
    x1 = (x0 + 1).clamp(max=w - 1)
    y1 = (y0 + 1).clamp(max=h - 1)
    flat = images.reshape(-1, c)
    base = view * (h * w)

    def at(yy: Tensor, xx: Tensor) -> Tensor:
        return flat[base + yy * w + xx]

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return top * (1 - fy) + bottom * fy


def better_half(err: Tensor, valid: Tensor, n_best: int = 0) -> Tensor:
    """The mean of the ``n_best`` least of the ``valid`` comparisons ``err (n, k)`` of each
    candidate (0: half of the valid ones, rounded up; all of them where fewer are valid), as
    multi-view stereo discounts views that do not see the point; ``inf`` where fewer than two
    are valid. Returns ``(n,)``."""
    k = err.shape[-1]
    ranked = torch.where(valid, err, torch.full_like(err, float("inf"))).sort(dim=-1).values
    n_valid = valid.sum(-1)
    keep = (((n_valid + 1) // 2) if n_best <= 0 else n_valid.clamp(max=n_best)).clamp(min=1)
    use = torch.arange(k, device=err.device) < keep.unsqueeze(-1)
    cost = torch.where(use, ranked, torch.zeros_like(ranked)).sum(-1) / keep
    return torch.where(n_valid >= 2, cost, torch.full_like(cost, float("inf")))


def photo_cost(
    points: Tensor, ref_rgb: Tensor, src_view: Tensor, images: Tensor, w2c: Tensor, intrinsics: Tensor, n_best: int = 0
) -> Tensor:
    """Photo-consistency cost of candidate points against their source views.

    Parameters
    ----------
    points : (n, 3) world candidates
    ref_rgb : (n, 3) the colour of the pixel each candidate lies on the ray of
    src_view : (n, k) each candidate's source views (indices into ``images``)
    images : (v, h, w, 4) straight RGB and alpha
    w2c : (v, 4, 4); intrinsics : (v, 4)
    n_best : how many of the valid comparisons count, the best ones; 0: half, rounded up

    Returns
    -------
    (n,): the mean absolute colour difference (over RGB) of the ``n_best`` best valid
    comparisons (all of them where fewer are valid); ``inf`` where fewer than two are valid.
    """
    n, k = src_view.shape
    h, w = images.shape[1:3]
    u, v, z = project(points.unsqueeze(1).expand(n, k, 3), w2c[src_view], intrinsics[src_view])
    inside = (z > 1e-6) & (u >= 0) & (u <= w) & (v >= 0) & (v <= h)
    src = bilinear(images, src_view, u, v)  # (n, k, 4)
    valid = inside & (src[..., 3] > 0.5)
    err = (src[..., :3] - ref_rgb[:, None, :]).abs().mean(-1)
    return better_half(err, valid, n_best)


def patch_offsets(radius: int) -> Tensor:
    """Pixel offsets ``(p, 2)`` (du, dv) of a ``(2 radius + 1)^2`` patch, row by row."""
    r = torch.arange(-radius, radius + 1, dtype=torch.float32)
    dv, du = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([du.reshape(-1), dv.reshape(-1)], dim=-1)


def ncc_cost(ref: Tensor, src: Tensor) -> Tensor:
    """``1 -`` the normalised cross-correlation of patches ``ref (..., p)`` and ``src (..., p)``
    (grey values), in [0, 2]; 1 where either patch is flat."""
    a = ref - ref.mean(-1, keepdim=True)
    b = src - src.mean(-1, keepdim=True)
    den = torch.sqrt((a * a).sum(-1) * (b * b).sum(-1))
    ncc = torch.where(den > 1e-10, (a * b).sum(-1) / den.clamp_min(1e-10), torch.zeros_like(den))
    return 1.0 - ncc.clamp(-1.0, 1.0)


def patch_cost(
    patch_pts: Tensor,
    ref_patch: Tensor,
    src_view: Tensor,
    grey: Tensor,
    w2c: Tensor,
    intrinsics: Tensor,
    n_best: int = 0,
) -> Tensor:
    """Photo-consistency of fronto-parallel patches by normalised cross-correlation, as
    multi-view stereo scores a depth where single colours cannot (an edge, a texture).

    Parameters
    ----------
    patch_pts : (n, p, 3) world points of each candidate's patch (its centre at ``p // 2``)
    ref_patch : (n, p) the reference view's grey values of the patch
    src_view : (n, k) each candidate's source views
    grey : (v, h, w, 2) grey value and alpha of every view
    w2c, intrinsics, n_best : as :func:`photo_cost`

    Returns
    -------
    (n,): the mean :func:`ncc_cost` of the ``n_best`` best valid source views (the patch centre in
    front of the camera, inside the image, on alpha > 0.5), ``inf`` where fewer than two are.
    """
    n, p, _ = patch_pts.shape
    k = src_view.shape[1]
    h, w = grey.shape[1:3]
    pts = patch_pts[:, None].expand(n, k, p, 3)
    views = src_view[:, :, None].expand(n, k, p)
    u, v, z = project(pts, w2c[views], intrinsics[views])
    src = bilinear(grey, views, u, v)  # (n, k, p, 2)
    c = p // 2
    inside = (z[..., c] > 1e-6) & (u[..., c] >= 0) & (u[..., c] <= w) & (v[..., c] >= 0) & (v[..., c] <= h)
    valid = inside & (src[..., c, 1] > 0.5)
    err = ncc_cost(ref_patch[:, None, :].expand(n, k, p), src[..., 0])
    return better_half(err, valid, n_best)


@dataclass(frozen=True)
class SweepOptions:
    """The plane sweep's constants (module docstring); lengths in voxels of the grid."""

    n_depths: int = 64
    n_neighbours: int = 8
    max_pixels: int = 4096  # per view: a larger image is swept at a stride
    min_gain: float = 0.01  # the hull entry's cost less the least cost (colours in [0, 1])
    max_cost: float = 0.05
    margin: float = 2.0
    min_votes: int = 2
    min_consistent: int = 2
    open_voxels: int = 1
    smooth_voxels: float = 1.0
    n_best: int = 0  # comparisons that count (photo_cost); 0: the better half
    ambiguous_fraction: float = 0.25  # a least cost reached over more of the ray inside the hull: ambiguous
    fill_ambiguous: bool = True  # fill_ambiguous: depths for textureless regions from their edges
    fill_harmonic: bool = True  # where no plane holds, fill_ambiguous interpolates harmonically
    patch_radius: int = 1  # confident depths by patch NCC (patch_cost), (2 r + 1)^2 samples
    patch_step: float = 2.0  # pixels between a patch's samples
    min_texture: float = 0.01  # the reference patch's grey standard deviation for a confident depth
    max_ncc_cost: float = 0.3
    min_ncc_gain: float = 0.2  # the hull entry's patch cost less the least


def _swept_pixels(hs: int, ws: int, stride: int, device) -> tuple[Tensor, Tensor]:
    """The image coordinates ``u, v (hs * ws,)`` of the swept pixels' centres, row by row: every
    ``stride``-th pixel, at ``stride * i + stride / 2``."""
    js, is_ = torch.meshgrid(torch.arange(hs), torch.arange(ws), indexing="ij")
    return (is_.reshape(-1).float() * stride + stride / 2).to(device), (
        js.reshape(-1).float() * stride + stride / 2
    ).to(device)


def _swept_cell(u: Tensor, v: Tensor, z: Tensor, stride: int, hs: int, ws: int) -> tuple[Tensor, Tensor, Tensor]:
    """The swept pixel ``row, col`` (clamped) that image coordinates ``u, v`` at z-depth ``z``
    fall in, and whether they do (in front of the camera, inside the swept image)."""
    col, row = torch.floor(u / stride).long(), torch.floor(v / stride).long()
    ok = (z > 1e-6) & (col >= 0) & (col < ws) & (row >= 0) & (row < hs)
    return row.clamp(0, hs - 1), col.clamp(0, ws - 1), ok


@dataclass
class ViewSweep:
    """What :func:`_sweep_view` finds for ``m`` object pixels of one view: ``found (m,)`` bool, a
    confident depth ``depth (m,)`` (z-depth; 0 elsewhere) and whether it is deeper than the
    hull's entry ``deep (m,)``; ``ambiguous (m,)`` bool, pixels swept
    whose least cost is good but reached over a span of depths, ``lo, hi (m,)`` that span (the
    depths of cost within ``min_gain`` of the least; 0 elsewhere); ``swept``, how many pixels were
    swept."""

    found: Tensor
    depth: Tensor
    deep: Tensor
    ambiguous: Tensor
    lo: Tensor
    hi: Tensor
    swept: int


def _sweep_view(
    i, ref_rgb, u, v, nbrs, rgba, grey, c2w, intrinsics, w2c, hull_sdf, aabb, frac, voxel, opts
) -> ViewSweep:
    """:func:`sweep_depths` for the object pixels ``u, v (m,)`` of view ``i`` with colours
    ``ref_rgb (m, 3)`` and neighbours ``nbrs (k,)``."""
    from nerf.fields.encoding import normalize_to_box
    from nerf.fields.trilinear import grid_read
    from nerf.render.rays import camera_rays, ray_aabb

    k = intrinsics[i]
    o, d = camera_rays(c2w[i], k[0], k[1], k[2], k[3], u, v)
    t0, t1, hit = ray_aabb(o, d, aabb)
    t = t0[:, None] + frac[None, :] * (t1 - t0)[:, None]  # (m, n_depths)
    pts = o[:, None, :] + t[..., None] * d[:, None, :]
    hull = grid_read(hull_sdf[None, None], normalize_to_box(pts.reshape(-1, 3), aabb)).view(pts.shape[:-1])
    inside = (hull < 0) & hit[:, None]
    entry = inside.float().argmax(-1)  # the first candidate inside the hull
    # only a pixel whose hull entry disagrees with its neighbours can gain: sweep those
    p_entry = pts[torch.arange(len(u), device=pts.device), entry]
    entry_cost = photo_cost(p_entry, ref_rgb, nbrs.expand(len(u), -1), rgba, w2c, intrinsics, opts.n_best)
    go = inside.any(-1) & torch.isfinite(entry_cost) & (entry_cost >= opts.min_gain)
    zeros = torch.zeros(len(u), device=t.device)
    no = torch.zeros_like(go)
    out = ViewSweep(no, zeros, no.clone(), no.clone(), zeros.clone(), zeros.clone(), int(go.sum()))
    if not go.any():
        return out
    t, pts, inside, entry, entry_cost, d = t[go], pts[go], inside[go], entry[go], entry_cost[go], d[go]
    ray, cand = inside.nonzero(as_tuple=True)
    cost = torch.full_like(t, float("inf"))
    cost[ray, cand] = photo_cost(
        pts[ray, cand], ref_rgb[go][ray], nbrs.expand(len(ray), -1), rgba, w2c, intrinsics, opts.n_best
    )
    best_cost, best = cost.min(-1)
    good = best_cost <= opts.max_cost
    near_best = cost <= (best_cost + opts.min_gain)[:, None]
    lo = torch.where(near_best, t, torch.full_like(t, float("inf"))).min(-1).values
    hi = torch.where(near_best, t, torch.full_like(t, -float("inf"))).max(-1).values
    # by colour: a least cost deeper than the hull, clearly better than its entry, and good
    t_best = t.gather(1, best[:, None]).squeeze(1)
    t_entry = t.gather(1, entry[:, None]).squeeze(1)
    by_colour = ((t_best - t_entry) * d.norm(dim=-1) > voxel) & (entry_cost - best_cost >= opts.min_gain) & good
    # by patches: edges and texture, which single colours miss
    ok, t_ok, deep, textured = _patch_depths(
        i, u[go], v[go], t, inside, entry, grey, c2w, intrinsics, w2c, nbrs, voxel, opts
    )
    # a flat patch whose colour matches over a long part of the ray: any depth there may be it
    wide = good & ~textured & ~ok & (near_best.sum(-1) > opts.ambiguous_fraction * inside.sum(-1))
    t_ok = torch.where(ok, t_ok, t_best)
    deep = (ok & deep) | (~ok & by_colour)
    ok = ok | by_colour
    at = go.nonzero().squeeze(-1)
    out.found[at[ok]] = True
    out.depth[at[ok]] = t_ok[ok]
    out.deep[at[deep]] = True
    out.ambiguous[at[wide]] = True
    out.lo[at[wide]], out.hi[at[wide]] = lo[wide], hi[wide]
    return out


def refine_minimum(t: Tensor, cost: Tensor, best: Tensor) -> Tensor:
    """The least of ``cost (g, d)`` at candidates ``t (g, d)`` (evenly spaced per row) to a
    fraction of a step: the vertex of the parabola through the least ``best (g,)`` and its two
    neighbours, within half a step of it; the candidate itself where a neighbour is missing
    (the ends, infinite costs) or the parabola is not convex."""
    g, d = t.shape
    rows = torch.arange(g, device=t.device)
    left, right = (best - 1).clamp(min=0), (best + 1).clamp(max=d - 1)
    c0, cl, cr = cost[rows, best], cost[rows, left], cost[rows, right]
    curv = cl - 2 * c0 + cr
    usable = (best > 0) & (best < d - 1) & torch.isfinite(cl) & torch.isfinite(cr) & (curv > 1e-12)
    shift = torch.where(usable, 0.5 * (cl - cr) / curv.clamp_min(1e-12), torch.zeros_like(c0)).clamp(-0.5, 0.5)
    step = t[rows, right] - t[rows, best]
    step = torch.where(best < d - 1, step, t[rows, best] - t[rows, left])
    return t[rows, best] + shift * step


def _patch_depths(i, u, v, t, inside, entry, grey, c2w, intrinsics, w2c, nbrs, voxel, opts):
    """The confident depths of the swept pixels ``u, v (g,)`` of view ``i`` (candidates ``t (g,
    d)`` z-depth, ``inside (g, d)`` the hull, ``entry (g,)`` the first inside): the least
    :func:`patch_cost` of a textured patch (grey standard deviation over ``min_texture``) where
    it is good (``max_ncc_cost``) and either at the hull's entry with no other depth close (the
    hull is right there) or
    deeper than it by a voxel and better than the entry by ``min_ncc_gain``. Returns ``ok (g,)``
    bool, the depths ``(g,)``, which of them are deeper ``(g,)`` and which patches are textured
    ``(g,)`` bool."""
    from nerf.render.rays import camera_rays

    offs = patch_offsets(opts.patch_radius).to(u.device) * opts.patch_step
    uu, vv = u[:, None] + offs[:, 0], v[:, None] + offs[:, 1]  # (g, p)
    ref = bilinear(grey, torch.full_like(uu, i, dtype=torch.long), uu, vv)[..., 0]
    textured = ref.std(-1) > opts.min_texture
    ok, t_ok, is_deep = torch.zeros_like(textured), torch.zeros_like(u), torch.zeros_like(textured)
    tx = textured.nonzero().squeeze(-1)
    if tx.numel() == 0:
        return ok, t_ok, is_deep, textured
    k = intrinsics[i]
    o, dp = camera_rays(c2w[i], k[0], k[1], k[2], k[3], uu[tx], vv[tx])  # (q, p, 3)
    ray, cand = inside[tx].nonzero(as_tuple=True)
    pts = o[ray] + t[tx][ray, cand][:, None, None] * dp[ray]  # fronto-parallel: t is z-depth
    cost = torch.full_like(t[tx], float("inf"))
    cost[ray, cand] = patch_cost(pts, ref[tx][ray], nbrs.expand(len(ray), -1), grey, w2c, intrinsics, opts.n_best)
    best_cost, best = cost.min(-1)
    t_best = refine_minimum(t[tx], cost, best)
    e = entry[tx]
    t_entry = t[tx].gather(1, e[:, None]).squeeze(1)
    entry_cost = cost.gather(1, e[:, None]).squeeze(1)
    per_t = dp[:, dp.shape[1] // 2].norm(dim=-1)  # world length per unit of t
    offset = (t_best - t_entry) * per_t
    deeper = (offset > voxel) & (entry_cost - best_cost >= opts.min_ncc_gain)
    # at the entry only where no other depth comes close (a shading ramp correlates with itself
    # shifted, and would outvote the colour's depth)
    n_close = (cost <= (best_cost + 0.5 * opts.min_ncc_gain)[:, None]).sum(-1)
    at_entry = (offset <= voxel) & (n_close <= opts.ambiguous_fraction * inside[tx].sum(-1))
    good = torch.isfinite(best_cost) & (best_cost <= opts.max_ncc_cost) & (deeper | at_entry)
    ok[tx[good]] = True
    t_ok[tx[good]] = t_best[good]
    is_deep[tx[good & deeper]] = True
    return ok, t_ok, is_deep, textured


def sweep_depths(
    rgba: Tensor, c2w: Tensor, intrinsics: Tensor, hull_sdf: Tensor, aabb: Tensor, opts: SweepOptions
) -> tuple[Tensor, Tensor, int, dict]:
    """Per-view plane-sweep depth inside the hull (module docstring, steps 2 and 3).

    ``rgba (v, h, w, 4)``, ``c2w (v, 4, 4)``, ``intrinsics (v, 4)``; ``hull_sdf (r, r, r)`` in
    voxels over ``aabb (2, 3)``. Returns ``depth (v, hs, ws)`` z-depth at the swept pixels (a
    stride ``s`` of the image, pixel centres ``s * i + s / 2``), 0 where not kept;
    ``confident (v, hs, ws)`` bool, the kept depths deeper than the hull's entry (after
    :func:`consistent_depths`, with the filled ones of :func:`fill_ambiguous` where
    ``fill_ambiguous``); the stride ``s``; and the counts of pixels swept (their hull entry
    disagrees), confident, consistent and filled.
    """
    n_views, h, w, _ = rgba.shape
    res = hull_sdf.shape[0]
    voxel = float((aabb[1] - aabb[0]).max()) / (res - 1)
    stride = 1
    while (h // stride) * (w // stride) > opts.max_pixels:
        stride += 1
    hs, ws = h // stride, w // stride
    w2c = torch.linalg.inv(c2w.double()).to(c2w.dtype)
    nbrs = view_neighbours(c2w, opts.n_neighbours)
    u, v = _swept_pixels(hs, ws, stride, rgba.device)
    depth = torch.zeros(n_views, hs * ws, device=rgba.device)
    confident = torch.zeros(n_views, hs * ws, dtype=torch.bool, device=rgba.device)
    frac = torch.linspace(0.0, 1.0, opts.n_depths, device=rgba.device)
    grey = torch.stack([rgba[..., :3].mean(-1), rgba[..., 3]], dim=-1)  # for patch_cost
    scene = (rgba, grey, c2w, intrinsics, w2c, hull_sdf, aabb, frac, voxel, opts)
    ambiguous, deep_map = torch.zeros_like(confident), torch.zeros_like(confident)
    lo, hi = torch.zeros_like(depth), torch.zeros_like(depth)
    swept = 0
    for i in range(n_views):
        ref = rgba[i][(v.long()).clamp(max=h - 1), (u.long()).clamp(max=w - 1)]  # nearest pixel
        idx = (ref[:, 3] > 0.99).nonzero().squeeze(-1)
        if idx.numel() == 0:
            continue
        got = _sweep_view(i, ref[idx, :3], u[idx], v[idx], nbrs[i], *scene)
        swept += got.swept
        depth[i, idx], confident[i, idx] = got.depth, got.found
        ambiguous[i, idx], lo[i, idx], hi[i, idx], deep_map[i, idx] = got.ambiguous, got.lo, got.hi, got.deep
    shape = (n_views, hs, ws)
    depth, confident = depth.view(shape), confident.view(shape)
    keep = consistent_depths(depth, confident, stride, c2w, intrinsics, nbrs, voxel, opts)
    counts = {"swept_pixels": swept, "confident_pixels": int(confident.sum()), "consistent_pixels": int(keep.sum())}
    deep = deep_map.view(shape)
    if opts.fill_ambiguous:
        depth, keep, filled = _fill_and_recheck(
            depth, keep, deep, ambiguous, lo, hi, stride, c2w, intrinsics, nbrs, voxel, opts
        )
        counts["filled_pixels"] = int((keep & filled).sum())
        deep = deep | filled
    keep = keep & deep  # a depth at the hull's entry carves nothing, and outvotes no carving
    return torch.where(keep, depth, torch.zeros_like(depth)), keep, stride, counts


def _fill_and_recheck(depth, keep, deep, ambiguous, lo, hi, stride, c2w, intrinsics, nbrs, voxel, opts):
    """:func:`sweep_depths`' step 4: :func:`fill_ambiguous` from the kept depths that are not
    ambiguous (those deeper than the hull's entry for the planes), and the consistency check of
    the kept and filled depths together. Returns the depth, the kept pixels and the filled ones,
    each ``(v, hs, ws)``."""
    shape = depth.shape
    ambiguous = ambiguous.view(shape)
    sure = keep & ~ambiguous  # a depth of an ambiguous pixel is one of many: the fill may move it
    fill, filled = fill_ambiguous(
        torch.where(sure, depth, torch.zeros_like(depth)),
        sure & deep,  # a depth at the hull's entry may be an occluding edge
        ambiguous,
        lo.view(shape),
        hi.view(shape),
        opts.margin * voxel,
        every=sure,
        harmonic=opts.fill_harmonic,
    )
    depth = torch.where(filled, fill, depth)
    keep = consistent_depths(depth, keep | filled, stride, c2w, intrinsics, nbrs, voxel, opts)
    return depth, keep, filled


def fill_ambiguous(
    depth: Tensor,
    anchor: Tensor,
    ambiguous: Tensor,
    lo: Tensor,
    hi: Tensor,
    tol: float,
    every: Tensor | None = None,
    min_anchors: int = 8,
    harmonic: bool = True,
) -> tuple[Tensor, Tensor]:
    """Depths for the pixels that photo-consistency leaves ambiguous, from the confident ones
    on their edges, as multi-view stereo propagates planes into textureless regions.

    Per view, each connected region (4-neighbours) of ``ambiguous (v, hs, ws)`` pixels is given
    the plane through the ``anchor`` pixels within two pixels of it: the inverse depth of a
    plane is affine in the pixel coordinates, fitted by least squares and refitted on the
    anchors within ``3 tol`` of it (z-depth). A region is filled only where the fit holds: at
    least ``min_anchors`` anchors, four in five within ``tol``, spread over both image axes (not
    a line); and a filled depth is kept only where it lies in the pixel's span of near-least
    cost ``[lo, hi] (v, hs, ws)``: the fill only chooses among the depths the images allow.

    ``depth (v, hs, ws)``: z-depth, read at the anchors. Returns the depth with the filled pixels
    set, and which pixels were filled ``(v, hs, ws)`` bool.
    """
    from scipy import ndimage

    out, filled = depth.clone(), torch.zeros_like(anchor)
    every = anchor if every is None else every
    for i in range(depth.shape[0]):
        a, known = anchor[i].cpu().numpy(), every[i].cpu().numpy()
        region = ambiguous[i].cpu().numpy() & ~known
        if a.sum() < min_anchors or not region.any():
            continue
        t_view = depth[i].cpu().numpy().astype(np.float64)
        lo_i, hi_i = lo[i].cpu().numpy(), hi[i].cpu().numpy()
        labels, _ = ndimage.label(region)
        for j, box in enumerate(ndimage.find_objects(labels), start=1):
            crop = tuple(slice(max(0, sl.start - 2), sl.stop + 2) for sl in box)
            mask = labels[crop] == j
            t, ok = _fill_region(
                mask, a[crop], known[crop], t_view[crop], lo_i[crop], hi_i[crop], tol, min_anchors, harmonic
            )
            rc = np.argwhere(mask)[ok]
            rows, cols = rc[:, 0] + crop[0].start, rc[:, 1] + crop[1].start
            out[i, rows, cols] = torch.as_tensor(t[ok], dtype=out.dtype, device=out.device)
            filled[i, rows, cols] = True
    return out, filled


def _fill_region(mask, deep, known, t, lo, hi, tol, min_anchors, harmonic) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fill_ambiguous` for one region ``mask (h, w)`` of a crop: the plane through the
    ``deep`` anchors within two pixels where the span ``[lo, hi]`` allows four in five of its
    pixels, else the harmonic interpolation of every ``known`` anchor (``harmonic``, with enough
    deep anchors near). Returns the depths and which are allowed, ``(mask.sum(),)`` each in the
    order of ``np.argwhere(mask)``."""
    from scipy import ndimage

    rc = np.argwhere(mask)
    lo, hi = lo[mask], hi[mask]

    def allowed(inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        depth = 1.0 / np.maximum(inv, 1e-12)
        return depth, (inv > 0) & (depth >= lo) & (depth <= hi)

    near = ndimage.binary_dilation(mask, iterations=2) & deep
    plane = _fit_inverse_depth_plane(np.argwhere(near), t[near], tol, min_anchors)
    if plane is not None:  # the plane of the deep anchors, where the images allow it
        depth, ok = allowed(plane[0] * rc[:, 0] + plane[1] * rc[:, 1] + plane[2])
        if ok.mean() >= 0.8:
            return depth, ok
    if harmonic and near.sum() >= min_anchors:
        return allowed(_harmonic_inverse_depth(mask, known, t))
    return np.zeros(len(rc)), np.zeros(len(rc), dtype=bool)


def _harmonic_inverse_depth(mask: np.ndarray, anchor: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The harmonic interpolation (Laplace's equation, 4-neighbours) of the inverse depth of the
    ``anchor (h, w)`` pixels (depths ``t (h, w)``) into the ``mask (h, w)`` pixels, no flux across
    the mask's other edges. Returns ``(mask.sum(),)`` in the order of ``np.argwhere(mask)``."""
    import scipy.sparse
    import scipy.sparse.linalg

    n = int(mask.sum())
    index = np.full(mask.shape, -1)
    index[mask] = np.arange(n)
    ys, xs = np.nonzero(mask)
    index_p, anchor_p = np.pad(index, 1, constant_values=-1), np.pad(anchor & ~mask, 1)
    inv_p = np.pad(np.where(anchor, 1.0 / np.maximum(t, 1e-12), 0.0), 1)
    diag, rhs, rows, cols = np.zeros(n), np.zeros(n), [], []
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb, nb_anchor = index_p[ys + dy + 1, xs + dx + 1], anchor_p[ys + dy + 1, xs + dx + 1]
        diag += (nb >= 0) | nb_anchor
        rhs += np.where(nb_anchor, inv_p[ys + dy + 1, xs + dx + 1], 0.0)
        rows.append(np.arange(n)[nb >= 0])
        cols.append(nb[nb >= 0])
    r, c = np.concatenate(rows), np.concatenate(cols)
    lap = scipy.sparse.csr_matrix((-np.ones(len(r)), (r, c)), shape=(n, n)) + scipy.sparse.diags(diag)
    # a part of the mask that touches no anchor is singular: pin it to zero (no depth)
    lap = lap + scipy.sparse.diags(np.where(diag == 0, 1.0, 0.0))
    return scipy.sparse.linalg.spsolve(lap.tocsc(), rhs)


def _fit_inverse_depth_plane(rc: np.ndarray, t: np.ndarray, tol: float, min_anchors: int) -> np.ndarray | None:
    """``(a, b, c)`` with ``1 / t ~ a row + b col + c`` at the anchors ``rc (n, 2)`` of depths ``t
    (n,)`` (see :func:`fill_ambiguous`), or None where no plane holds."""
    if len(t) < min_anchors or min(np.ptp(rc[:, 0]), np.ptp(rc[:, 1])) < 2:
        return None
    design = np.column_stack([rc.astype(np.float64), np.ones(len(t))])
    use = np.ones(len(t), dtype=bool)
    for _ in range(3):
        coef = np.linalg.lstsq(design[use], 1.0 / t[use], rcond=None)[0]
        inv = design @ coef
        err = np.where(inv > 0, np.abs(1.0 / np.maximum(inv, 1e-12) - t), np.inf)
        use = err < 3 * tol
        if use.sum() < min_anchors:
            return None
    spread = rc[err < tol]
    if (err < tol).mean() < 0.8 or len(spread) < min_anchors or min(np.ptp(spread, axis=0)) < 2:
        return None
    return coef


def consistent_depths(
    depth: Tensor,
    confident: Tensor,
    stride: int,
    c2w: Tensor,
    intrinsics: Tensor,
    nbrs: Tensor,
    voxel: float,
    opts: SweepOptions,
) -> Tensor:
    """Multi-view geometric consistency, as in multi-view stereo's depth-map filtering: a
    confident depth is kept where, back-projected into at least ``min_consistent`` of its view's
    neighbours ``nbrs (v, m)``, it lands on a confident depth of theirs within ``margin`` voxels
    (z-depth). A depth found by chance on a textureless face agrees with no other view's.
    Returns ``(v, hs, ws)`` bool."""
    from nerf.render.rays import camera_rays, world_to_pixels

    n_views, hs, ws = depth.shape
    u, v = _swept_pixels(hs, ws, stride, depth.device)
    keep = torch.zeros_like(confident)
    for i in range(n_views):
        idx = confident[i].view(-1).nonzero().squeeze(-1)
        if idx.numel() == 0:
            continue
        k = intrinsics[i]
        o, d = camera_rays(c2w[i], k[0], k[1], k[2], k[3], u[idx], v[idx])
        x = o + depth[i].view(-1)[idx, None] * d
        agree = torch.zeros(idx.numel(), dtype=torch.int32, device=depth.device)
        for j in nbrs[i].tolist():
            uj, vj, zj = world_to_pixels(x, c2w[j], intrinsics[j].tolist())
            row, col, ok = _swept_cell(uj, vj, zj, stride, hs, ws)
            ok &= confident[j][row, col] & ((depth[j][row, col] - zj).abs() < opts.margin * voxel)
            agree += ok.int()
        keep[i].view(-1)[idx[agree >= opts.min_consistent]] = True
    return keep


def carve_hull(
    inside: Tensor,
    vertices: Tensor,
    depth: Tensor,
    confident: Tensor,
    stride: int,
    c2w: Tensor,
    intrinsics: Tensor,
    voxel: float,
    opts: SweepOptions,
) -> Tensor:
    """The hull's vertices that no kept depth carves (module docstring, step 4).

    ``inside (n,)`` bool hull vertices at ``vertices (n, 3)``; ``depth``, ``confident (v, hs,
    ws)`` and ``stride`` from :func:`sweep_depths`. Returns ``(n,)`` bool.
    """
    from nerf.render.rays import world_to_pixels

    idx = inside.nonzero().squeeze(-1)
    xyz = vertices[idx]
    votes = torch.zeros(len(idx), dtype=torch.int32, device=xyz.device)
    behind = torch.zeros_like(votes)
    n_views, hs, ws = depth.shape
    for i in range(n_views):
        if not confident[i].any():
            continue
        u, v, z = world_to_pixels(xyz, c2w[i], intrinsics[i].tolist())
        row, col, ok = _swept_cell(u, v, z, stride, hs, ws)
        conf = confident[i][row, col] & ok
        # the ray's length per unit of z-depth at this vertex, to put the margin in world units
        per_z = torch.sqrt(
            ((u - intrinsics[i, 2]) / intrinsics[i, 0]) ** 2 + ((v - intrinsics[i, 3]) / intrinsics[i, 1]) ** 2 + 1
        )
        front = z * per_z < (depth[i][row, col] * per_z - opts.margin * voxel)
        votes += (conf & front).int()
        behind += (conf & ~front).int()
    out = inside.clone()
    out[idx[(votes >= opts.min_votes) & (votes > behind)]] = False
    return out


def carved_region(carved: Tensor, outside: Tensor, res: int, open_voxels: int) -> Tensor:
    """What carving removes: the vertex set ``carved (n,)``, morphologically opened by a ball of
    ``open_voxels`` (spikes and sheets thinner than that are the noise of single depths), and
    then only where connected to ``outside (n,)`` (:func:`reachable_outside`). Returns (n,) bool."""
    from scipy import ndimage

    c = carved.view(res, res, res).cpu().numpy()
    if open_voxels > 0:
        ball = ndimage.generate_binary_structure(3, 1)
        c = ndimage.binary_opening(c, ball, iterations=open_voxels)
    free = reachable_outside(torch.from_numpy(c) | outside.view(res, res, res).cpu())
    return (free.view(-1) & ~outside.cpu()).to(carved.device)


def reachable_outside(outside: Tensor) -> Tensor:
    """The part of the vertex set ``outside (r, r, r)`` connected (6-neighbours) to the grid's
    faces or to the hull's outside: carving opens a concavity from outside, never a bubble inside
    the solid (an isolated wrong depth). Returns (r, r, r) bool, on the CPU."""
    from scipy import ndimage

    out = outside.cpu().numpy()
    labels, _ = ndimage.label(out)
    faces = np.concatenate([labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(), labels[:, :, [0, -1]].ravel()])
    keep = np.isin(labels, np.unique(faces[faces > 0]))
    return torch.from_numpy(keep)


def smooth_near(sdf: Tensor, carved: Tensor, sigma: float, reach: int = 3) -> Tensor:
    """``sdf (r, r, r)`` blurred by a Gaussian of ``sigma`` voxels within ``reach`` voxels of the
    ``carved (r, r, r)`` vertices, unchanged elsewhere: the carved surface is a staircase of
    whole voxels, the hull's elsewhere is already smooth. Returns (r, r, r) float32, on the CPU."""
    from scipy import ndimage

    c = carved.cpu().numpy()
    if not c.any():
        return sdf
    near = ndimage.binary_dilation(c, iterations=reach)
    s = sdf.cpu().numpy()
    return torch.from_numpy(np.where(near, ndimage.gaussian_filter(s, sigma), s).astype(np.float32))


def stereo_hull_sdf(
    rgba: Tensor, c2w: Tensor, intrinsics: Tensor, aabb: Tensor, res: int, opts: SweepOptions = SweepOptions()
) -> tuple[Tensor, dict] | None:
    """The visual hull of the masks carved by plane-sweep stereo, as a signed distance.

    ``rgba (v, h, w, 4)`` straight colour and alpha; the rest as
    :func:`nerf.fields.hull.visual_hull_sdf`. Returns ``(sdf (res, res, res), facts)`` (facts:
    the hull's vertices, those carved, and :func:`sweep_depths`' pixel counts), or None where the
    hull has no surface on the grid.
    """
    from nerf.fields.hull import grid_vertices, hull_inside, signed_distance

    aabb = torch.as_tensor(aabb, dtype=torch.float32, device=rgba.device)
    c2w, intrinsics, rgba = c2w.float(), intrinsics.float(), rgba.float()
    verts = grid_vertices(aabb, res)
    inside = hull_inside(verts, c2w, intrinsics, rgba[..., 3])
    hull = signed_distance(inside.view(res, res, res))
    if hull is None:
        return None
    voxel = float((aabb[1] - aabb[0]).max()) / (res - 1)
    depth, confident, stride, counts = sweep_depths(rgba, c2w, intrinsics, hull.to(rgba.device), aabb, opts)
    left = carve_hull(inside, verts, depth, confident, stride, c2w, intrinsics, voxel, opts)
    kept = inside & ~carved_region(inside & ~left, ~inside, res, opts.open_voxels).to(inside.device)
    sdf = signed_distance(kept.view(res, res, res))
    if sdf is not None and opts.smooth_voxels > 0:
        sdf = smooth_near(sdf, (inside & ~kept).view(res, res, res), opts.smooth_voxels)
    facts = {"hull_vertices": int(inside.sum()), "carved_vertices": int(inside.sum() - kept.sum()), **counts}
    return (hull if sdf is None else sdf), facts
