"""Built-in scenes that need no files, in a z-up frame; every builder is deterministic.

``PRESETS`` maps a name to ``(description, builder)``; a builder returns a list of
``trimesh.Trimesh`` with their colours or textures set.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from nerfkit.errors import UserError

DEFAULT_PRESET = "primitives"


def _colored(mesh, rgb):
    mesh.visual.face_colors = np.array([*rgb, 255], np.uint8)
    return mesh


def _translate(mesh, xyz):
    mesh.apply_translation(np.asarray(xyz, float))
    return mesh


def primitives() -> list:
    """A red sphere, a green box, a blue cone and a yellow cylinder on the x-y plane."""
    import trimesh

    return [
        _translate(
            _colored(trimesh.creation.icosphere(subdivisions=4, radius=0.5), (220, 50, 40)),
            (-0.6, -0.5, 0.5),
        ),
        _translate(_colored(trimesh.creation.box(extents=(0.8, 0.8, 0.8)), (40, 170, 70)), (0.6, -0.5, 0.4)),
        _translate(
            _colored(trimesh.creation.cone(radius=0.45, height=1.1, sections=64), (40, 90, 210)),
            (-0.5, 0.6, 0.0),
        ),
        _translate(
            _colored(trimesh.creation.cylinder(radius=0.3, height=0.7, sections=64), (235, 200, 40)),
            (0.6, 0.6, 0.35),
        ),
    ]


def sphere() -> list:
    """A unit sphere (radius 1 at the origin), one colour; used by the tests."""
    import trimesh

    return [_colored(trimesh.creation.icosphere(subdivisions=4, radius=1.0), (200, 120, 60))]


def checker_texture(size: int = 256, squares: int = 8) -> np.ndarray:
    """A checkerboard over a UV colour ramp, ``(size, size, 3) uint8``."""
    v, u = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size), indexing="ij")
    check = ((np.floor(u * squares) + np.floor(v * squares)) % 2).astype(np.float64)
    ramp = np.stack([0.3 + 0.7 * u, 0.3 + 0.7 * v, 0.9 - 0.6 * u * v], -1)
    img = ramp * (0.35 + 0.65 * check[..., None])
    return np.round(img * 255).astype(np.uint8)


def _uv_sphere(radius: float, n_lat: int = 48, n_lon: int = 96):
    """A latitude-longitude sphere with UVs; the seam column is duplicated so UVs do not wrap."""
    i, j = np.meshgrid(np.arange(n_lat + 1), np.arange(n_lon + 1), indexing="ij")
    theta = np.pi * i / n_lat  # polar angle from +z
    phi = 2 * np.pi * j / n_lon
    xyz = radius * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1).reshape(
        -1, 3
    )
    uv = np.stack([j / n_lon, 1.0 - i / n_lat], -1).reshape(-1, 2)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, d], -1)[1:], np.stack([a, d, b], -1)[:-1]])
    return xyz, faces.reshape(-1, 3), uv


def _uv_box(extent: float):
    """A cube of side ``extent`` with 4 vertices per face, each face mapped to the whole UV square."""
    h = extent / 2
    verts, faces, uvs = [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            a = np.zeros(3)
            a[(axis + 1) % 3] = 1.0
            b = np.cross(n, a)
            base = len(verts)
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                verts.append(h * (n + (2 * du - 1) * a + (2 * dv - 1) * b))
                uvs.append((du, dv))
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return np.array(verts), np.array(faces), np.array(uvs, float)


def textured() -> list:
    """A checker/UV-ramp textured sphere next to a textured cube."""
    import trimesh
    from PIL import Image

    image = Image.fromarray(checker_texture())
    xyz, faces, uv = _uv_sphere(0.55)
    ball = trimesh.Trimesh(xyz, faces, process=False)
    ball.visual = trimesh.visual.TextureVisuals(uv=uv, material=trimesh.visual.material.SimpleMaterial(image=image))
    ball.apply_translation((-0.6, 0.0, 0.55))
    bv, bf, buv = _uv_box(0.9)
    cube = trimesh.Trimesh(bv, bf, process=False)
    cube.visual = trimesh.visual.TextureVisuals(
        uv=buv,
        material=trimesh.visual.material.SimpleMaterial(image=Image.fromarray(checker_texture(squares=4))),
    )
    cube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 6, (0, 0, 1)))
    cube.apply_translation((0.7, 0.0, 0.45))
    return [ball, cube]


def _bowl(radius: float, thickness: float, sections: int = 64):
    """An open hemispherical bowl with a wall of ``thickness``, opening up (+z)."""
    import trimesh

    t = np.linspace(0, np.pi / 2, 24)
    outer = np.stack([radius * np.sin(t), -radius * np.cos(t)], -1)
    inner = np.stack([(radius - thickness) * np.sin(t), -(radius - thickness) * np.cos(t)], -1)
    profile = np.concatenate([outer, inner[::-1]])  # rim to rim through the wall
    return trimesh.creation.revolve(profile, sections=sections)


def thin() -> list:
    """Thin structures and concavities: a bowl, a torus, thin rods and a chair-like frame."""
    import trimesh

    parts = []
    bowl = _bowl(0.5, 0.04)
    bowl.apply_translation((-0.6, -0.6, 0.5))
    parts.append(_colored(bowl, (200, 200, 210)))
    torus = trimesh.creation.torus(major_radius=0.4, minor_radius=0.04, major_sections=64, minor_sections=16)
    torus.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    torus.apply_translation((0.6, -0.6, 0.45))
    parts.append(_colored(torus, (230, 150, 30)))
    for k, (x, y) in enumerate(((-0.2, 0.3), (0.0, 0.3), (0.2, 0.3))):
        rod = trimesh.creation.cylinder(radius=0.015, height=1.0 + 0.1 * k, sections=16)
        rod.apply_translation((x, y, 0.5 + 0.05 * k))
        parts.append(_colored(rod, (60, 60, 200)))
    # chair-like frame: four thin legs, a thin seat, a slatted back
    cx, cy, leg, seat = 0.6, 0.6, 0.45, 0.5
    for dx in (-0.2, 0.2):
        for dy in (-0.2, 0.2):
            parts.append(
                _colored(
                    _translate(trimesh.creation.box((0.04, 0.04, leg)), (cx + dx, cy + dy, leg / 2)),
                    (120, 80, 40),
                )
            )
    parts.append(
        _colored(
            _translate(trimesh.creation.box((seat, seat, 0.03)), (cx, cy, leg + 0.015)),
            (150, 100, 50),
        )
    )
    for dx in (-0.2, 0.0, 0.2):
        parts.append(
            _colored(
                _translate(trimesh.creation.box((0.03, 0.03, 0.5)), (cx + dx, cy + 0.22, leg + 0.28)),
                (120, 80, 40),
            )
        )
    parts.append(
        _colored(
            _translate(trimesh.creation.box((seat, 0.03, 0.05)), (cx, cy + 0.22, leg + 0.55)),
            (120, 80, 40),
        )
    )
    return parts


def _revolved(profile) -> object:
    """A solid of revolution about +z from a closed ``(r, z)`` profile that starts and ends on the axis."""
    import trimesh

    return trimesh.creation.revolve(np.asarray(profile, float), sections=96)


def cup() -> list:
    """A plain grey cup open at the top: its inside (0.82 deep, radius 0.44) is a concavity
    that no silhouette shows, so the visual hull fills it; only shading reveals it."""
    wall, bottom, radius, height = 0.06, 0.08, 0.5, 0.9
    profile = [
        (0.0, 0.0),
        (radius, 0.0),
        (radius, height),
        (radius - wall, height),
        (radius - wall, bottom),
        (0.0, bottom),
    ]
    return [_colored(_revolved(profile), (200, 200, 200))]


def open_box() -> list:
    """A plain box open at the top (1 x 1 x 0.9, walls 0.06, bottom 0.08): its square pit is a
    concavity that no silhouette shows, as the cup's, with planes for its inside walls."""
    import trimesh

    half, wall, bottom, height = 0.5, 0.06, 0.08, 0.9
    inner = half - wall
    square = np.array([(-1, -1), (1, -1), (1, 1), (-1, 1)], float)  # counter-clockwise seen from +z
    rings = [(half, 0.0), (half, height), (inner, height), (inner, bottom)]  # outside up, rim in, pit down
    vertices = np.concatenate([np.column_stack([r * square, np.full(4, z)]) for r, z in rings])
    faces = [[0, 2, 1], [0, 3, 2], [12, 13, 14], [12, 14, 15]]  # the bottom (facing -z), the pit's floor (+z)
    for k in range(3):  # each band of quads between ring k and ring k + 1, facing out of the solid
        for i in range(4):
            a, b = 4 * k + i, 4 * k + (i + 1) % 4
            faces += [[a, b, b + 4], [a, b + 4, a + 4]]
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return [_colored(mesh, (170, 190, 210))]


def dent() -> list:
    """A sphere of radius 0.6 with a spherical dent in its top (the ball of radius 0.35 about
    (0, 0, 0.75) taken away: 0.13 deep below its rim of radius 0.28 at z = 0.53), one colour.
    The dent lies inside the convex hull, so no silhouette shows it."""
    big, small, c = 0.6, 0.35, 0.75
    z_rim = (big**2 - small**2 + c**2) / (2 * c)
    t_rim = np.arccos(z_rim / big)
    t = np.linspace(np.pi, t_rim, 64)  # the big sphere from its bottom pole up to the rim
    outer = np.stack([big * np.sin(t), big * np.cos(t)], -1)
    u_rim = np.arccos((z_rim - c) / small)
    u = np.linspace(u_rim, np.pi, 32)[1:]  # the small sphere's lower cap from the rim to the axis
    inner = np.stack([small * np.sin(u), c + small * np.cos(u)], -1)
    profile = np.concatenate([outer, inner])
    profile[0, 0] = profile[-1, 0] = 0.0
    return [_colored(_revolved(profile), (180, 140, 90))]


def _material(mesh, **material):
    """Give ``mesh`` its own material (:func:`datagen.render.mesh_material`)."""
    mesh.metadata["material"] = dict(material)
    return mesh


def glossy() -> list:
    """Shiny objects: specular highlights that move with the view (low roughness; a metallic
    torus), on the primitives' layout."""
    import trimesh

    torus = trimesh.creation.torus(major_radius=0.38, minor_radius=0.12, major_sections=64, minor_sections=24)
    return [
        _material(
            _translate(
                _colored(trimesh.creation.icosphere(subdivisions=4, radius=0.5), (200, 40, 40)), (-0.6, -0.5, 0.5)
            ),
            roughness=0.15,
        ),
        _material(
            _translate(_colored(trimesh.creation.box(extents=(0.8, 0.8, 0.8)), (40, 150, 220)), (0.6, -0.5, 0.4)),
            roughness=0.25,
        ),
        _material(_translate(_colored(torus, (230, 180, 60)), (-0.5, 0.6, 0.12)), roughness=0.3, metallic=0.8),
        _material(
            _translate(
                _colored(trimesh.creation.cylinder(radius=0.3, height=0.7, sections=64), (240, 240, 240)),
                (0.6, 0.6, 0.35),
            ),
            roughness=0.1,
        ),
    ]


def glass() -> list:
    """Semi-transparent parts (alpha between 0 and 1 over many pixels): an opaque orange cube
    inside a clear sphere of opacity 0.3, and a tilted thin disc of opacity 0.6 (a cymbal)."""
    import trimesh

    cube = _colored(trimesh.creation.box(extents=(0.5, 0.5, 0.5)), (230, 120, 30))
    cube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 5, (0, 0, 1)))
    shell = _material(_colored(trimesh.creation.icosphere(subdivisions=4, radius=0.6), (170, 210, 240)), opacity=0.3)
    disc = _colored(trimesh.creation.cylinder(radius=0.45, height=0.02, sections=64), (220, 190, 80))
    disc.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 8, (1, 0, 0)))
    disc = _material(_translate(disc, (0.0, 0.0, -0.75)), opacity=0.6, roughness=0.4, metallic=0.5)
    return [cube, shell, disc]


PRESETS: dict[str, tuple[str, Callable[[], list]]] = {
    "primitives": ("a red sphere, green box, blue cone and yellow cylinder (default)", primitives),
    "textured": ("a sphere and a cube with a procedural checker/UV-ramp texture", textured),
    "thin": ("thin structures and concavities: bowl, torus, thin rods, chair-like frame", thin),
    "sphere": ("a unit sphere of one colour (analytic tests)", sphere),
    "cup": ("a plain grey cup: a concavity no silhouette shows", cup),
    "open-box": ("a plain box open at the top: a concavity no silhouette shows, with flat inside walls", open_box),
    "dent": ("a sphere with a spherical dent in its top that no silhouette shows", dent),
    "glossy": ("shiny objects: specular highlights that move with the view", glossy),
    "glass": ("semi-transparent parts: a cube in a clear sphere (opacity 0.3), a thin disc (0.6)", glass),
}


def build_preset(name: str) -> list:
    """The meshes of the preset ``name``; an unknown name is a :class:`UserError`."""
    if name not in PRESETS:
        raise UserError(f"--preset: unknown preset {name!r} (valid: {', '.join(PRESETS)})")
    return PRESETS[name][1]()
