"""Where the cameras of ``datagen make-scene`` are and what they see: intrinsics, framing,
the splits' poses (:mod:`datagen.cameras`), near / far and the scene box."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from datagen import cameras
from datagen.scene_config import MakeSceneConfig, image_size
from nerfkit.cameras import camera_radius, focal_from_fov
from nerfkit.errors import UserError


@dataclass
class CameraPlan:
    """Where the cameras of a scene are and what they see (world units)."""

    radius: float  # camera distance from the origin
    r_object: float  # bounding-sphere radius of the object about the origin
    r_box: float  # bounding-sphere radius of the normalised box
    near: float
    far: float
    aabb: np.ndarray  # (2, 3) scene box, the mesh bounds padded by 5% of the largest side
    intrinsics: object  # datagen.render.Intrinsics
    poses: dict  # split name -> (n, 4, 4) c2w, splits without views left out
    noisy: dict = field(default_factory=dict)  # split name -> (n, 4, 4) perturbed c2w (--pose-noise-*)

    @property
    def n_views(self) -> int:
        return sum(len(c) for c in self.poses.values())


def intrinsics(cfg: MakeSceneConfig):
    """The pinhole camera of ``cfg`` (:class:`datagen.render.Intrinsics`).

    ``fl_x`` from ``--focal`` or else ``--fov`` over the width; ``fl_y`` from ``--focal``, else
    ``--fov-y`` over the height, else ``fl_x`` (square pixels); the principal point is the image
    centre moved by ``--cx`` (right) and ``--cy`` (down) pixels.
    """
    from datagen.render import Intrinsics

    w, h = image_size(cfg)
    fx = cfg.focal if cfg.focal > 0 else focal_from_fov(w, cfg.fov)
    fy = cfg.focal if cfg.focal > 0 else (focal_from_fov(h, cfg.fov_y) if cfg.fov_y > 0 else fx)
    return Intrinsics(w, h, fx, fy, w / 2.0 + cfg.cx, h / 2.0 + cfg.cy)


def framing_fov(cfg: MakeSceneConfig, k) -> float:
    """The field of view (degrees) the object is framed in: ``--fov`` for a square image with the
    principal point at its centre, else twice the narrowest angle from the optical axis to an
    image edge."""
    if k.width == k.height and cfg.focal == 0 and cfg.fov_y == 0 and cfg.cx == 0 and cfg.cy == 0:
        return cfg.fov
    half_x = math.atan(min(k.cx, k.width - k.cx) / k.fx)
    half_y = math.atan(min(k.cy, k.height - k.cy) / k.fy)
    return math.degrees(2.0 * min(half_x, half_y))


def plan_cameras(cfg: MakeSceneConfig, meshes: list) -> CameraPlan:
    """The cameras: the object's bounding sphere (about the origin) fills ~90% of the view (of
    :func:`framing_fov`)."""
    from datagen import scene

    verts = np.concatenate([np.asarray(m.vertices) for m in meshes])
    r_object = float(np.max(np.linalg.norm(verts, axis=1)))
    lo, hi = scene.mesh_bounds(meshes)
    r_box = float(0.5 * np.linalg.norm(hi - lo))
    k = intrinsics(cfg)
    if cfg.radius > 0:
        if cfg.radius <= r_object:
            raise UserError(
                f"--radius: {cfg.radius} puts the cameras inside the object (its bounding "
                f"sphere has radius {r_object:.3f})"
            )
        radius = float(cfg.radius)
    else:
        radius = camera_radius(r_object, framing_fov(cfg, k), fill=0.9)
    pad = 0.05 * float(np.max(hi - lo))
    rng = np.random.default_rng(cfg.seed)
    poses = cameras.split_cameras(
        cfg.views,
        cfg.val_views,
        cfg.test_views,
        radius,
        cfg.hemisphere,
        cfg.sampling,
        cfg.jitter,
        rng,
    )
    if cfg.path != "none":
        poses["path"] = cameras.path_cameras(cfg.path, cfg.path_views, radius, cfg.hemisphere)
    noisy = {}
    if cfg.pose_noise_deg > 0 or cfg.pose_noise_frac > 0:
        noise_rng = np.random.default_rng([cfg.seed, 1])  # its own stream: the cameras stay as without noise
        noisy["train"] = cameras.perturb_poses(poses["train"], cfg.pose_noise_deg, cfg.pose_noise_frac, noise_rng)
    return CameraPlan(
        radius=radius,
        r_object=r_object,
        r_box=r_box,
        near=max(radius - 1.05 * r_box, 0.05 * radius),
        far=radius + 1.05 * r_box,
        aabb=np.stack([lo - pad, hi + pad]),
        intrinsics=k,
        poses={s: c for s, c in poses.items() if len(c)},
        noisy=noisy,
    )
