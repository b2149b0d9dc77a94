"""Scale invariance: a scene at 1e-3 or 1e3 times the size gives the same images and the same fit.

Two places where scale could leak in: datagen (the mesh is normalised into the canonical box, so
the source scale must not change a pixel), and the trainer (a dataset whose world is scaled, as an
instant-ngp or NeRF-synthetic dataset of another unit would be: fields work in their box's own
coordinates and output densities per world unit, so the optical thickness, and hence the fit, is
the same).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from _render_reference import render_image

from datagen.dataset import load_dataset
from nerf.train import train
from nerf.train.config import TrainConfig
from nerfkit.image import composite as composite_on

ROOT = Path(__file__).resolve().parents[1]
MESH = ROOT / "tests" / "data" / "meshes" / "teapot.stl"
SCALES = (1e-3, 1.0, 1e3)


def _make_scene(mesh_path: Path, out: Path) -> None:
    """``datagen make-scene --mesh MESH --size 32 --views 16 ...`` through the library, in this
    process (no interpreter start per scale; the command line has its own tests)."""
    from datagen.make_scene import MakeSceneConfig, make_scene

    cfg = MakeSceneConfig(
        mesh=str(mesh_path), out=str(out), size=32, views=16, val_views=2, test_views=2, supersample=2
    )
    make_scene(cfg, progress=False)


@pytest.fixture(scope="module")
def scaled_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scale")
    base = trimesh.load(MESH, force="mesh")
    out = {}
    for s in SCALES:
        m = base.copy()
        m.apply_scale(s)
        p = root / f"teapot_{s:g}.stl"
        m.export(p)
        _make_scene(p, root / f"data_{s:g}")
        out[s] = root / f"data_{s:g}"
    return out


def test_datagen_images_do_not_depend_on_the_source_scale(scaled_scenes):
    ref = load_dataset(scaled_scenes[1.0])
    for s in SCALES:
        ds = load_dataset(scaled_scenes[s])
        for split in ("train", "test"):
            a, b = ds.splits[split], ref.splits[split]
            assert np.allclose(a.c2w, b.c2w, atol=1e-5)
            # identical up to a rounding step of the 8-bit PNGs on a few edge pixels
            diff = np.abs(a.images - b.images)
            assert diff.mean() < 1e-3 and (diff > 2.5 / 255).mean() < 0.01, (s, diff.max())
        # the recorded transform maps world units back to the source units
        assert ds.scale_to_source == pytest.approx(s * ref.scale_to_source, rel=1e-6)


def _scaled_copy(src: Path, dst: Path, s: float) -> Path:
    """The same dataset with its world scaled by ``s`` (cameras, box, near/far, depth)."""
    shutil.copytree(src, dst)
    for split in ("train", "val", "test"):
        p = dst / f"transforms_{split}.json"
        meta = json.loads(p.read_text())
        for fr in meta["frames"]:
            m = np.asarray(fr["transform_matrix"])
            m[:3, 3] *= s
            fr["transform_matrix"] = m.tolist()
        meta["aabb"] = (np.asarray(meta["aabb"]) * s).tolist()
        meta["near"] *= s
        meta["far"] *= s
        p.write_text(json.dumps(meta))
    return dst


def _fit_psnr(data: Path, out: Path) -> float:
    cfg = TrainConfig(
        data=str(data),
        out=str(out),
        iters=60,
        rays=512,
        n_coarse=24,
        n_fine=24,
        res_density=32,
        res_color=16,
        coarse_res_density=16,
        coarse_res_color=8,
        val_every=0,
        ckpt_every=10**6,
        occ_res=16,
        threads=1,
    )
    res = train(cfg, overwrite=True, progress=False)
    from nerf.train.checkpoint import load_run

    run = load_run(res.run_dir)
    fr = load_dataset(data, splits=("test",)).splits["test"]
    bg = run.eval_background
    mses = []
    for i in range(fr.n):
        gt = composite_on(torch.from_numpy(fr.images[i]), bg)
        img = render_image(
            run.model, torch.from_numpy(fr.c2w[i]), fr.intrinsics(i), fr.width, fr.height, run.config, bg
        )
        assert torch.isfinite(img["rgb"]).all() and torch.isfinite(img["depth"]).all()
        mses.append(float(((img["rgb"] - gt) ** 2).mean()))
    return 10 * math.log10(1 / np.mean(mses))


def test_training_does_not_depend_on_the_world_scale(scaled_scenes, tmp_path):
    base = scaled_scenes[1.0]
    psnr = {s: _fit_psnr(_scaled_copy(base, tmp_path / f"d{s:g}", s), tmp_path / f"r{s:g}") for s in SCALES}
    print("test PSNR per world scale:", psnr)
    assert psnr[1.0] > 15.0, psnr  # it did learn something
    for s in SCALES:
        assert abs(psnr[s] - psnr[1.0]) < 0.1, psnr
