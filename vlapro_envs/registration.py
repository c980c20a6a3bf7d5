"""Registers ``VLAPro/<task>-v0`` and ``VLAPro/<family>-<split>-v0`` with Gymnasium.

Families are the catalog's own (the open track) and each track's (``data/tracks.json``, e.g.
``VLAPro/paper-seen-v0``: :mod:`vlapro_envs.tracks`).

Reads only the catalog (JSON); nothing heavy is imported until an env is made.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from .catalog import env_id, family_env_id, list_families, list_tasks
from .tracks import track_families


def _families() -> dict[str, dict[str, list[str]]]:
    return {**list_families(), **track_families()}

__all__ = ["register_envs", "MAX_EPISODE_STEPS", "registered_ids"]

MAX_EPISODE_STEPS = 500
"""Meta-World's task horizon; ``gym.make(id, max_episode_steps=N)`` overrides it."""


def registered_ids() -> list[str]:
    """Every id this package registers: tasks first, then family splits."""
    ids = [t.env_id for t in list_tasks()]
    for family, splits in sorted(_families().items()):
        ids += [family_env_id(family, split) for split in ("seen", "unseen", "pretrain") if split in splits]
    return ids


def register_envs() -> None:
    """Register every id (idempotent)."""
    for task in list_tasks():
        if env_id(task.name) not in registry:
            register(
                id=env_id(task.name),
                entry_point="vlapro_envs.env:VLAProTaskEnv",
                kwargs={"task": task.name},
                max_episode_steps=MAX_EPISODE_STEPS,
            )
    for family, splits in _families().items():
        for split in splits:
            if family_env_id(family, split) not in registry:
                register(
                    id=family_env_id(family, split),
                    entry_point="vlapro_envs.family:VLAProFamilyEnv",
                    kwargs={"family": family, "split": split},
                    max_episode_steps=MAX_EPISODE_STEPS,
                )
    from .protocols import register_protocol_envs  # MT / ML-train / ML-test vector ids, old id spellings

    register_protocol_envs()
    from .bimanual import register_bimanual_envs  # the two-arm family (JSON only; no MuJoCo)

    register_bimanual_envs()
