"""User-facing errors: one line that names the file and the field, exit status 2.

Library functions raise ``ValueError`` / ``FileNotFoundError`` (or these subclasses, which are
``ValueError`` too); the command layer (:func:`nerfkit.cli.run_main`) prints ``error: <message>``.
"""

from __future__ import annotations


class UserError(Exception):
    """An error caused by the user's input (a file, a flag, a value).

    The CLI prints ``error: <message>`` on one line and exits with status 2, with no traceback
    unless ``--debug`` is given. Messages name the file and the field, e.g.
    ``transforms_train.json: frames[3].transform_matrix: not a 4x4 matrix``.
    """


class DatasetError(UserError, ValueError):
    """A dataset folder or file that does not follow the NeRF-synthetic format."""


class MeshError(UserError, ValueError):
    """A mesh file that cannot be loaded or holds no usable geometry."""
