"""Our demonstrations as a LeRobotDataset, written through LeRobot's own API.

``vlapro demos --format lerobot --tasks reach,push --out DIR`` (or :func:`export_lerobot`) reads
the Minari demos of each task (:func:`vlapro_envs.experiments.demos.load_demos`; record them
first with ``vlapro demos``) and writes one LeRobotDataset with
``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``. It loads back with
``LeRobotDataset(repo_id, root=DIR)`` and trains with ``lerobot-train --dataset.root=DIR``.

One frame per action: frame ``t`` of a ``T``-step episode holds observation ``t`` and action
``t`` (LeRobot's convention), so an episode gives ``T`` frames. Features (LeRobot's keys):

* ``action`` (4,), and for pixel demos ``observation.image`` (the recorded camera's frames);
* the state the policy may read, chosen by ``state`` (``--state``, :data:`STATE_OPTIONS`):
  ``none`` (frames only), ``agent_pos`` (``observation.state``: hand xyz + gripper, 4; the
  default with frames, LeRobot's Meta-World setup) or ``full`` (``observation.state`` and
  ``observation.environment_state``, the 39-dim Meta-World state; the default without frames).
  Frames with ``full`` are refused: a policy trained on them reads the simulator's object poses
  at inference, which no camera gives it, and no observation type of the engine serves it. Each
  export maps to one ``obs_type`` of :mod:`.observations` (:func:`export_obs_type`, recorded in
  ``meta/vlapro.json``), the one ``Method("lerobot")`` picks for a policy trained on it;
* ``next.reward``, ``next.success``, ``next.done`` (as ``lerobot-eval``'s recordings);
* the suite's annotation as extra features: ``stage`` (int64, the stage index) and
  ``procedural_state.<field>`` for the five fields (int64 codes; the table of each field's values
  is in ``meta/vlapro.json``: the schema's values for the four scored fields, the sorted
  subtasks for ``subtask``);
* the frame's ``task`` is the episode's instruction (LeRobot's language input);
* with ``phase_prior`` (``--phase-prior MODEL``, a BehaviorVLA folder), BehaviorVLA's phase prior
  appended to ``observation.state``: ``[agent_pos | z_phase | prior_mean | prior_scale]``, the
  entries ``PhasePriorWrapper`` gives at each step (:mod:`.prior`), recorded in ``meta/vlapro.json``
  with what the prior observes; ``Method("lerobot", params=(("phase_prior", MODEL),))`` serves the same.

The folder appears whole or not at all: it is written in a temporary sibling and renamed into
place by :mod:`vlapro_envs.storage`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError
from vlapro_envs.schema import FIELDS, SCHEMA_VERSION, SCORED_FIELDS, allowed_values

from .observations import AGENT_POS_DIM

__all__ = ["FPS", "STATE_OPTIONS", "export_obs_type", "dataset_features", "code_tables", "episode_frames",
           "export_lerobot", "LeRobotExportError"]

FPS = 80
"""Frames per second of the datasets (Meta-World's ``render_fps``, as LeRobot's Meta-World env)."""


STATE_OPTIONS = ("none", "agent_pos", "full")
"""What state an export gives the policy (``--state``; see the module docstring)."""


class LeRobotExportError(ConfigError):
    """An export that cannot be written (no demos, mixed frame sizes, an existing folder without
    ``overwrite``, a ``state`` that no observation type serves)."""


def export_obs_type(state: str | None, pixels: bool) -> tuple[str, str]:
    """``(state, obs_type)``: ``state`` resolved (``None``: ``agent_pos`` with frames, ``full`` without)
    and the engine observation type whose features are the export's.

    Example:
        >>> export_obs_type(None, True), export_obs_type(None, False)
        (('agent_pos', 'pixels_agent_pos'), ('full', 'environment_state_agent_pos'))
    """
    if state is None:
        state = "agent_pos" if pixels else "full"
    if state not in STATE_OPTIONS:
        raise LeRobotExportError("--state", state, f"must be one of {list(STATE_OPTIONS)}")
    if pixels:
        if state == "full":
            raise LeRobotExportError(
                "--state", state, "with --pixels would train a policy on frames and the simulator's full state, which it "
                "cannot read at inference (no camera gives object poses); use --state agent_pos (LeRobot's Meta-World "
                "setup) or none, or record without --pixels for a state policy")
        return state, "pixels_agent_pos" if state == "agent_pos" else "pixels"
    if state != "full":
        raise LeRobotExportError("--state", state, "without --pixels leaves the policy nothing to see of the scene; "
                                 "use --state full (the default for state demos) or record with --pixels")
    return state, "environment_state_agent_pos"


def dataset_features(image_shape: tuple[int, int, int] | None, *, video: bool = False,
                     state: str | None = None, prior_names: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
    """The ``features`` argument of ``LeRobotDataset.create`` for our demos (``image_shape``: ``None`` for
    state demos; ``state``: one of :data:`STATE_OPTIONS`, ``None`` for the default of :func:`export_obs_type`;
    ``prior_names``: ``observation.state``'s names with a phase prior, :func:`.prior.prior_names`).

    Example:
        >>> f = dataset_features((64, 64, 3))
        >>> f["observation.image"]["dtype"], f["stage"], "observation.environment_state" in f
        ('image', {'dtype': 'int64', 'shape': (1,), 'names': None}, False)
    """
    state, _ = export_obs_type(state, image_shape is not None)
    scalar = lambda dtype: {"dtype": dtype, "shape": (1,), "names": None}  # noqa: E731
    f: dict[str, dict[str, Any]] = {"action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]}}
    if prior_names is not None and state == "none":
        raise LeRobotExportError("--state", state, "leaves no observation.state to carry the phase prior; use agent_pos")
    if state != "none":
        names = list(prior_names) if prior_names is not None else ["x", "y", "z", "gripper"]
        f["observation.state"] = {"dtype": "float32", "shape": (len(names),), "names": names}
    if state == "full":
        f["observation.environment_state"] = {"dtype": "float32", "shape": (39,), "names": None}
    if image_shape is not None:
        f["observation.image"] = {"dtype": "video" if video else "image", "shape": tuple(image_shape),
                                  "names": ["height", "width", "channel"]}
    f["next.reward"] = scalar("float32")
    f["next.success"] = scalar("bool")
    f["next.done"] = scalar("bool")
    f["stage"] = scalar("int64")
    for field in FIELDS:
        f[f"procedural_state.{field}"] = scalar("int64")
    return f


def code_tables(episodes: Sequence[Any]) -> dict[str, list[str]]:
    """Each procedural-state field's values, in code order: the schema's for the scored fields,
    the sorted subtasks of ``episodes`` for ``subtask`` (one table for every task of the dataset)."""
    tables = {f: list(allowed_values(f)) for f in SCORED_FIELDS}
    tables["subtask"] = sorted({s["subtask"] for ep in episodes for s in ep.procedural_states})
    return tables


def _split_obs(observations: Any) -> tuple[np.ndarray, np.ndarray | None]:
    if isinstance(observations, dict):
        return np.asarray(observations["state"]), np.asarray(observations["pixels"])
    return np.asarray(observations), None


def episode_frames(episode: Any, tables: dict[str, list[str]], state_option: str | None = None,
                   prior: np.ndarray | None = None) -> Iterator[dict[str, Any]]:
    """The LeRobot frames of one :class:`~vlapro_envs.experiments.demo_load.DemoEpisode` (``T`` frames; see the
    module docstring), with the features of :func:`dataset_features` for the same ``state_option``; ``prior``:
    the episode's ``(T, D + 2A)`` phase-prior entries (:func:`.prior.episode_prior`), appended to ``observation.state``."""
    state, pixels = _split_obs(episode.observations)
    state_option, _ = export_obs_type(state_option, pixels is not None)
    n = len(episode.actions)
    if prior is not None and (state_option == "none" or np.shape(prior)[0] != n):
        raise LeRobotExportError("prior", np.shape(prior), f"must be one row per action ({n}) and needs a state "
                                 f"option with observation.state (got {state_option!r})")
    index = {f: {v: i for i, v in enumerate(tables[f])} for f in FIELDS}
    for t in range(n):
        frame: dict[str, Any] = {"action": np.asarray(episode.actions[t], dtype=np.float32)}
        if state_option != "none":
            own = state[t, :AGENT_POS_DIM].astype(np.float32)
            frame["observation.state"] = own if prior is None else np.concatenate([own, np.asarray(prior[t], np.float32)])
        if state_option == "full":
            frame["observation.environment_state"] = state[t].astype(np.float32)
        frame.update({
            "next.reward": np.array([episode.rewards[t]], dtype=np.float32),
            "next.success": np.array([bool(episode.successes[t + 1])]),
            "next.done": np.array([t == n - 1]),
            "stage": np.array([int(episode.stages[t])], dtype=np.int64),
            "task": str(episode.instruction),
        })
        ps = episode.procedural_states[t]
        for f in FIELDS:
            frame[f"procedural_state.{f}"] = np.array([index[f][ps[f]]], dtype=np.int64)
        if pixels is not None:
            frame["observation.image"] = pixels[t]
        yield frame


def export_lerobot(tasks: Sequence[str], out: str | os.PathLike, *, root: str | os.PathLike | None = None,
                   repo_id: str = "vlapro/demos", video: bool = False, overwrite: bool = False,
                   max_episodes: int | None = None, state: str | None = None, phase_prior: str | os.PathLike | None = None,
                   prior_embed: Any = None, progress: bool = False) -> dict[str, Any]:
    """Write the demos of ``tasks`` (Minari datasets under ``root``) as one LeRobotDataset at ``out``.

    Needs LeRobot (``pip install "lerobot[dataset]"``, Python >= 3.12). ``state``: one of
    :data:`STATE_OPTIONS` (``None``: ``agent_pos`` for pixel demos, ``full`` for state demos).
    ``phase_prior``: a BehaviorVLA checkpoint folder whose phase prior is appended to ``observation.state``
    (:mod:`.prior`; ``prior_embed``: its instruction embedder, default the project's MiniLM encoder).
    Returns a summary: ``{"root", "repo_id", "episodes", "frames", "tasks", "state", "obs_type"}``.
    Raises :class:`LeRobotExportError` when ``out`` exists and ``overwrite`` is false, when a task
    has no episodes, or for a ``state`` no observation type serves (frames with ``full``).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from vlapro_envs.experiments.demos import load_demos
    from vlapro_envs.storage import atomic_directory, atomic_write_text, dumps_json

    out = Path(out)
    if out.exists() and not overwrite:
        raise LeRobotExportError("--out", str(out), "exists; pass overwrite=True (--overwrite) to replace it")
    episodes = []
    for task in tasks:
        eps = load_demos(task, root)[: max_episodes]
        if not eps:
            raise LeRobotExportError("tasks", task, f"has no recorded episodes under {root}; record them with `vlapro demos --tasks {task}`")
        episodes += eps
    shapes = {None if _split_obs(ep.observations)[1] is None else _split_obs(ep.observations)[1].shape[1:] for ep in episodes}
    if len(shapes) != 1:
        raise LeRobotExportError("tasks", list(tasks), f"mix frame shapes {sorted(map(str, shapes))}; record them alike")
    shape = shapes.pop()
    state, obs_type = export_obs_type(state, shape is not None)
    tables = code_tables(episodes)
    priors: list[Any] = [None] * len(episodes)
    meta_prior = None
    if phase_prior is not None:
        from .prior import episode_prior, load_prior_model, prior_meta, prior_names

        model = load_prior_model(phase_prior)
        if state == "none":
            raise LeRobotExportError("--state", state, "leaves no observation.state to carry the phase prior; use agent_pos")
        from tqdm.auto import tqdm

        priors = [episode_prior(model, ep, prior_embed) for ep in tqdm(episodes, desc="phase prior", disable=not progress)]
        meta_prior = prior_meta(model, phase_prior)
        names = prior_names(model)
    frames = 0
    with atomic_directory(out) as tmp:
        tmp.rmdir()  # LeRobotDataset.create makes its root itself
        ds = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=dataset_features(shape, video=video, state=state,
                                                                  prior_names=names if meta_prior else None),
                                   root=tmp, robot_type="sawyer", use_videos=video)
        try:
            for ep, prior in zip(episodes, priors):
                for frame in episode_frames(ep, tables, state, prior):
                    ds.add_frame(frame)
                    frames += 1
                ds.save_episode()
        finally:
            ds.finalize()
        atomic_write_text(tmp / "meta" / "vlapro.json", dumps_json({
            "schema_version": SCHEMA_VERSION, "fields": list(FIELDS), "codes": tables, "state": state, "obs_type": obs_type,
            "phase_prior": meta_prior,
            "episodes": [{"task": ep.task, "seed": ep.seed, "success": ep.success} for ep in episodes],
        }))
    return {"root": str(out), "repo_id": repo_id, "episodes": len(episodes), "frames": frames, "tasks": list(tasks),
            "state": state, "obs_type": obs_type, "phase_prior": meta_prior}
