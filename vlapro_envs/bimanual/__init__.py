"""Two Meta-World Sawyer arms on one table: PettingZoo parallel envs and ``VLAPro/bimanual-*`` Gymnasium ids.

The tasks (:func:`list_bimanual_tasks`) are data (``vlapro_envs/data/bimanual_tasks.json``):
objects, goals, success, and per arm a procedural state sequence ``D_i`` annotated at every step
by the suite's own predicates and stage tracker. Three views of one physics
(:class:`~vlapro_envs.bimanual.core.BimanualCore`):

* :func:`parallel_env` (PettingZoo, agents ``left``/``right``, shared reward) and :func:`env`
  (its AEC form by PettingZoo's conversion): need ``pip install 'vlapro-envs[pettingzoo]'``;
* ``gym.make("VLAPro/bimanual-<task>-v0")``: one 8-dim action, no extra needed;
* ``gym.make("VLAPro/bimanual-<split>-v0")``: a split's tasks, one drawn per reset.

Example:
    >>> from vlapro_envs.bimanual import parallel_env
    >>> env = parallel_env("bimanual-handover")
    >>> obs, infos = env.reset(seed=0)
    >>> obs, rewards, terms, truncs, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    >>> infos["left"]["procedural_state"]["action"], rewards["left"] == rewards["right"]
    ('pick', True)
    >>> env.close()
"""

from __future__ import annotations

from typing import Any

from vlapro_envs.errors import VLAProError

from .catalog import (
    AGENTS,
    BimanualTaskSpec,
    UnknownBimanualTaskError,
    bimanual_splits,
    get_bimanual_task,
    list_bimanual_tasks,
    resolve_task,
    task_view,
)
from .registration import bimanual_ids, register_bimanual_envs

__all__ = [
    "AGENTS",
    "BimanualTaskSpec",
    "UnknownBimanualTaskError",
    "PettingZooMissingError",
    "bimanual_splits",
    "get_bimanual_task",
    "list_bimanual_tasks",
    "resolve_task",
    "task_view",
    "bimanual_ids",
    "register_bimanual_envs",
    "parallel_env",
    "env",
    "make_expert",
]


class PettingZooMissingError(VLAProError, ImportError):
    """The PettingZoo views need the ``pettingzoo`` extra."""


def _pettingzoo() -> Any:
    try:
        from . import pettingzoo_env
    except ImportError as exc:
        if "pettingzoo" not in str(exc):
            raise
        raise PettingZooMissingError(
            "the bimanual PettingZoo envs need PettingZoo: pip install 'vlapro-envs[pettingzoo]' "
            "(the Gymnasium ids VLAPro/bimanual-*-v0 work without it)"
        ) from exc
    return pettingzoo_env


def parallel_env(task: str = "bimanual-handover", **kwargs: Any) -> Any:
    """The PettingZoo ``ParallelEnv`` of ``task``; see :class:`~vlapro_envs.bimanual.pettingzoo_env.BimanualParallelEnv`."""
    return _pettingzoo().parallel_env(task, **kwargs)


def env(task: str = "bimanual-handover", **kwargs: Any) -> Any:
    """The PettingZoo AEC env of ``task`` (``parallel_to_aec`` of :func:`parallel_env`)."""
    return _pettingzoo().env(task, **kwargs)


def make_expert(task: str) -> Any:
    """A fresh scripted expert for ``task`` that drives both arms; see :mod:`vlapro_envs.bimanual.experts`."""
    from .experts import make_expert as _make

    return _make(task)
