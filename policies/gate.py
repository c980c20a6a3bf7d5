"""A gate that runs the base policy when procedural retrieval is unsure (beyond VLA-Pro: its sec. 6 / appendix D future work).

VLA-Pro fuses the retrieved memories for every chunk, however weak the match; its limitations
(appendix D) name "less relevant memories" injected when extraction or retrieval is off. The
gate decides, per chunk and before any adapter is loaded, from three features of the retrieval:

* ``score``: the top-1 memory's eq. 4 score ``s_1``;
* ``margin``: ``s_1 - s_2`` (the second memory's score; 0 where ties are fused, ``s_1`` when the
  bank holds a single memory);
* ``action_agreement``: the top-1 memory's best-matching state has the query's action.

:class:`RetrievalGate` opens (the fused memory runs) iff it is not ``closed`` and ``score >=
min_score`` and ``margin >= min_margin`` and, when ``require_action_agreement``, the actions
agree; otherwise the chunk runs the base. :func:`fit_gate` picks the gate on **seen tasks only**
from :class:`GateSample` chunks, each with its own ``gain``: the chunk's credit, what running the
memories on that chunk changed (:mod:`vlapro_envs.experiments.gate_fit` measures it by rerunning
the episode from the chunk's saved state with and without the memory; with a stretch ``m > 1``, the
memory on for ``m`` chunks from that one). The search
(:func:`best_gate`) maximises the summed credit of the chunks the gate opens, over "always
closed", "always open" and every threshold pair; each threshold is a midpoint between two
observed values at least ``min_gap`` apart (:func:`threshold_candidates`), so it never sits in
float noise around a sample (an exact match's score is 1 +- 1e-7 in float32); equal credit goes
to the gate that opens fewer chunks, then to the one with fewer conditions, so a gate that gains
nothing is "always closed". A leave-one-task-out cross-validation over the tasks reports how the
choice carries to a task it never saw. The fitted gate is saved as JSON (:meth:`RetrievalGate.save`,
format :data:`GATE_FORMAT`; files of the first format load too) and frozen: fit it, save it, then
evaluate unseen tasks with the loaded file.

Example:
    >>> gate = RetrievalGate(min_score=0.6, min_margin=0.05)
    >>> gate.opens(GateFeatures(score=0.85, margin=0.2, action_agreement=True))
    True
    >>> gate.opens(GateFeatures(score=0.85, margin=0.0, action_agreement=True))  # a tie: unsure
    False
    >>> RetrievalGate(closed=True).opens(GateFeatures(score=1.0, margin=1.0, action_agreement=True))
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
    "GATE_FORMATS_READ",
    "GateError",
    "GateFeatures",
    "GateSample",
    "RetrievalGate",
    "gate_features",
    "fit_gate",
    "best_gate",
    "threshold_candidates",
    "MAX_CANDIDATES",
    "MIN_GAP",
]

GATE_FORMAT = "vlapro-retrieval-gate/2"
"""The saved gate's format: format 1 plus ``closed`` (a gate that never opens)."""
GATE_FORMATS_READ = ("vlapro-retrieval-gate/1", GATE_FORMAT)
"""Formats :meth:`RetrievalGate.from_dict` reads (a format-1 file is a gate that is not ``closed``)."""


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
    """One seen-task chunk for :func:`fit_gate`: its features, its task and its ``gain``.

    ``gain``: the chunk's own credit, what fusing the memories on this chunk changed against the
    base on it (:mod:`vlapro_envs.experiments.gate_fit`: success of the continuation from the
    chunk's saved state with the memory on for the chunk, or for its ``stretch`` of chunks from it,
    then the base, minus with the base throughout). The search
    weighs each chunk by it, so a chunk counts once, however long its episode.
    """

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
        closed: never open (every chunk runs the base): what :func:`fit_gate` chooses when no
            opening gains; the thresholds are then ``-inf`` and unused.
        fitted_on: the seen tasks whose chunks chose the gate (empty: set by hand).
        report: what :func:`fit_gate` measured (leave-one-task-out gains) and how it was fitted,
            kept with the gate.
    """

    min_score: float = -math.inf
    min_margin: float = -math.inf
    require_action_agreement: bool = False
    fitted_on: tuple[str, ...] = ()
    report: Mapping[str, Any] = field(default_factory=dict, compare=False, hash=False)
    closed: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "min_score", _number("min_score", self.min_score, allow_inf=True))
        object.__setattr__(self, "min_margin", _number("min_margin", self.min_margin, allow_inf=True))
        for name in ("require_action_agreement", "closed"):
            if not isinstance(getattr(self, name), bool):
                raise GateError(f"{name} must be a bool, got {short_repr(getattr(self, name))}")
        if isinstance(self.fitted_on, str) or not all(isinstance(t, str) for t in self.fitted_on):
            raise GateError(f"fitted_on must be a list of task names, got {short_repr(self.fitted_on)}")
        object.__setattr__(self, "fitted_on", tuple(self.fitted_on))

    def opens(self, features: GateFeatures) -> bool:
        """True: fuse the memories for this chunk; False: run the base."""
        if not isinstance(features, GateFeatures):
            raise GateError(f"opens() takes GateFeatures, got {short_repr(features)}")
        return (not self.closed and features.score >= self.min_score and features.margin >= self.min_margin
                and (features.action_agreement or not self.require_action_agreement))

    def describe(self) -> str:
        """The rule in words, e.g. ``"open iff margin >= 0.0455"`` or ``"always closed"``."""
        if self.closed:
            return "always closed"
        parts = ([f"score >= {self.min_score:.4g}"] if self.min_score > -math.inf else []) + (
            [f"margin >= {self.min_margin:.4g}"] if self.min_margin > -math.inf else []) + (
            ["actions agree"] if self.require_action_agreement else [])
        return "open iff " + " and ".join(parts) if parts else "always open"

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        enc = lambda v: None if v == -math.inf else v  # noqa: E731  (JSON has no -inf)
        return {"format": GATE_FORMAT, "min_score": enc(self.min_score), "min_margin": enc(self.min_margin),
                "require_action_agreement": self.require_action_agreement, "closed": self.closed,
                "fitted_on": list(self.fitted_on), "report": dict(self.report)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RetrievalGate":
        """A gate from :meth:`to_dict`'s form, of any format in :data:`GATE_FORMATS_READ`."""
        if not isinstance(data, Mapping) or data.get("format") not in GATE_FORMATS_READ:
            got = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise GateError(f"not a retrieval gate: format {short_repr(got)}, expected one of {list(GATE_FORMATS_READ)}")
        dec = lambda v: -math.inf if v is None else v  # noqa: E731
        try:
            return cls(min_score=dec(data["min_score"]), min_margin=dec(data["min_margin"]),
                       require_action_agreement=data["require_action_agreement"],
                       fitted_on=tuple(data.get("fitted_on", ())), report=dict(data.get("report", {})),
                       closed=data["closed"] if data["format"] == GATE_FORMAT else False)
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
"""Thresholds tried per feature (beside "no floor"): at most this many of :func:`threshold_candidates`'
midpoints, evenly spread over them."""
MIN_GAP = 1e-3
"""Default least distance between two feature values for a threshold to go between them (eq. 4 score
units): far above float32 noise around a score (~1e-7), below the smallest eq. 4 margin the paper
track's pairs need (0.002 under MiniLM)."""


def threshold_candidates(values: Iterable[float], min_gap: float = MIN_GAP) -> list[float]:
    """Thresholds on one feature: midpoints between neighbouring observed values at least ``min_gap`` apart.

    The sorted values are cut into runs where each value is within ``min_gap`` of the next; a
    threshold goes only between two runs, halfway across the gap, so it is at least
    ``min_gap / 2`` from every sample and a gate never separates values that differ by float
    noise. At most :data:`MAX_CANDIDATES` are kept, evenly spread over the list.

    Example:
        >>> [round(t, 6) for t in threshold_candidates([0.2, 0.2000001, 0.5, 0.9999999, 1.0, 1.0000001])]
        [0.35, 0.75]
    """
    import numpy as np

    gap = _number("min_gap", min_gap)
    if gap <= 0:
        raise GateError(f"min_gap must be > 0, got {short_repr(min_gap)}")
    u = np.unique(np.asarray(list(values), dtype=np.float64))
    if len(u) < 2:
        return []
    cut = np.flatnonzero(np.diff(u) >= gap)
    mids = ((u[cut] + u[cut + 1]) / 2).tolist()
    if len(mids) > MAX_CANDIDATES:
        mids = [mids[i] for i in np.unique(np.linspace(0, len(mids) - 1, MAX_CANDIDATES).round().astype(int))]
    return mids


def best_gate(samples: Sequence[GateSample], min_gap: float = MIN_GAP) -> tuple[RetrievalGate, float]:
    """The gate that maximises the summed ``gain`` of the chunks it opens, and that sum.

    Candidates: "always closed" (sum 0), "always open", and every (action agreement required or
    not, score floor, margin floor) with floors from :func:`threshold_candidates` or none. Sums
    within ``1e-9`` of the best (relative to the summed absolute gain) tie, and a tie goes to the
    gate that opens fewer of the samples, then to the one with fewer conditions: opening on chunks
    whose credit sums to nothing is not a gain, so "always closed" wins unless an opening gains.
    """
    import numpy as np

    S = np.array([s.features.score for s in samples])
    M = np.array([s.features.margin for s in samples])
    A = np.array([s.features.action_agreement for s in samples], dtype=bool)
    G = np.array([s.gain for s in samples], dtype=np.float64)
    tol = 1e-9 * max(1.0, float(np.abs(G).sum()))
    mm_all = np.array([-math.inf, *threshold_candidates(M, min_gap)])
    open_m = M[None, :] >= mm_all[:, None]  # (margin floors, samples)
    best_key = (0.0, 0, 0)  # always closed: no gain, no chunk opened, no condition
    best = RetrievalGate(closed=True)
    for agree in (False, True):
        for ms in [-math.inf, *threshold_candidates(S, min_gap)]:
            open_s = (S >= ms) & (A | (not agree))
            opened = open_m & open_s[None, :]
            totals = opened.astype(np.float64) @ G
            counts = opened.sum(1)
            for j in range(len(mm_all)):
                conditions = int(agree) + int(ms > -math.inf) + int(mm_all[j] > -math.inf)
                key = (float(totals[j]), int(counts[j]), conditions)
                if (key[0] > best_key[0] + tol or (abs(key[0] - best_key[0]) <= tol
                                                   and (key[1], key[2]) < (best_key[1], best_key[2]))):
                    best_key = key
                    best = RetrievalGate(float(ms), float(mm_all[j]), agree)
    return best, best_key[0]


def fit_gate(samples: Iterable[GateSample], *, seen_tasks: Iterable[str], min_gap: float = MIN_GAP,
             fit: Mapping[str, Any] | None = None) -> RetrievalGate:
    """Fit the gate on seen-task chunks (:func:`best_gate`), with a leave-one-task-out report (module docstring).

    ``seen_tasks``: the tasks allowed to inform the gate (the seen split); a sample of any other
    task raises :class:`GateError`, so an unseen task cannot leak into a gate evaluated on it.
    ``fit``: how the samples were made (kept as ``report["fit"]``). ``report``: ``loto_gain``
    (summed gain on each held-out task under the gate fitted on the others), ``always_open_gain``
    (the same without a gate), ``fit_gain``, ``rule`` (:meth:`RetrievalGate.describe`), per-task
    detail, sample counts and ``min_gap``.

    Example:
        >>> F = GateFeatures
        >>> s = [GateSample("a", F(0.9, 0.2, True), 1.0), GateSample("a", F(0.5, 0.0, True), -1.0),
        ...      GateSample("b", F(0.8, 0.3, True), 1.0), GateSample("b", F(0.4, 0.0, False), -1.0)]
        >>> g = fit_gate(s, seen_tasks=["a", "b"])
        >>> g.opens(F(0.85, 0.25, True)), g.opens(F(0.45, 0.0, True)), g.report["loto_gain"]
        (True, False, 2.0)
        >>> fit_gate([GateSample("a", F(0.9, 0.2, True), -1.0)], seen_tasks=["a"]).describe()
        'always closed'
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
        g = best_gate(rest, min_gap)[0] if rest else RetrievalGate(closed=True)
        gain = sum((s.gain for s in held if g.opens(s.features)), 0.0)
        per_task[t] = {"gain": gain, "always_open_gain": sum((s.gain for s in held), 0.0), "chunks": len(held),
                       "opened": sum(g.opens(s.features) for s in held), "rule": g.describe()}
        loto += gain
    gate, total = best_gate(samples, min_gap)
    report = {"loto_gain": loto, "always_open_gain": sum(s.gain for s in samples), "fit_gain": total,
              "samples": len(samples), "opened": sum(gate.opens(s.features) for s in samples),
              "rule": gate.describe(), "min_gap": float(min_gap), "tasks": per_task, "fit": dict(fit or {})}
    return RetrievalGate(gate.min_score, gate.min_margin, gate.require_action_agreement, fitted_on=tuple(tasks),
                         report=report, closed=gate.closed)
