"""Conformance checks for any env that keeps the suite's ``info`` contract, as a library (like PettingZoo's ``parallel_api_test``).

:func:`check_suite_env` runs on one env the checks this project's own tests run on every
registered id: Gymnasium's and Stable-Baselines3's env checkers, seeding (same seed, same
episode), the ``info`` annotation contract against the procedural-state schema, truncation at
the time limit, and (optionally) the suite's action rules. It works on any env, not only ours:
actions come from the env's own ``action_space`` (Box of any shape, Discrete, ...) and
observations are compared whatever their space (Box, Dict, ...). Wrappers and policies rely
only on this contract, so an env that passes can be used with them. Every failed check raises
``AssertionError`` (:class:`ConformanceError` where the check raises it itself) with a message saying what was expected and what came. The pytest fixture
``suite_env_check`` (installed with the package) returns :func:`check_suite_env`.
"""

from __future__ import annotations

import copy
import numbers
import warnings
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vlapro_envs.errors import ConfigError, VLAProError
from vlapro_envs.schema import FIELDS, ProceduralState

__all__ = [
    "ConformanceError",
    "check_suite_env",
    "check_annotation",
    "check_determinism",
    "check_bad_actions",
    "expect_value_errors",
    "check_clipping",
    "check_truncation",
    "check_observation",
    "is_suite_env",
    "ANNOTATION_KEYS",
]



class ConformanceError(VLAProError, AssertionError):
    """An env fails one of the suite's conformance checks (an ``AssertionError``, as pytest reports it)."""


ANNOTATION_KEYS = ("task", "instruction", "stage", "procedural_state", "success")


def _short(value: Any, limit: int = 160) -> str:
    from vlapro_envs.errors import short_repr

    return short_repr(value, limit=limit)


def _make(env_or_id: Any, **kwargs: Any) -> tuple[gym.Env, Callable[..., gym.Env]]:
    if isinstance(env_or_id, str):
        return gym.make(env_or_id, **kwargs), lambda **kw: gym.make(env_or_id, **{**kwargs, **kw})
    env = env_or_id
    spec = getattr(env, "spec", None)
    if spec is None:
        raise ConfigError(
            "check_suite_env(env_or_id)", env,
            "must be an env id or an env made by gym.make (it rebuilds the env from env.spec; this one's spec is None)",
        )
    return env, lambda **kw: gym.make(spec, **kw)


def is_suite_env(env: gym.Env) -> bool:
    """Whether ``env`` is one of this suite's envs (its stricter action rules apply by default)."""
    from vlapro_envs.family import VLAProFamilyEnv
    from vlapro_envs.env import VLAProTaskEnv

    base = env.unwrapped
    return isinstance(base, (VLAProTaskEnv, VLAProFamilyEnv)) or type(base).__module__.startswith("vlapro_envs.")


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"array shape {x.shape} dtype {x.dtype}"
    return f"{type(x).__name__} {_short(x, 80)}"


def _assert_same(a: Any, b: Any, what: str) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict), f"{what}: expected a dict like the first run, got {_describe(b)}"
        assert a.keys() == b.keys(), f"{what}: expected keys {sorted(map(str, a))}, got {sorted(map(str, b))}"
        for k in a:
            _assert_same(a[k], b[k], f"{what}[{k!r}]")
    elif isinstance(a, (tuple, list)) and not isinstance(a, str):
        assert isinstance(b, (tuple, list)) and len(a) == len(b), \
            f"{what}: expected a {type(a).__name__} of {len(a)} like the first run, got {_describe(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{what}[{i}]")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, f"{what}: expected shape {a.shape} as in the first run, got {b.shape}"
        if not np.array_equal(a, b, equal_nan=a.dtype.kind == "f" and b.dtype.kind == "f"):
            diff = np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))) if a.dtype.kind in "biuf" else "?"
            raise ConformanceError(f"{what}: expected the same array in both runs, max abs difference {diff}")
    else:
        same = a == b or (isinstance(a, float) and isinstance(b, float) and a != a and b != b)
        assert same, f"{what}: expected {_short(a)} (first run), got {_short(b)}"


def check_observation(space: spaces.Space, obs: Any, what: str = "observation") -> None:
    """``obs`` lies in ``space``; else an ``AssertionError`` naming the entry, and expected vs got."""
    if isinstance(space, spaces.Dict):
        assert isinstance(obs, dict), f"{what}: expected a dict with keys {sorted(space.spaces)}, got {_describe(obs)}"
        assert set(obs) == set(space.spaces), f"{what}: expected keys {sorted(space.spaces)}, got {sorted(map(str, obs))}"
        for k, sub in space.spaces.items():
            check_observation(sub, obs[k], f"{what}[{k!r}]")
        return
    if isinstance(space, spaces.Tuple):
        assert isinstance(obs, tuple) and len(obs) == len(space.spaces), \
            f"{what}: expected a tuple of {len(space.spaces)}, got {_describe(obs)}"
        for i, sub in enumerate(space.spaces):
            check_observation(sub, obs[i], f"{what}[{i}]")
        return
    if isinstance(space, spaces.Box):
        arr = np.asarray(obs)
        assert arr.shape == space.shape, f"{what}: expected shape {space.shape}, got {arr.shape}"
        assert np.can_cast(arr.dtype, space.dtype), f"{what}: expected dtype {space.dtype}, got {arr.dtype}"
        if arr.dtype.kind in "fc":
            assert np.all(np.isfinite(arr)), f"{what}: expected finite values, got NaN or inf"
        low_bad = arr < space.low
        high_bad = arr > space.high
        if np.any(low_bad) or np.any(high_bad):
            i = np.unravel_index(int(np.argmax(low_bad | high_bad)), arr.shape) if arr.shape else ()
            raise ConformanceError(
                f"{what}: expected values in [low, high], got {arr[i]!r} at index {tuple(map(int, i))} "
                f"outside [{space.low[i]!r}, {space.high[i]!r}]"
            )
        return
    assert space.contains(obs), f"{what}: expected an element of {space}, got {_describe(obs)}"


def check_annotation(info: dict[str, Any], task_spec: Any | None = None) -> None:
    """``info`` carries the five annotation keys, valid against the schema (and against ``D_i`` if known).

    Numpy scalars are accepted where a Python one is (``np.bool_`` for ``success``, ``np.int64``
    for ``stage``). ``is_success``, where present, must be True where ``success`` is: it is either
    the current step's success or success so far (the suite's ``success_mode="ever"`` default,
    which stays True after the episode succeeded, so SB3 counts the episode).
    """
    assert isinstance(info, dict), f"info: expected a dict, got {_describe(info)}"
    missing = [k for k in ANNOTATION_KEYS if k not in info]
    assert not missing, f"info: expected the annotation keys {list(ANNOTATION_KEYS)}, missing {missing}"
    ps = info["procedural_state"]
    assert isinstance(ps, dict), (
        f"info['procedural_state']: expected a dict with keys {sorted(FIELDS)}, got {_describe(ps)}"
    )
    assert set(ps) == set(FIELDS), (
        f"info['procedural_state']: expected keys {sorted(FIELDS)}, got {sorted(map(str, ps))}"
    )
    try:
        state = ProceduralState.from_dict(ps)
    except Exception as exc:  # ProceduralStateError names the field and its allowed values
        raise ConformanceError(f"info['procedural_state']: expected schema values, got {_short(ps)}: {exc}") from None
    success = info["success"]
    assert isinstance(success, (bool, np.bool_)), f"info['success']: expected a bool (or np.bool_), got {_describe(success)}"
    if "is_success" in info:
        assert bool(info["is_success"]) or not success, (
            f"info['is_success']: expected the same as info['success'] ({bool(success)}) (or True once the episode "
            f"has succeeded), got {_short(info['is_success'])}"
        )
    stage = info["stage"]
    assert isinstance(stage, numbers.Integral) and not isinstance(stage, (bool, np.bool_)) and stage >= 0, (
        f"info['stage']: expected an int >= 0 (or a numpy integer), got {_describe(stage)}"
    )
    instruction = info["instruction"]
    assert isinstance(instruction, str) and instruction, f"info['instruction']: expected a non-empty str, got {_describe(instruction)}"
    assert isinstance(info["task"], str) and info["task"], f"info['task']: expected a non-empty str, got {_describe(info['task'])}"
    if task_spec is not None:
        assert info["task"] == task_spec.name, f"info['task']: expected {task_spec.name!r}, got {info['task']!r}"
        assert stage < task_spec.num_stages, (
            f"info['stage']: expected an index below the task's {task_spec.num_stages} stages, got {stage}"
        )
        expected = task_spec.procedural_states[int(stage)]
        assert state == expected, f"info['procedural_state']: expected D_i[{stage}] = {expected.to_dict()}, got {ps}"
        assert instruction in task_spec.instructions, (
            f"info['instruction']: expected one of the task's {len(task_spec.instructions)} instructions, got {instruction!r}"
        )
        if success:
            assert stage == task_spec.num_stages - 1, (
                f"info['stage']: expected the last stage ({task_spec.num_stages - 1}) on success, got {stage}"
            )


def _spec_of(info: dict[str, Any]) -> Any | None:
    """The catalog entry (single-arm task, or a bimanual task's primary-arm view) of ``info["task"]``."""
    try:
        from vlapro_envs.bimanual.catalog import resolve_task

        return resolve_task(info["task"])
    except (KeyError, TypeError):
        return None


def _actions(space: spaces.Space, seed: int, n: int) -> list[Any]:
    space = copy.deepcopy(space)
    space.seed(seed)
    return [space.sample() for _ in range(n)]


def _fixed_action(space: spaces.Space) -> Any:
    """A plain in-bounds action: zeros clipped into a Box, the first of a Discrete, else a seeded sample."""
    if isinstance(space, spaces.Box):
        return np.clip(np.zeros(space.shape), space.low, space.high).astype(space.dtype)
    if isinstance(space, spaces.Discrete):
        return space.start
    return _actions(space, 0, 1)[0]


def _first_state(obs: Any) -> Any:
    return obs["state"] if isinstance(obs, dict) and "state" in obs else obs


def check_determinism(make: Callable[..., gym.Env], *, seed: int = 0, steps: int = 100,
                      seeds_differ: bool = True) -> None:
    """Two envs reset with one seed give the same observations, rewards and infos for ``steps``
    actions drawn from the env's own action space; with ``seeds_differ``, another seed gives
    another first observation."""
    envs = [make(), make()]
    try:
        first = [env.reset(seed=seed) for env in envs]
        _assert_same(first[0][0], first[1][0], f"reset(seed={seed}) observation")
        _assert_same(first[0][1], first[1][1], f"reset(seed={seed}) info")
        for t, action in enumerate(_actions(envs[0].action_space, seed, steps)):
            out = [env.step(action) for env in envs]
            for i, what in enumerate(("observation", "reward", "terminated", "truncated", "info")):
                _assert_same(out[0][i], out[1][i], f"step {t} {what} after the same seed and actions")
            if out[0][2] or out[0][3]:
                break
        other, _ = envs[1].reset(seed=seed + 1)
        again, _ = envs[0].reset(seed=seed)
        _assert_same(first[0][0], again, f"second reset(seed={seed}) observation")
        if seeds_differ:
            a, b = _first_state(other), _first_state(first[0][0])
            same = np.array_equal(np.asarray(a), np.asarray(b)) if not isinstance(a, dict) else a == b
            assert not same, f"reset(seed={seed + 1}): expected another first observation than seed {seed}, got the same"
    finally:
        for env in envs:
            env.close()


def check_bad_actions(env: gym.Env, *, seed: int = 0) -> None:
    """NaN/inf or wrongly shaped actions raise ``ValueError`` (Box action spaces only)."""
    space = env.action_space
    if not isinstance(space, spaces.Box) or space.dtype.kind != "f":
        return
    env.reset(seed=seed)
    shape = space.shape
    bads = {
        "all NaN": np.full(shape, np.nan),
        "all +inf": np.full(shape, np.inf),
        f"shape {(int(np.prod(shape)) + 1,)}": np.zeros(int(np.prod(shape)) + 1),
        f"shape {(2, *shape)}": np.zeros((2, *shape)),
    }
    expect_value_errors(env.step, bads, "action")


def expect_value_errors(step: Callable[[Any], Any], bads: dict[str, Any], what: str) -> None:
    """``step(bad)`` raises ``ValueError`` for every ``{label: bad}``; else :class:`ConformanceError` naming the case."""
    for label, bad in bads.items():
        try:
            step(bad)
        except ValueError:
            continue
        except Exception as exc:
            raise ConformanceError(f"{what} ({label}): expected ValueError, got {type(exc).__name__}: {exc}") from None
        raise ConformanceError(f"{what} ({label}): expected ValueError, got no error")


def check_clipping(make: Callable[..., gym.Env], *, seed: int = 0) -> None:
    """A finite out-of-bounds action behaves exactly like the same action clipped to the bounds."""
    a, b = make(), make()
    try:
        space = a.action_space
        if not isinstance(space, spaces.Box) or space.dtype.kind != "f":
            return
        a.reset(seed=seed)
        b.reset(seed=seed)
        low = np.where(np.isfinite(space.low), space.low, -1.0)
        high = np.where(np.isfinite(space.high), space.high, 1.0)
        pattern = np.resize(np.array([5.0, -7.0, 3.0, 2.0]), space.shape)
        big = np.where(pattern > 0, high + pattern, low + pattern)  # every entry out of bounds
        _assert_same(a.step(big)[0], b.step(np.clip(big, space.low, space.high))[0],
                     "observation after an out-of-bounds action vs the same action clipped")
    finally:
        a.close()
        b.close()


def check_truncation(make: Callable[..., gym.Env], *, limit: int = 7) -> None:
    """With ``max_episode_steps=limit`` the episode is never truncated early and, unless it
    terminates first, truncates exactly at step ``limit``."""
    env = make(max_episode_steps=limit)
    try:
        env.reset(seed=0)
        action = _fixed_action(env.action_space)
        for t in range(1, limit + 1):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated and t < limit:
                break  # a legal early end: truncation cannot be checked further on this episode
            assert truncated == (t == limit), (
                f"step {t} of max_episode_steps={limit}: expected truncated={t == limit}, got {truncated!r}"
            )
        env.reset(seed=1)
    finally:
        env.close()


def check_suite_env(
    env_or_id: Any,
    *,
    seed: int = 0,
    steps: int = 100,
    sb3: bool | None = None,
    strict_actions: bool | None = None,
    seeds_differ: bool | None = None,
) -> None:
    """Run every conformance check on an env id (or an env made by ``gym.make``).

    Args:
        env_or_id: a registered id, or an env made by ``gym.make`` (rebuilt from its spec).
        seed: the seed of the seeded checks.
        steps: random steps compared by the determinism check.
        sb3: run Stable-Baselines3's ``check_env`` too; ``None``: when SB3 is installed.
        strict_actions: NaN, infinite or wrongly shaped Box actions must raise ``ValueError``
            and a finite out-of-bounds action must act as clipped. ``None``: on for this
            suite's envs, off for others.
        seeds_differ: a different seed must give a different first observation. ``None``: on
            for this suite's envs, off for others (an env may start deterministically).

    Raises ``AssertionError`` (or the checker's own error) describing the first failure, with
    what was expected and what came.

    Example:
        >>> from vlapro_envs.testing import check_suite_env
        >>> check_suite_env("VLAPro/reach-v0", steps=10)
    """
    env, make = _make(env_or_id)
    suite = is_suite_env(env)
    strict_actions = suite if strict_actions is None else bool(strict_actions)
    seeds_differ = suite if seeds_differ is None else bool(seeds_differ)
    if sb3 is None:
        try:
            import stable_baselines3  # noqa: F401

            sb3 = True
        except ImportError:
            sb3 = False
            warnings.warn("check_suite_env: Stable-Baselines3 is not installed, so SB3's check_env was skipped "
                          "(pip install 'vlapro-envs[policies]' to run it)", UserWarning, stacklevel=2)
    try:
        # our checks first: their messages say expected vs got, the library checkers' may not
        obs, info = env.reset(seed=seed)
        check_observation(env.observation_space, obs, f"reset(seed={seed}) observation")
        spec = _spec_of(info) if isinstance(info, dict) and "task" in info else None
        check_annotation(info, spec)
        for t, action in enumerate(_actions(env.action_space, seed, min(steps, 20))):
            obs, _, terminated, truncated, info = env.step(action)
            check_observation(env.observation_space, obs, f"step {t} observation")
            check_annotation(info, spec)
            if terminated or truncated:
                break
        if strict_actions:
            check_bad_actions(env, seed=seed)
        check_determinism(make, seed=seed, steps=steps, seeds_differ=seeds_differ)
        if strict_actions:
            check_clipping(make, seed=seed)
        check_truncation(make)
        from gymnasium.utils.env_checker import check_env as gym_check_env

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gym_check_env(env.unwrapped, skip_render_check=True)
            if sb3:
                from stable_baselines3.common.env_checker import check_env as sb3_check_env

                sb3_check_env(env.unwrapped, warn=False)
    finally:
        env.close()
