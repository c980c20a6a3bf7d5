"""Running one job: its episodes step together in one process, on envs pooled across jobs.

:func:`run_job` is what every backend calls in its workers (through :func:`run_job_payload`,
plain data in and out). Each worker keeps a pool of envs per env id and settings
(:func:`pooled_env`), since making a suite env costs as much as running an episode.

Fault injection, for the engine's own tests (unset, nothing happens): :data:`FAULT_ENV` =
``<marker file>:<job key>:<step>`` makes the first worker that reaches ``step`` of that job
create the marker and then fail as :data:`FAULT_KIND_ENV` says: ``kill`` (the default: SIGKILL
itself), ``stop`` (SIGSTOP itself: a stuck worker) or ``hang`` (take a lock it already holds: a
deadlocked worker). A re-run finds the marker and goes on. An empty marker fails every run, and
the job key ``*`` matches every job.
"""

from __future__ import annotations

import importlib
import os
import signal
import threading
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.experiments.engine_jobs import (
    METHOD_KINDS,
    Controller,
    EngineError,
    EpisodeRecord,
    Job,
    records_to_json,
)

__all__ = [
    "run_job",
    "run_job_payload",
    "pooled_env",
    "POOLS_KEPT",
    "POOL_COST_KEPT",
    "PIXEL_ENV_COST",
    "FAULT_ENV",
    "FAULT_KIND_ENV",
    "FAULT_KINDS",
]

FAULT_ENV = "VLAPRO_ENGINE_KILL_ONCE"
"""Fault injection for the engine's own tests: ``<marker file>:<job key>:<step>`` (module docstring)."""
FAULT_KIND_ENV = "VLAPRO_ENGINE_FAULT_KIND"
"""How the worker hit by :data:`FAULT_ENV` fails: one of :data:`FAULT_KINDS` (default ``kill``)."""
FAULT_KINDS = ("kill", "stop", "hang")


_WORKER_CACHE: dict[Any, Any] = {}
"""Per-process cache the builders share (loaded models, embedders): one load per worker and run."""


POOLS_KEPT = 3
"""Env pools a worker keeps (one per env id and settings), least recently used closed first."""
POOL_COST_KEPT = 240
"""Most env cost a worker's pools hold, in state envs: three pools of 30 state envs fit (90); of envs
that render frames (:data:`PIXEL_ENV_COST` each), two (240), so two workers stay within a 24 GB machine."""
PIXEL_ENV_COST = 4
"""The pool cost of an env with one renderer, against 1 for a state env; each further renderer adds
``PIXEL_ENV_COST - 1``. A renderer is its observation's (``obs_mode`` with pixels, a ``render_mode``) or
its RGB-D sensor's (``render_rgbd``, which a perception backbone reads: ``pooled_env(sensor=True)``, or
found once the env has rendered). Measured (pick-place, EGL on Mesa llvmpipe, RSS per env beyond the
first of 11 in one process): state 26 MB; after ``render_rgbd(128, 128)`` 93 MB; ``obs_mode="state+pixels"``
93 MB at 64x64 and 94 MB at 224x224 (the GL context and MuJoCo's 640x480 offscreen buffer, whatever the
frame size); both 161 MB. So 3.6 state envs per renderer env, 6.2 with two renderers. A worker with 30
envs under the shipped backbone (``PerceivedStateWrapper``) holds 3.2 GB (torch and the backbone 0.25 GB)."""


def _env_cost(kwargs: Mapping[str, Any], *, sensor: bool = False, env: Any = None) -> int:
    """One pooled env's cost: 1, plus ``PIXEL_ENV_COST - 1`` per renderer it holds or will hold: its
    observation's (``kwargs``), its RGB-D sensor's when ``sensor``, or as many as ``env`` has open
    (an env a perceived job made render keeps its sensor's context)."""
    declared = int("pixels" in str(kwargs.get("obs_mode", "state")) or kwargs.get("render_mode") is not None)
    declared += int(bool(sensor))
    found = int(getattr(getattr(env, "unwrapped", None), "open_renderers", 0))
    return 1 + (PIXEL_ENV_COST - 1) * max(declared, found)


def pooled_env(cache: dict, env_id: str, i: int, *, max_steps: int, sensor: bool = False, **kwargs: Any) -> Any:
    """Env ``i`` of this worker's pool for ``(env_id, max_steps, kwargs)``, made once and reused by later jobs.

    Making a suite env parses its MuJoCo model (a few hundred ms); stepping it costs about a
    millisecond, so a job of 30 episodes would spend as long building its envs as running them.
    Reuse is safe because ``reset(seed=s)`` fully determines an episode (the suite's seeding
    contract, checked by ``check_suite_env``), whatever the env ran before. The pool's envs are
    made with ``terminate_on_success=True``; the pools of the :data:`POOLS_KEPT` most recently
    used ``(env_id, ...)`` keys are kept (jobs come task by task), older ones closed, and fewer
    while the pools would hold more than :data:`POOL_COST_KEPT` (frame-rendering envs are heavy:
    :data:`PIXEL_ENV_COST`). ``sensor=True`` says the caller will render the env's RGB-D sensor
    (``render_rgbd``: a job under a perception backbone), so the env about to be made is costed as
    rendering; envs already made are costed by the renderers they hold. It is not an env setting: the
    env is the same, and shares the pool of its settings.
    """
    import gymnasium as gym

    key = ("env-pool", env_id, max_steps, tuple(sorted(kwargs.items())))
    order = cache.setdefault(("env-pool-order",), [])
    sensed = cache.setdefault(("env-pool-sensor",), set())  # pools a caller said it renders the sensor of
    if key in order:
        order.remove(key)
    order.append(key)
    if sensor:
        sensed.add(key)

    def cost() -> int:
        held = sum(_env_cost(dict(k[3]), sensor=k in sensed, env=env) for k in order for env in cache.get(k, []))
        return held + (_env_cost(kwargs, sensor=sensor) if len(cache.get(key, [])) <= i else 0)  # and the one to make

    while len(order) > POOLS_KEPT or (len(order) > 1 and cost() > POOL_COST_KEPT):
        old = order.pop(0)
        sensed.discard(old)
        for env in cache.pop(old, []):
            env.close()
    pool = cache.setdefault(key, [])
    while len(pool) <= i:
        pool.append(gym.make(env_id, max_episode_steps=max_steps, terminate_on_success=True, **kwargs))
    return pool[i]


def _builder(kind: str) -> Callable[[Job, dict], tuple[Controller, Callable[[int], Any]]]:
    path = METHOD_KINDS[kind]
    module, fn = path.split(":")
    return getattr(importlib.import_module(module), fn)


def _stack(obs: Sequence[Any]) -> Any:
    if isinstance(obs[0], Mapping):
        return {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    return np.stack(obs)


def _put(batch: Any, i: int, o: Any) -> None:
    if isinstance(batch, dict):
        for k in batch:
            batch[k][i] = o[k]
    else:
        batch[i] = o


def _fault_point(job: Job) -> int | None:
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return None
    marker, key, step = spec.rsplit(":", 2)
    if key not in (job.key, "*") or (marker and Path(marker).exists()):
        return None
    return int(step)


def _fail_here(job: Job) -> None:
    """The injected fault (:data:`FAULT_ENV`): mark, then die, stop or deadlock as :data:`FAULT_KIND_ENV` says."""
    marker = os.environ[FAULT_ENV].rsplit(":", 2)[0]
    kind = os.environ.get(FAULT_KIND_ENV, "kill")
    if kind not in FAULT_KINDS:
        raise EngineError(f"{FAULT_KIND_ENV} must be one of {FAULT_KINDS}, got {kind!r}")
    if marker:
        Path(marker).write_text(job.key)
    if kind == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    elif kind == "stop":
        os.kill(os.getpid(), signal.SIGSTOP)
    else:
        lock = threading.Lock()
        lock.acquire()
        lock.acquire()  # a deadlock: nothing ever releases it


def run_job(job: Job, cache: dict | None = None) -> list[EpisodeRecord]:
    """Run one job's episodes together (one env each, one batched :class:`Controller` call per step)."""
    cache = _WORKER_CACHE if cache is None else cache
    controller, make_env = _builder(job.method.kind)(job, cache)
    n = len(job.seeds)
    envs = [make_env(i) for i in range(n)]
    fault = _fault_point(job)
    records = [EpisodeRecord(job.method.name, job.task, job.train_seed, s) for s in job.seeds]
    try:
        first = [env.reset(seed=s) for env, s in zip(envs, job.seeds)]
        obs = _stack([o for o, _ in first])
        infos = [info for _, info in first]
        controller.reset(obs, infos)
        active = np.ones(n, dtype=bool)
        t = 0
        while active.any():
            if fault is not None and t == fault:
                _fail_here(job)
            actions = controller.act(obs, infos, active)
            for i in np.flatnonzero(active):
                o, r, term, trunc, info = envs[i].step(actions[i])
                rec = records[i]
                rec.steps += 1
                rec.reward += float(r)
                _put(obs, i, o)
                infos[i] = info
                if info.get("success") and rec.first_success is None:
                    rec.success, rec.first_success = True, rec.steps
                if term or trunc or rec.steps >= job.max_steps:
                    active[i] = False
            t += 1
        for i, rec in enumerate(records):
            rec.extra = controller.extra(i, infos[i])
    finally:
        if not getattr(make_env, "pooled", False):
            for env in envs:
                env.close()
    return records


def run_job_payload(job: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Worker entry point: plain data in and out (a Ray task and a local worker both call it)."""
    quiet_worker()
    return records_to_json(run_job(Job.from_dict(job)))


def quiet_worker() -> None:
    """One torch thread per worker (the workers are the parallelism) and no known-harmless warnings."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
