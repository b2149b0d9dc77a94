"""``eval mesh``: its config (:class:`MeshConfig`, the :class:`~eval.mesh_options.MeshOptions`
of :func:`eval.mesh.run_mesh` and the run, output and units) and command (:func:`eval_mesh`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eval.mesh_options import MeshOptions
from nerfkit.cli import flag_errors
from nerfkit.config import config_field
from nerfkit.errors import UserError


@dataclass
class MeshConfig(MeshOptions):
    """``eval mesh``: extract a colored mesh from a trained run."""

    run: str = config_field("", "run directory (newest checkpoint is used)")
    step: int = config_field(
        0, "extract from the run's checkpoint of this step (0: the newest; nerf train --ckpt-every)"
    )
    out: str = config_field("", "output mesh (.ply/.obj/.glb); empty: RUN/mesh.ply")
    units: str = config_field(
        "world",
        "vertex units: world, or source (dataset.world_to_source)",
        choices=["world", "source"],
    )


def mesh_from_run(run, options: MeshOptions):
    """:func:`eval.mesh.run_mesh` of a loaded run with ``options`` (a :class:`MeshConfig` too; world
    units); prints the calibrated iso-level."""
    from eval.mesh import run_mesh

    return run_mesh(run, options, log=print)


def eval_mesh(cfg: MeshConfig) -> Path:
    """Run ``eval mesh``: load the run, extract, clean, color, optionally convert units, export."""
    if not cfg.run:
        raise UserError("--run: required (a run directory)")
    if cfg.res < 2:
        raise UserError(f"--res: must be >= 2, got {cfg.res}")
    if cfg.faces < -1:
        raise UserError(f"--faces: must be -1 (auto), 0 (no decimation) or positive, got {cfg.faces}")
    if not 0.0 < cfg.min_opacity <= 1.0:
        raise UserError(f"--min-opacity: must be in (0, 1], got {cfg.min_opacity}")
    if not 0.0 < cfg.level_transmittance < 1.0:
        raise UserError(f"--level-transmittance: must be in (0, 1), got {cfg.level_transmittance}")
    if cfg.smooth < 0:
        raise UserError(f"--smooth: must be >= 0, got {cfg.smooth}")
    if not cfg.residual_level >= 0:  # NaN too
        raise UserError(f"--residual-level: must be >= 0 (0: the SDF's zero level only), got {cfg.residual_level}")
    if cfg.step < 0:
        raise UserError(f"--step: must be >= 0 (0: the newest checkpoint), got {cfg.step}")
    from nerf.train.checkpoint import load_run_checked
    from nerfkit.mesh import export_mesh

    run = load_run_checked(cfg.run, step=cfg.step)
    out = Path(cfg.out) if cfg.out else Path(cfg.run) / "mesh.ply"
    with flag_errors(f"--run {cfg.run}"):
        m = mesh_from_run(run, cfg)
    if cfg.units == "source":
        ds = run.dataset()
        m.apply_transform(np.asarray(ds.world_to_source, dtype=np.float64))
    export_mesh(m, out)
    print(f"wrote {out}: {len(m.vertices)} vertices, {len(m.faces)} faces")
    return out


__all__ = ["MeshConfig", "eval_mesh", "mesh_from_run"]
