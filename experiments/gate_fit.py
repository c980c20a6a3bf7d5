"""Fitting the retrieval gate where seen tasks resemble unseen ones: leave-one-task-out models, per-chunk credit.

The gate (:mod:`vlapro_envs.policies.gate`, beyond the paper) must learn, on seen tasks only,
where fusing the retrieved memories helps an unseen task. :func:`fit_credit_gates` fits the
gated rows' gates (``vlapro[<extractor>,k=<k>,gate=loto-<extractor>-k<k>]``) in three steps:

1. **Leave-one-task-out bases.** For each seen task ``T`` with a memory, a base LoRA trained by
   the run's own recipe (its ``base_lora/train_log.json``: steps, lr, seed) on the run's seen
   tasks without ``T`` (:func:`train_loto_base`), merged into the backbone and saved under
   ``<run>/gates/loto/<T>/``. On ``T`` this base is what the run's base is on an unseen task: it
   never saw it. The rollouts on ``T`` run it, with ``T``'s own memory left out of the bank.
   The memories stay the run's residuals ``dtheta_j - dtheta_base`` (each task LoRA minus the
   base it was fine-tuned from, :func:`vlapro_envs.policies.train.residual_memory`), now added to
   the leave-one-task-out base: ``theta_0 + dtheta_base^-T + sum_j alpha_j (dtheta_j - dtheta_base)``.
   They are *not* recomputed against the new base: ``dtheta_j - dtheta_base^-T`` would make each
   memory the whole task LoRA ``dtheta_j``, and every task LoRA starts from the full base, which
   was trained on ``T``, so ``T`` would come back through every memory. The residual keeps what
   ``j``'s own fine-tuning added and cancels the shared start. (Re-training every task LoRA from
   each leave-one-task-out base would remove the last trace, at ``n (n - 1)`` task LoRAs a seed.)
   A fitted extractor (``learned``, ``learned_tokens``) is left out of ``T`` too: the rollouts on
   ``T`` read the queries of the run's extractor re-fitted by its own recipe without ``T``'s demos
   (:func:`~.loto.train_loto_extractor`, ``<run>/gates/loto/<T>/<its folder>``), not the run's,
   whose queries on ``T`` come from ``T``'s own labels. The oracle and zero-shot extractors learn
   nothing and are the run's. :mod:`.loto` keeps both kinds of leave-one-task-out artefact.
2. **Credit per chunk** (:func:`chunk_credit`). A ``gate_credit`` job runs ``T`` as the
   ``vlapro`` row would with an always-open gate (the *trunk*), on the episode seeds of the gate
   fit. At ``chunks`` chunk boundaries of each episode, drawn with a seeded generator, it saves the
   episode (:func:`vlapro_envs.envstate.snapshot_episode`), restores it into two spare envs and
   runs both continuations to the episode's end: the memories on for ``stretch`` chunks (the
   first is the trunk's own chunk; each later one planned as the trunk plans it), then the base;
   and the base throughout. The chunk's credit is the first's success minus the second's
   (:func:`chunk_credit`). A stretch over one chunk carries the memory wrapper's episode state
   (:meth:`~vlapro_envs.wrappers.memory.ProceduralMemoryWrapper.episode_state`) and a copy of the
   extractor in its episode's state (:func:`copy_extractor`) into the spare env's wrapper; the
   policy runner's state at a chunk boundary is the instruction alone (a chunk is planned from the
   observation at its start).
3. **The fit** (:func:`vlapro_envs.policies.gate.fit_gate`): the thresholds that maximise the summed
   credit of the chunks the gate opens, "always closed" included, thresholds with room; saved as
   ``<run>/gates/loto-<extractor>-k<k>.json`` with the fit's settings in ``report["fit"]`` (a
   saved gate is reused only when they match).

The cost, per episode: the trunk, plus ``2 x chunks`` continuations of on average half an
episode, plus one ``base`` episode per task and seed (the leave-one-task-out base's success, for
the report); per training seed, one base LoRA per memory task and, for a fitted extractor, one extractor
per memory task (:class:`GateFitConfig` says more;
docs/vlapro.md has the measured numbers).

Example:
    >>> GateFitConfig().to_dict()["credit"]
    'chunk'
    >>> chunk_credit({"memory": {"success": True}, "base": {"success": False}}, trunk_success=True)
    1.0
"""

from __future__ import annotations

import math
import time
import zlib
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import check_bool, check_choice, check_int, check_number

from .engine import EpisodeRecord, Job, Method, gate_path, run_jobs
from .engine_checkpoints import tree_digest
from .loto import (LOTO_DIR, GateFitError, build_loto_bases, build_loto_extractors, loto_extractor_path, loto_folder,
                   train_loto_base, train_loto_extractor)
from .methods import (LEARNED_EXTRACTORS, PolicyController, extractor_code_options, load_learned_extractor,
                      load_run_context)

__all__ = [
    "GATE_FIT",
    "STRETCH_END",
    "CREDITS",
    "REWARD_BOUND",
    "LOTO_DIR",
    "GateFitConfig",
    "GateFitError",
    "chunk_credit",
    "copy_extractor",
    "ContinuationRunner",
    "credit_method",
    "credit_jobs",
    "credit_samples",
    "credit_chunk_indices",
    "fit_signature",
    "loto_folder",
    "train_loto_base",
    "build_loto_bases",
    "loto_extractor_path",
    "train_loto_extractor",
    "build_loto_extractors",
    "build_credit_method",
    "CreditController",
    "fit_credit_gates",
]

GATE_FIT = "chunk-credit/1"
"""``report["fit"]["method"]`` of a gate this module fitted."""
CREDITS = ("chunk", "return", "switch")
"""What a chunk's credit measures (:func:`chunk_credit`)."""
REWARD_BOUND = 10.0
"""Meta-World's per-step reward is at most 10: the ``return`` credit counts each step after a success at it."""
STRETCH_END = "end"
"""Job option ``credit_stretch`` of a stretch to the episode's end (:class:`GateFitConfig`'s ``stretch=None``)."""


@dataclass(frozen=True)
class GateFitConfig:
    """How :func:`fit_credit_gates` fits a gate (module docstring). ``to_dict`` leaves ``stretch`` out at its
    default (1), so the fit signatures of gates saved before it existed still match (:func:`fit_signature`).

    Args:
        chunks: chunk boundaries credited per episode, drawn without replacement from the
            episode's ``ceil(max_steps / H)`` boundaries (a boundary the episode does not reach is
            dropped). Each costs two continuations of the rest of the episode.
        credit: ``"chunk"`` (the default: the chunk's own effect on success, memory on for the
            chunk then the base, minus the base throughout), ``"return"`` (the same two
            continuations compared by their shaped return: dense where success rarely moves) or
            ``"switch"`` (the trunk's success, memories on from the chunk on, minus the base from
            the chunk on: the effect of opening from here on). All come from the same rollouts.
        loto_base: run each task's rollouts on its leave-one-task-out base and, for a fitted
            extractor, its leave-one-task-out extractor (False: the run's own base and extractor,
            both trained on the task: the former setting).
        min_gap: :func:`~vlapro_envs.policies.gate.threshold_candidates`' least gap between values.
        seed: seed of the chunk draw (with the episode seed and the task).
        continuation: at most this many steps per continuation after its chunk's start (``None``:
            to the episode's end, ``max_steps``). A cap makes the credit "success within that many
            steps"; it bounds the cost.
        stretch: chunks the memory continuation runs the memories for, from the credited chunk on,
            before the base takes over (``m``; 1: the chunk alone, the default; ``None``: to the
            episode's end, a rerun of the trunk from the chunk on). Each later chunk of the stretch
            is planned as the trunk plans it: the job's extractor (in the episode's state, with its
            history) gives the query state, top-k memories are retrieved and fused. The cost in env
            steps is the same for every ``m``; the memory continuation also runs the extractor and
            retrieval at each of its chunk boundaries.
    """

    chunks: int = 4
    credit: str = "chunk"
    loto_base: bool = True
    min_gap: float = 1e-3
    seed: int = 0
    continuation: int | None = None
    stretch: int | None = 1

    def __post_init__(self) -> None:
        check_int("GateFitConfig.chunks", self.chunks, low=1, high=1000, error=GateFitError)
        check_choice("GateFitConfig.credit", self.credit, CREDITS, error=GateFitError)
        check_bool("GateFitConfig.loto_base", self.loto_base, error=GateFitError)
        object.__setattr__(self, "min_gap", check_number("GateFitConfig.min_gap", self.min_gap, low=0, low_open=True,
                                                         high=1.0, error=GateFitError))
        check_int("GateFitConfig.seed", self.seed, low=0, error=GateFitError)
        if self.continuation is not None:
            check_int("GateFitConfig.continuation", self.continuation, low=1, error=GateFitError)
        if self.stretch is not None:
            try:
                check_int("GateFitConfig.stretch", self.stretch, low=1, error=GateFitError)
            except GateFitError:
                raise GateFitError("GateFitConfig.stretch", self.stretch, "must be an int >= 1 (chunks of memories "
                                   "before the base) or None (memories to the episode's end)") from None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["stretch"] == 1:  # the default: signatures (and saved gates) of the fit before stretches stay as they were
            del d["stretch"]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "GateFitConfig":
        from vlapro_envs.config import from_dict

        return from_dict(cls, d)


def chunk_credit(entry: Mapping[str, Any], *, trunk_success: bool, credit: str = "chunk") -> float:
    """A chunk's credit from its two continuations (one entry of a ``gate_credit`` record's ``credit`` log).

    With ``s`` the episode's saved state at the chunk's start, ``S(.)`` a continuation's success
    (1 or 0) by the episode's end (or its step cap), ``m`` the stretch (:class:`GateFitConfig`'s
    ``stretch``, recorded in the entry as ``"stretch"`` when it is not 1; ``None``: to the end):

    * ``"chunk"``: ``S(memories on for m chunks from this one, then the base | s) - S(the base throughout | s)``.
      With ``m = 1`` (the default) it is the chunk's own effect: the advantage of opening the gate on
      this one chunk over the base's value, the one-step policy improvement from the base. With
      ``m > 1`` it credits the chunk with the effect of a stretch of ``m`` open chunks starting at
      it, which sees a memory whose help needs several chunks in a row (the stretch's first chunk
      is the trunk's own; each later one is planned as the trunk plans it);
    * ``"return"``: the same two continuations (the memory one over its stretch) compared by ``G / (REWARD_BOUND * L)``, ``G`` the
      continuation's summed Meta-World reward with every step after a success counted at
      :data:`REWARD_BOUND`, ``L`` the steps it may run (its ``limit``): the difference of the mean
      per-step shaped reward, in ``[-1, 1]``. Meta-World's reward grows as the gripper, object and
      target near the goal, so it tells whether the chunk left the episode nearer success where the
      success of a one-chunk change almost never differs; a success is worth the bound from then on;
    * ``"switch"``: ``S(memories from this chunk on | s) - S(the base from this chunk on | s)``, where
      the first is the trunk itself (it is still running at ``s``, so it has not succeeded before).

    Example:
        >>> e = {"memory": {"success": False}, "base": {"success": False}}
        >>> chunk_credit(e, trunk_success=True), chunk_credit(e, trunk_success=True, credit="switch")
        (0.0, 1.0)
    """
    check_choice("credit", credit, CREDITS, error=GateFitError)
    if credit == "return":
        if "limit" not in entry:
            raise GateFitError("credit", credit, "needs the continuations' step limit, which records of this module's "
                               "first version lack: fit again with fresh gate-credit checkpoints")
        limit = int(entry["limit"])

        def mean_reward(o: Mapping[str, Any]) -> float:
            return (float(o["reward"]) + REWARD_BOUND * (limit - int(o["steps"])) * bool(o["success"])) / limit

        return (mean_reward(entry["memory"]) - mean_reward(entry["base"])) / REWARD_BOUND
    base = float(bool(entry["base"]["success"]))
    if credit == "chunk":
        return float(bool(entry["memory"]["success"])) - base
    return float(bool(trunk_success)) - base


def credit_chunk_indices(chunks: int, n_boundaries: int, *, seed: int, episode_seed: int, task: str) -> tuple[int, ...]:
    """The chunk boundaries credited in one episode: ``min(chunks, n_boundaries)`` of ``0..n_boundaries-1``,
    drawn without replacement by a generator seeded with ``(seed, episode_seed, crc32(task))``, sorted.

    Example:
        >>> credit_chunk_indices(4, 63, seed=0, episode_seed=2000, task="push")
        (18, 46, 47, 51)
    """
    rng = np.random.default_rng([int(seed), int(episode_seed), zlib.crc32(task.encode())])
    picked = rng.choice(int(n_boundaries), size=min(int(chunks), int(n_boundaries)), replace=False)
    return tuple(sorted(int(c) for c in picked))


def credit_method(extractor: str, k: int) -> Method:
    """The engine row of the credit rollouts: ``gate_credit[extractor=<e>,k=<k>]``."""
    from .engine_jobs import EXTRACTORS

    check_choice("extractor", extractor, EXTRACTORS, error=GateFitError)
    check_int("k", k, low=1, high=64, error=GateFitError)
    return Method("gate_credit", params=(("extractor", extractor), ("k", int(k))))


# -- the credit rollouts ---------------------------------------------------------------------------


def copy_extractor(extractor: Any, pristine: Any = None) -> Any:
    """A copy of ``extractor`` in its episode's state that shares nothing live with it.

    The engine gives each episode ``copy.copy`` of the job's extractor (``pristine``), which relies
    on the extractors' convention (``ZeroShotExtractor.reset``, ``TokenExtractor.reset``): ``reset``
    and the calls *rebind* the attributes that hold the episode's state (plan, stage, scene view,
    frames, instruction) and mutate no shared one but memo caches (models, embedders, configs). So
    an attribute still ``pristine``'s own object is shared and every other one (the episode's state)
    deep-copied: the copy continues the episode as the original would, neither moving the other.

    Example:
        >>> from vlapro_envs.policies.oracle_extractor import OracleExtractor
        >>> e = OracleExtractor()
        >>> copy_extractor(e, e) is not e
        True
    """
    import copy

    if not hasattr(extractor, "__dict__"):
        return copy.deepcopy(extractor)
    shared = vars(pristine) if pristine is not None and hasattr(pristine, "__dict__") else {}
    out = copy.copy(extractor)
    for name, value in vars(extractor).items():
        if not (name in shared and shared[name] is value):
            out.__dict__[name] = copy.deepcopy(value)
    return out


class ContinuationRunner(PolicyController):
    """Plans a branch's continuations: row ``r`` runs the memories for its first ``stretch[r]`` chunks, then the base.

    A memory row's first chunk is the trunk's own (``first`` of :meth:`reset`: row -> its planned
    actions); each later chunk of its stretch is planned as the trunk plans it, from its memory
    wrapper's ``info["memory"]`` (the extractor's query state given the history, top-k, eq. 6).
    At a boundary the rows in their stretch are planned in one forward and the others (the base)
    in another: with ``stretch`` 1 everywhere, one base forward of all rows, as before stretches.
    """

    def __init__(self, ctx: Any, job: Job, stretch: Sequence[float]) -> None:
        super().__init__(ctx, job)
        self.kind, self.log = "vlapro", False
        self.stretch = [float(m) for m in stretch]

    def reset(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]], first: Mapping[int, np.ndarray] | None = None) -> None:
        super().reset(obs, infos)
        self.first = dict(first or {})

    def _weights_and_instruction(self, i: int, info: Mapping[str, Any]) -> tuple[dict[str, float], str]:
        if self.t // self.H >= self.stretch[i] or self.t == 0:  # past the stretch, or the trunk's own first chunk
            return {}, self.instructions[i]
        return super()._weights_and_instruction(i, info)

    def act(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        if self.t % self.H == 0:
            j, idx = self.t // self.H, np.flatnonzero(active)
            if j == 0:  # every row's first chunk planned on the base; the memory rows then take the trunk's
                self.plan_chunks(idx, obs, infos)
                for r, actions in self.first.items():
                    self.actions[r] = actions
            else:
                on = np.array([i for i in idx if j < self.stretch[i]], dtype=int)
                self.plan_chunks(np.array([i for i in idx if j >= self.stretch[i]], dtype=int), obs, infos)
                self.plan_chunks(on, obs, infos)
        a = self.actions[:, self.t % self.H]
        self.t += 1
        return a


class CreditController(PolicyController):
    """The ``vlapro`` row with an always-open gate (the trunk), branching at its credited chunks (module docstring).

    Each credited chunk adds to the episode's log ``credit`` one entry ``{"chunk", "step", "limit",
    "features", "memory": outcome, "base": outcome}`` (``limit``: the steps a continuation may run;
    with a stretch other than 1 also ``"stretch"``: its chunks, ``None`` to the end), an outcome
    being the continuation's ``success``, ``steps`` (run after the chunk's start), ``reward``
    (summed) and last ``stage``. ``branch(env, i)``: a memory wrapper on spare ``env`` that
    continues trunk episode ``i``'s retrieval state (used when the stretch is over 1 chunk).
    """

    def __init__(self, ctx: Any, job: Job, trunk: list[Any], spare: Callable[[int], Any],
                 branch: Callable[[Any, int], Any] | None = None) -> None:
        super().__init__(ctx, job)
        self.kind, self.log = "vlapro", True  # the trunk is the vlapro row (its retrieval log too)
        self.job = job
        self.trunk = trunk
        self.spare = spare
        self.n_chunks = math.ceil(job.max_steps / self.H)
        self.n_credit = int(job.option("credit_chunks", GateFitConfig.chunks))
        self.seed = int(job.option("credit_seed", GateFitConfig.seed))
        cap = job.option("credit_steps")
        self.cap = None if cap is None else int(cap)
        m = job.option("credit_stretch", 1)
        self.stretch: int | None = None if m == STRETCH_END else int(m)
        self.branch = branch
        if self.stretch != 1 and branch is None:
            raise GateFitError("CreditController branch", branch, "must be given for a stretch over one chunk "
                               "(the memory wrapper that continues a trunk episode)")

    def reset(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]]) -> None:
        super().reset(obs, infos)
        self.plan = [set(credit_chunk_indices(self.n_credit, self.n_chunks, seed=self.seed, episode_seed=s,
                                              task=self.job.task)) for s in self.job.seeds]
        self.credit: list[list[dict[str, Any]]] = [[] for _ in infos]

    def act(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        boundary = self.t % self.H == 0
        a = super().act(obs, infos, active)
        if boundary:
            c = (self.t - 1) // self.H
            rows = [int(i) for i in np.flatnonzero(active)
                    if c in self.plan[i] and infos[i]["memory"].get("gate_features") is not None]
            if rows:
                self._branch(c, rows, obs, infos)
        return a

    def _branch(self, c: int, rows: list[int], obs: np.ndarray, infos: Sequence[Mapping[str, Any]]) -> None:
        """Both continuations of each of ``rows`` from chunk ``c``'s start, batched together."""
        from vlapro_envs.envstate import restore_episode, snapshot_episode
        envs, plain = [], []
        for j, i in enumerate(rows):
            snap = snapshot_episode(self.trunk[i].env)  # the suite env under gym.make's wrappers, below the memory wrapper
            for b in (0, 1):  # 0: memories on for the stretch; 1: the base throughout
                env = self.spare(2 * j + b)
                restore_episode(env, snap)
                plain.append(env)
                if b == 0 and self.stretch != 1:  # later chunks of the stretch retrieve: the trunk's wrapper state, copied
                    env = self.branch(env, i)
                envs.append(env)
        start = c * self.H
        limit = self.job.max_steps - start if self.cap is None else min(self.cap, self.job.max_steps - start)
        m = math.inf if self.stretch is None else self.stretch
        runner = ContinuationRunner(self.ctx, self.job, [m if b == 0 else 0 for _ in rows for b in (0, 1)])
        x = np.stack([np.asarray(obs[i]) for i in rows for _ in (0, 1)])
        binfos: list[Mapping[str, Any]] = [{"instruction": self.instructions[i]} for i in rows for _ in (0, 1)]
        runner.reset(x, binfos, first={2 * j: self.actions[i] for j, i in enumerate(rows)})  # the trunk's own chunk
        out = [{"success": False, "steps": 0, "reward": 0.0, "stage": int(infos[i]["stage"])} for i in rows for _ in (0, 1)]
        active = np.ones(len(envs), dtype=bool)
        while active.any():
            t, a = runner.t, runner.act(x, binfos, active)  # t: the step about to run
            for r in np.flatnonzero(active):
                if envs[r] is not plain[r] and t + 1 > (runner.stretch[r] - 1) * self.H:
                    envs[r] = plain[r]  # past its stretch's last retrieval: nothing reads the wrapper's any more
                o, rew, term, trunc, info = envs[r].step(a[r])
                x[r] = o
                binfos[r] = info
                rec = out[r]
                rec["steps"] += 1
                rec["reward"] += float(rew)
                rec["stage"] = int(info["stage"])
                rec["success"] = rec["success"] or bool(info.get("success"))
                if term or trunc or rec["steps"] >= limit:
                    active[r] = False
        for j, i in enumerate(rows):
            entry = {"chunk": c, "step": start, "limit": limit, "features": dict(infos[i]["memory"]["gate_features"]),
                     "memory": out[2 * j], "base": out[2 * j + 1]}
            if self.stretch != 1:
                entry["stretch"] = self.stretch
            self.credit[i].append(entry)

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]:
        return {**super().extra(i, info), "credit": self.credit[i]}


def build_credit_method(job: Job, cache: dict) -> tuple[CreditController, Callable[[int], Any]]:
    """``gate_credit[extractor=<e>,k=<k>]``: the credit rollouts of one seen task (:class:`CreditController`).

    Job options: ``embedder``, ``exclude`` (the task's own memory, left out), ``source``,
    ``policy`` (the leave-one-task-out base, relative to the run), ``credit_chunks``,
    ``credit_seed``, ``credit_steps``, ``credit_stretch`` (:class:`GateFitConfig`'s ``chunks``,
    ``seed``, ``continuation``, ``stretch``; :data:`STRETCH_END` for ``None``), ``extractor_folder``
    (a fitted extractor's folder, relative to the run, holding the extractor in the run's layout: the
    task's leave-one-task-out one, :func:`credit_jobs`; the run's own without it). State observations
    only; no perception wrapper (its state is not copied).
    """
    import copy

    from vlapro_envs.catalog import get_task
    from vlapro_envs.policies.gate import RetrievalGate
    from vlapro_envs.wrappers.memory import ProceduralMemoryWrapper

    from .engine import pooled_env
    from .engine_jobs import EXTRACTORS

    m = job.method
    extractor, k = m.param("extractor"), m.param("k")
    check_choice("gate_credit extractor", extractor, EXTRACTORS, error=GateFitError)
    check_int("gate_credit k", k, low=1, high=64, error=GateFitError)
    if job.option("perception") or "pixels" in str(dict(job.env_kwargs).get("obs_mode", "state")):
        raise GateFitError("gate_credit job", job.key, "runs on state observations without a perception wrapper "
                           "(a branched episode copies the suite env and gym.make's wrappers only)")
    ctx = load_run_context(job, cache)
    bank = ctx.bank_without(job.option("exclude"))
    base_ext = _credit_extractor(job, ctx, cache, extractor)
    gate = RetrievalGate()  # always open: the wrapper reports the gate's features at every chunk
    env_id = get_task(job.task).env_id
    kwargs = dict(job.env_kwargs)
    n = len(job.seeds)
    trunk: list[Any] = []

    def make(i: int) -> Any:
        env = ProceduralMemoryWrapper(pooled_env(cache, env_id, i, max_steps=job.max_steps, **kwargs), bank,
                                      copy.copy(base_ext), None, k=min(int(k), len(bank)), chunk_len=ctx.horizon, gate=gate)
        trunk.append(env)
        return env

    make.pooled = True  # the engine leaves pooled envs open for the next job

    def spare(j: int) -> Any:  # continuation envs: the same pool, past the job's own episodes
        return pooled_env(cache, env_id, n + j, max_steps=job.max_steps, **kwargs)

    def branch(env: Any, i: int) -> Any:  # spare env (holding trunk episode i's state) under a memory wrapper that continues it
        w = ProceduralMemoryWrapper(env, bank, base_ext, None, k=min(int(k), len(bank)), chunk_len=ctx.horizon, gate=gate)
        w.restore_episode_state(trunk[i].episode_state(), copy_extractor(trunk[i].extractor, base_ext))
        return w

    return CreditController(ctx, job, trunk, spare, branch), make


def _credit_extractor(job: Job, ctx: Any, cache: dict, extractor: str) -> Any:
    """The job's extractor: the fitted one in its ``extractor_folder`` (memoised per worker), else the run's."""
    folder = job.option("extractor_folder")
    if folder is None:
        return ctx.extractor(extractor)
    if extractor not in LEARNED_EXTRACTORS:
        raise GateFitError("gate_credit extractor_folder", folder, f"is for a fitted extractor {list(LEARNED_EXTRACTORS)}; "
                           f"the job's is {extractor!r}")
    where = Path(job.run) / folder
    if not (where / LEARNED_EXTRACTORS[extractor]).is_dir():
        raise GateFitError("gate_credit extractor_folder", folder, f"holds no {extractor} extractor "
                           f"({where / LEARNED_EXTRACTORS[extractor]}): build it (loto.build_loto_extractors)")
    key = ("loto_extractor", job.run, folder, extractor, ctx.embedder.id, job.option("extractor_digest"))
    if key not in cache:
        cache[key] = load_learned_extractor(extractor, where, ctx.embedder)
    return cache[key]


# -- jobs, samples and the fit ------------------------------------------------------------------------


def fit_signature(config: GateFitConfig, *, extractor: str, k: int, trials: int, seed: int, max_steps: int,
                  embedder: str) -> dict[str, Any]:
    """``report["fit"]`` of a gate fitted with these settings (a saved gate is reused only if it matches).

    A fitted extractor's (:data:`~vlapro_envs.experiments.methods.LEARNED_EXTRACTORS`) on leave-one-task-out
    bases adds ``"loto_extractor": True`` (its rollouts read the leave-one-task-out extractors,
    :func:`credit_jobs`), so its gates fitted before, on queries from the run's own extractor, are fitted
    again. A zero-shot extractor's adds ``"extractor_code"`` (:func:`~vlapro_envs.experiments.methods.extractor_code_digest`):
    its gates are fitted again after its code changes. The oracle's signature is as it was, and so are its saved gates.
    """
    sig = {"method": GATE_FIT, **config.to_dict(), "extractor": extractor, "k": int(k), "trials": int(trials),
           "episode_seed": int(seed), "max_steps": int(max_steps), "embedder": str(embedder)}
    sig = {**sig, **dict(extractor_code_options(extractor))}
    return {**sig, "loto_extractor": True} if _loto_extractor(config, extractor) else sig


def _loto_extractor(config: GateFitConfig, extractor: str) -> bool:
    """Whether ``extractor``'s credit rollouts read leave-one-task-out extractors: a fitted one, on leave-one-task-out bases."""
    return bool(config.loto_base) and extractor in LEARNED_EXTRACTORS


def credit_jobs(runs: Sequence[tuple[int, str | Path]], tasks: Sequence[str], *, extractors: Sequence[str], k: int,
                seeds: Sequence[int], config: GateFitConfig, max_steps: int = 500, embedder: str = "minilm") -> list[Job]:
    """Per run and task: ``base`` and one ``gate_credit`` job per extractor, on the task's leave-one-task-out
    base when ``config.loto_base`` (built first: :func:`build_loto_bases`); a fitted extractor's job then also
    reads the task's leave-one-task-out extractor (options ``extractor_folder``, the task's :func:`loto_folder`
    relative to the run, and ``extractor_digest``; built first: :func:`build_loto_extractors`); a zero-shot
    extractor's carries its code's digest (option ``extractor_code``). The oracle's jobs are as they were."""
    jobs = []
    for train_seed, run in runs:
        run = Path(run).resolve()
        for t in tasks:
            common: tuple[tuple[str, Any], ...] = (("embedder", embedder),)
            if config.loto_base:
                policy = loto_folder(run, t) / "policy"
                if not policy.is_dir():
                    raise GateFitError("task", t, f"has no leave-one-task-out base at {policy}: build it first "
                                       "(vlapro_envs.experiments.loto.build_loto_bases)")
                common += (("policy", policy.relative_to(run).as_posix()), ("policy_digest", tree_digest(policy)[:16]))
            jobs.append(Job(Method("base"), t, tuple(seeds), train_seed, str(run), max_steps, options=common))
            credit = (("exclude", t), ("source", t), ("credit_chunks", config.chunks), ("credit_seed", config.seed))
            credit += (("credit_steps", config.continuation),) if config.continuation is not None else ()
            if config.stretch != 1:  # left out at 1: the jobs (and checkpoints) of the fit before stretches stay valid
                credit += (("credit_stretch", STRETCH_END if config.stretch is None else int(config.stretch)),)
            for e in extractors:
                own: tuple[tuple[str, Any], ...]
                if _loto_extractor(config, e):
                    path = loto_extractor_path(run, t, e)
                    if not path.is_dir():
                        raise GateFitError("extractor", e, f"has no leave-one-task-out extractor without {t!r} at {path}: "
                                           "build it first (vlapro_envs.experiments.loto.build_loto_extractors)")
                    own = (("extractor_folder", loto_folder(run, t).relative_to(run).as_posix()),
                           ("extractor_digest", tree_digest(path)[:16]))
                else:
                    own = extractor_code_options(e)
                jobs.append(Job(credit_method(e, k), t, tuple(seeds), train_seed, str(run), max_steps,
                                options=common + credit + own))
    return jobs


def credit_samples(records: Sequence[EpisodeRecord], method: str, credit: str = "chunk") -> dict[int | None, list[Any]]:
    """``{training seed: [GateSample, ...]}``: one sample per credited chunk of ``method``'s episodes,
    its gain that chunk's :func:`chunk_credit`."""
    from vlapro_envs.policies.gate import GateFeatures, GateSample

    out: dict[int | None, list[Any]] = defaultdict(list)
    for r in records:
        if r.method != method:
            continue
        for e in r.extra.get("credit", []):
            f = e["features"]
            out[r.train_seed].append(GateSample(r.task, GateFeatures(f["score"], f["margin"], f["action_agreement"]),
                                                chunk_credit(e, trunk_success=r.success, credit=credit)))
    return dict(out)


def _sign(v: float) -> str:
    return "+" if v > 0 else "-" if v < 0 else "0"


def _credit_stats(records: Sequence[EpisodeRecord], method: str) -> dict[str, Any]:
    """Counts of the credited chunks and the continuations' cost in env steps, per training seed."""
    out: dict[str, Any] = {}
    for r in records:
        if r.method != method:
            continue
        s = out.setdefault(str(r.train_seed), {"episodes": 0, "trunk_steps": 0, "branch_steps": 0, "chunks": 0,
                                               "credit": {c: {"+": 0, "0": 0, "-": 0} for c in CREDITS}})
        s["episodes"] += 1
        s["trunk_steps"] += r.steps
        for e in r.extra.get("credit", []):
            s["chunks"] += 1
            s["branch_steps"] += e["memory"]["steps"] + e["base"]["steps"]
            for c in CREDITS:
                s["credit"][c][_sign(chunk_credit(e, trunk_success=r.success, credit=c))] += 1
    for s in out.values():
        s["branch_steps_per_episode"] = s["branch_steps"] / max(1, s["episodes"])
        s["overhead"] = s["branch_steps"] / max(1, s["trunk_steps"])  # continuation steps per trunk step
    return out


def fit_credit_gates(runs: Sequence[tuple[int, str | Path]], tasks: Sequence[str], *, extractors: Sequence[str], k: int,
                     datasets: str | Path, config: GateFitConfig | None = None, trials: int = 10, seed: int = 2000,
                     max_steps: int = 500, embedder: str = "minilm", backend: Any = None,
                     checkpoint_dir: str | Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Fit and save the gate of each (run, extractor) on ``tasks`` (seen tasks with a memory; module docstring).

    ``datasets``: the build's demonstrations (for the leave-one-task-out bases and fitted extractors, each
    by the run's own recipe); ``trials`` episodes per task from episode seed ``seed``. Returns ``{"tasks",
    "seeds", "k", "fit", "wall_s": {"loto", "loto_extractors", "rollouts", "total"}, "loto": {train seed: {task:
    base summary, with ``"extractors": {extractor: record}`` for the fitted extractors}}, "gates": {train seed:
    {gate name: gate.to_dict()}}, "alternatives": {train seed: {gate name: {other credit: the gate it would
    fit}}}, "success": {train seed: {method: mean success}}, "cost": {method: {train seed: counts}}}``.
    """
    from vlapro_envs.policies.gate import RetrievalGate, fit_gate

    from .gating import gate_name

    config = GateFitConfig() if config is None else config
    if not isinstance(config, GateFitConfig):
        raise GateFitError("config", config, "must be a GateFitConfig")
    if not tasks:
        raise GateFitError("tasks", tasks, "must name at least one seen task with a memory")
    t0 = time.perf_counter()
    loto = {str(s): build_loto_bases(run, tasks, datasets=datasets, embedder=embedder, progress=progress)
            for s, run in runs} if config.loto_base else {}
    t_loto = time.perf_counter() - t0
    fitted = [e for e in extractors if _loto_extractor(config, e)]
    for s, run in runs if fitted else ():  # each seen task's fitted extractors without it, before the rollouts
        for t, per in build_loto_extractors(run, tasks, fitted, datasets=datasets, embedder=embedder,
                                            progress=progress).items():
            loto[str(s)][t]["extractors"] = per
    t_loto_ext = time.perf_counter() - t0 - t_loto
    seeds = tuple(range(seed, seed + trials))
    jobs = credit_jobs(runs, tasks, extractors=extractors, k=k, seeds=seeds, config=config, max_steps=max_steps,
                       embedder=embedder)
    t1 = time.perf_counter()
    records = run_jobs(jobs, backend, checkpoint_dir=checkpoint_dir, progress=progress, desc="gate-credit episodes")
    t_roll = time.perf_counter() - t1
    run_of = {s: r for s, r in runs}
    gates: dict[str, Any] = {}
    alternatives: dict[str, Any] = {}
    cost: dict[str, Any] = {}
    for e in extractors:
        method = credit_method(e, k).name
        fit = fit_signature(config, extractor=e, k=k, trials=trials, seed=seed, max_steps=max_steps, embedder=embedder)
        by_seed = credit_samples(records, method, config.credit)
        for train_seed, _ in runs:
            samples = by_seed.get(train_seed, [])
            gate = (fit_gate(samples, seen_tasks=tasks, min_gap=config.min_gap, fit=fit) if samples else
                    RetrievalGate(closed=True, fitted_on=tuple(tasks), report={"samples": 0, "fit": fit,
                                                                             "rule": "always closed"}))
            gate.save(gate_path(run_of[train_seed], gate_name(e, k)))
            gates.setdefault(str(train_seed), {})[gate_name(e, k)] = gate.to_dict()
        for c in CREDITS:  # what the other credits would fit on the same rollouts (reported, not saved)
            if c == config.credit:
                continue
            for train_seed, samples in credit_samples(records, method, c).items():
                alt = fit_gate(samples, seen_tasks=tasks, min_gap=config.min_gap, fit={**fit, "credit": c})
                alternatives.setdefault(str(train_seed), {}).setdefault(gate_name(e, k), {})[c] = alt.to_dict()
        cost[method] = _credit_stats(records, method)
    success: dict[str, Any] = {}
    for r in records:
        success.setdefault(str(r.train_seed), {}).setdefault(r.method, []).append(float(r.success))
    success = {s: {m: sum(v) / len(v) for m, v in per.items()} for s, per in success.items()}
    return {"tasks": list(tasks), "seeds": list(seeds), "k": int(k), "fit": config.to_dict(),
            "wall_s": {"loto": t_loto, "loto_extractors": t_loto_ext, "rollouts": t_roll, "total": time.perf_counter() - t0},
            "loto": loto, "gates": gates, "alternatives": alternatives, "success": success, "cost": cost}
