"""Camera placement of a dataset: view directions, splits and paths (look-at poses, focal length
and camera radius are in :mod:`nerfkit.cameras`).

The world is z-up. Cameras sit on a sphere of radius ``radius`` around the origin and look at
it; ``c2w`` is camera-to-world with OpenGL camera axes (x right, y up, looking down -z).
"""

from __future__ import annotations

import math

import numpy as np

from nerfkit.cameras import look_at_c2w

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


SAMPLINGS = ("fibonacci", "random")  # how the view directions are drawn (split_cameras)
PATHS = ("orbit", "spiral")  # the smooth camera paths (path_cameras)


def fibonacci_directions(
    n: int, hemisphere: bool = False, jitter: float = 0.0, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Nearly uniform unit directions on a Fibonacci spiral.

    Parameters
    ----------
    n : int
        Number of directions.
    hemisphere : bool
        Only the upper (z > 0) hemisphere.
    jitter : float
        Random displacement of each point, as a fraction of the mean spacing (0 = none). With an
        ``rng`` the spiral is also turned by a random angle about z.
    rng : numpy.random.Generator or None
        The only source of randomness; None gives the fixed spiral.

    Returns
    -------
    dirs : (n, 3) float64
        Unit vectors, ordered from the top (z near 1) downwards.
    """
    if n <= 0:
        return np.zeros((0, 3))
    i = np.arange(n) + 0.5
    z = 1.0 - i / n if hemisphere else 1.0 - 2.0 * i / n
    phi = GOLDEN_ANGLE * i
    if rng is not None:
        phi = phi + rng.uniform(0.0, 2 * math.pi)
    r = np.sqrt(np.maximum(1.0 - z**2, 0.0))
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    if rng is not None and jitter > 0:
        step = math.sqrt((2 * math.pi if hemisphere else 4 * math.pi) / n)  # mean spacing (rad)
        offset = rng.normal(size=(n, 3))
        offset -= np.sum(offset * dirs, -1, keepdims=True) * dirs  # tangent to the sphere
        offset /= np.maximum(np.linalg.norm(offset, axis=-1, keepdims=True), 1e-12)
        dirs = dirs + offset * (0.5 * jitter * step * rng.uniform(0, 1, (n, 1)))
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        if hemisphere:
            dirs[:, 2] = np.abs(dirs[:, 2])
    return dirs


def random_directions(n: int, hemisphere: bool, rng: np.random.Generator) -> np.ndarray:
    """Uniformly random unit directions, ``(n, 3) float64`` (upper half only with ``hemisphere``)."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if hemisphere:
        v[:, 2] = np.abs(v[:, 2])
    return v


def split_indices(n_train: int, n_val: int, n_test: int) -> dict[str, np.ndarray]:
    """Disjoint index sets over ``n_train + n_val + n_test`` views of one sequence.

    Held-out views (val, test) are spread evenly along the sequence (so over the sphere for a
    Fibonacci spiral); val and test alternate among them; train is the rest.
    """
    n = n_train + n_val + n_test
    k = n_val + n_test
    held = np.floor((np.arange(k) + 0.5) * n / k).astype(int) if k else np.zeros(0, int)
    val_pos = np.floor((np.arange(n_val) + 0.5) * k / n_val).astype(int) if n_val else []
    is_val = np.zeros(k, bool)
    is_val[val_pos] = True
    train = np.setdiff1d(np.arange(n), held)
    out = {"train": train, "val": held[is_val], "test": held[~is_val]}
    assert sum(len(v) for v in out.values()) == n
    return out


def split_cameras(
    n_train: int,
    n_val: int,
    n_test: int,
    radius: float,
    hemisphere: bool,
    sampling: str,
    jitter: float,
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """Camera poses for the three splits from one direction sequence, so no two views coincide.

    Returns
    -------
    c2w : dict of split name to (n_split, 4, 4) float64
    """
    n = n_train + n_val + n_test
    if sampling == "fibonacci":
        dirs = fibonacci_directions(n, hemisphere, jitter, rng)
    elif sampling == "random":
        dirs = random_directions(n, hemisphere, rng)
    else:
        raise ValueError(f"sampling: expected 'fibonacci' or 'random', got {sampling!r}")
    c2w = look_at_c2w(radius * dirs)
    return {name: c2w[idx] for name, idx in split_indices(n_train, n_val, n_test).items()}


def path_cameras(kind: str, n: int, radius: float, hemisphere: bool) -> np.ndarray:
    """A smooth closed camera path around the object, ``(n, 4, 4) float64`` c2w.

    ``orbit``: a circle at 30 degrees elevation. ``spiral``: two turns whose elevation swings
    between 10 and 60 degrees (between -45 and 60 degrees without ``hemisphere``).
    """
    t = np.arange(n) / max(n, 1)
    azimuth = 2 * math.pi * t
    if kind == "orbit":
        elev = np.full(n, math.radians(30.0))
    elif kind == "spiral":
        azimuth = 2 * azimuth
        lo, hi = (10.0, 60.0) if hemisphere else (-45.0, 60.0)
        mid, amp = math.radians(0.5 * (lo + hi)), math.radians(0.5 * (hi - lo))
        elev = mid + amp * np.sin(2 * math.pi * t)
    else:
        raise ValueError(f"path: expected 'orbit' or 'spiral', got {kind!r}")
    dirs = np.stack([np.cos(elev) * np.cos(azimuth), np.cos(elev) * np.sin(azimuth), np.sin(elev)], -1)
    return look_at_c2w(radius * dirs)


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about the unit ``axis`` (3,) (Rodrigues), ``(3, 3) float64``."""
    x, y, z = np.asarray(axis, np.float64)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def perturb_poses(c2w: np.ndarray, rot_std_deg: float, centre_std_frac: float, rng: np.random.Generator) -> np.ndarray:
    """Noisy copies of camera poses, for pose-robustness studies.

    Each camera is turned about its centre by a normal angle of std ``rot_std_deg`` degrees
    about a uniformly random axis (``R' = R_noise @ R``), and each coordinate of its centre moves
    by a normal of std ``centre_std_frac`` times the camera's distance from the origin.

    Parameters
    ----------
    c2w : (n, 4, 4) float
    rot_std_deg, centre_std_frac : float
        >= 0.
    rng : numpy.random.Generator

    Returns
    -------
    c2w_noisy : (n, 4, 4) float64, rigid
    """
    out = np.array(c2w, dtype=np.float64, copy=True)
    n = len(out)
    axes = random_directions(n, False, rng)
    angles = np.radians(rot_std_deg) * rng.normal(size=n)
    shifts = rng.normal(size=(n, 3)) * centre_std_frac
    for i in range(n):
        out[i, :3, :3] = axis_angle_matrix(axes[i], float(angles[i])) @ out[i, :3, :3]
        out[i, :3, 3] += shifts[i] * np.linalg.norm(out[i, :3, 3])
    return out
