"""Which OpenGL backend MuJoCo renders with (``MUJOCO_GL``), decided before ``mujoco`` loads.

This module imports neither ``mujoco`` nor ``dm_control``: the CLI and the public entry
points (:func:`cbfrrt.experiments.families.for_type`) call :func:`ensure_gl` before either
loads, since both bind their backend at import. Importing a module of this package sets
no environment variable.
"""

from __future__ import annotations

import os
import sys

# MUJOCO_GL values (normalised: case and blanks) and the backend each names: mujoco's
# 'glx' and its synonyms of glfw are glfw (dm_control knows no 'glx'); empty is unset.
GL_NAMES = {"egl": "egl", "osmesa": "osmesa", "glfw": "glfw", "glx": "glfw", "enable": "glfw",
            "enabled": "glfw", "on": "glfw", "true": "glfw", "1": "glfw", "": "egl"}
GL_DISABLED = ("disable", "disabled", "off", "false", "0")


def gl_backend(value: str | None) -> str | None:
    """The backend a ``MUJOCO_GL`` value names ('egl' when unset or empty, 'disable' for
    rendering off), case and blanks ignored; None for a value mujoco does not know."""
    v = (value or "").strip().lower()
    return "disable" if v in GL_DISABLED else GL_NAMES.get(v)


def has_display(env=None, platform: str | None = None) -> bool:
    """Whether a window (a GLFW context, the Rerun viewer) can open: always on macOS and
    Windows, elsewhere only with an X11 (``DISPLAY``) or Wayland (``WAYLAND_DISPLAY``)
    display."""
    env = os.environ if env is None else env
    platform = sys.platform if platform is None else platform
    if platform == "darwin" or platform.startswith("win"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def ensure_gl() -> str:
    """Set ``MUJOCO_GL`` to a value MuJoCo and dm_control accept and return it: unset or
    empty -> ``egl``; case and blanks normalised; an unknown value, or glfw without a
    display, -> ``disable`` (no GL context at import, nothing to abort at exit; a
    renderer binds EGL or OSMesa itself). Effective before ``mujoco`` is imported."""
    backend = gl_backend(os.environ.get("MUJOCO_GL"))
    if backend is None or (backend == "glfw" and not has_display()):
        backend = "disable"
    os.environ["MUJOCO_GL"] = backend
    return backend
