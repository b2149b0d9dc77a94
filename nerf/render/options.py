"""``RenderOptions`` (how rays are sampled and which work is skipped) and ``RenderResult`` (what
both samplers return).

``RenderOptions`` is the one definition of the render settings: ``TrainConfig.render`` holds one,
and its fields are ``nerf train``'s flags of the same names (``--n-fine``, ``--sampler``, ...).
"""

from __future__ import annotations

import dataclasses
from contextlib import nullcontext

import torch
from torch import Tensor

from nerf.fields.base import check_finite
from nerfkit.config import config_field as _f


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """How rays are sampled and which work is skipped (``nerf.render``)."""

    sampler: str = _f(
        "sparse",
        "sparse: the coarse pass marches only occupied cells (ragged, packed samples) and the fine pass evaluates "
        "n_fine resampled intervals; dense: PyTorch3D's n_coarse stratified + n_fine importance samples per ray, "
        "masked",
        choices=("sparse", "dense"),
    )
    march_step: float = _f(
        2.0, "sparse sampler: coarse step in voxels of the fine density grid (2 = one voxel of the coarse grid)"
    )
    n_coarse: int = _f(
        64, "dense sampler: coarse samples per ray (stratified, jittered in training, midpoints at test)"
    )
    n_fine: int = _f(
        16,
        "fine samples per ray (sparse: intervals resampled from the coarse weights; dense: importance samples merged "
        "with the coarse ones)",
    )
    n_fine_test: int = _f(
        64,
        "fine samples per ray when rendering a view (evaluation, validation, renders, mesh extraction; training "
        "uses n_fine): the fine field is sharper than 16 intervals resolve (0 = n_fine)",
    )
    early_stop: float = _f(1e-4, "skip samples behind the point where transmittance falls below this (0 = off)")
    color_min_weight: float = _f(1e-4, "evaluate colour only at samples whose weight exceeds this (0 = everywhere)")
    bf16: bool = _f(
        False,
        "bf16 autocast for the field's MLPs (CPU with AMX/AVX-512 bf16, or CUDA); embeddings, densities and rendering"
        " stay float32",
    )
    chunk: int = _f(8192, "rays per chunk when rendering full images")

    def __post_init__(self):
        if self.sampler not in ("sparse", "dense"):
            raise ValueError(f"sampler: must be 'sparse' or 'dense', got {self.sampler!r}")
        for name in ("n_coarse", "n_fine", "chunk"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")
        if self.n_fine_test < 0:
            raise ValueError(f"n_fine_test: must be >= 0, got {self.n_fine_test}")
        if not self.march_step > 0:
            raise ValueError(f"march_step: must be positive, got {self.march_step}")


RENDER_KEYS = tuple(f.name for f in dataclasses.fields(RenderOptions))


@dataclasses.dataclass
class RenderResult:
    """What a sampler returns for ``n_rays`` rays (``render_image``: with the image's shape).

    ``rgb (n, 3)``, ``opacity (n,)``, ``depth (n,)`` (expected z-depth where the rays come from
    ``nerf.render.rays``, 0 where empty); ``depth_median (n,)`` at test time (where the
    transmittance crosses 0.5; 0 where the opacity stays below it), else None; ``weights (n, k)``
    and ``edges (n, k + 1)`` of the fine pass's ``k`` intervals (sparse: ``n_fine``, zero rows for
    rays without a fine pass; dense: the merged coarse and fine samples); ``n_evals (n,)``: the
    points at which a field was evaluated, this stage's and every one before it, pre-passes
    counted, of which ``n_prepass`` (the dense sampler's density-only pre-pass), ``n_color`` with
    their colour evaluated; ``coarse``: the coarse pass's result (None for the coarse pass itself).
    """

    rgb: Tensor
    opacity: Tensor
    depth: Tensor
    n_evals: Tensor
    n_color: Tensor
    n_prepass: Tensor
    depth_median: Tensor | None = None
    weights: Tensor | None = None
    edges: Tensor | None = None
    coarse: RenderResult | None = None


def test_options(options: RenderOptions) -> RenderOptions:
    """The options a test-time render uses: ``n_fine_test`` fine samples (unless 0)."""
    if options.n_fine_test > 0 and options.n_fine_test != options.n_fine:
        return dataclasses.replace(options, n_fine=options.n_fine_test)
    return options


def autocast(bf16: bool, device: torch.device):
    """bf16 autocast on ``device`` when ``bf16``, else nothing."""
    if not bf16:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def field_density(field, pts: Tensor) -> Tensor:
    """``field.density`` at ``pts (n, 3)`` as float32, checked finite."""
    if pts.shape[0] == 0:
        return pts.new_zeros(0)
    s = field.density(pts).float()
    check_finite(s, "density")
    return s


def field_color(field, pts: Tensor, viewdirs: Tensor, bf16: bool) -> Tensor:
    """``field.color`` at ``pts (n, 3)`` seen along ``viewdirs (n, 3)``, as float32."""
    if pts.shape[0] == 0:
        return pts.new_zeros(0, 3)
    with autocast(bf16, pts.device):
        return field.color(pts, viewdirs).float()


def points_at(origins: Tensor, dirs: Tensor, t: Tensor) -> Tensor:
    """The points at ray parameters ``t``: ``(n,)`` one per ray -> ``(n, 3)``; ``(n, k)`` -> ``(n, k, 3)``.

    ``origins, dirs : (n, 3)``.
    """
    if t.dim() == 1:
        return origins + t[:, None] * dirs
    return origins[:, None] + t[..., None] * dirs[:, None]
