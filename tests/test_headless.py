"""Rendering without a screen: the backend choice (polyhop.headless)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from polyhop import headless


def test_a_set_backend_is_respected(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(headless, "_opens", lambda *a: pytest.fail("no probe when set"))
    assert headless.ensure_headless_gl() == "osmesa"


def test_a_display_leaves_the_choice_to_mujoco(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setenv("DISPLAY", ":0")
    assert headless.ensure_headless_gl() is None


def _no_screen(monkeypatch, opens):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)  # restored after the test
    tried = []
    monkeypatch.setattr(headless, "_opens", lambda b, t: tried.append(b) or b in opens)
    return tried


def test_egl_first_then_osmesa(monkeypatch):
    tried = _no_screen(monkeypatch, {"osmesa"})
    assert headless.ensure_headless_gl() == "osmesa"
    assert tried == ["egl", "osmesa"]
    import os

    assert os.environ["MUJOCO_GL"] == "osmesa"  # children (the stack's services) inherit it


def test_no_backend_says_what_to_install(monkeypatch):
    _no_screen(monkeypatch, set())
    with pytest.raises(headless.HeadlessGLError, match="libegl1 or libosmesa6"):
        headless.ensure_headless_gl()


def test_sim_render_works_with_no_screen_and_no_mujoco_gl(tmp_path):
    """`polyhop sim render` on this headless machine, with MUJOCO_GL unset: a real frame."""
    import os

    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")
    }
    out = tmp_path / "frame.png"
    done = subprocess.run(
        [sys.executable, "-m", "polyhop.cli", "sim", "render", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    import matplotlib.image

    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 100 and img.std() > 0.01  # not a blank frame
