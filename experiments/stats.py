"""Statistics of episode records as RL benchmarks report them (rliable), plus per-task cells.

* :func:`score_matrix`: a method's success rate per (training seed, task): rliable's
  ``(num_runs, num_tasks)`` score matrix (a run is one training seed);
* :func:`aggregate`: mean and IQM over runs x tasks with **stratified bootstrap** 95 % CIs,
  and the probability of improvement of each method over the base, through
  ``rliable.library.get_interval_estimates`` (Agarwal et al., NeurIPS 2021);
* :func:`performance_profiles`: ``rliable.library.create_performance_profile`` over success;
* :func:`bootstrap_ci`: a per-task cell's CI: two-level percentile bootstrap, training seeds
  then episodes within seed (one seed: the plain episode bootstrap);
* :func:`reciprocal_rank` / :func:`mean_reciprocal_rank`: VLA-Pro fig. 7a's MRR.

With a single training seed rliable's bootstrap over runs has nothing to resample and its
interval collapses to the point: read the per-task episode CIs instead (the report says so).
Every bootstrap here has a fixed generator: the same records give the same numbers.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError

from .engine import EpisodeRecord

__all__ = [
    "score_matrix",
    "aggregate",
    "probability_of_improvement",
    "performance_profiles",
    "bootstrap_ci",
    "reciprocal_rank",
    "mean_reciprocal_rank",
    "per_task_cells",
]


def score_matrix(records: Sequence[EpisodeRecord], method: str, tasks: Sequence[str]) -> tuple[np.ndarray, list[Any]]:
    """``(scores (runs, tasks), train_seeds)``: success rate of ``method`` per training seed and task."""
    mine = [r for r in records if r.method == method]
    seeds = sorted({r.train_seed for r in mine}, key=lambda s: (s is None, s))
    out = np.full((len(seeds), len(tasks)), np.nan)
    for si, s in enumerate(seeds):
        for ti, t in enumerate(tasks):
            flags = [r.success for r in mine if r.train_seed == s and r.task == t]
            if not flags:
                raise ConfigError("records", f"{method} on {t}, training seed {s}", "hold no episode for this cell")
            out[si, ti] = float(np.mean(flags))
    return out, seeds


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """P(X_m > Y_m) averaged over tasks m: rliable's ``metrics.probability_of_improvement`` (Agarwal et al.,
    NeurIPS 2021), vectorised.

    Per task, the Mann-Whitney U statistic of X over Y (pairs of runs where X's score is greater, ties counting
    one half) over ``runs_x x runs_y``; rliable computes it with one ``scipy.stats.mannwhitneyu`` call per task,
    which inside its 2,000-draw bootstrap was about a fifth of the main job's wall time (profiled). The same
    value as rliable's function (tested against it); identical columns give 0.5 as there.
    """
    x, y = np.asarray(scores_x, dtype=float), np.asarray(scores_y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ConfigError("scores", f"{x.shape} and {y.shape}", "must be (runs, tasks) matrices with the same tasks")
    dx = x[:, None, :] - y[None, :, :]
    per_task = ((dx > 0).sum(axis=(0, 1)) + 0.5 * (dx == 0).sum(axis=(0, 1))) / (x.shape[0] * y.shape[0])
    return float(np.mean(per_task))


def aggregate(scores: Mapping[str, np.ndarray], *, baseline: str | None = "base", reps: int = 2000,
              seed: int = 0) -> dict[str, dict[str, Any]]:
    """Mean and IQM (stratified bootstrap 95 % CIs) per method, P(method > baseline), and the
    mean paired difference to the baseline (``diff_vs_base``) with its stratified bootstrap 95 %
    CI (``diff_ci95``: rliable's interval over the (run, task) matrix of differences).

    ``scores``: method -> ``(runs, tasks)``. A method with fewer runs than the baseline (a
    scripted expert has one) is compared on the baseline's runs by repeating its row.
    """
    import rliable.library as rly
    import rliable.metrics as metrics

    def both(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)])

    with _global_seed(seed):
        points, cis = rly.get_interval_estimates(dict(scores), both, reps=reps, random_state=np.random.RandomState(seed))
    out: dict[str, dict[str, Any]] = {}
    for m, s in scores.items():
        out[m] = {"mean": float(points[m][0]), "mean_ci95": [float(cis[m][0, 0]), float(cis[m][1, 0])],
                  "iqm": float(points[m][1]), "iqm_ci95": [float(cis[m][0, 1]), float(cis[m][1, 1])],
                  "runs": int(s.shape[0]), "tasks": int(s.shape[1])}
    if baseline is not None and baseline in scores:
        b = scores[baseline]
        pairs = {}
        for m, s in scores.items():
            if m == baseline:
                continue
            x = s if s.shape[0] == b.shape[0] else np.repeat(s[:1], b.shape[0], axis=0)
            pairs[m] = (x, b)
        if pairs:
            with _global_seed(seed + 1):
                p, c = rly.get_interval_estimates(pairs, probability_of_improvement, reps=reps,
                                                  random_state=np.random.RandomState(seed + 1))
            diffs = {m: x - bb for m, (x, bb) in pairs.items()}  # paired by (run, task)
            with _global_seed(seed + 2):
                dp, dc = rly.get_interval_estimates(diffs, lambda d: np.array([metrics.aggregate_mean(d)]), reps=reps,
                                                    random_state=np.random.RandomState(seed + 2))
            for m in pairs:
                out[m]["p_improve"] = float(np.asarray(p[m]).ravel()[0])
                out[m]["p_improve_ci95"] = [float(np.asarray(c[m]).ravel()[0]), float(np.asarray(c[m]).ravel()[1])]
                diff = pairs[m][0].mean(axis=1) - b.mean(axis=1)
                out[m]["diff_vs_base"] = float(pairs[m][0].mean() - b.mean())
                out[m]["diff_ci95"] = [float(np.asarray(dc[m]).ravel()[0]), float(np.asarray(dc[m]).ravel()[1])]
                out[m]["diff_runs"] = [float(d) for d in diff]
    return out


def performance_profiles(scores: Mapping[str, np.ndarray], taus: Sequence[float] | None = None, *, reps: int = 500,
                         seed: int = 0) -> dict[str, Any]:
    """Fraction of (run, task) scores above each threshold ``tau``, with bootstrap CIs (rliable)."""
    import rliable.library as rly

    taus = np.linspace(0.0, 1.0, 21) if taus is None else np.asarray(taus, dtype=float)
    with _global_seed(seed):
        prof, ci = rly.create_performance_profile(dict(scores), taus, reps=reps)
    return {"taus": [float(t) for t in taus],
            "profiles": {m: [float(v) for v in prof[m]] for m in scores},
            "ci95": {m: [[float(v) for v in ci[m][0]], [float(v) for v in ci[m][1]]] for m in scores}}


@contextlib.contextmanager
def _global_seed(seed: int) -> Iterator[None]:
    """rliable's bootstraps (through arch) also draw from numpy's global generator: seed it for the
    call and put the caller's state back after, so the numbers are fixed and nothing leaks."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch 7 warns that rliable's random_state argument is deprecated
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        np.random.set_state(state)


def bootstrap_ci(flags: Any, *, draws: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)`` of success flags shaped ``(seeds, tasks, episodes)`` (or ``(seeds, episodes)``).

    The statistic is the mean over tasks of each task's success rate pooled over seeds. Two-level
    percentile bootstrap: seeds resampled with replacement, then episodes within each drawn
    (seed, task). One seed: the episode bootstrap.

    Example:
        >>> m, lo, hi = bootstrap_ci([[1, 1, 0, 0]])
        >>> m, lo < 0.5 < hi
        (0.5, True)
    """
    x = np.asarray(flags, dtype=np.float64)
    if x.ndim == 2:
        x = x[:, None, :]
    if x.ndim != 3 or 0 in x.shape:
        raise ConfigError("flags", x.shape, "must have shape (seeds, tasks, episodes) with none empty")
    s, t, n = x.shape
    mean = float(x.mean())
    rng = np.random.default_rng(seed)
    si = rng.integers(0, s, size=(draws, s)) if s > 1 else np.zeros((draws, 1), dtype=np.int64)
    ei = rng.integers(0, n, size=(draws, s, t, n))
    picked = x[si[:, :, None, None], np.arange(t)[None, None, :, None], ei]  # (draws, s, t, n)
    stats = picked.mean(axis=(1, 2, 3))
    a = (1 - level) / 2
    return mean, float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a))


def per_task_cells(records: Sequence[EpisodeRecord], method: str, tasks: Sequence[str], *, draws: int = 2000
                   ) -> dict[str, dict[str, Any]]:
    """Per task: successes, trials, mean and the two-level bootstrap 95 % CI, per training seed."""
    out = {}
    for ti, t in enumerate(tasks):
        mine = [r for r in records if r.method == method and r.task == t]
        seeds = sorted({r.train_seed for r in mine}, key=lambda s: (s is None, s))
        per = [sorted((r for r in mine if r.train_seed == s), key=lambda r: r.seed) for s in seeds]
        n = min(len(p) for p in per)
        flags = np.array([[r.success for r in p[:n]] for p in per], dtype=float)
        mean, lo, hi = bootstrap_ci(flags, draws=draws, seed=ti)
        out[t] = {"successes": int(flags.sum()), "trials": int(flags.size), "mean": mean, "ci95": [lo, hi],
                  "per_seed": [{"train_seed": s, "successes": int(sum(r.success for r in p)), "trials": len(p),
                                "eval_seeds": [r.seed for r in p], "mean_steps": float(np.mean([r.steps for r in p]))}
                               for s, p in zip(seeds, per)]}
    return out


def reciprocal_rank(ranking: Sequence[str], target: str) -> float:
    """``1 / position`` of ``target`` in ``ranking`` (best first, positions from 1); 0 if absent.

    Example:
        >>> reciprocal_rank(["push", "pick-place", "reach"], "pick-place")
        0.5
    """
    ranking = list(ranking)
    return 1.0 / (ranking.index(target) + 1) if target in ranking else 0.0


def mean_reciprocal_rank(rankings: Sequence[Sequence[str]], target: str) -> float:
    """Mean of :func:`reciprocal_rank` over ``rankings`` (VLA-Pro fig. 7a's MRR); NaN for none."""
    rr = [reciprocal_rank(r, target) for r in rankings]
    return float(np.mean(rr)) if rr else float("nan")
