"""The labelled frame dataset generator for perception: every task, clean and randomised, the arm decorrelated from the objects.

A frame encoder trained on expert frames learns the hand, which sits at the object in them
(``../shared/DESIGN.md``, "Perception facts"). So each episode here moves the arm by one of
:data:`MODES`, cycled over a task's episodes:

* ``reach``: to random points of the workspace, the gripper opened or closed at random;
* ``wander``: a smooth random walk of the action (an Ornstein-Uhlenbeck process);
* ``expert_noise``: the task's scripted expert with Gaussian action noise (frames near the
  objects, with the objects moved, grasped and placed);
* ``off_path``: the expert, broken off by random reaches and resumed (the states a policy visits
  when it strays from the expert's path).

and draws one of :data:`VISUALS`: clean, the suite's ``low`` / ``medium`` (``"randomized"``) /
``high`` levels, and each axis of :mod:`vlapro_envs.visual` alone, drawn by the suite's own
:class:`~vlapro_envs.visual.VisualRandomizer` from the episode's seed. Each recorded frame is an
RGB image and (``depth=True``) its depth from the same draw
(:meth:`~vlapro_envs.rendering.FastRenderer.render_rgbd`), labelled from the simulator: hand,
object, second object and goal xyz, gripper opening, gripper-object contact, stage (the
annotation's procedural state) and success (:data:`vlapro_envs.policies.frame_shards.LABELS`);
with ``segmentation=True`` also a semantic mask (:data:`~vlapro_envs.policies.frame_shards.SEGMENTATION_CLASSES`)
from MuJoCo's segmentation draw (:meth:`~vlapro_envs.rendering.FastRenderer.render_segmentation`),
whose object, second-object and goal classes are the bodies and sites those labels are read from.

Tasks of the ``unseen`` split (the catalog's and the bimanual family's) are written with role
``"test"``: held out. Shards are ``safetensors`` written atomically through
:mod:`vlapro_envs.storage`, then ``index.json``; every episode's seed derives from the config's
seed and the task's name alone, so the same seed gives the same shard bytes, whatever other tasks
are generated, and a rerun reuses the finished shards of the same config (resumable).

Example:
    >>> import tempfile
    >>> cfg = FramesConfig(tasks=("reach",), bimanual=False, episodes=2, steps=12, every=6, size=32)
    >>> root = generate_frames(cfg, tempfile.mkdtemp() + "/frames", progress=False)
    >>> from vlapro_envs.policies.frame_shards import load_frames
    >>> load_frames(root)["rgb"].shape
    (4, 32, 32, 3)
"""

from __future__ import annotations

import json
import warnings
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

import mujoco
import numpy as np

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError, VLAProError, check_bool, check_int, check_number
from vlapro_envs.policies.frame_shards import (DEPTH_SCALE, FRAMES_FORMAT, SEGMENTATION_CLASSES, depth_to_mm,
                                                read_index)
from vlapro_envs.rendering import CAMERAS, CameraGeometry, FastRenderer, camera_geometry, crop_frame
from vlapro_envs.storage import atomic_write_bytes, atomic_write_text, dumps_json, path_lock, sha256_bytes
from vlapro_envs.visual import LEVELS, VisualConfig, VisualRandomizer

__all__ = ["FramesConfig", "MODES", "VISUALS", "FramesExistError", "generate_frames", "iter_episode", "frame_tasks"]

MODES = ("reach", "wander", "expert_noise", "off_path")
_CLEAN = asdict(LEVELS["clean"])
VISUALS: dict[str, VisualConfig] = {
    "clean": LEVELS["clean"],
    "low": LEVELS["low"],
    "medium": LEVELS["medium"],  # visual="randomized"
    "high": LEVELS["high"],
    "textures": VisualConfig(**{**_CLEAN, "textures": True}),
    "colors": VisualConfig(**{**_CLEAN, "colors": LEVELS["medium"].colors}),
    "lighting": VisualConfig(**{**_CLEAN, "lighting": LEVELS["medium"].lighting, "light_shift": LEVELS["medium"].light_shift}),
    "camera": VisualConfig(**{**_CLEAN, "camera_shift": LEVELS["medium"].camera_shift, "camera_tilt": LEVELS["medium"].camera_tilt}),
    "distractors": VisualConfig(**{**_CLEAN, "distractors": LEVELS["medium"].distractors}),
}
"""The visual conditions, in the order the ``visual`` column indexes: the levels, then each axis alone (medium strength)."""
_WORKSPACE = (np.array([-0.4, 0.4, 0.05]), np.array([0.4, 0.9, 0.3]))


class FramesExistError(VLAProError, FileExistsError):
    """The output folder holds a frame dataset of another config (or something else); pass overwrite=True / --overwrite."""


@dataclass(frozen=True)
class FramesConfig:
    """What :func:`generate_frames` writes.

    Attributes:
        tasks: catalog or bimanual task names (empty: every catalog task, plus the bimanual family
            if ``bimanual``).
        bimanual: with empty ``tasks``, also every bimanual task.
        episodes: episodes per task (modes and visual conditions cycle over them).
        steps: env steps per episode.
        every: a frame every this many steps (``steps // every`` frames per episode; the reset pose is not recorded).
        size: the rendered frame's side in pixels.
        crop: ``(top, left, height, width)`` of the rendered frame to store (empty: all of it); a
            crop to the workspace keeps the resolution where the objects are (the frames'
            :class:`~vlapro_envs.rendering.CameraGeometry`, in ``index.json``'s ``camera``, maps it back to the world).
        camera: one of :data:`vlapro_envs.rendering.CAMERAS`.
        depth: also store depth.
        segmentation: also store a semantic mask per frame (uint8 ids of
            :data:`~vlapro_envs.policies.frame_shards.SEGMENTATION_CLASSES`). Off by default; when off
            it is left out of :meth:`to_dict`, so older configs keep their fingerprints and datasets.
        visuals: names of :data:`VISUALS` to draw from (cycled over a task's episodes).
        modes: names of :data:`MODES` (cycled over a task's episodes).
        noise: the action noise's standard deviation in ``expert_noise`` / ``off_path``.
        test_split: tasks of this catalog split are held out (role ``"test"``).
        episodes_per_shard: episodes in one shard file.
        seed: the root of every episode's seed.
    """

    tasks: tuple[str, ...] = ()
    bimanual: bool = True
    episodes: int = 36
    steps: int = 150
    every: int = 10
    size: int = 64
    crop: tuple[int, ...] = ()
    camera: str = "corner2"
    depth: bool = True
    visuals: tuple[str, ...] = tuple(VISUALS)
    modes: tuple[str, ...] = MODES
    noise: float = 0.3
    test_split: str = "unseen"
    episodes_per_shard: int = 12
    seed: int = 0
    segmentation: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "visuals", tuple(self.visuals))
        object.__setattr__(self, "modes", tuple(self.modes))
        object.__setattr__(self, "crop", tuple(self.crop))
        check_bool("FramesConfig.bimanual", self.bimanual)
        check_bool("FramesConfig.depth", self.depth)
        check_bool("FramesConfig.segmentation", self.segmentation)
        check_int("FramesConfig.episodes", self.episodes, low=1)
        check_int("FramesConfig.steps", self.steps, low=1, high=499)
        check_int("FramesConfig.every", self.every, low=1, high=self.steps)
        check_int("FramesConfig.size", self.size, low=16, high=512)
        check_int("FramesConfig.episodes_per_shard", self.episodes_per_shard, low=1)
        check_int("FramesConfig.seed", self.seed, low=0)
        check_number("FramesConfig.noise", self.noise, low=0.0, high=2.0)
        if self.camera not in CAMERAS:
            raise ConfigError("FramesConfig.camera", self.camera, f"must be one of {list(CAMERAS)}")
        if self.crop:
            ok = (len(self.crop) == 4 and all(isinstance(c, int) and not isinstance(c, bool) for c in self.crop)
                  and min(self.crop) >= 0 and min(self.crop[2:]) >= 16 and self.crop[0] + self.crop[2] <= self.size
                  and self.crop[1] + self.crop[3] <= self.size)
            if not ok:
                raise ConfigError("FramesConfig.crop", list(self.crop), f"must be empty or (top, left, height, width) "
                                  f"ints, each side >= 16, inside the {self.size}-px frame")
        for field, value, allowed in (("visuals", self.visuals, tuple(VISUALS)), ("modes", self.modes, MODES)):
            bad = [v for v in value if v not in allowed]
            if bad or not value or len(set(value)) != len(value):
                raise ConfigError(f"FramesConfig.{field}", list(value), f"must be distinct names among {list(allowed)}")
        if self.test_split not in ("seen", "unseen", "pretrain"):
            raise ConfigError("FramesConfig.test_split", self.test_split, "must be one of ['seen', 'unseen', 'pretrain']")
        frame_tasks(self)  # unknown task names fail here, once

    @classmethod
    def from_dict(cls, data: Any) -> "FramesConfig":
        return from_dict(cls, data, convert={k: tuple for k in ("tasks", "visuals", "modes", "crop")})

    def geometry(self, model: Any, data: Any) -> CameraGeometry:
        """The stored frames' :class:`~vlapro_envs.rendering.CameraGeometry` in a scene of ``model`` at ``data``."""
        return camera_geometry(model, data, self.camera, self.size, self.crop or None)

    def to_dict(self) -> dict[str, Any]:
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        if not self.segmentation:  # the configs (and fingerprints) of datasets from before the field
            del out["segmentation"]
        return out


def frame_tasks(config: FramesConfig) -> list[tuple[str, bool, str]]:
    """``(name, is_bimanual, split)`` of every task ``config`` covers, in order."""
    from vlapro_envs import get_task, list_tasks
    from vlapro_envs.bimanual import get_bimanual_task, list_bimanual_tasks
    from vlapro_envs.errors import UnknownTaskError

    if not config.tasks:
        out = [(t.name, False, t.split) for t in list_tasks()]
        if config.bimanual:
            out += [(t.name, True, t.split) for t in list_bimanual_tasks()]
        return out
    out = []
    for name in config.tasks:
        if name.startswith("bimanual-"):
            out.append((name, True, get_bimanual_task(name).split))
        else:
            try:
                out.append((name, False, get_task(name).split))
            except UnknownTaskError:
                raise ConfigError("FramesConfig.tasks", name, "must be catalog task names (vlapro tasks) or "
                                  "bimanual ones (bimanual-handover, ...)") from None
    return out


# -- one episode ---------------------------------------------------------------------------------------


class _Scene:
    """One task's env, its renderer and one :class:`VisualRandomizer` per visual condition."""

    def __init__(self, task: str, bimanual: bool, config: FramesConfig) -> None:
        import gymnasium as gym

        import vlapro_envs  # noqa: F401  (registers the ids)

        self.bimanual = bimanual
        if bimanual:
            from vlapro_envs.bimanual import AGENTS, get_bimanual_task, make_expert

            spec = get_bimanual_task(task)
            self.env = gym.make(spec.env_id, max_episode_steps=None)
            sim = self.env.unwrapped.core.sim
            self.model, self.data = sim.model, sim.data
            self.primary = AGENTS.index(spec.primary)
        else:
            from vlapro_envs import get_task
            from vlapro_envs.experts import make_expert

            spec = get_task(task)
            self.env = gym.make(spec.env_id, max_episode_steps=None)
            mw = self.env.unwrapped.unwrapped_metaworld
            self.model, self.data = mw.model, mw.data
            self.primary = 0
        self.expert = make_expert(task)
        self.renderer = FastRenderer(self.model, width=config.size, height=config.size, camera_name=config.camera)
        self.visuals = [VisualRandomizer(self.model, VISUALS[v], config.camera) for v in config.visuals]
        self.kinds = _body_kinds(self.model)
        self._gripper, self._objects = _contact_sets(self.model, self.kinds)
        self._classes: tuple[np.ndarray, np.ndarray] | None = None

    def apply_visual(self, which: int, seed: int, labels: dict[str, np.ndarray]) -> None:
        rz = self.visuals[which]
        rz.apply(seed, self.data, {"hand": labels["hand"], "obj": labels["obj"], "obj2": labels["obj2"],
                                   "goal": labels["goal"]})
        for texid in rz.uploads:
            self.renderer.upload_texture(texid)
        rz.uploads.clear()
        self.renderer.decorate = rz.decorate

    def labels(self, obs: np.ndarray, info: dict[str, Any]) -> dict[str, np.ndarray]:
        o = obs
        other = None
        if self.bimanual:
            o, other = (obs[:43], obs[43:]) if self.primary == 0 else (obs[43:], obs[:43])
        d = self.data
        contact = any((int(d.contact.geom1[i]) in self._gripper and int(d.contact.geom2[i]) in self._objects)
                      or (int(d.contact.geom2[i]) in self._gripper and int(d.contact.geom1[i]) in self._objects)
                      for i in range(d.ncon))
        return {
            "hand": o[0:3], "grip": o[3:4], "obj": o[4:7], "obj_quat": o[7:11], "obj2": o[11:14], "goal": o[36:39],
            "hand2": other[0:3] if other is not None else np.zeros(3), "grip2": other[3:4] if other is not None else np.zeros(1),
            "arms": np.array([2 if self.bimanual else 1]), "contact": np.array([int(contact)]),
            "stage": np.array([int(info["stage"])]), "success": np.array([int(bool(info["success"]))]),
        }

    def resolve_classes(self, labels: dict[str, np.ndarray]) -> None:
        """The semantic class of every model geom and site, from the labels at a reset (see :func:`_classes`)."""
        self._classes = _classes(self.model, self.data, self.kinds, labels)

    def segmentation(self) -> np.ndarray:
        """The uint8 semantic mask of the current state (after :meth:`resolve_classes`)."""
        if self._classes is None:
            raise VLAProError("_Scene.segmentation: call resolve_classes(labels) after the reset first")
        seg = self.renderer.render_segmentation(self.data)
        objid, objtype = seg[..., 0], seg[..., 1]
        out = np.zeros(objid.shape, dtype=np.uint8)  # (-1, -1): nothing drawn
        for kind, table in zip((int(mujoco.mjtObj.mjOBJ_GEOM), int(mujoco.mjtObj.mjOBJ_SITE)), self._classes):
            hit = objtype == kind  # an int: against MuJoCo's enum object numpy compares pixel by pixel in Python
            out[hit] = table[objid[hit]]
        out[objtype == int(mujoco.mjtObj.mjOBJ_UNKNOWN)] = _CLASS["distractor"]  # the renderer's decorations
        return out

    def hands(self, obs: np.ndarray) -> list[np.ndarray]:
        return [obs[0:3], obs[43:46]] if self.bimanual else [obs[0:3]]

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


_CLASS = {name: i for i, name in enumerate(SEGMENTATION_CLASSES)}


def _body_kinds(model: Any) -> np.ndarray:
    """Each body's :data:`_CLASS` before the labels: ``gripper`` (the subtrees of every ``hand``
    body), ``arm`` (the rest of a robot that holds a hand), ``scene`` (the world, the table, the
    wall, the mocaps, what hangs under them) and ``fixture`` (the task's objects: every other body)."""
    hands = {b for b in range(model.nbody) if model.body(b).name.split("/")[-1] == "hand"}
    robots = {int(model.body_rootid[b]) for b in hands}
    static = {0} | {b for b in range(model.nbody) if model.body(b).name.split("/")[-1] in ("tablelink", "RetainingWall", "mocap")}
    kinds = np.full(model.nbody, _CLASS["fixture"], dtype=np.uint8)
    for b in range(model.nbody):
        up = b
        while up > 0 and up not in hands:
            up = int(model.body_parentid[up])
        root = int(model.body_rootid[b])
        kinds[b] = (_CLASS["gripper"] if up > 0 else _CLASS["arm"] if root in robots
                    else _CLASS["scene"] if b in static or root in static else _CLASS["fixture"])
    return kinds


def _contact_sets(model: Any, kinds: np.ndarray) -> tuple[set[int], set[int]]:
    """Geoms of the grippers and of the task's objects (:func:`_body_kinds`)."""
    body_kind = kinds[model.geom_bodyid]
    return ({int(g) for g in np.flatnonzero(body_kind == _CLASS["gripper"])},
            {int(g) for g in np.flatnonzero(body_kind == _CLASS["fixture"])})


_OBJECT_REACH = 0.1
"""Metres: an ``obj`` / ``obj2`` label is read from the task-object body nearest it, within this."""


def _welded_below(model: Any, top: int) -> np.ndarray:
    """Bodies of ``top``'s subtree that move with it (no joint between): a bool mask over bodies."""
    weld, parent = model.body_weldid, model.body_parentid
    out = np.zeros(model.nbody, dtype=bool)
    out[top] = True
    for b in range(top + 1, model.nbody):  # a parent's id is below its children's
        out[b] = out[parent[b]] and weld[b] == weld[top]
    return out


def _source_body(model: Any, data: Any, kinds: np.ndarray, point: np.ndarray) -> int:
    """The task-object body a label ``point`` is read from, -1 if none is within :data:`_OBJECT_REACH`:
    the one whose position, centre of mass, or a site or geom of which, is nearest, a moving body
    (one with a joint: a button, not its case) before a fixed one."""
    entities = [(data.xpos, np.arange(model.nbody)), (data.xipos, np.arange(model.nbody)),
                (data.site_xpos, model.site_bodyid), (data.geom_xpos, model.geom_bodyid)]
    fixture = kinds == _CLASS["fixture"]
    for allowed in (fixture & (model.body_weldid != 0), fixture):
        best, where = _OBJECT_REACH, -1
        for pos, owner in entities:
            dist = np.where(allowed[owner], np.linalg.norm(pos - point, axis=1), np.inf)
            if dist.size and dist.min() < best:
                best, where = float(dist.min()), int(owner[int(np.argmin(dist))])
        if where >= 0:
            return where
    return -1


def _classes(model: Any, data: Any, kinds: np.ndarray, labels: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """uint8 :data:`_CLASS` per geom and per site, the object classes from where the labels are read.

    ``obj`` (``obj2``) is read from :func:`_source_body` (Meta-World reads it off a body, site or
    geom position, a few with a fixed offset): that body and the bodies welded under it (the
    hammer's geoms hang under its free body) are ``object`` (``object2``), geoms and sites.
    ``goal`` marks the sites (to 1 mm: Meta-World's goal sites) and the bodies fixed to the world,
    with what is welded under them, whose position is the goal label (a bin, a hoop; not a part of
    the objects' own assembly, as a window's frame); a goal that is nowhere drawn has no pixel.
    ``object`` wins over ``object2`` over ``goal`` where they share a body (a handover's bar).
    """
    body = kinds.copy()
    sources = [(_source_body(model, data, kinds, np.asarray(labels[name], dtype=np.float64)), _CLASS[cls])
               for name, cls in (("obj2", "object2"), ("obj", "object")) if np.any(labels[name])]
    site = np.zeros(model.nsite, dtype=bool)
    goal = np.asarray(labels["goal"], dtype=np.float64)
    if goal.any():
        fixed = (model.body_weldid == 0) & (kinds != _CLASS["arm"]) & (kinds != _CLASS["gripper"])
        site = fixed[model.site_bodyid] & (np.linalg.norm(data.site_xpos - goal, axis=1) < 1e-3)
        near = np.minimum(*(np.linalg.norm(pos - goal, axis=1) for pos in (data.xpos, data.xipos))) < 1e-3
        own = np.isin(model.body_rootid, [model.body_rootid[b] for b, _ in sources if b >= 0])
        for b in np.flatnonzero(fixed & near & ~own & (kinds == _CLASS["fixture"])):
            body[_welded_below(model, int(b))] = _CLASS["goal"]
    for b, cls in sources:
        if b >= 0:
            body[_welded_below(model, b)] = cls
    sites = body[model.site_bodyid]
    sites[site & (sites != _CLASS["object"]) & (sites != _CLASS["object2"])] = _CLASS["goal"]
    return body[model.geom_bodyid], sites


class _Driver:
    """The arm motion of one episode (one of :data:`MODES`), from its own generator."""

    def __init__(self, mode: str, scene: _Scene, rng: np.random.Generator, noise: float) -> None:
        self.mode, self.scene, self.rng, self.noise = mode, scene, rng, noise
        self.arms = 2 if scene.bimanual else 1
        self.targets = [self._target() for _ in range(self.arms)]
        self.grips = list(rng.choice([-1.0, 1.0], self.arms))
        self.timers = [0] * self.arms
        self.walk = np.zeros(4 * self.arms)
        self.phase, self.left = "expert", int(rng.integers(10, 40))
        scene.expert.reset()

    def _target(self) -> np.ndarray:
        return self.rng.uniform(*_WORKSPACE)

    def _reach(self, obs: np.ndarray) -> np.ndarray:
        out = []
        for i, hand in enumerate(self.scene.hands(obs)):
            self.timers[i] += 1
            if np.linalg.norm(hand - self.targets[i]) < 0.02 or self.timers[i] > 40:
                self.targets[i], self.timers[i] = self._target(), 0
                self.grips[i] = float(self.rng.choice([-1.0, 1.0]))
            out += [*np.clip(10.0 * (self.targets[i] - hand), -1, 1), self.grips[i]]
        return np.array(out)

    def _noisy_expert(self, obs: np.ndarray) -> np.ndarray:
        a = np.asarray(self.scene.expert(obs), dtype=np.float64) + self.rng.normal(0, self.noise, 4 * self.arms)
        return a

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.mode == "reach":
            a = self._reach(obs)
        elif self.mode == "wander":
            self.walk = 0.8 * self.walk + 0.45 * self.rng.normal(size=self.walk.shape)
            a = self.walk
        elif self.mode == "expert_noise":
            a = self._noisy_expert(obs)
        else:  # off_path: the expert, broken off by random reaches; it restarts from where the arm is
            self.left -= 1
            if self.left <= 0:
                self.phase = "reach" if self.phase == "expert" else "expert"
                self.left = int(self.rng.integers(10, 30)) if self.phase == "reach" else int(self.rng.integers(10, 40))
                self.targets = [self._target() for _ in range(self.arms)]
            a = self._reach(obs) if self.phase == "reach" else self._noisy_expert(obs)
        return np.clip(a, -1.0, 1.0)


def _episode_seed(config: FramesConfig, task: str, episode: int) -> int:
    seq = np.random.SeedSequence([config.seed, zlib.crc32(task.encode()), episode])
    return int(seq.generate_state(1, np.uint64)[0] >> np.uint64(1))


def iter_episode(scene: _Scene, config: FramesConfig, task: str, episode: int) -> Iterator[dict[str, np.ndarray]]:
    """The recorded frames of one episode: dicts of :data:`~vlapro_envs.policies.frame_shards.LABELS`
    arrays (one row each). The scene's env is at the frame's state when it is yielded."""
    seed = _episode_seed(config, task, episode)
    rng = np.random.default_rng(seed)
    mode, visual = episode % len(config.modes), episode % len(config.visuals)
    obs, info = scene.env.reset(seed=seed % (2**31))
    labels = scene.labels(obs, info)
    scene.apply_visual(visual, seed, labels)
    if config.segmentation:
        scene.resolve_classes(labels)
    driver = _Driver(config.modes[mode], scene, rng, config.noise)
    for t in range(1, config.steps + 1):
        obs, _, _, _, info = scene.env.step(driver(obs).astype(np.float32))
        if t % config.every:
            continue
        row = scene.labels(obs, info)
        if config.depth:
            rgb, depth = scene.renderer.render_rgbd(scene.data)
            row["depth"] = crop_frame(depth_to_mm(depth), config.crop)
        else:
            rgb = scene.renderer.render(scene.data)
        rgb = crop_frame(rgb, config.crop)
        if config.segmentation:
            row["segmentation"] = crop_frame(scene.segmentation(), config.crop)
        row.update(rgb=rgb, episode=np.array([episode]), step=np.array([t]), mode=np.array([mode]),
                   visual=np.array([visual]))
        yield row


_DTYPES = {"rgb": np.uint8, "depth": np.uint16, "segmentation": np.uint8, "arms": np.uint8, "contact": np.uint8,
           "stage": np.int16, "success": np.uint8, "episode": np.int32, "step": np.int16, "mode": np.uint8,
           "visual": np.uint8}
_SCALARS = ("grip", "grip2", "arms", "contact", "stage", "success", "episode", "step", "mode", "visual")


def _stack(rows: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    out = {}
    for key in rows[0]:
        arr = np.stack([r[key] for r in rows]).astype(_DTYPES.get(key, np.float32))
        out[key] = np.ascontiguousarray(arr.reshape(len(rows)) if key in _SCALARS else arr)
    return out


# -- the dataset -----------------------------------------------------------------------------------------


def _fingerprint(config: FramesConfig, task: str) -> str:
    d = config.to_dict()
    d.pop("tasks")
    d.pop("bimanual")
    return sha256_bytes(json.dumps({"format": FRAMES_FORMAT, "task": task, **d}, sort_keys=True).encode())[:16]


def _existing_shard(path: Path, fingerprint: str) -> dict[str, Any] | None:
    """The index entry of a finished shard at ``path`` written by the same config, else None."""
    from safetensors import safe_open

    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = json.loads((f.metadata() or {}).get("vlapro", "{}"))
            frames = int(f.get_slice("rgb").get_shape()[0])
    except Exception:  # a foreign or damaged file: regenerate it
        return None
    if meta.get("fingerprint") != fingerprint:
        return None
    return {"frames": frames, "sha256": sha256_bytes(path.read_bytes())}


def generate_frames(config: FramesConfig, out: str | Path, *, overwrite: bool = False, progress: bool = True) -> Path:
    """Write the dataset of ``config`` to folder ``out`` (shards, then ``index.json``); returns ``out``.

    Resumable: a rerun with the same config keeps every finished shard. A folder holding a dataset
    of another config, or files that are not a dataset, raises :class:`FramesExistError` unless
    ``overwrite`` (then its shards are rewritten).
    """
    from safetensors.numpy import save
    from tqdm.auto import tqdm

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FramesExistError(f"{out}: is a file, not a frame dataset folder; choose another --out")
    if out.is_dir() and not overwrite:
        if (out / "index.json").is_file():
            old = read_index(out)["config"]
            if old != config.to_dict():
                raise FramesExistError(f"{out}: holds a frame dataset of another config; pass --overwrite to replace "
                                       "it, or choose another --out")
        elif any(p.name not in ("shards",) and not p.name.startswith(".") for p in out.iterdir()):
            raise FramesExistError(f"{out}: is a folder that holds no frame dataset (no index.json); refusing to "
                                   "write into it: choose an empty or new --out")
    tasks = frame_tasks(config)
    per_ep = config.steps // config.every
    index: dict[str, Any] = {"format": FRAMES_FORMAT, "config": config.to_dict(), "labels": None,
                             "visuals": {k: VISUALS[k].to_dict() for k in config.visuals}, "modes": list(config.modes),
                             "frames_per_episode": per_ep, "depth_scale": DEPTH_SCALE, "tasks": {}, "shards": []}
    from vlapro_envs.policies.frame_shards import LABELS

    index["labels"] = {k: v for k, v in LABELS.items()
                       if (k != "depth" or config.depth) and (k != "segmentation" or config.segmentation)}
    if config.segmentation:
        index["segmentation_classes"] = dict(SEGMENTATION_CLASSES)
    bar = tqdm(total=len(tasks) * config.episodes, desc="frames", unit="ep", disable=not progress)
    with path_lock(out, "a frame dataset"), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")  # Meta-World's experts
        (out / "shards").mkdir(parents=True, exist_ok=True)
        for name, bimanual, split in tasks:
            role = "test" if split == config.test_split else "train"
            fingerprint = _fingerprint(config, name)
            scene = None
            entry = {"bimanual": bimanual, "split": split, "role": role,
                     "procedural_states": _procedural_states(name, bimanual)}
            try:
                for first in range(0, config.episodes, config.episodes_per_shard):
                    eps = list(range(first, min(first + config.episodes_per_shard, config.episodes)))
                    rel = f"shards/{name}-{first // config.episodes_per_shard:04d}.safetensors"
                    done = None if overwrite else _existing_shard(out / rel, fingerprint)
                    if done is None:
                        scene = scene or _Scene(name, bimanual, config)
                        rows = [row for ep in eps for row in iter_episode(scene, config, name, ep)]
                        # one metadata key: safetensors writes several in a random order (same seed, same bytes)
                        meta = json.dumps({"format": FRAMES_FORMAT, "fingerprint": fingerprint, "task": name}, sort_keys=True)
                        data = save(_stack(rows), metadata={"vlapro": meta})
                        atomic_write_bytes(out / rel, data)
                        done = {"frames": len(rows), "sha256": sha256_bytes(data)}
                    index["shards"].append({"file": rel, "task": name, "role": role, "episodes": [eps[0], eps[-1] + 1],
                                            "seeds": [_episode_seed(config, name, e) for e in eps], **done})
                    bar.update(len(eps))
            finally:
                if scene is not None:
                    scene.close()
            index["tasks"][name] = entry
        index["camera"] = _nominal_geometry(config, tasks)
        atomic_write_text(out / "index.json", dumps_json(index))
    bar.close()
    return out


def _nominal_geometry(config: FramesConfig, tasks: list[tuple[str, bool, str]]) -> dict[str, Any] | None:
    """The camera of the frames without the ``camera`` visual axis (its jitter moves it per episode):
    the first single-arm task's, after a reset. ``None`` when every task is bimanual."""
    name = next((n for n, bimanual, _ in tasks if not bimanual), None)
    if name is None:
        return None
    import gymnasium as gym

    from vlapro_envs import get_task

    env = gym.make(get_task(name).env_id)
    try:
        env.reset(seed=0)
        mw = env.unwrapped.unwrapped_metaworld
        return config.geometry(mw.model, mw.data).to_dict()
    finally:
        env.close()


def _procedural_states(task: str, bimanual: bool) -> list[dict[str, Any]]:
    if bimanual:
        from vlapro_envs.bimanual import get_bimanual_task

        spec = get_bimanual_task(task)
        return [s.to_dict() for s in spec.arms[spec.primary].procedural_states]
    from vlapro_envs import get_task

    return [s.to_dict() for s in get_task(task).procedural_states]
