"""Recording scripted-expert demonstrations, resumably: roll the expert out, stage each episode, build the dataset.

The rules of recording (seeds drawn in order until ``n_episodes`` successes, the cut
:data:`POST_SUCCESS_STEPS` steps after the first success, failures skipped or kept, one recorder
per dataset, a dataset never replaced without ``overwrite``) are described in
:mod:`vlapro_envs.experiments.demos`, the public entry point. Finished episodes go through
:mod:`.demo_staging`; the dataset is written by :mod:`.minari_format`.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import warnings
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from vlapro_envs.bimanual.catalog import resolve_task as get_task  # single-arm and VLAPro/bimanual-* ids
from vlapro_envs.catalog import SPLITS, TaskSpec, list_tasks
from vlapro_envs.errors import short_repr
from vlapro_envs.experiments.demo_errors import (
    DatasetExistsError,
    DemosArgumentError,
    ExpertFailureError,
    RecorderBusyError,
    StagingMismatchError,
)
from vlapro_envs.experiments.demo_staging import Staging, staging_path
from vlapro_envs.experiments.minari_format import (
    FORMAT_VERSION,
    build_dataset,
    clean_leftovers,
    dataset_folder_metadata,
    dataset_id,
    dataset_metadata,
    episode_arrays,
    resolve_root,
)
from vlapro_envs.rendering import CAMERAS, DEFAULT_CAMERA

__all__ = [
    "POST_SUCCESS_STEPS",
    "MAX_EPISODE_STEPS",
    "DEFAULT_FRAME_SIZE",
    "MIN_FRAME_SIZE",
    "RecordSummary",
    "record_demos",
    "record_split",
]

POST_SUCCESS_STEPS = 10
"""Steps recorded after the first success (the policy sees the goal held), then the cut."""
MAX_EPISODE_STEPS = 500
DEFAULT_FRAME_SIZE = 224
"""Frames' side with ``pixels=True`` unless ``frame_size`` says otherwise (the paper's image size)."""
MIN_FRAME_SIZE = 16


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


# -- one episode ------------------------------------------------------------------------------


def _make_env(cfg: _Config) -> Any:
    import gymnasium as gym

    kwargs: dict[str, Any] = {"max_episode_steps": cfg.max_episode_steps}
    if cfg.pixels:
        kwargs.update(obs_mode="state+pixels", height=cfg.frame_size, width=cfg.frame_size)
        if cfg.camera is not None:
            kwargs["camera_name"] = cfg.camera
    return gym.make(get_task(cfg.task).env_id, **kwargs)


def _expert(task: str) -> Any:
    from vlapro_envs.bimanual.experts import make_expert  # falls back to the single-arm experts

    return make_expert(task)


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
    arrays = episode_arrays(observations, actions, rewards, terms, truncs, infos, task)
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


@contextmanager
def _recorder_lock(final: Path, task: str) -> Iterator[None]:
    """One recorder per dataset: :class:`RecorderBusyError` for a second one (see the module doc)."""
    from vlapro_envs.storage import SaveLockedError, path_lock

    try:
        with path_lock(final, f"the demonstrations of task {task!r}"):
            yield
    except SaveLockedError as exc:
        raise RecorderBusyError(f"{exc}; two recorders cannot share one dataset") from None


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
        root: datasets folder (``None``: Minari's default, see :func:`vlapro_envs.datasets.default_root`).
        seed: first seed; seeds ``seed, seed + 1, ...`` are drawn in order.
        keep_failures: also keep the failed episodes met on the way (``success=False``).
        pixels: record ``obs_mode="state+pixels"`` (a Dict observation with a square frame).
        overwrite: replace an existing dataset (else :class:`DatasetExistsError`); also discards
            staged episodes recorded with other parameters.
        progress: show a tqdm bar.
        jpeg: store frames JPEG-encoded (Minari's lossy option, about 20x smaller); default
            lossless, so ``load_demos`` returns exactly the rendered frames.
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
    root_p = resolve_root(root)
    final = root_p / dataset_id(spec.name)
    with _recorder_lock(final, spec.name):
        clean_leftovers(final)
        if final.exists() and not overwrite:
            raise _exists_error(spec.name, final)
        staging = Staging(staging_path(spec.name, root_p), cfg.to_dict())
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
            metadata = dataset_metadata(spec, cfg.to_dict(), n, seeds, failed, skipped, attempts, steps,
                                        algorithm=type(expert or _expert(spec.name)).__name__)
            if env is None:  # every episode came from staging: an env only for its spec and spaces
                env = _make_env(cfg)
                env.close()
            build_dataset(final, kept, staging.load_arrays, metadata, env, jpeg=cfg.jpeg)
        shutil.rmtree(staging.path, ignore_errors=True)
        return RecordSummary(
            task=spec.name, dataset_id=dataset_id(spec.name), path=final, episodes=len(kept),
            successes=successes, seeds=seeds, failed_seeds=failed, attempts=attempts, env_steps=steps,
            resumed_episodes=resumed, wall_s=time.perf_counter() - t0, size_bytes=_size(final),
        )


def _matches(path: Path, cfg: _Config, n: int) -> bool:
    """Whether the dataset at ``path`` was recorded with exactly these parameters (its observations may be perceived)."""
    try:
        meta = dataset_folder_metadata(path)
    except (OSError, ValueError):
        return False
    recording = dict(meta.get("vlapro", {}).get("recording") or {})
    recording.pop("observation", None)  # demos replayed with perceived observations (.demo_perceive) hold the same episodes
    return recording == cfg.to_dict() | {"n_episodes": n}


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
    workers: int = 1,
) -> list[RecordSummary]:
    """:func:`record_demos` for every task of ``split`` (or exactly ``tasks``, any split), one bar over all.

    ``workers``: processes recording tasks side by side (forked on Linux, else spawned:
    :data:`vlapro_envs.experiments.units.FORK`; the same datasets as one process, each task's seeds
    drawn in order as ever; the bar then counts tasks).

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
    workers = _check_int("workers", workers, 1)
    root_p = resolve_root(root)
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
        meta = dataset_folder_metadata(path)["vlapro"]
        summaries[name] = RecordSummary(
            task=name, dataset_id=dataset_id(name), path=path, episodes=len(meta["seeds"]),
            successes=meta["n_successes"], seeds=meta["seeds"], failed_seeds=meta["failed_seeds"],
            attempts=meta["attempts"], env_steps=meta["total_env_steps"], resumed_episodes=0,
            wall_s=0.0, size_bytes=_size(path), skipped_existing=True,
        )
    kwargs = dict(n_episodes=n, root=root_p, seed=seed, keep_failures=keep_failures, pixels=pixels, overwrite=overwrite,
                  progress=False, jpeg=jpeg, post_success_steps=post_success_steps, max_episode_steps=max_episode_steps,
                  max_attempts=max_attempts, frame_size=frame_size, camera=camera)
    if workers > 1 and len(todo) > 1:
        from vlapro_envs.experiments.units import FORK, map_units

        got = map_units(_record_unit, [{"task": name, **kwargs} for name in todo], min(workers, len(todo)),
                        "demos" if tasks is not None else f"{split} demos", progress=progress, start_method=FORK)
        summaries.update(zip(todo, got))
        todo = []
    bar_cm: Any = nullcontext(None)
    if progress and todo:
        from tqdm import tqdm

        bar_cm = tqdm(total=n * len(todo), desc="demos" if tasks is not None else f"{split} demos", unit="ep",
                      dynamic_ncols=True, file=sys.stderr)
    with bar_cm as bar:
        for name in todo:
            if bar is not None:
                bar.set_postfix_str(name)
            summaries[name] = record_demos(name, **kwargs, _bar=bar)
    return [summaries[name] for name in names]


def _record_unit(p: dict[str, Any]) -> RecordSummary:
    """One task's :func:`record_demos` in a worker process (:func:`record_split` with ``workers > 1``)."""
    return record_demos(p.pop("task"), **p)
