"""Benchmark protocols in Meta-World's style: one env per task in a vector env, optional one-hot task ids.

Meta-World reports multi-task results on ``MT10``/``MT50`` (one env per task, a one-hot task id
appended to the observation) and meta-learning results on ``ML10``/``ML45`` train and test task
sets. This module gives the suite the same shape, over its own splits:

===============================  ===================================  ===========================
id (``gym.make_vec``)            tasks (one env each)                 like
===============================  ===================================  ===========================
``VLAPro/MT-v0``                 every seen task                      ``Meta-World/MT50`` (MT10)
``VLAPro/ML-train-v0``           every seen task                      ``Meta-World/ML45-train``
``VLAPro/ML-test-v0``            every unseen task                    ``Meta-World/ML45-test``
``VLAPro/<family>-MT-v0``        the family's seen tasks              ``Meta-World/MT10``
``VLAPro/<family>-ML-train-v0``  the family's seen tasks              ``Meta-World/ML10-train``
``VLAPro/<family>-ML-test-v0``   the family's unseen tasks            ``Meta-World/ML10-test``
===============================  ===================================  ===========================

Each sub-env is the task's own registered env (``VLAPro/<task>-v0``: fixed task, seeded, annotated),
so ``info["task"]`` names it and a vector env's ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i``.
``MT`` ids append a one-hot task id by default (``use_one_hot=True``), ``ML`` ids do not (the task
must be inferred, as in meta-learning); ``ML-test`` ids end an episode on success, as Meta-World's
test envs do (``terminate_on_success=True``). Every default can be overridden by keyword.
:func:`make_family_vec` builds the same vector env for any family split, and
``docs/protocols.md`` (written by ``tools/write_protocols_doc.py`` from the registry) lists the
ids with their task counts beside stock Meta-World's.

Example:
    >>> import gymnasium as gym, vlapro_envs
    >>> envs = gym.make_vec("VLAPro/press-MT-v0")                 # one env per seen press task
    >>> obs, info = envs.reset(seed=0)
    >>> envs.num_envs, obs.shape, list(info["task"]) == task_names("press", "seen")
    (3, (3, 42), True)
    >>> obs[:, 39:].tolist()                                      # the one-hot task ids
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    >>> envs.close()
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vlapro_envs.errors import ConfigError, check_bool, check_choice

from .catalog import NAMESPACE, env_id, family_name, list_families, list_tasks

__all__ = [
    "OneHotTaskWrapper",
    "make_family_vec",
    "make_protocol_vec",
    "protocol_ids",
    "protocol_tasks",
    "task_names",
    "register_protocol_envs",
    "PROTOCOLS",
]

PROTOCOLS = {
    # name -> (split, defaults)
    "MT": ("seen", {"use_one_hot": True}),
    "ML-train": ("seen", {"use_one_hot": False}),
    "ML-test": ("unseen", {"use_one_hot": False, "terminate_on_success": True}),
}
"""Each protocol's task split and its defaults (Meta-World's: MT one-hot, ML-test ends on success)."""


class OneHotTaskWrapper(gym.ObservationWrapper[Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Appends the one-hot id of a fixed task to the observation, as Meta-World's MT benchmarks do.

    A Box observation gets ``num_tasks`` entries appended (same dtype); a Dict observation gets
    a ``"task_id"`` entry.

    Args:
        env: the task's env.
        task_index: this env's task, in ``[0, num_tasks)``.
        num_tasks: tasks in the benchmark.

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> env = OneHotTaskWrapper(gym.make("VLAPro/reach-v0"), task_index=2, num_tasks=4)
        >>> obs, _ = env.reset(seed=0)
        >>> obs.shape, obs[39:].tolist()
        ((43,), [0.0, 0.0, 1.0, 0.0])
    """

    def __init__(self, env: gym.Env, task_index: int, num_tasks: int) -> None:
        from vlapro_envs.errors import check_int

        num_tasks = check_int("num_tasks", num_tasks, low=1)
        task_index = check_int("task_index", task_index, low=0, high=num_tasks - 1)
        gym.utils.RecordConstructorArgs.__init__(self, task_index=task_index, num_tasks=num_tasks)
        gym.ObservationWrapper.__init__(self, env)
        inner = env.observation_space
        if isinstance(inner, spaces.Box) and len(inner.shape) == 1:
            dtype = inner.dtype
            self._one_hot = np.zeros(num_tasks, dtype=dtype)
            self._one_hot[task_index] = 1
            self.observation_space = spaces.Box(np.concatenate([inner.low, np.zeros(num_tasks, dtype)]),
                                                np.concatenate([inner.high, np.ones(num_tasks, dtype)]), dtype=dtype)
        elif isinstance(inner, spaces.Dict):
            self._one_hot = np.zeros(num_tasks, dtype=np.float32)
            self._one_hot[task_index] = 1
            self.observation_space = spaces.Dict({**inner.spaces, "task_id": spaces.Box(0.0, 1.0, (num_tasks,), np.float32)})
        else:
            raise ConfigError("env.observation_space", inner, "must be a 1-d Box or a Dict to take a one-hot task id")
        self.task_index, self.num_tasks = task_index, num_tasks

    def observation(self, observation: Any) -> Any:
        if isinstance(observation, dict):
            return {**observation, "task_id": self._one_hot.copy()}
        return np.concatenate([observation, self._one_hot])


def task_names(family: str | None, split: str) -> list[str]:
    """The tasks of ``family`` (``None``: every family) in ``split``, in the order their envs take."""
    return [t.name for t in list_tasks(family=family, split=split)]


def protocol_tasks(protocol: str, family: str | None = None) -> list[str]:
    """The tasks ``protocol`` (``"MT"``, ``"ML-train"``, ``"ML-test"``) runs, one env each."""
    protocol = check_choice("protocol", protocol, tuple(PROTOCOLS))
    return task_names(family, PROTOCOLS[protocol][0])


def _make_task_env(task: str, index: int, num_tasks: int, use_one_hot: bool, kwargs: dict[str, Any]) -> gym.Env:
    env = gym.make(env_id(task), **kwargs)
    return OneHotTaskWrapper(env, index, num_tasks) if use_one_hot else env


def _vector(tasks: Sequence[str], *, use_one_hot: bool, vector_strategy: str, num_envs: int | None,
            autoreset_mode: Any, context: str | None, what: str, **env_kwargs: Any) -> gym.vector.VectorEnv:
    use_one_hot = check_bool("use_one_hot", use_one_hot)
    vector_strategy = check_choice("vector_strategy", vector_strategy, ("sync", "async"))
    if not tasks:
        raise ConfigError("tasks", list(tasks), f"{what} has no task")
    if num_envs not in (None, 1, len(tasks)):
        raise ConfigError("num_envs", num_envs, f"{what} runs one env per task: leave it out or pass {len(tasks)}")
    fns = [partial(_make_task_env, task, i, len(tasks), use_one_hot, dict(env_kwargs)) for i, task in enumerate(tasks)]
    vector_kwargs: dict[str, Any] = {"autoreset_mode": autoreset_mode}
    if vector_strategy == "async":
        vector_kwargs["context"] = context
        return gym.vector.AsyncVectorEnv(fns, **vector_kwargs)
    if context is not None:
        raise ConfigError("context", context, "is a multiprocessing start method: only for vector_strategy='async'")
    return gym.vector.SyncVectorEnv(fns, **vector_kwargs)


def make_family_vec(
    family: str | None,
    split: str,
    *,
    use_one_hot: bool = False,
    vector_strategy: str = "sync",
    num_envs: int | None = None,
    autoreset_mode: Any = gym.vector.AutoresetMode.NEXT_STEP,
    context: str | None = None,
    **env_kwargs: Any,
) -> gym.vector.VectorEnv:
    """A vector env with one env per task of ``family`` / ``split`` (``family=None``: every family).

    Args:
        family, split: the tasks (see :func:`vlapro_envs.list_families`).
        use_one_hot: append each env's one-hot task id (:class:`OneHotTaskWrapper`).
        vector_strategy: ``"sync"`` (one process) or ``"async"`` (one worker per task).
        num_envs: ``None`` or the number of tasks (``gym.make_vec`` passes 1 by default).
        autoreset_mode: Gymnasium's autoreset mode of the vector env.
        context: multiprocessing start method of the async workers (``None``: the default).
        **env_kwargs: passed to every task's ``gym.make`` (``obs_mode``, ``max_episode_steps``...).

    Example:
        >>> envs = make_family_vec("press", "unseen", vector_strategy="sync", max_episode_steps=20)
        >>> envs.num_envs == len(task_names("press", "unseen"))
        True
        >>> envs.close()
    """
    if family is not None:
        family = family_name(family)  # pick-place or pick_place
    split = check_choice("split", split, ("seen", "unseen", "pretrain"))
    what = f"{family or 'the suite'}/{split}"
    return _vector(task_names(family, split), use_one_hot=use_one_hot, vector_strategy=vector_strategy,
                   num_envs=num_envs, autoreset_mode=autoreset_mode, context=context, what=what, **env_kwargs)


def make_protocol_vec(protocol: str, family: str | None = None, **kwargs: Any) -> gym.vector.VectorEnv:
    """The vector env of a protocol id: :func:`make_family_vec` with the protocol's split and defaults."""
    protocol = check_choice("protocol", protocol, tuple(PROTOCOLS))
    split, defaults = PROTOCOLS[protocol]
    merged = {**defaults, **kwargs}
    return make_family_vec(family, split, **merged)


def protocol_ids() -> list[str]:
    """Every protocol id this module registers: suite-wide first, then per family."""
    ids = [f"{NAMESPACE}/{p}-v0" for p in PROTOCOLS]
    families = list_families()
    for family in sorted(families):
        for p, (split, _) in PROTOCOLS.items():
            if split in families[family]:
                ids.append(f"{NAMESPACE}/{family.replace('_', '-')}-{p}-v0")
    return ids


def _deprecated_family_env(family: str, split: str, old_id: str, new_id: str, **kwargs: Any) -> gym.Env:
    from .family import VLAProFamilyEnv

    warnings.warn(f"{old_id} is deprecated and goes away in the next release; use {new_id}", DeprecationWarning,
                  stacklevel=3)
    return VLAProFamilyEnv(family, split, **kwargs)


def register_protocol_envs() -> None:
    """Register the protocol ids (vector entry points only, as Meta-World's MT10/ML10) and the
    old underscore spelling of family ids (``VLAPro/pick_place-seen-v0``) as deprecated aliases (idempotent)."""
    from gymnasium.envs.registration import register, registry

    from .catalog import family_env_id
    from .registration import MAX_EPISODE_STEPS

    families = list_families()
    for name in protocol_ids():
        if name in registry:
            continue
        stem = name[len(NAMESPACE) + 1 : -3]
        protocol = next(p for p in PROTOCOLS if stem == p or stem.endswith("-" + p))
        fam_id = stem[: -len(protocol) - 1] if stem != protocol else None
        family = None if fam_id is None else next(f for f in families if f.replace("_", "-") == fam_id)
        register(id=name, vector_entry_point=partial(_protocol_entry_point, protocol, family),
                 max_episode_steps=MAX_EPISODE_STEPS)
    for family, splits in families.items():
        for split in splits:
            old = f"{NAMESPACE}/{family}-{split}-v0"
            new = family_env_id(family, split)
            if old != new and old not in registry:
                register(id=old, entry_point=_deprecated_family_env,
                         kwargs={"family": family, "split": split, "old_id": old, "new_id": new},
                         max_episode_steps=MAX_EPISODE_STEPS)


def _protocol_entry_point(protocol: str, family: str | None, **kwargs: Any) -> gym.vector.VectorEnv:
    unknown = {k for k in ("vectorization_mode", "wrappers") if k in kwargs}
    if unknown:
        raise ConfigError(sorted(unknown)[0], kwargs[sorted(unknown)[0]],
                          "is not taken by protocol ids (one env per task): pass vector_strategy='sync' or 'async'")
    return make_protocol_vec(protocol, family, **kwargs)

