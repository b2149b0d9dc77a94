"""Geometry metrics between a predicted and a ground-truth mesh (Chamfer, F-score, normals).

Both surfaces are sampled uniformly by area (``trimesh.sample.sample_surface`` with a seed,
each point keeping its face normal) and matched to their nearest neighbour on the other surface
(``scipy.spatial.cKDTree``).

* accuracy: mean distance pred -> GT; completeness: mean distance GT -> pred.
* Chamfer-L1: (accuracy + completeness) / 2; Chamfer-L2: (mean d_pg^2 + mean d_gp^2) / 2.
* precision(tau): fraction of pred points within tau of GT; recall(tau): GT points within tau of
  pred; F-score = 2 P R / (P + R) (0 when both are 0).
* normal consistency: mean over both directions of ``|dot(n, n_nearest)|`` (orientation-free);
  None for a point cloud without normals.

A point cloud (:func:`compare_points`, ``eval geometry --points``) is scored the same way, its
points (all, or a seeded subsample of ``n_points``) taking the place of the predicted samples.

Thresholds default to fractions of the GT bounding-box diagonal: the headline ``tau`` is 1%, and
the table holds 0.5%, 1%, 2% and 5%.

Visible-only mode: with ``gt_visible_points`` (surface points back-projected from the training
depth maps), a GT sample counts only when it lies within ``visible_radius`` of one of them, and a
pred sample only when its nearest GT sample counts; distances are still to the whole other
surface.

The picture ``geometry.png`` is drawn by :mod:`eval.geometry_pictures`.
"""

from __future__ import annotations

import numpy as np

from nerfkit.errors import MeshError

DEFAULT_TAU_FRACTIONS = (0.005, 0.01, 0.02, 0.05)


def sample_surface(mesh, n_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform area-weighted samples with their face normals.

    Returns
    -------
    points : (n_points, 3) float64
    normals : (n_points, 3) float64, unit
    """
    import trimesh

    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise MeshError("mesh has no faces (or zero area); cannot sample its surface")
    pts, fi = trimesh.sample.sample_surface(mesh, int(n_points), seed=seed)
    return np.asarray(pts, np.float64), np.asarray(mesh.face_normals[fi], np.float64)


def _prf(d_pg: np.ndarray, d_gp: np.ndarray, tau: float) -> tuple[float, float, float]:
    p = float(np.mean(d_pg < tau)) if len(d_pg) else 0.0
    r = float(np.mean(d_gp < tau)) if len(d_gp) else 0.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return p, r, f


def match_points(pred_pts, pred_nrm, gt_pts, gt_nrm) -> dict:
    """Nearest-neighbour distances and normal agreement both ways.

    ``pred_nrm`` may be None (a point cloud without normals): the normal dots are then None.

    Returns
    -------
    dict with ``d_pg (n_pred,)``, ``d_gp (n_gt,)``, ``i_pg (n_pred,)`` (index of the nearest GT
    point), ``dot_pg (n_pred,)``, ``dot_gp (n_gt,)`` (absolute normal dots, or None).
    """
    from scipy.spatial import cKDTree

    d_pg, i_pg = cKDTree(gt_pts).query(pred_pts, workers=-1)
    d_gp, i_gp = cKDTree(pred_pts).query(gt_pts, workers=-1)
    dot_pg = dot_gp = None
    if pred_nrm is not None:
        dot_pg = np.abs(np.sum(pred_nrm * gt_nrm[i_pg], 1))
        dot_gp = np.abs(np.sum(gt_nrm * pred_nrm[i_gp], 1))
    return dict(d_pg=d_pg, d_gp=d_gp, i_pg=i_pg, dot_pg=dot_pg, dot_gp=dot_gp)


def compare_meshes(
    pred,
    gt,
    n_points: int = 200_000,
    taus=None,
    seed: int = 0,
    tau: float | None = None,
    gt_visible_points: np.ndarray | None = None,
    visible_radius: float | None = None,
    return_samples: bool = False,
) -> dict:
    """Accuracy, completeness, Chamfer, F-score and normal consistency of ``pred`` vs ``gt``.

    Parameters
    ----------
    pred, gt : trimesh.Trimesh
        In the same frame and units.
    n_points : int
        Samples on each surface.
    taus : sequence of float or None
        Absolute F-score thresholds; None: 0.5%, 1%, 2%, 5% of the GT bbox diagonal.
    seed : int
        Sampling seed, the same for both surfaces (so a mesh compared with itself gives
        distance 0 and F-score 1 exactly).
    tau : float or None
        Headline threshold; None: 1% of the GT bbox diagonal.
    gt_visible_points : (m, 3) float or None
        Observed surface points (see the module docstring); None uses the whole GT surface.
    visible_radius : float or None
        Distance to an observed point within which a GT sample is visible; None: ``tau``.
    return_samples : bool
        Also return ``"samples"``: pred points (n, 3) and their distance to GT (n,).

    Returns
    -------
    dict of floats (and the ``thresholds`` list of dicts).
    """
    pp, pn = sample_surface(pred, n_points, seed)
    return compare_samples(pp, pn, gt, n_points, taus, seed, tau, gt_visible_points, visible_radius, return_samples)


def compare_points(
    points: np.ndarray,
    normals: np.ndarray | None,
    gt,
    n_points: int = 200_000,
    taus=None,
    seed: int = 0,
    tau: float | None = None,
    gt_visible_points: np.ndarray | None = None,
    visible_radius: float | None = None,
    return_samples: bool = False,
) -> dict:
    """:func:`compare_meshes` of a point cloud (e.g. Gaussian splatting's centres) against ``gt``.

    Accuracy is over the cloud's points (all of them, or a seeded subsample of ``n_points``
    when there are more), completeness from ``n_points`` GT surface samples to the nearest
    cloud point; the thresholds and the visible-only mode are those of :func:`compare_meshes`.

    Parameters
    ----------
    points : (n, 3) float
        In the GT's frame and units.
    normals : (n, 3) float or None
        Unit normals; None: ``normal_consistency`` is None.

    Returns
    -------
    dict as :func:`compare_meshes`, plus ``n_cloud_points`` (points in the cloud).
    """
    from eval.points import subsample

    pp, pn = subsample(np.asarray(points, np.float64), normals, n_points, seed)
    out = compare_samples(pp, pn, gt, n_points, taus, seed, tau, gt_visible_points, visible_radius, return_samples)
    out["n_cloud_points"] = int(len(points))
    return out


def compare_samples(pp, pn, gt, n_points, taus, seed, tau, gt_visible_points, visible_radius, return_samples) -> dict:
    """The scores of predicted surface points ``pp (n, 3)`` (normals ``pn`` or None) against
    ``n_points`` samples of ``gt`` drawn with ``seed`` (the parameters of :func:`compare_meshes`)."""
    diag = float(np.linalg.norm(gt.bounds[1] - gt.bounds[0]))
    tau = 0.01 * diag if tau is None else float(tau)
    if taus is None:
        taus = [f * diag for f in DEFAULT_TAU_FRACTIONS]
    gp, gn = sample_surface(gt, n_points, seed)
    mt = match_points(pp, pn, gp, gn)
    keep_p, keep_g = np.ones(len(pp), bool), np.ones(len(gp), bool)
    if gt_visible_points is not None:
        rad = tau if visible_radius is None else float(visible_radius)
        keep_p, keep_g = visible_samples(gp, mt["i_pg"], gt_visible_points, rad)
    out = surface_scores(mt, keep_p, keep_g, tau, taus, diag)
    out.update(n_points=int(n_points), seed=int(seed), visible_only=gt_visible_points is not None)
    if return_samples:
        out["samples"] = (pp[keep_p], mt["d_pg"][keep_p])
    return out


def visible_samples(gt_pts, i_pg, visible_points, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Which samples count when only the observed GT surface does.

    A GT sample counts when an observed point (``visible_points (m, 3)``) lies within
    ``radius``; a predicted sample counts when its nearest GT sample (``i_pg``) does.
    Returns ``keep_pred (n_pred,)``, ``keep_gt (n_gt,)`` bool. ValueError when nothing counts.
    """
    from scipy.spatial import cKDTree

    vis = np.asarray(visible_points, np.float64).reshape(-1, 3)
    if len(vis) == 0:
        raise ValueError("no observed surface points (the depth maps are empty)")
    dv, _ = cKDTree(vis).query(gt_pts, workers=-1, distance_upper_bound=radius)
    keep_g = np.isfinite(dv)
    if not keep_g.any():
        raise ValueError("no GT surface lies near the observed depth points")
    return keep_g[i_pg], keep_g


def surface_scores(mt: dict, keep_p, keep_g, tau: float, taus, diag: float) -> dict:
    """Accuracy, completeness, Chamfer, normal consistency and F-scores of matched samples
    (:func:`match_points`) restricted to ``keep_p`` / ``keep_g``."""
    dpg, dgp = mt["d_pg"][keep_p], mt["d_gp"][keep_g]
    acc = float(dpg.mean()) if len(dpg) else float("nan")
    comp = float(dgp.mean())
    p, r, f = _prf(dpg, dgp, tau)
    nc = None
    if mt["dot_pg"] is not None:
        nc_p = float(mt["dot_pg"][keep_p].mean()) if keep_p.any() else 0.0
        nc = 0.5 * nc_p + 0.5 * float(mt["dot_gp"][keep_g].mean())
    keys = ("tau", "tau_fraction_of_diagonal", "precision", "recall", "fscore")
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer_l1": 0.5 * (acc + comp),
        "chamfer_l2": 0.5 * (float(np.mean(dpg**2)) if len(dpg) else float("nan")) + 0.5 * float(np.mean(dgp**2)),
        "normal_consistency": nc,
        "tau": tau,
        "precision": p,
        "recall": r,
        "fscore": f,
        "thresholds": [dict(zip(keys, (float(t), float(t) / diag, *_prf(dpg, dgp, float(t))))) for t in taus],
        "gt_diagonal": diag,
        "n_pred_used": int(keep_p.sum()),
        "n_gt_used": int(keep_g.sum()),
    }


def depth_points(frames, stride: int = 4) -> np.ndarray:
    """Back-project z-depth maps to world points (pixels with depth 0 are skipped).

    Parameters
    ----------
    frames : datagen.dataset.Frames
        With ``depth (n, h, w)``, ``c2w (n, 4, 4)`` OpenGL, and the intrinsics.
    stride : int
        Use every ``stride``-th pixel along each axis.

    Returns
    -------
    (m, 3) float64 world points.
    """
    if frames.depth is None:
        raise ValueError(f"{frames.json_path}: no depth maps in this split (they are needed)")
    out = []
    h, w = frames.depth.shape[1:]
    jj, ii = np.meshgrid(np.arange(0, h, stride), np.arange(0, w, stride), indexing="ij")
    u, v = ii + 0.5, jj + 0.5
    for k in range(frames.depth.shape[0]):
        d = frames.depth[k][jj, ii].astype(np.float64)
        hit = d > 0
        fx, fy, cx, cy = frames.intrinsics(k)
        x = (u[hit] - cx) / fx * d[hit]
        y = -(v[hit] - cy) / fy * d[hit]
        cam = np.stack([x, y, -d[hit], np.ones_like(x)], 0)
        out.append((frames.c2w[k].astype(np.float64) @ cam)[:3].T)
    return np.concatenate(out, 0) if out else np.zeros((0, 3))


__all__ = [
    "DEFAULT_TAU_FRACTIONS",
    "compare_meshes",
    "compare_points",
    "compare_samples",
    "depth_points",
    "match_points",
    "sample_surface",
    "surface_scores",
    "visible_samples",
]
