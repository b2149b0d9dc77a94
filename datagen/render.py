"""Rasterise world-frame meshes with pyrender (OSMesa by default): RGBA, z-depth, normals.

One :class:`MeshRenderer` holds one ``pyrender.OffscreenRenderer`` and the scene, and renders
any number of views. Each view is rendered at ``supersample`` times the size and box-filtered:

* alpha = fraction of subsamples that hit a surface (depth > 0);
* RGB = mean colour over the covered subsamples only (straight, not premultiplied, alpha);
  pixels with no coverage get the background colour;
* depth = mean z-depth (distance along the camera's -z axis) over covered subsamples, 0 where
  nothing was hit;
* normal = mean world-frame unit normal over covered subsamples (facing the camera), renormalised;
* instance = the object id seen by the pixel-centre subsample (for even ``supersample`` the
  subsample just right of and below the centre), 0 for none: a flat, non-multisampled
  segmentation pass (pyrender's ``RenderFlags.SEG``) whose colours encode the ids exactly.

Lights are fixed in the world (not attached to the camera), so shading is consistent across views.

Materials (:func:`mesh_material`): diffuse (roughness 0.9, not metallic, opaque) unless a mesh
names its own in ``mesh.metadata["material"]`` (the ``glossy`` and ``glass`` presets, or
``make-scene --roughness / --metallic / --opacity``). A scene with a semi-transparent mesh is
rendered twice per view, on black and on white, and each subsample's alpha is read from the
difference (``C_white - C_black = 1 - alpha``; difference matting): alpha is then the light the
surfaces take away, not their coverage, and RGB the box-filtered premultiplied colour divided
by it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen import _gl
from datagen.dataset import BACKGROUNDS, OUTPUTS
from datagen.scene import NEUTRAL_GREY
from nerfkit.image import background_rgb

LIGHTS = ("default", "flat", "single")

# the material of a mesh that names none (``mesh.metadata["material"]``): diffuse and opaque,
# so that a surface has one colour from every view (what stereo carving and the colour grids
# assume)
DIFFUSE = {"roughness": 0.9, "metallic": 0.0, "opacity": 1.0}

# world-frame light directions (pointing from the light towards the scene) and intensities
_LIGHT_SETS = {
    "default": [((-0.5, -0.4, -1.0), 2.6), ((0.8, -0.5, -0.3), 1.3), ((-0.3, 0.9, 0.4), 0.8)],
    "single": [((-0.5, -0.4, -1.0), 3.0)],
    "flat": [],
}


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera in pixels; pixel (i, j) has its centre at (i + 0.5, j + 0.5)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB values in [0, 1] to linear (the renderer's shader works in linear and re-encodes)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _light_pose(direction) -> np.ndarray:
    """A pose whose -z axis points along ``direction`` (pyrender lights shine down their -z)."""
    from nerfkit.cameras import look_at_c2w

    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    return look_at_c2w(-d[None] * 10.0, (0.0, 0.0, 0.0))[0]


def material_problem(key: str, value: float) -> str | None:
    """What is wrong with ``value`` as the material's ``key`` (``roughness`` and ``metallic`` in
    [0, 1], ``opacity`` in (0, 1]), or None: the one range check of the flags, the scene file
    and :func:`mesh_material`."""
    if key == "opacity":
        return None if 0.0 < value <= 1.0 else f"must be in (0, 1], got {value}"
    return None if 0.0 <= value <= 1.0 else f"must be in [0, 1], got {value}"


def set_material(meshes: list, given: dict) -> None:
    """Set the keys of ``given`` over each mesh's own material (``mesh.metadata["material"]``);
    nothing where ``given`` is empty."""
    for m in meshes if given else ():
        m.metadata["material"] = {**(m.metadata.get("material") or {}), **given}


def mesh_material(mesh) -> dict:
    """The material ``mesh`` is rendered with: :data:`DIFFUSE`, updated by the keys of
    ``mesh.metadata["material"]`` (a value out of range, :func:`material_problem`, or an
    unknown key is a ``ValueError``)."""
    own = dict(getattr(mesh, "metadata", {}).get("material") or {})
    unknown = set(own) - set(DIFFUSE)
    if unknown:
        raise ValueError(f"material: unknown key(s) {sorted(unknown)}, expected {sorted(DIFFUSE)}")
    mat = {**DIFFUSE, **{k: float(v) for k, v in own.items()}}
    for name, value in mat.items():
        problem = material_problem(name, value)
        if problem:
            raise ValueError(f"material: {name} {problem}")
    return mat


def is_transparent(mesh) -> bool:
    """Whether ``mesh`` is rendered semi-transparent (:func:`mesh_material` opacity below 1)."""
    return mesh_material(mesh)["opacity"] < 1.0


def _primitive(mesh, for_normals: bool, smooth: bool = True):
    """A pyrender Primitive with a material that shows the mesh's texture or colours as intended.

    Textured meshes use their texture; vertex-coloured meshes their (linearised) vertex colours;
    meshes of one colour a base colour; meshes without colour a neutral grey; each with the
    roughness, metallic and opacity of :func:`mesh_material`. A semi-transparent mesh is blended
    (``BLEND``) and single-sided, so that only the faces towards the camera blend over what lies
    behind them (pyrender draws a mesh's faces in file order with depth writes on: both sides
    would blend in an order that depends on the file). With ``for_normals`` the colours are the
    world-frame vertex normals as (n + 1) / 2, opaque.
    """
    import pyrender

    # split vertices at sharp edges so vertex normals are right (slow for millions of faces:
    # ``smooth=False`` keeps the mesh's own vertex normals)
    m = mesh.smooth_shaded if smooth else mesh
    positions = np.asarray(m.vertices, np.float32)
    normals = np.asarray(m.vertex_normals, np.float32)
    indices = np.asarray(m.faces, np.uint32)
    kw = {"positions": positions, "normals": normals, "indices": indices}
    own = mesh_material(mesh)
    opacity = 1.0 if for_normals else own["opacity"]
    mat = {
        "metallicFactor": own["metallic"],
        "roughnessFactor": own["roughness"],
        "alphaMode": "OPAQUE" if opacity >= 1.0 else "BLEND",
        "doubleSided": opacity >= 1.0,
    }
    if for_normals:
        kw["color_0"] = np.concatenate([(normals + 1) / 2, np.ones((len(normals), 1))], 1)
        return pyrender.Primitive(
            **kw,
            material=pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], **mat),
        )
    vis = m.visual
    image = getattr(getattr(vis, "material", None), "image", None)
    if image is None and vis.kind == "texture":
        image = getattr(getattr(vis, "material", None), "baseColorTexture", None)
    if vis.kind == "texture" and image is not None and getattr(vis, "uv", None) is not None:
        img = np.asarray(image.convert("RGBA") if hasattr(image, "convert") else image)
        kw["texcoord_0"] = np.asarray(vis.uv, np.float32)
        factor = getattr(vis.material, "baseColorFactor", None)
        factor = np.ones(4) if factor is None else np.asarray(factor).ravel()[:4]
        if np.issubdtype(factor.dtype, np.integer):
            factor = factor / 255.0
        factor = [float(f) for f in factor]  # floats: pyrender divides integer colours by 255
        factor[3] *= opacity
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=factor,
            baseColorTexture=pyrender.Texture(source=img, source_channels="RGBA"),
            **mat,
        )
        return pyrender.Primitive(**kw, material=material)
    colors = _linear_colours(vis, len(positions))
    if np.allclose(colors, colors[:1]):
        material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[*colors[0].tolist(), opacity], **mat)
    else:
        kw["color_0"] = np.concatenate([colors, np.ones((len(colors), 1))], 1).astype(np.float32)
        material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, opacity], **mat)
    return pyrender.Primitive(**kw, material=material)


def _linear_colours(vis, n: int) -> np.ndarray:
    """(n, 3) linear RGB per vertex of an untextured mesh: its vertex or face colours, its
    material's diffuse colour, or the neutral grey."""
    colors = None
    if vis.kind in ("vertex", "face"):
        colors = np.asarray(vis.vertex_colors, np.float64)[:, :4] / 255.0
    elif vis.kind == "texture":  # a material without an image: its diffuse colour
        diffuse = getattr(vis.material, "diffuse", None)
        if diffuse is not None:
            colors = np.tile(np.asarray(diffuse, np.float64)[:4] / 255.0, (n, 1))
    if colors is None:
        colors = np.tile(np.asarray(NEUTRAL_GREY, np.float64) / 255.0, (n, 1))
    return srgb_to_linear(colors[:, :3])


def build_scene(meshes: list, lights: str, ambient: float, for_normals: bool = False, smooth: bool = True):
    """A pyrender Scene of world-frame ``meshes`` with world-fixed lights (see ``LIGHTS``).

    ``flat`` lighting is ambient 1 with no directional light, i.e. the unlit colours.
    ``smooth=False`` uses each mesh's vertex normals as they are (no split at sharp edges).
    """
    import pyrender

    if lights not in _LIGHT_SETS:
        raise ValueError(f"lights: expected one of {LIGHTS}, got {lights!r}")
    amb = 0.0 if for_normals else (1.0 if lights == "flat" else ambient)
    scene = pyrender.Scene(ambient_light=[amb] * 3, bg_color=[0.0, 0.0, 0.0, 0.0])
    for m in meshes:
        scene.add(pyrender.Mesh(primitives=[_primitive(m, for_normals, smooth)]))
    if not for_normals:
        for direction, intensity in _LIGHT_SETS[lights]:
            scene.add(
                pyrender.DirectionalLight(color=np.ones(3), intensity=intensity),
                pose=_light_pose(direction),
            )
    return scene


def _install_program_cache(gl_renderer) -> None:
    """Give the renderer a shader cache that actually hits under OSMesa.

    pyrender keys its shader programs on ``OpenGL.contextdata.getContext()``, which under OSMesa
    is a new ctypes pointer object on every call, so every frame recompiled (and leaked) every
    shader. One MeshRenderer owns one context, so the key without the context is unique.
    """
    from pyrender.shader_program import ShaderProgramCache

    class _Cache(ShaderProgramCache):
        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            key = (
                vertex_shader,
                fragment_shader,
                geometry_shader,
                tuple(sorted((defines or {}).items())),
            )
            prog = self._stable.get(key)
            if prog is None:
                prog = super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)
                self._stable[key] = prog
            return prog

        def clear(self):
            super().clear()
            self._stable = {}

    cache = _Cache()
    cache._stable = {}
    inner = getattr(gl_renderer, "_renderer", None)
    if inner is not None and isinstance(getattr(inner, "_program_cache", None), ShaderProgramCache):
        inner._program_cache.clear()
        inner._program_cache = cache


def box_filter(a: np.ndarray, s: int) -> np.ndarray:
    """Sum over ``s x s`` blocks: ``(h*s, w*s, ...) -> (h, w, ...)`` float32."""
    h, w = a.shape[0] // s, a.shape[1] // s
    return a.reshape(h, s, w, s, *a.shape[2:]).sum(axis=(1, 3), dtype=np.float32)


def centre_sample(depth: np.ndarray, s: int) -> np.ndarray:
    """The depth of the ray through each pixel's centre: ``(h*s, w*s) -> (h, w)``, 0 for no hit.

    Depth is not box filtered: the mean depth of a pixel that straddles two surfaces lies on
    neither. For odd ``s`` the centre subsample is the pixel-centre ray; for even ``s`` the mean
    of the 2 x 2 subsamples around the centre (exact on planes), 0 unless all four hit.
    """
    if s % 2:
        return depth[s // 2 :: s, s // 2 :: s]
    c = [depth[s // 2 - 1 + i :: s, s // 2 - 1 + j :: s] for i in (0, 1) for j in (0, 1)]
    hit = np.all([x > 0 for x in c], axis=0)
    return np.where(hit, sum(c) / 4.0, 0.0)


class MeshRenderer:
    """Renders world-frame meshes from any camera with one reused OffscreenRenderer.

    Parameters
    ----------
    meshes : list of trimesh.Trimesh
        In the world frame.
    intrinsics : Intrinsics
        Of the output images.
    znear, zfar : float
        Clip planes (world units along the camera's -z).
    supersample : int
        Subsamples per pixel side.
    outputs : tuple of str
        Subset of ``OUTPUTS``; normals cost a second pass and are only drawn when asked for.
    lights : str
        One of ``LIGHTS``: ``default`` (ambient + 3 directional), ``single`` (ambient + 1),
        ``flat`` (unlit: ambient 1, the base colours and textures as they are).
    ambient : float
        Ambient light intensity (not used by ``flat``).
    background : str
        One of ``BACKGROUNDS``: the RGB stored where alpha is 0.
    smooth : bool
        Split vertices at sharp edges for the normals (False: the meshes' own vertex normals;
        much faster for meshes of millions of faces).
    instance_ids : list of int or None
        The instance id (1 .. 2**24 - 1) of each mesh for the ``instance`` output; None: all 1.
    """

    def __init__(
        self,
        meshes: list,
        intrinsics: Intrinsics,
        znear: float,
        zfar: float,
        supersample: int = 2,
        outputs: tuple[str, ...] = ("rgb", "depth"),
        lights: str = "default",
        ambient: float = 0.35,
        background: str = "white",
        smooth: bool = True,
        instance_ids: list | None = None,
    ):
        unknown = set(outputs) - set(OUTPUTS)
        if unknown:
            raise ValueError(f"outputs: unknown {sorted(unknown)}, expected a subset of {OUTPUTS}")
        if background not in BACKGROUNDS:
            raise ValueError(f"background: expected one of {list(BACKGROUNDS)}, got {background!r}")
        if supersample < 1:
            raise ValueError(f"supersample: must be >= 1, got {supersample}")
        self.intrinsics = intrinsics
        self.supersample = int(supersample)
        self.outputs = tuple(outputs)
        self.background = np.asarray(background_rgb(background), np.float64)
        s = self.supersample
        k = intrinsics
        self._gl = _gl.offscreen_renderer(k.width * s, k.height * s)  # fails fast without GL
        _install_program_cache(self._gl)
        try:
            pyrender = _gl.import_pyrender()
            self._scene = build_scene(meshes, lights, ambient, smooth=smooth)
            self._transparent = any(is_transparent(m) for m in meshes)
            self._normal_scene = build_scene(meshes, lights, 0.0, True, smooth) if "normal" in outputs else None
            self._camera = pyrender.IntrinsicsCamera(k.fx * s, k.fy * s, k.cx * s, k.cy * s, znear=znear, zfar=zfar)
            self._cam_node = self._scene.add(self._camera, pose=np.eye(4))
            if self._normal_scene is not None:
                self._ncam_node = self._normal_scene.add(self._camera, pose=np.eye(4))
            self._seg_scene, self._seg_map = None, None
            if "instance" in outputs:
                ids = [1] * len(meshes) if instance_ids is None else [int(i) for i in instance_ids]
                self._seg_scene, self._seg_map = _seg_scene(meshes, ids)
                self._scam_node = self._seg_scene.add(self._camera, pose=np.eye(4))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._gl is not None:
            self._gl.delete()
            self._gl = None

    def __enter__(self) -> MeshRenderer:  # noqa: PYI034
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, c2w: np.ndarray) -> dict[str, np.ndarray]:
        """Render one view.

        Parameters
        ----------
        c2w : (4, 4) float
            Camera-to-world, OpenGL axes.

        Returns
        -------
        views : dict
            ``rgba`` (h, w, 4) float32 straight alpha (always); ``depth`` (h, w) float32 z-depth
            of the ray through the pixel's centre (:func:`centre_sample`), 0 where it hits
            nothing (when asked for); ``normal`` (h, w, 3) float32 world-frame unit
            normals, 0 where empty (when asked for).
        """
        import pyrender

        s = self.supersample
        c2w = np.asarray(c2w, dtype=np.float64)
        self._scene.set_pose(self._cam_node, c2w)
        if self._transparent:
            rgb, alpha, depth = self._render_matted()
        else:
            color, depth = self._gl.render(self._scene, flags=pyrender.RenderFlags.NONE)
            hit = depth > 0
            count = box_filter(hit.astype(np.float32), s)
            covered = count > 0
            denom = np.maximum(count, 1.0)
            alpha = count / (s * s)
            rgb = box_filter(color[..., :3].astype(np.float32) * hit[..., None], s) / (255.0 * denom[..., None])
            rgb = np.where(covered[..., None], rgb, self.background)
        out = {"rgba": np.concatenate([rgb, alpha[..., None]], -1).astype(np.float32)}
        if "depth" in self.outputs:
            out["depth"] = centre_sample(depth, s).astype(np.float32)
        if "instance" in self.outputs:
            self._seg_scene.set_pose(self._scam_node, c2w)
            seg, _ = self._gl.render(self._seg_scene, flags=pyrender.RenderFlags.SEG, seg_node_map=self._seg_map)
            seg = seg[s // 2 :: s, s // 2 :: s].astype(np.int32)  # the pixel-centre subsample
            out["instance"] = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)
        if "normal" in self.outputs:
            self._normal_scene.set_pose(self._ncam_node, c2w)
            ncol, ndepth = self._gl.render(self._normal_scene, flags=pyrender.RenderFlags.FLAT)
            n = ncol[..., :3].astype(np.float32) / 255.0 * 2.0 - 1.0
            n = self._facing(n, c2w) * (ndepth > 0)[..., None]
            n = box_filter(n, s)
            norm = np.linalg.norm(n, axis=-1, keepdims=True)
            out["normal"] = np.where(norm > 1e-6, n / np.maximum(norm, 1e-6), 0.0).astype(np.float32)
        return out

    def _render_matted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (straight), alpha and the subsamples' depth of a scene with semi-transparent
        meshes, by difference matting: rendered on black (``C_0 = alpha F``, the premultiplied
        colour) and on white (``C_1 = alpha F + 1 - alpha``), each subsample's alpha is
        ``1 - mean(C_1 - C_0)`` over the channels; both are box-filtered, and RGB is their
        quotient (the background where alpha is 0)."""
        import pyrender

        s = self.supersample
        passes = []
        for bg in (0.0, 1.0):
            self._scene.bg_color = np.array([bg, bg, bg, 0.0])
            color, depth = self._gl.render(self._scene, flags=pyrender.RenderFlags.NONE)
            passes.append(color[..., :3].astype(np.float32) / 255.0)
        self._scene.bg_color = np.zeros(4)
        c0, c1 = passes
        a_sub = np.clip(1.0 - (c1 - c0).mean(-1), 0.0, 1.0)
        alpha = box_filter(a_sub, s) / (s * s)
        premult = box_filter(np.minimum(c0, a_sub[..., None]), s) / (s * s)
        rgb = np.clip(premult / np.maximum(alpha, 1e-6)[..., None], 0.0, 1.0)
        rgb = np.where((alpha > 0)[..., None], rgb, self.background)
        return rgb, alpha, depth

    def _facing(self, n: np.ndarray, c2w: np.ndarray) -> np.ndarray:
        """Flip normals of back faces (seen through double-sided rendering) towards the camera."""
        s = self.supersample
        k = self.intrinsics
        h, w = n.shape[:2]
        u = (np.arange(w) + 0.5 - k.cx * s) / (k.fx * s)
        v = -(np.arange(h) + 0.5 - k.cy * s) / (k.fy * s)
        dirs_cam = np.stack(np.broadcast_arrays(u[None, :], v[:, None], -np.ones((h, 1))), -1)
        dirs = dirs_cam @ c2w[:3, :3].T
        flip = np.sum(n * dirs, -1, keepdims=True) > 0
        return np.where(flip, -n, n)


def _seg_scene(meshes: list, ids: list):
    """A pyrender scene for the segmentation pass and its ``seg_node_map``: mesh ``i`` with id
    ``ids[i]`` as the colour ``(id & 255, id >> 8 & 255, id >> 16 & 255)``.

    pyrender culls back faces in its segmentation pass; each mesh is added with both windings
    of its faces so that it is seen from both sides, as in the colour pass.
    """
    import pyrender

    scene = pyrender.Scene(ambient_light=[0.0] * 3, bg_color=[0.0, 0.0, 0.0, 0.0])
    seg_map = {}
    for i, (m, ident) in enumerate(zip(meshes, ids, strict=True)):
        if not 0 < ident < 2**24:
            raise ValueError(f"instance_ids[{i}]: must be in 1 .. 2**24 - 1, got {ident}")
        faces = np.asarray(m.faces, np.uint32)
        prim = pyrender.Primitive(
            positions=np.asarray(m.vertices, np.float32), indices=np.concatenate([faces, faces[:, ::-1]])
        )
        node = scene.add(pyrender.Mesh(primitives=[prim]))
        seg_map[node] = np.array([ident & 255, (ident >> 8) & 255, (ident >> 16) & 255])
    return scene, seg_map


def to_uint8(a: np.ndarray) -> np.ndarray:
    """[0, 1] floats to uint8 with rounding."""
    return np.clip(np.round(np.asarray(a) * 255.0), 0, 255).astype(np.uint8)
