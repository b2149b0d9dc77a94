"""Mesh extraction by TSDF fusion of rendered depth maps (Open3D), the second extractor.

The run renders every training view (colour, median depth, opacity); pixels whose opacity is
below ``min_opacity`` are dropped (depth 0), and the depth maps are fused into a truncated signed
distance volume (``open3d.pipelines.integration.ScalableTSDFVolume``, colour integrated too),
whose zero level set is the surface. Unlike marching cubes on the density, only surface that some
training view sees is fused, so no closed shells inside solids can appear.

Camera conventions: our cameras are OpenGL (x right, y up, looking down -z) with pixel centres at
``(i + 0.5, j + 0.5)``; Open3D's are OpenCV (x right, y down, looking down +z) with pixel ``i``
centred on the integer ``i``. :func:`fuse_depth_maps` converts both.
"""

from __future__ import annotations

import numpy as np

#: OpenGL camera axes -> OpenCV camera axes (flip y and z)
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def fuse_depth_maps(
    depths: np.ndarray,
    c2w: np.ndarray,
    intrinsics: np.ndarray,
    aabb,
    res: int,
    trunc_voxels: float = 3.0,
    colors: np.ndarray | None = None,
    depth_max: float | None = None,
    progress: bool = False,
):
    """Fuse z-depth maps into a TSDF over a cube around ``aabb`` and extract its surface.

    Parameters
    ----------
    depths : (n, h, w) float
        z-depth (along the camera's -z axis) in world units; 0 where a pixel sees nothing.
    c2w : (n, 4, 4) float
        Camera-to-world, OpenGL axes.
    intrinsics : (n, 4) float
        ``fx, fy, cx, cy`` in pixels, pixel centres at ``+0.5``.
    aabb : (2, 3) float
        The volume is the cube of edge ``max(aabb[1] - aabb[0])`` from ``aabb[0]``.
    res : int
        Voxels per edge of the cube (``UniformTSDFVolume``; the voxel is edge / res).
    trunc_voxels : float
        Truncation distance in voxels. The projective distance along a camera ray overestimates
        the distance to a curved surface, which biases the zero crossing by about 1% of a voxel
        on a sphere (inwards below 2.5 voxels, outwards above; tested).
    colors : (n, h, w, 3) float in [0, 1] or None
        Integrated as vertex colours when given.
    depth_max : float or None
        Depths beyond this are ignored; None: no limit.

    Returns
    -------
    trimesh.Trimesh
        The zero level set, with vertex colours when ``colors`` is given; may be empty.
    """
    from tqdm import tqdm

    depths = np.asarray(depths, np.float32)
    n, h, w = depths.shape
    vol = _tsdf_volume(aabb, res, trunc_voxels, colors is not None)
    dmax = float(depths.max()) * 1.01 + 1.0 if depth_max is None else float(depth_max)
    for i in tqdm(range(n), desc="tsdf fusion", unit="view", disable=not progress, leave=False):
        col = None if colors is None else colors[i]
        _integrate(vol, depths[i], col, np.asarray(c2w[i], np.float64), intrinsics[i], dmax)
    return _extract(vol, colors is not None)


def _tsdf_volume(aabb, res: int, trunc_voxels: float, with_color: bool):
    """Open3D's ``UniformTSDFVolume`` over the cube of edge ``max(aabb[1] - aabb[0])``."""
    import open3d as o3d

    aabb = np.asarray(aabb, np.float64)
    length = float(np.max(aabb[1] - aabb[0]))
    if not (length > 0 and int(res) >= 2):
        raise ValueError(f"need a non-empty aabb and res >= 2, got {aabb.tolist()} and {res}")
    voxel = length / int(res)
    types = o3d.pipelines.integration.TSDFVolumeColorType
    # (ScalableTSDFVolume of open3d 0.20 extracts nothing from the same input; the uniform one works)
    return o3d.pipelines.integration.UniformTSDFVolume(
        length=length,
        resolution=int(res),
        sdf_trunc=float(trunc_voxels) * voxel,
        color_type=types.RGB8 if with_color else types.NoColor,
        origin=aabb[0].reshape(3, 1),
    )


def _integrate(vol, depth: np.ndarray, color, c2w: np.ndarray, intrinsics, depth_max: float) -> None:
    """Fuse one z-depth map (h, w) (and its colour (h, w, 3) in [0, 1], or None)."""
    import open3d as o3d

    h, w = depth.shape
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    cam = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx - 0.5, cy - 0.5)
    extrinsic = np.linalg.inv(c2w @ GL_TO_CV)
    if color is not None:
        col = np.ascontiguousarray(np.clip(np.round(color * 255.0), 0, 255).astype(np.uint8))
    else:
        col = np.zeros((h, w, 3), np.uint8)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(col),
        o3d.geometry.Image(np.ascontiguousarray(depth)),
        depth_scale=1.0,
        depth_trunc=depth_max,
        convert_rgb_to_intensity=False,
    )
    vol.integrate(rgbd, cam, extrinsic)


def _extract(vol, with_color: bool):
    """The volume's zero level set as a trimesh (vertex colours when fused with colour)."""
    import trimesh

    om = vol.extract_triangle_mesh()
    v = np.asarray(om.vertices)
    f = np.asarray(om.triangles)
    mesh = trimesh.Trimesh(v, f, process=False)
    if with_color and om.has_vertex_colors() and len(v):
        c = np.asarray(om.vertex_colors)
        mesh.visual.vertex_colors = np.concatenate(
            [np.round(np.clip(c, 0, 1) * 255), np.full((len(c), 1), 255)], 1
        ).astype(np.uint8)
    return mesh


def render_training_depths(run, frames, min_opacity: float = 0.5, stride: int = 1, progress: bool = True) -> dict:
    """Render the run at the training cameras (dense sampler): colour, median depth masked by opacity.

    Parameters
    ----------
    run : nerf.train.checkpoint.Run
    frames : datagen.dataset.Frames
    min_opacity : float
        Pixels whose rendered opacity is below this get depth 0 (not fused).
    stride : int
        Use every ``stride``-th view.

    Returns
    -------
    dict with ``depths (m, h, w)``, ``colors (m, h, w, 3)``, ``c2w (m, 4, 4)``,
    ``intrinsics (m, 4)`` as float32 numpy arrays.
    """
    import dataclasses

    import torch
    from tqdm import tqdm

    from nerf.render import render_image

    bg = torch.as_tensor(run.eval_background, dtype=torch.float32).reshape(3)
    # depth maps from the dense sampler (64 stratified + 64 importance samples): its median depth
    # is placed more finely than by the 16 resampled intervals of the sparse one (measured on the
    # 2-minute demo run of primitives: tsdf F@1% 0.997 with it, 0.914 with the run's sparse sampler)
    # The SDF field renders only through the sparse sampler's intervals (NeuS's opacity needs their
    # edges; its test renders take n_fine_test, 64, intervals)
    options = run.config.render
    if not run.model.fine.needs_interval_edges:
        options = dataclasses.replace(options, sampler="dense", n_coarse=64, n_fine=64)
    idx = list(range(0, frames.n, max(1, int(stride))))
    depths, colors = [], []
    for i in tqdm(idx, desc="render depth", unit="view", disable=not progress, leave=False):
        out = render_image(
            run.model,
            torch.from_numpy(np.asarray(frames.c2w[i], np.float32)),
            frames.intrinsics(i),
            frames.width,
            frames.height,
            options,
            bg,
        )
        d = out.depth_median.cpu().numpy()
        keep = (out.opacity.cpu().numpy() >= min_opacity) & (d > 0)
        depths.append(np.where(keep, d, 0.0).astype(np.float32))
        colors.append(out.rgb.clamp(0, 1).cpu().numpy().astype(np.float32))
    K = np.stack([frames.fx, frames.fy, frames.cx, frames.cy], -1)[idx].astype(np.float32)
    return dict(
        depths=np.stack(depths), colors=np.stack(colors), c2w=np.asarray(frames.c2w, np.float32)[idx], intrinsics=K
    )


__all__ = [
    "GL_TO_CV",
    "fuse_depth_maps",
    "render_training_depths",
]
