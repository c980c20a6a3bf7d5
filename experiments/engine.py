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
A worker that dies mid-job has its job re-run (Ray retries the task; the local backend rebuilds
its pool and resubmits what was unfinished), and every finished job is checkpointed as JSON
under ``checkpoint_dir`` with a fingerprint of what decides it, so an interrupted run resumes
on either backend.

What a method does is not the engine's business: a method *kind* names a builder (an import
path, so a worker process or a Ray node can resolve it) that returns the job's
:class:`Controller` and the function that makes each episode's env. The kinds of the project
are in :data:`METHOD_KINDS`; :func:`register_method_kind` adds one.

Example:
    >>> from vlapro_envs.experiments.engine import Job, Method, run_jobs
    >>> jobs = [Job(Method("expert"), "reach", seeds=(0, 1), max_steps=100)]
    >>> [(r.seed, r.success) for r in run_jobs(jobs, progress=False)]
    [(0, True), (1, True)]
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import signal
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Protocol, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError, VLAProError, check_choice, check_int, check_seeds, short_repr

__all__ = [
    "EngineError",
    "Method",
    "Job",
    "EpisodeRecord",
    "Controller",
    "METHOD_KINDS",
    "register_method_kind",
    "run_job",
    "run_jobs",
    "pooled_env",
    "LocalBackend",
    "RayBackend",
    "make_backend",
    "BACKENDS",
    "records_to_json",
    "records_from_json",
    "GATES_DIR",
    "gate_path",
]

CHECKPOINT_FORMAT = "vlapro-engine-checkpoint/1"
BACKENDS = ("local", "ray")
FAULT_ENV = "VLAPRO_ENGINE_KILL_ONCE"
"""Fault injection for the engine's own tests: ``<marker file>:<job key>:<step>``. The first
worker that reaches ``step`` of that job creates the marker and SIGKILLs itself; the re-run
finds the marker and goes on. Unset (the default), nothing happens."""


class EngineError(VLAProError, ValueError):
    """A job list, backend or checkpoint the engine cannot use (the message says which and why)."""


# -- what to run ---------------------------------------------------------------------------------

METHOD_KINDS: dict[str, str] = {
    # VLA-Pro table 1 (vlapro_envs.experiments.methods)
    "base": "vlapro_envs.experiments.methods:build_policy_method",
    "vlapro": "vlapro_envs.experiments.methods:build_policy_method",
    "source_lora": "vlapro_envs.experiments.methods:build_policy_method",
    "reconditioned": "vlapro_envs.experiments.methods:build_policy_method",
    # scripted experts: the task's own (``expert``) or its declared source's (``source_expert``)
    "expert": "vlapro_envs.experiments.methods:build_expert_method",
    "source_expert": "vlapro_envs.experiments.methods:build_expert_method",
    # BehaviorVLA (vlapro_envs.experiments.behavior)
    "behaviorvla": "vlapro_envs.experiments.behavior:build_behavior_method",
    # a residual correction (SB3 PPO / SAC) on BehaviorVLA's prior, or the prior alone
    "residual": "vlapro_envs.experiments.behavior:build_residual_method",
}
"""Method kind -> ``"module:function"`` of its builder ``(job, cache) -> (Controller, make_env)``."""

def register_method_kind(kind: str, builder: str) -> None:
    """Add a method kind: ``builder`` is ``"module:function"``, importable in every worker."""
    if not isinstance(kind, str) or not kind.isidentifier():
        raise EngineError(f"a method kind is an identifier, got {short_repr(kind)}")
    if not isinstance(builder, str) or builder.count(":") != 1:
        raise EngineError(f"builder must be 'module:function', got {short_repr(builder)}")
    METHOD_KINDS[kind] = builder


@dataclass(frozen=True)
class Method:
    """One row of a results table, as a typed value.

    Args:
        kind: a key of :data:`METHOD_KINDS` (``base``, ``vlapro``, ``source_lora``,
            ``reconditioned``, ``expert``, ``source_expert``, ``behaviorvla``).
        extractor: ``vlapro`` only: the procedural-state extractor, ``oracle`` or ``learned``.
        k: ``vlapro`` only: memories fused per chunk (VLA-Pro eq. 6; the paper's best on
            RLBench is 2, on RoboTwin 1). One default for every caller: :data:`DEFAULT_K`.
        gate: ``vlapro`` only: a gate name that falls back to the base when retrieval is unsure
            (``None``: no gate).
        params: any further settings as ``((name, value), ...)`` (JSON scalars), e.g.
            BehaviorVLA's ``(("config", "full"), ("guidance", 1.0))``.

    Example:
        >>> Method("vlapro", extractor="oracle", k=2).name
        'vlapro[oracle,k=2]'
        >>> Method("behaviorvla", params=(("config", "full"), ("guidance", 2.0))).name
        'behaviorvla[config=full,guidance=2.0]'
    """

    kind: str
    extractor: str | None = None
    k: int | None = None
    gate: str | None = None
    params: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check_choice("Method.kind", self.kind, tuple(METHOD_KINDS), error=_MethodError)
        if self.kind == "vlapro":
            check_choice("Method.extractor", self.extractor, ("oracle", "learned"), error=_MethodError)
            check_int("Method.k", self.k, low=1, high=64, error=_MethodError)
        else:
            for name in ("extractor", "k", "gate"):
                if getattr(self, name) is not None:
                    raise _MethodError(f"Method.{name}", getattr(self, name), f"applies to kind 'vlapro' only, not {self.kind!r}")
        if self.gate is not None and not isinstance(self.gate, str):
            raise _MethodError("Method.gate", self.gate, "must be None or a gate name")
        params = tuple((str(k), v) for k, v in (self.params.items() if isinstance(self.params, Mapping) else self.params))
        for k, v in params:
            if not isinstance(v, (str, int, float, bool, type(None))):
                raise _MethodError(f"Method.params[{k!r}]", v, "must be a JSON scalar (str, int, float, bool, None)")
        object.__setattr__(self, "params", params)

    @property
    def name(self) -> str:
        """The row label: ``base``, ``vlapro[oracle,k=2]``, ``vlapro[learned,k=1,gate=loo]``..."""
        parts = []
        if self.kind == "vlapro":
            parts += [str(self.extractor), f"k={self.k}"] + ([f"gate={self.gate}"] if self.gate else [])
        parts += [f"{k}={v}" for k, v in self.params]
        return self.kind + (f"[{','.join(parts)}]" if parts else "")

    def param(self, name: str, default: Any = None) -> Any:
        return dict(self.params).get(name, default)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "extractor": self.extractor, "k": self.k, "gate": self.gate,
                "params": [list(p) for p in self.params]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Method":
        return cls(d["kind"], d.get("extractor"), d.get("k"), d.get("gate"), tuple(tuple(p) for p in d.get("params", ())))

    def __str__(self) -> str:
        return self.name


DEFAULT_K = 2
"""The one default ``k`` (VLA-Pro's best on RLBench, fig. 8)."""


class _MethodError(ConfigError, EngineError):
    """A :class:`Method` or :class:`Job` field with a value the engine cannot use."""


@dataclass(frozen=True)
class Job:
    """One unit of work: ``method`` on ``task`` over ``seeds``, for one training seed's models.

    Args:
        method: the :class:`Method`.
        task: a catalog task name (``vlapro tasks``).
        seeds: episode seeds; episode ``i`` starts from ``reset(seed=seeds[i])``.
        train_seed: the training seed of the models in ``run`` (``None``: no trained model,
            e.g. a scripted expert).
        run: the folder of the trained models the method reads (``None`` if none).
        max_steps: episode limit (Meta-World: 500).
        env_kwargs: extra ``gym.make`` keyword arguments as ``((name, value), ...)``.
        options: settings for the method's builder that are not part of the row's identity,
            as ``((name, value), ...)`` (e.g. ``(("embedder", "minilm"),)``).
    """

    method: Method
    task: str
    seeds: tuple[int, ...]
    train_seed: int | None = None
    run: str | None = None
    max_steps: int = 500
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.method, Method):
            raise _MethodError("Job.method", self.method, "must be a Method")
        if not isinstance(self.task, str) or not self.task:
            raise _MethodError("Job.task", self.task, "must be a task name")
        object.__setattr__(self, "seeds", check_seeds("Job.seeds", self.seeds, error=_MethodError))
        if self.train_seed is not None:
            check_int("Job.train_seed", self.train_seed, low=0, error=_MethodError)
        check_int("Job.max_steps", self.max_steps, low=1, error=_MethodError)
        if self.run is not None:
            object.__setattr__(self, "run", str(self.run))
        for name in ("env_kwargs", "options"):
            v = getattr(self, name)
            kw = v.items() if isinstance(v, Mapping) else v
            object.__setattr__(self, name, tuple(sorted((str(k), x) for k, x in kw)))

    def option(self, name: str, default: Any = None) -> Any:
        return dict(self.options).get(name, default)

    @property
    def key(self) -> str:
        """A file-safe, stable name for this unit (method, task, training seed, a digest of the rest)."""
        digest = hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:10]
        m = "".join(c if c.isalnum() or c in "-_=." else "_" for c in self.method.name)
        seed = "expert" if self.train_seed is None else f"seed{self.train_seed}"
        return f"{seed}.{self.task}.{m}.{digest}"

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method.to_dict(), "task": self.task, "seeds": list(self.seeds),
                "train_seed": self.train_seed, "run": self.run, "max_steps": self.max_steps,
                "env_kwargs": [list(p) for p in self.env_kwargs], "options": [list(p) for p in self.options]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Job":
        return cls(Method.from_dict(d["method"]), d["task"], tuple(d["seeds"]), d.get("train_seed"), d.get("run"),
                   d.get("max_steps", 500), tuple(tuple(p) for p in d.get("env_kwargs", ())),
                   tuple(tuple(p) for p in d.get("options", ())))


@dataclass
class EpisodeRecord:
    """What one episode gave: who ran where, the outcome, and the method's own log (``extra``)."""

    method: str
    task: str
    train_seed: int | None
    seed: int
    success: bool = False
    steps: int = 0
    reward: float = 0.0
    first_success: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "task": self.task, "train_seed": self.train_seed, "seed": self.seed,
                "success": bool(self.success), "steps": int(self.steps), "reward": float(self.reward),
                "first_success": self.first_success, "extra": self.extra}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EpisodeRecord":
        return cls(str(d["method"]), str(d["task"]), d["train_seed"], int(d["seed"]), bool(d["success"]),
                   int(d["steps"]), float(d["reward"]), d.get("first_success"), dict(d.get("extra") or {}))


def records_to_json(records: Sequence[EpisodeRecord]) -> list[dict[str, Any]]:
    return [r.to_dict() for r in records]


def records_from_json(data: Iterable[Mapping[str, Any]]) -> list[EpisodeRecord]:
    return [EpisodeRecord.from_dict(d) for d in data]


class Controller(Protocol):
    """The batched policy of one job (what a method kind's builder returns).

    ``reset`` gets every episode's first observation (stacked) and info; ``act`` is called once
    per step with the current observations of *all* episodes, their latest infos and the mask of
    those still running, and returns one action per episode (rows of finished episodes are
    ignored). ``extra(i, info)`` is episode ``i``'s log for its record (JSON-ready), read at the
    end with the episode's last ``info``.
    """

    def reset(self, obs: Any, infos: Sequence[Mapping[str, Any]]) -> None: ...

    def act(self, obs: Any, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray: ...

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]: ...


# -- one job ---------------------------------------------------------------------------------------

_WORKER_CACHE: dict[Any, Any] = {}
"""Per-process cache the builders share (loaded models, embedders): one load per worker and run."""


POOLS_KEPT = 3
"""Env pools a worker keeps (one per env id and settings), least recently used closed first."""
POOL_COST_KEPT = 200
"""Most env cost a worker's pools hold: a state env costs 1 (about 40 MB), one that renders frames
:data:`PIXEL_ENV_COST` (its GL context and buffers: about 120 MB at 64x64). Three pools of 30 state envs
fit; of pixel envs two, so two workers stay within a 24 GB machine."""
PIXEL_ENV_COST = 3


def _env_cost(kwargs: Mapping[str, Any]) -> int:
    renders = "pixels" in str(kwargs.get("obs_mode", "state")) or kwargs.get("render_mode") is not None
    return PIXEL_ENV_COST if renders else 1


def pooled_env(cache: dict, env_id: str, i: int, *, max_steps: int, **kwargs: Any) -> Any:
    """Env ``i`` of this worker's pool for ``(env_id, max_steps, kwargs)``, made once and reused by later jobs.

    Making a suite env parses its MuJoCo model (a few hundred ms); stepping it costs about a
    millisecond, so a job of 30 episodes would spend as long building its envs as running them.
    Reuse is safe because ``reset(seed=s)`` fully determines an episode (the suite's seeding
    contract, checked by ``check_suite_env``), whatever the env ran before. The pool's envs are
    made with ``terminate_on_success=True``; the pools of the :data:`POOLS_KEPT` most recently
    used ``(env_id, ...)`` keys are kept (jobs come task by task), older ones closed, and fewer
    while the pools would hold more than :data:`POOL_COST_KEPT` (frame-rendering envs are heavy).
    """
    import gymnasium as gym

    key = ("env-pool", env_id, max_steps, tuple(sorted(kwargs.items())))
    order = cache.setdefault(("env-pool-order",), [])
    if key in order:
        order.remove(key)
    order.append(key)

    def cost() -> int:
        held = sum(len(cache.get(k, [])) * _env_cost(dict(k[3])) for k in order)
        return held + (_env_cost(kwargs) if len(cache.get(key, [])) <= i else 0)  # and the env about to be made

    while len(order) > POOLS_KEPT or (len(order) > 1 and cost() > POOL_COST_KEPT):
        for env in cache.pop(order.pop(0), []):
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
    if key != job.key or Path(marker).exists():
        return None
    return int(step)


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
                spec = os.environ[FAULT_ENV]
                Path(spec.rsplit(":", 2)[0]).write_text(job.key)
                os.kill(os.getpid(), signal.SIGKILL)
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


def _run_job_payload(job: dict[str, Any]) -> list[dict[str, Any]]:
    """Worker entry point: plain data in and out (a Ray task and a process pool both call it)."""
    _quiet_worker()
    return records_to_json(run_job(Job.from_dict(job)))


def _quiet_worker() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")


# -- backends --------------------------------------------------------------------------------------


class LocalBackend:
    """Jobs on local worker processes (``spawn``), ``workers`` at a time; ``workers=1`` runs in-process.

    A worker that dies (killed, out of memory) breaks the pool: the pool is rebuilt and the
    unfinished jobs resubmitted, each at most ``max_retries`` times.
    """

    name = "local"

    def __init__(self, workers: int | None = None, *, max_retries: int = 2) -> None:
        self.workers = check_int("workers", workers if workers is not None else (os.cpu_count() or 1), low=1,
                                 error=_MethodError)
        self.max_retries = check_int("max_retries", max_retries, low=0, error=_MethodError)

    def map(self, payloads: Sequence[dict[str, Any]]) -> Iterator[tuple[int, list[dict[str, Any]]]]:
        """Yield ``(index, records)`` as jobs finish (any order)."""
        if self.workers == 1:
            _quiet_worker()
            for i, p in enumerate(payloads):
                yield i, records_to_json(run_job(Job.from_dict(p)))
            return
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        todo = dict(enumerate(payloads))
        tries = {i: 0 for i in todo}
        while todo:
            pool = ProcessPoolExecutor(min(self.workers, len(todo)), mp_context=mp.get_context("spawn"))
            futures = {pool.submit(_run_job_payload, p): i for i, p in todo.items()}
            broken = False
            try:
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        i = futures[f]
                        try:
                            out = f.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        del todo[i]
                        yield i, out
                    if broken:
                        break
            finally:
                pool.shutdown(wait=not broken, cancel_futures=True)
            if broken:
                for i in todo:
                    tries[i] += 1
                    if tries[i] > self.max_retries:
                        raise EngineError(f"job {payloads[i]['task']} ({Method.from_dict(payloads[i]['method']).name}) "
                                          f"lost its worker {tries[i]} times; giving up")


class RayBackend:
    """Jobs as Ray tasks (one CPU each) on a Ray cluster: ``address=None`` starts a local one.

    Ray re-runs a task whose worker died (``max_retries``), so a killed node or worker costs
    only its job. ``num_cpus`` caps a local instance (default: all cores); with an ``address``
    the cluster's own resources apply. Needs the ``[ray]`` extra.
    """

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, max_retries: int = 3) -> None:
        try:
            import ray  # noqa: F401  (only: is it installed)
        except ImportError:
            raise EngineError("backend 'ray' needs Ray: pip install 'vlapro-envs[ray]'") from None
        self.address = address
        self.num_cpus = None if num_cpus is None else check_int("num_cpus", num_cpus, low=1, error=_MethodError)
        self.max_retries = check_int("max_retries", max_retries, low=0, error=_MethodError)

    def _init(self) -> None:
        import ray

        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "ignore_reinit_error": True, "log_to_driver": False}
            if self.address is not None:
                kw["address"] = self.address
            elif self.num_cpus is not None:
                kw["num_cpus"] = self.num_cpus
            ray.init(**kw)

    def map(self, payloads: Sequence[dict[str, Any]]) -> Iterator[tuple[int, list[dict[str, Any]]]]:
        import ray

        self._init()
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(_run_job_payload)
        refs = {remote.remote(p): i for i, p in enumerate(payloads)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    yield refs[ref], ray.get(ref)
                except ray.exceptions.RayError as exc:
                    raise EngineError(f"a Ray task failed for good: {short_repr(exc, 400)}") from exc


def make_backend(name: str = "local", *, workers: int | None = None, address: str | None = None) -> Any:
    """``local`` (``workers`` processes) or ``ray`` (``address``: a cluster; ``None``: a local instance)."""
    check_choice("backend", name, BACKENDS, error=_MethodError)
    if name == "local":
        if address is not None:
            raise _MethodError("address", address, "applies to backend 'ray' only")
        return LocalBackend(workers)
    return RayBackend(address, num_cpus=workers if address is None else None)


# -- checkpoints -----------------------------------------------------------------------------------


GATES_DIR = "gates"
"""Where a run folder keeps its fitted retrieval gates (``<run>/gates/<name>.json``)."""


def gate_path(run: str | Path, name: str) -> Path:
    """The file of gate ``name`` beside a run's models."""
    return Path(run) / GATES_DIR / f"{name}.json"


def _tree_digest(path: Path, skip: tuple[str, ...] = ()) -> str | None:
    """sha256 over a folder's files (relative path + content hash), hidden names and top-level
    folders ``skip`` left out; None if absent."""
    if not path.exists():
        return None
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(q for q in path.rglob("*") if q.is_file())
    for p in files:
        rel = p.relative_to(path) if p != path else Path(p.name)
        if any(part.startswith(".") for part in rel.parts) or (p != path and rel.parts[0] in skip):
            continue
        d = hashlib.sha256()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                d.update(block)
        h.update(f"{rel.as_posix()}\0{d.hexdigest()}\n".encode())
    return h.hexdigest()


class _Checkpoints:
    """One JSON file per finished job under ``folder``; a job's fingerprint decides reuse."""

    def __init__(self, folder: str | Path | None, fresh: bool) -> None:
        self.folder = None if folder is None else Path(folder)
        self.fresh = fresh
        self._digests: dict[str, str | None] = {}
        self.resumed = 0
        self.stale = 0

    def fingerprint(self, job: Job) -> dict[str, Any]:
        fp = {"format": CHECKPOINT_FORMAT, "job": job.to_dict()}
        if job.run is not None:
            if job.run not in self._digests:  # gates are fitted after some jobs ran: each gated job digests its own
                self._digests[job.run] = _tree_digest(Path(job.run), skip=(GATES_DIR,))
            fp["run_digest"] = self._digests[job.run]
            if job.method.gate is not None:
                fp["gate_digest"] = _tree_digest(gate_path(job.run, job.method.gate))
            fp["job"] = {**fp["job"], "run": None}  # the folder's content decides, not where it lies
        return fp

    def load(self, job: Job) -> list[EpisodeRecord] | None:
        if self.folder is None or self.fresh:
            return None
        p = self.folder / f"{job.key}.json"
        if not p.is_file():
            return None
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
            if d.get("fingerprint") != json.loads(json.dumps(self.fingerprint(job))):
                self.stale += 1
                return None
            recs = records_from_json(d["records"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            warnings.warn(f"engine: checkpoint {p.name} is unreadable ({type(exc).__name__}); re-running it",
                          RuntimeWarning, stacklevel=3)
            return None
        if [r.seed for r in recs] != list(job.seeds):
            return None
        self.resumed += 1
        return recs

    def save(self, job: Job, records: Sequence[EpisodeRecord], wall_s: float) -> None:
        if self.folder is None:
            return
        from vlapro_envs.storage import atomic_write_text, dumps_json

        self.folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.folder / f"{job.key}.json", dumps_json(
            {"fingerprint": self.fingerprint(job), "wall_s": wall_s, "records": records_to_json(records)}))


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
    ``run`` folder's files) still matches; ``fresh`` ignores them. ``stats``, if given, is filled
    with ``{"jobs", "resumed", "run", "stale", "wall_s", "backend"}``.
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
    ckpt = _Checkpoints(checkpoint_dir, fresh)
    out: list[list[EpisodeRecord] | None] = [ckpt.load(j) for j in jobs]
    todo = [i for i, r in enumerate(out) if r is None]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(len(j.seeds) for j in jobs), desc=desc, unit="ep")
        bar.update(sum(len(jobs[i].seeds) for i, r in enumerate(out) if r is not None))
    t0 = time.perf_counter()
    try:
        for local_i, recs in backend.map([jobs[i].to_dict() for i in todo]):
            i = todo[local_i]
            out[i] = records_from_json(recs)
            ckpt.save(jobs[i], out[i], time.perf_counter() - t0)
            if bar is not None:
                bar.update(len(jobs[i].seeds))
    finally:
        if bar is not None:
            bar.close()
    if stats is not None:
        stats.update(jobs=len(jobs), resumed=ckpt.resumed, run=len(todo), wall_s=time.perf_counter() - t0,
                     stale=ckpt.stale, backend=getattr(backend, "name", type(backend).__name__))
    return [r for recs in out for r in recs]  # type: ignore[union-attr]
