"""``nerf view``: a live viewer of a run (or of a dataset alone) in the browser, on viser.

The scene (world frame of the dataset):

* the training cameras as frustums showing their images;
* the ground-truth mesh of the dataset and the run's extracted mesh (``RUN/mesh.ply``, vertex
  colours), each behind a toggle;
* the occupancy grid as points: the centres of the cells of ``model.occupancy.binary``;
* a render of the model from the browser's current camera, shown as the scene's background
  (``nerf.render.render_image``): at ``preview_res`` while the camera moves, then once at
  ``render_res`` when it has been still for ``still_after`` seconds, as nerfstudio's viewer does.

viser is an optional dependency (``pip install -e ".[viewer]"``); without it the command is one
``error:`` line saying so. The server listens on ``host`` (127.0.0.1 unless told otherwise);
``port`` 0 takes a free port. Ctrl-C (SIGINT) or ``stop`` (a ``threading.Event``) stops it.

Camera conventions: datasets store OpenGL camera-to-world matrices (x right, y up, looking down
-z); viser's cameras are OpenCV (x right, y down, looking down +z): the two differ by
``diag(1, -1, -1)`` on the right of the rotation.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nerfkit.config import config_field
from nerfkit.errors import UserError
from nerfkit.image import background_rgb, composite
from nerfkit.mesh import load_mesh

log = logging.getLogger("nerf.view")

GL_TO_CV = np.diag([1.0, -1.0, -1.0])
"""Right-multiplying a camera rotation by this switches OpenGL and OpenCV camera axes."""


@dataclass
class ViewConfig:
    """``nerf view``: a live browser viewer of a run (or of a dataset with --data alone)."""

    run: str = config_field("", "run directory (its dataset is shown too)")
    data: str = config_field("", "dataset directory; default: the run's dataset")
    host: str = config_field("127.0.0.1", "address to listen on (loopback only by default)")
    port: int = config_field(8080, "port to listen on (0: any free port; a busy port takes the next one)")
    device: str = config_field("auto", "device for the renders", choices=["auto", "cpu", "cuda"])
    render_res: int = config_field(256, "longest side (pixels) of the render once the camera is still")
    preview_res: int = config_field(64, "longest side (pixels) of the render while the camera moves")
    still_after: float = config_field(0.3, "seconds without camera motion before the full render")
    max_cameras: int = config_field(200, "training cameras shown at most (evenly subsampled)")
    thumb: int = config_field(96, "longest side (pixels) of the images on the frustums")
    occ_points: int = config_field(100_000, "occupied cells shown at most (evenly subsampled)")


def c2w_gl_to_wxyz_position(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL camera-to-world (4, 4) -> viser's (OpenCV) quaternion ``wxyz (4,)`` and ``position (3,)``."""
    import viser.transforms as tf

    c2w = np.asarray(c2w, np.float64)
    return tf.SO3.from_matrix(c2w[:3, :3] @ GL_TO_CV).wxyz, c2w[:3, 3].copy()


def camera_to_c2w_gl(wxyz, position) -> np.ndarray:
    """viser (OpenCV) camera pose -> OpenGL camera-to-world (4, 4) float32."""
    import viser.transforms as tf

    m = np.eye(4)
    m[:3, :3] = tf.SO3(np.asarray(wxyz, np.float64)).as_matrix() @ GL_TO_CV
    m[:3, 3] = np.asarray(position, np.float64)
    return m.astype(np.float32)


def pinhole_for(fov_y: float, aspect: float, longest: int) -> tuple[int, int, tuple[float, float, float, float]]:
    """Image size and intrinsics ``(fx, fy, cx, cy)`` of a camera with vertical FOV ``fov_y``
    (radians) and ``aspect`` = width / height whose longest side is ``longest`` pixels."""
    if aspect >= 1:
        w, h = longest, max(1, round(longest / aspect))
    else:
        w, h = max(1, round(longest * aspect)), longest
    fy = 0.5 * h / math.tan(0.5 * fov_y)
    return w, h, (fy, fy, 0.5 * w, 0.5 * h)


def _thumb(rgba: np.ndarray, longest: int) -> np.ndarray:
    """(h, w, 4) float RGBA -> (h', w', 3) uint8 on white, longest side ``longest``."""
    from PIL import Image

    rgb = composite(rgba, background_rgb("white"))
    im = Image.fromarray(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    s = longest / max(im.size)
    if s < 1:
        im = im.resize((max(1, round(im.size[0] * s)), max(1, round(im.size[1] * s))), Image.Resampling.BILINEAR)
    return np.asarray(im)


class _Renderer:
    """Renders the model from each connected client's camera (one thread for all clients)."""

    def __init__(self, server, run, cfg: ViewConfig, enabled):
        self.server, self.run, self.cfg, self.enabled = server, run, cfg, enabled
        self.state: dict[int, dict] = {}
        self.stop = threading.Event()
        self.n_renders = 0
        self.thread = threading.Thread(target=self._loop, name="nerf-view-render", daemon=True)

    def _pose(self, client):
        cam = client.camera
        return (tuple(np.round(cam.wxyz, 6)), tuple(np.round(cam.position, 6)), round(cam.fov, 6), round(cam.aspect, 4))

    def _render(self, client, res: int, preview: bool) -> None:
        import torch

        from nerf.render import render_image

        cam = client.camera
        w, h, K = pinhole_for(float(cam.fov), float(cam.aspect), res)
        c2w = torch.from_numpy(camera_to_c2w_gl(cam.wxyz, cam.position)).to(self.run.model.aabb.device)
        t0 = time.perf_counter()
        options = self.run.config.render
        if preview:  # while the camera moves: the training's fine samples, for speed
            options = dataclasses.replace(options, n_fine_test=0)
        out = render_image(self.run.model, c2w, K, w, h, options, self.run.eval_background)
        rgb = (out.rgb.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        client.scene.set_background_image(rgb, format="jpeg", jpeg_quality=90)
        self.n_renders += 1
        log.info("client %d: rendered %dx%d in %.2f s", client.client_id, w, h, time.perf_counter() - t0)

    def _loop(self) -> None:
        while not self.stop.is_set():
            busy = False
            for cid, client in list(self.server.get_clients().items()):
                try:
                    if not self.enabled():
                        if self.state.pop(cid, None) is not None:
                            client.scene.set_background_image(None)
                        continue
                    if float(client.camera.fov) <= 0 or float(client.camera.aspect) <= 0:
                        continue  # the client has not sent its camera yet
                    pose, now = self._pose(client), time.monotonic()
                    st = self.state.setdefault(cid, {"pose": None, "moved": now, "full": False})
                    if pose != st["pose"]:
                        moving = st["pose"] is not None
                        st.update(pose=pose, moved=now, full=False)
                        if moving:  # a preview while it moves; the first view waits to be still
                            self._render(client, self.cfg.preview_res, preview=True)
                            busy = True
                    elif not st["full"] and now - st["moved"] >= self.cfg.still_after:
                        self._render(client, self.cfg.render_res, preview=False)
                        st["full"] = True
                        busy = True
                except Exception as e:  # noqa: BLE001 - a client that went away mid-render
                    log.debug("client %d: %s", cid, e)
            for cid in set(self.state) - set(self.server.get_clients()):
                self.state.pop(cid, None)
            if not busy:
                self.stop.wait(0.03)


def _check(cfg: ViewConfig) -> None:
    if not cfg.run and not cfg.data:
        raise UserError("give --run RUN or --data DIR")
    for name in ("render_res", "preview_res", "thumb"):
        if getattr(cfg, name) < 1:
            raise UserError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(cfg, name)}")
    if not 0 <= cfg.port <= 65535:
        raise UserError(f"--port: must be in 0..65535, got {cfg.port}")


def _load(cfg: ViewConfig):
    """The run (or None), its (or --data's) training frames, the dataset, the two meshes."""
    from datagen.dataset import load_dataset

    run = None
    if cfg.run:
        from nerf.train import resolve_device
        from nerf.train.checkpoint import load_run_checked

        run = load_run_checked(cfg.run, "--run", resolve_device(cfg.device))
    data_dir = Path(cfg.data) if cfg.data or run is None else Path(run.data_dir)
    ds = run.dataset(data_dir=data_dir) if run else load_dataset(data_dir, ("train",), False)
    mesh_path = Path(cfg.run) / "mesh.ply" if cfg.run else None
    pred_mesh = load_mesh(mesh_path) if mesh_path is not None and mesh_path.is_file() else None
    gt_mesh = load_mesh(ds.mesh_path) if ds.mesh_path is not None else None
    return run, ds, pred_mesh, gt_mesh


def _place_initial_camera(server, fr, aabb) -> float:
    """Look at the scene from behind the first training camera; returns the median camera
    distance to the scene centre (the scale of the frustums)."""
    up = fr.c2w[:, :3, 1].mean(0).astype(np.float64)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-3 else np.array([0.0, 0.0, 1.0])
    server.scene.set_up_direction(up)
    centre = np.asarray(aabb, np.float64).mean(0)
    # behind the first training camera, so that its frustum does not fill the view
    eye = centre + 1.6 * (fr.c2w[0, :3, 3].astype(np.float64) - centre)
    server.initial_camera.position = tuple(eye)
    server.initial_camera.look_at = tuple(centre)
    server.initial_camera.up = tuple(up)
    return float(np.median(np.linalg.norm(fr.c2w[:, :3, 3] - centre, axis=1)))


def _add_cameras(server, fr, cfg: ViewConfig, dist: float) -> list:
    """A frustum with a thumbnail per training camera (at most ``cfg.max_cameras``, spread)."""
    idx = np.arange(fr.n)
    if fr.n > cfg.max_cameras:
        idx = np.unique(np.linspace(0, fr.n - 1, max(cfg.max_cameras, 1)).round().astype(int))
    cams = []
    for i in idx:
        wxyz, pos = c2w_gl_to_wxyz_position(fr.c2w[i])
        fov = 2 * math.atan(0.5 * fr.height / float(fr.fy[i]))
        cams.append(
            server.scene.add_camera_frustum(
                f"/cameras/{i:04d}",
                fov=fov,
                aspect=fr.width / fr.height,
                scale=0.08 * dist,
                thickness=0.003 * dist,
                color=(200, 40, 40),
                image=_thumb(fr.images[i], cfg.thumb),
                wxyz=wxyz,
                position=pos,
            )
        )
    return cams


def _add_scene_layers(server, run, cfg: ViewConfig, gt_mesh, pred_mesh) -> dict[str, list]:
    """The meshes and the occupancy grid, each a toggle of the "Show" panel."""
    handles: dict[str, list] = {}
    if gt_mesh is not None:
        verts, faces = np.asarray(gt_mesh.vertices, np.float32), np.asarray(gt_mesh.faces, np.uint32)
        handles["ground-truth mesh"] = [
            server.scene.add_mesh_simple("/gt_mesh", verts, faces, color=(180, 180, 200), opacity=None, visible=False)
        ]
    if pred_mesh is not None:
        # hidden at first where the NeRF render is shown behind it
        handles["extracted mesh (mesh.ply)"] = [server.scene.add_mesh_trimesh("/mesh", pred_mesh, visible=run is None)]
    if run is not None and getattr(run.model, "occupancy", None) is not None:
        occ = run.model.occupancy
        pts = occ.cell_centres()[occ.binary].cpu().numpy()
        if len(pts) > cfg.occ_points:
            pts = pts[np.linspace(0, len(pts) - 1, cfg.occ_points).round().astype(int)]
        handles["occupancy grid"] = [
            server.scene.add_point_cloud(
                "/occupancy",
                pts.astype(np.float32),
                colors=(40, 120, 220),
                point_size=float(occ.cell_size.amax()) * 0.5,
                visible=False,
            )
        ]
    return handles


def _add_toggles(server, handles: dict[str, list], run):
    """One checkbox per layer, and the NeRF-render checkbox (returned)."""
    with server.gui.add_folder("Show"):
        for label, hs in handles.items():
            box = server.gui.add_checkbox(label, initial_value=bool(hs[0].visible))

            def _toggle(event, hs=hs):
                for h in hs:
                    h.visible = event.target.value

            box.on_update(_toggle)
        return server.gui.add_checkbox("NeRF render", initial_value=run is not None, disabled=run is None)


def view(cfg: ViewConfig, stop: threading.Event | None = None, ready=None) -> int:
    """Serve the viewer until Ctrl-C or ``stop`` is set; returns the number of renders made.

    ``ready(url)`` is called once the server listens (the CLI prints the URL there).
    """
    _check(cfg)
    try:
        import viser
    except ImportError:
        raise UserError('nerf view needs viser: pip install -e ".[viewer]" (or: pip install viser)') from None
    run, ds, pred_mesh, gt_mesh = _load(cfg)
    fr = ds.splits["train"]
    server = viser.ViserServer(host=cfg.host, port=cfg.port, verbose=False)
    renderer = None
    try:
        dist = _place_initial_camera(server, fr, ds.aabb)
        handles = {"cameras": _add_cameras(server, fr, cfg, dist)}
        handles.update(_add_scene_layers(server, run, cfg, gt_mesh, pred_mesh))
        render_box = _add_toggles(server, handles, run)

        @server.on_client_connect
        def _(client) -> None:
            log.info("client %d connected", client.client_id)

        if run is not None:
            renderer = _Renderer(server, run, cfg, lambda: bool(render_box.value))
            renderer.thread.start()
        if ready is not None:
            ready(f"http://{cfg.host}:{server.get_port()}")
        stop = stop or threading.Event()
        restore = _stop_on_signals(stop)
        try:
            while not stop.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            restore()
    finally:
        if renderer is not None:
            renderer.stop.set()
            # a render in flight ends within a frame; a send to a client that went away can block,
            # and the thread is a daemon: Ctrl-C must not wait on it
            renderer.thread.join(timeout=5)
        _stop_server(server)
    return renderer.n_renders if renderer is not None else 0


def _stop_on_signals(stop: threading.Event):
    """SIGINT and SIGTERM set ``stop`` (from the main thread only). Installed explicitly: a process
    started in the background of a script, or by a parent that ignores SIGINT, inherits SIGINT
    ignored, and Python then never raises KeyboardInterrupt. Returns a function restoring the
    previous handlers."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def _stop_server(server, timeout: float = 10.0) -> None:
    """``server.stop()``, bounded: viser's shutdown can wait on a websocket that a closed browser
    left half-open, so it runs in a daemon thread and Ctrl-C returns after ``timeout`` at most."""
    t = threading.Thread(target=server.stop, name="nerf-view-stop", daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        log.warning("viser server did not stop within %.0f s; leaving it to the exit", timeout)
