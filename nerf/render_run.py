"""``nerf render``: colour and depth PNGs of a run's views, and a GIF of the sequence."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import cast

import numpy as np
import torch

from nerfkit.cameras import look_at_c2w
from nerfkit.errors import UserError


def colorize_depth(depth: np.ndarray, opacity: np.ndarray | None = None, lo=None, hi=None) -> np.ndarray:
    """(h, w) depth -> (h, w, 3) uint8 with matplotlib's turbo map; empty pixels are white."""
    from matplotlib import colormaps

    valid = depth > 0 if opacity is None else (opacity > 0.5) & (depth > 0)
    if lo is None:
        lo = float(depth[valid].min()) if valid.any() else 0.0
    if hi is None:
        hi = float(depth[valid].max()) if valid.any() else 1.0
    x = np.clip((depth - lo) / max(hi - lo, 1e-8), 0, 1)
    rgb = (colormaps["turbo"](x)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 255
    return rgb


def orbit_c2w(
    n: int, radius: float, elevation_deg: float = 25.0, centre=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)
) -> np.ndarray:
    """``n`` OpenGL cameras on a circle around ``centre`` at ``elevation_deg`` above the plane
    orthogonal to ``up``, each looking at ``centre``: (n, 4, 4) camera-to-world."""
    c = np.asarray(centre, float)
    up = np.asarray(up, float)
    up = up / np.linalg.norm(up)
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    el = math.radians(elevation_deg)
    az = 2 * math.pi * np.arange(n) / n
    ring = np.cos(az)[:, None] * e1 + np.sin(az)[:, None] * e2
    eyes = c + radius * (math.cos(el) * ring + math.sin(el) * up)
    return look_at_c2w(eyes, c, up).astype(np.float32)


def _say_if_renamed(path: str) -> None:
    if path == "spiral":
        print("--path spiral: renamed --path orbit (a circle around the scene, not a spiral)", file=sys.stderr)


def render_run(
    run_dir: Path,
    path: str,
    out: Path,
    n_frames: int = 40,
    size: int = 0,
    fps: int = 15,
    device: str = "auto",
    supersample: int = 1,
):
    import imageio.v3 as iio

    from nerf.render import render_image
    from nerf.train import resolve_device
    from nerf.train.checkpoint import load_run_checked

    if supersample < 1:
        raise UserError(f"--supersample: must be >= 1, got {supersample}")
    run = load_run_checked(run_dir, "--run", resolve_device(device))
    dev = cast(torch.Tensor, run.model.aabb).device
    if path in ("test", "val", "train"):
        ds = run.dataset(splits=(path,))
        if path not in ds.splits:
            raise UserError(f"{run.data_dir}: no {path} split")
        fr = ds.splits[path]
        cams = [(fr.c2w[i], fr.intrinsics(i), fr.width, fr.height) for i in range(fr.n)]
    elif path in ("orbit", "spiral"):
        _say_if_renamed(path)
        ds = run.dataset(splits=("train",))
        fr = ds.splits["train"]
        radius = float(np.median(np.linalg.norm(fr.c2w[:, :3, 3] - ds.aabb.mean(0), axis=-1)))
        w = h = size or fr.width
        s = w / fr.width
        K = (fr.fx[0] * s, fr.fy[0] * s, w / 2.0, h / 2.0)
        up = fr.c2w[:, :3, 1].mean(0)  # the cameras' mean up vector: the dataset's up axis
        if np.linalg.norm(up) < 1e-3:
            up = np.array([0.0, 0.0, 1.0])
        cams = [(c, K, w, h) for c in orbit_c2w(n_frames, radius, centre=ds.aabb.mean(0), up=up)]
    else:
        raise UserError(f"--path: unknown path {path!r}; use test, val, train or orbit")
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out}: output directory exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    frames = []
    bg = run.eval_background
    for i, (c2w, K, w, h) in enumerate(tqdm(cams, desc="render", unit="view")):
        r = render_image(
            run.model, torch.as_tensor(c2w, device=dev), K, w, h, run.config.render, bg, supersample=supersample
        )
        near, far = float(cast(torch.Tensor, run.model.near)), float(cast(torch.Tensor, run.model.far))
        rgb = (r.rgb.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        dep = colorize_depth(r.depth.cpu().numpy(), r.opacity.cpu().numpy(), near, far)
        iio.imwrite(out / f"{i:03d}.png", rgb)
        iio.imwrite(out / f"{i:03d}_depth.png", dep)
        frames.append(np.concatenate([rgb, dep], axis=1))
    video = out / "video.gif"
    iio.imwrite(video, np.stack(frames), duration=1000 / max(fps, 1), loop=0)
    return len(cams), video
