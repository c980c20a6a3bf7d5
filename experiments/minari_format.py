"""The suite's demonstrations in Minari's layout: dataset ids and paths, the episode coding, the metadata, the build.

One Minari dataset per task, id ``vlapro/<task>/expert-v0`` (:func:`dataset_id`), stored under
``root`` in Minari's own layout (``<root>/vlapro/<task>/expert-v0/data/``). What one episode
and the dataset metadata hold is described in :mod:`vlapro_envs.experiments.demos`; this module
writes it (:func:`episode_arrays`, :func:`dataset_metadata`, :func:`build_dataset`) and decodes
the procedural-state codes back (:func:`decode_states`). Reading goes through the project's one
Minari reader, :mod:`vlapro_envs.datasets`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from vlapro_envs.bimanual.catalog import resolve_task as get_task  # single-arm and VLAPro/bimanual-* ids
from vlapro_envs.catalog import TaskSpec
from vlapro_envs.datasets import default_root, read_metadata
from vlapro_envs.errors import short_repr
from vlapro_envs.experiments.demo_errors import DemosArgumentError, DemosRootError
from vlapro_envs.rendering import DEFAULT_CAMERA
from vlapro_envs.schema import FIELDS, SCHEMA, SCHEMA_VERSION, SCORED_FIELDS, encode_field
from vlapro_envs.storage import atomic_directory, atomic_write_text, leftovers

__all__ = [
    "NAMESPACE",
    "DATASET_NAME",
    "FORMAT_VERSION",
    "dataset_id",
    "dataset_path",
    "resolve_root",
    "dataset_folder_metadata",
    "recording_camera",
    "subtasks",
    "episode_arrays",
    "dataset_metadata",
    "build_dataset",
    "clean_leftovers",
    "decode_states",
]

NAMESPACE = "vlapro"
DATASET_NAME = "expert-v0"
FORMAT_VERSION = "vlapro-demos/1"
"""Layout of the ``infos`` and metadata written here; bumped if either changes."""


# -- names and paths ------------------------------------------------------------------------


def dataset_id(task: str) -> str:
    """Minari id of ``task``'s expert dataset, e.g. ``vlapro/pick-place/expert-v0``."""
    return f"{NAMESPACE}/{get_task(task).name}/{DATASET_NAME}"


def resolve_root(root: str | os.PathLike | None) -> Path:
    """The datasets folder ``root`` names, absolute (``None``: :func:`vlapro_envs.datasets.default_root`)."""
    # absolute: Minari joins a relative data path onto itself (".../data/<root>/.../data/main_data.hdf5")
    if root is not None and not (isinstance(root, (str, os.PathLike)) and str(root)):
        raise DemosArgumentError(f"root must be None or a folder path (str or os.PathLike), got {short_repr(root)}")
    path = (default_root() if root is None else Path(root).expanduser()).absolute()
    if path.exists() and not path.is_dir():
        raise DemosRootError(f"root {short_repr(str(path))} is a file; give a folder for the datasets")
    return path


def dataset_path(task: str, root: str | os.PathLike | None = None) -> Path:
    """The dataset's folder (its Minari ``data/`` folder lies inside)."""
    return resolve_root(root) / dataset_id(task)


def dataset_folder_metadata(path: Path) -> dict[str, Any]:
    """The Minari ``data/metadata.json`` of the dataset folder ``path``."""
    return read_metadata(path / "data")


def recording_camera(task: str, root: str | os.PathLike | None = None) -> str:
    """The camera the recorded frames of ``task`` under ``root`` come from (recordings that name none:
    the env's default, :data:`vlapro_envs.rendering.DEFAULT_CAMERA`)."""
    meta = dataset_folder_metadata(dataset_path(task, root))
    return meta.get("vlapro", {}).get("recording", {}).get("camera") or DEFAULT_CAMERA


# -- one episode's arrays ---------------------------------------------------------------------


def subtasks(task: TaskSpec) -> list[str]:
    """The task's subtask texts in first-use order: the table ``infos["procedural_state"]["subtask"]`` indexes."""
    out: list[str] = []
    for z in task.procedural_states:
        if z.subtask not in out:
            out.append(z.subtask)
    return out


def episode_arrays(observations: list, actions: list, rewards: list, terms: list, truncs: list,
                   infos: list[dict], task: TaskSpec) -> dict[str, np.ndarray]:
    """One rollout as the flat arrays a staged file and the dataset hold (``obs``/``obs.<key>``,
    ``actions``, ..., ``stage``, ``success``, ``ps.<field>`` codes)."""
    table = subtasks(task)
    out: dict[str, np.ndarray] = {}
    if isinstance(observations[0], dict):
        for key in observations[0]:
            out[f"obs.{key}"] = np.stack([o[key] for o in observations])
    else:
        out["obs"] = np.stack(observations)
    out["actions"] = np.stack(actions).astype(np.float32, copy=False)
    out["rewards"] = np.asarray(rewards, dtype=np.float64)
    out["terminations"] = np.asarray(terms, dtype=bool)
    out["truncations"] = np.asarray(truncs, dtype=bool)
    out["stage"] = np.asarray([i["stage"] for i in infos], dtype=np.int16)
    out["success"] = np.asarray([i["success"] for i in infos], dtype=bool)
    states = [i["procedural_state"] for i in infos]
    for f in SCORED_FIELDS:
        out[f"ps.{f}"] = np.asarray([encode_field(f, s[f]) for s in states], dtype=np.int16)
    out["ps.subtask"] = np.asarray([table.index(s["subtask"]) for s in states], dtype=np.int16)
    return out


def decode_states(codes: dict[str, np.ndarray], vl: dict[str, Any]) -> list[dict[str, str]]:
    """The procedural states coded in ``codes`` (field -> ``(T+1,)`` int16), decoded with the
    schema table stored in the dataset's own metadata ``vl`` (its ``"vlapro"`` entry)."""
    values = vl["schema"]["values"]
    table = vl["subtasks"]
    cols: dict[str, list[str]] = {}
    for f in vl["schema"]["fields"]:
        lookup = table if f == "subtask" else values[f]
        cols[f] = [lookup[int(c)] for c in codes[f]]
    n = len(codes["subtask"])
    return [{f: cols[f][t] for f in vl["schema"]["fields"]} for t in range(n)]


# -- the dataset ------------------------------------------------------------------------------


def dataset_metadata(task: TaskSpec, recording: dict[str, Any], n_episodes: int, seeds: list[int],
                     failed: list[int], skipped: list[int], attempts: int, steps: int,
                     algorithm: str) -> dict[str, Any]:
    """The dataset's Minari metadata, the suite's part under ``"vlapro"`` (``algorithm``: the expert's class name)."""
    import minari
    import mujoco

    return {
        "dataset_id": dataset_id(task.name),
        "minari_version": minari.__version__,
        "algorithm_name": f"scripted-expert ({algorithm})",
        "author": {"vlapro-envs"},
        "code_permalink": "vlapro_envs/experiments/minari_format.py (vlapro-envs)",
        "description": (
            f"Scripted-expert demonstrations of the VLA-Pro Meta-World task {task.name!r} "
            f"({task.env_id}): {n_episodes} successful episodes with per-step stage and procedural-state "
            f"annotation (codes: see vlapro.schema)."
        ),
        "requirements": ["metaworld==3.1.1", f"mujoco=={mujoco.__version__}"],
        "vlapro": {
            "format": FORMAT_VERSION,
            "task": task.name,
            "env_id": task.env_id,
            "family": task.family,
            "split": task.split,
            "schema": {
                "version": SCHEMA_VERSION,
                "fields": list(FIELDS),
                "scored_fields": list(SCORED_FIELDS),
                "values": {f: list(SCHEMA[f]) for f in SCORED_FIELDS},
                "subtask": "index into vlapro.subtasks",
            },
            "subtasks": subtasks(task),
            "instructions": list(task.instructions),
            "procedural_states": [z.to_dict() for z in task.procedural_states],
            "n_successes": n_episodes,
            "seeds": seeds,
            "failed_seeds": failed,
            "skipped_seeds": skipped,
            "attempts": attempts,
            "total_env_steps": steps,
            "recording": recording | {"n_episodes": n_episodes},
        },
    }


def _episode_buffer(index: int, seed: int, arrays: dict[str, np.ndarray]) -> Any:
    from minari.data_collector.episode_buffer import EpisodeBuffer

    if "obs" in arrays:
        obs: Any = arrays["obs"]
    else:
        obs = {k[4:]: v for k, v in arrays.items() if k.startswith("obs.")}
    ps = {f: arrays[f"ps.{f}"] for f in SCORED_FIELDS}
    ps["subtask"] = arrays["ps.subtask"]
    return EpisodeBuffer(
        id=index,
        seed=seed,
        observations=obs,
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminations=arrays["terminations"],
        truncations=arrays["truncations"],
        infos={"stage": arrays["stage"], "success": arrays["success"], "procedural_state": ps},
    )


def _episode_metadata(meta: dict[str, Any], rewards: np.ndarray) -> dict[str, Any]:
    return {
        # Minari's EpisodeMetadataCallback statistics
        "rewards_sum": float(rewards.sum()),
        "rewards_mean": float(rewards.mean()),
        "rewards_std": float(rewards.std()),
        "rewards_max": float(rewards.max()),
        "rewards_min": float(rewards.min()),
        "instruction": meta["instruction"],
        "instruction_index": int(meta["instruction_index"]),
        "success": bool(meta["success"]),
        "steps_to_success": int(meta["steps_to_success"]),
    }


def build_dataset(final: Path, metas: Sequence[dict[str, Any]], load_arrays: Callable[[int], dict[str, np.ndarray]],
                  metadata: dict[str, Any], env: Any, *, jpeg: bool) -> None:
    """Write the Minari dataset of the episodes ``metas`` (their arrays from ``load_arrays(seed)``)
    at ``final``, atomically (:func:`vlapro_envs.storage.atomic_directory`: built beside it,
    fsynced, renamed into place; an existing dataset is replaced only then).

    ``env``: the (closed) recording env, for its spec and spaces.
    """
    from minari.dataset.minari_storage import MinariStorage

    spec, obs_space, act_space = env.spec, env.observation_space, env.action_space
    with atomic_directory(final) as building:
        storage = MinariStorage.new(
            building / "data", observation_space=obs_space, action_space=act_space, env_spec=spec,
            data_format="hdf5", jpeg_encoding=jpeg,
        )
        storage.update_metadata(metadata)
        ep_meta = []
        for i, meta in enumerate(metas):
            arrays = load_arrays(meta["seed"])
            storage.update_episodes([_episode_buffer(i, meta["seed"], arrays)])
            ep_meta.append(_episode_metadata(meta, arrays["rewards"]))
        storage.update_episode_metadata(ep_meta)
    _ensure_namespace(final.parents[1])


def clean_leftovers(final: Path) -> None:
    """Remove what killed builds left beside the dataset: the writer's ``.tmp-*`` / ``.old-*``
    folders and the ``.building-*`` folders of recordings made before it."""
    stale = leftovers(final) + (sorted(final.parent.glob(f".{final.name}.building-*")) if final.parent.is_dir() else [])
    for p in stale:
        shutil.rmtree(p, ignore_errors=True)


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def _ensure_namespace(ns_dir: Path) -> None:
    """Minari's ``namespace_metadata.json`` for ``vlapro/`` (so ``minari list local`` shows it)."""
    path = ns_dir / "namespace_metadata.json"
    if not path.exists():
        _write_json(path, {"description": "vlapro-envs: scripted-expert demonstrations per task"})
    for task_dir in ns_dir.iterdir():
        sub = task_dir / "namespace_metadata.json"
        if task_dir.is_dir() and not task_dir.name.startswith(".") and not sub.exists():
            _write_json(sub, {})
