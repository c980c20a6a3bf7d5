"""The bimanual task catalog: tasks, objects, goals and success as data (``data/bimanual_tasks.json``).

Each :class:`BimanualTaskSpec` names its objects (typed by ``object_types``), its goals (sampled
boxes or points relative to an object), and per arm (``left``, ``right``) which scene points the
arm's predicates read as ``obj``, ``obj2`` and ``goal`` and the arm's procedural state sequence
``D_i`` (VLA-Pro sec. 3.1) with one completion test per stage, in the predicate language of
:mod:`vlapro_envs.predicates`. Success is a conjunction of predicates, each read from one arm's
view, optionally negated (``{"arm": "left", "not": ["touching"]}``: the left hand has let go).
"""

from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any, Mapping

from vlapro_envs.errors import short_repr
from vlapro_envs.schema import ProceduralState

from ..catalog import SPLITS, CatalogError, TaskSpec, UnknownTaskError, env_id, get_task
from ..predicates import Predicate, parse_predicate

__all__ = [
    "AGENTS",
    "FAMILY",
    "ArmSpec",
    "ObjectSpec",
    "GoalSpec",
    "SuccessTerm",
    "BimanualTaskSpec",
    "UnknownBimanualTaskError",
    "list_bimanual_tasks",
    "get_bimanual_task",
    "bimanual_splits",
    "arm_layout",
    "object_types",
    "task_view",
    "arm_view",
    "resolve_task",
]

AGENTS = ("left", "right")
"""The two arms, as PettingZoo agent names (robot's view: left is -x)."""
FAMILY = "bimanual"


class UnknownBimanualTaskError(UnknownTaskError):
    """No bimanual task has this name; an :class:`~vlapro_envs.catalog.UnknownTaskError` (``KeyError``, ``ValueError``)."""


@dataclass(frozen=True)
class ObjectSpec:
    """A free body of the scene: its type (``object_types``), start box ``low``..``high`` in x-y."""

    name: str
    type: str
    low: tuple[float, float]
    high: tuple[float, float]
    mass: float
    rgba: tuple[float, ...]


@dataclass(frozen=True)
class GoalSpec:
    """A goal point: sampled from ``low``..``high`` at reset, or ``point + offset`` (each step, or
    once at reset when ``at_reset``)."""

    name: str
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None
    point: str | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    at_reset: bool = False


@dataclass(frozen=True)
class ArmSpec:
    """One arm's view of a task: the scene points its predicates read and its ``D_i``."""

    obj: str
    obj2: str
    goal: str
    grip: str
    procedural_states: tuple[ProceduralState, ...]
    stage_tests: tuple[tuple[Predicate, ...], ...]

    @property
    def num_stages(self) -> int:
        return len(self.procedural_states)


@dataclass(frozen=True)
class SuccessTerm:
    """One conjunct of the success test: ``predicate`` on ``arm``'s view, negated if ``negate``."""

    arm: str
    predicate: Predicate
    negate: bool = False


@dataclass(frozen=True)
class BimanualTaskSpec:
    """One two-arm task. ``arms[agent]`` holds that arm's points and ``D_i``."""

    name: str
    family: str
    split: str
    primary: str
    instruction: str
    instructions: tuple[str, ...]
    objects: tuple[ObjectSpec, ...]
    goals: tuple[GoalSpec, ...]
    arms: Mapping[str, ArmSpec]
    success: tuple[SuccessTerm, ...]
    source_task: str | None = None
    rationale: str | None = None

    @property
    def env_id(self) -> str:
        """The registered Gymnasium id, ``VLAPro/<name>-v0`` (names start with ``bimanual-``)."""
        return env_id(self.name)

    def points(self) -> tuple[str, ...]:
        """Every scene point name: objects, their sites (``bar.left``), goals."""
        sites = object_types()
        out = [o.name for o in self.objects]
        for o in self.objects:
            out += [f"{o.name}.{s}" for s in sites[o.type]["sites"]]
        return tuple(out + [g.name for g in self.goals])

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "env_id": self.env_id,
            "family": self.family,
            "split": self.split,
            "primary": self.primary,
            "source_task": self.source_task,
            "instruction": self.instruction,
            "arms": {a: [z.to_dict() for z in s.procedural_states] for a, s in self.arms.items()},
        }


def _read() -> dict[str, Any]:
    path = resources.files("vlapro_envs").joinpath("data").joinpath("bimanual_tasks.json")
    return json.loads(path.read_text(encoding="utf-8"))


@lru_cache(maxsize=1)
def _data() -> dict[str, Any]:
    return _read()


def arm_layout() -> dict[str, dict[str, tuple[float, ...]]]:
    """Per arm: ``base`` position, ``hand_init``, ``mocap_low`` / ``mocap_high`` (world frame)."""
    return {a: {k: tuple(float(x) for x in v) for k, v in spec.items()} for a, spec in _data()["arms"].items()}


def object_types() -> dict[str, dict[str, Any]]:
    """Object types by name: ``geom``, ``size``, ``mass``, ``rgba``, ``sites`` (local offsets)."""
    return _data()["object_types"]


def _fail(task: str, why: str) -> CatalogError:
    return CatalogError(f"bimanual task {task!r}: {why}")


def _stages(task: str, arm: str, raw: list[dict[str, Any]]) -> tuple[tuple, tuple]:
    states, tests = [], []
    try:
        for stage in raw:
            states.append(ProceduralState.from_dict({k: stage[k] for k in ProceduralState.__dataclass_fields__}))
            tests.append(tuple(parse_predicate(p) for p in stage["done"]))
    except (KeyError, ValueError) as exc:
        raise _fail(task, f"arm {arm!r}: bad stage: {exc}") from None
    if not states:
        raise _fail(task, f"arm {arm!r} has no stages")
    return tuple(states), tuple(tests)


def _parse(raw: dict[str, Any], types: dict[str, Any]) -> BimanualTaskSpec:
    name = raw["name"]
    objects = []
    for oname, o in raw["objects"].items():
        if o["type"] not in types:
            raise _fail(name, f"object {oname!r} has unknown type {o['type']!r}; types are {sorted(types)}")
        t = types[o["type"]]
        objects.append(ObjectSpec(oname, o["type"], tuple(o["low"]), tuple(o["high"]),
                                  float(o.get("mass", t["mass"])), tuple(o.get("rgba", t["rgba"]))))
    goals = []
    for gname, g in raw["goals"].items():
        if "point" in g:
            goals.append(GoalSpec(gname, point=g["point"], offset=tuple(g.get("offset", (0, 0, 0))),
                                  at_reset=bool(g.get("at_reset", False))))
        else:
            goals.append(GoalSpec(gname, low=tuple(g["low"]), high=tuple(g["high"])))
    arms = {}
    if sorted(raw["arms"]) != sorted(AGENTS):
        raise _fail(name, f"arms must be exactly {list(AGENTS)}, got {sorted(raw['arms'])}")
    for arm in AGENTS:
        a = raw["arms"][arm]
        states, tests = _stages(name, arm, a["stages"])
        arms[arm] = ArmSpec(a["obj"], a["obj2"], a["goal"], a.get("grip", a["obj"]), states, tests)
    success = []
    for term in raw["success"]:
        negate = "not" in term
        try:
            pred = parse_predicate(term["not"] if negate else term["test"])
        except ValueError as exc:
            raise _fail(name, f"bad success term {short_repr(term)}: {exc}") from None
        if term.get("arm") not in AGENTS:
            raise _fail(name, f"success term {short_repr(term)} needs an arm in {list(AGENTS)}")
        success.append(SuccessTerm(term["arm"], pred, negate))
    if raw["split"] not in SPLITS:
        raise _fail(name, f"split {raw['split']!r} is not one of {SPLITS}")
    if raw.get("primary") not in AGENTS:
        raise _fail(name, f"primary must be one of {list(AGENTS)}, got {raw.get('primary')!r}")
    instruction = raw["instruction"]
    extra = [p for p in raw.get("paraphrases", []) if p != instruction]
    spec = BimanualTaskSpec(
        name=name, family=raw["family"], split=raw["split"], primary=raw["primary"],
        instruction=instruction, instructions=(instruction, *extra), objects=tuple(objects),
        goals=tuple(goals), arms=arms, success=tuple(success),
        source_task=raw.get("source_task"), rationale=raw.get("rationale"),
    )
    points = set(spec.points())
    for g in spec.goals:
        if g.point is not None and g.point not in points:
            raise _fail(name, f"goal {g.name!r} is relative to unknown point {g.point!r}")
    for arm, a in spec.arms.items():
        for key in ("obj", "obj2", "goal", "grip"):
            if getattr(a, key) not in points:
                raise _fail(name, f"arm {arm!r}: {key}={getattr(a, key)!r} is not a scene point; points are {sorted(points)}")
    if not name.startswith(FAMILY + "-"):
        raise _fail(name, f"bimanual task names start with {FAMILY + '-'!r}")
    return spec


def _validate(tasks: dict[str, BimanualTaskSpec]) -> None:
    for t in tasks.values():
        if t.split != "unseen":
            if t.source_task is not None:
                raise _fail(t.name, "only unseen tasks declare a source_task")
            continue
        src = tasks.get(t.source_task or "")
        if src is None or src.split != "seen" or not t.rationale:
            raise _fail(t.name, f"an unseen task needs a seen source_task and a rationale, got {t.source_task!r}")
        actions = {z.action for a in t.arms.values() for z in a.procedural_states}
        if not actions & {z.action for a in src.arms.values() for z in a.procedural_states}:
            raise _fail(t.name, f"shares no stage action with its source {src.name!r}")
        for s in tasks.values():
            if s.split == "seen" and all(
                [z.key() for z in t.arms[a].procedural_states] == [z.key() for z in s.arms[a].procedural_states]
                for a in AGENTS
            ):
                raise _fail(t.name, f"has the same per-arm D_i as seen task {s.name!r}")


@lru_cache(maxsize=1)
def _catalog() -> dict[str, BimanualTaskSpec]:
    data = _data()
    tasks = {raw["name"]: _parse(raw, data["object_types"]) for raw in data["tasks"]}
    _validate(tasks)
    return tasks


def list_bimanual_tasks(split: str | None = None) -> list[BimanualTaskSpec]:
    """Every bimanual task (optionally one split), in catalog order.

    Example:
        >>> from vlapro_envs.bimanual import list_bimanual_tasks
        >>> [t.name for t in list_bimanual_tasks("unseen")][:1]
        ['bimanual-handover-reverse']
    """
    if split is not None and split not in SPLITS:
        raise CatalogError(f"split must be one of {SPLITS}, got {short_repr(split)}")
    return [t for t in _catalog().values() if split is None or t.split == split]


def bimanual_splits() -> dict[str, list[str]]:
    """``split -> task names`` of the bimanual family (splits with no task omitted)."""
    out: dict[str, list[str]] = {}
    for t in _catalog().values():
        out.setdefault(t.split, []).append(t.name)
    return out


def _key(name: str) -> str:
    if not isinstance(name, str):
        raise UnknownBimanualTaskError(f"a bimanual task name is a string, got {short_repr(name)}")
    if name.startswith("VLAPro/") and name.endswith("-v0"):
        return name[len("VLAPro/"):-3]
    return name


def get_bimanual_task(name: str) -> BimanualTaskSpec:
    """The task called ``name`` (or its id ``VLAPro/<name>-v0``); unknown names raise
    :class:`UnknownBimanualTaskError` listing close matches."""
    catalog = _catalog()
    key = _key(name)
    if key in catalog:
        return catalog[key]
    close = difflib.get_close_matches(key, list(catalog), n=3)
    raise UnknownBimanualTaskError(
        f"unknown bimanual task {short_repr(name)}; " + (f"did you mean {close}?" if close else f"tasks are {list(catalog)}")
    )


def arm_view(name: str, side: str) -> TaskSpec:
    """One arm's ``D_i`` as a :class:`~vlapro_envs.catalog.TaskSpec` (what that agent's
    ``infos[side]`` annotation is checked against)."""
    t = get_bimanual_task(name)
    if side not in AGENTS:
        raise CatalogError(f"side must be one of {list(AGENTS)}, got {short_repr(side)}")
    arm = t.arms[side]
    return TaskSpec(
        name=t.name, metaworld_env="bimanual", family=t.family, split=t.split,
        instruction=t.instruction, instructions=t.instructions,
        procedural_states=arm.procedural_states, stage_tests=arm.stage_tests,
        source_task=t.source_task, rationale=t.rationale,
    )


def task_view(name: str) -> TaskSpec:
    """The task as the suite's :class:`~vlapro_envs.catalog.TaskSpec` seen through its primary arm.

    This is what the Gymnasium view reports as ``info["procedural_state"]`` / ``info["stage"]``
    (the other arm's annotation is under ``info["arms"]``), so code written for single-arm specs
    (demonstration recording, :func:`vlapro_envs.testing.check_annotation`) reads it unchanged.
    """
    return arm_view(name, get_bimanual_task(name).primary)


def resolve_task(name: str) -> TaskSpec:
    """A single-arm catalog task, else a bimanual task's :func:`task_view` (ids accepted)."""
    try:
        return get_task(name)
    except KeyError as single:
        try:
            return task_view(name)
        except UnknownBimanualTaskError:
            raise single from None

