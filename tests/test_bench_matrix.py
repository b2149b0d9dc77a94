"""bench/bench_matrix.py: the design's properties, the estimate, the summary and its target marks
on hand-made records, ``--dry-run`` through the command line, and (stress) one tiny cell end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import bench_matrix as bm  # noqa: E402


def test_every_size_and_view_count_appears_each_size_with_several_view_counts_and_both_backgrounds():
    cells = bm.design()
    assert len(cells) == 2 * len(bm.DESIGN_SCENES) == 24
    assert {c.size for c in cells} == set(bm.SIZES)
    assert {c.views for c in cells} == set(bm.VIEWS)
    for size in bm.SIZES:
        at = [c for c in cells if c.size == size]
        assert len({c.views for c in at}) > 1, size
        assert {c.background for c in at} == set(bm.BACKGROUNDS), size
    assert len(set(cells)) == len(cells)


def test_each_scene_has_two_sizes_and_two_view_counts():
    cells = bm.design(list(bm.SCENES))
    for scene in bm.SCENES:
        mine = [c for c in cells if c.scene == scene]
        assert len(mine) == 2
        assert len({c.size for c in mine}) == 2 and len({c.views for c in mine}) == 2, mine


def test_the_design_is_deterministic_and_a_scene_filter_keeps_its_cells():
    assert bm.design() == bm.design()
    full = bm.design()
    assert bm.design(["teapot", "cup"]) == [c for c in full if c.scene in ("cup", "teapot")]
    # the material scenes are run only where named, with the cells the rule gives scenes 12 and 13
    assert not {"glossy", "glass", "open-box"} & {c.scene for c in full}
    assert bm.design(["glass", "glossy"]) == [*bm.scene_cells(12, "glossy"), *bm.scene_cells(13, "glass")]


def test_quick_is_a_subset_with_a_concave_scene_at_128_px_and_a_64_px_cell_within_its_estimate():
    quick, full = bm.design(quick=True), bm.design()
    assert set(quick) <= set(full) and len(quick) == 2
    assert any(c.scene in ("cup", "dent") and c.size == 128 for c in quick)
    assert any(c.size == 64 for c in quick)
    est = bm.estimate(quick, len(bm.CONFIGS), bm.DEFAULT_MINUTES, 10)
    assert est["total_min"] <= 12
    assert est["total_min"] >= est["train_min"] == len(quick) * len(bm.CONFIGS) * bm.DEFAULT_MINUTES


def test_the_full_estimate_fits_the_budget_at_the_default_minutes_and_more_minutes_do_not():
    full = bm.design()
    est = bm.estimate(full, len(bm.CONFIGS), bm.DEFAULT_MINUTES, bm.DEFAULT_TEST_VIEWS)
    assert est["total_min"] <= bm.BUDGET_MIN
    assert est["train_min"] == len(full) * 2 * bm.DEFAULT_MINUTES
    assert bm.estimate(full, len(bm.CONFIGS), 3.0, bm.DEFAULT_TEST_VIEWS)["total_min"] > bm.BUDGET_MIN


def test_configs_are_the_default_and_the_grid_plus_those_given():
    assert bm.parse_configs("") == {"default": "", "grid": "--field grid"}
    got = bm.parse_configs("small=--res-density 96; big=--res-density 192 --rays 8192")
    assert got["small"] == "--res-density 96" and got["big"] == "--res-density 192 --rays 8192"
    with pytest.raises(SystemExit):
        bm.parse_configs("no-equals-sign")


def test_a_configs_data_placeholder_is_each_cells_dataset_and_other_flags_pass_unchanged(tmp_path):
    a, b = tmp_path / "cup-128-100-white", tmp_path / "dent-96-30-black"
    oracle = bm.parse_configs("oracle=--init-mesh {data}/mesh.ply")["oracle"]
    assert bm.cell_flags(oracle, a) == f"--init-mesh {a}/mesh.ply"
    assert bm.cell_flags(oracle, b) == f"--init-mesh {b}/mesh.ply"
    assert bm.cell_flags("--field grid --rays 4096", a) == "--field grid --rays 4096"


def _rec(scene, size, config, **kw) -> dict:
    base = dict(scene=scene, size=size, views=60, background="white", config=config, flags="", field="sdf")
    base |= dict(steps=100, steps_per_s=10.0, minutes=1.0, val_best=30.0, val_last=30.0)
    base |= dict(psnr=30.0, ssim=0.95, depth_pct=0.3, depth_median_pct=0.3, evals_per_ray=8.0)
    base |= {"F@0.5%": 0.9, "F@1%": 0.97, "cell": f"{scene}-{size}px-60v-white", "wall_s": 60.0}
    return base | kw


def _results() -> list[dict]:
    return bm.with_targets(
        [
            _rec("cup", 128, "default", psnr=29.0, **{"F@1%": 0.80}, depth_pct=4.0),  # misses 3 targets
            _rec("cup", 128, "grid", psnr=30.0),
            _rec("teapot", 64, "default", psnr=33.0, val_best=35.0, val_last=33.8, evals_per_ray=12.0),
            _rec("teapot", 64, "grid", psnr=33.2, val_best=33.4, val_last=33.3),
            _rec("spot", 96, "default", psnr=38.0),
            _rec("spot", 96, "grid", psnr=37.0),
        ]
    )


def test_targets_mark_a_miss_and_not_a_pass():
    by = {(r["scene"], r["config"]): r["targets"] for r in _results()}
    cup = by[("cup", "default")]
    assert cup["F@1%>=0.95"] is False and cup["depth<=0.5%"] is False and cup["PSNR>=grid-0.5"] is False
    assert cup["best-last<=0.3"] is None and cup["evals/ray<=10"] is True  # 128 px: no best-last target
    tea = by[("teapot", "default")]
    assert tea["best-last<=0.3"] is False and tea["evals/ray<=10"] is False
    assert tea["F@1%>=0.95"] is None and tea["PSNR>=grid-0.5"] is True  # 64 px: no geometry target; 0.2 dB
    assert by[("teapot", "grid")]["best-last<=0.3"] is True
    assert all(v in (True, None) for v in by[("spot", "default")].values())


def test_the_64px_target_reads_the_test_curve_where_there_is_one():
    """The validation view falls, the test views do not: the test curve decides (a record from
    before the test curve: the validation view's)."""
    rises = _rec("teapot", 64, "default", val_best=35.0, val_last=33.8, test_best=34.0, test_last=34.0)
    falls = _rec("dent", 64, "default", val_best=35.0, val_last=35.0, test_best=36.0, test_last=35.5)
    res = bm.with_targets([rises, falls, _rec("teapot", 64, "grid"), _rec("dent", 64, "grid")])
    by = {(r["scene"], r["config"]): r for r in res}
    assert by[("teapot", "default")]["targets"]["best-last<=0.3"] is True
    assert by[("dent", "default")]["targets"]["best-last<=0.3"] is False
    rows = bm.table(res).splitlines()[2:]
    tea = next(r for r in rows if r.startswith("| teapot 64px") and "| default |" in r)
    dent = next(r for r in rows if r.startswith("| dent 64px") and "| default |" in r)
    assert "34.00 / 34.00 | 35.00 / 33.80 |" in tea  # the validation view's fall is shown, not marked
    assert "36.00 / 35.50 ✗ | 35.00 / 35.00 |" in dent


def test_the_table_marks_the_missed_values_only():
    rows = bm.table(_results()).splitlines()[2:]
    cup = next(r for r in rows if r.startswith("| cup 128px") and "| default |" in r)
    assert "0.800 ✗" in cup and "4.00 ✗" in cup and "29.00 ✗" in cup
    spot = next(r for r in rows if r.startswith("| spot 96px") and "| default |" in r)
    assert "✗" not in spot
    tea = next(r for r in rows if r.startswith("| teapot 64px") and "| default |" in r)
    assert "33.80 ✗" in tea and "12.0 ✗" in tea and "33.00 ✗" not in tea


def test_summary_worst_and_median_and_targets_met():
    s = bm.summarize(_results())
    d = s["default"]
    assert d["cells"] == 3
    assert d["psnr"] == {"worst": 29.0, "median": 33.0}
    assert d["depth_pct"] == {"worst": 4.0, "median": 0.3}  # lower is better: the worst is the largest
    assert d["F@1%"] == {"worst": 0.80, "median": 0.97}
    assert d["evals_per_ray"]["worst"] == 12.0
    assert d["F@1%>=0.95"] == {"met": 1, "of": 2}  # cup and spot (>= 96 px)
    assert d["best-last<=0.3"] == {"met": 0, "of": 1}  # teapot (64 px)
    assert d["PSNR>=grid-0.5"] == {"met": 2, "of": 3}
    assert s["grid"]["PSNR>=grid-0.5"] == {"met": 3, "of": 3}
    lines = bm.summary_lines(s)
    assert len(lines) == 2 and lines[0].startswith("- **default** (3 cells)") and "F@1%>=0.95 1/2" in lines[0]


def test_a_failed_run_is_a_row_without_metrics_and_the_summary_skips_it():
    failed = {"scene": "cup", "size": 128, "views": 100, "background": "white", "cell": "cup-128px-100v-white"}
    failed |= {"config": "grid", "flags": "--field grid", "minutes": 1.0, "error": "exit -15", "wall_s": 9.0}
    results = bm.with_targets([_rec("cup", 128, "default", cell=failed["cell"], views=100), failed])
    assert results[0]["psnr_vs_grid"] is None and results[0]["targets"]["PSNR>=grid-0.5"] is None
    assert all(v is None for v in results[1]["targets"].values())
    assert "| cup 128px 100v white | grid | failed | - |" in bm.table(results)
    s = bm.summarize(results)
    assert s["grid"]["psnr"] == {"worst": None, "median": None} and s["default"]["psnr"]["worst"] == 30.0


def test_dry_run_prints_the_cells_and_the_estimate_and_runs_nothing(tmp_path):
    out = tmp_path / "matrix"
    p = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_matrix.py"), "--dry-run", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert p.returncode == 0, p.stderr
    for c in bm.design():
        assert c.label() in p.stdout
    assert "estimate:" in p.stdout and "config grid: nerf train --field grid" in p.stdout
    assert not out.exists()


def test_a_design_over_the_budget_is_refused_without_force(capsys):
    assert bm.main(["--minutes", "5", "--out", "/nonexistent/never-written"]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.stress
def test_one_tiny_cell_end_to_end(tmp_path):
    """One 64 px cell of the sphere with 20 views, 0.1 min of each configuration, small meshes."""
    out = tmp_path / "matrix"
    cmd = [sys.executable, str(ROOT / "bench" / "bench_matrix.py"), "--cells", "sphere:64:20:black"]
    cmd += ["--minutes", "0.1", "--threads", "1", "--test-views", "2", "--val-every", "3", "--mesh-res", "48"]
    cmd += ["--n-points", "5000", "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "[matrix] 2/2 sphere 64px 20v black grid:" in p.stderr
    doc = json.loads((out / "results.json").read_text())
    assert doc["meta"]["torch"] and doc["meta"]["command"].startswith("python bench/bench_matrix.py")
    recs = {r["config"]: r for r in doc["results"]}
    assert set(recs) == {"default", "grid"} and recs["grid"]["field"] == "grid"
    for r in recs.values():
        for k in ("psnr", "ssim", "depth_pct", "F@0.5%", "F@1%", "evals_per_ray", "steps_per_s", "val_best"):
            assert isinstance(r[k], float), (k, r[k])
        assert r["steps"] > 0 and len(r["val_psnr"]) >= 2 and set(r["targets"]) == set(bm.TARGETS)
        # the test curve: a point per checkpoint (every 3 steps), the last the final test score; the
        # scored checkpoints removed, the newest kept
        steps = [s for s, _ in r["test_curve"]]
        assert len(steps) >= 2 and steps == sorted(steps) and steps[-1] == r["steps"], steps
        assert r["test_curve"][-1][1] == pytest.approx(r["psnr"]) and r["test_last"] == pytest.approx(r["psnr"])
        assert [p.name for p in (Path(r["run"]) / "checkpoints").iterdir()] == [f"ckpt_{r['steps']:07d}.pt"]
    md = (out / "results.md").read_text()
    assert "sphere 64px 20v black" in md and "- **default** (1 cells)" in md and "- **grid** (1 cells)" in md
    assert (out / "matrix.png").stat().st_size > 0
