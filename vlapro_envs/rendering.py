"""Fast, upright offscreen frames from a MuJoCo model for pixel observations and ``render()``.

Stock Meta-World renders through Gymnasium's ``MujocoRenderer`` with shadows, reflections and
4x offscreen multisampling: about 8 frames/s at 224 px on one core here, and its corner cameras
come out upside down. This renderer turns those three off and flips the frame, which gives well
over 50 frames/s at 224 px with ``MUJOCO_GL=egl`` (see ``benchmarks/bench_env.py``).

``MUJOCO_GL`` must be set before MuJoCo creates its first GL context. Importing this module sets
it to ``egl`` if the user has not chosen (``osmesa`` works too where Debian's ``libosmesa6`` is
installed; ``glfw`` needs a display).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["FastRenderer", "CAMERAS", "DEFAULT_CAMERA"]

CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
DEFAULT_CAMERA = "corner2"
# Meta-World's scene cameras are mounted upside down; the wrist cameras are not.
_FLIPPED = {"corner", "corner2", "corner3", "corner4", "topview"}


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
        self._renderer = mujoco.Renderer(model, height=int(height), width=int(width))
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self.camera_name = camera_name
        self._flip = camera_name in _FLIPPED
        self.shape = (int(height), int(width), 3)

    def render(self, data: Any) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.camera_name)
        frame = self._renderer.render()
        return np.ascontiguousarray(frame[::-1]) if self._flip else frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
