"""Which tasks a LeRobot ``--env.task`` names: tasks, families, family splits, tracks and task sets.

``lerobot-eval --env.type=vlapro --env.task=SPEC`` evaluates every task ``SPEC`` names, one
LeRobot *task group* per comma-separated part, so its ``eval_info.json`` reports success per task
(``per_task``), per part (``per_group``: a family's rate) and overall. A part is, tried in this
order:

* a task name (``pick-place``) or its env id (``VLAPro/pick-place-v0``): the group is the task;
  (groups name output folders, so a family split's group is spelt ``press-unseen``, as its env id)
* a family, spelled with ``_`` or ``-`` (``pick_place``, ``pick-place`` is the task), alone (every
  split: seen, unseen, pretrain, in that order) or with a split (``press/unseen``; also a
  family-split env id, ``VLAPro/press-unseen-v0``);
* a track's family (``paper``, ``paper/unseen``: the track's seen or unseen tasks);
* a task set of ``data/tracks.json`` (``relational-unseen``; :func:`vlapro_envs.tracks.task_set`).

Example:
    >>> resolve_task_groups("reach,press/unseen")["press-unseen"]
    ('button-press-wall', 'door-lock', 'handle-press-side')
"""

from __future__ import annotations

from typing import Any

from vlapro_envs.catalog import SPLITS
from vlapro_envs.errors import ConfigError

__all__ = ["resolve_task_groups", "TaskSpecError", "SPLIT_ORDER"]

SPLIT_ORDER = SPLITS  # the catalog's own order
"""The order a family's splits are listed in when a part names the family alone."""


class TaskSpecError(ConfigError):
    """A ``--env.task`` part that names no task, family, track or task set (the message lists them)."""


def _families() -> dict[str, dict[str, list[str]]]:
    from vlapro_envs import list_families
    from vlapro_envs.tracks import track_families

    return {**list_families(), **track_families()}


def _task_set(name: str) -> tuple[str, ...] | None:
    from vlapro_envs.tracks import UnknownTrackError, task_set

    try:
        return tuple(task_set(name))
    except UnknownTrackError:
        return None


def _one(part: str, tasks: dict[str, Any], families: dict[str, dict[str, list[str]]]) -> tuple[str, tuple[str, ...]]:
    name = part[len("VLAPro/"):] if part.startswith("VLAPro/") else part
    if name.endswith("-v0"):
        name = name[: -len("-v0")]
    if name in tasks:
        return name, (name,)
    fam, _, split = name.partition("/")
    if not split:  # a family-split env id: press-unseen
        for s in SPLIT_ORDER:
            if name.endswith("-" + s) and name[: -len(s) - 1].replace("-", "_") in families:
                fam, split = name[: -len(s) - 1], s
    fam_key = fam.replace("-", "_") if fam.replace("-", "_") in families else fam
    if fam_key in families:
        splits = families[fam_key]
        if split:
            if split not in splits:
                raise TaskSpecError(f"--env.task part {part!r}", part,
                                    f"names split {split!r} of family {fam_key!r}, which has splits {sorted(splits)}")
            return f"{fam_key}-{split}", tuple(splits[split])  # a path-safe group name, as the env id spells it
        return fam_key, tuple(t for s in SPLIT_ORDER for t in splits.get(s, ()))
    named = _task_set(name)
    if named is not None:
        return name, named
    raise TaskSpecError(
        f"--env.task part {part!r}", part,
        "must be a task (see `vlapro tasks`), a family or family/split (" + ", ".join(sorted(families))
        + f"; splits {list(SPLIT_ORDER)}), or a task set of data/tracks.json (e.g. 'relational-unseen')",
    )


def resolve_task_groups(spec: Any) -> dict[str, tuple[str, ...]]:
    """``group -> task names`` for a comma-separated ``spec``, groups in the order written.

    Raises :class:`TaskSpecError` (a ``ValueError``) for an empty spec, an unknown part or a part
    written twice.
    """
    from vlapro_envs import list_tasks

    if not isinstance(spec, str) or not spec.strip():
        raise TaskSpecError("--env.task", spec, "must name at least one task, family, track or task set, e.g. 'pick-place' or 'press/unseen'")
    tasks = {t.name: t for t in list_tasks()}
    families = _families()
    groups: dict[str, tuple[str, ...]] = {}
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        group, names = _one(part, tasks, families)
        if group in groups:
            raise TaskSpecError("--env.task", spec, f"names {group!r} twice")
        groups[group] = names
    if not groups:
        raise TaskSpecError("--env.task", spec, "must name at least one task")
    return groups
