"""``nerf.render``: the optimised renderers against their slow twins, rays that miss the scene,
chunking, the cameras' rays against the dataset's analytic depth, and extreme densities.

(a) Both samplers (box skip, occupancy grid, early termination, colour only where the weight
    is large) against their references (every sample evaluated) on every pixel of a val
    view, each skip switched on alone and all together, on the trained sphere run and on an
    "opaque" copy of it (densities raised inside the sphere, so that early termination skips).
(b) Rays that miss the box render exactly the background, with no network evaluation.
(c) ``render_image`` is independent of the chunk size; its edge supersampling equals a full
    supersampled render at the edges and matches a sharp ball's analytic pixel coverage.
(d) The loader's cameras: the centre ray looks down the camera's -z axis, and every pixel's ray
    meets the world unit sphere at the z-depth the dataset stored.
(e) Finite outputs and gradients for huge and very negative raw densities, every density
    activation, and bf16.
"""

from __future__ import annotations

import copy
import dataclasses
from contextlib import contextmanager

import numpy as np
import pytest
import torch
from _render_reference import render_image, render_rays, render_rays_dense_reference, render_rays_sparse_reference
from _tiny_run import MLP_SMALL, tiny_dataset, trained_run

from datagen.dataset import load_dataset
from nerf.fields.model import NeRFModel
from nerf.render.image import edge_pixels
from nerf.render.rays import camera_rays, image_rays, ray_aabb
from nerf.train.checkpoint import load_run
from nerf.train.config import TrainConfig
from nerf.train.resolution import fixed_resolutions
from nerf.train.setup import density_for_occupancy

WHITE = torch.ones(3)


@pytest.fixture(scope="session")
def run(tmp_path_factory):
    return load_run(trained_run(tmp_path_factory.getbasetemp()))


@pytest.fixture(scope="session")
def val_rays(run):
    fr = load_dataset(run.data_dir, splits=("val",), load_depth=False).splits["val"]
    o, d = image_rays(torch.from_numpy(fr.c2w[0]), fr.intrinsics(0), fr.width, fr.height)
    return o, d


@contextmanager
def no_occupancy(model):
    occ = model.occupancy
    model.occupancy = None
    try:
        yield model
    finally:
        model.occupancy = occ


def opaque_copy(model, shift: float = 5.0):
    """The model with the raw densities inside the (foggy) trained sphere raised by ``shift``,
    so that rays that hit the sphere become opaque there and early termination has work to skip."""
    m = copy.deepcopy(model)
    with torch.no_grad():
        for f in (m.coarse, m.fine):
            g = f.density_grid
            g.copy_(torch.where(g > -4.0, g + shift, g))
        if m.occupancy is not None:  # re-measure the grid from scratch (the carved hull stays)
            m.occupancy.density.fill_(float("nan"))
            g = torch.Generator().manual_seed(0)
            for _ in range(4):  # as a few updates of training would
                m.occupancy.update(density_for_occupancy(m), generator=g)
    return m


def _opts(cfg, **kw):
    """The run's render options with the dense sampler (section (a) up to the sparse tests); test
    renders keep ``n_fine`` (``n_fine_test=0``) unless a test says otherwise."""
    return dataclasses.replace(cfg.render, **{"sampler": "dense", "n_fine_test": 0, **kw})


def _fast(model, o, d, opts, bg=WHITE, occupancy=True):
    with torch.no_grad():
        if occupancy:
            return render_rays(model, o, d, opts, background=bg)
        with no_occupancy(model):
            return render_rays(model, o, d, opts, background=bg)


def _ref(model, o, d, opts, bg=WHITE):
    with torch.no_grad():
        if opts.sampler == "sparse":
            return render_rays_sparse_reference(model, o, d, opts, bg)
        return render_rays_dense_reference(model, o, d, opts, bg)


def _n_ref(opts) -> int:
    """Evaluations per ray of the dense reference: every coarse sample, then every merged sample."""
    return opts.n_coarse + (opts.n_coarse + opts.n_fine)


def _diff(a, b, key="rgb"):
    x = (a[key] - b[key]).abs()
    return float(x.mean()), float(x.max())


# ----------------------------------------------------------------------------- (a) fast vs slow twin


def test_dense_no_skipping_equals_reference(run, val_rays):
    o, d = val_rays
    cfg = _opts(run.config, early_stop=0.0, color_min_weight=0.0)
    for model in (run.model, opaque_copy(run.model)):
        ref = _ref(model, o, d, cfg)
        fast = _fast(model, o, d, cfg, occupancy=False)
        for key in ("rgb", "opacity", "depth"):
            assert _diff(fast, ref, key)[1] <= 1e-5, key
        # the same samples are evaluated (none on the rays that miss the box)
        hit = ray_aabb(o, d, model.aabb, model.near, model.far)[2]
        assert hit.float().mean() > 0.9
        assert torch.equal(fast["n_evals"], hit.to(fast["n_evals"].dtype) * _n_ref(cfg))


def test_dense_early_stop_alone_matches_reference(run, val_rays):
    o, d = val_rays
    cfg = _opts(run.config, color_min_weight=0.0)
    assert cfg.early_stop == 1e-4
    # the trained sphere (opaque: the opacity and distortion losses make it so) and a copy made
    # more opaque still: samples behind transmittance 1e-4 are skipped, the colours stay within
    # the threshold
    for model in (run.model, opaque_copy(run.model)):
        ref = _ref(model, o, d, cfg)
        fast = _fast(model, o, d, cfg, occupancy=False)
        mean, mx = _diff(fast, ref)
        assert mean <= 3e-5 and mx <= 1e-4, (mean, mx)
        assert float((fast["n_evals"] - fast["n_prepass"]).float().mean()) < _n_ref(cfg)
    # n_evals counts the density-only pre-passes; the evaluations with gradients, the ones early
    # termination skips, fall well below the reference's
    with_grad = float((fast["n_evals"] - fast["n_prepass"]).float().mean())
    assert with_grad <= 0.8 * _n_ref(cfg), with_grad


@pytest.mark.parametrize(
    "early_stop",
    [
        1e-4,
        pytest.param(1e-2),
    ],
)
def test_dense_early_stop_error_is_bounded_by_its_threshold(run, val_rays, early_stop):
    """Samples behind transmittance ``early_stop`` carry at most that much weight in total, once
    in the coarse pass and once in the fine one: the fine pass's own cut can lose at most
    ``early_stop`` of opacity, and the coarse pass's cut moves at most ``early_stop`` of the
    resampling pdf, hence of the fine samples. Measured at 1e-2 on the 200-step tiny run: 1.48 x
    early_stop (1.02 x while that run grew its grids, an experiment since removed)."""
    o, d = val_rays
    opaque = opaque_copy(run.model)
    cfg = _opts(run.config, early_stop=early_stop, color_min_weight=0.0)
    ref = _ref(opaque, o, d, cfg)
    fast = _fast(opaque, o, d, cfg, occupancy=False)
    lost = ref["opacity"] - fast["opacity"]
    tol = 2 * early_stop + 1e-6  # the two cuts (docstring)
    # the lost weight is bounded by the threshold; the coarse weights (hence the fine samples)
    # also change a little, which can move the opacity either way by less than that
    assert float(lost.max()) <= tol and float(lost.min()) >= -tol, (float(lost.max()), float(lost.min()))
    assert _diff(fast, ref)[1] <= tol


def test_dense_color_min_weight_alone_matches_reference(run, val_rays):
    o, d = val_rays
    cfg = _opts(run.config, early_stop=0.0)
    assert cfg.color_min_weight == 1e-4
    for model in (run.model, opaque_copy(run.model)):
        ref = _ref(model, o, d, cfg)
        fast = _fast(model, o, d, cfg, occupancy=False)
        mean, mx = _diff(fast, ref)
        # measured: mean <= 2.7e-4, max 7e-4; the bound: every sample skipped carries weight < cmw
        assert mean < 1e-3, mean
        assert mx <= (cfg.n_coarse + cfg.n_fine) * cfg.color_min_weight, mx
        # densities are untouched
        assert _diff(fast, ref, "opacity")[1] <= 1e-6


def _everything_on(run, val_rays, cfg=None):
    o, d = val_rays
    cfg = cfg or _opts(run.config)
    assert int(run.model.occupancy.n_updates) > 0 and run.model.occupancy.occupied_fraction() < 1.0
    ref = _ref(run.model, o, d, cfg)
    fast = _fast(run.model, o, d, cfg)
    return (*_diff(fast, ref), float(fast["n_evals"].float().mean()))


def test_dense_everything_on_close_to_reference(run, val_rays):
    """All skips at once (occupancy grid included): a regression guard at the measured tolerance.

    Measured (200-step run, val view 0): rgb mean 5.5e-3, max 3.2e-2. The error is fog that the
    occupancy grid skips (cells whose one jittered point per update reads below the threshold,
    while the fog in them reaches 3x the threshold): training never sees it, so never clears it,
    and the reference renders it. This is the occupancy grid's approximation, bounded here.
    """
    cfg = _opts(run.config)
    assert run.config.occupancy and cfg.early_stop > 0 and cfg.color_min_weight > 0
    mean, mx, _ = _everything_on(run, val_rays)
    assert mean < 1e-2 and mx < 0.1, (mean, mx)
    # the occupancy grid alone skips evaluations (measured 66.7 of 72 on this 16^3 grid: the
    # grid field's exact per-cell bound keeps every cell the density touches)
    no_es = dataclasses.replace(cfg, early_stop=0.0, color_min_weight=0.0)
    mean, mx, n_fast = _everything_on(run, val_rays, no_es)
    assert n_fast < 0.95 * _n_ref(cfg), n_fast
    assert mean < 1e-2 and mx < 0.1, (mean, mx)


# ----------------------------------------------------------------------------- (a') the sparse sampler


def _sparse(cfg, **kw):
    return dataclasses.replace(cfg.render, **{"sampler": "sparse", "n_fine_test": 0, **kw})


@pytest.mark.parametrize("sampler", ["sparse", "dense"])
def test_test_renders_use_n_fine_test(run, val_rays, sampler):
    """Training renders take ``n_fine`` fine samples, test renders ``n_fine_test`` (0: n_fine),
    the references too; a negative count is refused."""
    o, d = val_rays[0][::13], val_rays[1][::13]
    opts = dataclasses.replace(run.config.render, sampler=sampler, n_fine=8, n_fine_test=24)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        train_out = render_rays(run.model, o, d, opts, background=WHITE, train=True, generator=g)
        test_out = render_rays(run.model, o, d, opts, background=WHITE)
        same = render_rays(run.model, o, d, dataclasses.replace(opts, n_fine=24, n_fine_test=0), background=WHITE)
    n_train = 8 if sampler == "sparse" else opts.n_coarse + 8
    n_test = 24 if sampler == "sparse" else opts.n_coarse + 24
    assert train_out["weights"].shape == (len(o), n_train)
    assert test_out["weights"].shape == (len(o), n_test)
    for key in ("rgb", "depth", "depth_median", "opacity"):
        torch.testing.assert_close(test_out[key], same[key], atol=0, rtol=0)
    ref = _ref(run.model, o, d, opts)
    assert _diff(test_out, ref)[0] < 0.02
    with pytest.raises(ValueError, match="n_fine_test"):
        dataclasses.replace(opts, n_fine_test=-1)


def fully_occupied(model):
    m = copy.deepcopy(model)
    m.occupancy.binary.fill_(True)
    m.occupancy.n_updates += 1
    return m


def test_sparse_no_skipping_equals_reference(run, val_rays):
    """With every cell occupied (or no grid) and no thresholds, the packed renderer evaluates the
    same samples as its dense twin and gives the same colours, depths and median depths."""
    o, d = val_rays
    opts = _sparse(run.config, early_stop=0.0, color_min_weight=0.0)
    for model in (run.model, opaque_copy(run.model)):
        ref = _ref(model, o, d, opts)
        for fast in (_fast(model, o, d, opts, occupancy=False), _fast(fully_occupied(model), o, d, opts)):
            for key in ("rgb", "opacity", "depth", "depth_median", "rgb_coarse"):
                assert _diff(fast, ref, key)[1] <= 1e-5, key
        # every step of every ray that enters the box is evaluated once, plus n_fine for the rays
        # whose coarse weights are not all zero (all of them here: softplus is never exactly 0)
        t0, t1, hit = ray_aabb(o, d, model.aabb, model.near, model.far)
        from nerf.render.march import step_for_voxel
        from nerf.render.sparse import march_voxel

        step = step_for_voxel(d, opts.march_step * march_voxel(model))
        n_steps = torch.where(hit, torch.ceil((t1 - t0) / step), torch.zeros_like(t0)).long()
        expected = n_steps + (n_steps > 0).long() * opts.n_fine
        assert int((fast["n_evals"] - expected).abs().max()) <= opts.n_fine  # rounding at t_far


def test_sparse_everything_on_close_to_reference(run, val_rays):
    """All skips at once: the issue's bound (mean colour difference <= 1e-2 at test time), with
    far fewer evaluations than the reference (measured: see the assertion messages)."""
    o, d = val_rays
    opts = _sparse(run.config)
    assert opts.early_stop > 0 and opts.color_min_weight > 0 and int(run.model.occupancy.n_updates) > 0
    for model in (run.model, opaque_copy(run.model)):
        ref = _ref(model, o, d, opts)
        fast = _fast(model, o, d, opts)
        mean, mx = _diff(fast, ref)
        assert mean <= 1e-2, (mean, mx)
        full = _fast(model, o, d, _sparse(run.config, early_stop=0.0, color_min_weight=0.0), occupancy=False)
        n_fast, n_full = float(fast["n_evals"].float().mean()), float(full["n_evals"].float().mean())
        assert n_fast < 0.95 * n_full, (n_fast, n_full)
        assert bool((fast["n_color"] <= fast["n_evals"]).all())


def test_sparse_early_stop_alone_is_close(run, val_rays):
    """Early termination alone on the opaque copy. The coarse pass drops samples behind
    transmittance ``early_stop``: its opacity falls by at most that much. The fine intervals end
    where the evaluated coarse samples end, not at the far end of the ray as in the reference,
    so the fine colours move a little more (measured: mean 2.2e-3)."""
    o, d = val_rays
    opaque = opaque_copy(run.model)
    opts = _sparse(run.config, color_min_weight=0.0)
    ref = _ref(opaque, o, d, opts)
    fast = _fast(opaque, o, d, opts, occupancy=False)
    full = _fast(opaque, o, d, _sparse(run.config, color_min_weight=0.0, early_stop=0.0), occupancy=False)
    lost = full["opacity_coarse"] - fast["opacity_coarse"]
    assert float(lost.max()) <= opts.early_stop * 1.01 and float(lost.min()) >= -1e-6, float(lost.max())
    assert _diff(fast, full, "rgb_coarse")[1] <= opts.early_stop * 1.01 + 1e-6
    mean, mx = _diff(fast, ref)
    assert mean <= 5e-3, (mean, mx)
    # the coarse evaluations it saves (n_fine=1 so that the coarse pass dominates the count)
    a = _fast(opaque, o, d, _sparse(run.config, color_min_weight=0.0, n_fine=1), occupancy=False)
    b = _fast(opaque, o, d, _sparse(run.config, color_min_weight=0.0, n_fine=1, early_stop=0.0), occupancy=False)
    n_a, n_b = float(a["n_evals"].float().mean()), float(b["n_evals"].float().mean())
    assert n_a < 0.8 * n_b, (n_a, n_b)


def test_sparse_training_pass_reaches_both_fields(run, val_rays):
    model = copy.deepcopy(run.model)
    o, d = val_rays[0][::7], val_rays[1][::7]
    g = torch.Generator().manual_seed(0)
    out = render_rays(model, o, d, _sparse(run.config), background=WHITE, train=True, generator=g)
    assert "depth_median" not in out  # test time only
    assert out["weights"].shape == (len(o), run.config.render.n_fine)
    assert out["edges"].shape == (len(o), run.config.render.n_fine + 1)
    (out["rgb"].sum() + out["rgb_coarse"].sum()).backward()
    for f in (model.coarse, model.fine):
        for name in ("density_grid", "color_grid"):
            grad = getattr(f, name).grad
            assert grad is not None and bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0, name


# ----------------------------------------------------------------------------- (b) rays that miss


def _missing_rays():
    """Rays that never enter the box [-1.1, 1.1]^3 within [near, far] = [1.42, 5.05]."""
    o = torch.tensor(
        [
            [5.0, 0.0, 0.0],  # pointing away
            [0.0, 5.0, 0.0],  # passing beside the box
            [3.0, 3.0, 3.0],  # diagonal, away
            [0.0, 0.0, 1.2],  # through the box, but all of it nearer than `near`
            [-4.0, 1.2, 0.0],  # parallel to a face, just outside
        ]
    )
    d = torch.tensor(
        [
            [1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 0.0, -2.0],
            [1.0, 0.0, 0.0],
        ]
    )
    return o, d


@pytest.mark.parametrize("sampler", ["sparse", "dense"])
@pytest.mark.parametrize("train", [False, True])
def test_rays_that_miss_get_the_background(run, val_rays, train, sampler):
    mo, md = _missing_rays()
    t0, t1, hit = ray_aabb(mo, md, run.model.aabb, run.model.near, run.model.far)
    assert not hit.any()
    ho, hd = val_rays[0][::97], val_rays[1][::97]
    o, d = torch.cat([mo, ho]), torch.cat([md, hd])
    bg = torch.rand(len(o), 3, generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(0)
    opts = _opts(run.config, sampler=sampler)
    for model in (run.model, opaque_copy(run.model)):
        with torch.no_grad():
            out = render_rays(model, o, d, opts, background=bg, train=train, generator=g)
        n = len(mo)
        assert torch.equal(out["rgb"][:n], bg[:n])
        assert torch.equal(out["rgb_coarse"][:n], bg[:n])
        assert torch.equal(out["opacity"][:n], torch.zeros(n))
        assert torch.equal(out["depth"][:n], torch.zeros(n))
        assert torch.equal(out["n_evals"][:n], torch.zeros(n, dtype=out["n_evals"].dtype))
        # rays that enter the box but only cross carved (empty) cells get no samples either, and
        # render exactly the background too
        assert (out["n_evals"][n:] > 0).any()
        none = (out["n_evals"] == 0).nonzero().squeeze(-1)
        assert len(none) > n
        assert torch.equal(out["rgb"][none], bg[none])
        assert torch.equal(out["opacity"][none], torch.zeros(len(none)))
    # the reference agrees
    ref = _ref(run.model, mo, md, opts, bg[: len(mo)])
    assert torch.equal(ref["rgb"], bg[: len(mo)])


# ----------------------------------------------------------------------------- (c) chunking


@pytest.mark.parametrize("sampler", ["sparse", "dense"])
def test_render_image_independent_of_chunk(run, sampler):
    fr = load_dataset(run.data_dir, splits=("val",), load_depth=False).splits["val"]
    opts = _opts(run.config, sampler=sampler)
    args = (run.model, torch.from_numpy(fr.c2w[1]), fr.intrinsics(1), fr.width, fr.height, opts, WHITE)
    a = render_image(*args, chunk=37)
    b = render_image(*args, chunk=100000)
    assert a["rgb"].shape == (fr.height, fr.width, 3)
    for key in ("rgb", "depth", "opacity", "depth_median"):
        assert float((a[key] - b[key]).abs().max()) <= 1e-6, key
    assert torch.equal(a["n_evals"], b["n_evals"])


def _sharp_unit_ball(loaded_sphere, res: int = 48):
    """A fresh grid model whose density grids hold a sharp ball of radius 1 at the origin (the
    sphere dataset's sphere): raw = 1000 (1 - |x|) / voxel - 5, so the density turns on within
    0.01 voxel inside the sphere. Dense sampler with 256 + 128 samples and no occupancy, so that every
    grazing ray's chord is sampled."""
    model, cfg = _tiny_model(
        loaded_sphere,
        res_density=res,
        coarse_res_density=res,
        sampler="dense",
        n_coarse=256,
        n_fine=128,
        n_fine_test=128,
        occupancy=False,
    )
    lo, hi = model.aabb[0].double(), model.aabb[1].double()
    with torch.no_grad():
        for f in (model.coarse, model.fine):
            n = f.density_grid.shape[-1]
            ax = [lo[k] + (hi[k] - lo[k]) * torch.arange(n, dtype=torch.float64) / (n - 1) for k in range(3)]
            z, y, x = torch.meshgrid(ax[2], ax[1], ax[0], indexing="ij")  # grid axes (z, y, x)
            voxel = float((hi - lo).max()) / (n - 1)
            raw = 1000.0 * (1.0 - torch.sqrt(x * x + y * y + z * z)) / voxel - 5.0
            f.density_grid.copy_(raw.float()[None, None])  # unclamped: trilinear keeps the crossing
    return model, cfg


def test_supersampled_edges_equal_a_full_supersampled_render(run):
    """Naive twin: ``supersample=k`` at the edge pixels equals rendering k times larger and
    box-filtering; elsewhere (and for every depth) it is the pixel-centre render."""
    fr = load_dataset(run.data_dir, splits=("val",), load_depth=False).splits["val"]
    c2w, (fx, fy, cx, cy), w, h, k = torch.from_numpy(fr.c2w[0]), fr.intrinsics(0), fr.width, fr.height, 3
    centre = render_image(run.model, c2w, (fx, fy, cx, cy), w, h, run.config, WHITE)
    ss = render_image(run.model, c2w, (fx, fy, cx, cy), w, h, run.config, WHITE, supersample=k)
    big = render_image(run.model, c2w, (k * fx, k * fy, k * cx, k * cy), k * w, k * h, run.config, WHITE)
    edge = edge_pixels(centre["opacity"], centre["depth_median"])
    assert 0.05 < float(edge.float().mean()) < 0.6  # the silhouette ring, not the whole image
    box = {key: big[key].view(h, k, w, k, *big[key].shape[2:]).mean((1, 3)) for key in ("rgb", "opacity")}
    for key in ("rgb", "opacity"):
        assert float((ss[key] - box[key])[edge].abs().max()) <= 1e-5, key
        assert torch.equal(ss[key][~edge], centre[key][~edge]), key
    for key in ("depth", "depth_median"):
        assert torch.equal(ss[key], centre[key]), key
    # the edge pixels count their k x k rays besides the centre ray (those of the big render)
    sub_evals = big["n_evals"].view(h, k, w, k).sum((1, 3))
    assert torch.equal(ss["n_evals"][edge], centre["n_evals"][edge] + sub_evals[edge])
    assert bool((sub_evals[edge] > 0).float().mean() > 0.9)


def test_supersampled_edges_match_the_analytic_coverage(loaded_sphere):
    """A sharp unit ball seen by the sphere dataset's cameras: with ``supersample=4`` each pixel's
    opacity is its coverage by the sphere's disc (from 16 x 16 analytic rays per pixel), where one
    ray per pixel can only say 0 or 1; every partly covered pixel is an edge pixel."""
    model, cfg = _sharp_unit_ball(loaded_sphere)
    fr = loaded_sphere.splits["test"]
    c2w, (fx, fy, cx, cy), w, h = torch.from_numpy(fr.c2w[0]), fr.intrinsics(0), fr.width, fr.height
    n = 16  # rays through the centres of an n x n grid of subpixels
    sub = [(torch.arange(m * n, dtype=torch.float64) + 0.5) / n for m in (h, w)]
    v, u = torch.meshgrid(*sub, indexing="ij")
    o, d = camera_rays(c2w.double(), fx, fy, cx, cy, u.reshape(-1), v.reshape(-1))
    hit = np.isfinite(_first_hit_unit_sphere(o.numpy(), d.numpy())).reshape(h, n, w, n)
    coverage = torch.from_numpy(hit.mean((1, 3))).float()
    partial = (coverage > 0) & (coverage < 1)
    assert int(partial.sum()) > 50
    centre = render_image(model, c2w, (fx, fy, cx, cy), w, h, cfg, WHITE)
    ss = render_image(model, c2w, (fx, fy, cx, cy), w, h, cfg, WHITE, supersample=4)
    assert edge_pixels(centre["opacity"], centre["depth_median"])[partial].all()
    err_ss = float((ss["opacity"] - coverage)[partial].abs().mean())
    err_centre = float((centre["opacity"] - coverage)[partial].abs().mean())
    # measured: 0.032 with 4 x 4 rays (0.009 with 8 x 8), 0.21 with one ray per pixel
    assert err_ss < 0.05 and err_ss < err_centre / 3, (err_ss, err_centre)
    full = coverage == 1
    assert float((ss["opacity"][full] - 1).abs().max()) < 1e-3  # the interior stays opaque


# ----------------------------------------------------------------------------- (d) cameras and depth


@pytest.fixture(scope="session")
def loaded_sphere(tmp_path_factory):
    return load_dataset(tiny_dataset(tmp_path_factory.getbasetemp()), load_depth=True)


def test_centre_ray_points_down_minus_z(loaded_sphere):
    for fr in loaded_sphere.splits.values():
        c2w = torch.from_numpy(fr.c2w).double()
        cx, cy = torch.from_numpy(fr.cx).double(), torch.from_numpy(fr.cy).double()
        fx, fy = torch.from_numpy(fr.fx).double(), torch.from_numpy(fr.fy).double()
        o, d = camera_rays(c2w, fx, fy, cx, cy, cx, cy)
        torch.testing.assert_close(d, -c2w[:, :3, 2], atol=1e-12, rtol=0)
        torch.testing.assert_close(o, c2w[:, :3, 3], atol=0, rtol=0)
        # the cameras of the sphere scene look at its centre
        to_centre = torch.nn.functional.normalize(-c2w[:, :3, 3], dim=-1)
        assert (torch.nn.functional.cosine_similarity(d, to_centre, dim=-1) > 0.999).all()


def _first_hit_unit_sphere(o, d):
    """Smallest root t of |o + t d| = 1 (nan where the ray misses)."""
    a = (d * d).sum(-1)
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - 1.0
    disc = b * b - a * c
    return (-b - np.sqrt(np.where(disc >= 0, disc, np.nan))) / a


def test_rays_reproduce_the_datagen_depth(loaded_sphere):
    from scipy.ndimage import binary_erosion

    n_checked = 0
    for name, fr in loaded_sphere.splits.items():
        assert fr.depth is not None, name
        for i in range(fr.n):
            o, d = image_rays(torch.from_numpy(fr.c2w[i]).double(), fr.intrinsics(i), fr.width, fr.height)
            t = _first_hit_unit_sphere(o.numpy(), d.numpy()).reshape(fr.height, fr.width)
            depth = fr.depth[i]
            inside = binary_erosion((fr.images[i][..., 3] >= 1.0) & (depth > 0))
            assert inside.sum() > 0.3 * inside.size, (name, i)
            assert np.isfinite(t[inside]).all(), (name, i)
            rel = np.abs(t[inside] - depth[inside]) / depth[inside]
            # measured: at most 0.17% (the sphere is a 2562-vertex icosphere)
            assert rel.max() < 0.01, (name, i, rel.max())
            # and the pixels that see only background have no depth, and rays that miss the sphere
            empty = fr.images[i][..., 3] == 0
            assert empty.any() and (depth[empty] == 0).all(), (name, i)
            assert not np.isfinite(t[empty]).any(), (name, i)
            n_checked += int(inside.sum())
    assert n_checked > 10000


# ----------------------------------------------------------------------------- (e) extreme densities


def _tiny_model(loaded_sphere, **kw):
    small = dict(
        res_density=16,
        res_color=8,
        coarse_res_density=8,
        coarse_res_color=8,
        n_coarse=16,
        n_fine=16,
        occ_res=16,
        field="grid",
    )
    cfg = TrainConfig(**{**small, **kw})
    torch.manual_seed(0)
    return NeRFModel(fixed_resolutions(cfg, 128), loaded_sphere.aabb, loaded_sphere.near, loaded_sphere.far), cfg


def _check_finite_render(model, cfg, o, d, bg):
    g = torch.Generator().manual_seed(0)
    opts = cfg.render
    with torch.no_grad():
        out = render_rays(model, o, d, opts, background=bg)
    for k, v in out.items():
        assert torch.isfinite(v.float()).all(), k
    assert ((out["rgb"] >= 0) & (out["rgb"] <= 1)).all()
    assert ((out["opacity"] >= 0) & (out["opacity"] <= 1 + 1e-6)).all()
    model.zero_grad(set_to_none=True)
    tr = render_rays(model, o, d, opts, background=bg, train=True, generator=g)
    for k, v in tr.items():
        assert torch.isfinite(v.float()).all(), k
    (tr["rgb"].square().mean() + tr["rgb_coarse"].square().mean()).backward()
    for name, p in model.named_parameters():
        if p.grad is not None:
            assert torch.isfinite(p.grad).all(), name
    return out


@pytest.mark.parametrize("sampler", ["sparse", "dense"])
@pytest.mark.parametrize("act", ["relu", "softplus", "trunc_exp"])
@pytest.mark.parametrize("raw", [1e4, -1e4])
@pytest.mark.parametrize("bf16", [False, True])
def test_extreme_grid_densities_are_finite(loaded_sphere, act, raw, bf16, sampler):
    fr = loaded_sphere.splits["val"]
    o, d = image_rays(torch.from_numpy(fr.c2w[0]), fr.intrinsics(0), fr.width, fr.height)
    o, d = o[::3], d[::3]
    model, cfg = _tiny_model(loaded_sphere, density_act=act, bf16=bf16, sampler=sampler)
    with torch.no_grad():
        for f in (model.coarse, model.fine):
            f.density_grid.fill_(raw)
    bg = torch.tensor([0.2, 0.5, 0.8])
    out = _check_finite_render(model, cfg, o, d, bg)
    hit = ray_aabb(o, d, model.aabb, model.near, model.far)[2]
    assert hit.all()
    if raw > 0:  # an opaque box: every ray stops at its first samples (early termination leaves at most its T)
        assert (out["opacity"] >= 1 - cfg.render.early_stop - 1e-6).all(), float(out["opacity"].min())
        t_near = ray_aabb(o, d, model.aabb, model.near, model.far)[0]
        assert (out["depth"] >= t_near - 1e-4).all() and (out["depth"] <= t_near + 0.5).all()
    else:  # an empty box: the background
        assert (out["opacity"] <= 1e-6).all()
        assert float((out["rgb"] - bg).abs().max()) <= 1e-5


def test_coarse_started_from_the_fine_sdf_stops_the_march_at_its_surface(loaded_sphere):
    """The SDF's proposal started as the fine field's density (``GridField.start_from_field``,
    ``--coarse-from-fine``): the coarse pass stops within a group of samples past the surface
    instead of crossing the whole solid, and the fine pass still finds the same surface."""
    from nerf.render.options import points_at
    from nerf.render.sparse import coarse_samples, densities_until_opaque

    fr = loaded_sphere.splits["val"]
    o, d = image_rays(torch.from_numpy(fr.c2w[0]), fr.intrinsics(0), fr.width, fr.height)
    model, cfg = _tiny_model(loaded_sphere, field="sdf", res_density=64, coarse_res_density=32, occupancy=False)
    opts, bg = dataclasses.replace(cfg.render, n_fine_test=0), torch.ones(3)

    def coarse_behind_the_surface(depth):
        """Coarse samples evaluated per ray beyond the depth ``depth (n,)``."""
        s = coarse_samples(model, o, d, opts, False)
        pts = points_at(o[s.ray_indices], d[s.ray_indices], s.t_mid)
        idx, _ = densities_until_opaque(model.coarse, pts, s, opts.early_stop)
        behind = s.t_starts[idx] > depth[s.ray_indices[idx]]
        return torch.bincount(s.ray_indices[idx][behind], minlength=len(o)).float()

    with torch.no_grad():
        before = render_rays(model, o, d, opts, background=bg)
        hit = before["opacity"] > 0.5  # the field's start: a sphere of 0.8 of the box
        behind_before = coarse_behind_the_surface(before["depth"])[hit].mean()
        model.coarse.start_from_field(model.fine)
        after = render_rays(model, o, d, opts, background=bg)
        behind_after = coarse_behind_the_surface(before["depth"])[hit].mean()
    assert 0.2 < float(hit.float().mean()) < 0.9
    assert float(behind_before) > 15  # the whole chord through the sphere
    # at most a group of 4, 8 or 16 samples past the surface
    assert float(behind_after) < 0.7 * float(behind_before), (float(behind_before), float(behind_after))
    assert bool((after["n_evals"][hit] <= before["n_evals"][hit]).all())
    assert float((after["opacity"] - before["opacity"]).abs().mean()) < 0.01  # the same surface (edges: +-0.1)


@pytest.mark.parametrize("bias", [1e4, -1e4])
@pytest.mark.parametrize("bf16", [False, True])
def test_extreme_mlp_densities_are_finite(loaded_sphere, bias, bf16):
    fr = loaded_sphere.splits["val"]
    o, d = image_rays(torch.from_numpy(fr.c2w[0]), fr.intrinsics(0), fr.width, fr.height)
    o, d = o[::5], d[::5]
    model, cfg = _tiny_model(loaded_sphere, bf16=bf16, sampler="dense", **MLP_SMALL)
    with torch.no_grad():
        for f in (model.coarse, model.fine):
            f.density_head.bias.fill_(bias)
    out = _check_finite_render(model, cfg, o, d, WHITE)
    if bias > 0:
        assert (out["opacity"] >= 1 - 1e-6).all()
    else:
        assert (out["opacity"] <= 1e-6).all()


@pytest.mark.parametrize("sampler", ["sparse", "dense"])
def test_bf16_close_to_float32(run, val_rays, sampler):
    o, d = val_rays
    a = _fast(run.model, o, d, _opts(run.config, sampler=sampler))
    b = _fast(run.model, o, d, _opts(run.config, sampler=sampler, bf16=True))
    assert torch.isfinite(b["rgb"]).all()
    # bf16 has 8 bits of mantissa: the colour MLP's outputs move by ~1e-2 at most
    assert _diff(a, b)[0] < 1e-2
