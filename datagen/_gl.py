"""OpenGL platform selection for headless rendering; import this before pyrender or OpenGL.

PyOpenGL picks its platform once, at its first import, from ``PYOPENGL_PLATFORM``. On a machine
without a display we want OSMesa (software, always available with ``libosmesa6``), so this module
sets ``PYOPENGL_PLATFORM=osmesa`` unless the variable is already set (e.g. ``egl``) or
``DATAGEN_GL=display`` asks for the windowing system's default platform.
"""

from __future__ import annotations

import os

from nerfkit.errors import UserError

if os.environ.get("DATAGEN_GL", "").lower() == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
elif os.environ.get("DATAGEN_GL", "").lower() != "display":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


def gl_platform() -> str:
    """The OpenGL platform PyOpenGL will use ("osmesa", "egl", or "" for the default)."""
    return os.environ.get("PYOPENGL_PLATFORM", "")


def _gl_error(e: BaseException) -> UserError:
    platform = gl_platform() or "default"
    msg = " ".join(str(e).split())[:300] or "no details"
    if platform == "osmesa":
        return UserError(
            f"cannot start OSMesa: {e.__class__.__name__}: {msg}; install libosmesa6 "
            "(apt-get install libosmesa6) or set PYOPENGL_PLATFORM=egl"
        )
    return UserError(f"cannot start OpenGL (PYOPENGL_PLATFORM={platform}): {e.__class__.__name__}: {msg}")


def import_pyrender():
    """Import pyrender (and PyOpenGL) on the selected platform; failures are one-line UserErrors."""
    try:
        import pyrender
    except Exception as e:
        raise _gl_error(e) from e
    return pyrender


def offscreen_renderer(width: int, height: int):
    """A ``pyrender.OffscreenRenderer`` of ``width`` x ``height`` pixels.

    Raises
    ------
    UserError
        When no OpenGL context can be created (one line, with a hint on what to install).
    """
    pyrender = import_pyrender()
    try:
        return pyrender.OffscreenRenderer(viewport_width=int(width), viewport_height=int(height))
    except Exception as e:
        raise _gl_error(e) from e
