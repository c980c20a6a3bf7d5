"""One bimanual episode: seeding, per-agent observations, global state, shared reward, annotation.

Both views (the PettingZoo parallel env and the Gymnasium env) are thin shells over
:class:`BimanualCore`, so they step the same physics and report the same annotation.

Per-agent observation (43 numbers, Meta-World's 39-dim layout from the arm's own view, plus
the partner's hand): ``[0:3]`` own hand, ``[3]`` own gripper opening, ``[4:7]`` the arm's
``obj`` point, ``[7:11]`` its body's quaternion, ``[11:14]`` ``obj2``, ``[14:18]`` its
quaternion, ``[18:36]`` the previous frame of ``[0:18]``, ``[36:39]`` the arm's goal,
``[39:42]`` the other hand, ``[42]`` the other gripper. Global state (28): both hands and
grippers, every object's position and quaternion (two slots), both arms' goals.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy._core.umath import clip as _clip

from ..annotation import StageTracker
from ..env import SUCCESS_MODES, ActionError
from ..errors import check_choice
from .catalog import AGENTS, BimanualTaskSpec, get_bimanual_task
from .scene import BimanualSim

__all__ = ["BimanualCore", "AGENT_OBS_DIM", "STATE_DIM", "agent_observation_space", "state_space",
           "BimanualActionError", "SUCCESS_BONUS"]

AGENT_OBS_DIM = 43
STATE_DIM = 28
SUCCESS_BONUS = 10.0
"""Reward on a success step (Meta-World's reward scale is 0..10)."""
_POS = 3.0


BimanualActionError = ActionError
"""The suite's :class:`~vlapro_envs.env.ActionError`: both views check actions with the single-arm
env's :func:`~vlapro_envs.env.check_action` (see :mod:`vlapro_envs.bimanual.inputs`)."""


def agent_observation_space() -> spaces.Box:
    """Bounds of one agent's 43-dim observation (identical for both agents and every task)."""
    frame_low = np.concatenate([np.full(3, -_POS), [0.0], np.full(14, -_POS)])
    frame_high = np.concatenate([np.full(3, _POS), [1.0], np.full(14, _POS)])
    low = np.concatenate([frame_low, frame_low, np.full(3, -_POS), np.full(3, -_POS), [0.0]])
    high = np.concatenate([frame_high, frame_high, np.full(3, _POS), np.full(3, _POS), [1.0]])
    return spaces.Box(low, high, dtype=np.float64)


def state_space() -> spaces.Box:
    """Bounds of the 28-dim global state."""
    arm_low, arm_high = np.array([-_POS] * 3 + [0.0]), np.array([_POS] * 3 + [1.0])
    low = np.concatenate([arm_low, arm_low, np.full(20, -_POS)])
    high = np.concatenate([arm_high, arm_high, np.full(20, _POS)])
    return spaces.Box(low, high, dtype=np.float64)


class BimanualCore:
    """The episode logic shared by the PettingZoo and Gymnasium views of one task."""

    def __init__(self, task: str | BimanualTaskSpec, *, width: int = 224, height: int = 224,
                 success_mode: str = "ever") -> None:  # noqa: D107
        self.task = task if isinstance(task, BimanualTaskSpec) else get_bimanual_task(task)
        self.success_mode = check_choice("success_mode", success_mode, SUCCESS_MODES)
        self.sim = BimanualSim(self.task, width=width, height=height)
        self.trackers = {
            side: StageTracker(
                self.task.arms[side].procedural_states,
                [[p.compile() for p in sorted(tests, key=lambda p: p.cost)] for tests in self.task.arms[side].stage_tests],
            )
            for side in AGENTS
        }
        self._success_terms = [(t.arm, t.predicate.compile(), t.negate) for t in self.task.success]
        obs_space = agent_observation_space()
        self._low, self._high = obs_space.low, obs_space.high
        self._obs = {side: np.zeros(AGENT_OBS_DIM) for side in AGENTS}
        self._prev = {side: np.zeros(18) for side in AGENTS}
        self._eval_info: dict[str, Any] = {"success": False}
        self.success = False
        self.succeeded = False  # the episode has succeeded at some step (is_success in "ever" mode)
        self.instruction = self.task.instruction
        self._dist_scale = 10.0

    # -- episode -------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> None:
        """New episode from ``rng`` (the caller's seeded generator)."""
        self.instruction = self.task.instructions[int(rng.integers(len(self.task.instructions)))]
        self.sim.reset(rng)
        self._observe(reset=True)
        for side in AGENTS:
            self.trackers[side].reset(self.sim.views[side])

    def step(self, actions: np.ndarray) -> None:
        """``actions``: (2, 4) float64, rows in :data:`AGENTS` order, already checked and clipped
        (:func:`~vlapro_envs.bimanual.inputs.check_joint_action`, :func:`~vlapro_envs.bimanual.inputs.check_agent_actions`)."""
        self.sim.step(actions)
        self._observe(reset=False)
        for side in AGENTS:
            self.trackers[side].update(self.sim.views[side])

    # -- observation ---------------------------------------------------------------------
    def _observe(self, *, reset: bool) -> None:
        sim, task, p = self.sim, self.task, self.sim.points
        hands = {side: sim.hand(side).copy() for side in AGENTS}
        grips = {side: sim.gripper(side) for side in AGENTS}
        for side, other in zip(AGENTS, AGENTS[::-1]):
            arm = task.arms[side]
            o = self._obs[side]
            cur = o[0:18]
            cur[0:3] = hands[side]
            cur[3] = grips[side]
            cur[4:7] = p[arm.obj]
            cur[7:11] = sim.quat_of(arm.obj)
            cur[11:14] = p[arm.obj2]
            cur[14:18] = sim.quat_of(arm.obj2)
            o[18:36] = cur if reset else self._prev[side]
            self._prev[side] = cur.copy()
            o[36:39] = p[arm.goal]
            o[39:42] = hands[other]
            o[42] = grips[other]
            _clip(o, self._low, self._high, out=o)
        # predicates read the clipped observation's points, as the single-arm suite does
        info: dict[str, Any] = {"success": False}
        for side in AGENTS:
            o = self._obs[side]
            self.sim.views[side].update_points(o[0:3], o[4:7], o[11:14], o[36:39], info, reset=reset)
        ok = True
        for side, test, negate in self._success_terms:
            if bool(test(self.sim.views[side])) == negate:
                ok = False
                break
        info["success"] = ok
        self.success = ok
        self.succeeded = ok if reset else self.succeeded or ok

    def observation(self, side: str) -> np.ndarray:
        """A fresh copy of ``side``'s observation."""
        return self._obs[side].copy()

    def state(self) -> np.ndarray:
        """The global state (28 numbers): see the module docstring."""
        out = np.zeros(STATE_DIM)
        for i, side in enumerate(AGENTS):
            out[4 * i:4 * i + 3] = self._obs[side][0:3]
            out[4 * i + 3] = self._obs[side][3]
        for j, o in enumerate(self.task.objects[:2]):
            out[8 + 7 * j:11 + 7 * j] = self.sim.points[o.name]
            out[11 + 7 * j:15 + 7 * j] = self.sim.quat_of(o.name)
        for i, side in enumerate(AGENTS):
            out[22 + 3 * i:25 + 3 * i] = self._obs[side][36:39]
        return np.clip(out, -_POS, _POS)

    # -- reward and annotation -----------------------------------------------------------
    def progress(self, side: str) -> float:
        """The arm's progress through its ``D_i`` in [0, 1]: finished stages, plus closeness to
        the grip point (first stage) or of the object to the arm's goal (later stages)."""
        arm, o = self.task.arms[side], self._obs[side]
        stage = self.trackers[side].stage
        if stage == 0:
            target, at = self.sim.points[arm.grip], o[0:3]
        else:
            target, at = o[36:39], o[4:7]
        closeness = 1.0 - math.tanh(self._dist_scale * float(np.linalg.norm(target - at)))
        return (stage + closeness) / (arm.num_stages + 1)

    def reward(self) -> float:
        """The shared reward: :data:`SUCCESS_BONUS` on success, else the arms' mean progress.

        Meta-World's shaped rewards are per-task code; this one is generic over the catalog's
        data (``D_i`` stages and points), a documented choice of this suite.
        """
        if self.success:
            return SUCCESS_BONUS
        return 0.5 * (self.progress(AGENTS[0]) + self.progress(AGENTS[1]))

    def arm_info(self, side: str) -> dict[str, Any]:
        """``side``'s annotation: ``task``, ``instruction``, ``stage``, ``procedural_state``, ``success``
        (this step's), and ``is_success``, where SB3's ``Monitor``, ``EvalCallback`` and
        ``rollout/success_rate`` look at an episode's last step, by :attr:`success_mode` as in the
        single-arm env: ``"ever"`` whether the episode has succeeded at any step so far, ``"final"``
        this step's ``success``."""
        tracker = self.trackers[side]
        return {
            "task": self.task.name,
            "instruction": self.instruction,
            "stage": tracker.stage,
            "procedural_state": tracker.state_dict(),
            "success": self.success,
            "is_success": self.succeeded if self.success_mode == "ever" else self.success,
        }
