"""``eval report``: the page of a tiny run with every piece, of a run with none, bad input, the
mesh decimation and the frustums; and, in headless Chromium (marker ``browser``), that the page
loads from ``file://`` with no console error and no network request, that every image loads and
that the 3D canvas is not blank.

The tiny run is ``report_run`` of ``conftest.py`` (20 steps on the 32x32 sphere, then ``eval psnr``,
``eval mesh``, ``eval geometry`` and a 4-frame spiral), shared with ``test_nerf_view.py``.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from _badinput_util import assert_user_error, diff_snapshots, run_cli, run_main, snapshot
from _browser_util import chrome, console_errors, needs_browser, png_stats, requested_urls, wait_for

from eval.cli import main as eval_main
from eval.report import decimate_vertex_clustering, frustum_segments, numeric_keys


@pytest.fixture(scope="session")
def report_page(report_run) -> Path:
    assert eval_main(["report", "--run", str(report_run), "--max-faces", "3000", "--progress", "false"]) == 0
    return report_run / "report.html"


@pytest.fixture(scope="session")
def bare_run(report_run, tmp_path_factory) -> Path:
    """A run with a config and training metrics only: no eval, no mesh, no spiral, no checkpoint."""
    bare = tmp_path_factory.mktemp("bare") / "run"
    bare.mkdir()
    for name in ("config.json", "metrics.jsonl"):
        shutil.copy(report_run / name, bare / name)
    return bare


def _scene_data(html: str) -> dict:
    m = re.search(r'<script type="application/json" id="scene-data">(.*?)</script>', html, re.DOTALL)
    assert m, "no scene data"
    return json.loads(m.group(1))


# ----------------------------------------------------------------------------- the page


def test_report_has_every_piece(report_run, report_page):
    html = report_page.read_text()
    assert "missing:" not in html, re.findall(r'data-missing="([^"]*)"', html)
    views = json.loads((report_run / "eval_test" / "metrics.json").read_text())["views"]
    # every numeric key of the per-view entries is a column, whatever eval psnr writes
    for k in numeric_keys(views):
        assert f'data-key="{numeric_keys(views).index(k) + 1}">{k}</th>' in html, k
    assert html.count('class="view"') == len(views)
    assert 'alt="spiral render" src="data:image/gif;base64,' in html
    assert 'alt="geometry.png" src="data:image/png;base64,' in html
    assert 'alt="training curves" src="data:image/png;base64,' in html
    geo = json.loads((report_run / "geometry.json").read_text())
    from eval.report.sections import _fmt

    assert _fmt(geo["fscore"]) in html  # the page's number format (small values in e-notation)
    scene = _scene_data(html)
    assert 0 < scene["mesh"]["n_faces"] <= 3000 < scene["mesh"]["n_faces_file"]
    assert scene["mesh"]["colors"] is not None
    assert scene["cameras"]["n"] == scene["cameras"]["n_total"] == 24
    # self-contained: nothing is loaded from anywhere (no http(s), protocol-relative or file URL)
    assert not re.findall(r"""(?:src|href)\s*=\s*["']?(?:https?:|//|file:)""", html)
    assert '<link rel="icon" href="data:,">' in html
    assert not list(report_run.glob(".report.html.tmp*"))


def test_report_of_a_bare_run_lists_the_commands(bare_run):
    out = bare_run / "report.html"
    p = run_cli("eval", "report", "--run", bare_run)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().startswith(f"wrote {out}")
    html = out.read_text()
    missing = re.findall(r'data-missing="([^"]*)"', html)
    assert len(missing) == 5, missing  # checkpoint, eval, spiral, geometry, mesh
    r = str(bare_run)
    for cmd in (
        f"python -m eval psnr --run {r} --split test",
        f"python -m nerf render --run {r} --path spiral --out {r}/spiral",
        f"python -m eval geometry --run {r}",
        f"python -m eval mesh --run {r} --out {r}/mesh.ply",
        "python -m nerf train --data",
    ):
        assert cmd in html, cmd
    assert 'alt="training curves"' in html  # what the run has is still shown
    assert _scene_data(html)["mesh"] is None  # the cameras alone are drawn


def test_report_tolerates_a_truncated_last_metrics_line(bare_run, tmp_path):
    run = shutil.copytree(bare_run, tmp_path / "run")
    with open(run / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 99, "los')  # training is still writing
    assert eval_main(["report", "--run", str(run), "--progress", "false"]) == 0


def _plain(tmp):
    (tmp / "plain").mkdir()
    (tmp / "plain" / "notes.txt").write_text("not a run")
    return tmp / "plain", ["config.json", "not a run directory"]


def _missing_dir(tmp):
    return tmp / "no_such_run", ["no_such_run", "run directory does not exist"]


def _bad_eval_json(tmp):
    (tmp / "src" / "eval_test" / "metrics.json").write_text("{")
    return tmp / "src", ["eval_test/metrics.json", "not valid JSON"]


def _bad_metrics_line(tmp):
    (tmp / "src" / "metrics.jsonl").write_text('{"step": 1}\nnot json\n{"step": 2}\n')
    return tmp / "src", ["metrics.jsonl", "line 2", "not valid JSON"]


def _bad_mesh(tmp):
    (tmp / "src" / "mesh.ply").write_bytes(b"\x00\x01garbage" * 20)
    return tmp / "src", ["mesh.ply", "cannot"]


@pytest.mark.parametrize(
    "case", [_plain, _missing_dir, _bad_eval_json, _bad_metrics_line, _bad_mesh], ids=lambda f: f.__name__.strip("_")
)
def test_report_bad_input_fails_cleanly(case, report_run, tmp_path):
    """One ``error:`` line naming the path, exit 2, nothing written (same contract as
    ``test_bad_input.py``)."""
    shutil.copytree(report_run, tmp_path / "src", ignore=shutil.ignore_patterns("checkpoints", "report.html"))
    run, needles = case(tmp_path)
    before = snapshot(tmp_path)
    proc = run_main("eval", "report", "--run", run)
    assert_user_error(proc, *needles)
    assert not diff_snapshots(before, snapshot(tmp_path))


# ----------------------------------------------------------------------------- pieces


def test_decimation_caps_faces_and_keeps_the_surface():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces, radius 1
    col = np.tile(np.array([[10, 200, 30]], np.uint8), (len(m.vertices), 1))
    col[m.vertices[:, 2] > 0] = (250, 0, 0)
    v, f, c = decimate_vertex_clustering(m.vertices, m.faces, col, 2000)
    assert 500 < len(f) <= 2000
    assert f.min() >= 0 and f.max() < len(v) and len(c) == len(v)
    r = np.linalg.norm(v, axis=1)
    assert np.all(np.abs(r - 1) < 0.05), (r.min(), r.max())  # cluster means stay near the sphere
    assert np.all(c[:, 2] <= 30)  # colours are means of the originals
    assert len(np.unique(np.sort(f, 1), axis=0)) == len(f)  # no duplicate faces
    _, f2, c2 = decimate_vertex_clustering(m.vertices, m.faces, col, 10**6)
    assert len(f2) == len(m.faces) and c2 is col  # under the cap: unchanged


def test_frustum_of_an_identity_camera():
    seg = frustum_segments(np.eye(4)[None], [50.0], [50.0], [16.0], [8.0], 32, 16, depth=2.0)
    assert seg.shape == (1, 8, 2, 3)
    np.testing.assert_allclose(seg[0, :4, 0], 0)  # apex at the camera centre
    corners = seg[0, :4, 1]
    np.testing.assert_allclose(corners[:, 2], -2.0)  # looking down -z (OpenGL)
    np.testing.assert_allclose(np.abs(corners[:, 0]), 16 / 50 * 2)
    np.testing.assert_allclose(corners[0, 1], 8 / 50 * 2)  # pixel row 0 is the top (+y)


def test_numeric_keys_are_generic():
    rows = [{"name": "a", "psnr": 1.0, "new_metric": 3, "flag": True}, {"name": "b", "psnr": None}]
    assert numeric_keys(rows) == ["psnr", "new_metric"]


# ----------------------------------------------------------------------------- in a browser


def _check_page(driver, page: Path, expect_canvas: bool) -> dict:
    driver.get(page.resolve().as_uri())
    if expect_canvas:
        ready = wait_for(
            lambda: driver.execute_script(
                "var c = document.getElementById('view3d-canvas'); return c && c.getAttribute('data-ready');"
            ),
            timeout=60,
        )
        status = driver.find_element("id", "view3d-status").text
        assert ready, f"3D view not ready: {status}"
    imgs = driver.execute_script("return Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth]);")
    assert imgs and all(ok and w > 0 for _, ok, w in imgs), imgs
    errors = console_errors(driver)
    assert not errors, errors
    urls = requested_urls(driver)
    res = driver.execute_script("return performance.getEntriesByType('resource').map(e => e.name);")
    for u in urls + res:
        assert u.split(":", 1)[0] in ("file", "data", "blob"), f"network request: {u[:200]}"
    return {"images": imgs, "urls": urls}


@needs_browser
def test_report_in_chromium(report_page, tmp_path):
    t0 = time.monotonic()
    with chrome() as d:
        _check_page(d, report_page, expect_canvas=True)
        canvas = d.find_element("id", "view3d-canvas")
        before = canvas.screenshot_as_png
        (tmp_path / "canvas.png").write_bytes(before)
        size, std, n_colors = png_stats(before)
        assert size[0] >= 400 and std > 8 and n_colors > 50, (size, std, n_colors)
        # the views table is sorted worst PSNR first, and a click on the header flips it
        col = d.execute_script(
            "var t = document.querySelector('table.views'); var ths = t.tHead.rows[0].cells;"
            "for (var i = 0; i < ths.length; i++) if (ths[i].textContent.trim().startsWith('psnr')"
            " && ths[i].textContent.trim().length <= 6) return i; return -1;"
        )
        assert col > 0

        def psnrs():
            return d.execute_script(
                f"return Array.from(document.querySelector('table.views').tBodies[0].rows)"
                f".map(r => parseFloat(r.cells[{col}].getAttribute('data-value')));"
            )

        assert psnrs() == sorted(psnrs())
        d.find_elements("css selector", "table.views th")[col].click()
        assert psnrs() == sorted(psnrs(), reverse=True)
        # orbit with the mouse: the canvas changes
        from selenium.webdriver import ActionChains

        ActionChains(d).move_to_element(canvas).click_and_hold().move_by_offset(120, 40).release().perform()
        after = canvas.screenshot_as_png
        assert after != before
    print(
        f"report in chromium: canvas {size[0]}x{size[1]} px, std {std:.1f}, "
        f"{n_colors} colours, {time.monotonic() - t0:.1f} s"
    )


@needs_browser
def test_bare_report_in_chromium(bare_run):
    assert eval_main(["report", "--run", str(bare_run), "--progress", "false"]) == 0
    with chrome() as d:
        _check_page(d, bare_run / "report.html", expect_canvas=True)
        missing = d.find_elements("css selector", ".missing")
        assert len(missing) == 5 and all(m.is_displayed() for m in missing)
