"""Compatibility re-export: the errors live in :mod:`nerfkit.errors`."""

# compat: removed after merge (nerf/train.py and nerf/config.py still import datagen.errors)
from nerfkit.errors import DatasetError, MeshError, UserError

__all__ = ["DatasetError", "MeshError", "UserError"]
