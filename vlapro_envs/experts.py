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
``benchmarks/results/experts.md``.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from .catalog import get_task

__all__ = ["make_expert", "Expert", "MetaWorldExpert", "IMPROVED"]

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

    __slots__ = ("hand", "grip", "obj", "quat", "obj2", "prev_hand", "prev_obj", "goal")

    def __init__(self, o: np.ndarray) -> None:
        self.hand = o[0:3]
        self.grip = float(o[3])
        self.obj = o[4:7]
        self.quat = o[7:11]
        self.obj2 = o[11:14]
        self.prev_hand = o[18:21]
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
    close_steps = 12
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
            if ob.obj_speed < 5e-4 or self.count > 40:
                self._set("approach")
            else:
                return _action(np.zeros(3), _OPEN)
        if self.phase == "release":
            if self.count > self.release_steps:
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
            if self.count <= self.close_steps:
                return _action(_toward(ob.hand, np.array([*gp[:2], ob.hand[2]]), p=10.0) * 0, _CLOSE)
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


IMPROVED: dict[str, Callable[[str], Expert]] = {
    "box-close": BoxCloseExpert,
}
"""Tasks whose expert is defined here rather than Meta-World's, name -> factory."""


def make_expert(task_name: str) -> Expert:
    """A fresh scripted expert of ``task_name``: a callable from the state observation to an action.

    Also accepts the env id ``VLAPro/<task>-v0``. See the module docstring for state and reset.
    """
    task = get_task(task_name)
    factory = IMPROVED.get(task.name)
    if factory is not None:
        return factory(task.name)
    return MetaWorldExpert(task.name, task.metaworld_env)
