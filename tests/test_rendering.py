"""Headless rendering: ``import pomdp_envs`` picks MuJoCo's GL backend when MUJOCO_GL is unset and there is
no display; and ``python -m pomdp_envs`` prints no third-party notices."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pomdp_envs.headless import INSTALL_HINT, choose_mujoco_gl, headless_backend

REPO = Path(__file__).resolve().parent.parent
#: The environment of a fresh headless shell: no display, no GL choice made.
CLEAN = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY",
                                                          "WAYLAND_DISPLAY")}
needs_headless_gl = pytest.mark.skipif(headless_backend() is None and sys.platform.startswith("linux"),
                                       reason=f"no headless OpenGL library on this machine: {INSTALL_HINT}")


@pytest.mark.parametrize("environ, chosen", [
    ({"MUJOCO_GL": "glfw"}, None),  # the user's choice stays
    ({"DISPLAY": ":0"}, None),  # GLFW has a display
    ({"PYOPENGL_PLATFORM": "osmesa"}, "osmesa"),  # MuJoCo needs MUJOCO_GL to agree with PyOpenGL
    ({"PYOPENGL_PLATFORM": "glx"}, None),
])
def test_the_choice_respects_the_users_settings(environ, chosen, monkeypatch):
    monkeypatch.setattr(sys, "platform", "linux")
    environ = dict(environ)
    assert choose_mujoco_gl(environ) == chosen
    if chosen:
        assert environ["MUJOCO_GL"] == chosen


def test_without_a_display_the_first_loadable_backend_is_chosen(monkeypatch):
    monkeypatch.setattr(sys, "platform", "linux")
    environ = {}
    backend = choose_mujoco_gl(environ)
    assert backend == headless_backend()
    assert environ == ({} if backend is None else {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend})


@needs_headless_gl
def test_rgb_array_renders_with_mujoco_gl_unset():
    script = ("import gymnasium as gym, os, pomdp_envs\n"
              "env = gym.make('pomdp_envs/Hopper-D2-v0', render_mode='rgb_array')\n"
              "env.reset(seed=0)\n"
              "frame = env.render()\n"
              "print(frame.shape, frame.dtype, int(frame.std() > 0), os.environ['MUJOCO_GL'])\n")
    done = subprocess.run([sys.executable, "-c", script], env=CLEAN, cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["(480,", "480,", "3)", "uint8", "1", headless_backend()]


def test_the_catalog_prints_no_third_party_notices(tmp_path):
    """MuJoCo's deprecation of settotalmass (in Gymnasium's and dm_control's cheetah XML), Gymnasium-Robotics'
    Adroit notice and GLFW's missing-display warning are not the user's to act on."""
    done = subprocess.run([sys.executable, "-m", "pomdp_envs"], env=CLEAN, cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stderr == ""
    assert "pomdp_envs/HalfCheetah-D2-v0" in done.stdout and "settotalmass" not in done.stdout
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
