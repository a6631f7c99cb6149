"""Choosing the OpenGL back end for offscreen rendering, before MuJoCo is imported.

MuJoCo reads ``MUJOCO_GL`` once, at import, and raises on a value it does not know; PyOpenGL picks its platform
at its first import too. So the choice is made here, once, and every MuJoCo import in robloc goes through
``import_mujoco()``. EGL is the default (Mesa's software rasteriser on machines without a GPU); OSMesa is the
fallback where only it is installed.
"""

from __future__ import annotations

import ctypes.util
import os
from types import ModuleType
from typing import TYPE_CHECKING

from robloc.errors import RenderBackendError

if TYPE_CHECKING:
    import mujoco

# back end -> (shared library name, Debian/Ubuntu packages that provide it)
_BACKENDS = {
    "egl": ("EGL", "libegl1 libgl1-mesa-dri"),
    "osmesa": ("OSMesa", "libosmesa6"),
}
_INSTALL_HINT = (
    "install Mesa's EGL (Debian/Ubuntu: apt install libegl1 libgl1-mesa-dri) or OSMesa (apt install libosmesa6)"
)


def configure_backend() -> str:
    """Pick the back end (``MUJOCO_GL`` if set, else EGL, else OSMesa) and export it for MuJoCo and PyOpenGL."""
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested:
        if requested not in (*_BACKENDS, "glfw"):
            raise RenderBackendError(
                f"MUJOCO_GL={requested!r} is not an offscreen back end robloc can use: set it to egl or osmesa, "
                "or unset it"
            )
        if requested in _BACKENDS and ctypes.util.find_library(_BACKENDS[requested][0]) is None:
            lib, packages = _BACKENDS[requested]
            raise RenderBackendError(
                f"MUJOCO_GL={requested} but lib{lib} is not installed: apt install {packages}, or unset MUJOCO_GL"
            )
        backend = requested
    else:
        for name, (lib, _) in _BACKENDS.items():
            if ctypes.util.find_library(lib) is not None:
                backend = name
                break
        else:
            raise RenderBackendError(f"no OpenGL library for offscreen rendering: {_INSTALL_HINT}")
        os.environ["MUJOCO_GL"] = backend
    if backend in _BACKENDS:
        platform = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
        if platform and platform != backend:
            raise RenderBackendError(
                f"PYOPENGL_PLATFORM={platform} conflicts with MUJOCO_GL={backend}: set both to the same value"
            )
        os.environ["PYOPENGL_PLATFORM"] = backend
    return backend


def import_mujoco() -> ModuleType:
    """``mujoco``, imported after the back end is configured."""
    configure_backend()
    try:
        import mujoco
    except (ImportError, RuntimeError) as e:
        raise RenderBackendError(f"cannot import MuJoCo: {e}") from None
    return mujoco


def create_context(width: int, height: int) -> mujoco.GLContext:
    """An offscreen GL context of at least ``width`` x ``height``, made current."""
    backend = configure_backend()
    import_mujoco()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        ctx = GLContext(width, height)
        ctx.make_current()
    except Exception as e:  # the GL stacks raise many types (ImportError, GLError, AttributeError)
        detail = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise RenderBackendError(
            f"cannot create an offscreen OpenGL context with MUJOCO_GL={backend} ({detail}): {_INSTALL_HINT}, "
            "or try MUJOCO_GL=osmesa"
        ) from None
    return ctx
