"""kornia.nerf baseline: ``kornia.nerf.nerf_solver.NerfSolver`` (kornia <= 0.8.2) on our datasets.

What is kept from kornia, unchanged: the model (``NerfModel``: 2 x 4 layers of 128, positional
encoding, 64 irregular samples between ``near`` and ``far``, no hierarchical sampling), its Adam
optimiser (as ``NerfSolver.setup_solver`` builds it), its data pipeline (a fresh ``RayDataset``
with a ``RandomRaySampler`` per epoch, ``instantiate_ray_dataloader``), and its loss (MSE).

What is ours: :meth:`KorniaRun.train` is ``NerfSolver._train_one_epoch`` unrolled into a loop
with a clock, so that test PSNR can be measured at fixed training times with the clock stopped
(``NerfSolver.run`` has no hook). Evaluation rays are built with the training sampler's own
ray code (``RaySampler._calc_ray_params`` on the test cameras): ``NerfModelRenderer`` is not
used because it takes the ray origin from the world-to-camera translation ``extrinsics[:3, 3]``,
which is not the camera centre unless the rotation is the identity.

Camera conversion (:func:`to_kornia_cameras`)
---------------------------------------------
Ours: OpenGL camera axes (x right, y up, looking down -z), ``c2w``, pixel centres at
integer + 0.5. kornia: OpenCV axes (x right, y down, looking down +z), world-to-camera
extrinsics, and its samplers cast rays through *integer* pixel coordinates. So
``w2c = inverse(c2w @ diag(1, -1, -1, 1))`` and ``cx_kornia = cx - 0.5`` (same for y): kornia's
ray through integer pixel (i, j) is then ours through (i + 0.5, j + 0.5). kornia's ray of pixel
p starts at the point of z-depth ``near`` and its direction spans ``near`` to ``far``:
``o_k = o + near * d``, ``d_k = (far - near) * d`` with our (o, d) from ``nerf.render.rays``.
:func:`check_rays` asserts exactly that for one camera.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch.nn import functional as F

_GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))


def to_kornia_cameras(c2w, fx, fy, cx, cy, width: int, height: int):
    """PinholeCamera batch from OpenGL ``c2w (n, 4, 4)`` and pixel intrinsics ``(n,)`` each."""
    from kornia.geometry.camera import PinholeCamera

    c2w = torch.as_tensor(np.asarray(c2w), dtype=torch.float64)
    n = c2w.shape[0]
    w2c = torch.linalg.inv(c2w @ _GL_TO_CV.double()).float()
    K = torch.zeros(n, 4, 4)
    K[:, 0, 0] = torch.as_tensor(np.asarray(fx, np.float32))
    K[:, 1, 1] = torch.as_tensor(np.asarray(fy, np.float32))
    K[:, 0, 2] = torch.as_tensor(np.asarray(cx, np.float32)) - 0.5
    K[:, 1, 2] = torch.as_tensor(np.asarray(cy, np.float32)) - 0.5
    K[:, 2, 2] = 1.0
    K[:, 3, 3] = 1.0
    return PinholeCamera(K, w2c, torch.full((n,), float(height)), torch.full((n,), float(width)))


def _select(cameras, ids: list[int]):
    from kornia.nerf.camera_utils import cameras_for_ids

    return cameras_for_ids(cameras, ids)


def kornia_rays(cameras, near: float, far: float, view_ids: list[int], pix_u: np.ndarray, pix_v: np.ndarray):
    """Rays of kornia's training sampler through integer pixels of some cameras.

    Parameters
    ----------
    view_ids : list of int, length n_views
    pix_u, pix_v : (n_views, n) int
        Pixel column and row of each ray (the same count for every view).

    Returns
    -------
    origins, directions : (n_views * n, 3), view-major.
    """
    from kornia.nerf.samplers import RandomRaySampler, RaySampler

    cams = _select(cameras, list(view_ids))
    pts = torch.stack([torch.as_tensor(pix_u), torch.as_tensor(pix_v)], -1).float()  # (V, n, 2)
    sampler = RandomRaySampler(near, far, False, device="cpu", dtype=torch.float32)
    sampler._calc_ray_params(cams, {pts.shape[1]: RaySampler.Points2D(pts, list(range(len(view_ids))))})
    return sampler.origins, sampler.directions


def check_rays(frames, near: float, far: float, view: int = 0, atol: float = 1e-4) -> float:
    """Assert kornia's rays through every pixel of one camera equal ours; returns the max error."""
    from kornia.nerf.samplers import UniformRaySampler

    from nerf.render.rays import image_rays

    cams = to_kornia_cameras(frames.c2w, frames.fx, frames.fy, frames.cx, frames.cy, frames.width, frames.height)
    one = _select(cams, [view])
    s = UniformRaySampler(near, far, False, device="cpu", dtype=torch.float32)
    s.calc_ray_params(one)
    o, d = image_rays(torch.from_numpy(frames.c2w[view]), frames.intrinsics(view), frames.width, frames.height)
    err_o = float((s.origins - (o + near * d)).abs().max())
    err_d = float((s.directions - (far - near) * d).abs().max())
    scale = float(max(1.0, o.abs().max(), far))
    assert err_o < atol * scale and err_d < atol * scale, (
        f"kornia rays differ from nerf.render.rays: origin error {err_o:.3g}, direction error {err_d:.3g}"
    )
    # the same through the sampler used for evaluation (integer pixels, view-major)
    v, u = np.meshgrid(np.arange(frames.height), np.arange(frames.width), indexing="ij")
    ko, kd = kornia_rays(cams, near, far, [view], u.reshape(1, -1), v.reshape(1, -1))
    assert float((ko - (o + near * d)).abs().max()) < atol * scale
    assert float((kd - (far - near) * d).abs().max()) < atol * scale
    return max(err_o, err_d)


class KorniaRun:
    """kornia's NerfSolver set up on our training frames (RGB composited on ``bg``)."""

    def __init__(
        self,
        frames,
        near: float,
        far: float,
        bg: torch.Tensor,
        *,
        num_ray_points: int = 64,
        batch_size: int = 1024,
        lr: float = 1e-3,
        num_img_rays: int = 128,
        seed: int = 0,
    ):
        from kornia.nerf.nerf_solver import NerfSolver

        from nerfkit.image import composite

        torch.manual_seed(seed)
        self.near, self.far = float(near), float(far)
        self.num_ray_points = num_ray_points
        self.batch_size = batch_size
        self.cameras = to_kornia_cameras(
            frames.c2w, frames.fx, frames.fy, frames.cx, frames.cy, frames.width, frames.height
        )
        rgb = composite(torch.from_numpy(frames.images), bg)
        # kornia's RayDataset divides by 255
        self.imgs = [(im.permute(2, 0, 1) * 255.0).contiguous() for im in rgb]
        self.solver = NerfSolver(torch.device("cpu"), torch.float32)
        self.solver.setup_solver(
            self.cameras,
            self.near,
            self.far,
            False,
            self.imgs,
            num_img_rays,
            batch_size,
            num_ray_points,
            irregular_ray_sampling=True,
            log_space_encoding=True,
            lr=lr,
        )
        self.model = self.solver.nerf_model

    def train(self, budget_s: float, callback=None, max_steps: int = 10**9) -> tuple[int, float]:
        """``NerfSolver._train_one_epoch`` in a loop until ``budget_s`` seconds of training.

        ``callback(step, wall_time, loss)`` runs after each step, outside the clock.
        """
        from kornia.nerf.data_utils import RayDataset, instantiate_ray_dataloader

        s = self.solver
        model, opt = s._nerf_model, s._nerf_optimizer
        step, wall = 0, 0.0
        model.train()
        while wall < budget_s and step < max_steps:
            t0 = time.perf_counter()
            ds = RayDataset(self.cameras, self.near, self.far, False, device="cpu", dtype=torch.float32)
            ds.init_ray_dataset(s._num_img_rays)
            ds.init_images_for_training(self.imgs)
            it = iter(instantiate_ray_dataloader(ds, self.batch_size, shuffle=True))
            wall += time.perf_counter() - t0
            while wall < budget_s and step < max_steps:
                t0 = time.perf_counter()
                try:
                    origins, directions, rgbs = next(it)
                except StopIteration:
                    wall += time.perf_counter() - t0
                    break
                rgbs_model = model(origins, directions)
                loss = F.mse_loss(rgbs_model, rgbs)
                opt.zero_grad()
                loss.backward()
                opt.step()
                step += 1
                wall += time.perf_counter() - t0
                if callback is not None:
                    callback(step, wall, float(loss.detach()))
        return step, wall

    @torch.no_grad()
    def render(self, cameras, view_ids, pix_u, pix_v, chunk: int = 4096, seed: int = 0) -> torch.Tensor:
        """RGB (n_views * n, 3) of integer pixels (see :func:`kornia_rays`); global RNG restored.

        kornia's model is stochastic at test time too (jittered samples, density noise); the
        noise is drawn from a fixed seed so every evaluation sees the same draws.
        """
        o, d = kornia_rays(cameras, self.near, self.far, view_ids, pix_u, pix_v)
        state = torch.get_rng_state()
        torch.manual_seed(seed)
        try:
            out = torch.cat([self.model(o[i : i + chunk], d[i : i + chunk]) for i in range(0, o.shape[0], chunk)])
        finally:
            torch.set_rng_state(state)
        return out
