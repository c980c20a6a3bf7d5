"""Conformance checks for suite envs, as a library (like PettingZoo's ``parallel_api_test``).

:func:`check_suite_env` runs on one env the checks this project's own tests run on every
registered id: Gymnasium's and Stable-Baselines3's env checkers, seeding (same seed, same
episode), the ``info`` annotation contract against the procedural-state schema, truncation at
the time limit, and bad actions. Wrappers and policies rely only on this contract, so an env
that passes can be used with them. The pytest fixture ``suite_env_check`` (installed with the
package) returns this function.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from vlapro_envs.memory.schema import FIELDS, ProceduralState

__all__ = [
    "check_suite_env",
    "check_annotation",
    "check_determinism",
    "check_bad_actions",
    "check_truncation",
    "ANNOTATION_KEYS",
]

ANNOTATION_KEYS = ("task", "instruction", "stage", "procedural_state", "success")


def _make(env_or_id: Any, **kwargs: Any) -> tuple[gym.Env, Callable[..., gym.Env]]:
    if isinstance(env_or_id, str):
        return gym.make(env_or_id, **kwargs), lambda **kw: gym.make(env_or_id, **{**kwargs, **kw})
    env = env_or_id
    spec = getattr(env, "spec", None)
    if spec is None:
        raise ValueError("check_suite_env needs an env id or an env made by gym.make (it rebuilds it from env.spec)")
    return env, lambda **kw: gym.make(spec, **kw)


def _assert_same(a: Any, b: Any, what: str) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{what}: keys differ"
        for k in a:
            _assert_same(a[k], b[k], f"{what}[{k!r}]")
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), f"{what}: arrays differ (max diff {np.max(np.abs(a - b))})"
    else:
        assert a == b, f"{what}: {a!r} != {b!r}"


def check_annotation(info: dict[str, Any], task_spec: Any | None = None) -> None:
    """``info`` carries the five annotation keys, valid against the schema (and ``D_i``)."""
    missing = [k for k in ANNOTATION_KEYS if k not in info]
    assert not missing, f"info lacks annotation keys {missing}"
    ps = info["procedural_state"]
    assert isinstance(ps, dict) and tuple(sorted(ps)) == tuple(sorted(FIELDS)), f"procedural_state keys {sorted(ps)}"
    state = ProceduralState.from_dict(ps)  # raises ProceduralStateError on a bad value
    assert isinstance(info["success"], bool), "info['success'] must be a bool"
    assert isinstance(info["stage"], int) and info["stage"] >= 0, "info['stage'] must be an int >= 0"
    assert isinstance(info["instruction"], str) and info["instruction"], "info['instruction'] must be a string"
    if task_spec is not None:
        assert info["task"] == task_spec.name, f"info['task'] {info['task']!r} != {task_spec.name!r}"
        assert info["stage"] < task_spec.num_stages, "stage index outside D_i"
        assert state == task_spec.procedural_states[info["stage"]], "procedural_state is not D_i[stage]"
        assert info["instruction"] in task_spec.instructions, "instruction is not one of the task's"
        if info["success"]:
            assert info["stage"] == task_spec.num_stages - 1, "success before the last stage"


def _spec_of(info: dict[str, Any]) -> Any | None:
    try:
        from vlapro_envs.catalog import get_task

        return get_task(info["task"])
    except KeyError:
        return None


def check_determinism(make: Callable[..., gym.Env], *, seed: int = 0, steps: int = 100) -> None:
    """Two envs reset with one seed give the same observations, rewards and infos for ``steps``
    random actions; a different seed gives a different first observation."""
    envs = [make(), make()]
    try:
        first = [env.reset(seed=seed) for env in envs]
        _assert_same(first[0][0], first[1][0], "reset obs")
        _assert_same(first[0][1], first[1][1], "reset info")
        rng = np.random.default_rng(seed)
        for t in range(steps):
            action = rng.uniform(-1, 1, size=envs[0].action_space.shape).astype(np.float32)
            out = [env.step(action) for env in envs]
            for i, what in enumerate(("obs", "reward", "terminated", "truncated", "info")):
                _assert_same(out[0][i], out[1][i], f"step {t} {what}")
            if out[0][2] or out[0][3]:
                break
        other, _ = envs[1].reset(seed=seed + 1)
        again, _ = envs[0].reset(seed=seed)
        _assert_same(again, first[0][0], "re-reset obs with the same seed")
        state = lambda o: o["state"] if isinstance(o, dict) else o  # noqa: E731
        assert not np.array_equal(state(other), state(first[0][0])), "a different seed gave the same episode"
    finally:
        for env in envs:
            env.close()


def check_bad_actions(env: gym.Env, *, seed: int = 0) -> None:
    """NaN/inf or wrongly shaped actions raise ``ValueError``; finite out-of-range ones are clipped."""
    env.reset(seed=seed)
    shape = env.action_space.shape
    for bad in (np.full(shape, np.nan), np.full(shape, np.inf), np.zeros(shape[0] + 1), np.zeros((2, *shape))):
        try:
            env.step(bad)
        except ValueError:
            continue
        raise AssertionError(f"action {bad!r} did not raise ValueError")


def check_clipping(make: Callable[..., gym.Env], *, seed: int = 0) -> None:
    """A finite out-of-range action behaves exactly like the same action clipped to the bounds."""
    a, b = make(), make()
    try:
        a.reset(seed=seed)
        b.reset(seed=seed)
        big = np.array([5.0, -7.0, 3.0, 2.0])
        _assert_same(a.step(big)[0], b.step(np.clip(big, -1, 1))[0], "clipped action")
    finally:
        a.close()
        b.close()


def check_truncation(make: Callable[..., gym.Env], *, limit: int = 7) -> None:
    """With ``max_episode_steps=limit`` the episode truncates exactly at step ``limit``."""
    env = make(max_episode_steps=limit)
    try:
        env.reset(seed=0)
        zero = np.zeros(env.action_space.shape, dtype=np.float32)
        for t in range(1, limit + 1):
            _, _, terminated, truncated, _ = env.step(zero)
            assert truncated == (t == limit), f"truncated={truncated} at step {t} of {limit}"
            assert not terminated
        env.reset(seed=1)
    finally:
        env.close()


def check_suite_env(env_or_id: Any, *, seed: int = 0, steps: int = 100, sb3: bool = True) -> None:
    """Run every conformance check on an env id (or an env made by ``gym.make``).

    Raises ``AssertionError`` (or the checker's own error) describing the first failure.

    Example:
        >>> from vlapro_envs.testing import check_suite_env
        >>> check_suite_env("VLAPro/reach-v0", steps=10)
    """
    env, make = _make(env_or_id)
    try:
        from gymnasium.utils.env_checker import check_env as gym_check_env

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gym_check_env(env.unwrapped, skip_render_check=True)
            if sb3:
                from stable_baselines3.common.env_checker import check_env as sb3_check_env

                sb3_check_env(env.unwrapped, warn=False)
        obs, info = env.reset(seed=seed)
        spec = _spec_of(info)
        check_annotation(info, spec)
        env.action_space.seed(seed)
        for _ in range(min(steps, 20)):
            obs, _, terminated, truncated, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs), "observation outside observation_space"
            check_annotation(info, spec)
            if terminated or truncated:
                break
        check_bad_actions(env, seed=seed)
    finally:
        env.close()
    check_determinism(make, seed=seed, steps=steps)
    check_clipping(make, seed=seed)
    check_truncation(make)
