"""A bimanual task as a PettingZoo ``ParallelEnv``: agents ``left`` and ``right``, one shared reward.

Needs the ``pettingzoo`` extra (``pip install 'vlapro-envs[pettingzoo]'``); this module imports
PettingZoo at import time, so :mod:`vlapro_envs.bimanual` loads it only when
:func:`parallel_env` or :func:`env` is called.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import conversions

from ..env import check_env_kwargs
from ..rendering import DEFAULT_CAMERA, FastRenderer
from .catalog import AGENTS, CatalogError, get_bimanual_task
from .core import BimanualCore, agent_observation_space, state_space

__all__ = ["BimanualParallelEnv", "parallel_env", "env", "DEFAULT_TASK", "MAX_CYCLES"]

DEFAULT_TASK = "bimanual-handover"
MAX_CYCLES = 500
"""Steps before every agent is truncated (Meta-World's horizon, as the Gymnasium ids)."""


class BimanualParallelEnv(ParallelEnv):
    """Two Sawyer arms acting at once on one task (see :mod:`vlapro_envs.bimanual`).

    Both agents have the same ``Box(-1, 1, (4,))`` action (``dx, dy, dz, grip``, as Meta-World)
    and the same 43-dim observation space (spaces are built once: ``observation_space(agent)``
    returns the same object every call). The reward is shared: both agents get the task's
    reward. ``infos[agent]`` holds that arm's ``procedural_state`` and ``stage`` in its own
    ``D_i``, the task's ``success``, ``task`` and ``instruction``. Every agent is truncated
    after ``max_cycles`` steps; with ``terminate_on_success`` both terminate on success.

    Example:
        >>> from vlapro_envs.bimanual import parallel_env
        >>> env = parallel_env("bimanual-lift")
        >>> obs, infos = env.reset(seed=0)
        >>> sorted(obs), obs["left"].shape, infos["right"]["procedural_state"]["action"]
        (['left', 'right'], (43,), 'reach')
        >>> env.close()
    """

    metadata = {"name": "vlapro_bimanual_v0", "render_modes": ["rgb_array"], "render_fps": 80, "is_parallelizable": True}

    def __init__(
        self,
        task: str = DEFAULT_TASK,
        *,
        max_cycles: int = MAX_CYCLES,
        render_mode: str | None = None,
        camera_name: str = DEFAULT_CAMERA,
        width: int = 224,
        height: int = 224,
        terminate_on_success: bool = False,
    ) -> None:
        spec = get_bimanual_task(task)
        # the suite's one check of constructor arguments (sizes, flags), before anything is built
        checked = check_env_kwargs(width=width, height=height, terminate_on_success=terminate_on_success)
        width, height, terminate_on_success = checked["width"], checked["height"], checked["terminate_on_success"]
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, (int, np.integer)) or max_cycles < 1:
            raise CatalogError(f"max_cycles must be an int >= 1, got {max_cycles!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise CatalogError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.task = spec
        self.max_cycles = int(max_cycles)
        self.render_mode = render_mode
        self.terminate_on_success = bool(terminate_on_success)
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.core = BimanualCore(spec, width=width, height=height)
        self._obs_space = agent_observation_space()
        self._act_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.observation_spaces = {a: self._obs_space for a in AGENTS}
        self.action_spaces = {a: self._act_space for a in AGENTS}
        self.state_space = state_space()
        self._rng = np.random.default_rng()
        self._steps = 0
        self._renderer: FastRenderer | None = None
        if render_mode == "rgb_array":
            self._renderer = FastRenderer(self.core.sim.model, width=width, height=height, camera_name=camera_name)

    # The same object on every call (PettingZoo's parallel_api_test, RLlib's identical-space rule).
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(AGENTS)
        self._steps = 0
        self.core.reset(np.random.default_rng(int(self._rng.integers(2**63 - 1))))
        obs = {a: self.core.observation(a) for a in self.agents}
        return obs, {a: self.core.arm_info(a) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise CatalogError("step() after every agent is done; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise CatalogError(f"actions lack agents {missing}; give one Box(-1, 1, (4,)) action per agent in {self.agents}")
        joint = np.stack([BimanualCore.check_action(actions[a], (4,), f"agent {a!r}") for a in AGENTS])
        self.core.step(joint)
        self._steps += 1
        reward = float(self.core.reward())
        done = bool(self.terminate_on_success and self.core.success)
        truncated = self._steps >= self.max_cycles
        agents = self.agents
        obs = {a: self.core.observation(a) for a in agents}
        rewards = {a: reward for a in agents}
        terminations = {a: done for a in agents}
        truncations = {a: truncated and not done for a in agents}
        infos = {a: self.core.arm_info(a) for a in agents}
        if done or truncated:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return self.core.state()

    def render(self) -> np.ndarray | None:
        if self._renderer is None:
            return None
        return self._renderer.render(self.core.sim.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(task: str = DEFAULT_TASK, **kwargs: Any) -> BimanualParallelEnv:
    """The parallel env of ``task`` (keyword arguments: see :class:`BimanualParallelEnv`)."""
    return BimanualParallelEnv(task, **kwargs)


def env(task: str = DEFAULT_TASK, **kwargs: Any):
    """The AEC form, by PettingZoo's own conversion (``parallel_to_aec``, order-enforcing)."""
    return conversions.parallel_to_aec(parallel_env(task, **kwargs))

