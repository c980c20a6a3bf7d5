"""The task catalog: every task of the suite as data (``data/tasks.json``), checked on load.

Each :class:`TaskSpec` names the Meta-World env it builds on, its family and split
(``seen`` / ``unseen`` / ``pretrain``), its reference instruction and paraphrases, its
procedural state sequence ``D_i`` (VLA-Pro sec. 3.1) with one completion test per stage, and,
for an unseen task, its main source task (as VLA-Pro table 4 lists them).

Catalog version :data:`CATALOG_VERSION` (``tasks.json``'s ``catalog_version``; a file of another
version is refused). Version 2 follows the paper's schema on stages: there is no separate
approach stage; the approach to an entity is part of the stage whose action it serves
(``tools/build_catalog.py``, ``merge_approach``). ``reach`` remains only where reaching is the
task's own procedure.
"""

from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

from vlapro_envs.schema import SCHEMA_VERSION, ProceduralState

from .predicates import Predicate, parse_predicate
from vlapro_envs.errors import CatalogError, ConfigError, UnknownTaskError, check_choice, short_repr

__all__ = [
    "SPLITS",
    "TaskSpec",
    "CatalogError",
    "UnknownTaskError",
    "list_tasks",
    "get_task",
    "list_families",
    "family_name",
    "env_id",
    "family_env_id",
    "CATALOG_VERSION",
    "catalog_version",
]

SPLITS = ("seen", "unseen", "pretrain")
CATALOG_VERSION = 2
"""Version of ``data/tasks.json`` this code reads (1: separate approach stages; 2: folded in)."""
NAMESPACE = "VLAPro"


def env_id(task: str) -> str:
    return f"{NAMESPACE}/{task}-v0"


def family_env_id(family: str, split: str) -> str:
    """``VLAPro/<family>-<split>-v0``, hyphens only (``pick_place`` -> ``VLAPro/pick-place-seen-v0``)."""
    return f"{NAMESPACE}/{family.replace('_', '-')}-{split}-v0"


@dataclass(frozen=True)
class TaskSpec:
    """One task of the suite. ``procedural_states`` is ``D_i``; ``stage_tests[m]`` completes stage m."""

    name: str
    metaworld_env: str
    family: str
    split: str
    instruction: str
    instructions: tuple[str, ...]
    procedural_states: tuple[ProceduralState, ...]
    stage_tests: tuple[tuple[Predicate, ...], ...]
    source_task: str | None = None
    rationale: str | None = None
    """For an unseen task: why it is procedurally related to, and different from, its source."""
    variant_of: str | None = None
    """For a procedural variant (:mod:`vlapro_envs.variants`): the task it changes in one field."""
    biased: bool = False
    """An unseen task built so that one seen procedure dominates while exactly one seen task (its
    source) holds the procedure it needs (like VLA-Pro table 4's ``place_bell_behind``)."""

    @property
    def env_id(self) -> str:
        """The registered Gymnasium id, ``VLAPro/<name>-v0``."""
        return env_id(self.name)

    @property
    def num_stages(self) -> int:
        return len(self.procedural_states)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "env_id": self.env_id,
            "metaworld_env": self.metaworld_env,
            "family": self.family,
            "split": self.split,
            "source_task": self.source_task,
            "rationale": self.rationale,
            "variant_of": self.variant_of,
            "biased": self.biased,
            "instruction": self.instruction,
            "instructions": list(self.instructions),
            "procedural_states": [s.to_dict() for s in self.procedural_states],
        }


def _read_json(name: str) -> Any:
    path = resources.files("vlapro_envs").joinpath("data").joinpath(name)
    if not path.is_file():
        return None
    return json.loads(path.read_text(encoding="utf-8"))


def _parse_task(raw: dict[str, Any], paraphrases: dict[str, list[str]]) -> TaskSpec:
    name = raw["name"]
    try:
        states, tests = [], []
        for stage in raw["stages"]:
            states.append(ProceduralState.from_dict({k: stage[k] for k in ProceduralState.__dataclass_fields__}))
            tests.append(tuple(parse_predicate(p) for p in stage["done"]))
    except (KeyError, ValueError) as exc:
        raise CatalogError(f"task {name!r}: bad stage: {exc}") from None
    if raw["split"] not in SPLITS:
        raise CatalogError(f"task {name!r}: split {raw['split']!r} is not one of {SPLITS}")
    reference = raw["instruction"]
    extra = [p for p in paraphrases.get(name, []) if p != reference]
    return TaskSpec(
        name=name,
        metaworld_env=raw["env"],
        family=raw["family"],
        split=raw["split"],
        instruction=reference,
        instructions=(reference, *extra),
        procedural_states=tuple(states),
        stage_tests=tuple(tests),
        source_task=raw.get("source_task"),
        rationale=raw.get("rationale"),
        variant_of=raw.get("variant_of"),
        biased=bool(raw.get("biased", False)),
    )


def changed_fields(a: TaskSpec, b: TaskSpec) -> set[tuple[int, str]]:
    """``(stage, field)`` pairs where the two tasks' ``D_i`` differ (same stage count assumed)."""
    out = set()
    for m, (za, zb) in enumerate(zip(a.procedural_states, b.procedural_states)):
        for field, va, vb in zip(("action", "entity_shape", "ee_orientation", "target_point"), za.key(), zb.key()):
            if va != vb:
                out.add((m, field))
    return out


def needed_stage(task: TaskSpec, seen: list[TaskSpec]) -> ProceduralState | None:
    """The first stage of ``task`` whose ``(action, ee_orientation, target_point)`` no seen task
    but at most one holds in some stage; ``None`` if every stage is common. Used for biased splits."""
    for z in task.procedural_states:
        holders = [s for s in seen if any(_procedure(y) == _procedure(z) for y in s.procedural_states)]
        if len(holders) <= 1:
            return z
    return None


def _procedure(z: ProceduralState) -> tuple[str, str, str]:
    return (z.action, z.ee_orientation, z.target_point)


def _validate(tasks: dict[str, TaskSpec]) -> None:
    seen = [t for t in tasks.values() if t.split == "seen"]
    for t in tasks.values():
        if t.variant_of is not None:
            base = tasks.get(t.variant_of)
            if base is None or base.num_stages != t.num_stages:
                raise CatalogError(f"variant {t.name!r}: variant_of {t.variant_of!r} is unknown or has another stage count")
            fields = {f for _, f in changed_fields(t, base)}
            if len(fields) != 1:
                raise CatalogError(f"variant {t.name!r} must differ from {base.name!r} in exactly one field, differs in {sorted(fields)}")
        if t.biased:
            z = needed_stage(t, seen)
            holders = [s.name for s in seen if z is not None and any(_procedure(y) == _procedure(z) for y in s.procedural_states)]
            if holders != [t.source_task]:
                raise CatalogError(f"biased task {t.name!r}: its needed procedure must be held by exactly its source, held by {holders}")
        if t.split == "unseen":
            src = tasks.get(t.source_task or "")
            if not t.rationale:
                raise CatalogError(f"unseen task {t.name!r} needs a one-line rationale for its source")
            if src is None or src.split != "seen":
                raise CatalogError(f"unseen task {t.name!r} needs a seen source_task, got {t.source_task!r}")
            if not {s.action for s in t.procedural_states} & {s.action for s in src.procedural_states}:
                raise CatalogError(f"unseen task {t.name!r} shares no stage action with its source {src.name!r}")
            keys = tuple(s.key() for s in t.procedural_states)
            for s in seen:
                # The declared source may share D_i (as table 4's upright bottle and glue both
                # are upright cylinders placed on a stand): the scene differs, the procedure not.
                if s.name != t.source_task and keys == tuple(z.key() for z in s.procedural_states):
                    raise CatalogError(f"unseen task {t.name!r} has the same D_i as seen task {s.name!r}")
        elif t.source_task is not None:
            raise CatalogError(f"{t.split} task {t.name!r} must not declare a source_task")


@lru_cache(maxsize=1)
def _load() -> tuple[dict[str, TaskSpec], dict[str, Any]]:
    """Read and check ``tasks.json`` and ``tracks.json`` (the tracks' table-4 rule included), once."""
    from .tracks import load_tracks

    tasks = _load_tasks()
    return tasks, load_tracks(_read_json("tracks.json"), tasks)


def _catalog() -> dict[str, TaskSpec]:
    return _load()[0]


def _tracks() -> dict[str, Any]:
    return _load()[1]


def _load_tasks() -> dict[str, TaskSpec]:
    data = _read_json("tasks.json")
    if data.get("catalog_version") != CATALOG_VERSION:
        raise CatalogError(
            f"data/tasks.json has catalog_version {data.get('catalog_version')!r}; this code reads {CATALOG_VERSION} "
            "(rebuild it with tools/build_catalog.py)"
        )
    para = (_read_json("instructions.json") or {}).get("paraphrases", {})
    tasks = {raw["name"]: _parse_task(raw, para) for raw in data["tasks"]}
    _validate(tasks)
    return tasks


def list_tasks(family: str | None = None, split: str | None = None) -> list[TaskSpec]:
    """All tasks, optionally only one family and/or split, sorted by name."""
    if split is not None:
        check_choice("split", split, SPLITS)
    if family is not None:
        family = family_name(family)
    return [
        t
        for t in _catalog().values()
        if (family is None or t.family == family) and (split is None or t.split == split)
    ]


def get_task(name: str) -> TaskSpec:
    """The task called ``name`` (also accepts its env id ``VLAPro/<name>-v0``).

    Anything else raises :class:`UnknownTaskError` (a ``KeyError``) with close names, if any.

    Example:
        >>> get_task("VLAPro/pick-place-v0").name
        'pick-place'
        >>> get_task(None)
        Traceback (most recent call last):
        ...
        vlapro_envs.errors.UnknownTaskError: unknown task None: a task is named by a string such as 'pick-place' or its env id 'VLAPro/pick-place-v0'
    """
    catalog = _catalog()
    if not isinstance(name, str):
        raise UnknownTaskError(
            f"unknown task {short_repr(name)}: a task is named by a string such as 'pick-place' "
            f"or its env id 'VLAPro/pick-place-v0'"
        )
    key = name
    if key.startswith(NAMESPACE + "/") and key.endswith("-v0"):
        key = key[len(NAMESPACE) + 1 : -3]
    if key in catalog:
        return catalog[key]
    family = next((f"{fam}-{sp}" for fam, splits in list_families().items() for sp in splits if key in (f"{fam}-{sp}", f"{fam.replace('_', '-')}-{sp}")), None)
    if family is not None:
        hint = f"; {family_env_id(*family.rsplit('-', 1))} is a family env (several tasks): see list_tasks(family=...)"
    else:
        close = difflib.get_close_matches(key, list(catalog), n=3) if len(key) <= 100 else []
        hint = f"; did you mean {close}?" if close else f"; see vlapro_envs.list_tasks() ({len(catalog)} tasks)"
    raise UnknownTaskError(f"unknown task {short_repr(name)}{hint}")


def list_families() -> dict[str, dict[str, list[str]]]:
    """``family -> split -> task names`` for every family (splits with no task are omitted)."""
    out: dict[str, dict[str, list[str]]] = {}
    for t in _catalog().values():
        out.setdefault(t.family, {}).setdefault(t.split, []).append(t.name)
    return out


def family_name(family: Any, families: Any = None) -> str:
    """The catalog's spelling of ``family``, which may be written with hyphens or underscores.

    Families are spelled ``pick_place`` in the catalog and ``pick-place`` in env ids; every
    function that takes a family name accepts both through this one rule. ``families`` are the
    names to match (default: :func:`list_families`); anything else raises
    :class:`~vlapro_envs.errors.ConfigError` naming the families (and the closest, if any).

    Example:
        >>> family_name("pick-place"), family_name("pick_place")
        ('pick_place', 'pick_place')
        >>> family_name("pick-plce")
        Traceback (most recent call last):
        ...
        vlapro_envs.errors.ConfigError: family is an unknown family; did you mean 'pick_place'? families are ['articulated', 'pick_place', 'press', 'pull', 'push', 'reach', 'relational', 'tool'] (hyphens or underscores); got 'pick-plce'
    """
    known = sorted(list_families() if families is None else families)
    if isinstance(family, str):
        key = family.strip().replace("-", "_")
        for name in known:
            if name.replace("-", "_") == key:
                return name
        close = difflib.get_close_matches(key, known, n=1) if len(key) <= 100 else []
    else:
        close = []
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise ConfigError("family", family, f"is an unknown family; {hint}families are {known} (hyphens or underscores)")


def schema_version() -> str:
    return SCHEMA_VERSION


def catalog_version() -> int:
    """The version of the task catalog (:data:`CATALOG_VERSION`; bumped whenever a ``D_i`` changes)."""
    return CATALOG_VERSION
