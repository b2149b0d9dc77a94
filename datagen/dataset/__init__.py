"""The dataset format: the one package that reads, writes and validates posed datasets.

A package of one module per role; import from ``datagen.dataset`` (its ``__all__``), not the modules:

- :mod:`~datagen.dataset.schema`      splits, defaults, the records :class:`Frames`, :class:`Dataset`, :class:`Camera`
- :mod:`~datagen.dataset.reader`      :func:`load_dataset` and ``scene.json``'s normalisation and background
- :mod:`~datagen.dataset.frames`      one split's frames: poses, cameras, images, depth, instance masks
- :mod:`~datagen.dataset.images`      image, depth and instance-mask files as arrays; undistortion, downscaling
- :mod:`~datagen.dataset.validation`  checks of the files' contents (errors name the file and field)
- :mod:`~datagen.dataset.ngp`         instant-ngp / nerfstudio captures: held-out split, scene box, near / far
- :mod:`~datagen.dataset.writer`      writing: a split's transforms JSON, JSON files, instance masks

Layout (NeRF-synthetic / "Blender" convention, read by every NeRF trainer)::

    DIR/transforms_{train,val,test}.json
    DIR/{train,val,test}/r_000.png          RGBA, 8-bit, straight alpha
    DIR/{train,val,test}/r_000_depth.npy    float32 (H, W) z-depth, 0 where nothing was hit
    DIR/{train,val,test}/r_000_normal.png   optional, world-frame normals as (n + 1) / 2
    DIR/{train,val,test}/r_000_instance.png optional, object ids: 0 = background, object i = i + 1;
                                            8-bit grey up to 255 objects, 16-bit above
    DIR/mesh.ply                            ground-truth mesh in the cameras' world frame
    DIR/scene.json                          generator settings, seed, versions, normalisation

Each transforms JSON holds ``camera_angle_x`` and ``frames`` (``file_path`` relative to DIR,
without extension, and ``transform_matrix``: the 4x4 camera-to-world ``c2w``, OpenGL camera axes:
x right, y up, the camera looks down -z). Ours adds the intrinsics ``fl_x, fl_y, cx, cy, w, h``
(pixels; pixel centres at integer + 0.5), the scene ``aabb`` ``[[xmin, ymin, zmin], [xmax, ymax,
zmax]]``, ``near``, ``far``, ``depth_type`` ("z": distance along the camera's -z axis, not along
the ray) and ``mesh_path``. Per frame, ``depth_path`` (and ``normal_path``, ``instance_path``)
where written, and ``transform_matrix_true`` where ``transform_matrix`` is a perturbed pose (pose
noise for robustness studies: the images were rendered from the true one). Images may be
non-square and the principal point anywhere.

The loader also reads the original NeRF-synthetic scenes (``camera_angle_x`` only, ``file_path``
like ``./train/r_0``; aabb defaults to [-1.5, 1.5]^3, near 2, far 6) and the instant-ngp /
nerfstudio form (one ``transforms.json`` with ``fl_x``, ``cx``, ... ; frames split into
train / val / test: every 8th frame is held out for val and test, the rest train).

Images are returned as float32 RGBA in [0, 1]. Grey, grey+alpha, palette, RGB and 16-bit PNGs are
converted (grey is replicated to RGB, a missing alpha is 1, 16-bit is divided by 65535).
"""

from __future__ import annotations

from datagen.dataset.frames import read_frames
from datagen.dataset.images import downscale_image, read_image, read_instance, undistort
from datagen.dataset.ngp import NGP_NEAR, NGP_OFFSET, NGP_SCALE, ngp_bounds, ngp_scale_offset
from datagen.dataset.reader import detect_kind, load_dataset, scene_background
from datagen.dataset.schema import (
    BACKGROUNDS,
    DEFAULT_AABB,
    DEFAULT_FAR,
    DEFAULT_NEAR,
    DISTORTION_KEYS,
    IMAGE_EXTS,
    OUTPUTS,
    SPLITS,
    Camera,
    Dataset,
    Frames,
)
from datagen.dataset.validation import MAX_BOX_REACH, check_box_reach
from datagen.dataset.writer import transforms_json, write_instance, write_json
from nerfkit.errors import DatasetError

__all__ = [
    "BACKGROUNDS",
    "DEFAULT_AABB",
    "DEFAULT_FAR",
    "DEFAULT_NEAR",
    "DISTORTION_KEYS",
    "IMAGE_EXTS",
    "MAX_BOX_REACH",
    "NGP_NEAR",
    "NGP_OFFSET",
    "NGP_SCALE",
    "OUTPUTS",
    "SPLITS",
    "Camera",
    "Dataset",
    "DatasetError",
    "Frames",
    "check_box_reach",
    "detect_kind",
    "downscale_image",
    "load_dataset",
    "ngp_bounds",
    "ngp_scale_offset",
    "read_frames",
    "read_image",
    "read_instance",
    "scene_background",
    "transforms_json",
    "undistort",
    "write_instance",
    "write_json",
]
