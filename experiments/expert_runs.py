"""Scripted experts on the rollout engine: one task's expert on one task's env, and a summary per job.

The expert benchmarks (``benchmarks/bench_experts.py``: each task's own expert;
``benchmarks/transfer_ceiling.py``: a seen task's expert on an unseen task) describe their work as
engine jobs of method kind ``expert`` (:func:`expert_job`) and run them with
:func:`run_expert_jobs`, which returns one summary dict per job: successes, rate, failed seeds,
mean steps to the first success and the episodes whose stage trace was malformed
(:class:`vlapro_envs.experiments.methods` logs ``stage_trace_ok``).

Example:
    >>> from vlapro_envs.experiments.expert_runs import expert_job, run_expert_jobs
    >>> [s["success_rate"] for s in run_expert_jobs([expert_job("reach", seeds=[0, 1], max_steps=100)],
    ...                                              progress=False)]
    [1.0]
"""

from __future__ import annotations

import time
import warnings
from typing import Any, Sequence

import numpy as np

from vlapro_envs.experiments.engine import EpisodeRecord, Job, LocalBackend, Method, records_by_job, run_jobs
from vlapro_envs.experiments.results import seed_spec

__all__ = ["MAX_STEPS", "expert_job", "summarize_expert_job", "run_expert_jobs"]

MAX_STEPS = 500
"""Meta-World's episode limit."""


def expert_job(env_task: str, policy_task: str | None = None, seeds: Sequence[int] = (), max_steps: int = MAX_STEPS,
               metaworld: bool = False) -> Job:
    """The engine job of ``policy_task``'s scripted expert (default ``env_task``'s own) on ``env_task`` over
    ``seeds``; ``metaworld`` runs Meta-World's stock policy instead of the suite's."""
    params = (() if policy_task in (None, env_task) else (("of", policy_task),)) + \
        ((("policy", "metaworld"),) if metaworld else ())
    return Job(Method("expert", params=params), env_task, tuple(seeds), max_steps=max_steps)


def summarize_expert_job(job: Job, records: Sequence[EpisodeRecord], wall_s: float = 0.0) -> dict[str, Any]:
    """One job's summary: ``env_task``, ``policy_task``, ``successes``, ``trials``, ``success_rate`` (4 decimals),
    ``seeds``, ``failed_seeds``, ``mean_steps_to_success``, ``stage_trace_violations`` and ``wall_s``."""
    successes = sum(bool(r.success) for r in records)
    steps = [r.first_success for r in records if r.success]
    return {
        "env_task": job.task,
        "policy_task": job.method.param("of") or job.task,
        "successes": successes,
        "trials": len(records),
        "success_rate": round(successes / len(records) if records else 0.0, 4),
        "seeds": seed_spec(job.seeds),
        "failed_seeds": [r.seed for r in records if not r.success],
        "mean_steps_to_success": round(float(np.mean(steps)), 1) if steps else None,
        "stage_trace_violations": [r.seed for r in records if not r.extra["stage_trace_ok"]],
        "wall_s": round(wall_s, 1),
    }


def run_expert_jobs(jobs: Sequence[Job], backend: Any = None, *, workers: int = 1, desc: str = "episodes",
                    progress: bool = True) -> list[dict[str, Any]]:
    """Run expert ``jobs`` on the engine (``backend``, default ``workers`` local processes); a summary per job, in
    order. Each job's ``wall_s`` is the run's wall time shared out by its episodes."""
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    jobs = list(jobs)
    t0 = time.perf_counter()
    records = run_jobs(jobs, backend or LocalBackend(max(1, workers)), desc=desc, progress=progress)
    wall = time.perf_counter() - t0
    total = max(1, sum(len(j.seeds) for j in jobs))
    return [summarize_expert_job(j, recs, wall * len(j.seeds) / total)
            for j, recs in zip(jobs, records_by_job(jobs, records))]
