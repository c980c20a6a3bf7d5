"""The Gymnasium view of a bimanual task: one 8-dim action (left arm, then right arm).

Its inputs go through the suite's one argument check (:mod:`vlapro_envs.bimanual.inputs`), with
the single-arm env's typed errors: a bad constructor argument, seed or option raises
:class:`~vlapro_envs.errors.ConfigError`, a bad action :class:`~vlapro_envs.env.ActionError`,
``step``/``render`` before the first ``reset`` and anything after ``close()``
:class:`~vlapro_envs.env.EnvClosedError`.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vlapro_envs.errors import check_choice

from ..catalog import SPLITS
from ..env import OBS_MODES, check_seed
from ..family import MultiTaskEnv
from ..rendering import DEFAULT_CAMERA, FastRenderer
from .catalog import AGENTS, bimanual_splits, get_bimanual_task
from .core import BimanualCore, agent_observation_space
from .inputs import Lifecycle, check_bimanual_kwargs, check_joint_action, check_options

__all__ = ["BimanualGymEnv", "BimanualFamilyEnv", "OBS_MODES", "joint_observation_space"]


def joint_observation_space() -> spaces.Box:
    """Both agents' observations side by side (86 numbers: left's 43, then right's 43)."""
    one = agent_observation_space()
    return spaces.Box(np.concatenate([one.low, one.low]), np.concatenate([one.high, one.high]), dtype=np.float64)


def _observation_space(obs_mode: str, width: int, height: int) -> spaces.Space:
    state = joint_observation_space()
    pixels = spaces.Box(0, 255, (int(height), int(width), 3), dtype=np.uint8)
    return {"state": state, "pixels": pixels, "state+pixels": spaces.Dict({"state": state, "pixels": pixels})}[obs_mode]


class BimanualGymEnv(Lifecycle, gym.Env[Any, np.ndarray]):
    """A two-arm task as one Gymnasium env: ``action[0:4]`` drives the left arm, ``[4:8]`` the right.

    The observation is the two agents' observations concatenated (see
    :mod:`vlapro_envs.bimanual.core`). ``info`` keeps the suite's annotation contract:
    ``procedural_state`` and ``stage`` are the task's primary arm's (its ``D_i`` is the one
    :func:`~vlapro_envs.bimanual.catalog.task_view` reports), ``info["arms"]`` holds both arms'
    ``procedural_state`` and ``stage``, ``success`` is the task's at this step and ``is_success``
    SB3's success flag, by ``success_mode``. The time limit is the registered ``TimeLimit`` (500
    steps), as for the single-arm ids. ``reset(seed=s)`` fixes the episode and its first frame.

    Args:
        task: bimanual task name, e.g. ``"bimanual-handover"``.
        obs_mode: ``"state"`` (86-dim Box), ``"pixels"`` or ``"state+pixels"``.
        render_mode: ``None`` or ``"rgb_array"``.
        camera_name, width, height: the frame (default ``corner2``, 224x224; cameras:
            :data:`vlapro_envs.bimanual.inputs.CAMERAS`).
        terminate_on_success: end the episode on success (default: never terminates).
        success_mode: what ``info["is_success"]`` (SB3's success rate) reports, as in the single-arm
            env (:data:`~vlapro_envs.env.SUCCESS_MODES`): ``"ever"`` (default), True from the
            episode's first successful step to its end (Meta-World's convention); ``"final"``, the
            current step's ``success``. ``info["success"]`` is always the current step's.

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> env = gym.make("VLAPro/bimanual-handover-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape, info["arms"]["right"]["procedural_state"]["action"]
        ((86,), (8,), 'pick')
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(
        self,
        task: str,
        *,
        obs_mode: str = "state",
        render_mode: str | None = None,
        camera_name: str = DEFAULT_CAMERA,
        width: int = 224,
        height: int = 224,
        terminate_on_success: bool = False,
        success_mode: str = "ever",
    ) -> None:
        self._closed = True  # until construction succeeds: close() has nothing to free
        self._renderer: FastRenderer | None = None
        spec = get_bimanual_task(task)
        # the suite's one check of constructor arguments, before anything is built
        kw = check_bimanual_kwargs(obs_mode=obs_mode, render_mode=render_mode, camera_name=camera_name, width=width,
                                   height=height, terminate_on_success=terminate_on_success, success_mode=success_mode)
        obs_mode, render_mode, width, height = kw["obs_mode"], kw["render_mode"], kw["width"], kw["height"]
        self.observation_space = _observation_space(obs_mode, width, height)
        self.action_space = spaces.Box(-1.0, 1.0, (8,), dtype=np.float32)
        self.obs_mode, self.render_mode = obs_mode, render_mode
        self.terminate_on_success = kw["terminate_on_success"]
        self.success_mode = kw["success_mode"]
        self.core = BimanualCore(spec, width=width, height=height, success_mode=self.success_mode)
        self.task = spec
        self._label = spec.env_id
        if obs_mode != "state" or render_mode == "rgb_array":
            self._renderer = FastRenderer(self.core.sim.model, width=width, height=height,
                                          camera_name=kw["camera_name"])
        self._closed = False
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self.check_open("reset")
        seed = check_seed(seed)
        check_options(options, self.task.name, self.task.env_id)
        super().reset(seed=seed)
        self.core.reset(np.random.default_rng(int(self.np_random.integers(2**63 - 1))))
        self._needs_reset = False
        return self._observe(), self._info()

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            self.check_ready("step")
        self.core.step(check_joint_action(action))
        info = self._info()
        return self._observe(), float(self.core.reward()), bool(self.terminate_on_success and info["success"]), False, info

    def render(self) -> np.ndarray | None:
        self.check_ready("render")
        if self.render_mode == "rgb_array":
            return self._frame()
        return None

    def close(self) -> None:
        """Free the renderer; idempotent. The env refuses reset/step/render afterwards."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._closed = True
        self._needs_reset = True

    @property
    def instruction(self) -> str:
        return self.core.instruction

    def _frame(self) -> np.ndarray:
        assert self._renderer is not None  # built whenever frames are drawn; close() is refused first
        return self._renderer.render(self.core.sim.data)

    def _observe(self) -> Any:
        if self.obs_mode == "pixels":
            return self._frame()
        state = np.concatenate([self.core.observation(side) for side in AGENTS])
        if self.obs_mode == "state":
            return state
        return {"state": state, "pixels": self._frame()}

    def _info(self) -> dict[str, Any]:
        arms = {side: self.core.arm_info(side) for side in AGENTS}
        info = dict(arms[self.task.primary])
        info["arms"] = {side: {"stage": a["stage"], "procedural_state": a["procedural_state"]} for side, a in arms.items()}
        return info


class BimanualFamilyEnv(MultiTaskEnv):
    """All bimanual tasks of one split; each reset draws one (or takes ``options={"task": name}``).

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> env = gym.make("VLAPro/bimanual-unseen-v0")
        >>> _, info = env.reset(seed=0, options={"task": "bimanual-stack"})
        >>> info["task"]
        'bimanual-stack'
        >>> env.close()
    """

    metadata = BimanualGymEnv.metadata

    def __init__(self, split: str, **task_kwargs: Any) -> None:
        splits = bimanual_splits()
        check_choice("split", split, [s for s in SPLITS if s in splits])
        self.split = split
        super().__init__(f"bimanual/{split}", tuple(splits[split]), BimanualGymEnv, **task_kwargs)
