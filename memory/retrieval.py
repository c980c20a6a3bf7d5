"""Action-aware procedural matching, task-wise max, top-k and softmax fusion weights (VLA-Pro 3.2-3.3).

Two exact paths return the same top-k:

* ``"exact"``: VLA-Pro eq. 5 evaluated for every stored state, vectorised: per query the cosine of
  the query's field vector with each allowed value of that field is computed once (a few dozen
  dot products, every value's text pre-encoded and cached), then gathered per state by its
  integer codes and summed with the action-aware weights; eq. 4's per-task max is a segment max
  (``np.maximum.reduceat``) over states stored sorted by task. O(states).
* ``"index"``: an inner-product index. Because the vectors are unit length and the weights
  depend only on the query's action, the eq. 5 score of a state is one inner product
  ``<concat_f(w_f E(q_f)), concat_f(E(z_f))>``. Every ``E(z_f)`` is one of the few cached vectors
  of that field's allowed values, so the inner product factorises: one query scores all
  possible states at once (a broadcast sum of four value-cosine vectors, 3,564 entries for the
  current schema), and the index keeps only the distinct (task, state) pairs, sorted by task,
  for a gather and a segment max. O(distinct pairs): a bank of 1M states costs what its
  distinct pairs cost. It returns the same scores as the exact path, bit for bit.

Weight rows (eq. 5): :func:`vlapro_envs.schema.eq5_weights` turns appendix A.2's table into the rows,
each divided by its sum by default (:attr:`RetrievalConfig.weight_rows` ``"normalized"``: every row
sums to 1, the default row 0.35 / 0.15 x 3 becomes 0.4375 / 0.1875 x 3), or as printed
(``"literal"``, the ablation; the default row then sums to 0.8). A bank saved before the choice
existed recorded literal rows and loads with them (:meth:`RetrievalConfig.from_dict`).

Fusion temperature: eq. 6 is a plain softmax (``temperature=1``). Scores are weighted sums of
cosines with weights summing to 1, so they lie in [-1, 1]; at T=1 the weights of k memories
differ by at most a factor e^2 and, for typical score gaps of 0.05-0.2, are close to uniform
(k=2, gap 0.1: 0.525 / 0.475; MiniLM field cosines cluster in 0.87-1.0, so top-2 gaps are often
0.01-0.04: 0.503-0.51 / 0.49-0.497). Lower T sharpens: alpha_j ∝ exp(s_j / T), T -> 0 is argmax (the
``temperature`` ablation row of table 1, :data:`vlapro_envs.experiments.eval_config.ABLATION_TEMPERATURE`).

Exact ties (the paper has no rule for them): with field-text embeddings, two memories whose
best states carry the same four values score the same, and so can two different states (an
exact-match embedder makes that common). Which memories are retrieved must not depend on the
order the bank was filled in. :attr:`RetrievalConfig.ties` picks the rule, both independent of
insertion order:

* ``"fuse"`` (default): every memory tied with the k-th score (within :data:`TIE_TOL`) joins the
  retrieved set, and eq. 6 fuses them all (tied scores get equal weights). Ties are evidence
  that the query cannot tell these memories apart, so none is preferred; the set may then hold
  more than k memories.
* ``"name"``: exactly k, ties broken by task name (alphabetical), a fixed arbitrary order (the
  ablation of ``"fuse"``; names carry no procedural meaning).

Results are ordered by score (best first), then task name.

Soft queries (ours): an extractor that gives a distribution over each field's values instead of one
value returns a :class:`SoftProceduralState` (the argmax state plus, per field, the probabilities of
SCHEMA's values). Its score is eq. 5's *expected* value when the query's fields are drawn
independently from those distributions: ``E[Sim] = sum_a p_a(a) [w_a(a) cos(E(a), E(z_a)) +
sum_{f != a} w_f(a) sum_v p_f(v) cos(E(v), E(z_f))]``. Eq. 5 is linear in each field's cosine and
the weights depend on the action alone, so the expectation is again one vector per field over its
values (:func:`expected_value_cosines`), and both paths (exact and index), eq. 4's per-task max
(:func:`task_scores`) and eq. 6 are unchanged. A one-hot distribution gives the hard query's scores.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from types import MappingProxyType
from typing import Mapping, Sequence

import numpy as np

from .errors import EmptyBankError, RetrievalConfigError, RetrievalError
from vlapro_envs.errors import check_choice, check_number
from vlapro_envs.schema import (
    PAPER_ACTION_WEIGHTS,
    PAPER_DEFAULT_WEIGHTS,
    SCHEMA,
    SCORED_FIELDS,
    WEIGHT_ROWS,
    ProceduralState,
    ProceduralStateError,
    eq5_weights,
)

__all__ = [
    "RetrievalConfig",
    "RetrievedMemory",
    "ProceduralIndex",
    "SoftProceduralState",
    "expected_value_cosines",
    "action_weights",
    "procedural_similarity",
    "task_scores",
    "top_k",
    "top_k_ties",
    "fusion_weights",
    "TIE_RULES",
    "TIE_TOL",
    "WEIGHT_ROWS",
]

TIE_RULES = ("fuse", "name")
"""How exact ties at the k-th score are resolved (module docstring)."""

TIE_TOL = 1e-12
"""Scores closer than this are a tie (scores are sums of four products in [-1, 1])."""

_PAPER_ACTION_WEIGHTS = dict(PAPER_ACTION_WEIGHTS)  # appendix A.2's table, kept in the schema module


@dataclass(frozen=True)
class RetrievalConfig:
    """Retrieval settings, paper defaults (VLA-Pro sec. 3.2.2, 4, appendix A.2).

    Args:
        k: memories retrieved (paper: 1 on RoboTwin, 2 on RLBench, the best of its k ablation).
        temperature: softmax temperature of eq. 6; 1.0 is the paper's plain softmax.
        min_score: candidates scoring below it are dropped; if none is left, retrieval returns
            ``[]`` (the caller falls back to the base model). ``None``: no floor.
        default_weights: ``(w_a, w_o, w_e, w_p)`` for actions without a row in ``action_weights``
            (default: appendix A.2's "Default" row as printed, 0.35 / 0.15 / 0.15 / 0.15).
        action_weights: per action ``(w_a, w_o, w_e, w_p)``; defaults emphasise ``o`` for pick,
            ``p`` for place, ``e`` for push at 0.35 (the paper), action 0.35, others 0.15 (ours).
            Both hold the table as given; ``weight_rows`` says how a row becomes eq. 5's weights.
        index_min_states: ``method="auto"`` uses the index path from this many stored states.
        ties: ``"fuse"`` (default) fuses every memory tied with the k-th score; ``"name"`` keeps
            exactly k, ties broken by task name. Neither depends on the bank's insertion order
            (module docstring).
        weight_rows: ``"normalized"`` (default): each row divided by its sum, so every row of
            eq. 5 sums to 1 (the default row becomes 0.4375 / 0.1875 x 3); ``"literal"``: the rows
            as given (the ablation; the paper's default row sums to 0.8, so for actions without
            an emphasis scores lie in [-0.8, 0.8]). :func:`vlapro_envs.schema.eq5_weights`. Top-k
            order for a query never changes; softmax sharpness and the scale of ``min_score`` do.
            A config saved before this field existed loads as ``"literal"`` (what it used).

    Example:
        >>> RetrievalConfig().weights_for("pick"), RetrievalConfig().weights_for("press")
        ((0.35, 0.35, 0.15, 0.15), (0.4375, 0.1875, 0.1875, 0.1875))
        >>> RetrievalConfig(weight_rows="literal").weights_for("press")
        (0.35, 0.15, 0.15, 0.15)
        >>> RetrievalConfig(k=0)
        Traceback (most recent call last):
        ...
        vlapro_envs.memory.errors.RetrievalError: k must be an int >= 1, got 0
    """

    k: int = 2
    temperature: float = 1.0
    min_score: float | None = None
    default_weights: tuple[float, float, float, float] = PAPER_DEFAULT_WEIGHTS
    action_weights: Mapping[str, tuple[float, float, float, float]] = field(
        default_factory=lambda: dict(_PAPER_ACTION_WEIGHTS), hash=False
    )
    index_min_states: int = 4096
    weight_rows: str = "normalized"
    ties: str = "fuse"

    def __post_init__(self) -> None:
        check_k(self.k)
        check_temperature("RetrievalConfig.temperature", self.temperature)
        if self.min_score is not None and not _finite(self.min_score):
            raise RetrievalError(f"min_score must be a finite number or None, got {self.min_score!r}")
        object.__setattr__(self, "default_weights", _check_weights("default_weights", self.default_weights))
        if not isinstance(self.action_weights, Mapping):
            raise RetrievalError(f"action_weights must be a mapping, got {self.action_weights!r}")
        rows = {}
        for action, w in self.action_weights.items():
            if action not in SCHEMA["action"]:
                raise RetrievalError(
                    f"action_weights has unknown action {action!r}; allowed: {list(SCHEMA['action'])}"
                )
            rows[action] = _check_weights(f"action_weights[{action!r}]", w)
        object.__setattr__(self, "action_weights", MappingProxyType(rows))
        if not isinstance(self.index_min_states, int) or self.index_min_states < 0:
            raise RetrievalError(f"index_min_states must be an int >= 0, got {self.index_min_states!r}")
        check_choice("RetrievalConfig.weight_rows", self.weight_rows, WEIGHT_ROWS, error=RetrievalConfigError)
        if self.ties not in TIE_RULES:
            raise RetrievalError(f"ties must be one of {list(TIE_RULES)}, got {self.ties!r}")

    def weights_for(self, action: str) -> tuple[float, float, float, float]:
        return action_weights(action, self)

    def to_dict(self) -> dict:
        return {
            "k": self.k,
            "temperature": self.temperature,
            "min_score": self.min_score,
            "default_weights": list(self.default_weights),
            "action_weights": {a: list(w) for a, w in self.action_weights.items()},
            "index_min_states": self.index_min_states,
            "weight_rows": self.weight_rows,
            "ties": self.ties,
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> "RetrievalConfig":
        """The config of :meth:`to_dict`; a saved config keeps the weight rows it was saved with.

        Before ``weight_rows`` existed a config held ``normalize_weights`` (a bool, default
        false) or nothing: it loads as ``"normalized"`` for true and ``"literal"`` otherwise, so
        a bank or run saved then retrieves with the rows it was built and evaluated with.
        """
        try:
            return cls(
                k=data["k"],
                temperature=data["temperature"],
                min_score=data["min_score"],
                default_weights=tuple(data["default_weights"]),
                action_weights={a: tuple(w) for a, w in data["action_weights"].items()},
                index_min_states=data["index_min_states"],
                weight_rows=data["weight_rows"] if "weight_rows" in data else _legacy_rows(data),
                ties=data.get("ties", "fuse"),
            )
        except (KeyError, TypeError, AttributeError) as exc:
            raise RetrievalError(f"bad retrieval config {data!r}: {exc!r}") from None


def _legacy_rows(data: Mapping) -> str:
    """The ``weight_rows`` of a config saved before the field: its ``normalize_weights`` (absent: false)."""
    flag = data.get("normalize_weights", False)
    if not isinstance(flag, bool):
        raise RetrievalConfigError("RetrievalConfig.normalize_weights", flag, "(a saved config's) must be True or False")
    return "normalized" if flag else "literal"


def check_temperature(field: str, value) -> float:
    """Eq. 6's softmax temperature: a finite number > 0 (1.0 is the paper's plain softmax)."""
    return check_number(field, value, low=0, low_open=True, error=RetrievalConfigError)


def _finite(x) -> bool:
    return isinstance(x, (int, float, np.floating, np.integer)) and not isinstance(x, bool) and math.isfinite(x)


def _check_weights(name: str, w) -> tuple[float, float, float, float]:
    try:
        vals = tuple(float(v) for v in w)
    except (TypeError, ValueError):
        raise RetrievalError(f"{name} must be 4 numbers (w_a, w_o, w_e, w_p), got {w!r}") from None
    if len(vals) != 4 or not all(math.isfinite(v) and v >= 0 for v in vals) or sum(vals) <= 0:
        raise RetrievalError(f"{name} must be 4 finite numbers >= 0, not all 0, got {w!r}")
    return vals  # type: ignore[return-value]


def check_k(k, n_tasks: int | None = None) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise RetrievalError(f"k must be an int >= 1, got {k!r}")
    if n_tasks is not None and k > n_tasks:
        raise RetrievalError(f"k={k} is larger than the bank, which holds {n_tasks} tasks")
    return int(k)


def action_weights(action: str, config: RetrievalConfig | None = None) -> tuple[float, float, float, float]:
    """Action-aware weights ``w_f(a_hat)`` of VLA-Pro eq. 5 (appendix A.2) under ``config``, field order a, o, e, p.

    ``config``'s table and rule through :func:`vlapro_envs.schema.eq5_weights`, the one place the rows are made.

    Example:
        >>> action_weights("press"), action_weights("push")
        ((0.4375, 0.1875, 0.1875, 0.1875), (0.35, 0.15, 0.35, 0.15))
    """
    config = config or _DEFAULT_CONFIG
    return eq5_weights(action, config.weight_rows, default=config.default_weights, table=config.action_weights)


def procedural_similarity(query: np.ndarray, states: np.ndarray, weights: Sequence[float]) -> np.ndarray:
    """VLA-Pro eq. 5: ``Sim(q, z) = sum_f w_f(a_hat) cos(E(q_f), E(z_f))``.

    ``query``: (4, d) field vectors; ``states``: (..., 4, d); weights in field order a, o, e, p.
    Vectors need not be normalised (cosine is taken here).

    Example:
        >>> q = np.eye(4)
        >>> float(procedural_similarity(q, q, (0.35, 0.15, 0.15, 0.35)))
        1.0
    """
    q = np.asarray(query, dtype=np.float64)
    z = np.asarray(states, dtype=np.float64)
    cos = (z * q).sum(-1) / (np.linalg.norm(z, axis=-1) * np.linalg.norm(q, axis=-1))
    return cos @ np.asarray(weights, dtype=np.float64)


def task_scores(state_scores: np.ndarray, task_starts: np.ndarray) -> np.ndarray:
    """VLA-Pro eq. 4: ``s_i = max_m Sim(q, z_i^(m))``, a segment max over states sorted by task.

    ``task_starts[i]`` is the first row of task i; every task has at least one row.

    Example:
        >>> task_scores(np.array([0.1, 0.5, 0.2, 0.3]), np.array([0, 2]))
        array([0.5, 0.3])
    """
    return np.maximum.reduceat(state_scores, task_starts)


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest scores, best first; ties go to the lower index (deterministic).

    Example:
        >>> top_k(np.array([0.2, 0.9, 0.9, 0.1]), 2)
        array([1, 2])
    """
    n = scores.shape[0]
    k = check_k(k, n)
    if n <= 2048:  # a stable sort is cheaper than partitioning here
        return np.argsort(-scores, kind="stable")[:k]
    if k < n:
        kth = np.partition(scores, n - k)[n - k]
        cand = np.flatnonzero(scores >= kth)
    else:
        cand = np.arange(n)
    order = np.lexsort((cand, -scores[cand]))
    return cand[order[:k]]


def top_k_ties(scores: np.ndarray, k: int, name_rank: np.ndarray, ties: str = "fuse") -> np.ndarray:
    """Top-k indices, best first, with exact ties resolved independently of index order.

    ``name_rank[i]``: the rank of task i's name in alphabetical order (the secondary key, so
    the result is the same whatever order the tasks were stored in). ``ties="fuse"`` extends the
    set with every score tied with the k-th (within :data:`TIE_TOL`); ``"name"`` keeps k.

    Example:
        >>> s = np.array([0.5, 0.9, 0.5, 0.1]); names = np.array([3, 0, 1, 2])
        >>> top_k_ties(s, 2, names).tolist(), top_k_ties(s, 2, names, "name").tolist()
        ([1, 2, 0], [1, 2])
    """
    n = scores.shape[0]
    k = check_k(k, n)
    if ties not in TIE_RULES:
        raise RetrievalError(f"ties must be one of {list(TIE_RULES)}, got {ties!r}")
    name_rank = np.asarray(name_rank)
    # Tie groups: runs of the sorted scores with gaps <= TIE_TOL (the sorted values, hence the
    # groups, do not depend on the order the tasks are stored in).
    order = np.argsort(-scores, kind="stable")
    group = np.empty(n, dtype=np.int64)
    group[order] = np.concatenate([[0], np.cumsum(-np.diff(scores[order]) > TIE_TOL)])
    ranked = np.lexsort((name_rank, group))  # best group first, then by name inside a group
    if ties == "name":
        return ranked[:k]
    return ranked[: int(np.count_nonzero(group <= group[ranked[k - 1]]))]


def fusion_weights(scores: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """VLA-Pro eq. 6 coefficients: ``alpha_j = softmax(s_j / T)`` over the retrieved scores.

    ``T = 1`` is the paper's plain softmax; ``T`` must be a finite number > 0 (:class:`RetrievalConfigError`).

    Example:
        >>> fusion_weights(np.array([0.6, 0.5])).round(3), fusion_weights(np.array([0.6, 0.5]), 0.1).round(3)
        (array([0.525, 0.475]), array([0.731, 0.269]))
    """
    s = np.asarray(scores, dtype=np.float64) / check_temperature("temperature", temperature)
    e = np.exp(s - s.max())
    return e / e.sum()


PROB_TOL = 1e-4
"""How far a soft query's per-field probabilities may sum from 1 (float32 softmax outputs)."""


@dataclass(frozen=True)
class SoftProceduralState(ProceduralState):
    """A query state with a distribution over each scored field's values (an extractor's soft output).

    The five fields are the argmax state (what the history, reports and ``key()`` read); ``probabilities``
    holds, per scored field in :data:`~vlapro_envs.schema.SCORED_FIELDS` order, the probability of each
    of that field's values in :data:`~vlapro_envs.schema.SCHEMA` order (non-negative, summing to 1).
    Retrieval scores it by the expected eq. 5 similarity (module docstring). ``to_dict`` gives the five
    fields only, as for any state; ``probabilities`` takes no part in ``==``.

    Example:
        >>> z = SoftProceduralState.from_probabilities({"action": {"pick": 0.7, "place": 0.3},
        ...     "entity_shape": {"cuboid": 1.0}, "ee_orientation": {"vertical": 1.0}, "target_point": {"center": 1.0}})
        >>> z.key(), round(z.distribution("action")["place"], 2)
        (('pick', 'cuboid', 'vertical', 'center'), 0.3)
    """

    probabilities: tuple[tuple[float, ...], ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        rows = self.probabilities
        if not isinstance(rows, (tuple, list)) or len(rows) != len(SCORED_FIELDS):
            raise ProceduralStateError(f"probabilities must hold one row per scored field {list(SCORED_FIELDS)}, "
                                       f"got {type(rows).__name__} of length {len(rows) if hasattr(rows, '__len__') else '?'}")
        out = []
        for f, row in zip(SCORED_FIELDS, rows):
            try:
                r = np.asarray(row, dtype=np.float64)
            except (TypeError, ValueError):
                raise ProceduralStateError(f"probabilities of {f} must be numbers, got {row!r:.80}") from None
            if r.shape != (len(SCHEMA[f]),) or not np.all(np.isfinite(r)) or (r < 0).any() or abs(r.sum() - 1.0) > PROB_TOL:
                raise ProceduralStateError(
                    f"probabilities of {f} must be {len(SCHEMA[f])} finite numbers >= 0 summing to 1 "
                    f"(SCHEMA order {list(SCHEMA[f])}), got {row!r:.200}")
            out.append(tuple(float(x) for x in r))
        object.__setattr__(self, "probabilities", tuple(out))

    @classmethod
    def from_probabilities(cls, probs: Mapping[str, Mapping[str, float] | Sequence[float]], subtask: str = "") -> "SoftProceduralState":
        """The state of each field's most probable value (ties: the first in SCHEMA order) carrying ``probs``
        (per field a ``{value: p}`` mapping, missing values 0, or a row in SCHEMA order)."""
        if not isinstance(probs, Mapping) or set(probs) != set(SCORED_FIELDS):
            raise ProceduralStateError(f"probs must map each of {list(SCORED_FIELDS)} to its distribution, got {probs!r:.200}")
        rows = []
        for f in SCORED_FIELDS:
            p = probs[f]
            if isinstance(p, Mapping):
                unknown = [v for v in p if v not in VALUE_CODES[f]]
                if unknown:
                    raise ProceduralStateError(f"{f} has no values {unknown}; allowed: {list(SCHEMA[f])}")
                p = [float(p.get(v, 0.0)) for v in SCHEMA[f]]
            rows.append(tuple(p))
        try:
            best = [SCHEMA[f][int(np.argmax(np.asarray(r, dtype=np.float64)))] if len(r) == len(SCHEMA[f]) else None
                    for f, r in zip(SCORED_FIELDS, rows)]
        except (TypeError, ValueError):
            raise ProceduralStateError(f"probabilities must be numbers, got {probs!r:.200}") from None
        if None in best:
            bad = SCORED_FIELDS[best.index(None)]
            raise ProceduralStateError(f"probabilities of {bad} must have {len(SCHEMA[bad])} entries (SCHEMA order)")
        return cls(subtask, *best, probabilities=tuple(rows))

    def distribution(self, field_name: str) -> dict[str, float]:
        """``{value: probability}`` of one scored field."""
        if field_name not in SCORED_FIELDS:
            raise ProceduralStateError(f"unknown scored field {field_name!r}; the scored fields are {list(SCORED_FIELDS)}")
        j = SCORED_FIELDS.index(field_name)
        return dict(zip(SCHEMA[field_name], self.probabilities[j]))

    def to_dict(self) -> dict[str, str]:
        d = asdict(self)
        d.pop("probabilities")
        return d


def expected_value_cosines(probabilities: Sequence[Sequence[float]], gram: Sequence[np.ndarray],
                           weight_table: np.ndarray) -> list[np.ndarray]:
    """Per field f, ``E[w_f(a) cos(E(q_f), E(v))]`` for every allowed value v, the query's fields drawn
    independently from ``probabilities`` (the soft query's eq. 5, module docstring).

    ``gram[j]``: field j's value-by-value cosines; ``weight_table``: (n_actions, 4), row a = eq. 5's
    weights for action a. Summing the four vectors gathered at a state's codes gives its expected score.

    Example:
        >>> g = [np.eye(2)] * 4; w = np.array([[0.4, 0.2, 0.2, 0.2], [0.1, 0.3, 0.3, 0.3]])
        >>> [v.round(2).tolist() for v in expected_value_cosines([[0.5, 0.5], [1, 0], [1, 0], [0, 1]], g, w)]
        [[0.2, 0.05], [0.25, 0.0], [0.25, 0.0], [0.0, 0.25]]
    """
    p = [np.asarray(r, dtype=np.float64) for r in probabilities]
    pa = p[0]
    out = [(pa * weight_table[:, 0]) @ gram[0]]  # the action's weight depends on the action itself
    for j in range(1, 4):
        out.append(float(pa @ weight_table[:, j]) * (p[j] @ gram[j]))
    return out


@dataclass(frozen=True)
class RetrievedMemory:
    """One retrieved memory: task, eq. 4 score, eq. 6 fusion weight, and its best-matching state."""

    task: str
    score: float
    weight: float
    state: ProceduralState
    rank: int


_DEFAULT_CONFIG = RetrievalConfig()
_SIZES = tuple(len(SCHEMA[f]) for f in SCORED_FIELDS)
_N_COMBOS = int(np.prod(_SIZES))
VALUE_CODES = {f: {v: i for i, v in enumerate(SCHEMA[f])} for f in SCORED_FIELDS}
"""Integer code of every allowed value, per field (its index in SCHEMA)."""


class ProceduralIndex:
    """Scores every stored state of a bank against a query; both paths of the module docstring.

    ``codes``: (N, 4) integer codes of the states (index of each field's value in SCHEMA), sorted
    by task; ``task_starts``: first row of each task; ``tables``: per field the (n_values, d)
    unit vectors of its allowed values.
    """

    def __init__(self, codes: np.ndarray, task_starts: np.ndarray, tables: Mapping[str, np.ndarray]) -> None:
        self.codes = np.ascontiguousarray(codes, dtype=np.int64)
        self.task_starts = np.asarray(task_starts, dtype=np.int64)
        self.tables = {f: np.asarray(tables[f], dtype=np.float64) for f in SCORED_FIELDS}
        # Value-by-value cosine matrix of each field (at most 18 x 18): a query reads one row.
        self.gram = [self.tables[f] @ self.tables[f].T for f in SCORED_FIELDS]
        self.task_ends = np.append(self.task_starts[1:], self.n_states)
        self._index = None

    @property
    def n_states(self) -> int:
        return int(self.codes.shape[0])

    def weighted_value_cosines(self, query: ProceduralState, weights: Sequence[float]) -> list[np.ndarray]:
        """Per field f, ``w_f * cos(E(q_f), E(v))`` for every allowed value v (float64)."""
        return [
            weights[j] * self.gram[j][VALUE_CODES[f][getattr(query, f)]] for j, f in enumerate(SCORED_FIELDS)
        ]

    def soft_value_cosines(self, query: SoftProceduralState, weight_table: np.ndarray) -> list[np.ndarray]:
        """Per field, the soft query's expected weighted cosine with every allowed value (:func:`expected_value_cosines`)."""
        return expected_value_cosines(query.probabilities, self.gram, weight_table)

    def state_scores(self, query: ProceduralState, weights: Sequence[float], *, value_cosines: list[np.ndarray] | None = None) -> np.ndarray:
        """Eq. 5 for every stored state (the "exact" path), float64, shape (N,); ``value_cosines``
        (per-field vectors over values, e.g. a soft query's) replaces ``query`` and ``weights``."""
        wc = self.weighted_value_cosines(query, weights) if value_cosines is None else value_cosines
        out = wc[0][self.codes[:, 0]]
        for j in range(1, 4):
            out = out + wc[j][self.codes[:, j]]
        return out

    def build_index(self) -> None:
        """The distinct (task, state) pairs, sorted by task, with a representative state row each."""
        c = self.codes
        key = np.ravel_multi_index(tuple(c.T), _SIZES)
        counts = np.diff(np.append(self.task_starts, self.n_states))
        task_of = np.repeat(np.arange(len(self.task_starts)), counts)
        pair_key, pair_first = np.unique(task_of * _N_COMBOS + key, return_index=True)
        starts = np.searchsorted(pair_key // _N_COMBOS, np.arange(len(self.task_starts)))
        ends = np.append(starts[1:], len(pair_key))
        self._index = (pair_key % _N_COMBOS, pair_first, starts, ends)

    def combo_scores(self, query: ProceduralState, weights: Sequence[float], *, value_cosines: list[np.ndarray] | None = None) -> np.ndarray:
        """``<concat_f(w_f E(q_f)), concat_f(E(z_f))>`` for every possible state z, flat, SCHEMA order.

        Each ``E(z_f)`` is one of the field's cached value vectors, so the inner product
        factorises into per-field value cosines, summed by broadcasting (as :meth:`state_scores`
        sums them, so both paths give bit-identical scores).
        """
        a, o, e, p = self.weighted_value_cosines(query, weights) if value_cosines is None else value_cosines
        return (a[:, None, None, None] + o[None, :, None, None] + e[None, None, :, None] + p[None, None, None, :]).ravel()

    def index_scores(self, query: ProceduralState, weights: Sequence[float], *, value_cosines: list[np.ndarray] | None = None):
        """(scores of the distinct pairs, their representative state rows, per-task starts)."""
        if self._index is None:
            self.build_index()
        pair_combo, pair_first, starts, ends = self._index
        return self.combo_scores(query, weights, value_cosines=value_cosines)[pair_combo], pair_first, starts, ends

    def search(self, query: ProceduralState, weights: Sequence[float], k: int, method: str = "exact",
               name_rank: np.ndarray | None = None, ties: str = "fuse", *, value_cosines: list[np.ndarray] | None = None):
        """Top-k tasks: (task indices best first, their scores, their best-matching state rows).

        ``name_rank``: each task's rank by name (:func:`top_k_ties`); ``None``: plain
        :func:`top_k` (ties to the lower index, i.e. to storage order). ``value_cosines``: per-field
        vectors over values that replace ``query`` and ``weights`` (a soft query's expected cosines).
        """
        n_tasks = len(self.task_starts)
        if n_tasks == 0:
            raise EmptyBankError("the bank holds no memories; add tasks before retrieving")
        k = check_k(k, n_tasks)
        if method == "exact":
            rows = self.state_scores(query, weights, value_cosines=value_cosines)
            rep, starts, ends = None, self.task_starts, self.task_ends
        elif method == "index":
            rows, rep, starts, ends = self.index_scores(query, weights, value_cosines=value_cosines)
        else:
            raise RetrievalError(f"method must be 'auto', 'exact' or 'index', got {method!r}")
        scores = task_scores(rows, starts)
        best = top_k(scores, k) if name_rank is None else top_k_ties(scores, k, name_rank, ties)
        best_rows = []
        for t in best:
            local = starts[t] + int(np.argmax(rows[starts[t] : ends[t]]))
            best_rows.append(int(local if rep is None else rep[local]))
        return best, scores[best], best_rows


def validate_method(method: str) -> str:
    if method not in ("auto", "exact", "index"):
        raise RetrievalError(f"method must be 'auto', 'exact' or 'index', got {method!r}")
    return method

