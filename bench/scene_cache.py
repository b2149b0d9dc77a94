"""The benchmarks' datasets: ``python -m datagen make-scene`` once per settings, cached."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make_dataset(scene_args: list[str], out: Path, args) -> Path:
    """The dataset of ``scene_args`` at ``args.size`` px with ``args.views`` train, 1 val and
    ``args.test_views`` test views (``args.seed``) in ``out``, made unless already complete."""
    if (out / "scene.json").is_file():  # make-scene renames a dataset into place when complete
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    sizes = ["--size", args.size, "--views", args.views, "--test-views", args.test_views, "--val-views", 1]
    cmd = [sys.executable, "-m", "datagen", "make-scene", *scene_args, "--out", out, *sizes]
    cmd += ["--seed", args.seed, "--quiet", "--overwrite", "true"]
    t0 = time.perf_counter()
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)
    print(f"[bench] dataset {out.name} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return out
