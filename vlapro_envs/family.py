"""A family split (e.g. press / unseen) as one multi-task env that draws a task per reset."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from vlapro_envs.errors import ConfigError, check_choice

from .catalog import family_name, list_families
from .env import VLAProTaskEnv, check_reset_options, check_seed
from .tracks import track_families

__all__ = ["MultiTaskEnv", "VLAProFamilyEnv"]


class MultiTaskEnv(gym.Env[Any, np.ndarray]):
    """Several task envs behind one: each reset draws a task (or takes ``options={"task": name}``).

    The task is drawn from this env's own generator, so ``reset(seed=s)`` fixes the task as well
    as the episode. Every task shares one observation and action space. ``task_env`` builds a
    task's env (``task_env(name, **task_kwargs)``) the first time it is drawn. Subclasses name
    the task set (:class:`VLAProFamilyEnv`: a family split; the bimanual family's splits).
    """

    def __init__(self, label: str, tasks: tuple[str, ...], task_env: Any, **task_kwargs: Any) -> None:
        self.label = label
        self.tasks: tuple[str, ...] = tuple(tasks)
        self._task_env = task_env
        self._kwargs = task_kwargs
        self._envs: dict[str, Any] = {}
        self._current = self._env(self.tasks[0])
        self.observation_space = self._current.observation_space
        self.action_space = self._current.action_space
        self.render_mode = self._current.render_mode

    def _env(self, task: str) -> Any:
        if task not in self._envs:
            self._envs[task] = self._task_env(task, **self._kwargs)
        return self._envs[task]

    @property
    def current_task(self) -> str:
        return self._current.task.name

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        seed = check_seed(seed)
        options = check_reset_options(options, self.label)  # the suite's one rule (vlapro_envs.env)
        if "task" in options:
            task = options["task"]
            if not isinstance(task, str) or task not in self.tasks:
                raise ConfigError(
                    "options['task']", task,
                    f"is not in {self.label}; choose one of {list(self.tasks)} (omit it to draw one)",
                )
        super().reset(seed=seed)
        if "task" not in options:
            task = self.tasks[int(self.np_random.integers(len(self.tasks)))]
        self._current = self._env(task)
        return self._current.reset(seed=int(self.np_random.integers(2**63 - 1)))

    def step(self, action: Any):
        return self._current.step(action)

    def render(self):
        return self._current.render()

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


class VLAProFamilyEnv(MultiTaskEnv):
    """All tasks of one family and split; each reset draws one (or takes ``options={"task": name}``).

    The task is drawn from the env's own generator, so ``reset(seed=s)`` fixes the task as well
    as the episode. Every task shares one observation and action space. Keyword arguments are
    passed to each task's :class:`~vlapro_envs.env.VLAProTaskEnv`; a task's env is built the
    first time it is drawn.

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> env = gym.make("VLAPro/press-unseen-v0")
        >>> _, info = env.reset(seed=0, options={"task": "door-lock"})
        >>> info["task"]
        'door-lock'
        >>> env.close()
    """

    metadata = VLAProTaskEnv.metadata

    def __init__(self, family: str, split: str, **task_kwargs: Any) -> None:
        families = {**list_families(), **track_families()}  # the open track's families, then each track's
        family = family_name(family, families)  # pick-place or pick_place
        check_choice(f"split of family {family!r}", split, sorted(families[family]))
        self.family, self.split = family, split
        super().__init__(f"{family}/{split}", tuple(families[family][split]), VLAProTaskEnv, **task_kwargs)
