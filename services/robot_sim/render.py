"""Offscreen rendering of a MuJoCo model, safe to call from any thread.

A MuJoCo renderer makes its GL context current in the thread that renders and leaves it there.
An EGL context current in one thread cannot be made current in another (EGL_BAD_ACCESS), and
robot_sim resets the robot in its main thread, then steps and observes it in the control thread,
and closes it from either. So after each render the context is released from the calling thread
(EGL), and the next render, from whichever thread, makes it current again.
"""

from __future__ import annotations

import os

# Headless offscreen rendering; must be chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["Renderers", "ensure_gl_backend"]


def ensure_gl_backend() -> None:
    """Headless GL: EGL unless ``MUJOCO_GL`` says otherwise (OSMesa is the fallback)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def _release_current_context() -> None:
    """Unbind the calling thread's EGL context, so another thread can make it current."""
    if os.environ.get("MUJOCO_GL") != "egl":
        return
    from mujoco import egl

    if egl.EGL_DISPLAY is not None:
        egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_CONTEXT)


class Renderers:
    """The renderers of one model, one per image size, made on first use."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self._by_size: dict[tuple[int, int], mujoco.Renderer] = {}

    def render(
        self, data: mujoco.MjData, camera: str, width: int, height: int, shadows: bool | None = None
    ) -> np.ndarray:
        """RGB uint8 (height, width, 3) from ``camera``. Shadows default to on only above 128 px:
        on a software GL they triple the cost of small observation images."""
        size = (int(width), int(height))
        try:
            r = self._by_size.get(size)
            if r is None:
                ensure_gl_backend()
                r = self._by_size[size] = mujoco.Renderer(self.model, height=size[1], width=size[0])
            r.update_scene(data, camera=camera)
            if shadows is None:
                shadows = min(size) > 128
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
            return r.render().copy()
        finally:
            _release_current_context()

    def close(self) -> None:
        """Close every renderer; safe to call more than once, from any thread."""
        renderers, self._by_size = self._by_size, {}
        for r in renderers.values():
            r.close()
