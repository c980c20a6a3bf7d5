"""A zero-shot procedural-state extractor: fields composed from the instruction, the stage read from the scene (VLA-Pro eq. 3).

:class:`ZeroShotExtractor` follows :class:`~vlapro_envs.policies.extractors.ProceduralStateExtractor`
and is trained on nothing. ``z_hat_t = E(O_t, l, H_<t)`` (VLA-Pro eq. 3, appendix A.1) is split in two:

* **From the instruction ``l``** (once per episode, in :meth:`ZeroShotExtractor.reset`): the
  instruction is cut into clauses ("pick up the block" / "set it down behind the blue marker"),
  each clause into a verb, an object and relation phrases ("behind the blue marker"). Each part is
  embedded by the text embedder and matched against short descriptions of every schema value
  (:data:`VALUE_TEXTS`, written once as data), after exact keyword rules where a word is
  unambiguous (:data:`KEYWORDS`; ``keywords=False`` turns them off, leaving the embedder alone).
  Because each phrase is matched on its own, the fields compose: "behind" gives ``back`` whatever
  object or landmark it comes with. The clauses become the episode's *plan*, a sequence of stages,
  each with a completion test written in the suite's predicate language
  (:mod:`vlapro_envs.predicates`): a pick ends when the object is grasped and lifted, a detour
  over an obstacle when it is lifted high, a detour around one when the object has moved.
* **From the scene ``O_t`` and the history ``H_<t``** (every call): the suite's predicates run on
  the observation's state vector (hand ``obs[0:3]``, gripper ``obs[3]``, object ``obs[4:7]``,
  goal ``obs[36:39]``) through :class:`StateView`; contacts, which the state cannot show, are read
  as "gripper closed with the hand at the object". Under a perceived-state wrapper those slots hold
  perceived values, so the row is *instruction + perceived state*; ``perception="proprio"`` reads
  only the hand and the gripper (the object is taken to be where the gripper closed and to move
  with the hand after), the row *instruction + proprioception*. The stage never goes back within an
  episode (as the suite's tracker), a window of recent observations is kept, and a relation that
  names no direction ("slide the window open", "close the drawer") takes the direction from the
  object to the goal in the scene.

``info`` is never read: the answer comes from the instruction and the observation only.

Example:
    >>> import numpy as np
    >>> from vlapro_envs.memory.embedders import FunctionEmbedder
    >>> flat = FunctionEmbedder(lambda texts: np.ones((len(texts), 4)) / 2, "flat")  # no semantics:
    >>> ex = ZeroShotExtractor(embedder=flat)                      # the keyword rules carry these words
    >>> ex.reset("Pick up the block and set it down behind the blue marker.")
    >>> [s.key() for s in ex.plan_states()]
    [('pick', 'cuboid', 'vertical', 'center'), ('place', 'cuboid', 'vertical', 'back')]
    >>> obs = np.zeros(39); obs[0:4] = [0, 0.6, 0.2, 1.0]; obs[4:7] = [0, 0.6, 0.02]
    >>> ex(obs, {}, []).action
    'pick'
    >>> obs[0:4] = [0, 0.6, 0.08, 0.4]; obs[4:7] = [0, 0.6, 0.05]    # closed on it, lifted 3 cm
    >>> ex(obs, {}, []).key()
    ('place', 'cuboid', 'vertical', 'back')
"""

from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError, check_bool, check_choice, check_int, check_number, short_repr
from vlapro_envs.predicates import parse_predicate
from vlapro_envs.schema import SCHEMA, SCORED_FIELDS, ProceduralState

from .extractors import ExtractorArgumentError, ExtractorStateError, as_state, image_of

__all__ = [
    "ZeroShotConfig",
    "ZeroShotExtractor",
    "StateView",
    "PlanStage",
    "VALUE_TEXTS",
    "KEYWORDS",
    "STAGE_TESTS",
    "PERCEPTIONS",
    "compose_plan",
    "split_instruction",
]

PERCEPTIONS = ("state", "proprio")
"""What the stage is read from: the state vector's object and goal slots (true or perceived), or the hand and gripper only."""

GOAL_DIRECTION = "goal_direction"
"""A pseudo target value: the relation names no direction, the scene's object-to-goal direction decides."""
DETOUR_SIDE = "detour_side"
"""A pseudo target value: the side of an obstacle a pushed object goes around, from the scene."""

# ----------------------------------------------------------------------------------------------
# Data: what each schema value means, in words (matched by the text embedder), and exact keywords.
# ----------------------------------------------------------------------------------------------

_T = tuple[str, ...]
VALUE_TEXTS: Mapping[str, Mapping[str, _T]] = MappingProxyType({
    "action": MappingProxyType({
        "pick": ("pick it up", "grab and lift it", "grasp it and raise it off the table"),
        "place": ("put it down", "place it there", "set it down", "drop it there", "lower it onto the spot"),
        "press": ("press the button", "press it down", "push a button in"),
        "push": ("push it", "shove it along the table", "slide it across the surface", "sweep it away",
                 "kick it", "close it by pushing"),
        "drag": ("drag it back toward you", "pull it along the table toward the robot"),
        "pull": ("pull it open", "pull it up", "pull it out", "open it by pulling"),
        "turn": ("turn it", "rotate it", "twist the knob"),
        "insert": ("insert it into the hole", "plug it in", "fit it inside"),
        "reach": ("reach the position", "move the hand to the point", "go to the goal position"),
    }),
    "entity_shape": MappingProxyType({
        "open_container": ("a bowl", "a bin", "a basket", "an open box", "a container"),
        "cuboid": ("a block", "a cube", "a box-shaped brick", "a rectangular block"),
        "spherical": ("a ball", "a sphere", "a round ball"),
        "handle": ("a handle", "a grip", "a lid with a handle", "a hammer"),
        "lying_cylindrical": ("a lying cylinder", "a pipe on its side", "a rolling pin"),
        "upright_cylindrical": ("a puck", "a mug", "a cup", "a can", "a bottle", "a thermos",
                                "an upright cylinder", "a disc"),
        "other": ("something else", "a point in space", "an unknown thing"),
        "button": ("a button", "a push button", "a switch"),
        "lever": ("a lever", "a lock lever", "a latch"),
        "dial": ("a dial", "a knob", "a rotary knob"),
        "drawer": ("a drawer",),
        "door": ("a door",),
        "window": ("a window", "a sliding window"),
        "faucet": ("a faucet", "a tap"),
        "peg": ("a peg", "a plug", "a pin"),
        "ring": ("a ring", "a round nut", "a hoop to put over a peg"),
        "plate": ("a plate", "a flat plate", "a flat disc-shaped plate"),
        "stick": ("a stick", "a rod", "a pole"),
    }),
    "ee_orientation": MappingProxyType({  # matched against the object's words: how the gripper meets it
        "vertical": ("a small low object on the table, held from above", "a puck", "a block",
                     "a handle or lever gripped from above", "a button pressed from above"),
        "horizontal": ("a tall or fixed object met from the side", "a mug", "a drawer, a door or a window",
                       "a flat plate slid along", "a rolling ball", "a dial or a faucet turned from the side"),
    }),
    "target_point": MappingProxyType({
        "front": ("in front of it", "at the front", "on the near side", "toward you"),
        "back": ("behind it", "at the back", "past it", "beyond it", "on the far side"),
        "left": ("to the left of it", "on the left side", "left of it"),
        "right": ("to the right of it", "on the right side", "right of it"),
        "center": ("at the goal", "on it", "at it", "to the target", "onto the spot", "in the middle of it"),
        "midpoint": ("halfway between", "at the midpoint"),
        "end": ("at the end", "off the edge", "at the tip", "at the far end"),
        "top": ("on top", "up on a shelf", "onto a raised stand", "over the top", "above it"),
        "rim": ("around the rim", "on the edge of the circle", "at the lip"),
        "inside": ("into the hole", "inside it", "into the net", "through the hoop", "into the bin"),
        "bottom": ("under it", "at the bottom", "below it", "underneath"),
        GOAL_DIRECTION: ("open", "closed", "shut", "sideways", "forward", "toward the other side",
                         "out of the way", "across"),
    }),
})
"""Short descriptions of every schema value (and of the pseudo target ``goal_direction``): a phrase
is given the value whose nearest description it is closest to (cosine of the text embeddings)."""

KEYWORDS: Mapping[str, tuple[tuple[str, str], ...]] = MappingProxyType({
    "action": (  # verb stems at the start of a clause
        (r"^(pick|grab|grasp|lift|take)", "pick"),
        (r"^(plac|put|set|drop|lay|stack|dunk|lower|rest|carry|bring|shelv)", "place"),
        (r"^(push|shov|nudg|slid|sweep|kick|knock|roll|brush|shift)", "push"),
        (r"^press", "press"), (r"^(pull|drag)", "pull"), (r"^(turn|rotat|twist)", "turn"),
        (r"^(insert|plug)", "insert"), (r"^(reach|go to)", "reach"), (r"^(shut|clos)", "push"),
    ),
    "entity_shape": (
        (r"\b(block|cube|brick)\b", "cuboid"), (r"\b(puck|mug|cup|can|bottle|thermos)\b", "upright_cylindrical"),
        (r"\b(ball|sphere)\b", "spherical"), (r"\b(bowl|bin|basket)\b", "open_container"),
        (r"\b(plate|drawer|door|window|button|lever|dial|faucet|peg|ring|stick|handle)\b", "="),
    ),
    "ee_orientation": ((r"\b(sweep|sweeps|sweeping|brush|brushes|kick|kicks|sideways)\b", "horizontal"),),
    "target_point": (
        (r"\b(behind|past|beyond)\b", "back"), (r"\bin front of\b", "front"), (r"\bleft\b", "left"),
        (r"\bright\b", "right"), (r"\b(into|inside|through)\b", "inside"), (r"\b(edge|end)\b", "end"),
        (r"\b(under|underneath|beneath)\b", "bottom"), (r"\bshel(f|ve|ves)\b", "top"),
        (r"\b(open|opened|closed|shut)\b", GOAL_DIRECTION),
        (r"\b(at|on|onto|to)( top of)? the (blue )?(goal|marker|target|dot|goal position)\b", "center"),
        (r"^(open|closed|shut|sideways|forward|across)$", GOAL_DIRECTION),
    ),
})
"""Exact keyword rules, tried before the embedder when ``keywords=True``: ``(regex, value)``; the
entity value ``"="`` means the matched word is itself the schema value."""

LEAVES_SURFACE = re.compile(r"\bhole\b")
"""Landmarks of a push that makes an object on the table drop out of its surface ("push the block into the hole"):
such a push sweeps it from the side (``horizontal``), as the seen sweep-into's annotation has it, whatever the
object; a push of an object already picked up is a carry and stays ``vertical``. Written from the seen tasks'
errors only (a development set): the unseen sweep's "off the edge" is left to the embedder on purpose."""

CARRY_ACTIONS = ("pick", "place", "insert")
"""Actions that carry a grasped object, from above in this suite (``vertical``, by rule)."""

STAGE_TESTS: Mapping[str, tuple[tuple, ...]] = MappingProxyType({
    "pick": (("grasped",), ("lifted", 0.01)),
    "over": (("lifted", 0.1),),
    "around": (("moved", "obj", 0.05),),
})
"""Completion tests of the stages a plan can hold, in the suite's predicate language (the catalog's
own tests for a pick, a lift over an obstacle and a push around one); every other stage is a final one."""

OBSTACLES = re.compile(r"\b(wall|obstacle|barrier|fence)\b")
_RELATION_HEADS = ("behind", "into", "inside", "onto", "on", "at", "to", "toward", "towards", "past", "around",
                   "over", "under", "underneath", "off", "out", "across", "along", "beside", "near", "through", "against",
                   "above", "below", "so", "sideways", "forward", "in", "open", "closed", "shut", "from", "with",
                   "left", "right", "until", "beneath", "farther", "beyond")
_PARTICLES = ("up", "down", "off", "out", "over", "away", "back", "in")
_OBJECT_WORDS = ("the", "a", "an", "it", "its", "this", "that")
_FILLERS = ("please", "could", "you", "first", "just", "then", "now", "also")
_DESTINATION_HEADS = ("onto", "into", "to", "toward", "towards", "on", "behind", "past", "beyond", "under",
                      "underneath", "beneath", "inside", "left", "right")
"""Heads of a relation that names where a carried object ends ("onto the shelf"): a pick clause with one is a carry."""
_ROBOT_WORDS = ("gripper", "hand", "fingers", "finger", "arm", "claw", "end-effector", "effector")
"""The robot's own parts: never the entity; a clause that moves one ("set the gripper against the disc") is an approach."""
_STATE_WORDS = {"closed": "push", "shut": "push"}
"""A goal state named as the clause's complement ("get the drawer closed"), and the act that reaches it (as the verb "close")."""
_SUBORDINATE = re.compile(r"\b(after|before|by|while)\s+(\w+)ing\b.*$")


# ----------------------------------------------------------------------------------------------
# The configuration
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ZeroShotConfig:
    """Settings of :class:`ZeroShotExtractor` (VLA-Pro eq. 3 without training).

    Args:
        perception: ``"state"``: the stage is read from the object and goal slots of the state
            vector (true or perceived); ``"proprio"``: from the hand and the gripper only.
        keywords: try the exact keyword rules (:data:`KEYWORDS`) before the embedder.
        window: how many recent observations the extractor keeps (its own part of ``H_<t``).
        grip_closed: gripper reading ``obs[3]`` below which the gripper counts as closed (1 = open).
        grasp_radius: hand-to-object distance (m) within which a closed gripper holds the object.
        lift_dz / over_dz / moved_dist: the thresholds of the pick, lift-over and push-around tests (m).
    """

    perception: str = "state"
    keywords: bool = True
    window: int = 16
    grip_closed: float = 0.75
    grasp_radius: float = 0.06
    lift_dz: float = 0.01
    over_dz: float = 0.1
    moved_dist: float = 0.05

    def __post_init__(self) -> None:
        check_choice("ZeroShotConfig.perception", self.perception, PERCEPTIONS)
        check_bool("ZeroShotConfig.keywords", self.keywords)
        check_int("ZeroShotConfig.window", self.window, low=1, high=10_000)
        check_number("ZeroShotConfig.grip_closed", self.grip_closed, low=0.0, high=1.0, low_open=True)
        for name in ("grasp_radius", "lift_dz", "over_dz", "moved_dist"):
            check_number(f"ZeroShotConfig.{name}", getattr(self, name), low=0.0, high=1.0, low_open=True)
        if self.over_dz <= self.lift_dz:
            raise ConfigError("ZeroShotConfig.over_dz", self.over_dz, f"must be above lift_dz={self.lift_dz}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ZeroShotConfig":
        return from_dict(cls, data)


# ----------------------------------------------------------------------------------------------
# The instruction: clauses, objects, relations; the plan
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Clause:
    """One clause of an instruction: ``verb`` ("pick up"), ``obj`` ("the block"), ``relations`` (["behind the blue marker"])."""

    text: str
    verb: str
    obj: str
    relations: tuple[str, ...]
    manner: str = ""


@dataclass(frozen=True)
class PlanStage:
    """One stage of the plan: its fields (``target_point`` may be a pseudo value the scene resolves) and its completion test."""

    subtask: str
    action: str
    entity_shape: str
    ee_orientation: str
    target_point: str
    test: str | None = None
    fallback_target: str = "center"


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+(?:-[a-z]+)?", text.lower())


def split_instruction(instruction: str) -> list[Clause]:
    """Clauses of an instruction: split at "and", "then", ";" and commas; each into verb, object and relation phrases.

    Example:
        >>> [(c.verb, c.obj, c.relations) for c in split_instruction("Push the puck around the wall to the goal.")]
        [('push', 'the puck', ('around the wall', 'to the goal'))]
    """
    out = []
    for part in re.split(r"\s*(?:,|;|\band\b|\bthen\b)\s*", instruction.lower()):
        sub = _SUBORDINATE.search(part)
        manner = sub.group(2) if sub else ""
        w = _words(_SUBORDINATE.sub("", part))  # "after picking it up", "by pushing it": manner, not a stage
        while w and w[0] in _FILLERS:
            w = w[1:]
        if not w:
            continue
        if out and (w[0] in _RELATION_HEADS or w[0] in _OBJECT_WORDS):  # "..., behind it": a relation of the clause before
            last = out.pop()
            out.append(Clause(f"{last.text} {' '.join(w)}", last.verb, last.obj, last.relations + (" ".join(w),), last.manner))
            continue
        verb, i = w[0], 1
        if len(w) > 1 and w[1] in _PARTICLES and (len(w) == 2 or w[2] in _OBJECT_WORDS):
            verb, i = f"{w[0]} {w[1]}", 2
        j = i + 1 if i < len(w) else i
        while j < len(w) and ((w[j] not in _RELATION_HEADS and w[j] not in _PARTICLES) or w[j - 1] in ("the", "a", "an")):
            j += 1
        obj = " ".join(w[i:j])
        rest = w[j:]
        while rest and rest[0] in _PARTICLES and rest[0] not in _RELATION_HEADS + ("off", "out", "over", "back"):
            rest = rest[1:]
        rels: list[list[str]] = []
        for k, x in enumerate(rest):
            prev = rest[k - 1] if k else ""
            if not rels or (x in _RELATION_HEADS and prev != "the"):
                rels.append([])
            rels[-1].append(x)
        out.append(Clause(" ".join(w), verb, obj, tuple(" ".join(r) for r in rels), manner))
    return out


class _Matcher:
    """Nearest schema value of a phrase: keyword rules first (when on), else the embedder over :data:`VALUE_TEXTS`."""

    _CACHE: dict[tuple[str, str], np.ndarray] = {}

    def __init__(self, embedder: Any, keywords: bool) -> None:
        self.embedder = embedder
        self.keywords = keywords
        self.eid = str(getattr(embedder, "id", repr(embedder)))

    def _vectors(self, texts: Sequence[str]) -> np.ndarray:
        todo = [t for t in dict.fromkeys(texts) if (self.eid, t) not in self._CACHE]
        if todo:
            from vlapro_envs.memory.embedders import embed_texts

            for t, v in zip(todo, embed_texts(self.embedder, todo)):
                self._CACHE[(self.eid, t)] = v
        return np.stack([self._CACHE[(self.eid, t)] for t in texts])

    def scores(self, field_name: str, phrase: str) -> dict[str, float]:
        """Cosine of ``phrase`` to each value's nearest description."""
        table = VALUE_TEXTS[field_name]
        texts = [d for v in table for d in table[v]]
        m = self._vectors([phrase, *texts])
        sims = m[1:] @ m[0]
        out, k = {}, 0
        for v in table:
            out[v] = float(sims[k:k + len(table[v])].max())
            k += len(table[v])
        return out

    def keyword(self, field_name: str, phrase: str) -> str | None:
        if not self.keywords:
            return None
        for pattern, value in KEYWORDS.get(field_name, ()):
            m = re.search(pattern, phrase)
            if m:
                return m.group(1) if value == "=" else value
        return None

    def best(self, field_name: str, phrase: str, *, exclude: Sequence[str] = ()) -> str:
        """The keyword rule's value, else the best-scoring value. A relation phrase ("to the right of the
        blue marker") is scored as itself plus its relation words alone ("to the right of"), so the
        landmark's words do not pull it toward another relation."""
        kw = self.keyword(field_name, phrase)
        if kw is not None and kw not in exclude:
            return kw
        s = self.scores(field_name, phrase)
        if field_name == "target_point":
            core = _relation_words(phrase)
            if core != phrase:
                s = {v: x + y for (v, x), y in zip(s.items(), self.scores(field_name, core).values())}
        s = {v: x for v, x in s.items() if v not in exclude}
        return max(s, key=s.get)


def _relation_words(phrase: str) -> str:
    """A relation phrase without its final landmark: "to the right of the blue marker" -> "to the right of"."""
    w = phrase.split()
    idx = [i for i, x in enumerate(w) if x in _OBJECT_WORDS]
    return " ".join(w[:idx[-1]]) if idx and idx[-1] > 0 else phrase


def compose_plan(instruction: str, embedder: Any, *, keywords: bool = True) -> tuple[PlanStage, ...]:
    """The plan of an instruction: one or two stages per clause, each field composed from the clause's words (VLA-Pro eq. 3, from ``l``).

    A pick clause gives a ``pick`` stage (ended by :data:`STAGE_TESTS` ``"pick"``); a clause that
    names an obstacle ("behind the wall", "around the wall") first gives a detour stage (over it
    for a carried object, around it for a pushed one); every clause then gives its main stage, whose
    target point is its last relation phrase that is not an obstacle's (the resting place is named
    last: "past the marker so it stops behind it").
    """
    match = _Matcher(embedder, keywords)
    clauses = split_instruction(instruction)
    if not clauses:
        raise ExtractorArgumentError(f"the instruction has no words to compose a procedural state from: {short_repr(instruction)}")
    plan: list[PlanStage] = []
    entity, obj_words = "other", []
    for c in clauses:
        action = match.best("action", f"{c.verb} {c.obj}".strip())
        named = match.keyword("action", c.verb) is not None
        if not named and c.manner:  # "move it ... by pushing it": the manner names the act
            action = match.best("action", c.manner)
        elif not named:  # "get the drawer closed": the goal state names the act
            action = next((_STATE_WORDS[r.split()[0]] for r in c.relations if r.split()[0] in _STATE_WORDS), action)
        words = [w for w in c.obj.split() if w not in _OBJECT_WORDS]
        if words and set(words) <= set(_ROBOT_WORDS):  # "set the gripper against the disc": an approach to the landmark
            action = "reach"
            words = [w for w in (c.relations[-1].split()[1:] if c.relations else []) if w not in _OBJECT_WORDS]
        if words and c.obj.split()[0] != "it":  # "leave it sitting on ...": "it" is the object; the rest is no new one
            obj_words = words
            entity = match.best("entity_shape", " ".join(obj_words))
        kw = match.keyword("ee_orientation", f"{c.text} {c.manner}")
        if action in CARRY_ACTIONS:
            orient = "vertical"  # a carried object is held from above in this suite (structural, not a keyword)
        else:
            orient = kw or match.best("ee_orientation", " ".join(obj_words) or entity.replace("_", " "))
        relations = [r for r in c.relations if not OBSTACLES.search(r)]
        obstacle = [r for r in c.relations if OBSTACLES.search(r)]
        if action == "pick" and any(r.split()[0] in _DESTINATION_HEADS for r in relations):
            action = "place"  # "lift it onto the shelf": a carry, so a place there (its pick is implied below)
        if action == "pick" and not relations:
            target = "center"  # a pick acts at the object's centre unless the clause names a part
        elif relations:
            target = match.best("target_point", relations[-1])
        else:
            target = match.keyword("target_point", c.verb) or GOAL_DIRECTION  # "shelve it": the verb names the place
        if action == "push" and target in ("top", "bottom"):
            target = GOAL_DIRECTION  # a push slides on the table: "under the machine" is where it ends, the scene gives the way
        if (action == "push" and kw is None and relations and LEAVES_SURFACE.search(relations[-1])
                and not any(s.action == "pick" for s in plan)):
            orient = "horizontal"  # "push the block into the hole": a push that drops the object out of the table sweeps it from the side
        fallback = match.best("target_point", relations[-1] if relations else c.text, exclude=(GOAL_DIRECTION,))
        if action == "place" and plan and plan[-1].action == "push":  # "push it past the marker and leave it behind it"
            plan[-1] = PlanStage(plan[-1].subtask, "push", entity, plan[-1].ee_orientation, target, None, fallback)
            continue
        carried = action in ("pick", "place", "insert") or (obstacle and any(s.action == "pick" for s in plan))
        if carried and action != "pick" and not any(s.action == "pick" for s in plan):
            plan.append(PlanStage(f"pick up {c.obj}", "pick", entity, "vertical", "center", "pick"))  # implied: carried things are picked first
        if action == "pick" and not any(s.action == "pick" for s in plan):
            plan.append(PlanStage(c.text, "pick", entity, "vertical", "center" if obstacle else target, "pick", fallback))
        if obstacle and carried:
            if not any(s.test == "over" for s in plan):
                plan.append(PlanStage(f"lift the object {obstacle[0]}", "place", entity, "vertical", "top", "over"))
            if action == "pick":
                action = "place"  # "lift it over the wall to the goal": the carry ends with a place
            elif not relations:
                continue
        elif obstacle:
            plan.append(PlanStage(f"{c.verb} {c.obj} {obstacle[0]}", action, entity, orient, DETOUR_SIDE, "around",
                                  match.best("target_point", obstacle[0], exclude=(GOAL_DIRECTION,))))
        if action == "pick" or (action == "reach" and len(clauses) > 1):
            continue  # one pick per carry; an approach belongs to the stage it serves (the schema's rule)
        if plan and plan[-1].action == action and plan[-1].test is None:
            plan.pop()  # one stage per action: "grasp it, lift it, and leave it ..." is one pick and one place
        plan.append(PlanStage(c.text, action, entity, orient, target, None, fallback))
    if plan and plan[-1].test == "over":
        last = plan[-1]
        plan.append(PlanStage("place it at the goal", "place", last.entity_shape, "vertical", "center"))
    if not plan:
        plan.append(PlanStage(instruction[:200], "reach", entity, "vertical", "center"))
    return tuple(plan)


# ----------------------------------------------------------------------------------------------
# The scene: the suite's predicates on the state vector
# ----------------------------------------------------------------------------------------------
class StateView:
    """What :mod:`vlapro_envs.predicates` reads (``points``, ``info``, ``grasped()``, ``touching()``), from state vectors only.

    ``perception="state"``: ``hand`` = obs[0:3], ``obj`` = obs[4:7], ``obj2`` = obs[11:14], ``goal`` =
    obs[36:39], and their values at the episode's first observation (``*_init``); grasped = gripper
    closed (obs[3] < ``grip_closed``) with the hand within ``grasp_radius`` of the object.
    ``perception="proprio"``: only obs[0:4]; the object is taken to be where the gripper first closed
    (``obj_init``) and to move with the hand while it stays closed; before that it is unknown (NaN:
    no test on it holds). ``info`` is empty: no simulator answer is read.
    """

    def __init__(self, config: ZeroShotConfig) -> None:
        self.config = config
        self.info: dict[str, Any] = {}
        self.points: dict[str, np.ndarray] = {}
        self._closed_at: np.ndarray | None = None
        self._grip = 1.0
        self._first = True

    def update(self, obs: np.ndarray) -> None:
        c, p = self.config, self.points
        self._grip = float(obs[3])
        closed = self._grip < c.grip_closed
        p["hand"] = obs[0:3].astype(np.float64)
        nan = np.full(3, np.nan)
        if c.perception == "state":
            p["obj"], p["obj2"], p["goal"] = (obs[4:7].astype(np.float64), obs[11:14].astype(np.float64),
                                              obs[36:39].astype(np.float64))
            if self._first:
                for k in ("hand", "obj", "obj2"):
                    p[k + "_init"] = p[k].copy()
        else:
            if self._first:
                p["hand_init"] = p["hand"].copy()
            if closed and self._closed_at is None:
                self._closed_at = p["hand"].copy()
            p["obj_init"] = nan if self._closed_at is None else self._closed_at
            p["obj"] = p["hand"] if closed and self._closed_at is not None else p["obj_init"]
            p["obj2"] = p["obj2_init"] = p["goal"] = nan
        self._first = False

    def grasped(self) -> bool:
        if self._grip >= self.config.grip_closed:
            return False
        d = self.points["hand"] - self.points["obj"]
        return bool(np.all(np.isfinite(d)) and float(np.linalg.norm(d)) <= self.config.grasp_radius)

    def touching(self) -> bool:
        d = self.points["hand"] - self.points["obj"]
        return bool(np.all(np.isfinite(d)) and float(np.linalg.norm(d)) <= self.config.grasp_radius)


def _compile(name: str, config: ZeroShotConfig) -> Callable[[StateView], bool]:
    thresholds = {"lifted": {"pick": config.lift_dz, "over": config.over_dz}, "moved": {"around": config.moved_dist}}
    tests = []
    for spec in STAGE_TESTS[name]:
        spec = list(spec)
        if spec[0] == "lifted":
            spec[1] = thresholds["lifted"][name]
        elif spec[0] == "moved":
            spec[2] = thresholds["moved"][name]
        pred = parse_predicate(spec)  # checked against the suite's predicate language
        if pred.kind in ("grasped", "touching"):  # contacts: the state's stand-in (StateView), not MuJoCo's contact list
            tests.append(getattr(StateView, pred.kind))
        else:
            tests.append(pred.compile())

    def test(v: StateView) -> bool:
        with np.errstate(invalid="ignore"):
            return all(t(v) for t in tests)

    return test


# ----------------------------------------------------------------------------------------------
# The extractor
# ----------------------------------------------------------------------------------------------
class ZeroShotExtractor:
    """``z_hat_t = E(O_t, l, H_<t)`` (VLA-Pro eq. 3) with no training: instruction words for the fields, the scene for the stage.

    See the module docstring. ``embedder``: any text embedder (``texts -> unit vectors``); default
    :class:`vlapro_envs.memory.MiniLMEmbedder` (built on first use). ``config``: a
    :class:`ZeroShotConfig` or its dict; keyword arguments override its fields.
    ``reset(instruction)`` composes the plan; each call reads the state vector (``obs`` itself, or
    ``obs["state"]`` of a Dict observation), advances the stage while its completion test holds,
    and never goes back, nor behind the furthest plan stage the given history already holds.
    """

    def __init__(self, embedder: Any = None, config: ZeroShotConfig | Mapping[str, Any] | None = None, **overrides: Any) -> None:
        if config is None:
            config = ZeroShotConfig()
        elif isinstance(config, Mapping):
            config = ZeroShotConfig.from_dict(config)
        elif not isinstance(config, ZeroShotConfig):
            raise ExtractorArgumentError(f"config must be a ZeroShotConfig or a mapping, got {type(config).__name__}")
        if overrides:
            config = ZeroShotConfig.from_dict({**config.__dict__, **overrides})
        if embedder is None:
            from vlapro_envs.memory.embedders import MiniLMEmbedder

            embedder = MiniLMEmbedder()
        if not callable(embedder):
            raise ExtractorArgumentError(f"embedder must be callable (texts -> vectors), got {type(embedder).__name__}")
        self.config = config
        self.embedder = embedder
        self.instruction: str | None = None
        self.plan: tuple[PlanStage, ...] = ()
        self.stage = 0
        self.frames: deque = deque(maxlen=config.window)
        self._plans: dict[str, tuple[PlanStage, ...]] = {}

    def reset(self, instruction: str) -> None:
        """Start an episode: compose the plan from ``instruction`` (memoised per text) and forget the scene."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise ExtractorArgumentError(f"instruction must be a non-empty string, got {short_repr(instruction)}")
        if instruction not in self._plans:
            self._plans = {**self._plans, instruction: compose_plan(instruction, self.embedder, keywords=self.config.keywords)}
        self.instruction = instruction
        self.plan = self._plans[instruction]
        self._tests = [None if s.test is None else _compile(s.test, self.config) for s in self.plan]
        self.stage = 0
        self.view = StateView(self.config)
        self.frames = deque(maxlen=self.config.window)  # new objects: a copy.copy of this extractor shares nothing live

    def plan_states(self) -> list[ProceduralState]:
        """The plan's states with pseudo target points resolved by their instruction-only fallback."""
        return [self._state(s, None) for s in self.plan]

    def _state_vector(self, obs: Any) -> np.ndarray:
        if isinstance(obs, Mapping):
            obs = obs.get("state")
        if image_of(obs) is not None or obs is None:
            raise ExtractorArgumentError("ZeroShotExtractor reads a state vector (obs, or obs['state'] of a Dict "
                                         "observation); this observation has none")
        x = np.asarray(obs, dtype=np.float64).reshape(-1)
        need = 39 if self.config.perception == "state" else 4
        if x.size < need or not np.all(np.isfinite(x[:need])):
            raise ExtractorArgumentError(f"the state vector must hold {need} finite values (Meta-World's layout), got "
                                         f"shape {np.shape(obs)}")
        return x

    def _target(self, s: PlanStage) -> str:
        p = self.view.points
        if s.target_point not in (GOAL_DIRECTION, DETOUR_SIDE):
            return s.target_point
        obj = p.get("obj_init")  # the direction the instruction means is the one at the episode's start
        goal = p.get("goal")
        if obj is None or goal is None or not (np.all(np.isfinite(obj)) and np.all(np.isfinite(goal))):
            return s.fallback_target
        dx, dy = float(goal[0] - obj[0]), float(goal[1] - obj[1])
        if s.target_point == DETOUR_SIDE or abs(dx) > abs(dy):
            return "right" if dx > 0 else "left"
        return "back" if dy > 0 else "front"

    def _state(self, s: PlanStage, view: StateView | None) -> ProceduralState:
        target = self._target(s) if view is not None else (
            s.target_point if s.target_point not in (GOAL_DIRECTION, DETOUR_SIDE) else s.fallback_target)
        return ProceduralState(s.subtask[:200], s.action, s.entity_shape, s.ee_orientation, target)

    def __call__(self, obs: Any, info: Mapping[str, Any], history: Sequence[ProceduralState]) -> ProceduralState:
        if self.instruction is None:
            raise ExtractorStateError("ZeroShotExtractor was called before reset(instruction)")
        x = self._state_vector(obs)
        self.frames.append(x)
        self.view.update(x)
        keys = [self._state(s, self.view).key() for s in self.plan]
        for h in history:  # H_<t: a stage the episode's query states already reached is not gone back from
            k = as_state(h, "history entry").key()
            if k in keys[self.stage + 1:]:
                self.stage = keys.index(k, self.stage + 1)
        while self.stage < len(self.plan) - 1 and self._tests[self.stage] is not None and self._tests[self.stage](self.view):
            self.stage += 1
        return self._state(self.plan[self.stage], self.view)

    def __repr__(self) -> str:
        return f"ZeroShotExtractor(perception={self.config.perception!r}, keywords={self.config.keywords})"
