"""A benchmark matrix that no single scene can fool (issue 22, item 3).

Usage (see bench/README.md)::

    .venv/bin/python bench/bench_matrix.py --dry-run     # the design and its estimate, nothing run
    .venv/bin/python bench/bench_matrix.py --quick       # 2 cells, about 7 min
    .venv/bin/python bench/bench_matrix.py               # 24 cells x 2 configs, estimated 88 min alone on 2 cores

**Scenes** (:data:`SCENES`, in this order): the shared meshes (``../shared/data/meshes`` beside the
repository: spot, bob and bunny are y-up, fuze, fandisk and teapot z-up) and the built-in
presets (primitives, textured, thin, sphere, and the concave ``cup`` and ``dent``, concavities
that no silhouette shows). Two more, the ``glossy`` (specular highlights) and ``glass``
(semi-transparent) presets, come only where ``--scenes`` names them (not in the 90 minutes of
:data:`DESIGN_SCENES`); their cells follow the same rule as scenes 12 and 13.

**Factors**: image size 64 / 96 / 128 / 200 px (:data:`SIZES`), training views 30 / 60 / 100
(:data:`VIEWS`), background white / black (:data:`BACKGROUNDS`: ``datagen make-scene
--background`` and ``nerf train --background`` alike); 1 validation and ``--test-views`` (5)
test views, seed 0.

**Design** (:func:`design`), a fraction of the 4 x 3 x 2 factors, deterministic: scene number
``i`` (its place in :data:`SCENES`) gets two cells,

- a: size ``SIZES[i % 4]``, views ``VIEWS[i % 3]``, white where ``(i // 4)`` is even, else black;
- b: size ``SIZES[(i + 2) % 4]``, views ``VIEWS[(i + 1) % 3]``, the other background.

So every scene is seen at two sizes, two view counts and on both backgrounds; over the 12 scenes
every size comes 6 times, with all three view counts and both backgrounds, and every view count 8
times. The order of :data:`SCENES` puts the issue's cases on cells: cup at 128 px / 100 views
(its concave target), teapot at 64 px / 100 views on black (its PSNR that falls). ``--quick`` is
those two cells (:data:`QUICK`). ``--scenes`` keeps a scene's cells as they are in the full design.

**Configurations**: ``default`` (``nerf train`` with no flags: ``--field auto``) and ``grid``
(``--field grid``, the baseline), plus any ``--configs 'name=FLAGS;name2=FLAGS'`` (extra ``nerf
train`` flags, in which ``{data}`` is the cell's dataset: ``'oracle=--init-mesh {data}/mesh.ply'``
starts from the true shape, the ceiling of a start). Every cell and configuration trains for the
same ``--minutes`` (:data:`DEFAULT_MINUTES`: 1.0, what lets 24 cells x 2 configurations fit 90
minutes with their evaluation), validating every ``--val-every`` steps (default: about 6 points per
run in the 64 px cells, whose target is on the training curve; none in the others) and, in the 64 px
cells, saving a checkpoint as often, whose test PSNR (``eval psnr --step``) is the test curve.

**Estimate** (:func:`estimate`): training minutes x cells x configurations, plus per run
:data:`RUN_OVERHEAD_S` (three process starts, carving, ``eval geometry``'s extraction and
scoring) and the test renders (:data:`EVAL_RAYS_PER_S`), plus datagen per cell
(:data:`DATAGEN_S_PER_PIXEL`); printed before anything runs, and a design over
:data:`BUDGET_MIN` minutes is refused without ``--force``. The measured time of each run is in
results.json (``overhead_s``) to check the constants against.

**Per cell and configuration** (:func:`cell_record`): test PSNR and SSIM and the depth error (MAE
inside the mask of the expected and the median depth, % of the GT bbox diagonal) from ``eval
psnr --run RUN``; F@0.5% and F@1% from ``eval geometry --run RUN --tau-fractions 0.005,0.01``;
field evaluations per training ray (last 20 logged steps), steps/s and steps from
RUN/metrics.jsonl, with the validation PSNR's best and last; at 64 px the test curve's best and
last; the field ``--field auto`` chose (RUN/config.json).

**Targets** (:func:`targets`, issue 22): at >= 96 px F@1% >= 0.95 and depth (expected) <= 0.5%;
every cell's PSNR at most 0.5 dB below the ``grid`` configuration's in the same cell; at 64 px
the test curve's best - last <= 0.3 dB (over the 5 test views: the one validation view's curve
is also reported, but one view's silhouette pixels can fall while every test view rises); at most
10 field evaluations per training ray. A value that
misses its target is marked ``✗`` in results.md.

Writes ``--out`` (bench/results/matrix/): results.json (everything, with date, CPU, torch and the
command), results.md (a row per cell and configuration, then a summary line per configuration:
worst and median cell, cells meeting each target), matrix.png (per-cell PSNR and F@1% of each
configuration, worst and median marked); one file per finished run in ``--out``/cells/
(``--resume`` reuses them). Datasets and runs are cached in bench/.cache/matrix/.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
for p in (ROOT, BENCH):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from bench_geometry import fscores, read_metrics, run_meta, samples_per_ray  # noqa: E402
from scene_cache import make_dataset  # noqa: E402

_SHARED = ROOT.parent / "shared" / "data" / "meshes"
MESHES = _SHARED if _SHARED.is_dir() else ROOT / "tests" / "data" / "meshes"


def _mesh(path: str, up: str) -> list[str]:
    """datagen arguments of a shared mesh (``path`` under :data:`MESHES`) with its up axis."""
    return ["--mesh", str(MESHES / path), "--up", up]


#: datagen arguments of each scene; the order is the design's (see the module docstring)
SCENES = {
    "primitives": ["--preset", "primitives"],
    "spot": _mesh("spot/spot.obj", "y"),
    "cup": ["--preset", "cup"],
    "bunny": _mesh("bunny.ply", "y"),
    "fuze": _mesh("fuze.ply", "z"),
    "thin": ["--preset", "thin"],
    "dent": ["--preset", "dent"],
    "bob": _mesh("bob/bob_tri.obj", "y"),
    "textured": ["--preset", "textured"],
    "fandisk": _mesh("fandisk.obj", "z"),
    "teapot": _mesh("teapot.stl", "z"),
    "sphere": ["--preset", "sphere"],
    # materials a diffuse surface does not explain (issue 22, item 4): not in the default design
    # (24 cells fill its 90 minutes), run with --scenes glossy,glass; cells as scenes 12 and 13
    "glossy": ["--preset", "glossy"],
    "glass": ["--preset", "glass"],
    # a second concavity no silhouette shows, with flat inside walls (issue 22, item 1): run with
    # --scenes open-box; cells as scene 14 (128 px / 100 views black, 64 px / 30 views white)
    "open-box": ["--preset", "open-box"],
}
#: the scenes of the default design (the rest only where --scenes names them)
DESIGN_SCENES = tuple(SCENES)[:12]
SIZES = (64, 96, 128, 200)
VIEWS = (30, 60, 100)
BACKGROUNDS = ("white", "black")
#: --quick: (scene, cell a or b) -- cup 128 px 100 views white, teapot 64 px 100 views black
QUICK = (("cup", 0), ("teapot", 1))
#: the configurations every matrix runs; ``grid`` is the baseline of the PSNR target
CONFIGS = {"default": "", "grid": "--field grid"}
BASELINE = "grid"
DEFAULT_MINUTES = 1.0
DEFAULT_TEST_VIEWS = 5
BUDGET_MIN = 90.0
#: estimate: seconds per run beside training (process starts, carving, mesh extraction and scoring)
RUN_OVERHEAD_S = 28.0
#: estimate: rays per second of the test renders (``eval psnr``) and of the validation
EVAL_RAYS_PER_S = 7_000.0
#: estimate: datagen seconds per rendered subpixel (3 x 3 per pixel; 41 views/s at 128 px in
#: bench/results/scaleout.md), plus 3 s per dataset
DATAGEN_S_PER_PIXEL = 2e-7
#: estimate: seconds of one point of a 64 px cell's test curve beside its renders (loading the
#: checkpoint and the dataset)
CURVE_POINT_S = 1.0
#: steps/s assumed to choose --val-every (about 6 validations per 64 px run)
STEPS_PER_S = 10.0
#: (name, record key, higher is better, scale for the table)
METRICS = (
    ("PSNR", "psnr", True, 1.0),
    ("SSIM", "ssim", True, 1.0),
    ("depth %", "depth_pct", False, 1.0),
    ("F@0.5%", "F@0.5%", True, 1.0),
    ("F@1%", "F@1%", True, 1.0),
    ("evals/ray", "evals_per_ray", False, 1.0),
)
TARGETS = ("F@1%>=0.95", "depth<=0.5%", "PSNR>=grid-0.5", "best-last<=0.3", "evals/ray<=10")


@dataclass(frozen=True)
class Cell:
    """One dataset of the matrix: a scene at one image size, view count and background."""

    scene: str
    size: int
    views: int
    background: str

    @property
    def key(self) -> str:
        return f"{self.scene}-{self.size}px-{self.views}v-{self.background}"

    def label(self) -> str:
        return f"{self.scene} {self.size}px {self.views}v {self.background}"


def scene_cells(i: int, scene: str) -> tuple[Cell, Cell]:
    """The two cells of scene number ``i`` (its place in :data:`SCENES`)."""
    first = BACKGROUNDS[(i // 4) % 2]
    other = BACKGROUNDS[1 - (i // 4) % 2]
    a = Cell(scene, SIZES[i % 4], VIEWS[i % 3], first)
    b = Cell(scene, SIZES[(i + 2) % 4], VIEWS[(i + 1) % 3], other)
    return a, b


def design(scenes: list[str] | None = None, quick: bool = False) -> list[Cell]:
    """The matrix's cells, in order: every scene's two cells (``scenes``: only those, each with its
    cells of the full design), or with ``quick`` the :data:`QUICK` ones among ``scenes``."""
    names = list(SCENES)
    keep = list(DESIGN_SCENES) if scenes is None else [s for s in names if s in scenes]
    if quick:
        return [scene_cells(names.index(s), s)[j] for s, j in QUICK if s in keep]
    return [c for s in keep for c in scene_cells(names.index(s), s)]


def parse_cells(spec: str) -> list[Cell]:
    """``--cells 'scene:size:views:background,...'``: cells outside the design (smoke tests)."""
    cells = []
    for item in filter(None, spec.split(",")):
        scene, size, views, bg = item.split(":")
        if scene not in SCENES or bg not in BACKGROUNDS:
            raise SystemExit(f"--cells: {item!r}: scene one of {', '.join(SCENES)}, background white|black")
        cells.append(Cell(scene, int(size), int(views), bg))
    return cells


def parse_configs(spec: str) -> dict[str, str]:
    """:data:`CONFIGS` plus ``--configs 'name=FLAGS;name2=FLAGS'`` (extra ``nerf train`` flags)."""
    configs = dict(CONFIGS)
    for item in filter(None, (x.strip() for x in spec.split(";"))):
        name, sep, flags = item.partition("=")
        if not sep or not name.strip() or "/" in name:
            raise SystemExit(f"--configs: {item!r} is not name=FLAGS")
        configs[name.strip()] = flags.strip()
    return configs


def cell_flags(flags: str, data: Path) -> str:
    """A configuration's flags for one cell: ``{data}`` is its dataset folder (e.g. the oracle
    ``--init-mesh {data}/mesh.ply``, which starts the SDF from the ground truth)."""
    return flags.replace("{data}", str(data))


def val_every(minutes: float) -> int:
    """Validation interval for about 6 points in ``minutes`` at :data:`STEPS_PER_S`."""
    return max(5, int(minutes * 60 * STEPS_PER_S / 6))


def estimate(cells: list[Cell], n_configs: int, minutes: float, test_views: int) -> dict:
    """Estimated minutes of a matrix: training, the overhead of the runs, datagen, and the total."""
    train = minutes * len(cells) * n_configs
    # the test views, and at 64 px about 6 validations of the one validation view and the test
    # views at about 6 checkpoints (scored in the bench's process: CURVE_POINT_S each beside them)
    small = [c for c in cells if c.size <= 64]
    evals = sum((test_views + (6 + 6 * test_views if c.size <= 64 else 0)) * c.size**2 / EVAL_RAYS_PER_S for c in cells)
    evals += len(small) * 6 * CURVE_POINT_S
    overhead = (n_configs * (len(cells) * RUN_OVERHEAD_S + evals)) / 60.0
    datagen = sum(3.0 + (c.views + 1 + test_views) * c.size**2 * 9 * DATAGEN_S_PER_PIXEL for c in cells) / 60
    return {
        "train_min": train,
        "overhead_min": overhead,
        "datagen_min": datagen,
        "total_min": train + overhead + datagen,
    }


def run_dir(cell: Cell, config: str, args) -> Path:
    return BENCH / ".cache" / "matrix" / "runs" / f"{cell.key}-{args.test_views}t-{config}-{args.minutes:g}min"


def cell_dataset(cell: Cell, args) -> Path:
    """The cell's dataset under bench/.cache/matrix/, made by ``python -m datagen`` once."""
    sizes = SimpleNamespace(size=cell.size, views=cell.views, test_views=args.test_views, seed=args.seed)
    out = BENCH / ".cache" / "matrix" / "data" / f"{cell.key}-{args.test_views}t-s{args.seed}"
    return make_dataset([*SCENES[cell.scene], "--background", cell.background], out, sizes)


def _sh(cmd: list, log: Path) -> None:
    """Run one command of a cell (cwd: the repository), its output appended to ``log``."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with open(log, "a") as fh:
        fh.write("$ " + shlex.join(map(str, cmd)) + "\n")
        fh.flush()
        p = subprocess.run([str(c) for c in cmd], cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT)
    if p.returncode != 0:
        raise RuntimeError(f"exit {p.returncode}: {shlex.join(map(str, cmd))} (log: {log})")


def run_cell(cell: Cell, config: str, flags: str, args) -> dict:
    """Train one configuration on one cell, then ``eval psnr`` and ``eval geometry``; its record."""
    data = cell_dataset(cell, args)
    run = run_dir(cell, config, args)
    run.parent.mkdir(parents=True, exist_ok=True)
    log = run.parent / f"{run.name}.log"
    log.write_text("")
    py = [sys.executable, "-m"]
    # the 64 px target (best - last) is on the training curve: validation and a checkpoint every
    # ve steps there; larger cells skip their renders
    curve = cell.size <= 64
    ve = args.val_every or (val_every(args.minutes) if curve else 10**6)
    t0 = time.perf_counter()
    _sh(
        [*py, "nerf", "train", "--data", data, "--out", run, "--overwrite", "--no-progress"]
        + ["--minutes", args.minutes, "--threads", args.threads, "--seed", args.seed, "--val-every", ve]
        + ["--background", cell.background, "--ckpt-every", ve if curve else 10**6, "--keep-ckpts", 10**4]
        + ["--log-every", min(25, ve), "--val-views", 1]
        + shlex.split(cell_flags(flags, data)),
        log,
    )
    _sh([*py, "eval", "psnr", "--run", run, "--split", "test", "--save-images", "false"], log)
    if curve:
        test_curve(run, log, args.threads)
    # marching cubes (seconds) rather than TSDF fusion of every training view's depth (minutes a run)
    mesh = ["--method", args.mesh_method, "--res", args.mesh_res, "--colors", "false", "--progress", "false"]
    _sh([*py, "eval", "mesh", "--run", run, *mesh], log)
    _sh([*py, "eval", "geometry", "--run", run, "--tau-fractions", "0.005,0.01", "--n-points", args.n_points], log)
    rec = cell_record(cell, config, flags, run)
    rec["minutes"] = args.minutes
    rec["wall_s"] = time.perf_counter() - t0
    rec["overhead_s"] = rec["wall_s"] - rec["train_s"]
    return rec


def test_curve(run: Path, log: Path, threads: int) -> None:
    """The test views' PSNR at every earlier checkpoint of ``run`` (what ``eval psnr --step``
    writes, into RUN/eval_curve/STEP/; in this process, as 6 process starts would cost more than
    the 64 px renders), each checkpoint removed once scored (58 MB each at 64 px); the newest is
    eval_test's."""
    import contextlib

    import torch

    from eval.commands.psnr import PsnrConfig, eval_run
    from nerf.train.checkpoint import checkpoint_step, list_checkpoints

    torch.set_num_threads(threads)
    for ckpt in list_checkpoints(run)[1:]:
        step = checkpoint_step(ckpt)
        cfg = PsnrConfig(
            run=str(run), step=step, split="test", save_images=False, out=str(run / "eval_curve" / f"{step:07d}")
        )
        with open(log, "a") as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
            print(f"$ eval psnr --run {run} --step {step} --split test --out {cfg.out}")
            eval_run(cfg)
        ckpt.unlink()


def read_test_curve(run: Path) -> list[list]:
    """``[[step, test PSNR], ...]`` of :func:`test_curve` and eval_test, by step; [] without a curve."""
    found = sorted((run / "eval_curve").glob("*/metrics.json"))
    if not found:
        return []
    runs = [json.loads(p.read_text()) for p in found + [run / "eval_test" / "metrics.json"]]
    return sorted([int(m["step"]), float(m["mean"]["psnr"])] for m in runs)


def cell_record(cell: Cell, config: str, flags: str, run: Path) -> dict:
    """Every number of one row, read from the run's files (config.json, metrics.jsonl,
    eval_test/metrics.json of ``eval psnr``, geometry.json of ``eval geometry``)."""
    metrics = read_metrics(run)
    steps = [m for m in metrics if "time" in m]
    val = [m["val_psnr"] for m in metrics if m.get("val_psnr") is not None]
    ev = json.loads((run / "eval_test" / "metrics.json").read_text())["mean"]
    geo = json.loads((run / "geometry.json").read_text())
    last = steps[-1] if steps else {"step": 0, "time": 0.0}
    tc = read_test_curve(run)
    return {
        **asdict(cell),
        "cell": cell.key,
        "config": config,
        "flags": flags,
        "field": json.loads((run / "config.json").read_text()).get("field"),
        "steps": int(last["step"]),
        "train_s": float(last["time"]),
        "steps_per_s": last["step"] / max(float(last["time"]), 1e-9),
        "evals_per_ray": samples_per_ray(metrics) if any("samples_per_ray" in m for m in metrics) else None,
        "val_psnr": val,
        "val_best": max(val) if val else None,
        "val_last": val[-1] if val else None,
        "test_curve": tc,
        "test_best": max(p for _, p in tc) if tc else None,
        "test_last": tc[-1][1] if tc else None,
        "psnr": ev.get("psnr"),
        "ssim": ev.get("ssim"),
        "depth_pct": None if ev.get("depth_mae_rel") is None else 100 * ev["depth_mae_rel"],
        "depth_median_pct": None if ev.get("depth_median_mae_rel") is None else 100 * ev["depth_median_mae_rel"],
        **fscores(geo),
        "precision": geo.get("precision"),
        "recall": geo.get("recall"),
        "run": str(run),
    }


def targets(rec: dict, baseline: dict | None) -> dict:
    """Issue 22's targets of one record: True (met), False (missed) or None (does not apply).
    ``baseline``: the ``grid`` record of the same cell (None: not run)."""

    def at_most(x, bound):
        return None if x is None else x <= bound + 1e-12

    big, small = rec["size"] >= 96, rec["size"] == 64
    f1 = rec.get("F@1%")
    drop = None
    if baseline is not None and rec.get("psnr") is not None and baseline.get("psnr") is not None:
        drop = baseline["psnr"] - rec["psnr"]
    best_last = None  # on the test views' curve; a record from before it: the validation view's
    kind = "test" if rec.get("test_best") is not None else "val"
    if rec.get(f"{kind}_best") is not None and rec.get(f"{kind}_last") is not None:
        best_last = rec[f"{kind}_best"] - rec[f"{kind}_last"]
    return {
        "F@1%>=0.95": (None if f1 is None else f1 >= 0.95) if big else None,
        "depth<=0.5%": at_most(rec.get("depth_pct"), 0.5) if big else None,
        "PSNR>=grid-0.5": at_most(drop, 0.5),
        "best-last<=0.3": at_most(best_last, 0.3) if small else None,
        "evals/ray<=10": at_most(rec.get("evals_per_ray"), 10.0),
    }


def with_targets(results: list[dict]) -> list[dict]:
    """The records with ``targets`` and ``psnr_vs_grid`` (dB above the grid's) filled in."""
    grid = {r["cell"]: r for r in results if r["config"] == BASELINE}
    out = []
    for r in results:
        base = grid.get(r["cell"])
        vs = None if base is None or None in (r.get("psnr"), base.get("psnr")) else r["psnr"] - base["psnr"]
        out.append({**r, "psnr_vs_grid": vs, "targets": targets(r, base)})
    return out


def summarize(results: list[dict]) -> dict:
    """Per configuration: worst and median cell of every :data:`METRICS` column, and how many of
    the cells a target applies to meet it (``met``/``of``). ``results``: :func:`with_targets`."""
    summary = {}
    for config in dict.fromkeys(r["config"] for r in results):
        rows = [r for r in results if r["config"] == config]
        s: dict = {"cells": len(rows)}
        for _, key, higher, _ in METRICS:
            vals = [r[key] for r in rows if r.get(key) is not None]
            s[key] = {
                "worst": (min(vals) if higher else max(vals)) if vals else None,
                "median": statistics.median(vals) if vals else None,
            }
        for t in TARGETS:
            marks = [r["targets"][t] for r in rows if r["targets"][t] is not None]
            s[t] = {"met": sum(marks), "of": len(marks)}
        summary[config] = s
    return summary


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _mark(x, spec: str, ok) -> str:
    """A value, with ``✗`` where it misses its target."""
    return _fmt(x, spec) + (" ✗" if ok is False else "")


def table(results: list[dict]) -> str:
    """results.md's main table: one row per cell and configuration, misses marked."""
    head = (
        "| cell | config | field | steps | steps/s | evals/ray | PSNR | vs grid | SSIM | depth % (exp / med) "
        "| F@0.5% | F@1% | test best / last | val best / last |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        t = r["targets"]
        psnr_ok = t["PSNR>=grid-0.5"]
        on_test = r.get("test_best") is not None  # the target's curve (the validation view's before it)
        tl = _fmt(r.get("test_best"), ".2f") + " / " + _mark(r.get("test_last"), ".2f", t["best-last<=0.3"])
        bl = (
            _fmt(r.get("val_best"), ".2f")
            + " / "
            + _mark(r.get("val_last"), ".2f", None if on_test else t["best-last<=0.3"])
        )
        cells = [
            Cell(r["scene"], r["size"], r["views"], r["background"]).label(),
            r["config"],
            str(r.get("field", "failed")),
            str(r.get("steps", "-")),
            _fmt(r.get("steps_per_s"), ".1f"),
            _mark(r.get("evals_per_ray"), ".1f", t["evals/ray<=10"]),
            _mark(r.get("psnr"), ".2f", psnr_ok),
            _fmt(r.get("psnr_vs_grid"), "+.2f"),
            _fmt(r.get("ssim"), ".3f"),
            _mark(r.get("depth_pct"), ".2f", t["depth<=0.5%"]) + " / " + _fmt(r.get("depth_median_pct"), ".2f"),
            _fmt(r.get("F@0.5%"), ".3f"),
            _mark(r.get("F@1%"), ".3f", t["F@1%>=0.95"]),
            tl if on_test else "-",
            bl,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary_lines(summary: dict) -> list[str]:
    """One line per configuration: worst / median of each metric, then the targets met."""
    lines = []
    for config, s in summary.items():
        vals = ", ".join(
            f"{name} {_fmt(s[key]['worst'], '.3f')} / {_fmt(s[key]['median'], '.3f')}" for name, key, _, _ in METRICS
        )
        met = ", ".join(f"{t} {s[t]['met']}/{s[t]['of']}" for t in TARGETS)
        lines.append(f"- **{config}** ({s['cells']} cells), worst / median: {vals}; targets met: {met}")
    return lines


def plot(results: list[dict], summary: dict, path: Path) -> None:
    """matrix.png: per-cell PSNR and F@1% of each configuration, worst (dotted) and median (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(dict.fromkeys(r["cell"] for r in results))
    fig, axs = plt.subplots(2, 1, figsize=(max(8, 0.55 * len(cells) + 3), 7), sharex=True, constrained_layout=True)
    for ax, key, name in ((axs[0], "psnr", "test PSNR (dB)"), (axs[1], "F@1%", "F@1%")):
        for k, config in enumerate(summary):
            by_cell = {r["cell"]: r.get(key) for r in results if r["config"] == config}
            ys = [by_cell.get(c) for c in cells]
            xs = [i for i, y in enumerate(ys) if y is not None]
            line = ax.plot(xs, [ys[i] for i in xs], "o", label=config, alpha=0.85)[0]
            for stat, ls in (("worst", ":"), ("median", "--")):
                v = summary[config][key][stat]
                if v is not None:
                    ax.axhline(v, color=line.get_color(), ls=ls, lw=1, label=f"{config} {stat}" if k < 9 else None)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axs[1].axhline(0.95, color="k", lw=0.8, label="target 0.95")
    axs[1].set_xticks(range(len(cells)), cells, rotation=60, ha="right", fontsize=7)
    axs[0].legend(fontsize=7, ncol=3)
    axs[1].legend(fontsize=7, ncol=3)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_results(out: Path, results: list[dict], meta: dict, cells: list[Cell], est: dict) -> None:
    """results.json, results.md and matrix.png."""
    results = with_targets(results)
    summary = summarize(results)
    doc = {"meta": meta, "estimate": est, "design": [asdict(c) for c in cells], "results": results}
    doc["summary"] = summary
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    md = [
        f"# Benchmark matrix\n\n{meta['date']}, `{meta['command']}`\n",
        f"{meta['cpus']} cores ({meta['machine']}), torch {meta['torch']}, {meta['threads']} threads, "
        f"{meta['elapsed_min']:.0f} min in all (estimated {est['total_min']:.0f}). {len(cells)} cells x "
        f"{len(summary)} configurations, {results[0]['minutes'] if results else '-'} min of training each. "
        "Depth: MAE inside the mask, % of the GT bbox diagonal (expected / median depth); F at % of the "
        "diagonal (`eval geometry`); evals/ray: field evaluations per training ray; test best / last: "
        "the test views' PSNR at the 64 px cells' checkpoints (`eval psnr --step`), their target; val best / "
        "last: the one validation view's PSNR. ✗: misses its target (issue 22).\n",
        table(results),
        "\n## Summary per configuration\n",
        *summary_lines(summary),
    ]
    (out / "results.md").write_text("\n".join(md) + "\n")
    plot(results, summary, out / "matrix.png")
    print(f"wrote {out}/results.md, results.json, matrix.png", file=sys.stderr)


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the --quick subset (2 cells, about 10 min)")
    ap.add_argument("--scenes", default="", help="comma-separated subset of: " + ",".join(SCENES))
    ap.add_argument("--cells", default="", help="scene:size:views:background,... instead of the design")
    ap.add_argument("--configs", default="", help="extra configurations: 'name=FLAGS;name2=FLAGS'")
    ap.add_argument("--minutes", type=float, default=DEFAULT_MINUTES, help="training minutes of every run")
    ap.add_argument(
        "--val-every", type=int, default=0, help="validation interval in steps (0: about 6 per 64 px run, none above)"
    )
    ap.add_argument("--test-views", type=int, default=DEFAULT_TEST_VIEWS)
    ap.add_argument("--mesh-res", type=int, default=192, help="eval mesh --res (the mesh extraction)")
    ap.add_argument(
        "--mesh-method", default="mc", choices=("mc", "tsdf"), help="eval mesh --method (tsdf: minutes a run)"
    )
    ap.add_argument("--n-points", type=int, default=100_000, help="eval geometry --n-points")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default=str(BENCH / "results" / "matrix"))
    ap.add_argument("--resume", action="store_true", help="reuse the runs whose file is in OUT/cells/")
    ap.add_argument("--dry-run", action="store_true", help="print the design and the estimate, run nothing")
    ap.add_argument("--force", action="store_true", help=f"run a design estimated over {BUDGET_MIN:g} min")
    return ap.parse_args(argv)


def plan(args) -> tuple[list[Cell], dict[str, str], dict]:
    """The cells, the configurations and the estimate of the command line."""
    scenes = [s for s in args.scenes.split(",") if s] or None
    for s in scenes or []:
        if s not in SCENES:
            raise SystemExit(f"--scenes: unknown scene {s!r}; choose from {', '.join(SCENES)}")
    cells = parse_cells(args.cells) if args.cells else design(scenes, args.quick)
    configs = parse_configs(args.configs)
    return cells, configs, estimate(cells, len(configs), args.minutes, args.test_views)


def print_plan(cells: list[Cell], configs: dict[str, str], est: dict, args) -> None:
    for i, c in enumerate(cells, 1):
        print(f"  cell {i:2d}: {c.label()}")
    for name, flags in configs.items():
        print(f"  config {name}: nerf train {flags or '(no flags)'}")
    print(
        f"estimate: {est['total_min']:.0f} min ({len(cells)} cells x {len(configs)} configs x {args.minutes:g} min "
        f"training = {est['train_min']:.0f} min, evaluation and process starts {est['overhead_min']:.0f} min, "
        f"datagen {est['datagen_min']:.0f} min; budget {BUDGET_MIN:g} min)"
    )


def main(argv=None) -> int:
    args = parse_args(argv)
    cells, configs, est = plan(args)
    print_plan(cells, configs, est, args)
    if args.dry_run:
        return 0
    if est["total_min"] > BUDGET_MIN and not args.force:
        print(f"error: estimated {est['total_min']:.0f} min > {BUDGET_MIN:g} min; --force to run", file=sys.stderr)
        return 2
    out = Path(args.out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    results = []
    jobs = [(c, name, flags) for c in cells for name, flags in configs.items()]
    for i, (cell, name, flags) in enumerate(jobs, 1):
        results.append(cached_or_run(cell, name, flags, args, out))
        r = results[-1]
        print(
            f"[matrix] {i}/{len(jobs)} {cell.label()} {name}: {_fmt(r.get('psnr'), '.1f')} dB "
            f"F1 {_fmt(r.get('F@1%'), '.2f')} ({r['wall_s'] / 60:.1f} min)",
            file=sys.stderr,
            flush=True,
        )
    meta = run_meta("bench/bench_matrix.py", argv, args.threads, time.perf_counter() - t_all)
    write_results(out, results, meta, cells, est)
    return 0


def cached_or_run(cell: Cell, config: str, flags: str, args, out: Path) -> dict:
    """The record of one run: OUT/cells/'s file with --resume (same minutes and flags), else trained;
    a run that fails is a record with its ``error`` and no metrics."""
    path = out / "cells" / f"{cell.key}-{config}.json"
    if args.resume and path.is_file():
        rec = json.loads(path.read_text())
        if rec.get("minutes") == args.minutes and rec.get("flags") == flags:
            return rec
    t0 = time.perf_counter()
    try:
        rec = run_cell(cell, config, flags, args)
    except (RuntimeError, OSError, ValueError, KeyError) as e:  # one failed run does not end the matrix
        print(f"[matrix] {cell.label()} {config} failed: {e}", file=sys.stderr, flush=True)
        fail = {"cell": cell.key, "config": config, "flags": flags, "minutes": args.minutes, "error": str(e)}
        return {**asdict(cell), **fail, "wall_s": time.perf_counter() - t0}
    path.write_text(json.dumps(rec, indent=1))  # only finished runs: --resume runs a failed one again
    return rec


if __name__ == "__main__":
    sys.exit(main())
