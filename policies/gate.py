"""A gate that runs the base policy when procedural retrieval is unsure (beyond VLA-Pro: its sec. 6 / appendix D future work).

VLA-Pro fuses the retrieved memories for every chunk, however weak the match; its limitations
(appendix D) name "less relevant memories" injected when extraction or retrieval is off. The
gate decides, per chunk and before any adapter is loaded, from three features of the retrieval:

* ``score``: the top-1 memory's eq. 4 score ``s_1``;
* ``margin``: ``s_1 - s_2`` (the second memory's score; 0 where ties are fused, ``s_1`` when the
  bank holds a single memory);
* ``action_agreement``: the top-1 memory's best-matching state has the query's action.

:class:`RetrievalGate` opens (the fused memory runs) iff ``score >= min_score`` and
``margin >= min_margin`` and, when ``require_action_agreement``, the actions agree; otherwise
the chunk runs the base. :func:`fit_gate` picks the thresholds on **seen tasks only**: each
sample is one chunk of a leave-one-task-out rollout (the task's own memory left out of the bank,
as an unseen task would find it) with its ``gain``, the episode's success with memories minus the
base's on the same seed. The thresholds maximise the summed gain of the chunks the gate opens;
a leave-one-task-out cross-validation over the tasks reports how that choice carries to a task
it never saw. The fitted gate is saved as JSON (:meth:`RetrievalGate.save`) and frozen: fit it,
save it, then evaluate unseen tasks with the loaded file.

Example:
    >>> gate = RetrievalGate(min_score=0.6, min_margin=0.05)
    >>> gate.opens(GateFeatures(score=0.85, margin=0.2, action_agreement=True))
    True
    >>> gate.opens(GateFeatures(score=0.85, margin=0.0, action_agreement=True))  # a tie: unsure
    False
    >>> RetrievalGate.from_dict(gate.to_dict()) == gate
    True
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from vlapro_envs.errors import VLAProError, short_repr

__all__ = [
    "GATE_FORMAT",
    "GateError",
    "GateFeatures",
    "GateSample",
    "RetrievalGate",
    "gate_features",
    "fit_gate",
    "MAX_CANDIDATES",
]

GATE_FORMAT = "vlapro-retrieval-gate/1"


class GateError(VLAProError, ValueError):
    """A gate argument, sample or file that cannot be used (the message says what and what is allowed)."""


def _number(name: str, value: Any, *, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise GateError(f"{name} must be a number, got {short_repr(value)}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise GateError(f"{name} must be a finite number{' or -inf' if allow_inf else ''}, got {short_repr(value)}")
    return v


@dataclass(frozen=True)
class GateFeatures:
    """What the gate reads from one chunk's retrieval (module docstring)."""

    score: float
    margin: float
    action_agreement: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "score", _number("score", self.score))
        object.__setattr__(self, "margin", _number("margin", self.margin))
        if not isinstance(self.action_agreement, bool):
            raise GateError(f"action_agreement must be a bool, got {short_repr(self.action_agreement)}")

    def to_dict(self) -> dict[str, Any]:
        return {"score": self.score, "margin": self.margin, "action_agreement": self.action_agreement}


def gate_features(query: Any, ranked: Sequence[Any]) -> GateFeatures:
    """:class:`GateFeatures` of a query state and its retrieval results, best first (at least one).

    ``ranked``: :class:`~vlapro_envs.memory.RetrievedMemory` items (``.score``, ``.state``), e.g.
    ``bank.retrieve(query, k=2)``.

    Example:
        >>> from types import SimpleNamespace as R
        >>> from vlapro_envs.memory import ProceduralState
        >>> q = ProceduralState("", "push", "cuboid", "vertical", "back")
        >>> gate_features(q, [R(score=0.85, state=q), R(score=0.7, state=q)])
        GateFeatures(score=0.85, margin=0.15000000000000002, action_agreement=True)
    """
    ranked = list(ranked)
    if not ranked:
        raise GateError("gate_features needs at least one retrieved memory")
    s1 = float(ranked[0].score)
    s2 = float(ranked[1].score) if len(ranked) > 1 else 0.0
    return GateFeatures(score=s1, margin=s1 - s2, action_agreement=ranked[0].state.action == query.action)


@dataclass(frozen=True)
class GateSample:
    """One seen-task chunk for :func:`fit_gate`: its features, its task, its gain (memory minus base success)."""

    task: str
    features: GateFeatures
    gain: float

    def __post_init__(self) -> None:
        if not isinstance(self.task, str) or not self.task:
            raise GateError(f"task must be a non-empty string, got {short_repr(self.task)}")
        if not isinstance(self.features, GateFeatures):
            raise GateError(f"features must be GateFeatures, got {short_repr(self.features)}")
        object.__setattr__(self, "gain", _number("gain", self.gain))


@dataclass(frozen=True)
class RetrievalGate:
    """Open (fuse the retrieved memories) iff the retrieval is sure enough; else run the base.

    Args:
        min_score: the top-1 eq. 4 score must reach it (``-inf``: no floor).
        min_margin: ``s_1 - s_2`` must reach it (``-inf``: no floor).
        require_action_agreement: the top-1 memory's matched state must have the query's action.
        fitted_on: the seen tasks whose chunks chose the thresholds (empty: set by hand).
        report: what :func:`fit_gate` measured (leave-one-task-out gains), kept with the gate.
    """

    min_score: float = -math.inf
    min_margin: float = -math.inf
    require_action_agreement: bool = False
    fitted_on: tuple[str, ...] = ()
    report: Mapping[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "min_score", _number("min_score", self.min_score, allow_inf=True))
        object.__setattr__(self, "min_margin", _number("min_margin", self.min_margin, allow_inf=True))
        if not isinstance(self.require_action_agreement, bool):
            raise GateError(f"require_action_agreement must be a bool, got {short_repr(self.require_action_agreement)}")
        if isinstance(self.fitted_on, str) or not all(isinstance(t, str) for t in self.fitted_on):
            raise GateError(f"fitted_on must be a list of task names, got {short_repr(self.fitted_on)}")
        object.__setattr__(self, "fitted_on", tuple(self.fitted_on))

    def opens(self, features: GateFeatures) -> bool:
        """True: fuse the memories for this chunk; False: run the base."""
        if not isinstance(features, GateFeatures):
            raise GateError(f"opens() takes GateFeatures, got {short_repr(features)}")
        return (features.score >= self.min_score and features.margin >= self.min_margin
                and (features.action_agreement or not self.require_action_agreement))

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        enc = lambda v: None if v == -math.inf else v  # noqa: E731  (JSON has no -inf)
        return {"format": GATE_FORMAT, "min_score": enc(self.min_score), "min_margin": enc(self.min_margin),
                "require_action_agreement": self.require_action_agreement, "fitted_on": list(self.fitted_on),
                "report": dict(self.report)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RetrievalGate":
        if not isinstance(data, Mapping) or data.get("format") != GATE_FORMAT:
            got = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise GateError(f"not a retrieval gate: format {short_repr(got)}, expected {GATE_FORMAT!r}")
        dec = lambda v: -math.inf if v is None else v  # noqa: E731
        try:
            return cls(min_score=dec(data["min_score"]), min_margin=dec(data["min_margin"]),
                       require_action_agreement=data["require_action_agreement"],
                       fitted_on=tuple(data.get("fitted_on", ())), report=dict(data.get("report", {})))
        except KeyError as exc:
            raise GateError(f"retrieval gate is missing key {exc.args[0]!r}") from None

    def save(self, path: str | Path) -> Path:
        """Write the gate as JSON, atomically (temp file + rename)."""
        from vlapro_envs.storage import atomic_write_text

        path = Path(path)
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "RetrievalGate":
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise GateError(f"{path}: no gate file here") from None
        except (OSError, ValueError) as exc:
            raise GateError(f"{path}: not readable JSON: {exc}") from None
        return cls.from_dict(data)


MAX_CANDIDATES = 64
"""Thresholds tried per feature: midpoints between its distinct values (of at most this many
quantiles), as a decision stump splits, so a threshold sits between the cases it separates."""


def _candidates(values) -> list[float]:
    import numpy as np

    u = np.unique(np.asarray(values, dtype=np.float64))
    if len(u) > MAX_CANDIDATES:
        u = np.unique(np.quantile(u, np.linspace(0, 1, MAX_CANDIDATES), method="lower"))
    return [-math.inf, *((u[1:] + u[:-1]) / 2).tolist()]


def _best(samples: Sequence[GateSample]) -> tuple[float, float, bool, float]:
    """Thresholds maximising the summed gain of opened chunks (ties: the most permissive gate)."""
    import numpy as np

    S = np.array([s.features.score for s in samples])
    M = np.array([s.features.margin for s in samples])
    A = np.array([s.features.action_agreement for s in samples])
    G = np.array([s.gain for s in samples])
    best = (-math.inf, -math.inf, False, float(G.sum()))  # always open
    for agree in (False, True):
        base = A if agree else np.ones_like(A)
        for ms in _candidates(S):
            open1 = base & (S >= ms)
            for mm in _candidates(M):
                total = float(G[open1 & (M >= mm)].sum())
                if total > best[3] + 1e-12:
                    best = (ms, mm, agree, total)
    return best


def fit_gate(samples: Iterable[GateSample], *, seen_tasks: Iterable[str]) -> RetrievalGate:
    """Fit the gate's thresholds on seen-task chunks, with a leave-one-task-out report (module docstring).

    ``seen_tasks``: the tasks allowed to inform the gate (the seen split); a sample of any other
    task raises :class:`GateError`, so an unseen task cannot leak into a gate evaluated on it.
    ``report``: ``loto_gain`` (summed gain on each held-out task under the gate fitted on the
    others), ``always_open_gain`` (the same without a gate), per-task detail and sample counts.

    Example:
        >>> F = GateFeatures
        >>> s = [GateSample("a", F(0.9, 0.2, True), 1.0), GateSample("a", F(0.5, 0.0, True), -1.0),
        ...      GateSample("b", F(0.8, 0.3, True), 1.0), GateSample("b", F(0.4, 0.0, False), -1.0)]
        >>> g = fit_gate(s, seen_tasks=["a", "b"])
        >>> g.opens(F(0.85, 0.25, True)), g.opens(F(0.45, 0.0, True)), g.report["loto_gain"]
        (True, False, 2.0)
    """
    samples = list(samples)
    if not samples:
        raise GateError("fit_gate needs at least one sample")
    if not all(isinstance(s, GateSample) for s in samples):
        raise GateError("samples must be GateSample objects")
    allowed = set(seen_tasks)
    stray = sorted({s.task for s in samples} - allowed)
    if stray:
        raise GateError(f"samples of {stray} are not seen tasks; the gate is fitted on seen tasks only "
                        f"(seen: {sorted(allowed)[:10]})")
    tasks = sorted({s.task for s in samples})
    per_task = {}
    loto = 0.0
    for t in tasks:
        rest = [s for s in samples if s.task != t]
        held = [s for s in samples if s.task == t]
        if rest:
            ms, mm, agree, _ = _best(rest)
            g = RetrievalGate(ms, mm, agree)
        else:
            g = RetrievalGate()
        gain = sum(s.gain for s in held if g.opens(s.features))
        per_task[t] = {"gain": gain, "always_open_gain": sum(s.gain for s in held), "chunks": len(held),
                       "opened": sum(g.opens(s.features) for s in held)}
        loto += gain
    ms, mm, agree, total = _best(samples)
    report = {"loto_gain": loto, "always_open_gain": sum(s.gain for s in samples), "fit_gain": total,
              "samples": len(samples), "tasks": per_task}
    return RetrievalGate(ms, mm, agree, fitted_on=tuple(tasks), report=report)
