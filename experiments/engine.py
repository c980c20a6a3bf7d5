"""The one rollout engine: a list of jobs in, one record per episode out, on local processes or Ray.

Every experiment of the project (VLA-Pro's table 1, BehaviorVLA's table 3 and sweeps, the
expert and transfer-ceiling benchmarks) describes its work as :class:`Job` values and hands
them to :func:`run_jobs`. A job is one *unit*: a :class:`Method` on one task, for one training
seed (the model folder ``run``), over a tuple of episode seeds. Inside a job the episodes step
together: one env per episode, one batched policy call per step for all episodes still running
(:class:`Controller`), each episode from ``reset(seed=s)`` until its first success (the envs are
made with ``terminate_on_success=True``) or ``max_steps``. Finished episodes are not stepped
again (a Gymnasium vector env would step them, or reset them, with every call).

Records are a function of the job alone: the same job list gives the same records whatever the
number of workers or the backend (``local``: a process pool; ``ray``: one Ray task per job),
because a job never shares state with another and its episodes are seeded by their own seeds.
A worker that dies mid-job has its job re-run (Ray retries the task; the local backend starts a
fresh worker for it), and every finished job is checkpointed as JSON under ``checkpoint_dir``
with a fingerprint of what decides it, so an interrupted run resumes on either backend. On the
local backend a worker that dies costs only its own job, a job whose
worker is stuck past ``job_timeout`` is killed and re-run once, and SIGTERM or SIGINT to the
parent ends every worker (:mod:`~vlapro_envs.experiments.engine_workers`); a checkpoint record
is checked field by field before it is reused (:mod:`~vlapro_envs.experiments.engine_checkpoints`).

What a method does is not the engine's business: a method *kind* names a builder (an import
path, so a worker process or a Ray node can resolve it) that returns the job's
:class:`Controller` and the function that makes each episode's env. The kinds of the project
are in :data:`METHOD_KINDS`; :func:`register_method_kind` adds one.

Example:
    >>> from vlapro_envs.experiments.engine import Job, Method, run_jobs
    >>> jobs = [Job(Method("expert"), "reach", seeds=(0, 1), max_steps=100)]
    >>> [(r.seed, r.success) for r in run_jobs(jobs, progress=False)]
    [(0, True), (1, True)]

The engine is this module (:func:`run_jobs`) over five modules, one idea each, all re-exported here: what to run
(:mod:`~vlapro_envs.experiments.engine_jobs`), running one job
(:mod:`~vlapro_envs.experiments.engine_episodes`), the local worker processes
(:mod:`~vlapro_envs.experiments.engine_workers`), the backends
(:mod:`~vlapro_envs.experiments.engine_backends`) and the checkpoint records
(:mod:`~vlapro_envs.experiments.engine_checkpoints`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

from vlapro_envs.errors import short_repr
from vlapro_envs.experiments.engine_backends import BACKENDS, LocalBackend, RayBackend, make_backend
from vlapro_envs.experiments.engine_checkpoints import (
    CHECKPOINT_FORMAT,
    GATES_DIR,
    CheckpointRecordError,
    CheckpointRootError,
    Checkpoints,
    gate_path,
)
from vlapro_envs.experiments.engine_episodes import (
    FAULT_ENV,
    FAULT_KIND_ENV,
    PIXEL_ENV_COST,
    POOL_COST_KEPT,
    POOLS_KEPT,
    pooled_env,
    run_job,
)
from vlapro_envs.experiments.engine_jobs import (
    DEFAULT_K,
    METHOD_KINDS,
    Controller,
    EngineError,
    EpisodeRecord,
    Job,
    Method,
    records_by_job,
    records_from_json,
    records_to_json,
    register_method_kind,
)
from vlapro_envs.experiments.engine_workers import JOB_TIMEOUT_S, JobTimeoutError, WorkerLostError

__all__ = [
    "EngineError",
    "JobTimeoutError",
    "WorkerLostError",
    "CheckpointRecordError",
    "CheckpointRootError",
    "Method",
    "Job",
    "EpisodeRecord",
    "Controller",
    "METHOD_KINDS",
    "DEFAULT_K",
    "register_method_kind",
    "run_job",
    "run_jobs",
    "pooled_env",
    "POOLS_KEPT",
    "POOL_COST_KEPT",
    "PIXEL_ENV_COST",
    "LocalBackend",
    "RayBackend",
    "make_backend",
    "BACKENDS",
    "JOB_TIMEOUT_S",
    "records_to_json",
    "records_from_json",
    "records_by_job",
    "CHECKPOINT_FORMAT",
    "GATES_DIR",
    "gate_path",
    "FAULT_ENV",
    "FAULT_KIND_ENV",
]


def run_jobs(
    jobs: Sequence[Job],
    backend: Any = None,
    *,
    checkpoint_dir: str | Path | None = None,
    fresh: bool = False,
    progress: bool = True,
    desc: str = "episodes",
    stats: dict[str, Any] | None = None,
) -> list[EpisodeRecord]:
    """Run ``jobs`` on ``backend`` (default: :class:`LocalBackend` on every core); records in job order.

    With ``checkpoint_dir``, each finished job is written there (atomically) and a later call
    with the same folder reuses every job whose fingerprint (the job, plus a digest of its
    ``run`` folder's files) still matches; ``fresh`` ignores them. The folder is made and
    checked, and every record reused is checked field by field, before any job runs
    (:class:`CheckpointRootError`, :class:`CheckpointRecordError`). ``stats``, if given, is
    filled with ``{"jobs", "resumed", "run", "stale", "wall_s", "backend"}``.
    """
    jobs = list(jobs)
    for j in jobs:
        if not isinstance(j, Job):
            raise EngineError(f"jobs must be Job values, got {short_repr(j)}")
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise EngineError(f"the job list holds the same job twice ({dup})")
    backend = LocalBackend() if backend is None else backend
    ckpt = Checkpoints(checkpoint_dir, fresh)
    out: list[list[EpisodeRecord] | None] = [ckpt.load(j) for j in jobs]
    todo = [i for i, r in enumerate(out) if r is None]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(len(j.seeds) for j in jobs), desc=desc, unit="ep")
        bar.update(sum(len(jobs[i].seeds) for i, r in enumerate(out) if r is not None))
    t0 = time.perf_counter()
    results = backend.map([jobs[i].to_dict() for i in todo])
    try:
        for local_i, recs in results:
            i = todo[local_i]
            out[i] = records_from_json(recs)
            ckpt.save(jobs[i], out[i], time.perf_counter() - t0)
            if bar is not None:
                bar.update(len(jobs[i].seeds))
    finally:
        close = getattr(results, "close", None)
        if close is not None:  # a generator's clean-up (ending its workers) runs now, not when collected
            close()
        if bar is not None:
            bar.close()
    if stats is not None:
        stats.update(jobs=len(jobs), resumed=ckpt.resumed, run=len(todo), wall_s=time.perf_counter() - t0,
                     stale=ckpt.stale, backend=getattr(backend, "name", type(backend).__name__))
    return [r for recs in out for r in recs]  # type: ignore[union-attr]
