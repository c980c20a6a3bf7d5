"""Scripted-expert demonstrations as Minari datasets: record (resumably) and load them back exactly.

One Minari dataset per task, id ``vlapro/<task>/expert-v0`` (:func:`dataset_id`), stored under
``root`` in Minari's own layout (``<root>/vlapro/<task>/expert-v0/data/``), so
``minari.load_dataset("vlapro/pick-place/expert-v0")`` reads it when ``MINARI_DATASETS_PATH``
is ``root``. ``root=None`` means Minari's own default: ``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``. The storage format is Minari's HDF5 (``minari[hdf5]``, i.e. ``h5py``).

What one episode holds (Minari's layout: ``T`` actions, ``T + 1`` observations and infos, the
first from ``reset``):

* ``observations`` (the 39-dim state, or ``{"state", "pixels"}`` with ``pixels=True``),
  ``actions`` (the expert's float32 actions), ``rewards``, ``terminations``, ``truncations``;
* ``infos["stage"]`` (int16, the tracker's stage index), ``infos["success"]`` (bool), and
  ``infos["procedural_state"]``: one int16 code per field. The four scored fields are coded by
  :func:`vlapro_envs.schema.encode_field` (the index in :data:`vlapro_envs.schema.SCHEMA`); ``subtask``
  (free text) is an index into the dataset metadata's ``subtasks`` list;
* episode metadata: Minari's ``seed`` (``env.reset(seed=seed)`` replays it), ``instruction``
  (the drawn paraphrase, as text) and ``instruction_index`` (its index in the metadata's
  ``instructions``, the task's paraphrase list), ``success``, ``steps_to_success`` (1-based
  step of the first success, ``-1`` for none), and Minari's reward statistics.

Dataset metadata carries, under ``"vlapro"``, the task, the schema (``SCHEMA_VERSION``, the
field order ``FIELDS`` and every field's allowed values) the codes were written with, the
instructions and subtasks lists, ``D_i``, the recording parameters, and the seeds: ``seeds``
(recorded, in episode order), ``failed_seeds`` and ``skipped_seeds`` (failures not kept).

Rules of recording (the paper's default: 50 successful demonstrations per seen task):

* seeds ``seed, seed + 1, ...`` are drawn until ``n_episodes`` successes; a failed seed is
  skipped (and listed in ``skipped_seeds``), or, with ``keep_failures=True``, kept as an
  episode with ``success=False``: the successful episodes are then the same as without it.
  At most ``max_attempts`` seeds are tried (default ``2 * n_episodes + 10``), then
  :class:`ExpertFailureError`;
* an episode stops :data:`POST_SUCCESS_STEPS` (10) steps after its first success, its last
  step marked ``truncated=True`` (the recorder cut it; the env never terminates by itself), or
  at the time limit (500 steps, the ``TimeLimit``'s own truncation);
* every finished episode is first written to a staging folder next to the dataset
  (``.expert-v0.staging/``, one ``.npz`` file per seed, written atomically, no pickle); the
  dataset is then built from those files in a folder of its own and renamed into place. After
  an interruption the same call continues from the staged seeds, so the result equals an
  uninterrupted run; staging made with other parameters is refused (:class:`StagingMismatchError`);
* staged files are fsynced and checked when read back (a readable zip whose every member passes
  its CRC, whose ``meta`` names the seed of its file name): a truncated, corrupt or copied file is
  dropped, with a warning, and its seed recorded again, so one bad file never blocks a resume;
* one recorder per dataset at a time: a second one on the same root and task gets
  :class:`RecorderBusyError` at once (a ``.<name>.lock`` beside the dataset, freed by the kernel
  when a recorder is killed); leftovers of killed runs (``.<name>.building-*``, ``.<name>.old-*``,
  temporary staged files) are removed by the next run;
* an existing dataset is never replaced unless ``overwrite=True`` (:class:`DatasetExistsError`).

Example:
    >>> import tempfile
    >>> from vlapro_envs.experiments.demos import record_demos, load_demos
    >>> root = tempfile.mkdtemp()
    >>> summary = record_demos("reach", n_episodes=2, root=root, progress=False)
    >>> eps = load_demos("reach", root=root)
    >>> len(eps), eps[0].seed, eps[0].success, eps[0].procedural_states[0]["action"]
    (2, 0, True, 'reach')
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
import sys
import tempfile
import time
import warnings
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from vlapro_envs.schema import FIELDS, SCHEMA, SCHEMA_VERSION, SCORED_FIELDS, encode_field

from ..catalog import SPLITS, TaskSpec, list_tasks
from ..bimanual.catalog import resolve_task as get_task  # single-arm and VLAPro/bimanual-* ids
from vlapro_envs.errors import VLAProError, short_repr
from vlapro_envs.storage import fsync_dir as _fsync_dir
from ..rendering import CAMERAS, DEFAULT_CAMERA

__all__ = [
    "NAMESPACE",
    "DATASET_NAME",
    "POST_SUCCESS_STEPS",
    "FORMAT_VERSION",
    "DemoEpisode",
    "RecordSummary",
    "DemosError",
    "DatasetExistsError",
    "ExpertFailureError",
    "StagingMismatchError",
    "RecorderBusyError",
    "DatasetNotFoundError",
    "dataset_id",
    "dataset_path",
    "default_root",
    "recording_camera",
    "record_demos",
    "record_split",
    "open_dataset",
    "load_demos",
]

NAMESPACE = "vlapro"
DATASET_NAME = "expert-v0"
POST_SUCCESS_STEPS = 10
"""Steps recorded after the first success (the policy sees the goal held), then the cut."""
FORMAT_VERSION = "vlapro-demos/1"
"""Layout of the ``infos`` and metadata written here; bumped if either changes."""
MAX_EPISODE_STEPS = 500
DEFAULT_FRAME_SIZE = 224
"""Frames' side with ``pixels=True`` unless ``frame_size`` says otherwise (the paper's image size)."""
MIN_FRAME_SIZE = 16


class DemosError(VLAProError):
    """Base of this module's errors."""


class DatasetExistsError(DemosError, FileExistsError):
    """The dataset already exists and ``overwrite`` was not given."""


class ExpertFailureError(DemosError, RuntimeError):
    """The expert failed too often to reach the requested number of successes."""


class StagingMismatchError(DemosError, ValueError):
    """Staged episodes of an interrupted run were recorded with other parameters."""


class RecorderBusyError(DemosError, BlockingIOError):
    """Another process is recording the same dataset (same root and task) right now."""


class DatasetNotFoundError(DemosError, FileNotFoundError):
    """No recorded dataset of the task under the root."""


class DemosArgumentError(DemosError, TypeError, ValueError):
    """A bad argument to the recorder or loader (a ``TypeError`` and a ``ValueError``)."""


class DemosRootError(DemosError, NotADirectoryError):
    """The datasets root is a file, not a folder."""


# -- names and paths ------------------------------------------------------------------------


def dataset_id(task: str) -> str:
    """Minari id of ``task``'s expert dataset, e.g. ``vlapro/pick-place/expert-v0``."""
    return f"{NAMESPACE}/{get_task(task).name}/{DATASET_NAME}"


def default_root() -> Path:
    """Minari's own datasets folder: ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def _root(root: str | os.PathLike | None) -> Path:
    # absolute: Minari joins a relative data path onto itself (".../data/<root>/.../data/main_data.hdf5")
    if root is not None and not (isinstance(root, (str, os.PathLike)) and str(root)):
        raise DemosArgumentError(f"root must be None or a folder path (str or os.PathLike), got {short_repr(root)}")
    path = (default_root() if root is None else Path(root).expanduser()).absolute()
    if path.exists() and not path.is_dir():
        raise DemosRootError(f"root {short_repr(str(path))} is a file; give a folder for the datasets")
    return path


def dataset_path(task: str, root: str | os.PathLike | None = None) -> Path:
    """The dataset's folder (its Minari ``data/`` folder lies inside)."""
    return _root(root) / dataset_id(task)


def _metadata(path: Path) -> dict[str, Any]:
    """The Minari ``data/metadata.json`` of the dataset folder ``path``."""
    return json.loads((path / "data" / "metadata.json").read_text(encoding="utf-8"))


def recording_camera(task: str, root: str | os.PathLike | None = None) -> str:
    """The camera the recorded frames of ``task`` under ``root`` come from (recordings that name none:
    the env's default, :data:`vlapro_envs.rendering.DEFAULT_CAMERA`)."""
    return _metadata(dataset_path(task, root)).get("vlapro", {}).get("recording", {}).get("camera") or DEFAULT_CAMERA


def _staging_path(task: str, root: Path) -> Path:
    final = root / dataset_id(task)
    return final.parent / f".{final.name}.staging"


# -- arguments --------------------------------------------------------------------------------


def _check_int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise DemosArgumentError(f"{name} must be an int >= {low}, got {short_repr(value)} ({type(value).__name__})")
    if value < low:
        raise DemosArgumentError(f"{name} must be >= {low}, got {value}")
    return int(value)


@dataclass(frozen=True)
class _Config:
    """The parameters that decide the recorded episodes (staged files must agree on them)."""

    task: str
    seed: int
    keep_failures: bool
    pixels: bool
    jpeg: bool
    post_success_steps: int
    max_episode_steps: int
    frame_size: int | None = None  # frames' side with pixels (None: state only); 224 is recorded as before
    camera: str | None = None  # the frames' camera with pixels (None: the env's default)
    format: str = FORMAT_VERSION

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        if d["frame_size"] in (None, DEFAULT_FRAME_SIZE):  # recordings made before the option carry no key
            del d["frame_size"]
        if d["camera"] in (None, DEFAULT_CAMERA):  # likewise
            del d["camera"]
        return d


# -- one episode ------------------------------------------------------------------------------


def _make_env(cfg: _Config) -> Any:
    import gymnasium as gym

    kwargs: dict[str, Any] = {"max_episode_steps": cfg.max_episode_steps}
    if cfg.pixels:
        kwargs.update(obs_mode="state+pixels", height=cfg.frame_size, width=cfg.frame_size)
        if cfg.camera is not None:
            kwargs["camera_name"] = cfg.camera
    return gym.make(get_task(cfg.task).env_id, **kwargs)


def _run_episode(env: Any, expert: Callable[[Any], np.ndarray], seed: int, cfg: _Config,
                 task: TaskSpec) -> dict[str, Any]:
    """Roll the expert out from ``reset(seed=seed)``; every array the dataset will hold, plus meta."""
    reset = getattr(expert, "reset", None)
    if callable(reset):
        reset()
    obs, info = env.reset(seed=seed)
    observations = [obs]
    infos = [info]
    actions, rewards, terms, truncs = [], [], [], []
    first_success = -1
    cut = False
    t = 0
    while True:
        action = np.asarray(expert(obs), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        t += 1
        actions.append(action)
        observations.append(obs)
        infos.append(info)
        rewards.append(float(reward))
        if first_success < 0 and info["success"]:
            first_success = t
        if not (terminated or truncated) and first_success > 0 and t >= first_success + cfg.post_success_steps:
            truncated, cut = True, True
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        if terminated or truncated:
            break
    instruction = infos[0]["instruction"]
    arrays = _episode_arrays(observations, actions, rewards, terms, truncs, infos, task)
    meta = {
        "seed": int(seed),
        "success": first_success > 0,
        "steps": t,
        "steps_to_success": first_success,
        "cut_after_success": cut,
        "instruction": instruction,
        "instruction_index": task.instructions.index(instruction),
    }
    return {"meta": meta, "arrays": arrays}


def _subtasks(task: TaskSpec) -> list[str]:
    out: list[str] = []
    for z in task.procedural_states:
        if z.subtask not in out:
            out.append(z.subtask)
    return out


def _episode_arrays(observations: list, actions: list, rewards: list, terms: list, truncs: list,
                    infos: list[dict], task: TaskSpec) -> dict[str, np.ndarray]:
    subtasks = _subtasks(task)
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
    out["ps.subtask"] = np.asarray([subtasks.index(s["subtask"]) for s in states], dtype=np.int16)
    return out


# -- staging ----------------------------------------------------------------------------------


def _atomic_write_bytes(path: Path, write: Callable[[Any], None]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())  # the bytes are on disk before the name is
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _atomic_write_json(path: Path, obj: Any) -> None:
    _atomic_write_bytes(path, lambda f: f.write((json.dumps(obj, indent=1) + "\n").encode("utf-8")))


class _Staging:
    """``<dataset>.staging/``: ``config.json`` and one ``seed_<s>.npz`` per finished episode."""

    def __init__(self, path: Path, cfg: _Config) -> None:
        self.path = path
        self.cfg = cfg

    def open(self) -> None:
        cfg_file = self.path / "config.json"
        if self.path.is_dir():
            for tmp in self.path.glob(".*.tmp"):  # temporary files of a killed write
                tmp.unlink(missing_ok=True)
        if cfg_file.is_file():
            try:
                found = json.loads(cfg_file.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                found = None
            if found is None:  # unreadable: nothing staged can be trusted; start again
                warnings.warn(f"{cfg_file} is unreadable; discarding the staged episodes and recording again",
                              RuntimeWarning, stacklevel=3)
                shutil.rmtree(self.path)
                self.open()
                return
            if found != self.cfg.to_dict():
                raise StagingMismatchError(
                    f"{self.path} holds episodes of an interrupted run recorded with other parameters "
                    f"({short_repr(found, 400)}) than now ({self.cfg.to_dict()}); rerun with those parameters "
                    f"to resume, or pass overwrite=True (--overwrite) to discard them"
                )
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            _atomic_write_json(cfg_file, self.cfg.to_dict())

    def file(self, seed: int) -> Path:
        return self.path / f"seed_{seed:09d}.npz"

    def load_meta(self, seed: int) -> dict[str, Any] | None:
        """The staged episode's meta, or None when absent; a bad file is removed (then rerun).

        Bad: not a complete zip (truncated), a member failing its CRC, no readable ``meta``, a
        ``meta`` whose seed differs from the file name's (a copied file), or missing arrays.
        """
        path = self.file(seed)
        if not path.is_file():
            return None
        why = self._check(path, seed)
        if why is None:
            with np.load(path, allow_pickle=False) as z:
                return json.loads(str(z["meta"][()]))
        warnings.warn(f"staged episode {path.name} is unusable ({why}); it is removed and seed {seed} recorded again",
                      RuntimeWarning, stacklevel=2)
        path.unlink(missing_ok=True)
        return None

    @staticmethod
    def _check(path: Path, seed: int) -> str | None:
        """Why the staged file cannot be used, or None when it is whole and belongs to ``seed``."""
        try:
            with zipfile.ZipFile(path) as zf:
                bad = zf.testzip()  # reads every member and checks its CRC
                if bad is not None:
                    return f"member {bad} fails its CRC"
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"][()]))
                if not isinstance(meta, dict):
                    return "its meta is not an object"
                if meta.get("seed") != seed:
                    return f"it holds seed {short_repr(meta.get('seed'))}, not {seed} (a copied or renamed file)"
                if not {"steps", "success"} <= set(meta):
                    return "its meta lacks steps/success"
                if meta.get("has_arrays") and not {"actions", "stage", "rewards"} <= set(z.files):
                    return "arrays are missing"
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, TypeError) as exc:
            return f"{type(exc).__name__}: {short_repr(str(exc), 120)}"
        return None

    def load_arrays(self, seed: int) -> dict[str, np.ndarray]:
        try:
            with np.load(self.file(seed), allow_pickle=False) as z:
                return {k: z[k] for k in z.files if k != "meta"}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            self.file(seed).unlink(missing_ok=True)
            raise DemosError(
                f"staged episode {self.file(seed).name} became unreadable while the dataset was built "
                f"({type(exc).__name__}); it was removed: rerun the same call to record it again"
            ) from None

    def save(self, episode: dict[str, Any], keep_arrays: bool) -> dict[str, Any]:
        meta = dict(episode["meta"], has_arrays=keep_arrays)
        arrays = episode["arrays"] if keep_arrays else {}
        payload = {"meta": np.array(json.dumps(meta)), **arrays}
        _atomic_write_bytes(self.file(meta["seed"]), lambda f: np.savez(f, **payload))
        return meta


# -- the Minari dataset -----------------------------------------------------------------------


def _dataset_metadata(cfg: _Config, task: TaskSpec, n_episodes: int, seeds: list[int],
                      failed: list[int], skipped: list[int], attempts: int, steps: int) -> dict[str, Any]:
    import minari
    import mujoco

    return {
        "dataset_id": dataset_id(task.name),
        "minari_version": minari.__version__,
        "algorithm_name": f"scripted-expert ({type(_expert(task.name)).__name__})",
        "author": {"vlapro-envs"},
        "code_permalink": "vlapro_envs/demos.py (vlapro-envs)",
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
            "subtasks": _subtasks(task),
            "instructions": list(task.instructions),
            "procedural_states": [z.to_dict() for z in task.procedural_states],
            "n_successes": n_episodes,
            "seeds": seeds,
            "failed_seeds": failed,
            "skipped_seeds": skipped,
            "attempts": attempts,
            "total_env_steps": steps,
            "recording": cfg.to_dict() | {"n_episodes": n_episodes},
        },
    }


def _expert(task: str) -> Any:
    from ..bimanual.experts import make_expert  # falls back to the single-arm experts

    return make_expert(task)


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


def _build_dataset(cfg: _Config, task: TaskSpec, staging: _Staging, metas: list[dict[str, Any]],
                   metadata: dict[str, Any], final: Path, env: Any = None) -> None:
    """Write the Minari dataset into a folder beside ``final``, then rename it into place.

    ``env``: the (closed) recording env, for its spec and spaces; ``None`` builds one.
    """
    from minari.dataset.minari_storage import MinariStorage

    if env is None:
        env = _make_env(cfg)
        env.close()
    spec, obs_space, act_space = env.spec, env.observation_space, env.action_space
    final.parent.mkdir(parents=True, exist_ok=True)
    building = Path(tempfile.mkdtemp(prefix=f".{final.name}.building-", dir=final.parent))
    try:
        storage = MinariStorage.new(
            building / "data", observation_space=obs_space, action_space=act_space, env_spec=spec,
            data_format="hdf5", jpeg_encoding=cfg.jpeg,
        )
        storage.update_metadata(metadata)
        ep_meta = []
        for i, meta in enumerate(metas):
            arrays = staging.load_arrays(meta["seed"])
            storage.update_episodes([_episode_buffer(i, meta["seed"], arrays)])
            ep_meta.append(_episode_metadata(meta, arrays["rewards"]))
        storage.update_episode_metadata(ep_meta)
        old = None
        if final.exists():
            old = final.parent / f".{final.name}.old-{os.getpid()}"
            os.replace(final, old)
        os.replace(building, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(building, ignore_errors=True)
        raise
    _ensure_namespace(final.parents[1])


def _ensure_namespace(ns_dir: Path) -> None:
    """Minari's ``namespace_metadata.json`` for ``vlapro/`` (so ``minari list local`` shows it)."""
    path = ns_dir / "namespace_metadata.json"
    if not path.exists():
        _atomic_write_json(path, {"description": "vlapro-envs: scripted-expert demonstrations per task"})
    for task_dir in ns_dir.iterdir():
        sub = task_dir / "namespace_metadata.json"
        if task_dir.is_dir() and not task_dir.name.startswith(".") and not sub.exists():
            _atomic_write_json(sub, {})


# -- recording --------------------------------------------------------------------------------


@dataclass
class RecordSummary:
    """What :func:`record_demos` did for one task."""

    task: str
    dataset_id: str
    path: Path
    episodes: int
    successes: int
    seeds: list[int]
    failed_seeds: list[int]
    attempts: int
    env_steps: int
    resumed_episodes: int  # taken from staging (an earlier, interrupted run)
    wall_s: float
    size_bytes: int
    skipped_existing: bool = False

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["path"] = str(self.path)
        return d


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _config(task: str, seed: Any, keep_failures: bool, pixels: bool, jpeg: bool,
            post_success_steps: Any, max_episode_steps: Any, frame_size: Any = None, camera: Any = None) -> _Config:
    if frame_size is not None and not pixels:
        raise DemosArgumentError(f"frame_size={short_repr(frame_size)} is for frames; pass pixels=True with it")
    if camera is not None:
        if not pixels:
            raise DemosArgumentError(f"camera={short_repr(camera)} is for frames; pass pixels=True with it")
        if camera not in CAMERAS:
            raise DemosArgumentError(f"camera must be one of {list(CAMERAS)}, got {short_repr(camera)}")
    return _Config(
        task=get_task(task).name,
        seed=_check_int("seed", seed, 0),
        keep_failures=bool(keep_failures),
        pixels=bool(pixels),
        jpeg=bool(jpeg),
        post_success_steps=_check_int("post_success_steps", post_success_steps, 0),
        max_episode_steps=_check_int("max_episode_steps", max_episode_steps, 1),
        frame_size=(None if not pixels else DEFAULT_FRAME_SIZE if frame_size is None
                    else _check_int("frame_size", frame_size, MIN_FRAME_SIZE)),
        camera=None if camera in (None, DEFAULT_CAMERA) else camera,
    )


@contextmanager
def _recorder_lock(final: Path, task: str) -> Iterator[None]:
    """One recorder per dataset: :class:`RecorderBusyError` for a second one (see the module doc)."""
    from vlapro_envs.storage import SaveLockedError, path_lock

    try:
        with path_lock(final, f"the demonstrations of task {task!r}"):
            yield
    except SaveLockedError as exc:
        raise RecorderBusyError(f"{exc}; two recorders cannot share one dataset") from None


def _clean_leftovers(final: Path) -> None:
    """Remove what killed runs left beside the dataset: ``.building-*`` and ``.old-*`` folders."""
    if final.parent.is_dir():
        for kind in ("building", "old"):
            for p in final.parent.glob(f".{final.name}.{kind}-*"):
                shutil.rmtree(p, ignore_errors=True)


def _exists_error(task: str, path: Path) -> DatasetExistsError:
    return DatasetExistsError(
        f"dataset {dataset_id(task)!r} already exists at {path}; pass overwrite=True "
        f"(--overwrite on the command line) to replace it"
    )


def record_demos(
    task: str,
    n_episodes: int = 50,
    root: str | os.PathLike | None = None,
    seed: int = 0,
    keep_failures: bool = False,
    pixels: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    *,
    jpeg: bool = False,
    post_success_steps: int = POST_SUCCESS_STEPS,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    max_attempts: int | None = None,
    frame_size: int | None = None,
    camera: str | None = None,
    _bar: Any = None,
) -> RecordSummary:
    """Record ``n_episodes`` successful scripted-expert episodes of ``task`` as a Minari dataset.

    Args:
        task: catalog name (unknown names raise the catalog's ``KeyError``).
        n_episodes: successful episodes wanted (the paper's default: 50).
        root: datasets folder (``None``: Minari's default, see :func:`default_root`).
        seed: first seed; seeds ``seed, seed + 1, ...`` are drawn in order.
        keep_failures: also keep the failed episodes met on the way (``success=False``).
        pixels: record ``obs_mode="state+pixels"`` (a Dict observation with a square frame).
        overwrite: replace an existing dataset (else :class:`DatasetExistsError`); also discards
            staged episodes recorded with other parameters.
        progress: show a tqdm bar.
        jpeg: store frames JPEG-encoded (Minari's lossy option, about 20x smaller); default
            lossless, so :func:`load_demos` returns exactly the rendered frames.
        post_success_steps: steps kept after the first success (default 10).
        max_episode_steps: the time limit (500, Meta-World's).
        max_attempts: seeds tried at most (default ``2 * n_episodes + 10``).
        frame_size: the frames' side in pixels with ``pixels=True`` (default 224; e.g. 64 for a
            CPU-sized pixel policy), rendered at that size, not resized.
        camera: the frames' camera with ``pixels=True``, one of
            :data:`vlapro_envs.rendering.CAMERAS` (default the env's, ``"corner2"``).

    Returns:
        a :class:`RecordSummary`.
    """
    t0 = time.perf_counter()
    spec = get_task(task)
    n = _check_int("n_episodes", n_episodes, 1)
    cfg = _config(spec.name, seed, keep_failures, pixels, jpeg, post_success_steps, max_episode_steps, frame_size,
                  camera)
    cap = 2 * n + 10 if max_attempts is None else _check_int("max_attempts", max_attempts, n)
    root_p = _root(root)
    final = root_p / dataset_id(spec.name)
    with _recorder_lock(final, spec.name):
        _clean_leftovers(final)
        if final.exists() and not overwrite:
            raise _exists_error(spec.name, final)
        staging = _Staging(_staging_path(spec.name, root_p), cfg)
        try:
            staging.open()
        except StagingMismatchError:
            if not overwrite:
                raise
            shutil.rmtree(staging.path)
            staging.open()

        own_bar = _bar is None and progress
        bar_cm: Any = nullcontext(_bar)
        if own_bar:
            from tqdm import tqdm

            bar_cm = tqdm(total=n, desc=spec.name, unit="ep", dynamic_ncols=True, file=sys.stderr)
        env = expert = None
        kept: list[dict[str, Any]] = []
        failed: list[int] = []
        successes = resumed = steps = attempts = 0
        with bar_cm as bar, warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            try:
                s = cfg.seed
                while successes < n:
                    if attempts >= cap:
                        raise ExpertFailureError(
                            f"the {spec.name!r} expert reached {successes}/{n} successes in {attempts} seeds "
                            f"({cfg.seed}..{s - 1}; failed: {failed}); raise max_attempts, lower n_episodes, "
                            f"or pass keep_failures=True to keep the failures"
                        )
                    attempts += 1
                    meta = staging.load_meta(s)
                    if meta is not None:
                        resumed += 1
                    else:
                        if env is None:
                            env, expert = _make_env(cfg), _expert(spec.name)
                        episode = _run_episode(env, expert, s, cfg, spec)
                        meta = staging.save(episode, keep_arrays=episode["meta"]["success"] or cfg.keep_failures)
                    steps += meta["steps"]
                    if meta["success"]:
                        successes += 1
                        kept.append(meta)
                        if bar is not None:
                            bar.update(1)
                    else:
                        failed.append(s)
                        if cfg.keep_failures:
                            kept.append(meta)
                        if bar is not None:
                            bar.set_postfix_str(f"{spec.name} failed seeds {len(failed)}")
                    s += 1
            finally:
                if env is not None:
                    env.close()
            if final.exists() and not overwrite:  # appeared while we recorded
                raise _exists_error(spec.name, final)
            seeds = [m["seed"] for m in kept]
            skipped = [] if cfg.keep_failures else failed
            metadata = _dataset_metadata(cfg, spec, n, seeds, failed, skipped, attempts, steps)
            _build_dataset(cfg, spec, staging, kept, metadata, final, env)
        shutil.rmtree(staging.path, ignore_errors=True)
        return RecordSummary(
            task=spec.name, dataset_id=dataset_id(spec.name), path=final, episodes=len(kept),
            successes=successes, seeds=seeds, failed_seeds=failed, attempts=attempts, env_steps=steps,
            resumed_episodes=resumed, wall_s=time.perf_counter() - t0, size_bytes=_size(final),
        )


def _matches(path: Path, cfg: _Config, n: int) -> bool:
    """Whether the dataset at ``path`` was recorded with exactly these parameters."""
    try:
        meta = _metadata(path)
    except (OSError, ValueError):
        return False
    return meta.get("vlapro", {}).get("recording") == cfg.to_dict() | {"n_episodes": n}


def record_split(
    split: str = "seen",
    n_episodes: int = 50,
    root: str | os.PathLike | None = None,
    seed: int = 0,
    keep_failures: bool = False,
    pixels: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    *,
    tasks: Sequence[str] | None = None,
    jpeg: bool = False,
    post_success_steps: int = POST_SUCCESS_STEPS,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    max_attempts: int | None = None,
    frame_size: int | None = None,
    camera: str | None = None,
) -> list[RecordSummary]:
    """:func:`record_demos` for every task of ``split`` (or exactly ``tasks``, any split), one bar over all.

    Resuming a split: a task whose dataset already exists *with exactly these parameters* is
    complete and is skipped (``skipped_existing=True``), so rerunning an interrupted split run
    continues where it stopped. Any other existing dataset is refused, before anything is
    recorded, unless ``overwrite=True``.
    """
    if split not in SPLITS:
        raise DemosArgumentError(f"split must be one of {list(SPLITS)}, got {short_repr(split)}")
    if tasks is None:
        names = [t.name for t in list_tasks(split=split)]
    else:
        if isinstance(tasks, str):
            raise DemosArgumentError(f"tasks must be a list of task names, got the string {short_repr(tasks)}")
        names = [get_task(t).name for t in tasks]
        if not names:
            raise DemosArgumentError("tasks is empty; give at least one task name")
    n = _check_int("n_episodes", n_episodes, 1)
    root_p = _root(root)
    todo, done = [], []
    for name in names:
        cfg = _config(name, seed, keep_failures, pixels, jpeg, post_success_steps, max_episode_steps, frame_size,
                      camera)
        path = root_p / dataset_id(name)
        if path.exists() and not overwrite:
            if not _matches(path, cfg, n):
                raise _exists_error(name, path)
            done.append(name)
        else:
            todo.append(name)
    summaries: dict[str, RecordSummary] = {}
    for name in done:
        path = root_p / dataset_id(name)
        meta = _metadata(path)["vlapro"]
        summaries[name] = RecordSummary(
            task=name, dataset_id=dataset_id(name), path=path, episodes=len(meta["seeds"]),
            successes=meta["n_successes"], seeds=meta["seeds"], failed_seeds=meta["failed_seeds"],
            attempts=meta["attempts"], env_steps=meta["total_env_steps"], resumed_episodes=0,
            wall_s=0.0, size_bytes=_size(path), skipped_existing=True,
        )
    bar_cm: Any = nullcontext(None)
    if progress and todo:
        from tqdm import tqdm

        bar_cm = tqdm(total=n * len(todo), desc="demos" if tasks is not None else f"{split} demos", unit="ep", dynamic_ncols=True, file=sys.stderr)
    with bar_cm as bar:
        for name in todo:
            if bar is not None:
                bar.set_postfix_str(name)
            summaries[name] = record_demos(
                name, n, root_p, seed, keep_failures, pixels, overwrite, progress=False, jpeg=jpeg,
                post_success_steps=post_success_steps, max_episode_steps=max_episode_steps,
                max_attempts=max_attempts, frame_size=frame_size, camera=camera, _bar=bar,
            )
    return [summaries[name] for name in names]


# -- loading ----------------------------------------------------------------------------------


@dataclass
class DemoEpisode:
    """One recorded episode, as recorded. ``T`` actions; observations and annotation have ``T + 1``.

    ``observations[t]`` is what the expert saw before ``actions[t]``; ``stages[t]`` and
    ``procedural_states[t]`` are ``info["stage"]`` / ``info["procedural_state"]`` returned
    with ``observations[t]`` (``t = 0``: from ``reset``).
    """

    id: int
    task: str
    seed: int
    instruction: str
    instruction_index: int
    success: bool
    steps_to_success: int
    observations: Any  # (T+1, 39) float64, or {"state": ..., "pixels": (T+1, H, W, 3) uint8}
    actions: np.ndarray  # (T, 4) float32
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    stages: np.ndarray  # (T+1,) int16
    successes: np.ndarray  # (T+1,) bool, info["success"]
    procedural_state_codes: dict[str, np.ndarray] = field(repr=False)  # field -> (T+1,) int16
    procedural_states: list[dict[str, str]] = field(repr=False)  # T+1 dicts of the 5 fields

    def __len__(self) -> int:
        return len(self.actions)

    def __repr__(self) -> str:
        return (
            f"DemoEpisode(id={self.id}, task={self.task!r}, seed={self.seed}, steps={len(self)}, "
            f"success={self.success}, stages={sorted(set(self.stages.tolist()))}, instruction={self.instruction!r})"
        )


def open_dataset(task: str, root: str | os.PathLike | None = None) -> Any:
    """The task's dataset as a :class:`minari.MinariDataset` (``FileNotFoundError`` if absent)."""
    path = dataset_path(task, root) / "data"
    if not (path / "metadata.json").is_file():
        raise DatasetNotFoundError(
            f"no dataset {dataset_id(task)!r} under {_root(root)}; record it with "
            f"`vlapro demos --tasks {get_task(task).name}` or vlapro_envs.experiments.demos.record_demos"
        )
    from minari import MinariDataset

    return MinariDataset(path)


def _decode_states(codes: dict[str, np.ndarray], vl: dict[str, Any]) -> list[dict[str, str]]:
    values = vl["schema"]["values"]
    subtasks = vl["subtasks"]
    cols: dict[str, list[str]] = {}
    for f in vl["schema"]["fields"]:
        table = subtasks if f == "subtask" else values[f]
        cols[f] = [table[int(c)] for c in codes[f]]
    n = len(codes["subtask"])
    return [{f: cols[f][t] for f in vl["schema"]["fields"]} for t in range(n)]


def iter_demos(task: str, root: str | os.PathLike | None = None) -> Iterator[DemoEpisode]:
    """Episodes of the task's dataset one at a time (for pixel datasets that do not fit in memory)."""
    ds = open_dataset(task, root)
    vl = ds.storage.metadata.get("vlapro")
    if not isinstance(vl, dict) or vl.get("format") != FORMAT_VERSION:
        raise DemosError(
            f"{ds.storage.data_path} is not a {FORMAT_VERSION} dataset (metadata 'vlapro.format' is "
            f"{None if not isinstance(vl, dict) else vl.get('format')!r})"
        )
    metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
    for ep, meta in zip(ds.iterate_episodes(), metas):
        ps = ep.infos["procedural_state"]
        codes = {f: np.asarray(ps[f]) for f in vl["schema"]["fields"]}
        yield DemoEpisode(
            id=int(ep.id),
            task=vl["task"],
            seed=int(meta["seed"]),
            instruction=str(meta["instruction"]),
            instruction_index=int(meta["instruction_index"]),
            success=bool(meta["success"]),
            steps_to_success=int(meta["steps_to_success"]),
            observations=ep.observations,
            actions=ep.actions,
            rewards=ep.rewards,
            terminations=ep.terminations,
            truncations=ep.truncations,
            stages=np.asarray(ep.infos["stage"]),
            successes=np.asarray(ep.infos["success"]),
            procedural_state_codes=codes,
            procedural_states=_decode_states(codes, vl),
        )


def load_demos(task: str, root: str | os.PathLike | None = None) -> list[DemoEpisode]:
    """Every episode of ``task``'s dataset, in seed order, exactly as recorded.

    Procedural states are decoded with the schema table stored in the dataset's own metadata,
    so a dataset stays readable after the schema gains values.
    """
    return list(iter_demos(task, root))
