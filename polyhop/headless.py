"""MuJoCo's OpenGL backend on a machine without a screen: EGL, else OSMesa, chosen once.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``mujoco`` is first imported (GLFW, which
needs a display, when it is unset). :func:`ensure_headless_gl` is called by every command that
renders (``sim render``, ``record``, the perception bench and training, the sim service behind
``polyhop up``) before anything imports mujoco: with no display and no ``MUJOCO_GL``, it tries EGL
and then OSMesa, each by opening a 1x1 context in a short child process (a backend whose library
is installed can still fail to open a context, e.g. EGL without a usable device), and sets
``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) for this process and its children. A ``MUJOCO_GL``
that is set is respected as it is; a display means GLFW as MuJoCo would choose.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys

__all__ = ["HeadlessGLError", "ensure_headless_gl", "BACKENDS"]

log = logging.getLogger(__name__)

#: Tried in this order on a machine without a display.
BACKENDS = ("egl", "osmesa")

_PROBE = "import mujoco; c = mujoco.GLContext(1, 1); c.make_current(); c.free()"


class HeadlessGLError(RuntimeError):
    """No OpenGL backend could open a context (the message says what to install)."""


def _opens(backend: str, timeout_s: float) -> bool:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE],
            env=env,
            capture_output=True,
            timeout=timeout_s,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    if done.returncode != 0:
        tail = done.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
        log.debug("headless GL: %s cannot open a context: %s", backend, tail[0])
    return done.returncode == 0


def ensure_headless_gl(*, timeout_s: float = 30.0) -> str | None:
    """Make MuJoCo render without a screen; call before ``mujoco`` is imported.

    Returns:
        The backend in use: ``MUJOCO_GL`` as it was set, the one chosen (``"egl"`` or
        ``"osmesa"``), or None where a display is there (MuJoCo's own choice, GLFW).

    Raises:
        HeadlessGLError: no display and neither EGL nor OSMesa opens a context.
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip()
    if chosen:
        return chosen
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    if "mujoco" in sys.modules:  # too late to choose for this process: say so, do not guess
        log.warning("headless GL: mujoco was imported before a backend was chosen")
        return None
    for backend in BACKENDS:
        if _opens(backend, timeout_s):
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend  # mujoco refuses a mismatched one
            log.info("headless GL: rendering with %s", backend)
            return backend
    raise HeadlessGLError(
        "no display and no headless OpenGL: neither EGL nor OSMesa could open a context "
        "(install libegl1 or libosmesa6, or set MUJOCO_GL)"
    )
