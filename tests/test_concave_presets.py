"""The concave presets (``cup``, ``open-box``, ``dent``): closed solids whose concavity no silhouette shows, so
the visual hull of their own masks fills it (what issue 22's carving must undo)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from _badinput_util import run_cli

from datagen.dataset import load_dataset
from datagen.presets import build_preset
from nerf.fields.hull import hull_inside


def _preset_views(name: str, out, supersample: str):
    """``datagen make-scene --preset name`` at 48 px with 40 training views into ``out``; returns
    the map of points (3,) in the preset's own frame to the dataset's world frame."""
    args = ["--preset", name, "--size", "48", "--views", "40", "--val-views", "1", "--test-views", "1"]
    p = run_cli("datagen", "make-scene", *args, "--supersample", supersample, "--quiet", "--out", out)
    assert p.returncode == 0, p.stderr
    to_world = np.asarray(json.loads((out / "scene.json").read_text())["normalization"]["source_to_world"])
    return lambda x: to_world[:3, :3] @ np.asarray(x) + to_world[:3, 3]


@pytest.mark.parametrize("name", ["cup", "open-box", "dent"])
def test_the_concave_presets_are_closed_solids(name):
    (mesh,) = build_preset(name)
    assert mesh.is_watertight and mesh.is_volume and mesh.volume > 0
    # a concave solid: its volume is below its convex hull's by the concavity
    assert mesh.volume < 0.99 * mesh.convex_hull.volume


@pytest.mark.parametrize(
    ("name", "probe_source"),
    [
        ("cup", (0.0, 0.0, 0.5)),  # in the cup, half-way up (the inside is 0.08 to 0.9 high, radius 0.44)
        ("open-box", (0.3, -0.3, 0.5)),  # in the box's pit, off its axis (0.08 to 0.9 high, |x|, |y| < 0.44)
        ("dent", (0.0, 0.0, 0.47)),  # in the dent, between its bottom (0.4) and its rim (0.53)
    ],
)
def test_no_silhouette_shows_the_concavity(name, probe_source, tmp_path):
    """A point in the concavity is outside the solid but inside the visual hull of 40 views
    spread over the whole sphere of directions."""
    out = tmp_path / name
    probe = _preset_views(name, out, "2")(probe_source)
    f = load_dataset(out, splits=("train",)).splits["train"]
    import open3d as o3d

    gt = trimesh.load(out / "mesh.ply", force="mesh")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(gt.vertices, o3d.core.float32), o3d.core.Tensor(gt.faces, o3d.core.uint32))
    query = o3d.core.Tensor(probe[None], o3d.core.float32)
    assert scene.compute_occupancy(query).numpy()[0] == 0  # outside the solid (Open3D's ray parity)
    assert scene.compute_distance(query).numpy()[0] > 0.1  # and well away from its surface
    K = torch.from_numpy(np.stack([f.fx, f.fy, f.cx, f.cy], -1)).float()
    inside = hull_inside(
        torch.tensor(probe[None], dtype=torch.float32),
        torch.from_numpy(f.c2w).float(),
        K,
        torch.from_numpy(f.images[..., 3]).float(),
    )
    assert bool(inside[0])


def test_init_mesh_keeps_the_dent_that_the_hull_fills(tmp_path):
    """``nerf train --init-mesh`` with the dent's own mesh (issue 22's oracle start): after a short
    training the distance is positive (outside) in the dent, where the run started from the
    masks' visual hull has it negative (the hull fills the dent); config.json keeps the flag."""
    from _badinput_util import train_run

    from nerf.train.checkpoint import load_run

    data = tmp_path / "dent"
    probe = torch.tensor(_preset_views("dent", data, "1")((0.0, 0.0, 0.47)), dtype=torch.float32)
    sdf = {}
    for start, extra in (("hull", []), ("mesh", ["--init-mesh", str(data / "mesh.ply")])):
        run = tmp_path / start
        train_run(data, run, "--iters", "20", "--res-density", "64", "--field", "sdf", *extra)
        with torch.no_grad():
            sdf[start] = float(load_run(run).model.fine.sdf(probe[None]))
        if start == "mesh":
            assert json.loads((run / "config.json").read_text())["init_mesh"] == str(data / "mesh.ply")
    assert sdf["hull"] < -0.5 and sdf["mesh"] > 0.5, sdf  # voxels
