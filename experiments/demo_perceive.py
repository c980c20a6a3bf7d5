"""Demonstrations as a pixel policy sees them: each recorded episode replayed with its object and goal read from frames.

:func:`perceive_demos` replays every episode of a task's recorded dataset
(:mod:`vlapro_envs.experiments.demos`: ``reset(seed=...)``, then the expert's recorded actions;
the physics is deterministic, so the replay is the recording, checked at every step) in an env
wrapped in :class:`~vlapro_envs.wrappers.perceived_state.PerceivedStateWrapper`, and writes a
new Minari dataset of the same episodes whose observations are what the wrapper returns: the
perception backbone's object and goal read from the env's RGB-D frame, proprioception, and with
``privileged="zero"`` (the default) nothing else the simulator knows. Actions, rewards, stages
and procedural states are the recording's. A policy trained on these demos reads the frozen
backbone's features (its keypoints back-projected to the world: the object's and the goal's xyz)
instead of the simulator's state, and is evaluated behind the same wrapper
(``vlapro eval --train-on perceived``), so nothing privileged reaches it at training or at inference.

``visual`` sets the frames' visual condition per episode: ``None`` (clean), a level of
:mod:`vlapro_envs.visual` (``"randomized"``...), or a sequence of them cycled over the episodes
(the default :data:`TRAIN_VISUALS` alternates clean and ``"randomized"``: the backbone's errors of
both conditions are in the training data, as domain randomisation has it). Visual randomisation
never touches the physics: the replay check holds under every level.

Datasets are written atomically (one per task, :func:`.minari_format.build_dataset`); a dataset
already perceived with the same source seeds, backbone and settings is kept (a rerun resumes), one
perceived otherwise is refused unless ``overwrite``.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import VLAProError

from vlapro_envs.wrappers.perceived_state import BACKBONE_SLOTS, READ_BY_DEFAULT

from .demo_errors import DatasetExistsError, DemosArgumentError, DemosError
from .minari_format import (build_dataset, clean_leftovers, dataset_folder_metadata, dataset_id, dataset_metadata,
                            resolve_root)

__all__ = ["perceive_demos", "PerceiveSummary", "ReplayMismatchError", "ObservationError", "TRAIN_VISUALS",
           "observation_block", "demos_observation", "replay_episode", "backbone", "perceived_folder"]

TRAIN_VISUALS: tuple[str | None, ...] = (None, "randomized")
"""The default visual conditions of perceived demos, cycled over episodes: clean, then ``visual="randomized"``."""


PROPRIO = [*BACKBONE_SLOTS["hand"], *BACKBONE_SLOTS["grip"]]
"""Meta-World state slots of proprioception (hand xyz, gripper) that a replay must reproduce exactly."""


class ObservationError(DemosError, ValueError):
    """Demos that observe something else than asked, or a mix of observations (:func:`demos_observation`)."""


class ReplayMismatchError(DemosError, RuntimeError):
    """A recorded episode did not replay to its recorded states (the env or its version changed since recording)."""


@dataclass
class PerceiveSummary:
    """What :func:`perceive_demos` did for one task."""

    task: str
    path: Path
    episodes: int
    env_steps: int
    skipped_existing: bool
    median_error_cm: dict[str, float]
    wall_s: float


def backbone(perception: Any) -> tuple[Any, str, str]:
    """``(model, name, sha256 of its weights)`` for ``"default"``, a checkpoint folder, or a loaded model."""
    from vlapro_envs.policies.perception import DEFAULT_PERCEPTION, Perception, default_perception, load_perception

    if isinstance(perception, Perception):
        return perception, "in-memory", "unknown"
    if not isinstance(perception, (str, os.PathLike)) or not str(perception):
        raise DemosArgumentError(f"perception must be 'default', a perception checkpoint folder or a Perception, "
                                 f"got {perception!r}")
    if str(perception) == "default":
        from importlib.resources import files

        folder = Path(str(files("vlapro_envs").joinpath(DEFAULT_PERCEPTION)))
    else:
        folder = Path(perception)
    model = default_perception() if str(perception) == "default" else load_perception(folder)
    digest = hashlib.sha256((folder / "perception.safetensors").read_bytes()).hexdigest()
    return model, str(perception), digest


def perceived_folder(perception: Any, base: str = "perceived") -> str:
    """The folder name under a root of the runs trained on demos ``perception`` perceived: ``base`` for the
    shipped backbone (``"default"``), ``<base>-<first 12 hex of its weights' sha256>`` for any other, so the
    rows of two backbones never share (or overwrite) perceived demos and runs."""
    if str(perception) == "default":
        return base
    return f"{base}-{backbone(perception)[2][:12]}"


def observation_block(perception: str, sha256: str, visual: Sequence[str | None], privileged: str) -> dict[str, Any]:
    """What a perceived dataset's observations are (its metadata's ``vlapro.recording.observation``)."""
    return {"kind": "perceived", "perception": perception, "perception_sha256": sha256,
            "visual": [v for v in visual], "privileged": privileged}


def demos_observation(tasks: Sequence[str], root: str | Path, *, perceived: bool = False) -> dict[str, Any] | None:
    """What the tasks' demos under ``root`` observe: their recording's ``observation`` block
    (:func:`observation_block`), ``None`` for the simulator's state.

    The tasks' demos must all observe the same. ``perceived=True`` also requires every dataset to exist and to be
    perceived with ``privileged="zero"`` (the backbone's object and goal, proprioception, nothing else of the
    simulator). Raises :class:`ObservationError` otherwise, naming the dataset and the command that makes it.
    """
    from .minari_format import dataset_path

    blocks = []
    for t in tasks:
        path = dataset_path(t, root)
        if not (path / "data" / "metadata.json").is_file():
            if perceived:
                raise ObservationError(f"{path} holds no demos of {t!r}; record them, then perceive them "
                                       f"(vlapro_envs.experiments.demo_perceive.perceive_demos, privileged='zero') "
                                       f"into {root}")
            blocks.append(None)
            continue
        block = dataset_folder_metadata(path).get("vlapro", {}).get("recording", {}).get("observation")
        if perceived and (not isinstance(block, Mapping) or block.get("kind") != "perceived"
                          or block.get("privileged") != "zero"):
            raise ObservationError(f"{path} observes {block or 'the simulator state'}, not a perceived state with "
                                   f"nothing privileged (perceive_demos(..., privileged='zero'))")
        blocks.append(block)
    if any(b != blocks[0] for b in blocks):
        raise ObservationError(f"the demos under {root} mix observations ({blocks}); perceive every task's demos "
                               f"the same way")
    return blocks[0] if blocks else None


def _visuals(visual: Any) -> list[str | None]:
    from vlapro_envs.visual import resolve_visual

    seq = [visual] if visual is None or isinstance(visual, str) else list(visual)
    if not seq:
        raise DemosArgumentError("visual must be None, a visual level or a non-empty sequence of them, got []")
    for v in seq:
        if v is not None:
            try:
                resolve_visual(v)
            except VLAProError as exc:
                raise DemosArgumentError(f"visual: {exc}") from None
    return seq


def replay_episode(env: Any, episode: Any, on_step: Callable[[int, np.ndarray, dict], None] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``episode`` (a recorded :class:`~.demo_load.DemoEpisode`) replayed behind ``env`` (a
    :class:`~vlapro_envs.wrappers.perceived_state.PerceivedStateWrapper`): ``reset(seed)``, then the recorded
    actions, the physics checked against the recording at every step (:class:`ReplayMismatchError`).
    ``on_step(t, observation, info)`` runs after each checked step (``t = 0`` after the reset).
    Returns ``(observations (T+1, 39), |read - true| per step (T+1, slots))``."""
    obs, info = env.reset(seed=episode.seed)
    rec = np.asarray(episode.observations)
    out, err = [obs], []

    def check(t: int, obs: np.ndarray, info: dict) -> None:
        ps = info["perceived_state"]
        true = rec[t][ps["slots"]]
        if not (np.array_equal(obs[PROPRIO], rec[t][PROPRIO]) and np.array_equal(ps["true"], true)):
            raise ReplayMismatchError(
                f"{episode.task!r} episode seed {episode.seed}: step {t} of the replay differs from the recording "
                f"(max |diff| {np.abs(obs[PROPRIO] - rec[t][PROPRIO]).max():.3g} in proprioception); "
                f"record the demos again with this version of the suite")
        err.append(np.abs(ps["read"] - true))
        if on_step is not None:
            on_step(t, obs, info)

    check(0, obs, info)
    for t, action in enumerate(episode.actions, start=1):
        obs, _, _, _, info = env.step(action)
        check(t, obs, info)
        out.append(obs)
    return np.stack(out), np.stack(err)


def _arrays(episode: Any, observations: np.ndarray) -> dict[str, np.ndarray]:
    from vlapro_envs.schema import SCORED_FIELDS

    arrays = {"obs": observations, "actions": np.asarray(episode.actions, dtype=np.float32),
              "rewards": np.asarray(episode.rewards, dtype=np.float64),
              "terminations": np.asarray(episode.terminations, dtype=bool),
              "truncations": np.asarray(episode.truncations, dtype=bool),
              "stage": np.asarray(episode.stages, dtype=np.int16), "success": np.asarray(episode.successes, dtype=bool)}
    for f in (*SCORED_FIELDS, "subtask"):
        arrays[f"ps.{f}"] = np.asarray(episode.procedural_state_codes[f], dtype=np.int16)
    return arrays


def perceive_demos(
    tasks: Sequence[str],
    source: str | os.PathLike,
    out: str | os.PathLike,
    *,
    perception: Any = "default",
    visual: Any = TRAIN_VISUALS,
    privileged: str = "zero",
    overwrite: bool = False,
    progress: bool = True,
    frames: str | os.PathLike | None = None,
) -> list[PerceiveSummary]:
    """Write each task's recorded demos under ``source`` to ``out`` with perceived observations (module doc).

    Args:
        tasks: catalog task names whose datasets exist under ``source``.
        source: the recorded demos' root (``vlapro demos --root``); ``out``: the perceived demos' root.
        perception: ``"default"`` (the shipped backbone), a checkpoint folder, or a loaded backbone.
        visual: the frames' visual condition, per episode cycled (module doc).
        privileged: :data:`~vlapro_envs.wrappers.perceived_state.PRIVILEGED` (``"zero"``: the
            object's quaternion and the second object are zeroed, as at evaluation with ``--train-on perceived``).
        overwrite: replace a dataset perceived with other settings.
        progress: a tqdm bar over episodes.
        frames: a :func:`.demo_frames.record_demo_frames` dataset of these demos at the backbone's camera and
            these visuals: the wrapper's sensor then returns the recorded frames instead of rendering them
            (the physics is still replayed and checked at every step), so the observations are the same, at
            a fraction of the cost (the render is most of it).

    Returns one :class:`PerceiveSummary` per task, with the backbone's median error (cm, Euclidean)
    on the replayed frames against the simulator.
    """
    import gymnasium as gym

    from vlapro_envs.catalog import get_task
    from vlapro_envs.storage import SaveLockedError, path_lock
    from vlapro_envs.wrappers.perceived_state import PRIVILEGED, PerceivedStateWrapper

    from .demo_load import load_demos
    from .demo_record import MAX_EPISODE_STEPS

    if isinstance(tasks, str) or not tasks:
        raise DemosArgumentError(f"tasks must be a non-empty list of task names, got {tasks!r}")
    if privileged not in PRIVILEGED:
        raise DemosArgumentError(f"privileged must be one of {list(PRIVILEGED)}, got {privileged!r}")
    visuals = _visuals(visual)
    src, dst = resolve_root(source), resolve_root(out)
    if src == dst:
        raise DemosArgumentError(f"out must differ from source ({src}): perceived demos never replace the recording")
    model, name, digest = backbone(perception)
    block = observation_block(name, digest, visuals, privileged)
    specs = [get_task(t) for t in tasks]
    episodes = {s.name: load_demos(s.name, src) for s in specs}  # every source checked before any work
    sensor = None if frames is None else _RecordedSensor(frames, model, visuals, [s.name for s in specs])
    total = sum(len(e) for e in episodes.values())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="perceiving demos", unit="ep", dynamic_ncols=True, file=sys.stderr)
    summaries = []
    try:
        for spec in specs:
            t0 = time.perf_counter()
            eps = episodes[spec.name]
            final = dst / dataset_id(spec.name)
            meta = dataset_folder_metadata(src / dataset_id(spec.name))
            vl = dict(meta["vlapro"])
            want = dict(vl["recording"]) | {"observation": block}
            try:
                with path_lock(final, f"the perceived demonstrations of task {spec.name!r}"):
                    clean_leftovers(final)
                    if final.exists():
                        have = dataset_folder_metadata(final).get("vlapro", {})
                        if have.get("recording") == want and have.get("seeds") == vl["seeds"]:
                            summaries.append(PerceiveSummary(spec.name, final, len(eps), sum(len(e) for e in eps), True,
                                                             {}, time.perf_counter() - t0))
                            if bar is not None:
                                bar.update(len(eps))
                            continue
                        if not overwrite:
                            raise DatasetExistsError(f"{final} holds demos of {spec.name!r} perceived with other settings "
                                                     f"or sources; pass overwrite=True (--overwrite) to replace them")
                    envs: dict[Any, Any] = {}
                    arrays, errors = {}, []
                    try:
                        for i, ep in enumerate(eps):
                            v = visuals[i % len(visuals)]
                            if v not in envs:
                                kw = {"max_episode_steps": MAX_EPISODE_STEPS} | ({"visual": v} if v is not None else {})
                                envs[v] = PerceivedStateWrapper(gym.make(spec.env_id, **kw), model, privileged=privileged)
                            if sensor is not None:
                                sensor.install(envs[v], spec.name, ep.seed)
                            obs, err = replay_episode(envs[v], ep)
                            arrays[ep.seed] = _arrays(ep, obs)
                            errors.append(err)
                            if bar is not None:
                                bar.update(1)
                        first = next(iter(envs.values()))
                        metas = [{"seed": e.seed, "instruction": e.instruction, "instruction_index": e.instruction_index,
                                  "success": e.success, "steps_to_success": e.steps_to_success} for e in eps]
                        algorithm = str(meta.get("algorithm_name", "scripted-expert (?)"))
                        fresh = dataset_metadata(spec, want, int(vl["n_successes"]), list(vl["seeds"]),
                                                 list(vl["failed_seeds"]), list(vl["skipped_seeds"]), int(vl["attempts"]),
                                                 int(vl["total_env_steps"]), algorithm="")
                        fresh["algorithm_name"] = f"{algorithm}, observations perceived by backbone {name}"
                        fresh["description"] += (f" Observations: the object and goal read from RGB-D frames by the "
                                                 f"perception backbone {name} (privileged slots: {privileged}).")
                        build_dataset(final, metas, arrays.__getitem__, fresh, _SpecEnv(first), jpeg=False)
                    finally:
                        for env in envs.values():
                            env.close()
            except SaveLockedError as exc:
                raise DemosError(f"{exc}; two processes cannot perceive one dataset at once") from None
            err = np.concatenate(errors)
            slots = first.slots
            mae = {k: float(100 * np.median(np.linalg.norm(err[:, [slots.index(s) for s in v]], axis=1)))
                   for k, v in BACKBONE_SLOTS.items() if k in READ_BY_DEFAULT and all(s in slots for s in v)}
            summaries.append(PerceiveSummary(spec.name, final, len(eps), int(sum(len(e) for e in eps)), False, mae,
                                             time.perf_counter() - t0))
    finally:
        if bar is not None:
            bar.close()
    return summaries


class _RecordedSensor:
    """The env's RGB-D sensor played back from a demo-frames dataset: ``render_rgbd`` returns episode ``seed``'s
    recorded frame of the current step (the stored crop put back on a blank frame of the camera's size, depth in
    metres from the stored millimetres, so the wrapper's crop and conversion give the stored arrays exactly)."""

    def __init__(self, frames: Any, model: Any, visuals: Sequence[str | None], tasks: Sequence[str]) -> None:
        from vlapro_envs.policies.frame_shards import read_index

        index = read_index(frames)
        want = [("clean" if v is None else str(v)) for v in visuals]
        geometry = model.config.geometry
        if index.get("kind") != "demo-frames" or index.get("camera") != geometry.to_dict() or \
                index["config"].get("visual") != want or not set(tasks) <= set(index["tasks"]):
            raise DemosArgumentError(f"frames {str(frames)!r}: not a demo-frames dataset of tasks {list(tasks)} at this "
                                     f"backbone's camera with visuals {want} (record_demo_frames writes one)")
        self.root, self.geometry, self.task, self.rows, self.data = frames, geometry, None, None, None

    def install(self, env: Any, task: str, seed: int) -> None:
        from vlapro_envs.policies.frame_shards import load_frames

        if task != self.task:
            self.data, self.task = load_frames(self.root, tasks=[task]), task
        rows = np.flatnonzero(self.data["seed"] == seed)
        if not len(rows):
            raise ReplayMismatchError(f"frames {str(self.root)!r} hold no episode of {task!r} with seed {seed}")
        self.rows, self.at = rows, 0
        env.unwrapped.render_rgbd = self._render  # the instance's sensor; physics and the replay check stay the env's

    def _render(self, width: Any = None, height: Any = None) -> tuple[np.ndarray, np.ndarray]:
        from vlapro_envs.policies.frame_shards import DEPTH_SCALE

        if self.at >= len(self.rows):
            raise ReplayMismatchError(f"{self.task!r}: the replay asked for more frames than were recorded")
        g, i = self.geometry, self.rows[self.at]
        self.at += 1
        top, left, h, w = g.crop if g.crop else (0, 0, g.size, g.size)
        rgb = np.zeros((g.size, g.size, 3), dtype=np.uint8)
        depth = np.zeros((g.size, g.size), dtype=np.float32)
        rgb[top:top + h, left:left + w] = self.data["rgb"][i]
        depth[top:top + h, left:left + w] = self.data["depth"][i].astype(np.float32) / np.float32(DEPTH_SCALE)
        return rgb, depth


class _SpecEnv:
    """What :func:`.minari_format.build_dataset` reads of an env (spec and spaces): the suite env's own spec."""

    def __init__(self, wrapped: Any) -> None:
        self.spec = wrapped.env.spec  # the wrapper's own spec is None (it holds a live model)
        self.observation_space = wrapped.observation_space
        self.action_space = wrapped.action_space
