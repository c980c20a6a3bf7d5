"""The rows of VLA-Pro's table 1 and the scripted experts, as batched controllers for the engine.

A job's episodes share one :class:`PolicyController`: at every chunk boundary (step 0, ``H``,
``2H``... of all episodes at once, since they start together) it plans the next chunk of every
running episode in **one** forward of the base policy, with each episode's own fused adapter
(:meth:`vlapro_envs.memory.FusedLoRAHandle.activate_batch`, VLA-Pro eq. 6 per sample), then
executes the chunks open loop. What each row fuses or reads:

* ``base``: the baseline (backbone + base LoRA merged) on the task's own instruction;
* ``vlapro[<extractor>,k=<k>]``: VLA-Pro, Algorithm 1 lines 8-15. Each episode's env carries a
  :class:`vlapro_envs.wrappers.ProceduralMemoryWrapper` (``module=None``, ``chunk_len=H``) that
  extracts the procedural state (eq. 3) and retrieves the top-``k`` memories with their eq. 6
  weights once per chunk (``info["memory"]``); the chunk is planned under that fused adapter.
  ``Method.params`` ``temperature`` is eq. 6's softmax temperature (default 1.0, the paper's;
  ``vlapro[<extractor>,k=<k>,temperature=<T>]`` is the ablation row);
* ``source_lora``: the declared source task's memory (a seen task's own) with weight 1 for
  every chunk (adapter transfer when retrieval always finds the source). The source is the
  job's ``options["source"]`` (a track's pair, :mod:`vlapro_envs.tracks`) or else the catalog's;
* ``reconditioned``: no adapter; each chunk is planned on the first catalog instruction of the
  top-1 task of oracle retrieval (retrieval as re-conditioning: what retrieval alone adds);
* ``expert`` / ``source_expert``: the task's own / its declared source's scripted expert
  (``source_expert`` on an unseen task is the transfer ceiling).

Job options the policy rows read: ``source`` (above), ``embedder`` (the instruction embedder's
name), ``exclude`` (a task whose memory retrieval leaves out: a seen task evaluated as an unseen
one would find the bank, for fitting the gate leave-one-task-out, :mod:`.gating`) and
``gate_features`` (true: report per chunk what a gate reads, with an always-open gate) and
``policy`` (a base-merged policy folder run instead of the run's own, under the run's bank: a
leave-one-task-out base, :mod:`.gate_fit`).

Retrieval logs (``vlapro`` rows): at each boundary ``[query state, retrieved tasks, weights,
rank of the declared source in the bank's full eq. 4 ranking of that query (memoised per
distinct query, for VLA-Pro fig. 7a's MRR), gated, gate features or None, the retrieved tasks'
eq. 4 scores (for fig. 7b's similarity)]``. Logs written before the scores were kept have six entries.
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import VLAProError

from .engine import Job

__all__ = ["build_policy_method", "build_expert_method", "load_run_context", "RunContext", "RetrievalCadenceError"]


class RetrievalCadenceError(VLAProError, RuntimeError):
    """The memory wrapper did not retrieve at a chunk boundary: its ``chunk_len`` must equal the policy's horizon ``H``."""


ZERO_SHOT_EXTRACTORS = {"zero_shot": "state", "zero_shot_proprio": "proprio"}
"""The zero-shot extractor rows (:mod:`vlapro_envs.policies.zero_shot_extractor`): name -> what the stage is read from."""


def code_digest(source: str) -> str:
    """sha256 (16 hex) of a module's code without its comments and docstrings: what the code does, not how it reads.

    The source is parsed (:func:`ast.parse` drops comments), every docstring (a module's, class's or
    function's leading string statement) is removed and the tree is dumped without line numbers, so an
    edited comment, docstring or blank line keeps the digest while any changed name, constant or
    statement changes it. The dump follows the running Python's ``ast`` grammar, so a digest is
    compared between runs of one interpreter version (a checkpoint written under another is re-run).
    """
    import ast
    import hashlib

    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def extractor_code_digest(name: str | None) -> str | None:
    """What identifies a code-defined extractor's behaviour, for checkpoints: :func:`code_digest` of its module.

    The zero-shot rows (:data:`ZERO_SHOT_EXTRACTORS`) train nothing, so no run folder holds them and
    the checkpoint's run digest cannot tell two versions apart; their jobs carry this digest of
    :mod:`vlapro_envs.policies.zero_shot_extractor` (its rules and value texts are data in that file),
    so a record written before a change to its code is re-run, not reused; a change to its comments or
    docstrings keeps the records. ``None`` for every other extractor (the oracle reads the simulator's
    annotation; a fitted one is digested with its run or folder). Read once per process (the source
    does not change under a running process).
    """
    if name not in ZERO_SHOT_EXTRACTORS:
        return None
    from vlapro_envs.policies import zero_shot_extractor

    return code_digest(Path(zero_shot_extractor.__file__).read_text(encoding="utf-8"))


def extractor_code_options(name: str | None) -> tuple[tuple[str, str], ...]:
    """A job's ``options`` entry for :func:`extractor_code_digest`: ``(("extractor_code", digest),)``, or ``()``."""
    code = extractor_code_digest(name)
    return (("extractor_code", code),) if code else ()


LEARNED_EXTRACTORS = {"learned": "learned_extractor", "learned_tokens": "learned_tokens_extractor"}
"""The extractor rows fitted per training run on its seen demos: name -> their folder in the run
(:class:`~vlapro_envs.policies.learned_extractor.LearnedExtractor`, the closed-set classifier;
:class:`~vlapro_envs.policies.token_extractor.TokenExtractor`, issue 38's mended one). Fitted by
:func:`vlapro_envs.experiments.evaluation.prepare_learned_extractors`."""


def load_learned_extractor(name: str, run: str | Path, embedder: Any) -> Any:
    """The run's fitted extractor of row ``name`` (one of :data:`LEARNED_EXTRACTORS`)."""
    from .engine import EngineError

    if name not in LEARNED_EXTRACTORS:
        raise EngineError(f"no extractor row {name!r}; the fitted ones are {list(LEARNED_EXTRACTORS)}")
    path = Path(run) / LEARNED_EXTRACTORS[name]
    if not path.is_dir():
        raise EngineError(f"no {name} extractor in {path}; fit it before evaluating "
                          "(vlapro_envs.experiments.evaluation.prepare_learned_extractors)")
    if name == "learned_tokens":
        from vlapro_envs.policies.token_extractor import TokenExtractor

        return TokenExtractor.load(path, embedder)
    from vlapro_envs.policies.learned_extractor import LearnedExtractor

    return LearnedExtractor.load(path, embedder)


class RunContext:
    """One training seed's models, loaded once per worker process and shared by its jobs."""

    def __init__(self, run: str, embedder: str, policy: str | None = None) -> None:
        """``policy``: another base-merged policy folder (relative: inside ``run``) to run instead of
        ``run/policy`` (job option ``policy``: a leave-one-task-out base, :mod:`.gate_fit`); the
        bank's residuals go on it."""
        from vlapro_envs.memory.bank import ProceduralMemoryBank
        from vlapro_envs.memory.fusion import attach
        from vlapro_envs.policies.base import InstructionEncoder, load_policy
        from vlapro_envs.policies.oracle_extractor import OracleExtractor

        from .embedders import resolve_embedder

        run_path = Path(run)
        self.run = run
        self.policy = load_policy(run_path / (policy or "policy")).eval()  # a relative folder is the run's
        self.bank = ProceduralMemoryBank.load(run_path / "bank", module=self.policy)
        self.handle = attach(self.policy, self.bank)
        self.embedder = resolve_embedder(embedder)
        self.encoder = InstructionEncoder(self.embedder)
        self.horizon = self.policy.config.horizon
        self.extractors: dict[str, Any] = {"oracle": OracleExtractor()}
        self._rankings: dict[tuple, list[str]] = {}
        self._without: dict[str, Any] = {}

    def extractor(self, name: str) -> Any:
        if name not in self.extractors and name in ZERO_SHOT_EXTRACTORS:  # no training: built from the embedder
            from vlapro_envs.policies.zero_shot_extractor import ZeroShotExtractor

            self.extractors[name] = ZeroShotExtractor(self.embedder, perception=ZERO_SHOT_EXTRACTORS[name])
        if name not in self.extractors:
            self.extractors[name] = load_learned_extractor(name, self.run, self.embedder)
        return self.extractors[name]

    def bank_without(self, task: str | None) -> Any:
        """The bank less ``task``'s memory (leave-one-task-out; memoised), or the whole bank for ``None``."""
        if task is None:
            return self.bank
        if task not in self._without:
            self._without[task] = self.bank.without([task])
        return self._without[task]

    def ranking(self, key: tuple[str, ...], exclude: str | None = None) -> list[str]:
        """The bank's tasks (less ``exclude``) ranked by eq. 4 for a query state key (action, shape, orientation, target)."""
        r = self._rankings.get((key, exclude))
        if r is None:
            from vlapro_envs.schema import ProceduralState

            bank = self.bank_without(exclude)
            res = bank.retrieve(ProceduralState("", *key), k=len(bank))
            r = self._rankings[(key, exclude)] = [m.task for m in res]
        return r


def load_run_context(job: Job, cache: dict) -> RunContext:
    if job.run is None:
        from .engine import EngineError

        raise EngineError(f"method {job.method.name} reads trained models: the job needs run=<model folder>")
    embedder = str(job.option("embedder", "minilm"))
    policy = job.option("policy")  # another base-merged policy for the run's bank (a leave-one-task-out base)
    key = ("run", job.run, embedder, policy)
    if key not in cache:
        cache[key] = RunContext(job.run, embedder, policy=policy)
    return cache[key]


def perceived_state_wrap(job: Job, cache: dict) -> Callable[[Any], Any] | None:
    """The job's ``perception`` option as a wrapper: the state's object and goal read from the env's
    RGB-D sensor by that backbone (``"default"``: the shipped one; else a checkpoint folder), so
    nothing downstream (policy, extractor, gate) sees the simulator's object or goal; ``None`` without it.
    The ``privileged`` option (``"keep"`` by default, ``"zero"`` for the pixel rows) is the wrapper's."""
    which = job.option("perception")
    if not which:
        return None
    key = ("perception", which)
    if key not in cache:
        from vlapro_envs.policies.perception import default_perception, load_perception

        cache[key] = default_perception() if which == "default" else load_perception(which)
    from vlapro_envs.wrappers.perceived_state import PerceivedStateWrapper

    privileged = str(job.option("privileged", "keep"))  # "zero" for runs trained on perceived demos (the pixel rows)
    return lambda env: PerceivedStateWrapper(env, cache[key], privileged=privileged)


def _make_env_fn(job: Job, cache: dict, wrap: Callable[[Any], Any] | None = None) -> Callable[[int], Any]:
    """Episode ``i``'s env: the worker's pooled suite env (:func:`.engine.pooled_env`), wrapped anew per job."""
    from vlapro_envs.catalog import get_task

    from .engine import pooled_env

    env_id = get_task(job.task).env_id

    perceive = perceived_state_wrap(job, cache)

    def make(i: int) -> Any:
        env = pooled_env(cache, env_id, i, max_steps=job.max_steps, sensor=perceive is not None, **dict(job.env_kwargs))
        env = env if perceive is None else perceive(env)
        return env if wrap is None else wrap(env)

    make.pooled = True  # the engine leaves pooled envs open for the next job
    return make


class PolicyController:
    """Plans every running episode's chunk in one batched forward, each under its own fused adapter."""

    def __init__(self, ctx: RunContext, job: Job) -> None:
        from vlapro_envs.catalog import get_task

        self.ctx = ctx
        self.kind = job.method.kind
        self.source = job.option("source") or _memory_of(get_task(job.task))
        self.exclude = job.option("exclude")
        self.H = ctx.horizon
        self.action_dim = ctx.policy.config.action_dim
        self.log = self.kind == "vlapro"

    def reset(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]]) -> None:
        n = len(infos)
        self.instructions = [str(info["instruction"]) for info in infos]
        self.chunks = np.zeros((n, self.H, self.action_dim))
        self.actions = np.zeros_like(self.chunks)
        self.t = 0
        self.queries: list[list[Any]] = [[] for _ in range(n)]

    def _weights_and_instruction(self, i: int, info: Mapping[str, Any]) -> tuple[dict[str, float], str]:
        if self.kind == "base":
            return {}, self.instructions[i]
        if self.kind == "source_lora":
            return {self.source: 1.0}, self.instructions[i]
        mem = info["memory"]
        if not mem["retrieved_this_step"]:
            raise RetrievalCadenceError(f"the memory wrapper did not retrieve at step {self.t}, a chunk boundary; its "
                                        "chunk_len must equal the policy's horizon H (retrieval once per chunk)")
        if self.kind == "reconditioned":
            if not mem["tasks"]:
                return {}, self.instructions[i]
            from vlapro_envs.catalog import get_task

            return {}, get_task(mem["tasks"][0]).instructions[0]
        # a gated chunk (the wrapper's gate judged retrieval unsure) runs the base: nothing is fused
        weights = {} if mem.get("gated") else {t: float(w) for t, w in zip(mem["tasks"], mem["weights"])}
        if self.log:
            q = mem["query_state"]
            key = (q["action"], q["entity_shape"], q["ee_orientation"], q["target_point"])
            ranking = self.ctx.ranking(key, self.exclude)
            rank = ranking.index(self.source) + 1 if self.source in ranking else None
            self.queries[i].append([list(key), list(mem["tasks"]), [round(w, 6) for w in mem["weights"]], rank,
                                    bool(mem.get("gated", False)), mem.get("gate_features"),
                                    [round(float(s), 6) for s in mem["scores"]]])
        return weights, self.instructions[i]

    def act(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        if self.t % self.H == 0:
            self.plan_chunks(np.flatnonzero(active), obs, infos)
        a = self.actions[:, self.t % self.H]
        self.t += 1
        return a

    def plan_chunks(self, idx: np.ndarray, obs: np.ndarray, infos: Sequence[Mapping[str, Any]]) -> None:
        """Plan the chunk of episodes ``idx`` (at a chunk boundary) in one batched forward, each under its fused adapter."""
        import torch

        if len(idx):
            plans = [self._weights_and_instruction(i, infos[i]) for i in idx]
            emb = self.ctx.encoder([p[1] for p in plans])
            weights = [p[0] for p in plans]
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32)[idx])
            with torch.no_grad():
                if all(w == weights[0] for w in weights):  # one set for the whole batch: the plain fused forward
                    if weights[0]:
                        self.ctx.handle.activate(weights[0])
                elif any(weights):
                    self.ctx.handle.activate_batch(weights)
                try:
                    out = self.ctx.policy(x, emb)
                finally:
                    self.ctx.handle.deactivate()
            self.chunks[idx] = out.numpy()
            self.actions[idx] = np.clip(self.chunks[idx], -1.0, 1.0)  # clipped once per chunk, not once per step

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]:
        return {"queries": self.queries[i]} if self.log else {}


def _memory_of(spec: Any) -> str:
    """The memory ``source_lora`` fuses: an unseen task's declared source, a seen task's own."""
    return spec.source_task or spec.name


def build_policy_method(job: Job, cache: dict) -> tuple[PolicyController, Callable[[int], Any]]:
    """``base``, ``vlapro``, ``source_lora`` and ``reconditioned`` on one run's models."""
    from vlapro_envs.catalog import get_task

    ctx = load_run_context(job, cache)
    spec = get_task(job.task)
    m = job.method
    memory = job.option("source") or _memory_of(spec)
    if m.kind == "source_lora" and memory not in ctx.bank:
        from .engine import EngineError

        raise EngineError(f"{job.task!r}: its memory {memory!r} is not in the bank of {job.run}; "
                          f"it holds {short(ctx.bank.tasks)}")
    wrap = None
    if m.kind in ("vlapro", "reconditioned"):
        from vlapro_envs.wrappers.memory import ProceduralMemoryWrapper

        ext_name = m.extractor if m.kind == "vlapro" else "oracle"
        k = min(m.k if m.kind == "vlapro" else 1, len(ctx.bank))
        base_ext = ctx.extractor(ext_name)
        gate = None
        if m.gate is not None:
            gate = _load_gate(ctx, m.gate)
        elif job.option("gate_features"):
            from vlapro_envs.policies.gate import RetrievalGate

            gate = RetrievalGate()  # always open: the wrapper reports what a gate would read, for fitting one
        bank = ctx.bank_without(job.option("exclude"))
        temperature = float(m.param("temperature", 1.0))  # eq. 6 (validated by Method: a number > 0)

        def wrap(env: Any) -> Any:
            kw = {} if gate is None else {"gate": gate}
            return ProceduralMemoryWrapper(env, bank, copy.copy(base_ext), None, k=k, chunk_len=ctx.horizon,
                                           temperature=temperature, **kw)

    return PolicyController(ctx, job), _make_env_fn(job, cache, wrap)


def _load_gate(ctx: RunContext, name: str) -> Any:
    """The frozen gate ``name`` saved beside the run's models (``<run>/gates/<name>.json``)."""
    from vlapro_envs.policies.gate import RetrievalGate

    from .engine import gate_path

    return RetrievalGate.load(gate_path(ctx.run, name))


class ExpertController:
    """One scripted expert per episode (experts keep per-episode state).

    Logs whether each episode's stage trace is well formed (``stage_trace_ok``: it starts at 0,
    moves by 0 or +1 a step, and sits on the last stage once successful), the annotation check
    the expert benchmark reports.
    """

    def __init__(self, task: str, policy: str, num_stages: int) -> None:
        self.task, self.policy, self.num_stages = task, policy, num_stages

    def _make(self) -> Any:
        from vlapro_envs.catalog import get_task
        from vlapro_envs.experts import MetaWorldExpert, make_expert

        if self.policy == "metaworld":
            spec = get_task(self.task)
            return MetaWorldExpert(spec.name, spec.metaworld_env)
        return make_expert(self.task)

    def reset(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]]) -> None:
        self.experts = [self._make() for _ in infos]
        self.stage = [int(info["stage"]) for info in infos]
        self.ok = [s == 0 for s in self.stage]

    def _trace(self, i: int, info: Mapping[str, Any]) -> None:
        new = int(info["stage"])
        if not 0 <= new - self.stage[i] <= 1:
            self.ok[i] = False
        self.stage[i] = new

    def act(self, obs: np.ndarray, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        out = np.zeros((len(self.experts), 4))
        for i in np.flatnonzero(active):
            self._trace(i, infos[i])
            out[i] = self.experts[i](obs[i])
        return out

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]:
        self._trace(i, info)
        if info.get("success") and self.stage[i] != self.num_stages - 1:
            self.ok[i] = False
        return {"stage_trace_ok": bool(self.ok[i])}


def build_expert_method(job: Job, cache: dict) -> tuple[ExpertController, Callable[[int], Any]]:
    """``expert``: the task's own scripted expert (or task ``params["of"]``'s); ``source_expert``: its declared source's.

    ``params`` ``policy="metaworld"`` runs Meta-World's stock scripted policy instead of ours.
    """
    from vlapro_envs.catalog import get_task

    from .engine import EngineError

    spec = get_task(job.task)
    who = (job.method.param("of") or spec.name) if job.method.kind == "expert" else (job.option("source") or spec.source_task)
    if who is None:
        raise EngineError(f"source_expert needs a task with a declared source; {job.task!r} has none")
    policy = job.method.param("policy", "suite")
    if policy not in ("suite", "metaworld"):
        raise EngineError(f"expert policy must be 'suite' or 'metaworld', got {short(policy)}")
    return ExpertController(get_task(who).name, policy, spec.num_stages), _make_env_fn(job, cache)


def short(v: Any) -> str:
    from vlapro_envs.errors import short_repr

    return short_repr(v)
