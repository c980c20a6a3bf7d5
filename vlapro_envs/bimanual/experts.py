"""Scripted experts that drive both arms of a bimanual task, from observations only.

An expert is called with the Gymnasium view's 86-dim observation (returns an 8-dim action) or
with the PettingZoo observation dict ``{"left": obs, "right": obs}`` (returns a dict of 4-dim
actions). It reads only the agents' observations (layout in :mod:`vlapro_envs.bimanual.core`):
each arm's hand, gripper, its ``obj``/``obj2`` points, its goal and the partner's hand. Every
task is a small state machine per arm (approach, descend, close, carry, release, retreat) whose
transitions wait on the other arm where the task needs it: the receiving arm of a handover
grasps only once the bar is held still at the handover point, and the giving arm lets go only
after the receiver has closed; the stacking arm waits above until the other arm has placed
its block and moved away; both lifting arms rise only once both have closed.

Success over seeds 0..49 per task is measured by ``benchmarks/bench_bimanual.py`` (table in
``docs/bimanual.md``). :func:`make_expert` returns a fresh expert (experts keep episode state;
call :meth:`BimanualExpert.reset` before a new episode, or let the expert notice the new
episode itself: its previous-frame half stops continuing the last observation).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .catalog import AGENTS, get_bimanual_task

__all__ = ["BimanualExpert", "make_expert", "EXPERTS"]

_OPEN, _CLOSE = -1.0, 1.0
_GRASP_DZ = 0.035  # hand above the grasped point when the pads close (Meta-World's policies: 0.03)
_CLOSE_STEPS = 12  # steps the gripper closes before carrying


def _move(hand: np.ndarray, target: np.ndarray, p: float = 10.0) -> np.ndarray:
    """Meta-World's ``move``: proportional step toward ``target`` (clipped by the caller)."""
    return (target - hand) * p


class _Arm:
    """One arm's observation, split into named parts."""

    def __init__(self, o: np.ndarray) -> None:
        self.hand, self.grip_open = o[0:3], float(o[3])
        self.obj, self.obj2 = o[4:7], o[11:14]
        self.goal = o[36:39]
        self.other_hand = o[39:42]


class BimanualExpert:
    """Base of the task experts: observation plumbing and episode bookkeeping."""

    task: str = ""

    def __init__(self, task: str) -> None:
        self.task = get_bimanual_task(task).name
        self.__name__ = f"expert_{self.task.replace('-', '_')}"
        self._last: np.ndarray | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the current episode."""
        self._last = None
        self.phase = {side: "approach" for side in AGENTS}
        self.count = {side: 0 for side in AGENTS}
        self.memo: dict[str, Any] = {}

    def __call__(self, obs: Any) -> Any:
        if isinstance(obs, dict) and set(obs) >= set(AGENTS):
            joint = np.concatenate([np.asarray(obs[a], dtype=np.float64) for a in AGENTS])
            act = self._joint(joint)
            return {a: act[4 * i:4 * i + 4] for i, a in enumerate(AGENTS)}
        if isinstance(obs, dict):
            obs = obs["state"]
        return self._joint(np.asarray(obs, dtype=np.float64))

    def _joint(self, joint: np.ndarray) -> np.ndarray:
        if self._last is not None and not self._continues(joint):
            self.reset()
        self._last = joint.copy()
        arms = {a: _Arm(joint[43 * i:43 * i + 43]) for i, a in enumerate(AGENTS)}
        acts = self._act(arms)
        out = np.concatenate([acts[a] for a in AGENTS])
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    def _continues(self, joint: np.ndarray) -> bool:
        last = self._last
        assert last is not None
        return all(
            np.allclose(joint[43 * i + 18:43 * i + 36], last[43 * i:43 * i + 18], atol=1e-3) for i in range(2)
        ) or bool(np.array_equal(joint, last))

    def _set(self, side: str, phase: str) -> None:
        self.phase[side] = phase
        self.count[side] = 0

    def _act(self, arms: dict[str, _Arm]) -> dict[str, np.ndarray]:
        raise NotImplementedError

    # -- shared skills ---------------------------------------------------------------------
    def _grasp(self, side: str, a: _Arm, point: np.ndarray, *, ready: bool = True) -> np.ndarray | None:
        """Approach above ``point``, descend, close; ``None`` once closed (the caller carries on)."""
        ph = self.phase[side]
        self.count[side] += 1
        if ph == "approach":
            target = point + np.array([0.0, 0.0, 0.10])
            if ready and np.linalg.norm(a.hand[:2] - point[:2]) < 0.012:
                self._set(side, "descend")
            return np.append(_move(a.hand, target), _OPEN)
        if ph == "descend":
            target = point + np.array([0.0, 0.0, _GRASP_DZ])
            target[:2] = point[:2]
            if abs(a.hand[2] - target[2]) < 0.008:
                self._set(side, "close")
            return np.append(_move(a.hand, target), _OPEN)
        if ph == "close":
            if self.count[side] >= _CLOSE_STEPS:
                self._set(side, "held")
            return np.append(np.zeros(3), _CLOSE)
        return None

    @staticmethod
    def _hold(a: _Arm, target: np.ndarray, grip: float = _CLOSE, p: float = 10.0) -> np.ndarray:
        return np.append(_move(a.hand, target, p), grip)


class _DualPlace(BimanualExpert):
    """Each arm picks its block and puts it on its goal; the arms never share space."""

    def _act(self, arms: dict[str, _Arm]) -> dict[str, np.ndarray]:
        return {side: self._pick_place(side, a) for side, a in arms.items()}

    def _pick_place(self, side: str, a: _Arm, *, release: bool = True) -> np.ndarray:
        g = self._grasp(side, a, a.obj)
        if g is not None:
            return g
        ph = self.phase[side]
        self.count[side] += 1
        offset = a.hand - a.obj
        if ph == "held":  # lift straight up
            if a.obj[2] > 0.10:
                self._set(side, "carry")
            return self._hold(a, np.array([a.hand[0], a.hand[1], 0.20]))
        if ph == "carry":  # above the goal
            target = a.goal + offset
            target[2] = max(a.goal[2] + offset[2] + 0.08, 0.12)
            if np.linalg.norm(a.obj[:2] - a.goal[:2]) < 0.01:
                self._set(side, "lower")
            return self._hold(a, target)
        if ph == "lower":
            target = a.goal + offset
            if np.linalg.norm(a.obj - a.goal) < 0.008 or self.count[side] > 60:
                self._set(side, "release" if release else "wait")
            return self._hold(a, target)
        if ph == "release":
            if self.count[side] >= 10:
                self._set(side, "retreat")
            return np.append(np.zeros(3), _OPEN)
        # retreat / wait: straight up, open
        return self._hold(a, np.array([a.hand[0], a.hand[1], 0.25]), _OPEN)


class _Stack(_DualPlace):
    """Left places the red block at the goal and leaves; right then stacks the green one on it."""

    def _act(self, arms: dict[str, _Arm]) -> dict[str, np.ndarray]:
        left, right = arms["left"], arms["right"]
        out = {"left": self._pick_place("left", left)}
        if self.phase["left"] == "retreat" and left.hand[2] > 0.15:  # up first, then aside
            out["left"] = self._hold(left, np.array([-0.35, 0.55, 0.25]), _OPEN)
        # right: pick up, then wait above until the red block is placed and the left hand is away
        if self.phase["right"] in ("held", "park") and not self.memo.get("go"):
            clear = self.phase["left"] == "retreat" and np.linalg.norm(right.other_hand[:2] - right.obj2[:2]) > 0.15
            if clear:
                self.memo["go"] = True
            if self.phase["right"] == "held" and right.obj[2] > 0.10:
                self._set("right", "park")
        if self.phase["right"] == "park":
            self.count["right"] += 1
            if self.memo.get("go"):
                self._set("right", "carry")
            out["right"] = self._hold(right, np.array([0.25, 0.65, 0.22]))
            return out
        out["right"] = self._pick_place("right", right)
        return out


class _Handover(BimanualExpert):
    """The giving arm picks the bar by its end and holds it out at the handover point; the
    receiving arm takes the other end; the giver lets go and leaves; the receiver carries the bar
    to the goal and keeps holding it."""

    giver, taker = "left", "right"

    def _act(self, arms: dict[str, _Arm]) -> dict[str, np.ndarray]:
        gv, tk = arms[self.giver], arms[self.taker]
        out: dict[str, np.ndarray] = {}
        # giver: obj = bar centre, obj2 = its end, goal = the handover point
        g = self._grasp(self.giver, gv, gv.obj2)
        if g is not None:
            out[self.giver] = g
        else:
            ph = self.phase[self.giver]
            self.count[self.giver] += 1
            offset = gv.hand - gv.obj
            if ph == "held":
                if gv.obj[2] > 0.08:
                    self._set(self.giver, "present")
                out[self.giver] = self._hold(gv, np.array([gv.hand[0], gv.hand[1], 0.22]))
            elif ph == "present":
                out[self.giver] = self._hold(gv, gv.goal + offset)
                if self.phase[self.taker] == "held" and self.count[self.taker] >= 6:
                    self._set(self.giver, "release")
            elif ph == "release":
                out[self.giver] = np.append(np.zeros(3), _OPEN)
                if self.count[self.giver] >= 10:
                    self._set(self.giver, "retreat")
            else:
                home = gv.hand.copy()
                home[2] = 0.25
                if gv.hand[2] > 0.22:
                    home[0] = -0.35 if self.giver == "left" else 0.35
                out[self.giver] = self._hold(gv, home, _OPEN)
        # taker: obj = bar centre, obj2 = its end, goal = the final goal
        presented = self.phase[self.giver] in ("present", "release", "retreat") and (
            np.linalg.norm(tk.obj - gv.goal) < 0.015
        )
        if self.phase[self.taker] in ("approach", "descend", "close"):
            if self.phase[self.taker] == "approach" and not presented:
                wait = tk.obj2 + np.array([0.0, 0.0, 0.10]) if self.phase[self.giver] == "present" else np.array(
                    [0.35 if self.taker == "right" else -0.35, 0.6, 0.25])
                self.count[self.taker] += 1
                out[self.taker] = self._hold(tk, wait, _OPEN)
            else:
                out[self.taker] = self._grasp(self.taker, tk, tk.obj2)
                if out[self.taker] is None:
                    out[self.taker] = np.append(np.zeros(3), _CLOSE)
        else:
            self.count[self.taker] += 1
            offset = tk.hand - tk.obj
            if self.phase[self.giver] != "retreat" or np.linalg.norm(tk.other_hand - tk.obj2) < 0.0:
                out[self.taker] = np.append(np.zeros(3), _CLOSE)
            else:
                target = tk.goal + offset
                above = np.linalg.norm(tk.obj[:2] - tk.goal[:2]) > 0.01
                if above:
                    target[2] = max(target[2] + 0.06, 0.15)
                out[self.taker] = self._hold(tk, target)
        return out


class _HandoverReverse(_Handover):
    giver, taker = "right", "left"


class _Lift(BimanualExpert):
    """Both arms take their handle; once both have closed, both rise together."""

    def _ends(self, side: str, a: _Arm) -> np.ndarray:
        return a.obj  # lift: obj is this arm's handle

    def _act(self, arms: dict[str, _Arm]) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for side, a in arms.items():
            g = self._grasp(side, a, self._ends(side, a))
            if g is not None:
                out[side] = g
        both = all(self.phase[s] not in ("approach", "descend", "close") for s in AGENTS)
        for side, a in arms.items():
            if side in out:
                continue
            if not both:
                out[side] = np.append(np.zeros(3), _CLOSE)
                continue
            if "start" not in self.memo:
                self.memo["start"] = {s: arms[s].hand.copy() for s in AGENTS}
            out[side] = self._carry(side, a, arms)
        return out

    def _carry(self, side: str, a: _Arm, arms: dict[str, _Arm]) -> np.ndarray:
        target = self.memo["start"][side] + np.array([0.0, 0.0, 0.16])
        return self._hold(a, target, p=6.0)


class _Carry(_Lift):
    """Lift the bar together, move it over the goal, set it down level."""

    def _ends(self, side: str, a: _Arm) -> np.ndarray:
        return a.obj2  # carry: obj is the bar centre, obj2 this arm's handle

    def _carry(self, side: str, a: _Arm, arms: dict[str, _Arm]) -> np.ndarray:
        start = self.memo["start"][side]
        # one shared plan, from the left arm's view (both arms see the same bar and goal)
        bar, goal = arms["left"].obj, arms["left"].goal
        stage = self.memo.setdefault("stage", "up")
        if stage == "up" and bar[2] > 0.09:
            self.memo["stage"] = stage = "over"
        if stage == "over" and np.linalg.norm(bar[:2] - goal[:2]) < 0.01:
            self.memo["stage"] = stage = "down"
        offset = start - self.memo.setdefault("bar0", bar.copy())
        if stage == "up":
            target = start + np.array([0.0, 0.0, 0.12])
        elif stage == "over":
            target = np.append(goal[:2], self.memo["bar0"][2] + 0.12) + offset
        else:
            target = np.append(goal[:2], goal[2]) + offset
        return self._hold(a, target, p=6.0)


EXPERTS: dict[str, type[BimanualExpert]] = {
    "bimanual-handover": _Handover,
    "bimanual-handover-reverse": _HandoverReverse,
    "bimanual-lift": _Lift,
    "bimanual-carry": _Carry,
    "bimanual-dual-place": _DualPlace,
    "bimanual-stack": _Stack,
}


def make_expert(task: str) -> BimanualExpert:
    """A fresh scripted expert for bimanual ``task`` (or a single-arm task's suite expert).

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> from vlapro_envs.bimanual import make_expert
        >>> env, expert = gym.make("VLAPro/bimanual-dual-place-v0"), make_expert("bimanual-dual-place")
        >>> obs, _ = env.reset(seed=0)
        >>> expert(obs).shape
        (8,)
        >>> env.close()
    """
    try:
        spec = get_bimanual_task(task)
    except KeyError:
        from ..experts import make_expert as single

        return single(task)
    return EXPERTS[spec.name](spec.name)
