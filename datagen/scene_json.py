"""The contents of a dataset's ``scene.json`` (``datagen make-scene``): settings, source,
normalisation, cameras, objects, pose noise and versions."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from datagen.camera_plan import CameraPlan, framing_fov
from datagen.geometry import Geometry
from datagen.scene_config import SCENE_JSON_LEFT_OUT, MakeSceneConfig
from nerfkit.meta import versions


def scene_info(cfg: MakeSceneConfig, plan: CameraPlan, geo: Geometry, outputs) -> dict:
    """The contents of ``scene.json``: settings, source, normalisation, cameras, objects, versions."""
    settings = {
        key: val for key, val in dataclasses.asdict(cfg).items() if key not in SCENE_JSON_LEFT_OUT
    }  # so the same scene elsewhere (or with other --workers) is identical
    k = plan.intrinsics
    s2w = geo.s2w
    what = "the scene frame (objects placed as in the scene file)" if cfg.scene else "source"
    return {
        "generator": "datagen make-scene",
        "settings": settings,
        "seed": cfg.seed,
        "source": geo.source,
        "normalization": {
            "source_to_world": s2w.tolist(),
            "world_to_source": np.linalg.inv(s2w).tolist(),
            "scale": float(np.cbrt(np.linalg.det(s2w[:3, :3]))),
            "up": cfg.up,
            "description": f"world = {what} rotated (up axis -> +z), centred on its bounding "
            "box and scaled so the largest side spans [-1, 1]",
        },
        "objects": geo.objects,
        "camera": {
            "radius": plan.radius,
            "fov_deg": cfg.fov,
            "fl_x": k.fx,
            "fl_y": k.fy,
            "cx": k.cx,
            "cy": k.cy,
            "w": k.width,
            "h": k.height,
            "convention": "opengl",
            "world_up": [0.0, 0.0, 1.0],
            "framing_fov_deg": framing_fov(cfg, k),
        },
        "pose_noise": {
            "rotation_std_deg": cfg.pose_noise_deg,
            "centre_std_frac": cfg.pose_noise_frac,
            "splits": sorted(plan.noisy),
        },
        "bounding_sphere_radius": plan.r_object,
        "near": plan.near,
        "far": plan.far,
        "aabb": plan.aabb.tolist(),
        "background": cfg.background,
        "depth_type": "z",
        "outputs": list(outputs),
        "splits": {s: len(c) for s, c in plan.poses.items()},
        "gl_platform": os.environ.get("PYOPENGL_PLATFORM", ""),
        "versions": versions("nerfkit", "numpy", "trimesh", "pyrender", "PyOpenGL", "pillow"),
    }
