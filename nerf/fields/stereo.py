"""Carving the visual hull by multi-view stereo: what the silhouettes cannot show.

The visual hull fills every concavity that no silhouette reveals (the inside of a cup, a dent in
a ball), and an SDF grid started there cannot move its surface that far: each vertex moves a
fraction of a voxel per step, and only while the surface is within a voxel of it. This module
finds those surfaces before training, by a plane sweep along each training pixel's ray:

1. **Photo-consistency** (:func:`photo_cost`): a point on a diffuse surface under fixed lights
   has the same colour in every view that sees it. A candidate point is projected into the
   pixel's ``n_neighbours`` nearest views (by the angle between optical axes); its cost is the
   mean absolute colour difference of the better half of the valid comparisons (in front of
   the camera, inside the image, on an alpha > 0.5 pixel), so that views that do not see the
   point (occluded) do not count, as in multi-view stereo.
2. **Sweep** (:func:`sweep_depths`): ``n_depths`` candidates inside the hull along each ray
   of an object pixel; the depth of least cost is kept where it is *confident*: deeper than the
   hull's entry by more than a voxel, the entry's cost larger than it by at least
   ``min_gain``, and the least cost below ``max_cost``. A textureless flat face has the same
   cost at every depth and keeps its hull; a specular one has no low cost.
3. **Consistency** (:func:`consistent_depths`): a confident depth is kept where at least
   ``min_consistent`` neighbours have a confident depth that agrees with it (within ``margin``
   voxels), as multi-view stereo filters its depth maps: a depth found by chance on a
   textureless face agrees with no other view's.
4. **Carving** (:func:`carve_hull`, :func:`carved_region`): a hull vertex in front of a kept
   depth (by more than ``margin`` voxels) in at least ``min_votes`` views, and in more views than
   it lies behind one, is outside; that set is opened by ``open_voxels`` (spikes) and kept only
   where it connects to the outside (no bubbles inside the solid). The signed distance is taken
   of what is left (:func:`nerf.fields.hull.signed_distance`) and blurred by ``smooth_voxels``
   near what was carved (:func:`smooth_near`: the carved surface is a staircase of voxels).

Where photo-consistency cannot decide, nothing is carved: a flat bottom of one colour (the
inside of a plain cup) looks the same from every depth in front of it, so the sweep finds the
first consistent depth, not the bottom (the cup is carved part of the way, and its F-score
falls: docs/benchmarks.md, so ``TrainConfig.stereo_carve`` is off by default).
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
    ranked = torch.where(valid, err, torch.full_like(err, float("inf"))).sort(dim=-1).values
    n_valid = valid.sum(-1)
    keep = ((n_valid + 1) // 2) if n_best <= 0 else n_valid.clamp(max=n_best)
    keep = keep.clamp(min=1)
    use = torch.arange(k, device=err.device) < keep.unsqueeze(-1)
    cost = torch.where(use, ranked, torch.zeros_like(ranked)).sum(-1) / keep
    return torch.where(n_valid >= 2, cost, torch.full_like(cost, float("inf")))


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


def _sweep_view(i, ref_rgb, u, v, rgba, c2w, intrinsics, w2c, nbrs, hull_sdf, aabb, frac, voxel, opts):
    """:func:`sweep_depths` for the object pixels ``u, v (m,)`` of view ``i`` with colours
    ``ref_rgb (m, 3)`` and neighbours ``nbrs (k,)``. Returns which of them got a confident depth
    ``(m,)`` bool, those depths (z-depth), and how many pixels were swept."""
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
    found = torch.zeros_like(go)
    if not go.any():
        return found, t[:0, 0], 0
    t, pts, inside, entry, entry_cost, d = t[go], pts[go], inside[go], entry[go], entry_cost[go], d[go]
    ray, cand = inside.nonzero(as_tuple=True)
    cost = torch.full_like(t, float("inf"))
    cost[ray, cand] = photo_cost(
        pts[ray, cand], ref_rgb[go][ray], nbrs.expand(len(ray), -1), rgba, w2c, intrinsics, opts.n_best
    )
    best_cost, best = cost.min(-1)
    t_best = t.gather(1, best[:, None]).squeeze(1)
    t_entry = t.gather(1, entry[:, None]).squeeze(1)
    deeper = (t_best - t_entry) * d.norm(dim=-1) > voxel  # t is z-depth along a non-unit d
    ok = deeper & (entry_cost - best_cost >= opts.min_gain) & (best_cost <= opts.max_cost)
    found[go.nonzero().squeeze(-1)[ok]] = True
    return found, t_best[ok], int(go.sum())


def sweep_depths(
    rgba: Tensor, c2w: Tensor, intrinsics: Tensor, hull_sdf: Tensor, aabb: Tensor, opts: SweepOptions
) -> tuple[Tensor, Tensor, int, dict]:
    """Per-view plane-sweep depth inside the hull (module docstring, steps 2 and 3).

    ``rgba (v, h, w, 4)``, ``c2w (v, 4, 4)``, ``intrinsics (v, 4)``; ``hull_sdf (r, r, r)`` in
    voxels over ``aabb (2, 3)``. Returns ``depth (v, hs, ws)`` z-depth at the swept pixels (a
    stride ``s`` of the image, pixel centres ``s * i + s / 2``), 0 where not confident;
    ``confident (v, hs, ws)`` bool (after :func:`consistent_depths`); the stride ``s``; and the
    counts of pixels swept (their hull entry disagrees), confident and consistent.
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
    swept = 0
    for i in range(n_views):
        ref = rgba[i][(v.long()).clamp(max=h - 1), (u.long()).clamp(max=w - 1)]  # nearest pixel
        idx = (ref[:, 3] > 0.99).nonzero().squeeze(-1)
        if idx.numel() == 0:
            continue
        found, t_found, n_swept = _sweep_view(
            i, ref[idx, :3], u[idx], v[idx], rgba, c2w, intrinsics, w2c, nbrs[i], hull_sdf, aabb, frac, voxel, opts
        )
        swept += n_swept
        depth[i, idx[found]] = t_found
        confident[i, idx[found]] = True
    depth, confident = depth.view(n_views, hs, ws), confident.view(n_views, hs, ws)
    keep = consistent_depths(depth, confident, stride, c2w, intrinsics, nbrs, voxel, opts)
    counts = {"swept_pixels": swept, "confident_pixels": int(confident.sum()), "consistent_pixels": int(keep.sum())}
    return torch.where(keep, depth, torch.zeros_like(depth)), keep, stride, counts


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
