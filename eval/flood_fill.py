"""The flood fill that keeps the outer surface of a density grid (library).

With ``fill`` (the default for runs, :mod:`eval.mesh`) the empty space is flood-filled from
outside and every region it does not reach is made solid (:func:`fill_interior`): no closed
shells inside solid objects.
"""

from __future__ import annotations

import numpy as np


def fill_interior(grid: np.ndarray, level: float, close: int = 0) -> np.ndarray:
    """Fill every region below ``level`` that is not connected to the grid's border.

    The density inside a solid object is never observed by a camera, so it may be low there,
    and the iso-surface then has closed shells inside the solid. Flood-filling the empty space
    from outside (face-connected points below ``level`` reached from the border) and raising every
    other point to at least ``level`` leaves one surface: the outer one. Points on the outer
    surface keep their values, so the surface is where it was.

    Parameters
    ----------
    grid : (nx, ny, nz) float
    level : float

    Returns
    -------
    (nx, ny, nz) float, a new array; equal to ``grid`` wherever the flood from outside reaches.
    """
    from scipy import ndimage

    empty = grid < level
    core = ndimage.binary_erosion(empty, iterations=close, border_value=1) if close > 0 else empty
    labels, n = ndimage.label(core)  # face connectivity: a pocket is outside only if open
    if n == 0:
        return grid.copy()
    border = np.unique(
        np.concatenate(
            [
                labels[[0, -1]].ravel(),
                labels[:, [0, -1]].ravel(),
                labels[:, :, [0, -1]].ravel(),
            ]
        )
    )
    outside = np.isin(labels, border[border > 0])
    if close > 0:  # grow the outside back into the empty space it was eroded from
        outside = ndimage.binary_dilation(outside, iterations=close, mask=empty)
    out = grid.copy()
    out[empty & ~outside] = max(float(grid.max()), level)
    return out


__all__ = ["fill_interior"]
