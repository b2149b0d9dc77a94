"""``nerf render``: colour and depth PNGs per view and a GIF, for a dataset split and an orbit;
a non-empty ``--out`` is refused with one ``error:`` line and exit status 2.

Runs the real entry point (``nerf.cli.main``) in-process on the trained sphere run ``sphere_run``
of ``conftest.py``.
"""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from datagen.dataset import load_dataset
from nerf.cli import main
from nerf.train.checkpoint import load_run
from nerfkit.image import composite, psnr_from_mse


def _render(capsys, *args) -> tuple[int, str, str]:
    rc = main(["render", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_render_test_split(sphere_run, tmp_path, capsys):
    out = tmp_path / "render"
    rc, stdout, err = _render(capsys, "--run", sphere_run, "--path", "test", "--out", out, "--device", "cpu")
    assert rc == 0, err
    fr = load_dataset(load_run(sphere_run).data_dir, splits=("test",), load_depth=False).splits["test"]
    assert fr.n == 2
    names = sorted(p.name for p in out.iterdir())
    expected = [f"{i:03d}{s}.png" for i in range(fr.n) for s in ("", "_depth")] + ["video.gif"]
    assert names == sorted(expected)
    for i in range(fr.n):
        rgb = iio.imread(out / f"{i:03d}.png")
        depth = iio.imread(out / f"{i:03d}_depth.png")
        assert rgb.shape == (fr.height, fr.width, 3) and rgb.dtype == np.uint8
        assert depth.shape == (fr.height, fr.width, 3) and depth.dtype == np.uint8
        # the colour image is a render of this test view (measured ~29 dB)
        gt = composite(torch.from_numpy(fr.images[i]), torch.ones(3)).numpy()
        psnr = psnr_from_mse(float(((rgb / 255.0 - gt) ** 2).mean()))
        assert psnr > 22.0, (i, psnr)
        # the depth map: white where the view sees only background, coloured on the sphere
        alpha = fr.images[i][..., 3]
        assert (depth[alpha == 0] == 255).all()
        centre = depth[fr.height // 2 - 2 : fr.height // 2 + 2, fr.width // 2 - 2 : fr.width // 2 + 2]
        assert (centre != 255).any(axis=-1).all()
    gif = iio.imread(out / "video.gif", index=None)
    assert gif.shape[0] == fr.n and gif.shape[1:3] == (fr.height, 2 * fr.width)
    assert "rendered 2 views" in stdout


@pytest.mark.parametrize("path", ["orbit", "spiral"])
def test_render_orbit(sphere_run, tmp_path, capsys, path):
    """``--path orbit`` (a circle around the scene); ``spiral``, its old name, still renders it."""
    out = tmp_path / path
    rc, stdout, err = _render(
        capsys,
        "--run",
        sphere_run,
        "--path",
        path,
        "--frames",
        "4",
        "--out",
        out,
        "--size",
        "24",
        "--device",
        "cpu",
    )
    assert rc == 0, err
    assert ("renamed --path orbit" in err) == (path == "spiral")
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([f"{i:03d}{s}.png" for i in range(4) for s in ("", "_depth")] + ["video.gif"])
    for i in range(4):
        rgb = iio.imread(out / f"{i:03d}.png")
        assert rgb.shape == (24, 24, 3)
        # the orbit looks at the sphere: its centre is not background
        assert (rgb[10:14, 10:14] < 250).any(axis=-1).all(), i
        # and the corners see past it
        assert (rgb[0, 0] > 200).all(), i
    gif = iio.imread(out / "video.gif", index=None)
    assert gif.shape[:3] == (4, 24, 48)


def test_render_refuses_a_non_empty_out(sphere_run, tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    keep = out / "notes.txt"
    keep.write_text("mine")
    rc, stdout, err = _render(capsys, "--run", sphere_run, "--path", "test", "--out", out, "--device", "cpu")
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert str(out) in lines[0] and "not empty" in lines[0]
    assert "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"] and keep.read_text() == "mine"
