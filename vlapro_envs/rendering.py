"""Fast, upright offscreen frames of a MuJoCo model, with the GL context made lazily where it renders.

Stock Meta-World renders through Gymnasium's ``MujocoRenderer`` with shadows, reflections and
4x offscreen multisampling: about 8 frames/s at 224 px on one core here, and its corner cameras
come out upside down. :class:`FastRenderer` turns those three off and turns the frame upright,
which gives well over 50 frames/s at 224 px headless (see ``benchmarks/bench_env.py``).

**Lazy context.** A :class:`FastRenderer` holds no OpenGL state until its first
:meth:`~FastRenderer.render`; the context is made then, in the process that renders, and made
again if that process is a fork of the one that made it (a GL context does not survive
``fork``). So an env built in a parent and stepped in ``AsyncVectorEnv`` workers works under
every start method (fork, spawn, forkserver), as Gymnasium's own MuJoCo envs do.

**Fork after a render.** With EGL, a GL context lives on an EGL display, and the display's
driver state (Mesa's llvmpipe rasterizer threads, for one) does not survive ``fork``: a child
that draws on the display its parent initialised waits forever for threads it does not have
(stock Meta-World and Gymnasium's renderer hang there). So a forked child never draws on an
inherited display: an ``os.register_at_fork`` hook records the displays initialised before the
fork, and the child's first context is made on a display it initialises itself (the surfaceless
platform, else another EGL device). The parent's display and contexts are left alone
(nothing inherited is freed or terminated in the child). A fork of a fork that has rendered
finds no fresh display and raises :class:`RenderBackendError` (use ``spawn``/``forkserver``)
instead of hanging. OSMesa has one screen per process and no display to choose, so its screen
is made without rasterizer threads (``LP_NUM_THREADS=0`` while the first context is made, unless
the user set it; no slower at 224 px here) and then forks at any depth. Both are tested in
``tests/test_interop.py``; GLFW (a window system) was not.

**Backend, without touching the environment.** Importing this module changes no environment
variable. The backend is chosen at the first render: ``MUJOCO_GL`` if the user set it
(``egl``, ``osmesa`` or ``glfw``); otherwise ``glfw`` where a display exists (``DISPLAY`` or
``WAYLAND_DISPLAY``) and headless EGL elsewhere (OSMesa if EGL cannot start). MuJoCo's
``mujoco.egl`` / ``mujoco.osmesa`` modules set ``PYOPENGL_PLATFORM`` when imported; we import
them at that first render and put the variable back as it was once PyOpenGL has read it, so
child processes see the environment the user gave.

Example:
    >>> import mujoco
    >>> model = mujoco.MjModel.from_xml_string(
    ...     '<mujoco><worldbody><camera name="corner2" pos="0 -1 1" xyaxes="1 0 0 0 1 1"/>'
    ...     '<geom type="box" size=".1 .1 .1"/></worldbody></mujoco>')
    >>> renderer = FastRenderer(model, width=32, height=24)
    >>> renderer.is_open          # nothing made yet
    False
    >>> renderer.render(mujoco.MjData(model)).shape, renderer.is_open
    ((24, 32, 3), True)
    >>> renderer.close()
"""

from __future__ import annotations

import atexit
import ctypes
import os
import sys
import weakref
from typing import Any, Callable

import mujoco
import numpy as np

from vlapro_envs.errors import ConfigError, VLAProError, short_repr

from .envstate import EnvCopyError

__all__ = [
    "FastRenderer",
    "RenderBackendError",
    "CAMERAS",
    "DEFAULT_CAMERA",
    "UPSIDE_DOWN",
    "has_display",
    "gl_backend",
    "check_human_rendering",
    "CameraGeometry",
    "camera_geometry",
    "crop_frame",
]

CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
DEFAULT_CAMERA = "corner2"
# Meta-World's corner cameras are mounted rotated by 180 degrees about their optical axis (world
# up maps to image down). A 180-degree rotation of the frame rights them without mirroring them
# (a vertical flip alone would swap left and right). ``tests/test_env.py`` checks this set
# against the camera poses.
UPSIDE_DOWN = frozenset({"corner", "corner2", "corner3", "corner4"})
BACKENDS = ("egl", "osmesa", "glfw")


class CameraGeometry:
    """Where a fixed camera's frames come from: the pinhole that maps world points to pixels of an
    upright :class:`FastRenderer` frame (square, ``size`` px), optionally cropped.

    ``pos`` (3,) and ``xmat`` (3, 3, columns the camera's x, y, z axes in the world; MuJoCo looks
    along -z) and ``fovy`` (degrees) come from the model; ``rotate180`` as :data:`UPSIDE_DOWN`;
    ``crop`` = ``(top, left, height, width)`` of the frame kept (``None``: all of it). Pixel
    coordinates are continuous, (0, 0) the centre of the top-left pixel of the (cropped) frame.
    """

    def __init__(self, pos: Any, xmat: Any, fovy: float, size: int, rotate180: bool,
                 crop: tuple[int, int, int, int] | None = None) -> None:
        self.pos = np.asarray(pos, dtype=np.float64).reshape(3)
        self.xmat = np.asarray(xmat, dtype=np.float64).reshape(3, 3)
        self.fovy, self.size, self.rotate180 = float(fovy), int(size), bool(rotate180)
        self.crop = None if crop is None else tuple(int(c) for c in crop)
        if self.crop is not None:
            top, left, h, w = self.crop
            if min(self.crop) < 0 or h < 1 or w < 1 or top + h > self.size or left + w > self.size:
                raise ConfigError("crop", list(self.crop), f"must be (top, left, height, width) inside the {size}-px frame")

    @property
    def focal(self) -> float:
        """The focal length in pixels."""
        return 0.5 * self.size / float(np.tan(np.deg2rad(self.fovy) / 2.0))

    @property
    def offset(self) -> tuple[int, int]:
        """``(top, left)`` of the crop in the full frame."""
        return (0, 0) if self.crop is None else (self.crop[0], self.crop[1])

    def project(self, points: Any) -> np.ndarray:
        """World points (N, 3) -> (N, 3) of ``(u, v, depth)``: column, row (cropped frame) and metres along the axis."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cam = (pts - self.pos) @ self.xmat  # coordinates in the camera's axes
        depth = -cam[:, 2]
        u = self.size / 2 + self.focal * cam[:, 0] / depth - 0.5
        v = self.size / 2 - self.focal * cam[:, 1] / depth - 0.5
        if self.rotate180:
            u, v = self.size - 1 - u, self.size - 1 - v
        top, left = self.offset
        return np.stack([u - left, v - top, depth], axis=1)

    def to_dict(self) -> dict[str, Any]:
        return {"pos": self.pos.tolist(), "xmat": self.xmat.reshape(9).tolist(), "fovy": self.fovy, "size": self.size,
                "rotate180": self.rotate180, "crop": None if self.crop is None else list(self.crop)}

    @classmethod
    def from_dict(cls, data: Any) -> "CameraGeometry":
        try:
            return cls(data["pos"], data["xmat"], data["fovy"], data["size"], data["rotate180"],
                       None if data.get("crop") is None else tuple(data["crop"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError("camera geometry", short_repr(data), f"must hold pos, xmat, fovy, size, rotate180, crop ({exc})") from None

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CameraGeometry) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return f"CameraGeometry(pos={self.pos.round(3).tolist()}, fovy={self.fovy}, size={self.size}, crop={self.crop})"


def crop_frame(image: np.ndarray, crop: Any) -> np.ndarray:
    """``image`` (H, W, ...) cut to ``crop`` = ``(top, left, height, width)`` (``None`` or empty: all of it)."""
    if not crop:
        return image
    top, left, h, w = (int(c) for c in crop)
    return np.ascontiguousarray(image[top:top + h, left:left + w])


def camera_geometry(model: Any, data: Any, camera_name: str = DEFAULT_CAMERA, size: int = 64,
                    crop: tuple[int, int, int, int] | None = None) -> CameraGeometry:
    """The :class:`CameraGeometry` of ``camera_name`` at ``data``'s pose (after ``mj_forward``) for ``size``-px frames."""
    if camera_name not in CAMERAS:
        raise ConfigError("camera_name", camera_name, f"must be one of {list(CAMERAS)}")
    cid = model.camera(camera_name).id
    return CameraGeometry(data.cam_xpos[cid], data.cam_xmat[cid], float(model.cam_fovy[cid]), size,
                          camera_name in UPSIDE_DOWN, crop)


class RenderBackendError(VLAProError, RuntimeError):
    """No OpenGL backend can render here (names ``MUJOCO_GL`` and what to set)."""


def has_display() -> bool:
    """Whether a window system is reachable (``DISPLAY`` or ``WAYLAND_DISPLAY`` is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def gl_backend() -> str:
    """The backend the first render will use: ``MUJOCO_GL`` if set, else glfw with a display, else egl."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        if chosen not in BACKENDS:
            raise RenderBackendError(f"MUJOCO_GL={chosen!r} is not one this renderer supports; use one of {list(BACKENDS)}")
        return chosen
    return "glfw" if has_display() else "egl"


def check_human_rendering() -> None:
    """Raise :class:`RenderBackendError` before GLFW is touched if no display can show a window."""
    if not has_display():
        raise RenderBackendError(
            "render_mode='human' opens a window, but no display is reachable (DISPLAY and WAYLAND_DISPLAY "
            "are unset); use render_mode='rgb_array' for offscreen frames, headless with MUJOCO_GL=egl or "
            "MUJOCO_GL=osmesa"
        )


def _context_class(backend: str) -> type:
    """MuJoCo's ``GLContext`` class for ``backend``, imported without leaving env vars changed."""
    if backend == "glfw":
        if not has_display():
            raise RenderBackendError(
                "MUJOCO_GL='glfw' needs a display (DISPLAY and WAYLAND_DISPLAY are unset); set MUJOCO_GL=egl "
                "or MUJOCO_GL=osmesa for headless rendering"
            )
        from mujoco.glfw import GLContext

        return GLContext
    before = os.environ.get("PYOPENGL_PLATFORM")
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext
    finally:
        # mujoco.egl/osmesa set PYOPENGL_PLATFORM for PyOpenGL, which has read it by now
        if before is None:
            os.environ.pop("PYOPENGL_PLATFORM", None)
    return GLContext


_INHERITED_EGL: set[int] = set()  # addresses of EGL displays initialised before this process forked


def _address(display: Any) -> int:
    return int(ctypes.cast(display, ctypes.c_void_p).value or 0)


def _mark_inherited_displays() -> None:
    """``os.register_at_fork(after_in_child=...)``: the EGL displays initialised so far are the parent's."""
    egl = sys.modules.get("mujoco.egl")
    if egl is None:
        return
    if egl.EGL_DISPLAY is not None:
        _INHERITED_EGL.add(_address(egl.EGL_DISPLAY))
        # mujoco.egl's exit handler would eglTerminate the parent's display here, which waits on
        # driver threads the child does not have; the child's own display registers its own
        atexit.unregister(egl.EGL.eglTerminate)


os.register_at_fork(after_in_child=_mark_inherited_displays)


def _egl_candidates(EGL: Any) -> list[tuple[str, Any]]:
    """Every EGL display a process could initialise: the surfaceless platform where the library offers
    it (the default GPU, or llvmpipe), then each device (``MUJOCO_EGL_DEVICE_ID``'s only, if set)."""
    out = []
    extensions = EGL.eglQueryString(EGL.EGL_NO_DISPLAY, EGL.EGL_EXTENSIONS) or b""
    if b"EGL_MESA_platform_surfaceless" in extensions:
        out.append(("surfaceless", EGL.eglGetPlatformDisplayEXT(0x31DD, None, None)))  # EGL_PLATFORM_SURFACELESS_MESA
    devices = list(EGL.eglQueryDevicesEXT())
    chosen = os.environ.get("MUJOCO_EGL_DEVICE_ID")
    if chosen is not None and chosen.strip().isdigit() and int(chosen) < len(devices):
        devices = [devices[int(chosen)]]
    out += [(f"EGL device {i}", EGL.eglGetPlatformDisplayEXT(EGL.EGL_PLATFORM_DEVICE_EXT, d, None))
            for i, d in enumerate(devices)]
    return out


def _own_egl_display() -> None:
    """Point ``mujoco.egl`` at an EGL display this process initialised, if it inherited one through fork."""
    import mujoco.egl as megl

    current = megl.EGL_DISPLAY
    if current is None or _address(current) not in _INHERITED_EGL:
        return  # none yet (mujoco.egl initialises one) or one of this process
    EGL = megl.EGL
    tried = []
    for name, display in _egl_candidates(EGL):
        if display == EGL.EGL_NO_DISPLAY or _address(display) in _INHERITED_EGL:
            tried.append(name)
            continue
        try:
            initialised = EGL.eglInitialize(display, None, None) == EGL.EGL_TRUE
        except Exception:  # PyOpenGL raises GLError on some drivers instead of returning EGL_FALSE
            initialised = False
        if initialised:
            megl.EGL_DISPLAY = display
            atexit.register(EGL.eglTerminate, display)
            return
        tried.append(name)
    raise RenderBackendError(
        f"process {os.getpid()} is a fork of a process that rendered with EGL, and every EGL display it could use "
        f"({', '.join(tried)}) was initialised before the fork (its driver threads do not survive fork, so drawing "
        "there would wait forever); start the worker processes with the 'spawn' or 'forkserver' method "
        "(e.g. gym.make_vec(..., vectorization_mode='async', vector_kwargs={'context': 'spawn'})), or render first "
        "in the children only"
    )


def _fork_safe_osmesa(cls: type, width: int, height: int) -> Any:
    """An OSMesa context whose llvmpipe rasterizes on the calling thread (``LP_NUM_THREADS=0``).

    libOSMesa keeps one screen per process, made with its first context, and a fork inherits it
    without its rasterizer threads: a child's draw would wait for them forever. Made with no
    threads, the screen has none to lose, so a forked child draws. ``LP_NUM_THREADS`` is set only
    while the context is made, and only if the user did not set it (then theirs is kept).
    """
    if "LP_NUM_THREADS" in os.environ:
        return cls(width, height)
    os.environ["LP_NUM_THREADS"] = "0"
    try:
        return cls(width, height)
    finally:
        os.environ.pop("LP_NUM_THREADS", None)


def _open_context(width: int, height: int) -> Any:
    backend = gl_backend()
    tried = [backend] if os.environ.get("MUJOCO_GL") else [backend, *(["osmesa"] if backend == "egl" else [])]
    errors = []
    for name in tried:
        try:
            cls = _context_class(name)
            if name == "egl":
                _own_egl_display()
            ctx = _fork_safe_osmesa(cls, width, height) if name == "osmesa" else cls(width, height)
            ctx.make_current()
            return ctx
        except RenderBackendError:
            raise
        except Exception as exc:  # a missing libEGL/libOSMesa or a driver refusal
            errors.append(f"{name}: {type(exc).__name__}: {exc}")
    raise RenderBackendError(
        "MuJoCo could not create an offscreen OpenGL context (" + "; ".join(errors) + "). Set MUJOCO_GL=egl "
        "(needs libEGL) or MUJOCO_GL=osmesa (needs libOSMesa) before the first render, or use obs_mode='state' "
        "and render_mode=None"
    )


_LIVE: "weakref.WeakSet[FastRenderer]" = weakref.WeakSet()
_ABANDONED: list[Any] = []  # GL objects inherited through fork: never freed in the child


def _close_all() -> None:
    # Free GL contexts while EGL is still up. Left to garbage collection at interpreter
    # teardown, MuJoCo's EGL backend prints errors from __del__. Registered after the first
    # context exists, so it runs before MuJoCo's own exit handler terminates the display.
    for renderer in list(_LIVE):
        renderer.close()


class FastRenderer:
    """Renders ``(height, width, 3)`` uint8 frames of ``model`` from one named camera.

    Args:
        model: the ``mujoco.MjModel`` to draw (its offscreen buffer is enlarged to fit).
        width, height: frame size in pixels, each in [16, 2048].
        camera_name: one of :data:`CAMERAS`.
        decorate: optional ``f(scene)`` called after the scene is built and before it is drawn,
            to add visual-only geoms (``vlapro_envs.visual`` draws distractors with it).
    """

    def __init__(
        self,
        model: Any,
        *,
        width: int = 224,
        height: int = 224,
        camera_name: str = DEFAULT_CAMERA,
        decorate: Callable[[Any], None] | None = None,
    ) -> None:
        if camera_name not in CAMERAS:
            raise ConfigError("camera_name", camera_name, f"must be one of {list(CAMERAS)}")
        for label, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 16 or value > 2048:
                raise ConfigError(label, value, "must be an int in [16, 2048]")
        model.vis.quality.offsamples = 0
        model.vis.quality.shadowsize = 0
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
        self.model = model
        self.camera_name = camera_name
        self.rotate180 = camera_name in UPSIDE_DOWN
        self.shape = (int(height), int(width), 3)
        self.decorate = decorate
        self._pid: int | None = None
        self._gl: Any = None
        self._con: Any = None
        self._scene: Any = None

    @property
    def is_open(self) -> bool:
        """Whether this process holds a GL context for this renderer."""
        return self._gl is not None and self._pid == os.getpid()

    def _open(self) -> None:
        if self._gl is not None:  # made by the process we were forked from: unusable here
            _ABANDONED.append((self._gl, self._con, self._scene))
            self._gl = self._con = self._scene = None
        height, width, _ = self.shape
        gl = _open_context(width, height)
        model = self.model
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = model.camera(self.camera_name).id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._buf = np.empty((height, width, 3), dtype=np.uint8)
        self._gl, self._pid = gl, os.getpid()
        if not _LIVE:
            atexit.unregister(_close_all)
            atexit.register(_close_all)
        _LIVE.add(self)

    def _build(self, data: Any) -> int:
        """Make the context current and build the scene of ``data`` and its decorations; returns the
        number of the scene's geoms before the decorations (those after it are :attr:`decorate`'s)."""
        if not self.is_open:
            self._open()
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._opt, self._pert, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        built = int(self._scene.ngeom)
        if self.decorate is not None:
            self.decorate(self._scene)
        return built

    def render(self, data: Any) -> np.ndarray:
        """One upright frame of ``data`` (makes the GL context on the first call in this process)."""
        self._build(data)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._buf, None, self._rect, self._con)
        # OpenGL's rows run bottom-up: flip vertically, or rotate by 180 degrees for the corner cameras
        return np.ascontiguousarray(self._buf[:, ::-1] if self.rotate180 else self._buf[::-1])

    def render_rgbd(self, data: Any) -> tuple[np.ndarray, np.ndarray]:
        """One upright frame and its depth from one draw: ``(rgb uint8 (H, W, 3), depth float32 (H, W))``,
        the depth in metres along the camera's axis (MuJoCo's depth buffer, linearised by the model's
        ``znear``/``zfar``; the far plane where nothing is drawn)."""
        rgb = self.render(data)
        height, width, _ = self.shape
        buf = np.empty((height, width), dtype=np.float32)
        mujoco.mjr_readPixels(None, buf, self._rect, self._con)
        extent = float(self.model.stat.extent)
        near, far = float(self.model.vis.map.znear) * extent, float(self.model.vis.map.zfar) * extent
        depth = near / (1.0 - buf.astype(np.float64) * (1.0 - near / far))
        return rgb, np.ascontiguousarray((depth[:, ::-1] if self.rotate180 else depth[::-1]).astype(np.float32))

    def render_segmentation(self, data: Any) -> np.ndarray:
        """What each pixel of the upright frame of ``data`` shows: int32 ``(H, W, 2)`` of ``(objid, objtype)``.

        MuJoCo's segmentation draw (``mjRND_SEGMENT`` + ``mjRND_IDCOLOR``: every scene geom flat in the
        colour of its ``segid + 1``, unlit and untextured), decoded as
        ``mujoco.Renderer.enable_segmentation_rendering`` does: ``objtype`` a ``mujoco.mjtObj``
        (``mjOBJ_GEOM``: ``objid`` is the model's geom id; ``mjOBJ_SITE``: a site id) and ``(-1, -1)``
        where nothing is drawn. The :attr:`decorate` geoms (``vlapro_envs.visual``'s distractors) read
        ``(k, mjOBJ_UNKNOWN)``, ``k`` their order of addition. The same camera, flip and pixel grid as
        :meth:`render`, so the mask aligns with its frame pixel for pixel; the scene's flags are put
        back after the draw, so later RGB frames are unchanged.
        """
        built = self._build(data)
        scene = self._scene
        for i in range(built, scene.ngeom):  # mjv_initGeom leaves segid stale: give each its own colour
            scene.geoms[i].segid = i
        flags = scene.flags.copy()
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(self._rect, scene, self._con)
        finally:
            np.copyto(scene.flags, flags)
        mujoco.mjr_readPixels(self._buf, None, self._rect, self._con)
        ids = self._buf.astype(np.int32)
        ids = ids[..., 0] + (ids[..., 1] << 8) + (ids[..., 2] << 16)  # segid + 1; 0 where nothing is drawn
        table = np.full((scene.ngeom + 1, 2), -1, dtype=np.int32)
        for i in range(scene.ngeom):
            geom = scene.geoms[i]
            if 0 <= geom.segid < scene.ngeom:
                table[geom.segid + 1] = ((i - built, int(mujoco.mjtObj.mjOBJ_UNKNOWN)) if i >= built
                                         else (geom.objid, int(geom.objtype)))
        out = table[np.where(ids <= scene.ngeom, ids, 0)]
        return np.ascontiguousarray(out[:, ::-1] if self.rotate180 else out[::-1])

    def upload_texture(self, texid: int) -> None:
        """Send ``model.tex_data`` of texture ``texid`` to the GPU (no-op before the first render)."""
        if self.is_open:
            self._gl.make_current()
            mujoco.mjr_uploadTexture(self.model, self._con, int(texid))

    def close(self) -> None:
        """Free the GL context (only one this process made)."""
        if self._gl is not None and self._pid == os.getpid():
            self._gl.make_current()
            self._con.free()
            self._gl.free()
        elif self._gl is not None:
            _ABANDONED.append((self._gl, self._con, self._scene))
        self._gl = self._con = self._scene = None
        _LIVE.discard(self)

    def __getstate__(self) -> dict[str, Any]:
        raise EnvCopyError("FastRenderer holds a GL context and does not pickle or copy; pickle the env, which rebuilds its renderer lazily")
