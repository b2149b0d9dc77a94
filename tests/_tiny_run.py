"""The tiny sphere run shared by several test files: a 32x32 dataset of the built-in sphere and a
200-step run of the grid field on it (``TINY`` sets ``field="grid"``; the default, ``--field
auto``, would pick the SDF field, as the images have alpha).

Each is made once per session and remembered here, in ``_CACHE``: the one cache of the tiny run.
Tests get them through ``tests/conftest.py``'s ``sphere_dataset`` / ``sphere_run`` fixtures,
which hold no state of their own."""

from __future__ import annotations

from pathlib import Path

from _badinput_util import run_cli

from nerf.train import train
from nerf.train.config import TrainConfig

# 32x32 sphere of world radius 1 at the origin; supersampled so that the silhouette is smooth
SCENE_ARGS = [
    "--preset",
    "sphere",
    "--size",
    "32",
    "--views",
    "24",
    "--val-views",
    "2",
    "--test-views",
    "2",
    "--supersample",
    "2",
    "--quiet",
]
# grids and samples small enough for 2 shared CPU cores
TINY = dict(
    field="grid",  # the density grid field (the SDF field's own tiny run: tests/test_nerf_sdf.py)
    rays=512,
    n_coarse=24,
    n_fine=24,
    res_density=32,
    res_color=16,
    coarse_res_density=16,
    coarse_res_color=8,
    val_every=0,
    ckpt_every=10**6,
    occ_warmup=16,
    occ_every=8,
    occ_res=32,
    n_fine_test=0,  # test renders as in training (tests of n_fine_test set it themselves)
    threads=1,
    device="cpu",
)
TRAIN_STEPS = 200
LOG_EVERY = 10
MLP_SMALL = dict(field="mlp", n_layers=2, hidden=32, hidden_dir=16, skips=(), n_harmonic_xyz=4, n_harmonic_dir=2)

_CACHE: dict[tuple[str, str], Path] = {}  # (session root, "data" | "run") -> folder: the one cache


def tiny_dataset(root: Path) -> Path:
    """The 32x32 sphere dataset under ``root`` (made once per session)."""
    key = (str(root), "data")
    if key not in _CACHE:
        out = Path(root) / "nerf_sphere_ds"
        p = run_cli("datagen", "make-scene", *SCENE_ARGS, "--out", out)
        assert p.returncode == 0, p.stderr
        _CACHE[key] = out
    return _CACHE[key]


def tiny_config(data: Path, out: Path, **kw) -> TrainConfig:
    return TrainConfig(data=str(data), out=str(out), **{**TINY, **kw})


def trained_run(root: Path) -> Path:
    """A run of TRAIN_STEPS steps of the grid field on the sphere (made once per session)."""
    key = (str(root), "run")
    if key not in _CACHE:
        data = tiny_dataset(root)
        out = Path(root) / "nerf_sphere_run"
        res = train(tiny_config(data, out, iters=TRAIN_STEPS, log_every=LOG_EVERY), overwrite=True, progress=False)
        assert res.step == TRAIN_STEPS
        _CACHE[key] = out
    return _CACHE[key]
