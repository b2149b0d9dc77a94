"""Fixtures shared by several test files: tiny datasets and runs, each built once per session.

Every one is read-only: a test that changes one copies it first (``copy_tree``).

- ``cli_dataset``: the 32 px sphere of ``_badinput_util.TINY_SCENE``, made by the datagen CLI
  in a subprocess (the bad-input, crash-safety, fault, fuzz, export and depth-map tests).
- ``cli_run``: 5 steps of ``nerf train`` on it, in a subprocess (``TINY_TRAIN``).
- ``sphere_dataset`` / ``sphere_run``: the 32x32 sphere of ``_tiny_run.py`` (a folder) and its
  200-step run of the grid field (``_tiny_run.TINY``; the default field is ``--field auto``);
  the renderer, ``nerf render``, logger and training tests. ``_tiny_run``'s cache is the one
  cache of both: these fixtures keep no state (so a test's module-level helper that calls
  ``_tiny_run`` directly gets the same folders).
- ``report_run``: 20 steps on that sphere, then ``eval psnr``, ``eval mesh``, ``eval geometry``
  and a 4-frame spiral, all in-process (the report and viewer tests).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from _badinput_util import make_dataset, train_run
from _tiny_run import tiny_config, tiny_dataset, trained_run


@pytest.fixture(scope="session")
def cli_dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("cli") / "ds")


@pytest.fixture(scope="session")
def cli_run(cli_dataset, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("cli_run") / "run"
    train_run(cli_dataset, run)
    return run


@pytest.fixture
def sphere_dataset(tmp_path_factory) -> Path:
    """The 32x32 sphere dataset folder (``_tiny_run.tiny_dataset``: made once per session)."""
    return tiny_dataset(tmp_path_factory.getbasetemp())


@pytest.fixture
def sphere_run(tmp_path_factory) -> Path:
    """The 200-step grid-field run on it (``_tiny_run.trained_run``: made once per session)."""
    return trained_run(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def report_run(tmp_path_factory) -> Path:
    from eval.cli import main as eval_main
    from nerf.cli import main as nerf_main
    from nerf.train import train

    data = tiny_dataset(tmp_path_factory.getbasetemp())
    run = tmp_path_factory.getbasetemp() / "report_run"
    train(tiny_config(data, run, iters=20, log_every=2, val_every=10), overwrite=True, progress=False)
    assert eval_main(["psnr", "--run", str(run)]) == 0
    # a 20-step run is not yet opaque enough for tsdf
    mesh = ["--out", str(run / "mesh.ply"), "--res", "48", "--method", "mc"]
    assert eval_main(["mesh", "--run", str(run), *mesh]) == 0
    assert eval_main(["geometry", "--run", str(run), "--n-points", "5000"]) == 0
    spiral = ["--path", "spiral", "--out", str(run / "spiral"), "--frames", "4", "--size", "24"]
    assert nerf_main(["render", "--run", str(run), *spiral, "--device", "cpu"]) == 0
    return run
