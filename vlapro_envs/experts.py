"""Scripted experts: ``make_expert(task) -> obs -> action`` for every task of the suite.

Every expert acts from the 39-dim state observation only (never from the simulator), like a
learned policy would: ``obs[0:3]`` hand, ``obs[3]`` gripper opening, ``obs[4:7]`` object,
``obs[7:11]`` its quaternion, ``obs[11:14]`` second object, ``obs[18:36]`` the previous frame,
``obs[36:39]`` goal. The action is clipped to the action space and returned as ``float32``.

Most tasks use Meta-World's own scripted policy (``metaworld.policies``) unchanged. The tasks
where that policy falls under 95 % success over seeds 0..49 get a policy of their own here
(:data:`IMPROVED`); each documents the failure it fixes. Those are small state machines
(approach, descend, grasp, carry, re-grasp when the object is lost), so they keep state:

* :func:`make_expert` returns a fresh :class:`Expert` on every call;
* :meth:`Expert.reset` starts a new episode; the expert also resets itself when it sees an
  observation that does not continue the last one (its previous-frame half, ``obs[18:36]``,
  is not the last observation's current frame, which is what ``env.reset`` produces), so
  calling it across episodes without ``reset()`` is safe. One expert instance should drive one
  env at a time.

Per-task success over 50 seeds is measured by ``benchmarks/bench_experts.py`` and written to
``docs/results/experts/experts.md``.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from vlapro_envs.errors import VLAProError

from .catalog import get_task

__all__ = ["make_expert", "Expert", "MetaWorldExpert", "RelativeTargetExpert", "IMPROVED", "NoExpertError"]


class NoExpertError(VLAProError, KeyError):
    """A catalog task with no scripted expert (Meta-World has no policy for its env); a ``KeyError``."""

    __str__ = Exception.__str__  # KeyError's str() would quote the whole message

_OPEN, _CLOSE = -1.0, 1.0


class Expert:
    """A scripted expert: call it with an observation, get an action in ``[-1, 1]^4``.

    A ``dict`` observation (``obs_mode="state+pixels"``) is accepted and its ``"state"`` used.
    Subclasses implement :meth:`_act` (and :meth:`_reset` if they keep episode state).
    """

    #: the catalog task whose expert this is
    task: str = ""

    def __init__(self, task: str) -> None:
        self.task = task
        self.__name__ = f"expert_{task.replace('-', '_')}"
        self._last: np.ndarray | None = None
        self._reset()

    def __call__(self, obs: Any) -> np.ndarray:
        if isinstance(obs, dict):
            obs = obs["state"]
        o = np.array(obs, dtype=np.float64)
        if self._last is not None and not self._continues(o):
            self._reset()
        self._last = o
        return np.clip(self._act(o), -1.0, 1.0).astype(np.float32)

    def reset(self) -> None:
        """Forget the current episode (call it before the first step of a new one)."""
        self._last = None
        self._reset()

    def _continues(self, o: np.ndarray) -> bool:
        last = self._last
        assert last is not None
        return bool(np.array_equal(o, last) or np.allclose(o[18:36], last[0:18], rtol=0.0, atol=1e-3))

    def _reset(self) -> None:
        pass

    def _act(self, o: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.task!r})"


class MetaWorldExpert(Expert):
    """Meta-World's own scripted policy for the task (stateless)."""

    def __init__(self, task: str, metaworld_env: str) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if metaworld_env not in ENV_POLICY_MAP:
            raise NoExpertError(f"no scripted expert for task {task!r}: Meta-World has no policy for {metaworld_env!r}")
        self._policy = ENV_POLICY_MAP[metaworld_env]()
        super().__init__(task)

    def _act(self, o: np.ndarray) -> np.ndarray:
        return self._policy.get_action(o)


# -- helpers for the improved experts ------------------------------------------------------


def _toward(hand: np.ndarray, target: np.ndarray, p: float = 25.0) -> np.ndarray:
    """Proportional move of the hand toward ``target`` (Meta-World's ``move``), unclipped."""
    return p * (np.asarray(target, dtype=np.float64) - hand)


def _action(delta: np.ndarray, grip: float) -> np.ndarray:
    return np.array([*np.clip(delta, -1.0, 1.0), grip], dtype=np.float64)


class _Obs:
    """Named views of one 39-dim observation."""

    __slots__ = ("hand", "grip", "obj", "quat", "obj2", "prev_hand", "prev_grip", "prev_obj", "goal")

    def __init__(self, o: np.ndarray) -> None:
        self.hand = o[0:3]
        self.grip = float(o[3])
        self.obj = o[4:7]
        self.quat = o[7:11]
        self.obj2 = o[11:14]
        self.prev_hand = o[18:21]
        self.prev_grip = float(o[21])
        self.prev_obj = o[22:25]
        self.goal = o[36:39]

    @property
    def obj_speed(self) -> float:
        return float(np.linalg.norm(self.obj - self.prev_obj))


class _GraspCarry(Expert):
    """Pick an object and carry it, closed-loop on the object's observed position.

    Phases: ``settle`` (wait for a falling object to come to rest), ``approach`` (hover above
    the grasp point, gripper open), ``descend`` (gripper open until at the grasp height or
    blocked), ``close`` (hold still while the fingers close), ``carry`` (move the hand by the
    object's error to :meth:`_carry_target`; if the object stops following the hand, open and
    start over). Subclasses set the parameters and :meth:`_carry_target`.
    """

    grasp_offset = np.zeros(3)  # hand target relative to the object when grasping
    hover = 0.12  # approach height above the grasp point
    xy_tol = 0.012  # approach -> descend
    z_tol = 0.008  # descend -> close
    close_steps = 8  # at least; then until the fingers stop closing
    lost_tol = 0.03  # object farther than this from where the grasp held it: lost
    carry_gain = 12.0
    release_steps = 8

    def _reset(self) -> None:
        self.phase = "settle"
        self.count = 0
        self.hold = np.zeros(3)  # object - hand at the end of the grasp
        self.stall = 0
        self.mem: dict[str, Any] = {}

    def _grasp_point(self, ob: _Obs) -> np.ndarray:
        return ob.obj + self.grasp_offset

    def _carry_target(self, ob: _Obs) -> np.ndarray:
        raise NotImplementedError

    def _set(self, phase: str) -> None:
        self.phase, self.count, self.stall = phase, 0, 0

    def _act(self, o: np.ndarray) -> np.ndarray:
        ob = _Obs(o)
        self.count += 1
        gp = self._grasp_point(ob)
        if self.phase == "settle":
            if (self.count > 2 and ob.obj_speed < 5e-4) or self.count > 40:  # reset's obs has speed 0
                self._set("approach")
            else:
                return _action(np.zeros(3), _OPEN)
        if self.phase == "release":
            if self.count > self.release_steps:
                self.mem.clear()
                self._set("approach")
            else:
                return _action(np.array([0.0, 0.0, 0.5]), _OPEN)
        if self.phase == "approach":
            above = gp + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm(ob.hand[:2] - gp[:2]) > self.xy_tol:
                return _action(_toward(ob.hand, above), _OPEN)
            self._set("descend")
        if self.phase == "descend":
            if np.linalg.norm(ob.hand[:2] - gp[:2]) > 2.5 * self.xy_tol:
                self._set("approach")
                return _action(_toward(ob.hand, gp + np.array([0.0, 0.0, self.hover])), _OPEN)
            moved = abs(ob.hand[2] - ob.prev_hand[2])
            self.stall = self.stall + 1 if moved < 5e-4 else 0
            if ob.hand[2] - gp[2] > self.z_tol and self.stall < 4:
                return _action(_toward(ob.hand, gp), _OPEN)
            self._set("close")
        if self.phase == "close":
            closing = abs(ob.grip - ob.prev_grip) > 2e-3
            if self.count <= self.close_steps or (closing and self.count <= 3 * self.close_steps):
                return _action(np.zeros(3), _CLOSE)
            self.hold = ob.obj - ob.hand
            self._set("carry")
        # carry
        if np.linalg.norm(ob.obj - ob.hand - self.hold) > self.lost_tol:
            self.stall += 1
            if self.stall >= 3:
                self._set("release")
                return _action(np.array([0.0, 0.0, 0.5]), _OPEN)
        else:
            self.stall = 0
        target_obj = self._carry_target(ob)
        return _action(self.carry_gain * (target_obj - ob.obj), _CLOSE)


class BoxCloseExpert(_GraspCarry):
    """box-close: grasp the lid's handle, lift it above the box, lower it onto the box.

    Meta-World's policy re-centres over the lid whenever the lid's xy drifts 1 cm from the hand,
    which it does once carried: it then chases the lid it holds, off the table (3/50 seeds).
    """

    grasp_offset = np.array([0.0, 0.0, 0.02])
    hover = 0.1

    def _carry_target(self, ob: _Obs) -> np.ndarray:
        high = ob.goal[2] + 0.05
        if np.linalg.norm(ob.obj[:2] - ob.goal[:2]) > 0.015:
            if ob.obj[2] < high - 0.02 and not self.mem.get("lifted"):
                return np.array([*ob.obj[:2], high])
            self.mem["lifted"] = True
            return np.array([*ob.goal[:2], high])
        return ob.goal.copy()


class DisassembleExpert(_GraspCarry):
    """disassemble: grasp the wrench's handle with the fingers open all the way down, lift it off.

    Meta-World's policy aims 2 cm behind the handle's centre in x and starts closing the
    fingers 7 cm above it. On seeds where the wrench starts turned (its handle 55 degrees or
    more off the x axis) that puts a finger on the handle's edge: the hand stops 7 cm up and the grasp
    slips (6/50 seeds). Here the fingers stay open down to the handle's centre.
    """

    grasp_offset = np.array([0.0, 0.0, 0.01])
    hover = 0.1

    def _carry_target(self, ob: _Obs) -> np.ndarray:
        return np.array([*ob.obj[:2], ob.goal[2] + 0.06])


def _rotate(quat_xyzw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` rotated by a unit quaternion in SciPy's order (x, y, z, w).

    Meta-World's observation uses that order where it builds the quaternion with SciPy
    (peg-insert-side), MuJoCo's (w, x, y, z) where it copies ``xquat``: check per env.
    """
    x, y, z, w = quat_xyzw / (np.linalg.norm(quat_xyzw) or 1.0)
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r @ v


class PegInsertSideExpert(_GraspCarry):
    """peg-insert-side: grasp the peg, lift it, align its head with the hole, push it in.

    Steers the peg's head (from the observed grasp point and quaternion; the head is 13 cm
    from the grasp point along the peg) rather than the hand. Meta-World's policy re-grasps
    whenever the hand is 2.5 cm above the peg, which the peg sagging in the grip triggers
    mid-carry: the hand then pushes the held peg down onto the table (6/50 seeds).
    """

    grasp_offset = np.zeros(3)
    hover = 0.1
    xy_tol = 0.015
    _HEAD = np.array([-0.13, 0.0, -0.01])  # pegHead - pegGrasp in the peg's frame

    def _carry_target(self, ob: _Obs) -> np.ndarray:
        head = ob.obj + _rotate(ob.quat, self._HEAD)
        g = ob.goal
        if not self.mem.get("lifted"):
            if head[2] < g[2] - 0.02:
                return ob.obj + np.array([0.0, 0.0, g[2] - head[2]])
            self.mem["lifted"] = True
        pre = np.array([g[0] + 0.12, g[1], g[2]])
        if not self.mem.get("aligned"):
            if np.linalg.norm(head - pre) > 0.01:
                return ob.obj + (pre - head)
            self.mem["aligned"] = True
        into = np.array([g[0] - 0.05, g[1], g[2]])
        return ob.obj + (into - head)


class SweepIntoExpert(_GraspCarry):
    """sweep-into: wait for the cube to land, grasp it, carry it just above the table to the hole.

    The cube is dropped onto the table at reset; Meta-World's policy closes on it while it
    falls, then pushes the tilted cube around with the hand stuck above it (4/50 seeds).
    """

    grasp_offset = np.array([-0.005, 0.0, 0.01])
    hover = 0.1

    def _carry_target(self, ob: _Obs) -> np.ndarray:
        g = ob.goal
        if np.linalg.norm(ob.obj[:2] - g[:2]) > 0.02:
            return np.array([*g[:2], g[2] + 0.03])
        return g.copy()


class SoccerExpert(_GraspCarry):
    """soccer: close the fingers around the ball and push it along the table into the goal.

    The ball rolls almost without friction, so a ball struck by the hand keeps the direction of
    the contact normal, which the fingers' flat faces and corners make very sensitive to the
    hand's position (about 4 degrees per millimetre at a corner). Meta-World's policy strikes
    it from a push point it reaches at ball height from anywhere, knocking the ball off line,
    on some seeds out of the hand's reach (6/50 seeds). This expert instead comes down over
    the ball with the fingers open, closes them on its sides, and moves it (still on the
    table) in front of the goal's mouth, then in, to the back net; if the ball slips out of
    the fingers it starts over.
    """

    grasp_offset = np.array([0.0, 0.0, 0.02])  # the hand can't go below ~4.6 cm; ball centre 2.6
    hover = 0.08
    xy_tol = 0.008

    def _carry_target(self, ob: _Obs) -> np.ndarray:
        # the goal is a box open toward -y: its mouth is 9 cm either side of the goal point
        # (minus the ball's 2.6 cm radius), 6.35 cm in front of it; line up in x in front of it
        (bx, by, bz), (gx, gy) = ob.obj, ob.goal[:2]
        before_mouth = gy - 0.0635 - 0.026 - 0.012
        if abs(bx - gx) > 0.03:
            if by > before_mouth + 0.005 and abs(bx - gx) > 0.05:  # beside the goal: back out
                return np.array([bx, before_mouth, bz])
            return np.array([gx, min(by, before_mouth), bz])
        return np.array([gx, gy - 0.03, bz])


class ButtonPressWallExpert(Expert):
    """button-press-wall: cross the wall high, come down between wall and button, press.

    The wall is fixed (x 0..0.2, y 0.59..0.61, top at z 0.15); the button box moves with the
    seed, its button's face (``obs[4:7]``) 4.6 to 9.6 cm behind the wall. Meta-World's policy
    comes down 5 cm in front of the face, which for a button near the wall is on the wall's
    top: the hand rests there (4/50 seeds). Here the closed fingers (3.7 cm deep in y) come
    down in the gap, as far from the wall and the button as it allows, then push the button in.
    """

    WALL_X = (0.0, 0.2)
    WALL_Y_MAX = 0.61
    FINGERS_Y = (-0.0136, 0.0236)  # closed fingers' extent in y around the hand position
    FINGERS_X = 0.016
    HIGH = 0.3

    def _reset(self) -> None:
        self.phase = "over"

    def _down_y(self, btn: np.ndarray) -> float:
        preferred = btn[1] - self.FINGERS_Y[1] - 0.021
        if not (self.WALL_X[0] - self.FINGERS_X - 0.005 < btn[0] < self.WALL_X[1] + self.FINGERS_X + 0.005):
            return preferred
        if preferred >= self.WALL_Y_MAX - self.FINGERS_Y[0] + 0.006:
            return preferred
        # midway in the gap between the wall's back face and the button's face
        return 0.5 * (self.WALL_Y_MAX - self.FINGERS_Y[0] + btn[1] - self.FINGERS_Y[1])

    def _act(self, o: np.ndarray) -> np.ndarray:
        ob = _Obs(o)
        hand, btn = ob.hand, ob.obj
        spot = np.array([btn[0], self._down_y(btn)])
        if self.phase == "over":
            if np.linalg.norm(hand[:2] - spot) > 0.006:
                if abs(hand[0] - btn[0]) > 0.02 and hand[1] < self.WALL_Y_MAX:
                    return _action(_toward(hand, np.array([btn[0], hand[1], self.HIGH])), _CLOSE)
                return _action(_toward(hand, np.array([*spot, self.HIGH])), _CLOSE)
            self.phase = "down"
        if self.phase == "down":
            if abs(hand[2] - btn[2]) > 0.008:
                return _action(_toward(hand, np.array([*spot, btn[2]])), _CLOSE)
            self.phase = "press"
        target = np.array([btn[0], btn[1] - self.FINGERS_Y[1] + 0.03, btn[2]])
        return _action(_toward(hand, target, p=15.0), _CLOSE)


IMPROVED: dict[str, Callable[[str], Expert]] = {
    "box-close": BoxCloseExpert,
    "button-press-wall": ButtonPressWallExpert,
    "disassemble": DisassembleExpert,
    "peg-insert-side": PegInsertSideExpert,
    "soccer": SoccerExpert,
    "sweep-into": SweepIntoExpert,
}
"""Tasks whose expert is defined here rather than Meta-World's, name -> factory."""


class RelativeTargetExpert(Expert):
    """Expert of a procedural variant (:mod:`vlapro_envs.variants`): the base task's expert,
    aimed at ``marker + offset`` instead of the marker it observes.

    The offset is the task knowledge the instruction gives (behind / left of / right of the
    marker); the expert still reads nothing but the observation.
    """

    def __init__(self, task: str, base: Expert, offset: np.ndarray) -> None:
        self._base = base
        self._offset = np.asarray(offset, dtype=np.float64)
        super().__init__(task)

    def reset(self) -> None:
        super().reset()
        self._base.reset()

    def _act(self, o: np.ndarray) -> np.ndarray:
        o = o.copy()
        o[36:39] += self._offset
        return self._base(o)


def make_expert(task_name: str) -> Expert:
    """A fresh scripted expert of ``task_name``: a callable from the state observation to an action.

    Also accepts the env id ``VLAPro/<task>-v0``. See the module docstring for state and reset.
    """
    from .variants import VARIANTS

    task = get_task(task_name)
    variant = VARIANTS.get(task.metaworld_env)
    if variant is not None:
        base = make_expert(variant.base.removesuffix("-v3"))
        return RelativeTargetExpert(task.name, base, variant.offset)
    factory = IMPROVED.get(task.name)
    if factory is not None:
        return factory(task.name)
    return MetaWorldExpert(task.name, task.metaworld_env)
