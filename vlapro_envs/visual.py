"""Seeded visual domain randomisation (RoboTwin 2.0 style) that leaves physics, annotation and success untouched.

``gym.make(id, visual="randomized")`` (or a level, or a dict of per-axis overrides) redraws, at
every reset and from the episode's seed alone:

* **textures**: procedural floor and table textures (checks, stripes, noise, gradients, tinted wood);
* **colours**: the floor, table and wall materials' colours;
* **lighting**: each light's intensity, position and direction, and the headlight;
* **camera**: the rendering camera's pose, within a few centimetres and degrees;
* **distractors**: a few coloured primitives on the table, drawn only in the rendered scene
  (they are not in the MuJoCo model, so nothing can collide with them), placed clear of every
  task object and of the hand's straight path to the object and the goal.

Every axis edits only what MuJoCo uses for drawing (material and geom colours, textures, lights,
the camera) or the rendered scene; nothing the simulator integrates, the observation's state or
the annotation reads. So with the same seed, a randomised env's states, rewards, stages and
successes equal the clean env's bit for bit (``tests/test_visual.py`` checks it;
``benchmarks/bench_visual.py`` runs every expert under it). The visual draws come from their own
generator, derived from the episode's seed without consuming the env's, so randomising changes
no later episode either.

Example:
    >>> import gymnasium as gym, numpy as np, vlapro_envs
    >>> clean = gym.make("VLAPro/reach-v0", obs_mode="pixels", width=64, height=64)
    >>> rand = gym.make("VLAPro/reach-v0", obs_mode="pixels", width=64, height=64, visual="randomized")
    >>> a, b = clean.reset(seed=0)[0], rand.reset(seed=0)[0]
    >>> bool(np.abs(a.astype(int) - b).mean() > 5)            # another look
    True
    >>> again = gym.make("VLAPro/reach-v0", obs_mode="pixels", width=64, height=64, visual="randomized")
    >>> bool(np.array_equal(b, again.reset(seed=0)[0]))       # the same seed, the same frame
    True
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from vlapro_envs.errors import ConfigError, check_bool, check_int, check_number, short_repr

__all__ = ["VisualConfig", "VisualRandomizer", "LEVELS", "resolve_visual"]

_SALT = 0x5649_5355  # "VISU": the visual generator's stream, apart from the env's own draws
_MATERIALS = ("basic_floor", "table_wood", "table_col", "wall_metal")
_TEXTURES = ("T_table", "T_floor")
_TABLE_X = (-0.45, 0.45)
_TABLE_Y = (0.35, 0.92)
_KEEP_AWAY = 0.06
"""Metres (x-y) kept between a distractor's edge and any task object's bounding circle."""
_PATH_AWAY = 0.07
"""Metres (x-y) kept between a distractor's edge and the hand->object and object->goal segments."""


@dataclass(frozen=True)
class VisualConfig:
    """How strongly each axis is randomised (0 / False / 0 distractors: that axis off).

    Attributes:
        textures: draw procedural floor and table textures.
        colors: relative jitter of the floor/table/wall material colours (0.3: +-30 %).
        lighting: relative jitter of light intensities (0.4: +-40 %).
        light_shift: metres each light moves (and its direction tilts by about that many radians).
        camera_shift: metres the camera moves along each axis (RoboTwin 2.0: a few cm).
        camera_tilt: degrees the camera turns about a random axis.
        distractors: how many distractor objects to place (fewer if the table is crowded).
    """

    textures: bool = True
    colors: float = 0.3
    lighting: float = 0.4
    light_shift: float = 0.3
    camera_shift: float = 0.02
    camera_tilt: float = 3.0
    distractors: int = 3

    def __post_init__(self) -> None:
        check_bool("VisualConfig.textures", self.textures)
        for name, high in (("colors", 1.0), ("lighting", 0.9), ("light_shift", 1.0), ("camera_shift", 0.1),
                           ("camera_tilt", 15.0)):
            check_number(f"VisualConfig.{name}", getattr(self, name), low=0.0, high=high)
        check_int("VisualConfig.distractors", self.distractors, low=0, high=12)

    @property
    def is_clean(self) -> bool:
        return not self.textures and self.distractors == 0 and not any(
            getattr(self, f) for f in ("colors", "lighting", "light_shift", "camera_shift", "camera_tilt"))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_OFF = dict(textures=False, colors=0.0, lighting=0.0, light_shift=0.0, camera_shift=0.0, camera_tilt=0.0, distractors=0)
LEVELS: dict[str, VisualConfig] = {
    "clean": VisualConfig(**_OFF),
    "low": VisualConfig(textures=False, colors=0.15, lighting=0.2, light_shift=0.15, camera_shift=0.01,
                        camera_tilt=1.5, distractors=1),
    "medium": VisualConfig(),
    "high": VisualConfig(textures=True, colors=0.5, lighting=0.6, light_shift=0.5, camera_shift=0.04,
                         camera_tilt=6.0, distractors=6),
}
"""Named levels; ``"randomized"`` means ``"medium"``."""
_ALIASES = {"randomized": "medium", "none": "clean"}


def resolve_visual(visual: Any) -> VisualConfig | None:
    """``None``/``"clean"`` -> ``None``; a level name, a :class:`VisualConfig`, or a dict
    ``{"level": name, <axis>: value, ...}`` (per-axis overrides of a level, ``"medium"`` if none
    is named) -> the config. Anything else raises :class:`~vlapro_envs.errors.ConfigError`.

    Example:
        >>> resolve_visual({"level": "high", "distractors": 0}).camera_tilt
        6.0
        >>> resolve_visual("clean") is None
        True
    """
    if visual is None:
        return None
    allowed = sorted([*LEVELS, *_ALIASES])
    if isinstance(visual, VisualConfig):
        config = visual
    elif isinstance(visual, str):
        name = _ALIASES.get(visual, visual)
        if name not in LEVELS:
            raise ConfigError("visual", visual, f"must be None, a VisualConfig, a dict of axes, or one of {allowed}")
        config = LEVELS[name]
    elif isinstance(visual, dict):
        overrides = dict(visual)
        level = overrides.pop("level", "medium")
        name = _ALIASES.get(level, level) if isinstance(level, str) else None
        if name not in LEVELS:
            raise ConfigError("visual['level']", level, f"must be one of {allowed}")
        fields = {f.name for f in dataclasses.fields(VisualConfig)}
        unknown = sorted(map(str, set(overrides) - fields))
        if unknown:
            raise ConfigError("visual", visual, f"has unknown axes {unknown}; the axes are {sorted(fields)} (and 'level')")
        config = dataclasses.replace(LEVELS[name], **overrides)
    else:
        raise ConfigError("visual", visual, f"must be None, a VisualConfig, a dict of axes, or one of {allowed}")
    return None if config.is_clean else config


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A procedural RGB texture (uint8, ``height x width x 3``): one of five pattern families."""
    c1, c2 = rng.uniform(0.15, 0.95, 3), rng.uniform(0.15, 0.95, 3)
    kind = int(rng.integers(5))
    yy, xx = np.mgrid[0:height, 0:width]
    if kind == 0:  # checks
        cell = int(rng.integers(16, 96))
        mask = ((yy // cell + xx // cell) % 2).astype(np.float64)
    elif kind == 1:  # stripes at an angle
        angle, period = rng.uniform(0, np.pi), rng.uniform(12, 80)
        mask = (np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * 2 * np.pi / period) > 0).astype(np.float64)
    elif kind == 2:  # smooth value noise
        coarse = rng.uniform(0, 1, (int(rng.integers(4, 16)),) * 2)
        reps = (-(-height // coarse.shape[0]), -(-width // coarse.shape[1]))
        mask = np.kron(coarse, np.ones(reps))[:height, :width]
    elif kind == 3:  # gradient
        angle = rng.uniform(0, 2 * np.pi)
        g = xx * np.cos(angle) + yy * np.sin(angle)
        mask = (g - g.min()) / max(float(np.ptp(g)), 1.0)
    else:  # speckle
        mask = (rng.uniform(0, 1, (height, width)) > rng.uniform(0.3, 0.7)).astype(np.float64)
    rgb = c1[None, None] * (1 - mask[..., None]) + c2[None, None] * mask[..., None]
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


class VisualRandomizer:
    """Applies a :class:`VisualConfig` to one Meta-World model, per episode, from a seed.

    Args:
        model: the env's ``MjModel`` (its drawing fields are edited in place).
        config: the axes and strengths.
        camera_name: the camera that renders (the one whose pose is jittered).
    """

    _GEOM_TYPES = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CYLINDER,
                   mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_ELLIPSOID)

    def __init__(self, model: Any, config: VisualConfig, camera_name: str) -> None:
        self.model, self.config = model, config
        self._mats = [model.material(n).id for n in _MATERIALS if _has(model.material, n)]
        self._texs = [model.texture(n).id for n in _TEXTURES if _has(model.texture, n)]
        self._cam = model.camera(camera_name).id
        self._orig = {
            "mat_rgba": model.mat_rgba.copy(),
            "light_diffuse": model.light_diffuse.copy(), "light_ambient": model.light_ambient.copy(),
            "light_pos": model.light_pos.copy(), "light_dir": model.light_dir.copy(),
            "head_diffuse": np.array(model.vis.headlight.diffuse), "head_ambient": np.array(model.vis.headlight.ambient),
            "cam_pos": model.cam_pos[self._cam].copy(), "cam_quat": model.cam_quat[self._cam].copy(),
            "tex": {t: self._tex_view(t).copy() for t in self._texs},
        }
        self.seed: int | None = None
        self.distractors: list[dict[str, Any]] = []
        self.uploads: list[int] = []
        """Textures edited since the renderer last uploaded them (the env's renderer drains it)."""

    def _tex_view(self, texid: int) -> np.ndarray:
        m = self.model
        adr, h, w, c = m.tex_adr[texid], m.tex_height[texid], m.tex_width[texid], m.tex_nchannel[texid]
        return m.tex_data[adr: adr + h * w * c].reshape(h, w, c)

    def _streams(self, seed: int) -> list[np.random.Generator]:
        return [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), _SALT]).spawn(5)]

    # -- per episode -----------------------------------------------------------------------
    def apply(self, seed: int, data: Any, points: dict[str, np.ndarray]) -> None:
        """Redraw every axis for the episode of ``seed``; ``points`` holds the task's start points
        (``hand``, ``obj``, ``obj2``, ``goal``) the distractors keep clear of."""
        self._apply_model(seed)
        rng = self._streams(seed)[4]
        self.distractors = self._place(rng, data, points) if self.config.distractors else []
        mujoco.mj_camlight(self.model, data)  # the camera and lights moved: refresh their world poses

    def _apply_model(self, seed: int) -> None:
        cfg, m, o = self.config, self.model, self._orig
        tex_rng, col_rng, light_rng, cam_rng, _ = self._streams(seed)
        self.seed = int(seed)
        # textures
        for t in self._texs:
            view = self._tex_view(t)
            if cfg.textures:
                h, w, c = view.shape
                k = max(1, min(h, w) // 256)  # drawn at <= 256 px, then scaled up (a reset stays cheap)
                img = _texture(tex_rng, -(-h // k), -(-w // k))
                img = np.repeat(np.repeat(img, k, axis=0), k, axis=1)[:h, :w]
                if int(tex_rng.integers(4)) == 0:  # sometimes the stock texture, recoloured
                    img = np.clip(o["tex"][t][..., :3] * tex_rng.uniform(0.5, 1.3, 3), 0, 255).astype(np.uint8)
                view[..., :3] = img
            else:
                view[...] = o["tex"][t]
            self.uploads.append(t)
        # colours
        m.mat_rgba[:] = o["mat_rgba"]
        if cfg.colors:
            for mat in self._mats:
                jitter = col_rng.uniform(1 - cfg.colors, 1 + cfg.colors, 3)
                m.mat_rgba[mat, :3] = np.clip(o["mat_rgba"][mat, :3] * jitter, 0, 1)
        # lighting
        m.light_diffuse[:] = o["light_diffuse"]
        m.light_ambient[:] = o["light_ambient"]
        m.light_pos[:] = o["light_pos"]
        m.light_dir[:] = o["light_dir"]
        m.vis.headlight.diffuse[:] = o["head_diffuse"]
        m.vis.headlight.ambient[:] = o["head_ambient"]
        if cfg.lighting or cfg.light_shift:
            n = m.nlight
            scale = light_rng.uniform(1 - cfg.lighting, 1 + cfg.lighting, (n, 1))
            m.light_diffuse[:] = np.clip(o["light_diffuse"] * scale, 0, 1)
            m.light_ambient[:] = np.clip(o["light_ambient"] + light_rng.uniform(0, cfg.lighting * 0.2, (n, 1)), 0, 1)
            m.light_pos[:] = o["light_pos"] + light_rng.uniform(-cfg.light_shift, cfg.light_shift, (n, 3))
            d = o["light_dir"] + light_rng.uniform(-cfg.light_shift, cfg.light_shift, (n, 3))
            m.light_dir[:] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
            head = light_rng.uniform(1 - cfg.lighting, 1 + cfg.lighting)
            m.vis.headlight.diffuse[:] = np.clip(o["head_diffuse"] * head, 0, 1)
            m.vis.headlight.ambient[:] = np.clip(o["head_ambient"] * head, 0, 1)
        # camera
        m.cam_pos[self._cam] = o["cam_pos"] + cam_rng.uniform(-cfg.camera_shift, cfg.camera_shift, 3)
        axis = cam_rng.normal(size=3)
        axis /= max(float(np.linalg.norm(axis)), 1e-9)
        angle = math.radians(cam_rng.uniform(-cfg.camera_tilt, cfg.camera_tilt))
        turn = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
        m.cam_quat[self._cam] = _quat_mul(turn, o["cam_quat"])

    def _place(self, rng: np.random.Generator, data: Any, points: dict[str, np.ndarray]) -> list[dict[str, Any]]:
        m = self.model
        fixed = {0, *(int(m.body_rootid[m.body(b).id]) for b in ("base", "tablelink", "RetainingWall", "mocap") if _has(m.body, b))}
        keep = []  # (x, y, radius) of every task object geom above the table (not world, robot, table)
        for g in range(m.ngeom):
            if int(m.body_rootid[m.geom_bodyid[g]]) in fixed:
                continue
            pos = data.geom_xpos[g]
            if pos[2] > -0.05:
                keep.append((pos[0], pos[1], float(m.geom_rbound[g]) if m.geom_rbound[g] > 0 else 0.05))
        hand, obj, goal = (np.asarray(points.get(k, np.zeros(3)))[:2] for k in ("hand", "obj", "goal"))
        segments = [(hand, obj), (obj, goal)]
        for k in ("obj2",):
            p = points.get(k)
            if p is not None and np.any(p):
                keep.append((float(p[0]), float(p[1]), 0.05))
        placed: list[dict[str, Any]] = []
        for _ in range(200):
            if len(placed) == self.config.distractors:
                break
            kind = self._GEOM_TYPES[int(rng.integers(len(self._GEOM_TYPES)))]
            half = rng.uniform(0.015, 0.035, 3)
            if kind in (mujoco.mjtGeom.mjGEOM_SPHERE,):
                half[:] = half[0]
            elif kind in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
                half[1] = half[0]
            radius = float(np.hypot(half[0], half[1])) if kind == mujoco.mjtGeom.mjGEOM_BOX else float(max(half[0], half[1]))
            xy = np.array([rng.uniform(*_TABLE_X), rng.uniform(*_TABLE_Y)])
            if any(np.hypot(xy[0] - x, xy[1] - y) < r + radius + _KEEP_AWAY for x, y, r in keep):
                continue
            if any(_segment_distance(xy, a, b) < radius + _PATH_AWAY for a, b in segments):
                continue
            if any(np.hypot(*(xy - d["pos"][:2])) < radius + d["radius"] + 0.02 for d in placed):
                continue
            if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                z = half[0] + half[2]
            elif kind in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
                z = half[2]
            else:
                z = half[0]
            yaw = rng.uniform(0, np.pi)
            c, s = math.cos(yaw), math.sin(yaw)
            mat = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)
            size = {mujoco.mjtGeom.mjGEOM_SPHERE: [half[0], 0, 0], mujoco.mjtGeom.mjGEOM_CYLINDER: [half[0], half[2], 0],
                    mujoco.mjtGeom.mjGEOM_CAPSULE: [half[0], half[2], 0]}.get(kind, list(half))
            placed.append({"type": int(kind), "size": np.asarray(size, dtype=np.float64),
                           "pos": np.array([xy[0], xy[1], z]), "mat": mat.reshape(-1),
                           "rgba": np.concatenate([rng.uniform(0.05, 1.0, 3), [1.0]]).astype(np.float32),
                           "radius": radius})
        return placed

    # -- rendering and copying -------------------------------------------------------------
    def decorate(self, scene: Any) -> None:
        """Add this episode's distractors to a built ``MjvScene`` (the renderer calls it)."""
        for d in self.distractors:
            if scene.ngeom >= scene.maxgeom:
                return
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], d["type"], d["size"], d["pos"], d["mat"], d["rgba"])
            scene.ngeom += 1

    def state(self) -> dict[str, Any]:
        """What reproduces this episode's look: the seed and the distractors as placed."""
        return {"seed": self.seed, "distractors": [dict(d) for d in self.distractors]}

    def set_state(self, state: dict[str, Any]) -> None:
        if state.get("seed") is not None:
            self._apply_model(state["seed"])
        self.distractors = [dict(d) for d in state.get("distractors", [])]


def _has(accessor: Any, name: str) -> bool:
    try:
        accessor(name)
        return True
    except KeyError:
        return False


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom < 1e-12 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
    return float(np.linalg.norm(p - (a + t * ab)))


def describe(visual: Any) -> str:
    """One line naming a visual option (for reports)."""
    config = resolve_visual(visual)
    return "clean" if config is None else short_repr(config.to_dict(), limit=300)
