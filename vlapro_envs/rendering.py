"""Fast, upright offscreen frames from a MuJoCo model for pixel observations and ``render()``.

Stock Meta-World renders through Gymnasium's ``MujocoRenderer`` with shadows, reflections and
4x offscreen multisampling: about 8 frames/s at 224 px on one core here, and its corner cameras
come out upside down. This renderer turns those three off and turns the frame upright, which gives well
over 50 frames/s at 224 px with ``MUJOCO_GL=egl`` (see ``benchmarks/bench_env.py``).

``MUJOCO_GL`` must be set before ``mujoco`` is first imported; ``import vlapro_envs`` sets it
to ``egl`` if the user has not chosen (``osmesa`` works too where Debian's ``libosmesa6`` is
installed; ``glfw`` needs a display).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import atexit  # noqa: E402
import weakref  # noqa: E402
from typing import Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["FastRenderer", "CAMERAS", "DEFAULT_CAMERA", "UPSIDE_DOWN"]

CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
DEFAULT_CAMERA = "corner2"
# Meta-World's corner cameras are mounted rotated by 180 degrees about their optical axis (world
# up maps to image down). A 180-degree rotation of the frame rights them without mirroring them
# (a vertical flip alone would swap left and right). ``tests/test_env.py`` checks this set
# against the camera poses.
UPSIDE_DOWN = frozenset({"corner", "corner2", "corner3", "corner4"})


_LIVE: "weakref.WeakSet[FastRenderer]" = weakref.WeakSet()


def _close_all() -> None:
    # Free GL contexts while EGL is still up. Left to garbage collection at interpreter
    # teardown, MuJoCo's EGL backend prints errors from __del__. Registered after the first
    # context exists, so it runs before MuJoCo's own exit handler terminates the display.
    for renderer in list(_LIVE):
        renderer.close()


class FastRenderer:
    """Renders ``(height, width, 3)`` uint8 frames of ``model`` from one named camera."""

    def __init__(self, model: Any, *, width: int = 224, height: int = 224, camera_name: str = DEFAULT_CAMERA) -> None:
        if camera_name not in CAMERAS:
            raise ValueError(f"camera_name must be one of {list(CAMERAS)}, got {camera_name!r}")
        for label, value in (("width", width), ("height", height)):
            if not isinstance(value, (int, np.integer)) or value < 16 or value > 2048:
                raise ValueError(f"{label} must be an int in [16, 2048], got {value!r}")
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
        try:
            self._renderer = mujoco.Renderer(model, height=int(height), width=int(width))
        except mujoco.FatalError as exc:
            raise RuntimeError(
                f"MuJoCo could not create an offscreen OpenGL context ({exc}). MUJOCO_GL is "
                f"{os.environ.get('MUJOCO_GL')!r}; set MUJOCO_GL=egl (or osmesa) before anything imports mujoco"
            ) from None
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.camera_name = camera_name
        self.rotate180 = camera_name in UPSIDE_DOWN
        self.shape = (int(height), int(width), 3)
        if not _LIVE:
            atexit.unregister(_close_all)
            atexit.register(_close_all)
        _LIVE.add(self)

    def render(self, data: Any) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.camera_name)
        frame = self._renderer.render()
        return np.ascontiguousarray(frame[::-1, ::-1]) if self.rotate180 else frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
