"""Registers ``VLAPro/bimanual-<task>-v0`` and ``VLAPro/bimanual-<split>-v0`` with Gymnasium.

Reads only the bimanual catalog (JSON); MuJoCo and PettingZoo load when an env is made.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from ..catalog import family_env_id
from .catalog import FAMILY, bimanual_splits, list_bimanual_tasks

__all__ = ["register_bimanual_envs", "bimanual_ids", "MAX_EPISODE_STEPS"]

MAX_EPISODE_STEPS = 500
"""The same horizon as the single-arm ids; ``gym.make(id, max_episode_steps=N)`` overrides it."""


def bimanual_ids() -> list[str]:
    """Every bimanual id: tasks first, then the family's splits."""
    return [t.env_id for t in list_bimanual_tasks()] + [family_env_id(FAMILY, s) for s in bimanual_splits()]


def register_bimanual_envs() -> None:
    """Register every bimanual id (idempotent)."""
    for task in list_bimanual_tasks():
        if task.env_id not in registry:
            register(id=task.env_id, entry_point="vlapro_envs.bimanual.gym_env:BimanualGymEnv",
                     kwargs={"task": task.name}, max_episode_steps=MAX_EPISODE_STEPS)
    for split in bimanual_splits():
        if family_env_id(FAMILY, split) not in registry:
            register(id=family_env_id(FAMILY, split), entry_point="vlapro_envs.bimanual.gym_env:BimanualFamilyEnv",
                     kwargs={"split": split}, max_episode_steps=MAX_EPISODE_STEPS)
