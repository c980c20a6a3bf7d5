"""VLA-Pro's table 1 on the suite: every method on unseen tasks, fixed seeds, 95 % CIs, MRR, plots.

The top floor (imports ``memory``, ``policies``, ``wrappers`` and the suite, lazily). ``vlapro
eval`` calls :func:`run_eval`, which builds (or reuses) :func:`vlapro_envs.experiments.pipeline.build`'s runs,
one per training seed, and measures on each unseen task, from ``reset(seed=s)`` for the fixed
evaluation seeds ``eval_seed .. eval_seed + trials - 1``:

* ``base``: the baseline (backbone + base LoRA merged) on the task's own instruction;
* ``vlapro_<ext>_k<k>``: VLA-Pro, Algorithm 1 lines 8-15: a
  :class:`vlapro_envs.wrappers.ProceduralMemoryWrapper` (``chunk_len`` = the policy's ``H``) extracts the
  procedural state with ``ext`` (``oracle``: ``info["procedural_state"]``; ``learned``: a
  :class:`vlapro_envs.policies.extractors.LearnedExtractor` fitted, per training seed with that seed, on the
  seen demonstrations the pipeline recorded, cached as ``seed_<s>/learned_extractor``),
  retrieves the top-``k`` memories and their eq. 6 weights; the chunk is planned under their
  fused LoRA;
* ``source_lora``: the declared source task's memory fused with weight 1 for every chunk (an
  upper reference for adapter transfer: retrieval that always finds the source);
* ``reconditioned``: the base, no adapter, conditioned for each chunk on the (first catalog)
  instruction of the top-1 task the oracle retrieval returns: retrieval as re-conditioning,
  which separates what the adapter adds from what retrieval alone adds;
* ``source_expert``: the source task's scripted expert on the unseen task (the transfer
  ceiling), rerun on the same evaluation seeds (it does not depend on training).

Parallel rollouts. Episodes run in ``gymnasium.vector.AsyncVectorEnv`` workers (``fork``, one
process per sub-env, autoreset disabled: a finished sub-env is reset with the next job's seed
through ``reset_mask``). Each sub-env carries its own memory wrapper with ``module=None``: it
extracts and retrieves in the worker and reports ``info["memory"]``. The policy stays in the
main process, with the bank attached once (:func:`vlapro_envs.memory.attach`); a chunk is planned for one
sub-env at a time with that sub-env's retrieved weights activated for the one forward pass and
deactivated right after. Because a chunk is executed open loop, this is exactly the wrapper
holding the fused adapter for the whole chunk; the runner's chunk boundaries are checked
against the wrapper's (``retrieved_this_step``) at every step, and a mismatch raises. Batching
the policy forward across sub-envs is not done: the sub-envs' fused weights differ chunk by
chunk, activation is per module, and the forward (~0.1 ms) is not the cost; the env steps are.

Resuming. Each finished batch of rollouts (a training seed, task and memory wrapper
``(extractor, k)``, or the expert on a task) is checkpointed as JSON under ``<out>/checkpoint/``
with a fingerprint of what decides it; an interrupted ``vlapro eval`` rerun with the same output
folder loads the units that still match and runs the rest (``--fresh``: all); see
:func:`evaluate_runs`.

Statistics. A cell's 95 % CI is a two-level percentile bootstrap (``bootstrap`` draws, fixed
generator): training seeds are resampled with replacement, then episodes within each drawn
seed; with one training seed this is the plain episode bootstrap. The mean over tasks is
bootstrapped the same way, one seed draw shared by all tasks. ``source_expert`` has no
training seed (episode bootstrap). Relative improvement is ``(mean - base mean) / base mean``.

Retrieval MRR (VLA-Pro fig. 7a): at every chunk boundary of every ``vlapro_<ext>_*`` episode,
the query state's full ranking of the bank (eq. 4, 5) gives the declared source's position;
MRR is ``mean(1 / position)`` over boundaries, with the top-1 rate and the source's mean eq. 4
score. Similarity vs. gain (fig. 7b): per task, the oracle query's mean score of the source
against ``vlapro_oracle_k1`` minus ``base`` success.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from vlapro_envs.errors import VLAProError

__all__ = [
    "METHODS",
    "QUICK_METHODS",
    "FULL_TASKS",
    "EvalError",
    "EvalConfig",
    "Episode",
    "bootstrap_ci",
    "reciprocal_rank",
    "mean_reciprocal_rank",
    "run_eval",
    "evaluate_runs",
    "summarize",
    "format_markdown",
    "write_outputs",
]

METHODS = (
    "base",
    "vlapro_oracle_k1", "vlapro_oracle_k2", "vlapro_oracle_k3",
    "vlapro_learned_k1", "vlapro_learned_k2", "vlapro_learned_k3",
    "source_lora", "reconditioned", "source_expert",
)
QUICK_METHODS = ("base", "vlapro_oracle_k1", "vlapro_learned_k1", "source_lora", "reconditioned", "source_expert")
FULL_TASKS = ("block-place-behind", "block-place-left", "block-place-right", "block-push-behind",
              "pick-out-of-hole", "pick-place-wall", "push-wall", "soccer", "plate-slide-back-side")
"""The 4 biased relational unseen tasks and the 5 unseen tasks whose source is in the quick seen set."""

LABELS = {
    "base": "base policy", "source_lora": "source task LoRA (declared)",
    "reconditioned": "base + retrieved instruction (no adapter)", "source_expert": "source expert (ceiling)",
}


class EvalError(VLAProError, ValueError):
    """An evaluation argument that cannot be used (the message names it and what is allowed)."""


def _method_parts(method: str) -> tuple[str, int]:
    """``(extractor, k)`` of the memory wrapper a method's sub-envs carry."""
    if method.startswith("vlapro_"):
        _, ext, k = method.split("_")
        return ext, int(k[1:])
    return "oracle", 1


@dataclass(frozen=True)
class EvalConfig:
    """What :func:`evaluate_runs` measures.

    Args:
        tasks: unseen tasks (their declared source must be in the bank).
        methods: rows (see :data:`METHODS`).
        trials: episodes per task, method and training seed (paper table 1: 30).
        eval_seed: first evaluation seed; seeds are ``eval_seed .. eval_seed + trials - 1``.
        max_steps: episode limit (Meta-World: 500).
        workers: AsyncVectorEnv sub-envs (default: the machine's cores).
        learned_epochs: epochs of the learned extractor.
        bootstrap: bootstrap draws for the CIs.
    """

    tasks: tuple[str, ...] = FULL_TASKS
    methods: tuple[str, ...] = METHODS
    trials: int = 30
    eval_seed: int = 1000
    max_steps: int = 500
    workers: int | None = None
    learned_epochs: int = 30
    bootstrap: int = 2000

    def __post_init__(self) -> None:
        from ..catalog import get_task

        for name in ("tasks", "methods"):
            v = getattr(self, name)
            if isinstance(v, str) or not v:
                raise EvalError(f"{name} must be a non-empty list, got {v!r}")
            object.__setattr__(self, name, tuple(v))
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise EvalError(f"unknown methods {bad}; allowed: {list(METHODS)}")
        for t in self.tasks:
            try:
                spec = get_task(t)
            except KeyError:
                raise EvalError(f"unknown task {t!r}; see `vlapro tasks --split unseen`") from None
            if spec.split != "unseen" or not spec.source_task:
                raise EvalError(f"task {t!r} is a {spec.split} task; evaluation runs unseen tasks with a declared source")
        for name, low in (("trials", 1), ("max_steps", 1), ("learned_epochs", 1), ("bootstrap", 10), ("eval_seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise EvalError(f"{name} must be an int >= {low}, got {v!r}")
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1):
            raise EvalError(f"workers must be None or an int >= 1, got {self.workers!r}")

    @property
    def seeds(self) -> list[int]:
        return list(range(self.eval_seed, self.eval_seed + self.trials))

    @property
    def n_workers(self) -> int:
        return self.workers if self.workers is not None else max(1, os.cpu_count() or 1)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["tasks"], d["methods"], d["eval_seeds"] = list(self.tasks), list(self.methods), self.seeds
        return d


@dataclass
class Episode:
    """One rollout: method, task, training seed (``None`` for the expert), eval seed, outcome, retrieval log."""

    method: str
    task: str
    train_seed: int | None
    seed: int
    success: bool = False
    steps: int = 0
    reward: float = 0.0
    queries: list[tuple[str, ...]] = field(default_factory=list)  # query state keys at chunk boundaries


# -- statistics ----------------------------------------------------------------------------------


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
        raise EvalError(f"flags must have shape (seeds, tasks, episodes) with none empty, got {x.shape}")
    s, t, n = x.shape
    mean = float(x.mean())
    rng = np.random.default_rng(seed)
    si = rng.integers(0, s, size=(draws, s)) if s > 1 else np.zeros((draws, 1), dtype=np.int64)
    ei = rng.integers(0, n, size=(draws, s, t, n))
    picked = x[si[:, :, None, None], np.arange(t)[None, None, :, None], ei]  # (draws, s, t, n)
    stats = picked.mean(axis=(1, 2, 3))
    a = (1 - level) / 2
    return mean, float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a))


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


# -- rollouts ------------------------------------------------------------------------------------


def _info_at(infos: Mapping[str, Any], i: int) -> dict[str, Any]:
    """Sub-env ``i``'s info from a vector env's batched info (keys whose ``_key`` mask is set)."""
    out: dict[str, Any] = {}
    for k, v in infos.items():
        if k.startswith("_"):
            continue
        mask = infos.get("_" + k)
        if mask is not None and not mask[i]:
            continue
        out[k] = _info_at(v, i) if isinstance(v, dict) else v[i]
    return out


class _PolicyController:
    """Plans chunks for one sub-env: weights / instruction from its ``info["memory"]`` and the method."""

    def __init__(self, ctx: "_RunContext", method: str, source: str, log: bool) -> None:
        from vlapro_envs.policies.base import PolicyRunner

        self.ctx, self.method, self.source, self.log = ctx, method, source, log
        self.runner = PolicyRunner(ctx.policy, ctx.encoder)

    def start(self, episode: Episode, info: Mapping[str, Any]) -> None:
        self.episode = episode
        self.instruction = str(info["instruction"])
        self.runner.reset()

    def act(self, obs: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        mem = info["memory"]
        boundary = self.runner.chunk_start
        if boundary != bool(mem["retrieved_this_step"]):
            raise RuntimeError(
                f"chunk boundaries of the runner ({boundary}) and the memory wrapper ({mem['retrieved_this_step']}) "
                f"differ at step {self.episode.steps} of {self.episode}"
            )
        if not boundary:
            return self.runner.act(obs, self.instruction)
        if self.log:
            q = mem["query_state"]
            self.episode.queries.append((q["action"], q["entity_shape"], q["ee_orientation"], q["target_point"]))
        instruction, weights = self.instruction, {}
        if self.method.startswith("vlapro_"):
            weights = {t: float(w) for t, w in zip(mem["tasks"], mem["weights"])}
        elif self.method == "source_lora":
            weights = {self.source: 1.0}
        elif self.method == "reconditioned" and len(mem["tasks"]):
            instruction = self.ctx.instruction_of(mem["tasks"][0])
        if not weights:
            return self.runner.act(obs, instruction)
        self.ctx.handle.activate(weights)
        try:
            return self.runner.act(obs, instruction)
        finally:
            self.ctx.handle.deactivate()


class _ExpertController:
    def __init__(self, source: str) -> None:
        from ..experts import make_expert

        self.expert = make_expert(source)

    def start(self, episode: Episode, info: Mapping[str, Any]) -> None:
        if callable(getattr(self.expert, "reset", None)):
            self.expert.reset()

    def act(self, obs: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        return np.asarray(self.expert(obs), dtype=np.float64)


def _run_jobs(make_env: Callable[[], Any], jobs: Sequence[Episode], controllers: Callable[[], Any],
              n_workers: int, bar: Any = None) -> list[Episode]:
    """Run ``jobs`` over an AsyncVectorEnv of ``min(n_workers, len(jobs))`` sub-envs; fills each Episode in place."""
    import gymnasium as gym

    if not jobs:
        return []
    n = min(n_workers, len(jobs))
    envs = gym.vector.AsyncVectorEnv([make_env] * n, context="fork", shared_memory=False,
                                     autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    queue = deque(jobs)
    cur: list[Episode | None] = [None] * n
    ctl = [controllers() for _ in range(n)]
    infos_i: list[dict[str, Any]] = [{} for _ in range(n)]
    dummy = jobs[0].seed
    try:
        seeds = []
        for i in range(n):
            cur[i] = queue.popleft()
            seeds.append(cur[i].seed)
        obs, infos = envs.reset(seed=seeds)
        obs = np.array(obs, copy=True)
        for i in range(n):
            infos_i[i] = _info_at(infos, i)
            ctl[i].start(cur[i], infos_i[i])
        action_dim = envs.single_action_space.shape[0]
        while any(c is not None for c in cur):
            actions = np.zeros((n, action_dim), dtype=np.float64)
            for i in range(n):
                if cur[i] is not None:
                    actions[i] = ctl[i].act(obs[i], infos_i[i])
            obs, rew, term, trunc, infos = envs.step(actions)
            obs = np.array(obs, copy=True)
            ended = []
            for i in range(n):
                infos_i[i] = _info_at(infos, i)
                if cur[i] is not None:
                    cur[i].steps += 1
                    cur[i].reward += float(rew[i])
                    if infos_i[i].get("success"):
                        cur[i].success = True
                if term[i] or trunc[i]:
                    ended.append(i)
                    if cur[i] is not None and bar is not None:
                        bar.update(1)
            if ended:
                mask = np.zeros(n, dtype=np.bool_)
                seeds = [dummy] * n
                for i in ended:
                    mask[i] = True
                    cur[i] = queue.popleft() if queue else None
                    if cur[i] is not None:
                        seeds[i] = cur[i].seed
                if not any(c is not None for c in cur):
                    break
                obs2, infos2 = envs.reset(seed=seeds, options={"reset_mask": mask})
                for i in ended:
                    obs[i] = obs2[i]
                    infos_i[i] = _info_at(infos2, i)
                    if cur[i] is not None:
                        ctl[i].start(cur[i], infos_i[i])
    finally:
        envs.close()
    return list(jobs)


@dataclass
class _RunContext:
    """One training seed's models in the main process."""

    train_seed: int
    policy: Any
    encoder: Any
    bank: Any
    handle: Any
    extractors: dict[str, Any]
    horizon: int
    learned_info: dict[str, Any]
    _rankings: dict[tuple[str, ...], tuple[list[str], list[float]]] = field(default_factory=dict)

    def instruction_of(self, task: str) -> str:
        from ..catalog import get_task

        return get_task(task).instructions[0]

    def ranking(self, key: tuple[str, ...]) -> tuple[list[str], list[float]]:
        """The bank's full ranking (tasks, eq. 4 scores, best first) for a query state key."""
        if key not in self._rankings:
            from vlapro_envs.memory.schema import ProceduralState

            res = self.bank.retrieve(ProceduralState("", *key), k=len(self.bank))
            self._rankings[key] = ([r.task for r in res], [float(r.score) for r in res])
        return self._rankings[key]


def _seen_episodes(root: Path, tasks: Sequence[str]) -> list[Any]:
    from .demos import load_demos

    summary = root / "summary.json"
    datasets = None
    if summary.is_file():
        datasets = json.loads(summary.read_text()).get("stages", {}).get("demos", {}).get("datasets")
    cands = [Path(datasets)] if datasets else []
    cands += [root / "datasets-quick", root / "datasets"]
    from .demos import dataset_path

    for d in cands:
        if all(dataset_path(t, d).exists() for t in tasks):
            return [e for t in tasks for e in load_demos(t, root=d)]
    raise EvalError(f"no demonstrations of {list(tasks)} under {root} (looked in {[str(c) for c in cands]})")


def _seen_tasks(root: Path, bank: Any) -> list[str]:
    summary = root / "summary.json"
    if summary.is_file():
        seen = json.loads(summary.read_text()).get("config", {}).get("seen_tasks")
        if seen:
            return list(seen)
    return list(bank.tasks)


def _context(root: Path, run: Path, train_seed: int, encoder: Any, extractor_embedder: Any,
             learned_epochs: int, need_learned: bool, instructions: Sequence[str], progress: bool) -> _RunContext:
    from vlapro_envs.memory.bank import ProceduralMemoryBank
    from vlapro_envs.memory.fusion import attach
    from vlapro_envs.policies.base import load_policy
    from vlapro_envs.policies.extractors import ExtractorFormatError, LearnedExtractor, OracleExtractor

    policy = load_policy(run / "policy")
    bank = ProceduralMemoryBank.load(run / "bank", module=policy)
    handle = attach(policy, bank)
    extractors: dict[str, Any] = {"oracle": OracleExtractor()}
    learned_info: dict[str, Any] = {}
    if need_learned:
        path = run / "learned_extractor"
        ext = None
        if path.is_dir():
            try:
                ext = LearnedExtractor.load(path, extractor_embedder)
                if ext.config.get("fit", {}).get("epochs") != learned_epochs or ext.config.get("fit", {}).get("seed") != train_seed:
                    ext = None
                else:
                    learned_info["reused"] = str(path)
            except ExtractorFormatError:
                ext = None
        if ext is None:
            t0 = time.perf_counter()
            eps = _seen_episodes(root, _seen_tasks(root, bank))
            ext = LearnedExtractor.fit(eps, extractor_embedder, epochs=learned_epochs, seed=train_seed, progress=progress)
            learned_info["fit_wall_s"] = time.perf_counter() - t0
            learned_info["train_accuracy_chunked"] = ext.evaluate(eps, chunk_len=policy.config.horizon)
            ext.save(path)
        learned_info.update(epochs=learned_epochs, seed=train_seed, embedder=ext.config.get("embedder_id"))
        ext._embed(list(instructions))  # fill the cache before the workers fork
        extractors["learned"] = ext
    encoder(list(instructions))  # the policy's instruction cache, likewise
    bank.retrieve(_any_state(), k=1)  # build the retrieval index once, before the workers fork
    return _RunContext(train_seed, policy, encoder, bank, handle, extractors, policy.config.horizon, learned_info)


def _any_state() -> Any:
    from vlapro_envs.memory.schema import ProceduralState

    return ProceduralState("", "reach", "other", "vertical", "center")


def _make_env_fn(env_id: str, max_steps: int, bank: Any = None, extractor: Any = None, k: int = 1, chunk_len: int = 8):
    def make() -> Any:
        import gymnasium as gym
        import torch

        torch.set_num_threads(1)
        env = gym.make(env_id, max_episode_steps=max_steps, terminate_on_success=True)
        if bank is None:
            return env
        from vlapro_envs.wrappers.memory import ProceduralMemoryWrapper

        return ProceduralMemoryWrapper(env, bank, extractor, None, k=min(k, len(bank)), chunk_len=chunk_len)

    return make


# -- checkpoints ---------------------------------------------------------------------------------

CHECKPOINT_FORMAT = "vlapro-eval-checkpoint/1"


def _tree_digest(path: Path) -> str | None:
    """sha256 over a folder's files (relative path and content sha256 of each, sorted); ``None`` if absent.

    Hidden names (``.x.tmp-*`` of interrupted atomic writes) are skipped.
    """
    from vlapro_envs.memory.storage import sha256_file

    if not path.is_dir():
        return None
    h = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        rel = p.relative_to(path)
        if any(part.startswith(".") for part in rel.parts):
            continue
        h.update(f"{rel.as_posix()}\0{sha256_file(p)}\n".encode())
    return h.hexdigest()


def _normalized(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples become lists), for comparing fingerprints."""
    return json.loads(json.dumps(obj))


def _fingerprint_diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two fingerprints differ (two levels deep), for the re-run log line."""
    if not isinstance(old, dict) or not isinstance(new, dict):
        return [prefix or "fingerprint"] if old != new else []
    out = []
    for k in list(new) + [k for k in old if k not in new]:
        if old.get(k) != new.get(k):
            sub = f"{prefix}.{k}" if prefix else str(k)
            out += _fingerprint_diff(old.get(k), new.get(k), sub) if prefix == "" else [sub]
    return out


def _episode_to_json(e: Episode) -> dict[str, Any]:
    return {"method": e.method, "task": e.task, "train_seed": e.train_seed, "seed": e.seed, "success": bool(e.success),
            "steps": int(e.steps), "reward": float(e.reward), "queries": [list(q) for q in e.queries]}


def _episode_from_json(d: Mapping[str, Any]) -> Episode:
    return Episode(str(d["method"]), str(d["task"]), None if d["train_seed"] is None else int(d["train_seed"]),
                   int(d["seed"]), success=bool(d["success"]), steps=int(d["steps"]), reward=float(d["reward"]),
                   queries=[tuple(str(x) for x in q) for q in d["queries"]])


class _Checkpoints:
    """One JSON file per evaluation unit under ``folder`` (see :func:`evaluate_runs`); ``folder=None``: off."""

    def __init__(self, folder: str | Path | None, fresh: bool, log: Callable[[str], None]) -> None:
        self.folder = None if folder is None else Path(folder)
        self.fresh, self.log = fresh, log
        self.units: list[str] = []
        self.resumed: list[str] = []
        self.mismatched: list[str] = []
        self.unreadable: list[str] = []
        self.unit_s = 0.0  # rollout seconds of every unit, resumed ones as recorded when they ran

    def path(self, unit: str) -> Path:
        assert self.folder is not None
        return self.folder / f"{unit}.json"

    def load(self, unit: str, fingerprint: Mapping[str, Any], jobs: Sequence[Episode]) -> list[Episode] | None:
        """The unit's episodes if its checkpoint exists, reads and matches ``fingerprint`` and ``jobs``; else ``None``."""
        import warnings

        self.units.append(unit)
        if self.folder is None or self.fresh:
            return None
        p = self.path(unit)
        if not p.is_file():
            return None
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
            if not isinstance(d, dict) or d.get("format") != CHECKPOINT_FORMAT:
                raise ValueError(f"format is not {CHECKPOINT_FORMAT!r}")
            old = d["fingerprint"]
            got = [_episode_from_json(e) for e in d["episodes"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:  # JSONDecodeError is a ValueError
            self.unreadable.append(unit)
            warnings.warn(f"vlapro eval: checkpoint {p} is unreadable ({type(exc).__name__}: {exc}); re-running {unit}",
                          RuntimeWarning, stacklevel=3)
            return None
        new = _normalized(fingerprint)
        if old != new:
            self.mismatched.append(unit)
            self.log(f"vlapro eval: checkpoint {p.name} was made with a different "
                     f"{', '.join(_fingerprint_diff(old, new)) or 'fingerprint'}; re-running {unit}")
            return None
        if [(e.method, e.task, e.train_seed, e.seed) for e in got] != [(j.method, j.task, j.train_seed, j.seed) for j in jobs]:
            self.unreadable.append(unit)
            warnings.warn(f"vlapro eval: checkpoint {p} does not hold the unit's episodes; re-running {unit}",
                          RuntimeWarning, stacklevel=3)
            return None
        self.resumed.append(unit)
        self.unit_s += float(d.get("wall_s") or 0.0)
        return got

    def save(self, unit: str, fingerprint: Mapping[str, Any], jobs: Sequence[Episode], wall_s: float) -> None:
        from vlapro_envs.memory.storage import atomic_write_text, dumps_json

        self.unit_s += float(wall_s)
        if self.folder is None:
            return
        fp = _normalized(fingerprint)
        atomic_write_text(self.path(unit), dumps_json({
            "format": CHECKPOINT_FORMAT, "unit": unit, "fingerprint": fp,
            "fingerprint_sha256": hashlib.sha256(json.dumps(fp, sort_keys=True).encode()).hexdigest(),
            "wall_s": wall_s, "episodes": [_episode_to_json(e) for e in jobs]}))

    def info(self) -> dict[str, Any]:
        return {"dir": None if self.folder is None else str(self.folder), "fresh": self.fresh, "units": len(self.units),
                "resumed": len(self.resumed), "run": len(self.units) - len(self.resumed),
                "unit_seconds": self.unit_s, "fingerprint_changed": list(self.mismatched), "unreadable": list(self.unreadable)}


def _unit_config(config: EvalConfig, learned: bool) -> dict[str, Any]:
    """The part of the EvalConfig dict that decides a unit's episodes: not ``tasks`` / ``methods`` (the unit
    records its own), ``workers`` (each episode is fixed by its seed, whichever sub-env runs it) or
    ``bootstrap`` (statistics only); ``learned_epochs`` only for learned-extractor units."""
    d = config.to_dict()
    for k in ("tasks", "methods", "workers", "bootstrap") + (() if learned else ("learned_epochs",)):
        d.pop(k)
    return d


def evaluate_runs(root: str | Path, runs: Sequence[tuple[int, str | Path]], config: EvalConfig, *,
                  instruction_embedder: Any = None, extractor_embedder: Any = None,
                  progress: bool = True, checkpoint_dir: str | Path | None = None,
                  fresh: bool = False) -> dict[str, Any]:
    """Every method of ``config`` on every task, per training seed ``(seed, run folder)``; raw episodes + summary.

    Checkpoints (``checkpoint_dir``; :func:`run_eval` uses ``<out>/checkpoint``). The unit is one
    batch of rollouts: for a training seed and task, the methods whose sub-envs carry the same
    memory wrapper (``extractor``, ``k``), file ``seed_<s>.<task>.<extractor>_k<k>.json``
    (``oracle_k1`` also holds ``base``, ``source_lora`` and ``reconditioned``), and
    ``source_expert.<task>.json`` for the expert. As each unit finishes, its episodes (method,
    eval seed, success, steps, return, query keys) are written atomically (temp file + rename)
    with a fingerprint of what decides them: the unit (task, env id, declared source, methods,
    extractor, k), the EvalConfig dict less ``tasks`` / ``methods`` / ``workers`` / ``bootstrap``
    (eval seeds, trials, max steps, and learned epochs for learned units), the run folder and
    training seed, sha256 digests of the run's ``policy/`` and ``bank/`` folders (and
    ``learned_extractor/`` for learned units) and the embedder ids. A later call with the same
    folder loads each unit whose fingerprint matches instead of running it; a mismatching one
    is re-run (one log line naming what changed), an unreadable one too (a ``RuntimeWarning``).
    ``fresh`` ignores existing checkpoints (and overwrites them). Episode order, and so every
    number of :func:`summarize`, is the same whether units were loaded or run.
    """
    import torch

    from vlapro_envs.policies.base import InstructionEncoder

    from ..catalog import get_task

    torch.set_num_threads(1)
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    root = Path(root)
    if instruction_embedder is None:
        from vlapro_envs.memory.embedders import MiniLMEmbedder

        instruction_embedder = MiniLMEmbedder()
    if extractor_embedder is None:
        extractor_embedder = instruction_embedder
    encoder = InstructionEncoder(instruction_embedder)
    specs = {t: get_task(t) for t in config.tasks}
    instructions = sorted({i for s in specs.values() for i in s.instructions}
                          | {get_task(t).instructions[0] for t in get_task_names_seen(runs)})
    need_learned = any(m.startswith("vlapro_learned") for m in config.methods)
    policy_methods = [m for m in config.methods if m != "source_expert"]
    n_total = len(config.tasks) * config.trials * (len(policy_methods) * len(runs) + ("source_expert" in config.methods))
    n_units = len(config.tasks) * (len(runs) * len({_method_parts(m) for m in policy_methods})
                                   + ("source_expert" in config.methods))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_total, desc="eval episodes", unit="ep")

    def log(msg: str) -> None:
        if bar is not None:
            bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr)

    ckpt = _Checkpoints(checkpoint_dir, fresh, log)

    def unit(name: str, fingerprint: dict[str, Any], jobs: list[Episode], run: Callable[[], Any]) -> list[Episode]:
        got = ckpt.load(name, fingerprint, jobs)
        if got is not None:
            if bar is not None:
                bar.update(len(got))
                bar.set_postfix_str(f"resumed {len(ckpt.resumed)}/{n_units} units", refresh=True)
            return got
        t0 = time.perf_counter()
        run()
        ckpt.save(name, fingerprint, jobs, time.perf_counter() - t0)
        return jobs

    episodes: list[Episode] = []
    contexts: dict[int, dict[str, Any]] = {}
    t_all = time.perf_counter()
    try:
        for train_seed, run in runs:
            t0 = time.perf_counter()
            run = Path(run)
            models = {"policy": _tree_digest(run / "policy"), "bank": _tree_digest(run / "bank")}
            ctx = _context(root, run, train_seed, encoder, extractor_embedder, config.learned_epochs,
                           need_learned, instructions, progress=False)
            if need_learned:
                models["learned_extractor"] = _tree_digest(run / "learned_extractor")
            for t, spec in specs.items():
                if spec.source_task not in ctx.bank:
                    raise EvalError(f"task {t!r}: its source {spec.source_task!r} is not in the bank of {run}; it holds {ctx.bank.tasks}")
            groups: dict[tuple[str, int], list[str]] = {}
            for m in policy_methods:
                groups.setdefault(_method_parts(m), []).append(m)
            for t, spec in specs.items():
                for (ext, k), methods in groups.items():
                    jobs = [Episode(m, t, train_seed, s) for m in methods for s in config.seeds]
                    log_q = {m: m.startswith("vlapro_") for m in methods}
                    learned = ext == "learned"
                    fp = {"unit": {"train_seed": train_seed, "task": t, "env_id": spec.env_id, "source": spec.source_task,
                                   "methods": methods, "extractor": ext, "k": k},
                          "config": _unit_config(config, learned),
                          "run": {"folder": str(run.resolve()), "train_seed": train_seed,
                                  **{n: models[n] for n in ("policy", "bank") + (("learned_extractor",) if learned else ())}},
                          "embedders": {"instruction": getattr(instruction_embedder, "id", type(instruction_embedder).__name__),
                                        **({"extractor": getattr(extractor_embedder, "id", type(extractor_embedder).__name__)}
                                           if learned else {})}}

                    def go(spec=spec, ext=ext, k=k, jobs=jobs, log_q=log_q) -> None:
                        # one controller per sub-env; its method follows the job it runs (set in start)
                        make = _make_env_fn(spec.env_id, config.max_steps, ctx.bank, ctx.extractors[ext], k, ctx.horizon)
                        _run_jobs(make, jobs, lambda: _JobController(ctx, spec.source_task, log_q), config.n_workers, bar)

                    episodes += unit(f"seed_{train_seed}.{t}.{ext}_k{k}", fp, jobs, go)
            # MRR needs the bank's full ranking of every query seen: compute them while it is loaded
            for e in episodes:
                if e.train_seed == train_seed:
                    for q in e.queries:
                        ctx.ranking(q)
            contexts[train_seed] = {"run": str(run), "wall_s": time.perf_counter() - t0, "learned_extractor": ctx.learned_info,
                                    "bank_tasks": list(ctx.bank.tasks),
                                    "rankings": {"/".join(k): v for k, v in ctx._rankings.items()}}
            ctx.handle.detach()
        if "source_expert" in config.methods:
            for t, spec in specs.items():
                jobs = [Episode("source_expert", t, None, s) for s in config.seeds]
                fp = {"unit": {"task": t, "env_id": spec.env_id, "source": spec.source_task, "methods": ["source_expert"]},
                      "config": _unit_config(config, False)}

                def go(spec=spec, jobs=jobs) -> None:
                    _run_jobs(_make_env_fn(spec.env_id, config.max_steps), jobs,
                              lambda: _ExpertController(spec.source_task), config.n_workers, bar)

                episodes += unit(f"source_expert.{t}", fp, jobs, go)
        if ckpt.folder is not None:
            i = ckpt.info()
            why = [f"{len(i['fingerprint_changed'])} with a changed fingerprint"] if i["fingerprint_changed"] else []
            why += [f"{len(i['unreadable'])} unreadable"] if i["unreadable"] else []
            log(f"vlapro eval: {i['resumed']} of {i['units']} units resumed from {ckpt.folder}, {i['run']} run"
                + (f" ({', '.join(why)})" if why else "") + (" (--fresh)" if fresh else ""))
    finally:
        if bar is not None:
            bar.close()
    horizon = ctx.horizon if runs else 8
    return {"episodes": episodes, "contexts": contexts, "wall_s": time.perf_counter() - t_all, "horizon": horizon,
            "checkpoint": ckpt.info()}


def get_task_names_seen(runs: Sequence[tuple[int, str | Path]]) -> list[str]:
    """Bank tasks of the first run (their instructions are what ``reconditioned`` may swap in)."""
    from vlapro_envs.memory.bank import ProceduralMemoryBank

    if not runs:
        return []
    return list(ProceduralMemoryBank.load(Path(runs[0][1]) / "bank").tasks)


class _JobController:
    """Dispatches to a policy controller for the job's method (one per sub-env, reused across jobs)."""

    def __init__(self, ctx: _RunContext, source: str, log: Mapping[str, bool]) -> None:
        self.ctx, self.source, self.log = ctx, source, log
        self._by_method: dict[str, _PolicyController] = {}
        self._cur: _PolicyController | None = None

    def start(self, episode: Episode, info: Mapping[str, Any]) -> None:
        m = episode.method
        if m not in self._by_method:
            self._by_method[m] = _PolicyController(self.ctx, m, self.source, self.log.get(m, False))
        self._cur = self._by_method[m]
        self._cur.start(episode, info)

    def act(self, obs: np.ndarray, info: Mapping[str, Any]) -> np.ndarray:
        return self._cur.act(obs, info)


def extractor_accuracy(root: str | Path, runs: Sequence[tuple[int, str | Path]], tasks: Sequence[str], *,
                       extractor_embedder: Any = None, episodes: int = 5, seed: int = 2000, chunk_len: int = 8,
                       progress: bool = False) -> dict[str, Any]:
    """Per-field accuracy of each run's learned extractor on unseen tasks, along their own expert's demos.

    The demos (``episodes`` per task from ``seed``, recorded once under ``root/datasets-unseen-eval``)
    are used for this measurement only, never for training. Scored as the memory wrapper runs
    the extractor (:meth:`vlapro_envs.policies.extractors.LearnedExtractor.evaluate`, one query per
    ``chunk_len`` steps, history from its own predictions). Returns ``{task: {field: mean
    accuracy over runs, "per_seed": [...]}}``; the oracle is exact by definition.
    """
    from vlapro_envs.policies.extractors import LearnedExtractor

    from .demos import dataset_path, load_demos, record_demos

    if extractor_embedder is None:
        from vlapro_envs.memory.embedders import MiniLMEmbedder

        extractor_embedder = MiniLMEmbedder()
    data = Path(root) / "datasets-unseen-eval"
    out: dict[str, Any] = {}
    exts = {s: LearnedExtractor.load(Path(run) / "learned_extractor", extractor_embedder) for s, run in runs}
    for t in tasks:
        if not dataset_path(t, data).exists():
            record_demos(t, n_episodes=episodes, root=data, seed=seed, progress=progress)
        demos = load_demos(t, root=data)
        per = [{"train_seed": s, **ext.evaluate(demos, chunk_len=chunk_len)} for s, ext in exts.items()]
        keys = [k for k in per[0] if k not in ("train_seed", "n")]
        out[t] = {**{k: float(np.mean([p[k] for p in per])) for k in keys}, "n": per[0]["n"],
                  "demo_seeds": [d.seed for d in demos] if hasattr(demos[0], "seed") else None, "per_seed": per}
    return out


# -- summary -------------------------------------------------------------------------------------


def summarize(raw: Mapping[str, Any], config: EvalConfig) -> dict[str, Any]:
    """Per method and task: successes, trials and seeds per training seed, mean and 95 % CI; means; MRR; fig. 7b."""
    from ..catalog import get_task

    eps: list[Episode] = raw["episodes"]
    train_seeds = sorted({e.train_seed for e in eps if e.train_seed is not None})
    table: dict[str, Any] = {}
    flags_of: dict[str, np.ndarray] = {}
    for m in config.methods:
        seeds_m = [None] if m == "source_expert" else train_seeds
        arr = np.zeros((len(seeds_m), len(config.tasks), config.trials))
        cells = {}
        for ti, t in enumerate(config.tasks):
            per_seed = []
            for si, s in enumerate(seeds_m):
                got = sorted((e for e in eps if e.method == m and e.task == t and e.train_seed == s), key=lambda e: e.seed)
                if len(got) != config.trials:
                    raise EvalError(f"{m} on {t}, training seed {s}: {len(got)} episodes, expected {config.trials}")
                arr[si, ti] = [e.success for e in got]
                per_seed.append({"train_seed": s, "successes": int(sum(e.success for e in got)), "trials": len(got),
                                 "eval_seeds": [e.seed for e in got], "success_flags": [int(e.success) for e in got],
                                 "mean_steps": float(np.mean([e.steps for e in got])),
                                 "mean_return": float(np.mean([e.reward for e in got]))})
            mean, lo, hi = bootstrap_ci(arr[:, ti], draws=config.bootstrap, seed=ti)
            cells[t] = {"successes": int(arr[:, ti].sum()), "trials": int(arr[:, ti].size), "mean": mean,
                        "ci95": [lo, hi], "per_seed": per_seed}
        mean, lo, hi = bootstrap_ci(arr, draws=config.bootstrap, seed=999)
        table[m] = {"tasks": cells, "mean": mean, "ci95": [lo, hi],
                    "train_seeds": [s for s in seeds_m if s is not None]}
        flags_of[m] = arr
    if "base" in table:
        b = table["base"]["mean"]
        for m, row in table.items():
            row["relative_improvement"] = (row["mean"] - b) / b if b > 0 else None
            for t, c in row["tasks"].items():
                bt = table["base"]["tasks"][t]["mean"]
                c["relative_improvement"] = (c["mean"] - bt) / bt if bt > 0 else None

    # retrieval: MRR of the declared source per extractor and task (fig. 7a)
    rankings = {s: c["rankings"] for s, c in raw["contexts"].items()}
    mrr: dict[str, Any] = {}
    sim_gain = []
    for ext in ("oracle", "learned"):
        per_task = {}
        for t in config.tasks:
            src = get_task(t).source_task
            rr, top1, scores, n_eps = [], [], [], 0
            for e in eps:
                if e.task != t or not e.method.startswith(f"vlapro_{ext}_"):
                    continue
                n_eps += 1
                for q in e.queries:
                    tasks_r, scores_r = rankings[e.train_seed]["/".join(q)]
                    rr.append(reciprocal_rank(tasks_r, src))
                    top1.append(tasks_r[0] == src)
                    scores.append(scores_r[tasks_r.index(src)] if src in tasks_r else float("nan"))
            if rr:
                per_task[t] = {"source": src, "mrr": float(np.mean(rr)), "top1": float(np.mean(top1)),
                               "source_score": float(np.nanmean(scores)), "boundaries": len(rr), "episodes": n_eps}
        if per_task:
            mrr[ext] = {"tasks": per_task, "mean": float(np.mean([v["mrr"] for v in per_task.values()]))}
    for ext in ("oracle", "learned"):
        m = f"vlapro_{ext}_k1"
        if m in table and "base" in table and ext in mrr:
            for t in config.tasks:
                if t in mrr[ext]["tasks"]:
                    sim_gain.append({"task": t, "extractor": ext, "source_score": mrr[ext]["tasks"][t]["source_score"],
                                     "mrr": mrr[ext]["tasks"][t]["mrr"],
                                     "gain": table[m]["tasks"][t]["mean"] - table["base"]["tasks"][t]["mean"]})
    return {"methods": table, "mrr": mrr, "similarity_gain": sim_gain, "train_seeds": train_seeds}


def _cell(c: Mapping[str, Any]) -> str:
    return f"{c['mean']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"


def _run_line(result: Mapping[str, Any]) -> str:
    w = result.get("wall_s", {})
    build = f"build {w['build']:.0f} s, " if w.get("build") else ""
    notes = " ".join(result.get("notes", []))
    ck = result.get("checkpoint") or {}
    resumed = (f" ({ck['resumed']} of {ck['units']} units resumed from checkpoints; {ck['unit_seconds']:.0f} s of "
               f"unit time in all, as each unit measured when it ran)" if ck.get("resumed") else "")
    return (f"Wall time {w.get('total', 0):.0f} s ({build}eval {w.get('eval', 0):.0f} s){resumed} with "
            f"{result.get('workers')} rollout workers; max {result['config']['max_steps']} steps per episode; sources: "
            + ", ".join(f"{t} <- {s}" for t, s in result.get("sources", {}).items()) + (f". {notes}" if notes else "."))


def format_markdown(result: Mapping[str, Any]) -> str:
    """Table 1 (rows methods, columns tasks, mean with 95 % CI, relative improvement), MRR and fig. 7b tables."""
    s = result["summary"]
    tasks = result["config"]["tasks"]
    lines = [f"Success rate, mean [95 % CI]; {result['config']['trials']} episodes per cell and training seed "
             f"(eval seeds {result['config']['eval_seeds'][0]}..{result['config']['eval_seeds'][-1]}), "
             f"training seeds {s['train_seeds']}.", "",
             _run_line(result), "",
             "| method | " + " | ".join(tasks) + " | mean | vs base |",
             "|---|" + "---|" * (len(tasks) + 2)]
    for m, row in s["methods"].items():
        rel = row.get("relative_improvement")
        rel_s = "" if rel is None or m == "base" else f"{rel:+.0%}"
        lines.append(f"| {m} | " + " | ".join(_cell(row["tasks"][t]) for t in tasks) + f" | **{_cell(row)}** | {rel_s} |")
    if s["mrr"]:
        lines += ["", "Retrieval of the declared source (VLA-Pro fig. 7a): MRR / top-1 rate / mean eq. 4 score, "
                  "over the chunk boundaries of the vlapro_<extractor>_* episodes.", "",
                  "| extractor | " + " | ".join(tasks) + " | mean MRR |", "|---|" + "---|" * (len(tasks) + 1)]
        for ext, v in s["mrr"].items():
            cells = [f"{v['tasks'][t]['mrr']:.2f} / {v['tasks'][t]['top1']:.2f} / {v['tasks'][t]['source_score']:.2f}"
                     if t in v["tasks"] else "n/a" for t in tasks]
            lines.append(f"| {ext} | " + " | ".join(cells) + f" | {v['mean']:.2f} |")
    if s.get("extraction"):
        from vlapro_envs.memory.schema import SCORED_FIELDS

        lines += ["", "Learned extractor on the unseen tasks (per-field accuracy at chunk boundaries along the task's "
                  "own expert demos, not used in training; mean over training seeds; the oracle is exact).", "",
                  "| task | " + " | ".join(SCORED_FIELDS) + " | all four |", "|---|" + "---|" * (len(SCORED_FIELDS) + 1)]
        for t, v in s["extraction"].items():
            lines.append(f"| {t} | " + " | ".join(f"{v[f]:.2f}" for f in SCORED_FIELDS) + f" | {v['all']:.2f} |")
    if s["similarity_gain"]:
        lines += ["", "Similarity vs. gain (fig. 7b): source score under the extractor's queries vs. "
                  "vlapro_<extractor>_k1 success minus base.", "", "| task | extractor | source score | MRR | gain |",
                  "|---|---|---|---|---|"]
        for r in s["similarity_gain"]:
            lines.append(f"| {r['task']} | {r['extractor']} | {r['source_score']:.3f} | {r['mrr']:.2f} | {r['gain']:+.2f} |")
    if result.get("findings"):
        lines += ["", "## Reading", ""] + [f"- {f}" for f in result["findings"]]
    return "\n".join(lines)


# -- plots ---------------------------------------------------------------------------------------


def _plots(result: Mapping[str, Any], out: Path, prefix: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result["summary"]
    tasks = list(result["config"]["tasks"])
    methods = list(s["methods"])
    written = []
    # per-task bars with CI error bars
    cols = tasks + ["mean"]
    fig, ax = plt.subplots(figsize=(min(16, max(8, 0.2 * len(cols) * len(methods) + 2)), 4.5))
    w = 0.8 / len(methods)
    for j, m in enumerate(methods):
        row = s["methods"][m]
        cells = [row["tasks"][t] for t in tasks] + [row]
        y = np.array([c["mean"] for c in cells])
        err = np.array([[c["mean"] - c["ci95"][0], c["ci95"][1] - c["mean"]] for c in cells]).T
        ax.bar(np.arange(len(cols)) + (j - (len(methods) - 1) / 2) * w, y, w, yerr=err, capsize=2, label=m)
    ax.set_xticks(np.arange(len(cols)), cols, rotation=30, ha="right")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.05)
    ax.set_title("unseen tasks: success with 95 % CI")
    ax.legend(fontsize=7, ncol=min(5, len(methods)), loc="upper center", bbox_to_anchor=(0.5, -0.32), frameon=False)
    fig.tight_layout()
    p = out / f"{prefix}bars.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    written.append(str(p))
    # k heatmap (fig. 8)
    rows = [(ext, k) for ext in ("oracle", "learned") for k in (1, 2, 3) if f"vlapro_{ext}_k{k}" in s["methods"]]
    if rows:
        data = np.array([[s["methods"][f"vlapro_{e}_k{k}"]["tasks"][t]["mean"] for t in tasks]
                         + [s["methods"][f"vlapro_{e}_k{k}"]["mean"]] for e, k in rows])
        fig, ax = plt.subplots(figsize=(1.0 * len(cols) + 2, 0.5 * len(rows) + 1.8))
        im = ax.imshow(data, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        for i in range(data.shape[0]):
            for j in range(data.shape[1]):
                ax.text(j, i, f"{data[i, j]:.2f}", ha="center", va="center", color="w" if data[i, j] < 0.6 else "k", fontsize=8)
        ax.set_xticks(np.arange(len(cols)), cols, rotation=30, ha="right")
        ax.set_yticks(np.arange(len(rows)), [f"{e} k={k}" for e, k in rows])
        fig.colorbar(im, ax=ax, label="success")
        ax.set_title("VLA-Pro success by k (fig. 8)")
        fig.tight_layout()
        p = out / f"{prefix}k_heatmap.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(str(p))
    if s["mrr"]:
        fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(tasks) + 2), 4))
        exts = list(s["mrr"])
        w = 0.8 / len(exts)
        for j, ext in enumerate(exts):
            y = [s["mrr"][ext]["tasks"].get(t, {}).get("mrr", np.nan) for t in tasks]
            ax.bar(np.arange(len(tasks)) + (j - (len(exts) - 1) / 2) * w, y, w, label=ext)
        ax.set_xticks(np.arange(len(tasks)), tasks, rotation=30, ha="right")
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("MRR of the declared source")
        ax.set_title("retrieval MRR per unseen task (fig. 7a)")
        ax.legend()
        fig.tight_layout()
        p = out / f"{prefix}mrr.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(str(p))
    if s["similarity_gain"]:
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for ext, mk in (("oracle", "o"), ("learned", "s")):
            pts = [r for r in s["similarity_gain"] if r["extractor"] == ext]
            if pts:
                ax.scatter([r["source_score"] for r in pts], [r["gain"] for r in pts], marker=mk, label=ext)
                for r in pts:
                    ax.annotate(r["task"], (r["source_score"], r["gain"]), fontsize=6)
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_xlabel("mean eq. 4 score of the declared source")
        ax.set_ylabel("success gain over base (k=1)")
        ax.set_title("similarity vs. gain (fig. 7b)")
        ax.legend()
        fig.tight_layout()
        p = out / f"{prefix}similarity_gain.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(str(p))
    return written


def write_outputs(result: Mapping[str, Any], out: str | Path, *, prefix: str = "vlapro_", plots: bool = True) -> list[str]:
    """``<prefix>table1.json``, ``<prefix>table1.md`` and (``plots``) the PNGs into ``out``; returns the paths."""
    from vlapro_envs.memory.storage import atomic_write_text, dumps_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    p = out / f"{prefix}table1.json"
    atomic_write_text(p, dumps_json(result))
    written.append(str(p))
    p = out / f"{prefix}table1.md"
    atomic_write_text(p, f"# VLA-Pro table 1 on vlapro-envs\n\nCommand: `{result.get('command', '')}`\n\n"
                         + format_markdown(result) + "\n")
    written.append(str(p))
    if plots:
        written += _plots(result, out, prefix)
    return written


# -- the whole job -------------------------------------------------------------------------------


def _complete(run: Path) -> bool:
    return (run / "policy").is_dir() and (run / "bank" / "bank.json").is_file()


def run_eval(
    root: str | Path,
    *,
    seeds: Sequence[int] = (0,),
    quick: bool = False,
    config: EvalConfig | None = None,
    build_config: Any = None,
    embedder: Any = None,
    instruction_embedder: Any = None,
    reuse: bool = True,
    out: str | Path | None = None,
    plots: bool = True,
    progress: bool = True,
    command: str = "",
    fresh: bool = False,
) -> dict[str, Any]:
    """Build the runs of ``seeds`` under ``root`` (reusing complete ``seed_<s>`` folders with
    ``reuse``), evaluate them with ``config`` and write the table, JSON and plots to ``out``
    (default ``root/eval``). Returns the JSON-ready result.

    Resumable: each finished evaluation unit is checkpointed under ``<out>/checkpoint/`` and a
    rerun with the same ``out`` loads the units whose fingerprint still matches (see
    :func:`evaluate_runs`); ``fresh`` re-runs every unit. The result's ``checkpoint`` entry
    counts the units resumed and run; everything else but the wall times is the same whether
    or not the run was interrupted.
    """
    from .pipeline import build

    if config is None:
        config = EvalConfig(tasks=FULL_TASKS[:4], methods=QUICK_METHODS, trials=10) if quick else EvalConfig()
    if not isinstance(config, EvalConfig):
        raise EvalError(f"config must be an EvalConfig, got {type(config).__name__}")
    if isinstance(seeds, (int, str)) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise EvalError(f"seeds must be a non-empty list of ints, got {seeds!r}")
    root = Path(root).expanduser()
    t0 = time.perf_counter()
    todo = [s for s in seeds if not (reuse and _complete(root / f"seed_{s}"))]
    build_wall = None
    if todo:
        r = build(root, seeds=todo, quick=quick, config=build_config, embedder=embedder,
                  instruction_embedder=instruction_embedder, progress=progress)
        build_wall = r.summary["wall_s"]
    runs = [(s, root / f"seed_{s}") for s in seeds]
    out = Path(out).expanduser() if out is not None else root / "eval"
    raw = evaluate_runs(root, runs, config, instruction_embedder=instruction_embedder, progress=progress,
                        checkpoint_dir=out / "checkpoint", fresh=fresh)
    summary = summarize(raw, config)
    if any(m.startswith("vlapro_learned") for m in config.methods):
        summary["extraction"] = extractor_accuracy(root, runs, config.tasks, extractor_embedder=instruction_embedder,
                                                   chunk_len=raw["horizon"], progress=progress)
    from ..catalog import get_task

    result = {
        "description": "VLA-Pro table 1 on vlapro-envs (vlapro_envs.experiments.evaluation; see its docstring for methods and statistics)",
        "command": command,
        "root": str(root),
        "quick": bool(quick),
        "config": config.to_dict(),
        "training_seeds": list(seeds),
        "built_seeds": todo,
        "reused_seeds": [s for s in seeds if s not in todo],
        "sources": {t: get_task(t).source_task for t in config.tasks},
        "ci": "95 % two-level percentile bootstrap: training seeds, then episodes within seed",
        "wall_s": {"total": time.perf_counter() - t0, "build": build_wall, "eval": raw["wall_s"]},
        "workers": config.n_workers,
        "runs": {str(s): {k: v for k, v in c.items() if k != "rankings"} for s, c in raw["contexts"].items()},
        "summary": summary,
        "checkpoint": raw["checkpoint"],
        "environment": _environment(),
    }
    result["written"] = write_outputs(result, out, plots=plots)
    return result


def _environment() -> dict[str, Any]:
    import platform

    import torch

    return {"python": platform.python_version(), "torch": torch.__version__, "platform": platform.platform(),
            "cpus": os.cpu_count()}
