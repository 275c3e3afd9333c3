"""Headless OpenGL for MuJoCo: EGL (Mesa llvmpipe on a CPU machine), falling back to OSMesa.

MuJoCo picks its backend from MUJOCO_GL when it first creates a context, so this must run before the
first ``mujoco.Renderer``; ``select_backend`` is idempotent and respects a MUJOCO_GL set by the user.
"""

from __future__ import annotations

import ctypes.util
import os

_BACKENDS = ("egl", "osmesa")
_chosen: str | None = None


_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}


def _works(backend: str) -> bool:
    # Only look for the shared library: importing PyOpenGL here would fix its platform too early.
    lib = _LIBRARIES.get(backend)
    return lib is None or ctypes.util.find_library(lib) is not None


def select_backend() -> str:
    """Set MUJOCO_GL (and PYOPENGL_PLATFORM) to the first backend that can load; return its name."""
    global _chosen
    if _chosen is not None:
        return _chosen
    requested = os.environ.get("MUJOCO_GL")
    candidates = [requested] if requested else list(_BACKENDS)
    for backend in candidates:
        if _works(backend):
            os.environ["MUJOCO_GL"] = backend
            if backend in _BACKENDS:
                os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            _chosen = backend
            return backend
    raise RuntimeError(
        f"no headless OpenGL backend among {candidates}: install the Debian packages libegl1 libegl-mesa0 "
        f"libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa); scripts/setup.sh does this"
    )
