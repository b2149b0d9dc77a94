"""Radiance fields: modules that map world points (and view directions) to density and colour.

``base`` (the :class:`Field` protocol and :class:`FieldBase`: what every field declares), the
fields ``grid``, ``sdf`` and ``mlp``, ``occupancy`` (the occupancy grid), ``model`` (a run's
coarse and fine fields); plain functions on tensors in ``encoding``, ``trilinear`` and ``hull``.
"""

from nerf.fields.base import Field, FieldBase, ParamGroup, check_finite
from nerf.fields.grid import GridField
from nerf.fields.mlp import NeRFField
from nerf.fields.model import NeRFModel, make_field
from nerf.fields.occupancy import OccupancyGrid
from nerf.fields.sdf import SDFGridField
from nerf.fields.trilinear import grid_read

__all__ = [
    "Field",
    "FieldBase",
    "GridField",
    "NeRFField",
    "NeRFModel",
    "OccupancyGrid",
    "ParamGroup",
    "SDFGridField",
    "check_finite",
    "grid_read",
    "make_field",
]
