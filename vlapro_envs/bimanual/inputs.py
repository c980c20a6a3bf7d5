"""The bimanual family's input checks: the suite's one argument check, shared by both views.

The Gymnasium view (:class:`~vlapro_envs.bimanual.gym_env.BimanualGymEnv`) and the PettingZoo
view (:class:`~vlapro_envs.bimanual.pettingzoo_env.BimanualParallelEnv`) check what they are given
here, with the single-arm env's validators and error classes (:mod:`vlapro_envs.env`,
:mod:`vlapro_envs.errors`), so a bad input gets the same typed, clear error in every env of the
suite:

* constructor arguments: :func:`check_bimanual_kwargs` (:class:`~vlapro_envs.errors.ConfigError`);
* ``reset(seed=...)``: :func:`~vlapro_envs.env.check_seed` (``None`` or an int >= 0; ``True``,
  ``-1``, ``"0"`` refused);
* ``reset(options=...)``: :func:`check_options`, over the suite's one rule
  (:func:`~vlapro_envs.env.check_reset_options`): ``None`` or a dict; ``{'task': name}`` must name
  this env's task; the pass-through keys (LeRobot's ``lerobot_new_rollout``) are ignored. Any other
  key is refused by the Gymnasium view, as by the single-arm env; the PettingZoo view warns once
  per key (:class:`IgnoredOptionWarning`) and ignores it, because PettingZoo's own
  ``parallel_api_test`` calls ``reset(options={"options": 1})``;
* actions: :func:`~vlapro_envs.env.check_action` (finite real numbers, clipped to [-1, 1]; the
  Gymnasium view takes 8, each agent 4) and :func:`check_agent_actions` (a dict with one action
  per live agent, no unknown or misspelt key): :class:`~vlapro_envs.env.ActionError`;
* the order of calls: :class:`Lifecycle` (``step``/``render``/``state`` before the first ``reset``
  and anything after ``close()`` raise :class:`~vlapro_envs.env.EnvClosedError`).

Example:
    >>> check_agent_actions({"left": [0, 0, 0, 1], "rihgt": [0, 0, 0, 0]}, ["left", "right"])
    Traceback (most recent call last):
    ...
    vlapro_envs.env.ActionError: actions have unknown agent keys ['rihgt'] and lack agents ['right']; give one action per agent in ['left', 'right']; got {'left': [0, 0, 0, 1], 'rihgt': [0, 0, 0, 0]}
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from vlapro_envs.errors import ConfigError, VLAProError, check_choice, short_repr

from ..env import (PASS_THROUGH_RESET_OPTIONS, ActionError, EnvClosedError, check_action, check_env_kwargs,
                   check_reset_options)
from .catalog import AGENTS
from .scene import WORLD_CAMERAS

__all__ = [
    "CAMERAS",
    "RENDER_MODES",
    "JOINT_ACTION_RULE",
    "IgnoredOptionWarning",
    "Lifecycle",
    "check_bimanual_kwargs",
    "check_options",
    "check_joint_action",
    "check_agent_actions",
]

CAMERAS = WORLD_CAMERAS
"""Cameras a bimanual env renders from (the scene's world cameras)."""
RENDER_MODES = (None, "rgb_array")
JOINT_ACTION_RULE = ("must be 8 finite real numbers (the left arm's dx, dy, dz, grip, then the right arm's); "
                     "values outside [-1, 1] are clipped")


class IgnoredOptionWarning(VLAProError, UserWarning):
    """A ``reset`` option key the PettingZoo view does not know, ignored (said once per key and env)."""


def check_bimanual_kwargs(*, obs_mode: Any = "state", render_mode: Any = None, camera_name: Any = "corner2",
                          width: Any = 224, height: Any = 224, terminate_on_success: Any = False,
                          success_mode: Any = "ever") -> dict[str, Any]:
    """The constructor arguments of a bimanual env, checked by the suite's one check (:func:`~vlapro_envs.env.check_env_kwargs`).

    ``render_mode`` and ``camera_name`` are narrower than the single-arm env's: ``None`` or
    ``"rgb_array"``, and one of :data:`CAMERAS`; ``success_mode`` is the single-arm env's (one of
    :data:`~vlapro_envs.env.SUCCESS_MODES`). Raises :class:`~vlapro_envs.errors.ConfigError`.
    """
    out = check_env_kwargs(obs_mode=obs_mode, width=width, height=height, terminate_on_success=terminate_on_success,
                           success_mode=success_mode)
    out["render_mode"] = check_choice("render_mode", render_mode, RENDER_MODES)
    out["camera_name"] = check_choice("camera_name", camera_name, CAMERAS)
    return out


def check_options(options: Any, task: str, env_id: str, *, warned: set[str] | None = None) -> dict[str, Any]:
    """``reset(options=...)`` by the suite's one rule (:func:`~vlapro_envs.env.check_reset_options`):
    ``None`` or a dict; ``'task'``, if given, must be ``task``; the pass-through keys
    (:data:`~vlapro_envs.env.PASS_THROUGH_RESET_OPTIONS`) are accepted and ignored.

    ``warned`` ``None`` (the Gymnasium view): any other key is refused, as the single-arm env does.
    A set (the PettingZoo view): any other key warns once (:class:`IgnoredOptionWarning`; the key is
    added to the set) and is ignored. Returns the options the env uses; raises
    :class:`~vlapro_envs.errors.ConfigError`.
    """
    if warned is not None and isinstance(options, dict):
        extra = [k for k in options if k != "task" and k not in PASS_THROUGH_RESET_OPTIONS]
        for key in extra:
            if repr(key) not in warned:
                warned.add(repr(key))
                warnings.warn(f"{env_id}: reset option {short_repr(key)} is not one of this env's ('task' and "
                              f"{sorted(PASS_THROUGH_RESET_OPTIONS)}) and is ignored", IgnoredOptionWarning,
                              stacklevel=3)
        options = {k: v for k, v in options.items() if k not in extra}
    checked = check_reset_options(options, env_id)
    if "task" in checked and not (isinstance(checked["task"], str) and checked["task"] == task):
        raise ConfigError("options", options, f"must be None, {{}} or {{'task': {task!r}}} ({env_id} accepts options "
                                              f"{{'task': {task!r}}} only, plus the pass-through keys "
                                              f"{sorted(PASS_THROUGH_RESET_OPTIONS)})")
    return checked


def check_joint_action(action: Any) -> np.ndarray:
    """The Gymnasium view's action: 8 finite numbers as a (2, 4) float64 array (rows in :data:`AGENTS` order)."""
    return check_action(action, 8, rule=JOINT_ACTION_RULE).reshape(2, 4)


def check_agent_actions(actions: Any, agents: list[str]) -> np.ndarray:
    """The PettingZoo view's actions: a dict with one 4-number action per live agent, as a (2, 4) array.

    Refused with :class:`~vlapro_envs.env.ActionError`: anything but a mapping (``None``, a list),
    an unknown or misspelt agent key, a missing agent, and any agent's action that
    :func:`~vlapro_envs.env.check_action` refuses (the message names the agent).
    """
    if not isinstance(actions, Mapping):
        raise ActionError(f"actions must be a dict {{agent: action}} with one Box(-1, 1, (4,)) action per agent in "
                          f"{agents}; got {short_repr(actions)}")
    unknown = sorted((repr(k) for k in actions if k not in agents), key=str)
    missing = [a for a in agents if a not in actions]
    if unknown or missing:
        parts = ([f"have unknown agent keys [{', '.join(unknown)}]"] if unknown else []) + (
            [f"lack agents {missing}"] if missing else [])
        raise ActionError(f"actions {' and '.join(parts)}; give one action per agent in {agents}; "
                          f"got {short_repr(actions)}")
    return np.stack([check_action(actions[a], who=f"agent {a!r}'s action") for a in AGENTS])


class Lifecycle:
    """The order of calls: ``reset`` before ``step``/``render``/``state``, nothing after ``close()``.

    A view names itself in ``_label`` (its id), sets ``_closed = True`` in ``close()`` and
    ``_needs_reset = False`` after each reset.
    """

    _label = "the bimanual env"
    _closed = False
    _needs_reset = True

    def check_open(self, what: str) -> None:
        """:class:`~vlapro_envs.env.EnvClosedError` if the env was closed."""
        if self._closed:
            raise EnvClosedError(f"{what}() on a closed env ({self._label}); make a new one")

    def check_ready(self, what: str) -> None:
        """:class:`~vlapro_envs.env.EnvClosedError` if closed, or before the first ``reset()``."""
        self.check_open(what)
        if self._needs_reset:
            raise EnvClosedError(f"{self._label}: call reset() before the first {what}()")
