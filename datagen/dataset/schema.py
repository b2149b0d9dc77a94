"""The dataset format's names and records: splits, defaults, :class:`Frames`, :class:`Dataset`, :class:`Camera`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SPLITS = ("train", "val", "test")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr", "")
DEFAULT_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))  # original NeRF-synthetic scenes
DEFAULT_NEAR, DEFAULT_FAR = 2.0, 6.0
BACKGROUNDS = ("white", "black", "transparent")  # scene.json "background": the RGB stored where alpha is 0
OUTPUTS = ("rgb", "depth", "normal", "instance")  # what a view may have: image, depth_path, normal_path, instance_path


@dataclass
class Frames:
    """The views of one split.

    Attributes
    ----------
    images : (n, h, w, 4) float32
        RGBA in [0, 1], straight (not premultiplied) alpha.
    c2w : (n, 4, 4) float32
        Camera-to-world, OpenGL camera axes (x right, y up, looking down -z).
    fx, fy, cx, cy : (n,) float32
        Pinhole intrinsics in pixels; pixel (i, j) has its centre at (i + 0.5, j + 0.5).
    depth : (n, h, w) float32 or None
        z-depth (along the camera's -z axis), 0 where the pixel sees no surface.
    names : list of str
        ``file_path`` of each frame as written in the JSON.
    instance : (n, h, w) int32 or None
        Object ids (0 = background) where every frame has an ``instance_path``.
    c2w_true : (n, 4, 4) float32 or None
        The poses the images were rendered from, where every frame has ``transform_matrix_true``
        (``c2w`` is then the perturbed one).
    """

    images: np.ndarray
    c2w: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    depth: np.ndarray | None
    names: list[str]
    json_path: Path
    instance: np.ndarray | None = None
    c2w_true: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def intrinsics(self, i: int) -> tuple[float, float, float, float]:
        return float(self.fx[i]), float(self.fy[i]), float(self.cx[i]), float(self.cy[i])


@dataclass
class Dataset:
    """A posed dataset: splits of frames plus the scene's bounds.

    Attributes
    ----------
    root : Path
    splits : dict of str to Frames
    aabb : (2, 3) float32
        Scene box in world units: ``[min_xyz, max_xyz]``.
    near, far : float
        Ray-parameter bounds (z-depth, see ``nerf.rays``).
    mesh_path : Path or None
        Ground-truth mesh in the world frame, where the dataset has one.
    world_to_source : (4, 4) float64
        Maps world (normalised) coordinates back to the mesh's own units (identity if unknown).
    kind : str
        "nerfkit", "blender" or "instant-ngp".
    """

    root: Path
    splits: dict[str, Frames]
    aabb: np.ndarray
    near: float
    far: float
    mesh_path: Path | None = None
    world_to_source: np.ndarray = field(default_factory=lambda: np.eye(4))
    kind: str = "blender"

    @property
    def scale_to_source(self) -> float:
        """Length in source units of one world unit."""
        return float(np.cbrt(abs(np.linalg.det(self.world_to_source[:3, :3]))))


# OpenCV's radial-tangential model, in cv2's order (instant-ngp: "k1 k2 p1 p2" in transforms.json)
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


@dataclass
class Camera:
    """Pinhole intrinsics of one frame in pixels (pixel centres at integer + 0.5), and its lens
    distortion ``(k1, k2, p1, p2, k3)`` in OpenCV's model (all 0: none)."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0,) * 5
