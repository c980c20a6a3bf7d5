"""BehaviorVLA's evaluation cells on the rollout engine, and the success tables and paired differences made of them.

A *cell* is one trained model (a row of table 3 or a variant) on one task at one guidance strength
lambda (eq. 10) and one K (eq. 6), over ``episodes`` fixed env seeds :data:`EVAL_SEED0`, ...; each
cell is one job of :mod:`vlapro_envs.experiments.engine` (method kind ``behaviorvla``), so the
cells run on local processes or Ray and are checkpointed by the engine. :func:`cell_jobs` makes
them (dicts holding the engine ``Job`` and what the tables group by), :func:`run_cells` runs them,
:func:`rate_table` pools them into rows with two-level bootstrap 95 % CIs
(:func:`vlapro_envs.experiments.stats.bootstrap_ci`), :func:`sweep_table` does so per split for a
sweep, and :func:`versus` gives each row's mean paired difference to a baseline row with rliable's
stratified-bootstrap CI (:func:`vlapro_envs.experiments.stats.aggregate`).

Used by ``benchmarks/behaviorvla_eval.py`` (the state table, sweeps and variants) and
``benchmarks/behaviorvla_visual.py`` (the pixel table under visual shift).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vlapro_envs.tracks import task_set

__all__ = ["EVAL_SEED0", "BEHAVIOR_EVAL_SEEN", "ONE_SEED_CI", "perceived_options", "cell_jobs", "run_cells",
           "rate_table", "sweep_table", "versus"]

EVAL_SEED0 = 1000
"""First env seed of every evaluation cell (training demos use 0.., held-out demos 500..)."""
BEHAVIOR_EVAL_SEEN = task_set("behaviorvla-eval-seen")
"""The 4 seen tasks of BehaviorVLA's table 3, ``data/tracks.json``'s ``behaviorvla-eval-seen`` set (in distribution; the unseen ones are
:data:`vlapro_envs.experiments.behavior.BEHAVIOR_UNSEEN`)."""


def perceived_options(perception: str | Path) -> tuple[tuple[str, Any], ...]:
    """The job options of a cell whose state model was trained on perceived demos (nothing privileged): every
    env behind ``PerceivedStateWrapper(env, backbone, privileged="zero")``, ``perception`` the backbone
    (``"default"``, the shipped one, or a backbone folder, made absolute so that a worker anywhere finds it;
    :func:`vlapro_envs.experiments.behavior.build_behavior_method`)."""
    which = "default" if str(perception) == "default" else str(Path(perception).resolve())
    return (("perception", which), ("privileged", "zero"))


def cell_jobs(out: Path, seeds: Sequence[int], configs: Sequence[str], tasks: Sequence[str],
              guidances: Sequence[float], ks: Sequence[int], episodes: int, env_kwargs: Any = (),
              max_steps: int = 500, subdir: Mapping[str, str] | None = None,
              params: Sequence[tuple[str, Any]] = (), options: Sequence[tuple[str, Any]] = ()) -> list[dict]:
    """One rollout-engine job per cell (model, task, lambda, K) over ``episodes`` fixed env seeds.

    Models are read from ``<out>/seed_<s>/<config>``. ``env_kwargs``: extra ``gym.make`` arguments of every
    cell's envs (e.g. ``{"visual": "randomized"}``); ``max_steps``: the episode limit (Meta-World's 500);
    ``subdir``: config -> the folder under ``<out>/seed_<s>`` that holds its model (default: none); ``params``:
    more method parameters of every cell (e.g. ``(("memory_demos", 5),)``); ``options``: job options of every
    cell (not part of its identity, e.g. ``(("memory_root", ...),)``)."""
    from vlapro_envs.experiments.engine import Job, Method

    env_seeds = tuple(range(EVAL_SEED0, EVAL_SEED0 + episodes))
    cells = []
    for s in seeds:
        for c in configs:
            for t in tasks:
                for g in guidances:
                    for k in ks:
                        job = Job(Method("behaviorvla", params=(("config", c), ("guidance", float(g)), ("K", int(k)),
                                                                *params)),
                                  t, env_seeds, s, str((Path(out) / f"seed_{s}" / (subdir or {}).get(c, "") / c).resolve()),
                                  max_steps,
                                  env_kwargs=env_kwargs, options=options)
                        cells.append({"job": job, "task": t, "guidance": g, "K": k, "seed": s, "config": c,
                                      "env_kwargs": dict(job.env_kwargs), **dict(params)})
    return cells


def run_cells(cells: Sequence[dict], backend: Any, checkpoint_dir: str | Path, *, fresh: bool = False,
              desc: str = "cells") -> list[dict]:
    """Run cells on the rollout engine (``backend``; each job checkpointed under ``checkpoint_dir``);
    ``{"successes": [...], "seeds", "wall_s"}`` per cell (and ``"retrieved"``: eq. 6's fused prototypes' tasks
    per episode, where the method logs them; ``"perceived"``: a perceived-state cell's ``slots`` and their readings'
    ``mean_abs_error`` against the simulator, averaged over its episodes)."""
    from vlapro_envs.experiments.engine import records_by_job, run_jobs

    if not cells:
        return []
    jobs = list(dict.fromkeys(c["job"] for c in cells))  # a sweep cell may be a table cell too (same lambda, K, seeds)
    t0 = time.perf_counter()
    records = run_jobs(jobs, backend, checkpoint_dir=checkpoint_dir, fresh=fresh, desc=desc)
    wall = (time.perf_counter() - t0) / len(jobs)
    by_job = {}
    for j, recs in zip(jobs, records_by_job(jobs, records)):
        by_job[j] = {"successes": [bool(r.success) for r in recs], "seeds": list(j.seeds), "wall_s": wall}
        if all("retrieved" in r.extra for r in recs):  # eq. 6's fused prototypes' tasks, per episode
            by_job[j]["retrieved"] = [list(r.extra["retrieved"]) for r in recs]
        if recs and all("perceived_mean_abs_error" in r.extra for r in recs):  # a perceived-state job's readings
            by_job[j]["perceived"] = {"slots": list(recs[0].extra["perceived_slots"]),
                                      "mean_abs_error": np.mean([r.extra["perceived_mean_abs_error"] for r in recs],
                                                                0).tolist()}
    return [by_job[c["job"]] for c in cells]


def rate_table(cells: list[dict], results: list[dict], by: str, tasks: Sequence[str], seeds: Sequence[int]) -> dict:
    """{row value: {task: {successes, trials, seeds, flags}, "mean", "ci95"}} pooled over training seeds."""
    from vlapro_envs.experiments.stats import bootstrap_ci

    rows: dict[Any, dict] = {}
    for j, r in zip(cells, results):
        row = rows.setdefault(j[by], {})
        cell = row.setdefault(j["task"], {"successes": 0, "trials": 0, "seeds": [], "flags": {}})
        cell["successes"] += sum(r["successes"])
        cell["trials"] += len(r["successes"])
        cell["seeds"].append(j["seed"])
        cell["flags"][j["seed"]] = r["successes"]
    out = {}
    for key, row in rows.items():
        flags = np.array([[row[t]["flags"][s] for t in tasks] for s in seeds], dtype=float)
        m, lo, hi = bootstrap_ci(flags)
        out[key] = {t: {k: row[t][k] for k in ("successes", "trials", "seeds", "flags")} for t in tasks}
        out[key]["mean"] = m
        out[key]["ci95"] = [lo, hi]
    return out


def sweep_table(cells: list[dict], results: list[dict], by: str, sweep_tasks: Sequence[str], tasks: dict,
                seeds: Sequence[int]) -> dict:
    """{split: {value of ``by``: rate row}} of a sweep over the sweep tasks of each split (``tasks``: split -> tasks)."""
    out = {}
    for split in ("seen", "unseen"):
        st = [t for t in sweep_tasks if t in tasks[split]]
        sel = [(j, r) for j, r in zip(cells, results) if j["task"] in st]
        table = rate_table([j for j, _ in sel], [r for _, r in sel], by, st, seeds)
        out[split] = {str(k): v for k, v in table.items()}
    return out


ONE_SEED_CI = "paired episode bootstrap (one training seed)"
"""How :func:`versus` bounds a difference measured on one training seed (its ``"ci"``)."""


def versus(rows: dict, tasks: Sequence[str], seeds: Sequence[int], baseline: str = "flow") -> dict:
    """Each row's mean paired difference to ``baseline`` (default the plain flow) over (training seed, task),
    with rliable's stratified-bootstrap 95 % CI (:func:`vlapro_envs.experiments.stats.aggregate`).

    With one training seed rliable's bootstrap over runs has nothing to resample (its interval is the point), so
    the CI is then the paired episode bootstrap (:func:`vlapro_envs.experiments.stats.bootstrap_ci` of the
    per-episode differences: the cells share their env seeds, so episode ``i`` of a row and of the baseline start
    from the same state), and the entry says so (``"ci"``: :data:`ONE_SEED_CI`); it then bounds the episode draw,
    not the training seed's."""
    from vlapro_envs.experiments.stats import aggregate, bootstrap_ci

    def flags(row: dict, t: str, sd: int) -> list:
        f = row[t]["flags"]
        return f[str(sd)] if str(sd) in f else f[sd]

    scores = {name: np.array([[float(np.mean(flags(row, t, sd))) for t in tasks] for sd in seeds])
              for name, row in rows.items()}
    agg = aggregate(scores, baseline=baseline)
    out = {n: {"diff": agg[n]["diff_vs_base"], "diff_ci95": agg[n]["diff_ci95"]} for n in rows if n != baseline}
    base = [flags(rows[baseline], t, seeds[0]) for t in tasks] if len(seeds) == 1 else None
    for n in out if base is not None else ():
        mine = [flags(rows[n], t, seeds[0]) for t in tasks]
        if all(len(a) == len(b) == len(base[0]) for a, b in zip(mine, base)):  # equal episodes: paired by env seed
            _, lo, hi = bootstrap_ci(np.asarray(mine, float)[None] - np.asarray(base, float)[None])
            out[n].update(diff_ci95=[lo, hi], ci=ONE_SEED_CI)
    return out
