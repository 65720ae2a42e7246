"""
Headless rendering: choose MuJoCo's OpenGL backend on a machine without a display, before MuJoCo is imported.

MuJoCo reads ``MUJOCO_GL`` once, when it is imported; without it on a Linux machine with no display it tries GLFW and
fails (``gladLoadGL error``). The package's envs call ``configure_headless_rendering`` before they import MuJoCo or
robosuite: a ``MUJOCO_GL`` set by the user always wins.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

#: Headless backends in the order they are tried, with the shared library each needs
HEADLESS_BACKENDS: tuple[tuple[str, str], ...] = (("egl", "EGL"), ("osmesa", "OSMesa"))
#: What to do when no OpenGL context can be made
GL_HELP = (
    "set MUJOCO_GL=egl (GPU or Mesa EGL, libEGL) or MUJOCO_GL=osmesa (software, libOSMesa) before MuJoCo is imported, "
    "or run with a display (DISPLAY)"
)


def has_display() -> bool:
    """:return: Whether the process can open windows (not Linux, or ``DISPLAY`` / ``WAYLAND_DISPLAY`` set)"""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def configure_headless_rendering() -> str | None:
    """
    Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM`` unless set) to the first headless backend whose library is
    installed, when ``MUJOCO_GL`` is not set, there is no display and MuJoCo is not imported yet.

    :return: The backend in use if known (the user's ``MUJOCO_GL`` or the one chosen), else ``None``
    """
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    if has_display() or "mujoco" in sys.modules:  # MuJoCo has chosen its backend already
        return None
    for backend, library in HEADLESS_BACKENDS:
        if ctypes.util.find_library(library) is not None:
            os.environ["MUJOCO_GL"] = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
    return None


def gl_context_error(error: Exception) -> RuntimeError:
    """
    :param error: The error MuJoCo raised when it made an OpenGL context
    :return: An error that says which variable to set
    """
    backend = os.environ.get("MUJOCO_GL", "<unset>")
    return RuntimeError(f"MuJoCo could not create an OpenGL context (MUJOCO_GL={backend}): {error}. To render, {GL_HELP}.")
