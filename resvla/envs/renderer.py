"""MuJoCo offscreen renderers for the envs' cameras (Meta-World, ALOHA): made fast, closed quietly at exit.

`open_renderer` makes a `mujoco.Renderer` and tracks it until `close_renderer`. Renderers still open
when the interpreter exits are closed by one exit handler, registered after the first context exists so
that it runs before mujoco.egl's own (atexit runs last-registered first); otherwise MuJoCo's finalizers
run after EGL is torn down and print errors. If another library's exit handler terminated the EGL
display first (robosuite registers one when it makes its first context, which can come after ours), the
context is already gone: the handler then drops the renderer's handles instead of freeing them.
"""

from __future__ import annotations

import atexit
import weakref

import mujoco  # headless: resvla/__init__.py has chosen MUJOCO_GL before this import

_OPEN: weakref.WeakSet = weakref.WeakSet()


def fast_rendering(model: mujoco.MjModel) -> None:
    """No shadow map, no multisampling, no reflections: ~10x faster on a CPU renderer (Meta-World; ALOHA
    measured 6.5x, 68 → 10.5 ms/step at 224 px), frames otherwise alike but without shadows.
    Must run before the first render context is made from `model`."""
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0


def open_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A renderer of `model` that is closed at exit unless `close_renderer` closed it before."""
    renderer = mujoco.Renderer(model, height, width)
    if not _OPEN:
        atexit.unregister(_close_open_renderers)
        atexit.register(_close_open_renderers)
    _OPEN.add(renderer)
    return renderer


def close_renderer(renderer: mujoco.Renderer) -> None:
    _OPEN.discard(renderer)
    renderer.close()


def _close_open_renderers() -> None:
    for renderer in list(_OPEN):
        _OPEN.discard(renderer)
        try:
            renderer.close()
        except Exception:  # noqa: BLE001 - at exit only: the EGL display is already terminated
            _abandon(renderer)


def _abandon(renderer: mujoco.Renderer) -> None:
    """Forget the GL context without freeing it, so MuJoCo's finalizers do not try again and print tracebacks."""
    if renderer._gl_context is not None:
        renderer._gl_context._context = None
    renderer._gl_context = renderer._mjr_context = None
