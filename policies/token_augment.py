"""Training augmentations of the token extractor (issue 38, item 2): recombined instructions, symmetries of the table plane.

* :func:`recombinations`: seen instructions cut into verb, object and relation phrases by the zero-shot
  extractor's :func:`~vlapro_envs.policies.zero_shot_extractor.split_instruction`, recombined across tasks
  and with the zero-shot's value descriptions (:data:`~vlapro_envs.policies.zero_shot_extractor.VALUE_TEXTS`),
  each with the labels its phrases give (its keyword rules, :data:`~vlapro_envs.policies.zero_shot_extractor.KEYWORDS`).
* :func:`plane_symmetries`: the 8 symmetries of the square on a sample's x/y features and its
  direction-valued target point, for instructions whose direction only the scene gives ("close the window").

Used by :meth:`vlapro_envs.policies.token_extractor.TokenExtractor.fit`; no torch here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from vlapro_envs.schema import SCHEMA, ProceduralState

from .zero_shot_extractor import GOAL_DIRECTION, KEYWORDS, VALUE_TEXTS, split_instruction

__all__ = ["Recombination", "recombinations", "plane_symmetries", "direction_codes", "templates", "DIRECTIONS"]


DIRECTIONS = {"right": (1, 0), "left": (-1, 0), "back": (0, 1), "front": (0, -1)}
"""Target points that are a direction in the table plane (x to the right, y away from the robot)."""


def plane_symmetries(feats: np.ndarray, x_cols: Sequence[int], y_cols: Sequence[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The 8 symmetries of the square applied to the feature columns ``x_cols``/``y_cols`` (paired), and to the
    target point's directions: (transformed features per symmetry, target-code map per symmetry); symmetry 0 is
    the identity."""
    views, maps = [], []
    codes = {v: i for i, v in enumerate(SCHEMA["target_point"])}
    by_vec = {vec: name for name, vec in DIRECTIONS.items()}
    for swap in (False, True):
        for fx in (1, -1):
            for fy in (1, -1):
                v = feats.copy()
                x, y = feats[:, list(x_cols)], feats[:, list(y_cols)]
                if swap:
                    x, y = y, x
                v[:, list(x_cols)], v[:, list(y_cols)] = fx * x, fy * y
                m = np.arange(len(SCHEMA["target_point"]))
                for name, (dx, dy) in DIRECTIONS.items():
                    if swap:
                        dx, dy = dy, dx
                    m[codes[name]] = codes[by_vec[(fx * dx, fy * dy)]]
                views.append(v)
                maps.append(m)
    return views, maps


def direction_codes(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """The direction-valued target point (code in SCHEMA) of offsets ``(dx, dy)`` in the table plane, as the
    zero-shot extractor resolves a goal direction: the larger component decides, its sign the side."""
    codes = {v: i for i, v in enumerate(SCHEMA["target_point"])}
    side_x = np.where(dx > 0, codes["right"], codes["left"])
    side_y = np.where(dy > 0, codes["back"], codes["front"])
    return np.where(np.abs(dx) > np.abs(dy), side_x, side_y)

@dataclass(frozen=True)
class Recombination:
    """One recombined instruction of a seen task (``template``): its text and the labels it changes.

    ``entity``: the entity of every stage; ``orientation``: of the push stages (``None``: the
    template's); ``target``: of every non-pick stage (``None``: the template's;
    :data:`~vlapro_envs.policies.zero_shot_extractor.GOAL_DIRECTION`: the scene's direction).
    """

    template: str
    text: str
    entity: str
    orientation: str | None
    target: str | None


_ARTICLE = re.compile(r"^(a|an)\s+")
_PICK_VERBS = ("pick up", "grab", "grasp", "lift")
_PLACE_VERBS = ("place it", "put it", "set it down", "put it down", "drop it", "lower it")
_LANDMARKS = ("the blue marker", "the goal", "it")


def _push_verbs() -> tuple[str, ...]:
    """First words of the push descriptions that the push keyword rule reads as a push (not "close": a goal direction)."""
    rule = dict((v, p) for p, v in KEYWORDS["action"] if v == "push")["push"]
    verbs = [d.split()[0] for d in VALUE_TEXTS["action"]["push"]]
    return tuple(dict.fromkeys(v for v in verbs if re.search(rule, v) and not v.startswith("clos")))


def _horizontal_verb(text: str) -> bool:
    return any(re.search(p, text) and v == "horizontal" for p, v in KEYWORDS["ee_orientation"])


def _push_orientation(noun_phrase: str) -> str | None:
    """How a pushed object is met, from the zero-shot's orientation descriptions that name its head noun."""
    words = noun_phrase.split()
    head = words[-1] if words else ""
    hits = {v for v, descs in VALUE_TEXTS["ee_orientation"].items() for d in descs if head in re.findall(r"[a-z]+", d)}
    return hits.pop() if len(hits) == 1 else None


def _is_goal_direction(phrase: str) -> bool:
    return any(re.search(p, phrase) and v == GOAL_DIRECTION for p, v in KEYWORDS["target_point"])


@dataclass(frozen=True)
class _Template:
    task: str
    kind: str  # "carry" or "push"
    verb: str
    obj: str
    relation: str  # "" when the instruction names none or a goal direction
    rest: str  # the last clause's relation words as written (a goal direction's "open" included)
    entity: str
    orientation: str
    target: str


def templates(entries: Sequence[tuple[str, str, Sequence[ProceduralState]]]) -> list[_Template]:
    """One template per distinct (task, instruction) whose parse names an object."""
    out, seen = [], set()
    for task, instruction, states in entries:
        if (task, instruction) in seen:
            continue
        seen.add((task, instruction))
        clauses = split_instruction(instruction)
        if not clauses or not states:
            continue
        carry = any(s.action == "pick" for s in states)
        last = states[-1]
        final = clauses[-1]
        rest = " ".join(final.relations)
        rel = "" if (_is_goal_direction(rest) or not final.relations) else rest
        obj = next((c.obj for c in clauses if c.obj and c.obj not in ("it", "them")), "")
        if not obj:
            continue
        out.append(_Template(task, "carry" if carry else "push", clauses[0].verb, obj, rel, rest, last.entity_shape,
                             last.ee_orientation, last.target_point))
    return out


def _lexicons(templates: Sequence[_Template]):
    objects: dict[str, tuple[str, str | None]] = {}
    for t in templates:
        objects.setdefault(t.obj, (t.entity, _push_orientation(t.obj)))
    for value, descs in VALUE_TEXTS["entity_shape"].items():
        if value == "other":
            continue
        for d in descs:
            phrase = "the " + _ARTICLE.sub("", d)
            objects.setdefault(phrase, (value, _push_orientation(phrase)))
    relations: dict[str, str] = {}
    for t in templates:
        if t.relation:
            relations.setdefault(t.relation, t.target)
    for value, descs in VALUE_TEXTS["target_point"].items():
        if value == GOAL_DIRECTION:
            continue
        for d in descs:
            for lm in _LANDMARKS:
                phrase = re.sub(r"\bit$", lm, d)
                relations.setdefault(phrase, value)
    return objects, relations


_GD_PHRASES = VALUE_TEXTS["target_point"][GOAL_DIRECTION]


def recombinations(entries: Sequence[tuple[str, str, Sequence[ProceduralState]]], n_per_task: int, seed: int,
                   gd_prob: float = 0.25) -> list[Recombination]:
    """Recombined instructions of seen tasks, ``n_per_task`` per task; ``entries``: ``(task, instruction,
    D_i)`` of the training demonstrations (every distinct instruction is a template).

    Object phrases come from the seen instructions (cut by
    :func:`~vlapro_envs.policies.zero_shot_extractor.split_instruction`) and the zero-shot's entity
    descriptions; relation phrases from the seen instructions and its target-point descriptions
    (landmarks "the blue marker", "the goal", "it"); push verbs from its push descriptions. A carry
    (pick and place) recombines pick verb, object, place verb and relation; a push recombines verb,
    object and relation, its orientation horizontal for a sweeping or kicking verb (the zero-shot's
    keyword rule) and else the object's (its orientation descriptions; an object they do not place
    is not used in a push). A push whose template names no relation or a goal direction ("close the
    drawer") keeps its words but the object's, and a push is given, with probability ``gd_prob``, one of
    the zero-shot's goal-direction phrases ("sideways", "out of the way") as its relation: both have
    ``target=GOAL_DIRECTION``, the direction from the object's start to the goal in the scene (the
    trainer reads it from each sample's state). Seeded: the same arguments give the same list.
    """
    tmpls = templates(entries)
    objects, relations = _lexicons(tmpls)
    obj_names, rel_names = sorted(objects), sorted(relations)
    push_objs = [o for o in obj_names if objects[o][1] is not None]
    push_verbs = _push_verbs()
    rng = np.random.default_rng(seed)
    out: list[Recombination] = []
    by_task: dict[str, list[_Template]] = {}
    for t in tmpls:
        by_task.setdefault(t.task, []).append(t)
    seen_texts: set[str] = set()
    for task in sorted(by_task):
        made = 0
        for _ in range(n_per_task * 4):
            if made >= n_per_task:
                break
            t = by_task[task][rng.integers(len(by_task[task]))]
            swap_rel = bool(t.relation) and rng.random() < 0.8
            rel = rel_names[rng.integers(len(rel_names))] if swap_rel else t.relation
            target = relations[rel] if swap_rel else None
            if t.kind == "carry":
                obj = obj_names[rng.integers(len(obj_names))]
                text = f"{_PICK_VERBS[rng.integers(len(_PICK_VERBS))]} {obj} and {_PLACE_VERBS[rng.integers(len(_PLACE_VERBS))]} {rel}"
                orient = None
            else:
                obj = push_objs[rng.integers(len(push_objs))] if push_objs else t.obj
                verb = push_verbs[rng.integers(len(push_verbs))] if push_verbs else t.verb
                if not t.relation:  # "close the drawer", "slide the window open": keep its words, swap the object only
                    verb, rel, target = t.verb, t.rest, GOAL_DIRECTION
                elif rng.random() < gd_prob:  # "shove the block sideways": the direction is the scene's
                    rel, target = _GD_PHRASES[rng.integers(len(_GD_PHRASES))], GOAL_DIRECTION
                text = f"{verb} {obj} {rel}".strip()
                po = objects[obj][1]
                orient = "horizontal" if _horizontal_verb(text) else po
                if orient is None:
                    continue
            text = re.sub(r"\s+", " ", text).strip() + "."
            if text in seen_texts:
                continue
            seen_texts.add(text)
            made += 1
            out.append(Recombination(t.task, text[0].upper() + text[1:], objects[obj][0], orient, target))
    return out
