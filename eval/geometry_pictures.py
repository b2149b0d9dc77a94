"""``geometry.png``: the predicted mesh (or point cloud) coloured by its distance to the ground
truth, beside the ground truth, from three directions (library; the metrics are :mod:`eval.geometry`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: camera directions of the geometry picture (azimuth, elevation in degrees; world z up)
PICTURE_VIEWS = ((45.0, 30.0), (165.0, 15.0), (285.0, 50.0))


def render_comparison(pred, gt, pred_dist: np.ndarray, path: str | Path, vmax: float, size: int = 320) -> Path:
    """Picture of the predicted mesh coloured by its distance to the GT, beside the GT.

    Both meshes are rendered with pyrender through OSMesa (as ``datagen``), shaded by the same
    world-fixed lights, from the three ``PICTURE_VIEWS`` around the GT's bounding sphere. Top
    row: the prediction, each vertex coloured by ``pred_dist`` on viridis from 0 to ``vmax``
    (yellow = ``vmax`` or farther); bottom row: the GT in grey. A colour bar gives the scale.

    Parameters
    ----------
    pred, gt : trimesh.Trimesh
    pred_dist : (n_pred_vertices,) float
        Distance of each predicted vertex to the GT surface.
    path : output PNG
    vmax : float
        Distance shown at the top of the colour scale (e.g. 5 tau).
    size : int
        Side of each panel in pixels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh
    from matplotlib import colormaps

    colored = trimesh.Trimesh(np.asarray(pred.vertices), np.asarray(pred.faces), process=False)
    rgb = colormaps["viridis"](np.clip(np.asarray(pred_dist, np.float64) / vmax, 0, 1))
    colored.visual.vertex_colors = np.round(rgb * 255).astype(np.uint8)
    plain = trimesh.Trimesh(np.asarray(gt.vertices), np.asarray(gt.faces), process=False)
    rows = _render_picture_rows((colored, plain), gt.bounds, size)
    fig, ax = plt.subplots(figsize=(3 * size / 100 + 1.2, 2 * size / 100 + 0.4), dpi=100, constrained_layout=True)
    im = ax.imshow(np.clip(np.concatenate(rows, 0), 0, 1), extent=None)
    ax.set_axis_off()
    ax.set_title("top: prediction coloured by distance to the ground truth; bottom: ground truth", fontsize=9)
    sm = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=ax, shrink=0.8, label="distance to GT (world units)")
    del im
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _render_picture_rows(meshes, bounds, size: int) -> list[np.ndarray]:
    """Each mesh from the ``PICTURE_VIEWS`` around the sphere of ``bounds``: one (size, 3 size, 3)
    row per mesh, rendered with datagen's pyrender renderer."""
    from datagen.render import Intrinsics, MeshRenderer
    from nerfkit.cameras import camera_radius, focal_from_fov, look_at_c2w

    centre = 0.5 * (bounds[0] + bounds[1])
    radius = 0.5 * float(np.linalg.norm(bounds[1] - bounds[0]))
    fov = 40.0
    dist = camera_radius(radius, fov, fill=0.95)
    f = focal_from_fov(size, fov)
    k = Intrinsics(width=size, height=size, fx=f, fy=f, cx=size / 2, cy=size / 2)
    a, e = np.radians(np.array(PICTURE_VIEWS)).T
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1)
    c2w = look_at_c2w(centre + dist * dirs, centre)
    rows = []
    for mesh in meshes:
        with MeshRenderer(
            [mesh],
            k,
            znear=max(dist - 2 * radius, 1e-3),
            zfar=dist + 2 * radius,
            supersample=2,
            outputs=("rgb",),
            background="white",
            # the mesh's own vertex normals: trimesh's split at sharp edges (smooth_shaded) takes
            # minutes on a noisy 100k-face extraction, for a picture
            smooth=False,
        ) as r:
            rows.append(np.concatenate([r.render(c)["rgba"][..., :3] for c in c2w], 1))
    return rows


def vertex_distances(mesh, points: np.ndarray) -> np.ndarray:
    """Distance of each vertex of ``mesh`` to the nearest of ``points (m, 3)``: (n_vertices,)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(np.asarray(mesh.vertices, np.float64), workers=-1)
    return d


def render_points_comparison(points, dist, gt_points, path: str | Path, vmax: float, n_max: int = 20_000) -> Path:
    """Picture of a point cloud coloured by its distance to the GT, beside GT surface samples.

    Matplotlib 3-D scatter plots from the ``PICTURE_VIEWS`` (world z up): top row the cloud's
    points (a seeded subsample of ``n_max``) coloured by ``dist`` on viridis from 0 to ``vmax``,
    bottom row ``gt_points`` in grey.

    Parameters
    ----------
    points : (n, 3) float
    dist : (n,) float
        Distance of each point to the GT surface.
    gt_points : (m, 3) float
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eval.points import subsample

    pts, d = subsample(np.asarray(points), np.asarray(dist, np.float64)[:, None], n_max, seed=0)
    gts, _ = subsample(np.asarray(gt_points), None, n_max, seed=0)
    lo, hi = gts.min(0), gts.max(0)
    centre, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo))
    fig = plt.figure(figsize=(10, 7), dpi=100)
    for row, (xyz, colour) in enumerate(((pts, d[:, 0]), (gts, None))):
        for col, (azim, elev) in enumerate(PICTURE_VIEWS):
            ax = fig.add_subplot(2, 3, 3 * row + col + 1, projection="3d")
            kw = dict(c=colour, cmap="viridis", vmin=0, vmax=vmax) if colour is not None else dict(c="0.5")
            sc = ax.scatter(*xyz.T, s=0.5, depthshade=False, **kw)
            ax.view_init(elev=elev, azim=azim)
            for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
                set_lim(c - half, c + half)
            ax.set_box_aspect((1, 1, 1))
            ax.set_axis_off()
            if row == 0 and col == 2:
                fig.colorbar(sc, ax=ax, shrink=0.7, label="distance to GT (world units)")
    fig.suptitle("top: point cloud coloured by distance to the ground truth; bottom: ground truth", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


__all__ = ["PICTURE_VIEWS", "render_comparison", "render_points_comparison", "vertex_distances"]
