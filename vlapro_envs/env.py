"""One task of the suite as a Gymnasium env: Meta-World physics, fixed, and annotated.

What it changes on top of stock Meta-World 3.1.1 (each measured there):

* ``reset(seed=s)`` fully determines object and goal positions and the instruction
  (stock ignores the seed and reads the global ``np.random``);
* the observation returned by ``reset`` is computed after ``mj_forward`` (stock returns object
  positions from before the reset for articulated tasks, e.g. drawer, dial);
* ``observation_space`` contains every observation (stock fails ``check_env``);
* an action that is not 4 finite numbers raises ``ValueError``; finite values outside
  ``[-1, 1]`` are clipped, as Meta-World itself does;
* no exception at step 500: the registered ``TimeLimit`` truncates (``max_episode_steps``);
* ``info`` carries the ground-truth annotation at reset and every step: ``task``,
  ``instruction``, ``stage``, ``procedural_state`` and ``success``.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import math

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy._core.umath import clip as _clip  # the ufunc: np.clip's wrapper costs 2 us a call

from .annotation import StageTracker
from .catalog import get_task
from .predicates import SimView
from .rendering import DEFAULT_CAMERA, FastRenderer

__all__ = ["VLAProTaskEnv", "OBS_MODES", "make_observation_space", "STATE_DIM"]

OBS_MODES = ("state", "pixels", "state+pixels")
STATE_DIM = 39
_HAND_LOW = np.array([-0.525, 0.348, -0.0525])
_HAND_HIGH = np.array([0.525, 1.025, 0.7])
_POS_BOUND = 3.0


def _state_space() -> spaces.Box:
    """Task-independent bounds for the 39-dim Meta-World state (identical for every task)."""
    frame_low = np.concatenate([_HAND_LOW, [0.0], np.full(14, -_POS_BOUND)])
    frame_high = np.concatenate([_HAND_HIGH, [1.0], np.full(14, _POS_BOUND)])
    low = np.concatenate([frame_low, frame_low, np.full(3, -_POS_BOUND)])
    high = np.concatenate([frame_high, frame_high, np.full(3, _POS_BOUND)])
    return spaces.Box(low, high, dtype=np.float64)


def make_observation_space(obs_mode: str, width: int, height: int) -> spaces.Space:
    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs_mode must be one of {list(OBS_MODES)}, got {obs_mode!r}")
    state = _state_space()
    pixels = spaces.Box(0, 255, (int(height), int(width), 3), dtype=np.uint8)
    if obs_mode == "state":
        return state
    if obs_mode == "pixels":
        return pixels
    return spaces.Dict({"state": state, "pixels": pixels})


class VLAProTaskEnv(gym.Env[Any, np.ndarray]):
    """A Meta-World task with seeding, spaces, and ground-truth procedural states fixed.

    Args:
        task: catalog name, e.g. ``"pick-place"`` (see :func:`vlapro_envs.list_tasks`).
        obs_mode: ``"state"`` (39-dim Box, default), ``"pixels"`` (uint8 image Box) or
            ``"state+pixels"`` (Dict with both).
        render_mode: ``None``, ``"rgb_array"`` (fast upright frames) or ``"human"``.
        camera_name: one of :data:`vlapro_envs.rendering.CAMERAS` (default ``"corner2"``).
        width, height: frame size for pixels and ``rgb_array`` (default 224x224).
        terminate_on_success: end the episode (``terminated=True``) on success. Meta-World's
            convention, the default, never terminates.

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> env = gym.make("VLAPro/pick-place-v0")
        >>> obs, info = env.reset(seed=3)
        >>> info["procedural_state"]["action"], info["stage"], obs.shape
        ('pick', 0, (39,))
        >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 80}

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
    ) -> None:
        from metaworld.env_dict import ENV_CLS_MAP

        from .variants import VARIANT_ENVS

        self.task = get_task(task)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.observation_space = make_observation_space(obs_mode, width, height)
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.terminate_on_success = bool(terminate_on_success)

        mw_kwargs: dict[str, Any] = {"width": int(width), "height": int(height)}
        if render_mode == "human":
            mw_kwargs.update(render_mode="human", camera_name=camera_name)
        mw_cls = ENV_CLS_MAP.get(self.task.metaworld_env) or VARIANT_ENVS[self.task.metaworld_env]
        mw = mw_cls(**mw_kwargs)
        mw._partially_observable = False  # goal position in obs[36:39]
        mw.__dict__.pop("sawyer_observation_space", None)
        mw._set_task_called = True
        mw._freeze_rand_vec = False
        mw.seeded_rand_vec = True  # positions come from mw.np_random, which reset() seeds
        mw.max_path_length = np.iinfo(np.int64).max  # truncation is the TimeLimit's job
        self.unwrapped_metaworld = mw
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

        self._renderer: FastRenderer | None = None
        if obs_mode != "state" or render_mode == "rgb_array":
            self._renderer = FastRenderer(mw.model, width=width, height=height, camera_name=camera_name)
        self._view = SimView(mw)
        self._tracker = StageTracker(
            self.task.procedural_states,
            # cheap tests first: a stage's conjunction stops at the first false one
            [[p.compile() for p in sorted(tests, key=lambda p: p.cost)] for tests in self.task.stage_tests],
        )
        bounds = _state_space()
        self._low, self._high = bounds.low, bounds.high
        self._instruction = self.task.instruction
        self._zero_action = np.zeros(4, dtype=np.float64)
        self._last_frame: np.ndarray | None = None

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options:
            unknown = sorted(set(options) - {"task"})
            if unknown or options.get("task", self.task.name) != self.task.name:
                raise ValueError(
                    f"{self.task.env_id} accepts options {{'task': {self.task.name!r}}} only, got {options!r}"
                )
        mw = self.unwrapped_metaworld
        mw.np_random = np.random.default_rng(int(self.np_random.integers(2**63 - 1)))
        self._instruction = self.task.instructions[int(self.np_random.integers(len(self.task.instructions)))]
        mw.reset()
        mujoco.mj_forward(mw.model, mw.data)  # stock returns pre-reset object positions
        mw._prev_obs = mw._get_curr_obs_combined_no_goal()
        state = _clip(mw._get_obs(), self._low, self._high)
        _, mw_info = mw.evaluate_state(state, self._zero_action)
        self._view.update(state, mw_info, reset=True)
        self._tracker.reset(self._view)
        return self._observe(state), self._info(mw_info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        a = np.array(action, dtype=np.float64)  # a copy: clipping below must not touch the caller's
        if a.shape != (4,):
            raise ValueError(f"action must have shape (4,) (dx, dy, dz, grip), got shape {a.shape}")
        for x in a.tolist():
            if not -1.0 <= x <= 1.0:  # rare path: NaN fails both comparisons
                if not math.isfinite(x):
                    raise ValueError(f"action must be finite, got {a.tolist()}")
                _clip(a, -1.0, 1.0, out=a)
                break
        state, reward, _, _, mw_info = self.unwrapped_metaworld.step(a)
        _clip(state, self._low, self._high, out=state)
        self._view.update(state, mw_info)
        self._tracker.update(self._view)
        info = self._info(mw_info)
        terminated = self.terminate_on_success and info["success"]
        return self._observe(state), float(reward), terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self._frame()
        if self.render_mode == "human":
            return self.unwrapped_metaworld.render()
        return None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.unwrapped_metaworld.close()

    # -- helpers ---------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        """The paraphrase drawn for the current episode."""
        return self._instruction

    @property
    def stage(self) -> int:
        return self._tracker.stage

    def _frame(self) -> np.ndarray:
        assert self._renderer is not None
        return self._renderer.render(self.unwrapped_metaworld.data)

    def _observe(self, state: np.ndarray) -> Any:
        if self.obs_mode == "state":
            return state
        if self.obs_mode == "pixels":
            return self._frame()
        return {"state": state, "pixels": self._frame()}

    def _info(self, mw_info: dict[str, Any]) -> dict[str, Any]:
        info = {k: float(v) for k, v in mw_info.items() if k != "success"}
        info.update(
            task=self.task.name,
            instruction=self._instruction,
            stage=self._tracker.stage,
            procedural_state=self._tracker.state_dict(),
            success=bool(mw_info.get("success", False)),
        )
        return info
