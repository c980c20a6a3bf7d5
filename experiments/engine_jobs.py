"""What the rollout engine runs and what it gives back: typed jobs, method kinds, episode records.

A :class:`Job` is one unit of work (a :class:`Method` on one task, for one training seed's
models, over a tuple of episode seeds); an :class:`EpisodeRecord` is what one episode gave. Both
are plain values with a JSON form, so a worker process, a Ray node and a checkpoint file all
carry them as data. :mod:`vlapro_envs.experiments.engine` runs them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Protocol, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError, VLAProError, check_choice, check_int, check_number, check_seeds, short_repr

__all__ = [
    "EngineError",
    "Method",
    "EXTRACTORS",
    "Job",
    "EpisodeRecord",
    "Controller",
    "METHOD_KINDS",
    "DEFAULT_K",
    "register_method_kind",
    "records_to_json",
    "records_from_json",
    "records_by_job",
]


class EngineError(VLAProError, ValueError):
    """A job list, backend or checkpoint the engine cannot use (the message says which and why)."""


# -- what to run ---------------------------------------------------------------------------------

METHOD_KINDS: dict[str, str] = {
    # VLA-Pro table 1 (vlapro_envs.experiments.methods)
    "base": "vlapro_envs.experiments.methods:build_policy_method",
    "vlapro": "vlapro_envs.experiments.methods:build_policy_method",
    "source_lora": "vlapro_envs.experiments.methods:build_policy_method",
    "reconditioned": "vlapro_envs.experiments.methods:build_policy_method",
    # fitting the retrieval gate: per-chunk credit from branched continuations (vlapro_envs.experiments.gate_fit)
    "gate_credit": "vlapro_envs.experiments.gate_fit:build_credit_method",
    # scripted experts: the task's own (``expert``) or its declared source's (``source_expert``)
    "expert": "vlapro_envs.experiments.methods:build_expert_method",
    "source_expert": "vlapro_envs.experiments.methods:build_expert_method",
    # BehaviorVLA (vlapro_envs.experiments.behavior)
    "behaviorvla": "vlapro_envs.experiments.behavior:build_behavior_method",
    # a residual correction (SB3 PPO / SAC) on BehaviorVLA's prior, or the prior alone
    "residual": "vlapro_envs.experiments.behavior:build_residual_method",
    # a LeRobot PreTrainedPolicy (ACT, Diffusion...) saved in the job's run folder (experiments/lerobot_bridge)
    "lerobot": "vlapro_envs.experiments.lerobot_bridge.policy:build_lerobot_method",
}
"""Method kind -> ``"module:function"`` of its builder ``(job, cache) -> (Controller, make_env)``."""

def register_method_kind(kind: str, builder: str) -> None:
    """Add a method kind: ``builder`` is ``"module:function"``, importable in every worker."""
    if not isinstance(kind, str) or not kind.isidentifier():
        raise EngineError(f"a method kind is an identifier, got {short_repr(kind)}")
    if not isinstance(builder, str) or builder.count(":") != 1:
        raise EngineError(f"builder must be 'module:function', got {short_repr(builder)}")
    METHOD_KINDS[kind] = builder


EXTRACTORS = ("oracle", "learned", "learned_tokens", "zero_shot", "zero_shot_proprio")
"""The ``vlapro`` rows' extractors: the suite's ground truth (privileged), the classifier trained on seen
tasks (``learned``; ``learned_tokens``: issue 38's mended one, :mod:`vlapro_envs.policies.token_extractor`),
and the zero-shot one (:mod:`vlapro_envs.policies.zero_shot_extractor`) on the instruction and the
state (perceived under ``EvalConfig.perception``) or on the instruction and proprioception alone."""


@dataclass(frozen=True)
class Method:
    """One row of a results table, as a typed value.

    Args:
        kind: a key of :data:`METHOD_KINDS` (``base``, ``vlapro``, ``source_lora``,
            ``reconditioned``, ``expert``, ``source_expert``, ``behaviorvla``).
        extractor: ``vlapro`` only: the procedural-state extractor, one of :data:`EXTRACTORS`.
        k: ``vlapro`` only: memories fused per chunk (VLA-Pro eq. 6; the paper's best on
            RLBench is 2, on RoboTwin 1). One default for every caller: :data:`DEFAULT_K`.
        gate: ``vlapro`` only: a gate name that falls back to the base when retrieval is unsure
            (``None``: no gate).
        params: any further settings as ``((name, value), ...)`` (JSON scalars), e.g.
            BehaviorVLA's ``(("config", "full"), ("guidance", 1.0))``. ``vlapro`` reads
            ``temperature``: eq. 6's softmax temperature (a number > 0; absent: 1.0, the paper's).

    Example:
        >>> Method("vlapro", extractor="oracle", k=2).name
        'vlapro[oracle,k=2]'
        >>> Method("behaviorvla", params=(("config", "full"), ("guidance", 2.0))).name
        'behaviorvla[config=full,guidance=2.0]'
        >>> Method("vlapro", extractor="oracle", k=2, params=(("temperature", 0.05),)).name
        'vlapro[oracle,k=2,temperature=0.05]'
    """

    kind: str
    extractor: str | None = None
    k: int | None = None
    gate: str | None = None
    params: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        check_choice("Method.kind", self.kind, tuple(METHOD_KINDS), error=_MethodError)
        if self.kind == "vlapro":
            check_choice("Method.extractor", self.extractor, EXTRACTORS, error=_MethodError)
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
        if "temperature" in dict(params):
            if self.kind != "vlapro":
                raise _MethodError("Method.params['temperature']", dict(params)["temperature"],
                                   f"(eq. 6's softmax temperature) applies to kind 'vlapro' only, not {self.kind!r}")
            check_number("Method.params['temperature']", dict(params)["temperature"], low=0, low_open=True,
                         error=_MethodError)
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


def records_by_job(jobs: Sequence[Job], records: Sequence[EpisodeRecord]) -> list[list[EpisodeRecord]]:
    """``run_jobs``' flat list split back per job: each job's episodes, in its seed order.

    Example:
        >>> from vlapro_envs.experiments.engine import run_jobs
        >>> jobs = [Job(Method("expert"), "reach", seeds=(0, 1), max_steps=50), Job(Method("expert"), "reach", seeds=(2,), max_steps=50)]
        >>> [[r.seed for r in part] for part in records_by_job(jobs, run_jobs(jobs, progress=False))]
        [[0, 1], [2]]
    """
    want = sum(len(j.seeds) for j in jobs)
    if len(records) != want:
        raise EngineError(f"records_by_job: {len(records)} records for jobs of {want} episodes in all")
    out, i = [], 0
    for j in jobs:
        out.append(list(records[i:i + len(j.seeds)]))
        i += len(j.seeds)
    return out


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

