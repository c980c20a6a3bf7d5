"""The retrieval gates' names, and the former gate fit, kept as an ablation (episode gain, the run's own base).

The gated rows ``vlapro[<extractor>,k=<k>,gate=<gate_name(extractor, k)>]`` read the gate that
:func:`vlapro_envs.experiments.gate_fit.fit_credit_gates` fits: per-chunk credit from branched
continuations, on leave-one-task-out bases. This module keeps the former fit as the ablation row
``vlapro[<extractor>,k=<k>,gate=<episode_gate_name(extractor, k)>]``: for each seen task ``T``
that holds a memory, :func:`fit_gates` runs

* ``base`` on ``T`` (its own instruction), and
* ``vlapro[<extractor>,k=<k>]`` on ``T`` with ``T``'s own memory left out of the bank
  (job option ``exclude``) and an always-open gate that reports per chunk what a gate reads
  (top-1 score, top-1/top-2 margin, action agreement),

on the same episode seeds (:data:`GATE_SEED` onwards, disjoint from the demonstrations'
``0..`` and the evaluation's ``1000..``), both on the run's own base, which was trained on ``T``.
Every chunk of a ``vlapro`` episode is one :class:`~vlapro_envs.policies.gate.GateSample` whose
gain is that episode's success minus the base's on the same seed (copied to each of its chunks,
so a long failed episode weighs more than a short success). The threshold search is the gate
module's (:func:`~vlapro_envs.policies.gate.fit_gate`: "always closed" included, thresholds with
room), per training seed and extractor; the gate is saved as
``<run>/gates/<episode_gate_name(extractor, k)>.json`` and frozen before any unseen evaluation reads it.

Example (the rows of a gated evaluation):
    >>> from vlapro_envs.experiments.engine import Method
    >>> gate_name("oracle", 2), episode_gate_name("oracle", 2)
    ('loto-oracle-k2', 'episode-oracle-k2')
    >>> Method("vlapro", extractor="oracle", k=2, gate=gate_name("oracle", 2)).name
    'vlapro[oracle,k=2,gate=loto-oracle-k2]'
"""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

from vlapro_envs.policies.gate import MIN_GAP

from .engine import EpisodeRecord, Job, Method, gate_path, run_jobs
from .methods import extractor_code_options

__all__ = ["GATE_SEED", "EPISODE_FIT", "gate_name", "episode_gate_name", "gate_jobs", "gate_samples", "fit_gates"]

GATE_SEED = 2000
"""First episode seed of the gate-fitting rollouts (demos use 0.., the evaluation 1000..)."""


EPISODE_FIT = "episode-gain/1"
"""``report["fit"]["method"]`` of a gate :func:`fit_gates` fitted (the ablation)."""


def gate_name(extractor: str, k: int) -> str:
    """The saved gate of the gated ``vlapro[<extractor>,k=<k>]`` rows (:mod:`.gate_fit`: leave-one-task-out
    bases and per-chunk credit), fitted on that extractor's queries at that k."""
    return f"loto-{extractor}-k{int(k)}"


def episode_gate_name(extractor: str, k: int) -> str:
    """The ablation's gate (:func:`fit_gates`: episode gain on the run's own base) for ``vlapro[<extractor>,k=<k>]``."""
    return f"episode-{extractor}-k{int(k)}"


def episode_fit_signature(*, extractor: str, k: int, trials: int, seed: int, max_steps: int, embedder: str,
                          min_gap: float) -> dict[str, Any]:
    """``report["fit"]`` of a gate :func:`fit_gates` fitted with these settings (reused only if it matches)."""
    return {"method": EPISODE_FIT, "extractor": extractor, "k": int(k), "trials": int(trials), "episode_seed": int(seed),
            "max_steps": int(max_steps), "embedder": str(embedder), "min_gap": float(min_gap)}


def gate_jobs(runs: Sequence[tuple[int, str | Path]], tasks: Sequence[str], *, extractors: Sequence[str], k: int,
              seeds: Sequence[int], max_steps: int = 500, embedder: str = "minilm") -> list[Job]:
    """Per run and seen task: ``base``, and ``vlapro`` per extractor with the task's memory left out."""
    jobs = []
    for seed, run in runs:
        run = str(Path(run).resolve())
        for t in tasks:
            jobs.append(Job(Method("base"), t, tuple(seeds), seed, run, max_steps, options=(("embedder", embedder),)))
            for e in extractors:
                jobs.append(Job(Method("vlapro", extractor=e, k=int(k)), t, tuple(seeds), seed, run, max_steps,
                                options=(("embedder", embedder), ("exclude", t), ("gate_features", True),
                                         ("source", t)) + extractor_code_options(e)))
    return jobs


def gate_samples(records: Sequence[EpisodeRecord], method: str) -> dict[int | None, list[Any]]:
    """``{training seed: [GateSample, ...]}``: every chunk of ``method``'s episodes, gain against ``base``."""
    from vlapro_envs.policies.gate import GateFeatures, GateSample

    base = {(r.train_seed, r.task, r.seed): float(r.success) for r in records if r.method == "base"}
    out: dict[int | None, list[Any]] = defaultdict(list)
    for r in records:
        if r.method != method:
            continue
        gain = float(r.success) - base[(r.train_seed, r.task, r.seed)]
        for q in r.extra.get("queries", []):
            f = q[5] if len(q) > 5 else None
            if f is None:  # nothing retrieved (an empty bank or a score floor): no gate decision here
                continue
            out[r.train_seed].append(GateSample(r.task, GateFeatures(f["score"], f["margin"], f["action_agreement"]), gain))
    return dict(out)


def fit_gates(runs: Sequence[tuple[int, str | Path]], tasks: Sequence[str], *, extractors: Sequence[str], k: int,
              trials: int = 10, seed: int = GATE_SEED, max_steps: int = 500, embedder: str = "minilm",
              backend: Any = None, checkpoint_dir: str | Path | None = None, progress: bool = False,
              min_gap: float = MIN_GAP) -> dict[str, Any]:
    """Fit and save the ablation's gate per (run, extractor) on ``tasks`` (seen tasks with a memory; module docstring).

    Returns ``{"tasks", "seeds", "wall_s", "gates": {train seed: {gate name: gate.to_dict()}},
    "success": {train seed: {method: mean success over tasks}}}``; the gate's own ``report``
    holds the leave-one-task-out gains.
    """
    from vlapro_envs.policies.gate import fit_gate

    t0 = time.perf_counter()
    seeds = tuple(range(seed, seed + trials))
    jobs = gate_jobs(runs, tasks, extractors=extractors, k=k, seeds=seeds, max_steps=max_steps, embedder=embedder)
    records = run_jobs(jobs, backend, checkpoint_dir=checkpoint_dir, progress=progress, desc="gate-fitting episodes")
    run_of = {s: r for s, r in runs}
    gates: dict[str, Any] = {}
    success: dict[str, Any] = {}
    for e in extractors:
        method = Method("vlapro", extractor=e, k=int(k)).name
        fit = episode_fit_signature(extractor=e, k=k, trials=trials, seed=seed, max_steps=max_steps, embedder=embedder,
                                    min_gap=min_gap)
        for train_seed, samples in gate_samples(records, method).items():
            gate = fit_gate(samples, seen_tasks=tasks, min_gap=min_gap, fit=fit)
            gate.save(gate_path(run_of[train_seed], episode_gate_name(e, k)))
            gates.setdefault(str(train_seed), {})[episode_gate_name(e, k)] = gate.to_dict()
    for r in records:
        success.setdefault(str(r.train_seed), {}).setdefault(r.method, []).append(float(r.success))
    success = {s: {m: sum(v) / len(v) for m, v in per.items()} for s, per in success.items()}
    return {"tasks": list(tasks), "seeds": list(seeds), "k": int(k), "wall_s": time.perf_counter() - t0,
            "gates": gates, "success": success}
