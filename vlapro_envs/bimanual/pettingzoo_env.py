"""A bimanual task as a PettingZoo ``ParallelEnv``: agents ``left`` and ``right``, one shared reward.

Needs the ``pettingzoo`` extra (``pip install 'vlapro-envs[pettingzoo]'``); this module imports
PettingZoo at import time, so :mod:`vlapro_envs.bimanual` loads it only when
:func:`parallel_env` or :func:`env` is called. Its inputs go through the suite's one argument
check (:mod:`vlapro_envs.bimanual.inputs`), with the single-arm env's typed errors.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import conversions

from vlapro_envs.errors import check_int

from ..env import EnvClosedError, check_seed
from ..rendering import DEFAULT_CAMERA, FastRenderer
from .catalog import AGENTS, get_bimanual_task
from .core import BimanualCore, agent_observation_space, state_space
from .inputs import Lifecycle, check_agent_actions, check_bimanual_kwargs, check_options

__all__ = ["BimanualParallelEnv", "parallel_env", "env", "DEFAULT_TASK", "MAX_CYCLES"]

DEFAULT_TASK = "bimanual-handover"
MAX_CYCLES = 500
"""Steps before every agent is truncated (Meta-World's horizon, as the Gymnasium ids)."""


class BimanualParallelEnv(Lifecycle, ParallelEnv):
    """Two Sawyer arms acting at once on one task (see :mod:`vlapro_envs.bimanual`).

    Both agents have the same ``Box(-1, 1, (4,))`` action (``dx, dy, dz, grip``, as Meta-World)
    and the same 43-dim observation space (spaces are built once: ``observation_space(agent)``
    returns the same object every call). The reward is shared: both agents get the task's
    reward. ``infos[agent]`` holds that arm's ``procedural_state`` and ``stage`` in its own
    ``D_i``, the task's ``success`` at this step, ``is_success`` (by ``success_mode``, as in the
    Gymnasium view: ``"ever"``, the default, whether the episode has succeeded at any step so far;
    ``"final"``, this step's ``success``), ``task`` and ``instruction``. Every agent is truncated
    after ``max_cycles`` steps; with ``terminate_on_success`` both terminate on success.

    ``step(actions)`` takes a dict with one action per live agent: ``None``, a list, an unknown or
    misspelt agent key or a missing agent raise :class:`~vlapro_envs.env.ActionError`.
    ``reset(options=...)`` takes ``{'task': name}``; any other key warns once and is ignored
    (PettingZoo's ``parallel_api_test`` passes ``{"options": 1}``).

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
        success_mode: str = "ever",
    ) -> None:
        self._closed = True  # until construction succeeds
        self._renderer: FastRenderer | None = None
        spec = get_bimanual_task(task)
        # the suite's one check of constructor arguments, before anything is built
        kw = check_bimanual_kwargs(render_mode=render_mode, camera_name=camera_name, width=width, height=height,
                                   terminate_on_success=terminate_on_success, success_mode=success_mode)
        self.task = spec
        self._label = f"the parallel env of {spec.name}"
        self.max_cycles = check_int("max_cycles", max_cycles, low=1)
        self.render_mode = kw["render_mode"]
        self.terminate_on_success = kw["terminate_on_success"]
        self.success_mode = kw["success_mode"]
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.core = BimanualCore(spec, width=kw["width"], height=kw["height"], success_mode=self.success_mode)
        self._obs_space = agent_observation_space()
        self._act_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.observation_spaces = {a: self._obs_space for a in AGENTS}
        self.action_spaces = {a: self._act_space for a in AGENTS}
        self.state_space = state_space()
        self._rng = np.random.default_rng()
        self._steps = 0
        self._warned_options: set[str] = set()
        if self.render_mode == "rgb_array":
            self._renderer = FastRenderer(self.core.sim.model, width=kw["width"], height=kw["height"],
                                          camera_name=kw["camera_name"])
        self._closed = False
        self._needs_reset = True

    # The same object on every call (PettingZoo's parallel_api_test, RLlib's identical-space rule).
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        self.check_open("reset")
        seed = check_seed(seed)
        check_options(options, self.task.name, self._label, warned=self._warned_options)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = list(AGENTS)
        self._steps = 0
        self.core.reset(np.random.default_rng(int(self._rng.integers(2**63 - 1))))
        self._needs_reset = False
        obs = {a: self.core.observation(a) for a in self.agents}
        return obs, {a: self.core.arm_info(a) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        self.check_ready("step")
        if not self.agents:
            raise EnvClosedError(f"step() after the episode ended (every agent is done) in {self._label}; "
                                 "call reset() first")
        self.core.step(check_agent_actions(actions, self.agents))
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
        self.check_ready("state")
        return self.core.state()

    def render(self) -> np.ndarray | None:
        self.check_ready("render")
        if self._renderer is None:
            return None
        return self._renderer.render(self.core.sim.data)

    def close(self) -> None:
        """Free the renderer; idempotent. The env refuses reset/step/render/state afterwards."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._closed = True
        self._needs_reset = True
        self.agents = []


def parallel_env(task: str = DEFAULT_TASK, **kwargs: Any) -> BimanualParallelEnv:
    """The parallel env of ``task`` (keyword arguments: see :class:`BimanualParallelEnv`)."""
    return BimanualParallelEnv(task, **kwargs)


def env(task: str = DEFAULT_TASK, **kwargs: Any):
    """The AEC form, by PettingZoo's own conversion (``parallel_to_aec``, order-enforcing)."""
    return conversions.parallel_to_aec(parallel_env(task, **kwargs))

