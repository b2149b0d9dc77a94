"""``nerf view``: camera conventions, the one-line error without viser, and, in headless Chromium
(marker ``browser``), a viewer of the tiny ``report_run`` of ``conftest.py`` that listens on
127.0.0.1 only, whose page connects, renders the model and shows the scene; SIGINT stops it.
"""

from __future__ import annotations

import math
import re
import signal
import sys
import threading
import time

import numpy as np
import pytest
from _badinput_util import popen_cli
from _browser_util import chrome, needs_browser, png_stats, wait_for

from nerfkit.errors import UserError


def test_camera_round_trip_and_axes():
    pytest.importorskip("viser")
    from nerf.view import c2w_gl_to_wxyz_position, camera_to_c2w_gl

    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = q, rng.normal(size=3)
    wxyz, pos = c2w_gl_to_wxyz_position(c2w)
    np.testing.assert_allclose(camera_to_c2w_gl(wxyz, pos), c2w, atol=1e-6)
    # viser (OpenCV) looks down its +z, which is the OpenGL camera's -z
    import viser.transforms as tf

    fwd_cv = tf.SO3(wxyz).as_matrix()[:, 2]
    np.testing.assert_allclose(fwd_cv, -c2w[:3, 2], atol=1e-6)


def test_pinhole_for():
    from nerf.view import pinhole_for

    w, h, (fx, fy, cx, cy) = pinhole_for(math.radians(90), 2.0, 64)
    assert (w, h) == (64, 32) and fx == fy == pytest.approx(16.0) and (cx, cy) == (32, 16)
    w, h, _ = pinhole_for(math.radians(60), 0.5, 64)
    assert (w, h) == (32, 64)


def test_without_viser_one_line_error(report_run, monkeypatch, capsys):
    from nerf.cli import main

    monkeypatch.setitem(sys.modules, "viser", None)  # import viser -> ImportError
    rc = main(["view", "--run", str(report_run), "--port", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and ".[viewer]" in err[0], err


def test_view_needs_run_or_data():
    from nerf.view import ViewConfig, view

    with pytest.raises(UserError, match="--run RUN or --data DIR"):
        view(ViewConfig())


def test_view_of_a_dataset_alone_starts_and_stops(report_run):
    pytest.importorskip("viser")
    from nerf.train.checkpoint import load_run
    from nerf.view import ViewConfig, view

    stop, urls = threading.Event(), []

    def ready(url):
        urls.append(url)
        stop.set()

    n = view(ViewConfig(data=str(load_run(report_run).data_dir), port=0), stop=stop, ready=ready)
    assert n == 0 and len(urls) == 1 and urls[0].startswith("http://127.0.0.1:")


def test_view_of_a_non_run_is_one_line_error(tmp_path):
    from _badinput_util import assert_user_error, diff_snapshots, run_cli, snapshot

    (tmp_path / "plain").mkdir()
    before = snapshot(tmp_path)
    assert_user_error(
        run_cli("nerf", "view", "--run", tmp_path / "plain", "--port", "0"), "plain/config.json", "not a run directory"
    )
    assert not diff_snapshots(before, snapshot(tmp_path))


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp*) listening on ``port``."""
    out = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(name) as fh:
                lines = fh.read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            addr, st = f[1], f[3]
            if st == "0A" and int(addr.rsplit(":", 1)[1], 16) == port:
                out.append(addr.rsplit(":", 1)[0])
    return out


@needs_browser
def test_viewer_in_chromium(report_run, tmp_path):
    pytest.importorskip("viser")
    t0 = time.monotonic()
    p = popen_cli(
        "nerf",
        "view",
        "--run",
        report_run,
        "--port",
        "0",
        "--device",
        "cpu",
        "--render-res",
        "48",
        "--preview-res",
        "16",
        "--still-after",
        "0.2",
    )
    err_lines: list[str] = []
    out_lines: list[str] = []
    threading.Thread(target=lambda: err_lines.extend(iter(p.stderr.readline, "")), daemon=True).start()
    threading.Thread(target=lambda: out_lines.extend(iter(p.stdout.readline, "")), daemon=True).start()
    try:
        line = wait_for(lambda: next((ln for ln in out_lines if ln.startswith("viewer: ")), None), 90)
        assert line, f"no URL printed\nstdout: {''.join(out_lines)}\nstderr: {''.join(err_lines)}"
        url = re.search(r"http://[\d.]+:\d+", line).group(0)
        port = int(url.rsplit(":", 1)[1])
        assert url.startswith("http://127.0.0.1:")
        assert _listening(port) == ["0100007F"], _listening(port)  # 127.0.0.1 only
        with chrome() as d:
            d.get(url)
            assert wait_for(lambda: "Connected" in d.find_element("tag name", "body").text, 60), d.find_element(
                "tag name", "body"
            ).text[:500]
            assert wait_for(lambda: any("connected" in ln for ln in err_lines), 30)
            rendered = wait_for(lambda: any("rendered 48x" in ln for ln in err_lines), 90)
            assert rendered, "".join(err_lines)
            time.sleep(1.0)  # let the background image reach the canvas
            canvas = max(d.find_elements("tag name", "canvas"), key=lambda c: c.size["width"] * c.size["height"])
            png = canvas.screenshot_as_png
            (tmp_path / "viewer.png").write_bytes(png)
            size, std, n_colors = png_stats(png)
            assert size[0] >= 400 and std > 8 and n_colors > 50, (size, std, n_colors)
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=30) == 0, "".join(err_lines)
        assert wait_for(lambda: any("viewer stopped" in ln for ln in out_lines), 5), out_lines
        assert "Traceback" not in "".join(err_lines), "".join(err_lines)
        print(
            f"viewer in chromium: canvas {size[0]}x{size[1]} px, std {std:.1f}, {n_colors} colours, "
            f"{time.monotonic() - t0:.1f} s"
        )
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_viewer_stops_on_a_signal_even_when_started_with_sigint_ignored(report_run, sig):
    """A process started in the background of a script (or by a parent that ignores SIGINT)
    inherits SIGINT ignored, and Python then never raises KeyboardInterrupt: the viewer installs
    its own handlers, so Ctrl-C (and SIGTERM) still stop it cleanly."""
    pytest.importorskip("viser")

    def ignore_sigint():
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    p = popen_cli("nerf", "view", "--run", report_run, "--port", "0", "--device", "cpu", preexec_fn=ignore_sigint)
    out_lines: list[str] = []
    threading.Thread(target=lambda: out_lines.extend(iter(p.stdout.readline, "")), daemon=True).start()
    try:
        assert wait_for(lambda: any(ln.startswith("viewer: ") for ln in out_lines), 90), out_lines
        p.send_signal(sig)
        assert p.wait(timeout=30) == 0
        assert wait_for(lambda: any("viewer stopped" in ln for ln in out_lines), 5), out_lines
    finally:
        if p.poll() is None:
            p.kill()
