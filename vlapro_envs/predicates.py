"""Simulator predicates that the task catalog composes into stage-completion tests.

A handful of facts read from the MuJoCo state, never from the acting policy:

============  =========================================  ========================================
kind          arguments (JSON list after the name)       true when
============  =========================================  ========================================
``near``      ``a, b, radius[, axes]``                   ``|a - b|`` over ``axes`` <= ``radius``
``grasped``   (none)                                     both finger pads touch one object body
``touching``  (none)                                     the hand (pads or claws) touches an object
``lifted``    ``dz``                                     ``obj.z - obj_init.z >= dz``
``moved``     ``point, dist[, axes]``                    ``|point - point_init|`` over axes >= dist
``joint``     ``name, delta``                            ``sign(delta) * (q - q0) >= |delta|``
``success``   (none)                                     Meta-World's own success check holds
============  =========================================  ========================================

Points: ``hand`` (obs[0:3]), ``obj`` (obs[4:7]), ``obj2`` (obs[11:14]), ``goal`` (the task's
target position), and the values each had at reset: ``hand_init``, ``obj_init``, ``obj2_init``.
Axes are a string over ``"xyz"`` (default all three).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from vlapro_envs.errors import VLAProError

__all__ = ["Predicate", "SimView", "PREDICATE_KINDS", "POINTS", "parse_predicate", "PredicateError"]


class PredicateError(VLAProError, ValueError):
    """A predicate spec breaks the predicate language: unknown kind or point, bad axes or arguments."""

POINTS = ("hand", "obj", "obj2", "goal", "hand_init", "obj_init", "obj2_init")
_EMPTY = np.zeros(0, dtype=np.int32)
_AXES = {"x": 0, "y": 1, "z": 2}


class SimView:
    """What the predicates read from one Meta-World env: positions, contacts, joints.

    Built once per env (it resolves geom and joint ids); :meth:`update` is called on every
    reset and step with the fresh observation and Meta-World's evaluation ``info``.
    """

    def __init__(self, mw_env: Any) -> None:
        self.env = mw_env
        model = mw_env.model
        base = model.body("base").id
        table = model.body("tablelink").id
        mocap = model.body("mocap").id
        root = model.body_rootid
        body_of_geom = model.geom_bodyid
        self._geom_root = root[body_of_geom]
        self._is_object_geom = ~np.isin(self._geom_root, [0, base, table, mocap])
        hand_body = model.body("hand").id
        hand_bodies = {hand_body} | {
            b for b in range(model.nbody) if self._is_descendant(model, b, hand_body)
        }
        self._is_hand_geom = np.isin(body_of_geom, sorted(hand_bodies))
        self._left_pad = np.zeros(model.ngeom, dtype=bool)
        self._left_pad[model.geom("leftpad_geom").id] = True
        self._right_pad = np.zeros(model.ngeom, dtype=bool)
        self._right_pad[model.geom("rightpad_geom").id] = True
        self._joint_cache: dict[str, int] = {}
        self.points: dict[str, np.ndarray] = {}
        self.info: dict[str, Any] = {}
        self._contacts: tuple[np.ndarray, np.ndarray] | None = None
        self._init_q: dict[str, float] = {}

    @staticmethod
    def _is_descendant(model: Any, body: int, ancestor: int) -> bool:
        while body != 0:
            if body == ancestor:
                return True
            body = int(model.body_parentid[body])
        return False

    def update(self, obs: np.ndarray, info: dict[str, Any], *, reset: bool = False) -> None:
        p = self.points
        p["hand"] = obs[0:3]
        p["obj"] = obs[4:7]
        p["obj2"] = obs[11:14]
        p["goal"] = np.asarray(self.env._target_pos, dtype=np.float64)
        if reset:
            p["hand_init"] = obs[0:3].copy()
            p["obj_init"] = obs[4:7].copy()
            p["obj2_init"] = obs[11:14].copy()
            self._init_q = {}
        self.info = info
        self._contacts = None

    # -- contacts ---------------------------------------------------------------------------
    def _contact_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        if self._contacts is None:
            if self.env.data.ncon == 0:
                self._contacts = (_EMPTY, _EMPTY)
            else:
                pairs = self.env.data.contact.geom  # (ncon, 2), one accessor call
                self._contacts = (pairs[:, 0], pairs[:, 1])
        return self._contacts

    def object_roots_touched_by(self, geoms: np.ndarray | Sequence[int]) -> set[int]:
        """Root bodies of the objects in contact with any geom whose mask in ``geoms`` is set."""
        g1, g2 = self._contact_pairs()
        if len(g1) == 0:
            return set()
        a = geoms[g1] & self._is_object_geom[g2]
        b = geoms[g2] & self._is_object_geom[g1]
        return set(self._geom_root[g2[a]].tolist()) | set(self._geom_root[g1[b]].tolist())

    def grasped(self) -> bool:
        left = self.object_roots_touched_by(self._left_pad)
        if not left:
            return False
        return bool(left & self.object_roots_touched_by(self._right_pad))

    def touching(self) -> bool:
        return bool(self.object_roots_touched_by(self._is_hand_geom))

    # -- joints -----------------------------------------------------------------------------
    def joint_q(self, name: str) -> float:
        if name not in self._joint_cache:
            self._joint_cache[name] = int(self.env.model.jnt_qposadr[self.env.model.joint(name).id])
        q = float(self.env.data.qpos[self._joint_cache[name]])
        self._init_q.setdefault(name, q)
        return q

    def joint_delta(self, name: str) -> float:
        q = self.joint_q(name)
        return q - self._init_q[name]


def _axes(axes: str) -> np.ndarray:
    """A 0/1 mask over x, y, z: distances over a subset of axes without fancy indexing."""
    if not isinstance(axes, str) or not axes or any(a not in _AXES for a in axes):
        raise PredicateError(f"axes must be letters of 'xyz', got {axes!r}")
    return np.array([float(a in axes) for a in "xyz"])


def _point(name: str) -> str:
    if name not in POINTS:
        raise PredicateError(f"unknown point {name!r}; points are {list(POINTS)}")
    return name


def _near(a: str, b: str, radius: float, axes: str = "xyz") -> Callable[[SimView], bool]:
    a, b, mask = _point(a), _point(b), _axes(axes)
    r2 = float(radius) ** 2

    def test(v: SimView) -> bool:
        d = v.points[a] - v.points[b]
        return float((d * d) @ mask) <= r2

    return test


def _moved(point: str, dist: float, axes: str = "xyz") -> Callable[[SimView], bool]:
    point, mask = _point(point), _axes(axes)
    init = point + "_init"
    if init not in POINTS:
        raise PredicateError(f"point {point!r} has no reset value to move from; points with one are {[q[:-5] for q in POINTS if q.endswith('_init')]}")
    d2 = float(dist) ** 2

    def test(v: SimView) -> bool:
        d = v.points[point] - v.points[init]
        return float((d * d) @ mask) >= d2

    return test


def _lifted(dz: float) -> Callable[[SimView], bool]:
    dz = float(dz)
    return lambda v: float(v.points["obj"][2] - v.points["obj_init"][2]) >= dz


def _joint(name: str, delta: float) -> Callable[[SimView], bool]:
    delta = float(delta)
    sign = 1.0 if delta >= 0 else -1.0
    return lambda v: sign * v.joint_delta(name) >= abs(delta)


PREDICATE_KINDS: dict[str, Callable[..., Callable[[SimView], bool]]] = {
    "near": _near,
    "grasped": lambda: SimView.grasped,
    "touching": lambda: SimView.touching,
    "lifted": _lifted,
    "moved": _moved,
    "joint": _joint,
    "success": lambda: (lambda v: bool(v.info.get("success", False))),
}


@dataclass(frozen=True)
class Predicate:
    """One predicate as the catalog writes it: ``["near", "hand", "obj", 0.05]``."""

    kind: str
    args: tuple

    def compile(self) -> Callable[[SimView], bool]:
        return PREDICATE_KINDS[self.kind](*self.args)

    @property
    def cost(self) -> int:
        """Relative cost: contact tests read MuJoCo's contact list, the others a few floats."""
        return 1 if self.kind in ("grasped", "touching") else 0

    def to_json(self) -> list:
        return [self.kind, *self.args]


def parse_predicate(spec: Sequence[Any]) -> Predicate:
    """Parse and check one catalog predicate; raises :class:`PredicateError` (a ``ValueError``) saying what is wrong."""
    if not isinstance(spec, (list, tuple)) or not spec or not isinstance(spec[0], str):
        raise PredicateError(f"a predicate is a list [kind, *args], got {spec!r}")
    kind, args = spec[0], tuple(spec[1:])
    if kind not in PREDICATE_KINDS:
        raise PredicateError(f"unknown predicate {kind!r}; kinds are {sorted(PREDICATE_KINDS)}")
    pred = Predicate(kind, args)
    try:
        pred.compile()
    except TypeError as exc:
        raise PredicateError(f"bad arguments for predicate {spec!r}: {exc}") from None
    return pred
