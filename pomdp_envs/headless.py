"""A headless OpenGL backend for MuJoCo, chosen before MuJoCo's GL loads.

MuJoCo (and dm_control, at import) reads ``MUJOCO_GL`` to pick its OpenGL
platform. Unset, Gymnasium's renderer tries GLFW first, which needs a display;
on a headless machine that leaves PyOpenGL on the wrong platform and
``render()`` raises MuJoCo's ``FatalError`` ("an OpenGL platform library has
not been loaded"). ``import pomdp_envs`` therefore sets ``MUJOCO_GL`` when it is
unset and there is no display: ``egl`` if libEGL loads, else ``osmesa`` if
libOSMesa is installed, else nothing (rendering then fails as before; install
one of them: Debian's ``libegl1`` or ``libosmesa6``). A ``MUJOCO_GL`` set by the
user is never changed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from collections.abc import MutableMapping

#: MuJoCo's headless backends, in order of preference, with the library each needs.
HEADLESS_BACKENDS = (("egl", "EGL"), ("osmesa", "OSMesa"))
#: What to install where no backend is found (Debian/Ubuntu package names).
INSTALL_HINT = "apt-get install libegl1 (or libosmesa6), or set MUJOCO_GL"


def _library_loads(name: str) -> bool:
    path = ctypes.util.find_library(name)
    if path is None:
        return False
    try:
        ctypes.CDLL(path)
    except OSError:
        return False
    return True


def has_display(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Whether a windowing system is there to give GLFW a context (always true off Linux)."""
    if not sys.platform.startswith("linux"):
        return True  # macOS and Windows render through their own platform without a DISPLAY variable
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def headless_backend() -> str | None:
    """The first of ``HEADLESS_BACKENDS`` whose library loads here, or None."""
    for backend, library in HEADLESS_BACKENDS:
        if _library_loads(library):
            return backend
    return None


def choose_mujoco_gl(environ: MutableMapping[str, str] = os.environ) -> str | None:
    """Set ``MUJOCO_GL`` (and PyOpenGL's platform to match) for a headless machine; returns the backend set,
    or None when the user chose one, a display is there, or no headless library is installed."""
    if environ.get("MUJOCO_GL") or has_display(environ):
        return None
    platform = environ.get("PYOPENGL_PLATFORM", "").lower()
    if platform:  # MuJoCo refuses a MUJOCO_GL that disagrees with PyOpenGL's platform
        backend = platform if platform in {b for b, _ in HEADLESS_BACKENDS} else None
    else:
        backend = headless_backend()
    if backend is None:
        return None
    environ["MUJOCO_GL"] = backend
    environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend
