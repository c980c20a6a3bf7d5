"""Evaluation tracks: curated seen / memory / unseen task sets, and the table-4 rule they must keep.

The suite has two tracks, reported side by side and never pooled:

* **open** (the catalog's own families, ``VLAPro/<family>-<split>-v0``): every seen task, every
  unseen task, sources chosen by how a source's expert transfers.
* **paper** (``VLAPro/paper-seen-v0``, ``VLAPro/paper-unseen-v0``, data in ``data/tracks.json``):
  built the way VLA-Pro builds its RoboTwin suite (sec. 4.1, 5.2, appendix B.1, table 4). A
  track names its ``seen`` tasks (what the base LoRA is trained on), its curated ``memories``
  (the seen tasks that get a procedural memory) and its unseen tasks, each with a declared
  source memory and its procedure-defining stage (the last stage unless the track says which,
  with a reason).

:func:`check_track` enforces the table-4 rule when the catalog loads (a base install: no
torch, no embedder). For every unseen task ``U`` with defining stage ``z``:

1. **Unique source.** Under VLA-Pro eq. 4-5 with the oracle state ``z`` and field texts that
   match only when equal (an exact-match embedder: ``cos = 1`` for the same value, else 0), the
   declared source is the top-1 memory with a margin above zero (no tie).
2. **Emphasised field.** The source's best-matching state shares ``z``'s value in the field
   ``z``'s action emphasises (appendix A.2: pick -> entity shape, place -> target point,
   push -> ee orientation, any other action -> the action).
3. **Biased seen set.** The seen tasks' *habit* for ``z``'s action, the ``(ee_orientation,
   target_point)`` that most seen tasks' last stages with that action use, is held by at least
   two of them and by more than any other; it differs from ``z``'s, and from the source's
   matched state's: the base's dominant habit is wrong on ``U``, and the memory carries
   another procedure (as ``place_bell_behind`` against the dominant ``place-on-stand``).

The same check with the real MiniLM embedder runs in the tests (it needs torch).

**Task sets.** ``data/tracks.json`` also names, once, every fixed task set the experiments use
(``task_sets``: a description, the splits its tasks come from, the tasks in order), read by
:func:`task_set`: ``relational-seen`` (VLA-Pro's quick pipeline, BehaviorVLA's default bank),
``relational-unseen`` (the 4 biased unseen tasks), ``quick-pretrain``, ``open-unseen`` (the open
track's evaluation), ``wide-seen`` (BehaviorVLA's 21-task bank), ``pipeline-check-seen``
(``vlapro train --eval``) and ``behaviorvla-eval-seen`` (BehaviorVLA's table 3). The catalog checks
them as it loads (known tasks of the declared splits, none twice).

Example:
    >>> from vlapro_envs.tracks import get_track
    >>> t = get_track("paper")
    >>> len(t.memories) >= 8 and len(t.unseen) >= 10
    True
    >>> t.source_of("block-place-behind")
    'pick-place-behind'
    >>> task_set("relational-unseen")
    ('block-place-behind', 'block-place-left', 'block-place-right', 'block-push-behind')
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from vlapro_envs.errors import CatalogError, VLAProError
from vlapro_envs.schema import SCORED_FIELDS, ProceduralState, emphasized_field, eq5_weights

if TYPE_CHECKING:
    from .catalog import TaskSpec

__all__ = [
    "TRACKS_VERSION",
    "MIN_MEMORIES",
    "MIN_UNSEEN",
    "UnknownTrackError",
    "TrackPair",
    "TrackSpec",
    "PairCheck",
    "exact_similarity",
    "pair_check",
    "check_track",
    "list_tracks",
    "get_track",
    "track_families",
    "task_set",
    "list_task_sets",
]

TRACKS_VERSION = 1
"""Version of ``data/tracks.json`` this code reads."""
MIN_MEMORIES = 8
"""VLA-Pro stores 8 memories on RoboTwin and 8 of 18 seen tasks on RLBench."""
MIN_UNSEEN = 10


class UnknownTrackError(VLAProError, KeyError):
    """A track, a track's unseen task or a task set that ``data/tracks.json`` does not hold (a ``KeyError``)."""

    __str__ = Exception.__str__  # the message as written, not KeyError's repr of it


@dataclass(frozen=True)
class TrackPair:
    """One unseen task of a track: its declared source memory and procedure-defining stage."""

    task: str
    source: str
    stage: int
    """Index into the task's ``D_i`` (normalised: never negative)."""
    rationale: str


@dataclass(frozen=True)
class TrackSpec:
    """A track: ``seen`` (base training), ``memories`` (curated, a subset of seen), unseen pairs."""

    name: str
    family: str
    description: str
    seen: tuple[str, ...]
    memories: tuple[str, ...]
    unseen: tuple[TrackPair, ...]

    @property
    def unseen_tasks(self) -> tuple[str, ...]:
        return tuple(p.task for p in self.unseen)

    def source_of(self, task: str) -> str:
        """The declared source memory of one of the track's unseen tasks."""
        for p in self.unseen:
            if p.task == task:
                return p.source
        raise UnknownTrackError(f"{task!r} is not an unseen task of track {self.name!r}; it has {list(self.unseen_tasks)}")

    def pair(self, task: str) -> TrackPair:
        for p in self.unseen:
            if p.task == task:
                return p
        raise UnknownTrackError(f"{task!r} is not an unseen task of track {self.name!r}; it has {list(self.unseen_tasks)}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "family": self.family, "description": self.description,
            "seen": list(self.seen), "memories": list(self.memories),
            "unseen": [{"task": p.task, "source": p.source, "stage": p.stage, "rationale": p.rationale} for p in self.unseen],
        }


@dataclass(frozen=True)
class PairCheck:
    """What :func:`pair_check` measured for one unseen task (scores under eq. 4 with the oracle state)."""

    task: str
    stage: int
    query: ProceduralState
    scores: dict[str, float]
    """eq. 4 score of every memory, best first."""
    top: str
    margin: float
    """top-1 score minus the best other memory's score."""
    field: str
    """The field the query's action emphasises."""
    shares_field: bool
    habit: tuple[str, str] | None
    """The seen tasks' dominant ``(ee_orientation, target_point)`` for the query's action (None: no unique one)."""
    habit_holders: tuple[str, ...]
    source_matched: ProceduralState

    def problems(self, source: str) -> list[str]:
        """The rule's violations for ``source`` as the declared source (empty: it holds)."""
        out = []
        src_score = self.scores.get(source, float("-inf"))
        if self.top != source and src_score < self.scores[self.top] - 1e-12:
            out.append(f"the top-1 memory is {self.top!r} ({self.scores[self.top]:.2f}), not the source "
                       f"({self.scores.get(source, float('nan')):.2f})")
        elif self.margin <= 0 or self.top != source:
            others = [t for t, s in self.scores.items() if t != source and s >= src_score - 1e-12]
            out.append(f"the source ties with {others} at {self.scores[source]:.2f}")
        if not self.shares_field:
            out.append(f"its source does not share {self.field}={getattr(self.query, self.field)!r} "
                       f"(the field {self.query.action!r} emphasises)")
        proc = (self.query.ee_orientation, self.query.target_point)
        if self.habit is None:
            out.append(f"the seen set has no dominant habit for {self.query.action!r} (held by >= 2 tasks, more than any other)")
        elif self.habit == proc:
            out.append(f"the seen set's habit for {self.query.action!r} is its own procedure {proc} "
                       f"(held by {list(self.habit_holders)}): the base's habit is right here")
        elif (self.source_matched.ee_orientation, self.source_matched.target_point) == self.habit:
            out.append(f"the source's matched state carries the habit {self.habit} itself")
        return out


def exact_similarity(query: ProceduralState, state: ProceduralState) -> float:
    """VLA-Pro eq. 5 with an exact-match field embedding: ``sum_f w_f(a_hat) [q_f == z_f]``.

    The weights are appendix A.2's rows as :class:`~vlapro_envs.memory.RetrievalConfig` uses them
    by default (:func:`vlapro_envs.schema.eq5_weights`, each row summing to 1). The rule's checks
    (top-1, margin > 0) depend on the ranking alone, which the rows' scale never changes.

    Example:
        >>> q = ProceduralState("", "place", "cuboid", "vertical", "back")
        >>> exact_similarity(q, ProceduralState("", "place", "upright_cylindrical", "vertical", "back"))
        0.85
    """
    w = eq5_weights(query.action)
    return round(sum(wf for wf, f in zip(w, SCORED_FIELDS) if getattr(query, f) == getattr(state, f)), 12)


def _procedure(z: ProceduralState) -> tuple[str, str]:
    return (z.ee_orientation, z.target_point)


def _habit(action: str, seen: Sequence["TaskSpec"]) -> tuple[tuple[str, str] | None, tuple[str, ...]]:
    """The dominant ``(ee_orientation, target_point)`` of the seen tasks' last stages with ``action``."""
    by: dict[tuple[str, str], list[str]] = {}
    for t in seen:
        z = t.procedural_states[-1]
        if z.action == action:
            by.setdefault(_procedure(z), []).append(t.name)
    counts = Counter({k: len(v) for k, v in by.items()}).most_common()
    if not counts or counts[0][1] < 2 or (len(counts) > 1 and counts[1][1] == counts[0][1]):
        return None, ()
    return counts[0][0], tuple(sorted(by[counts[0][0]]))


def pair_check(task: "TaskSpec", stage: int, memories: Sequence["TaskSpec"], seen: Sequence["TaskSpec"],
               similarity=exact_similarity, source: str | None = None) -> PairCheck:
    """Score ``task``'s stage ``stage`` against every memory (eq. 4) and measure the table-4 rule.

    ``similarity(query, state) -> float`` is eq. 5 (default: exact-match field texts); pass one
    built on a real embedder to check under it. ``source``: the declared source (its matched
    state is the one checked for the emphasised field; default: the top-1).
    """
    z = task.procedural_states[stage]
    best: dict[str, tuple[float, ProceduralState]] = {}
    for m in memories:
        best[m.name] = max(((similarity(z, y), y) for y in m.procedural_states), key=lambda p: p[0])
    order = sorted(best, key=lambda n: (-best[n][0], n))
    top = order[0]
    margin = best[top][0] - (best[order[1]][0] if len(order) > 1 else float("-inf"))
    field = emphasized_field(z.action)
    src = top if source is None or source not in best else source
    matched = best[src][1]
    habit, holders = _habit(z.action, seen)
    return PairCheck(
        task=task.name, stage=stage, query=z, scores={n: best[n][0] for n in order}, top=top, margin=margin,
        field=field, shares_field=getattr(matched, field) == getattr(z, field), habit=habit,
        habit_holders=holders, source_matched=matched,
    )


def check_track(track: TrackSpec, tasks: Mapping[str, "TaskSpec"], similarity=exact_similarity) -> list[PairCheck]:
    """Enforce the table-4 rule (module docstring) on ``track``; raises ``CatalogError`` naming every violation."""

    where = f"track {track.name!r}"
    errors: list[str] = []
    for kind, names, split in (("seen", track.seen, "seen"), ("memories", track.memories, "seen"),
                               ("unseen", track.unseen_tasks, "unseen")):
        for n in names:
            if n not in tasks:
                errors.append(f"{kind}: unknown task {n!r}")
            elif tasks[n].split != split:
                errors.append(f"{kind}: {n!r} is a {tasks[n].split} task, expected {split}")
        if len(set(names)) != len(names):
            errors.append(f"{kind} lists a task twice")
    stray = sorted(set(track.memories) - set(track.seen))
    if stray:
        errors.append(f"memories {stray} are not among its seen tasks")
    if len(track.memories) < MIN_MEMORIES:
        errors.append(f"needs >= {MIN_MEMORIES} memories, has {len(track.memories)}")
    if len(track.unseen) < MIN_UNSEEN:
        errors.append(f"needs >= {MIN_UNSEEN} unseen tasks, has {len(track.unseen)}")
    if errors:
        raise CatalogError(f"{where}: " + "; ".join(errors))
    mems = [tasks[n] for n in track.memories]
    seen = [tasks[n] for n in track.seen]
    out = []
    for p in track.unseen:
        t = tasks[p.task]
        if not 0 <= p.stage < t.num_stages:
            errors.append(f"{p.task}: stage {p.stage} is outside its {t.num_stages} stages")
            continue
        if p.source not in track.memories:
            errors.append(f"{p.task}: source {p.source!r} is not one of the track's memories")
            continue
        if p.stage != t.num_stages - 1 and not p.rationale:
            errors.append(f"{p.task}: a defining stage other than the last needs a rationale")
        c = pair_check(t, p.stage, mems, seen, similarity, source=p.source)
        errors += [f"{p.task} (stage {p.stage}, {c.query.key()}): {msg}" for msg in c.problems(p.source)]
        out.append(c)
    if errors:
        raise CatalogError(f"{where} breaks the table-4 rule: " + "; ".join(errors))
    return out


def _parse(raw: Mapping[str, Any], tasks: Mapping[str, "TaskSpec"]) -> TrackSpec:

    try:
        name = raw["name"]
        seen = tuple(raw["seen"])
        pairs = []
        for u in raw["unseen"]:
            t = tasks.get(u["task"])
            stage = int(u.get("stage", -1))
            if t is not None and stage < 0:
                stage += t.num_stages
            pairs.append(TrackPair(u["task"], u["source"], stage, u.get("rationale", "")))
        return TrackSpec(name=name, family=raw.get("family", name), description=raw.get("description", ""),
                         seen=seen, memories=tuple(raw.get("memories", seen)), unseen=tuple(pairs))
    except (KeyError, TypeError, ValueError) as exc:
        raise CatalogError(f"data/tracks.json: bad track {raw.get('name', '?') if isinstance(raw, Mapping) else raw!r}: {exc!r}") from None


def load_tracks(data: Mapping[str, Any] | None, tasks: Mapping[str, "TaskSpec"]) -> dict[str, TrackSpec]:
    """Parse and check every track of ``data/tracks.json`` (called by the catalog as it loads)."""

    if data is None:
        return {}
    if data.get("tracks_version") != TRACKS_VERSION:
        raise CatalogError(f"data/tracks.json has tracks_version {data.get('tracks_version')!r}; this code reads {TRACKS_VERSION}")
    out: dict[str, TrackSpec] = {}
    families = {t.family for t in tasks.values()}
    for raw in data.get("tracks", []):
        track = _parse(raw, tasks)
        if track.name in out or track.family in families or track.family in {t.family for t in out.values()}:
            raise CatalogError(f"track {track.name!r}: its name or family {track.family!r} is already taken")
        check_track(track, tasks)
        out[track.name] = track
    _check_task_sets(data.get("task_sets", {}), tasks)
    return out


def _check_task_sets(sets: Any, tasks: Mapping[str, "TaskSpec"]) -> None:
    """Every task set: a known task of its declared splits, none twice (raises ``CatalogError``)."""

    if not isinstance(sets, Mapping):
        raise CatalogError(f"data/tracks.json: task_sets must map a name to a set, got {type(sets).__name__}")
    errors = []
    for name, raw in sets.items():
        names = raw.get("tasks") if isinstance(raw, Mapping) else None
        splits = raw.get("splits", ()) if isinstance(raw, Mapping) else ()
        if not isinstance(names, list) or not names or not all(isinstance(t, str) for t in names):
            errors.append(f"{name}: tasks must be a non-empty list of task names")
            continue
        if len(set(names)) != len(names):
            errors.append(f"{name} lists a task twice")
        for t in names:
            if t not in tasks:
                errors.append(f"{name}: unknown task {t!r}")
            elif tasks[t].split not in splits:
                errors.append(f"{name}: {t!r} is a {tasks[t].split} task, the set takes {list(splits)}")
    if errors:
        raise CatalogError("data/tracks.json task_sets: " + "; ".join(errors))


@lru_cache(maxsize=1)
def _task_sets() -> dict[str, tuple[str, ...]]:
    from .catalog import _read_json

    data = _read_json("tracks.json") or {}
    return {name: tuple(raw["tasks"]) for name, raw in data.get("task_sets", {}).items()}


def list_task_sets() -> dict[str, tuple[str, ...]]:
    """Every named task set of ``data/tracks.json``: ``name -> task names`` (module docstring)."""
    return dict(_task_sets())


def task_set(name: str) -> tuple[str, ...]:
    """The task names of one named set of ``data/tracks.json`` (e.g. ``"relational-seen"``), in order.

    Read without loading the catalog (a module may name its sets at import); the catalog checks
    every set as it loads. Raises :class:`UnknownTrackError` for a name it does not hold.
    """
    sets = _task_sets()
    if name not in sets:
        raise UnknownTrackError(f"unknown task set {name!r}; data/tracks.json names {sorted(sets)}")
    return sets[name]


def list_tracks() -> dict[str, TrackSpec]:
    """Every track of ``data/tracks.json`` by name (the open track is the catalog's own families)."""
    from .catalog import _tracks

    return dict(_tracks())


def get_track(name: str) -> TrackSpec:
    tracks = list_tracks()
    if name not in tracks:
        raise UnknownTrackError(f"unknown track {name!r}; tracks are {sorted(tracks)} (the open track is the catalog's families)")
    return tracks[name]


def track_families() -> dict[str, dict[str, list[str]]]:
    """``family -> split -> task names`` of every track (``seen`` is the track's seen set)."""
    return {t.family: {"seen": list(t.seen), "unseen": list(t.unseen_tasks)} for t in list_tracks().values()}
