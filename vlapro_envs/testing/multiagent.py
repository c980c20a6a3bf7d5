"""Conformance checks for multi-agent (PettingZoo) envs: PettingZoo's own tests plus our annotation contract.

:func:`check_multiagent_env` runs, on a parallel-env factory, PettingZoo's
``parallel_api_test``, ``parallel_seed_test``, ``max_cycles_test`` and ``state_test`` (on the
AEC form made by PettingZoo's ``parallel_to_aec``), then this suite's rules: every agent has the
same action and observation space (RLlib's ``ParallelPettingZooEnv`` requires it), the reward is
shared, and every agent's ``info`` carries the annotation keys valid against the schema, and
against that agent's ``D_i`` when the env's task is known (:func:`check_agent_annotation`), and,
for this suite's envs, the strict input rules (:func:`check_bad_agent_actions`: a malformed action
dict or agent action raises ``ValueError`` before the physics moves). Needs the ``pettingzoo`` extra.
"""

from __future__ import annotations

import contextlib
import io
import types
import warnings
from typing import Any, Callable, Mapping

import numpy as np

from . import _assert_same, check_annotation, expect_value_errors

__all__ = ["check_multiagent_env", "check_agent_annotation", "check_shared_reward", "check_bad_agent_actions"]


def _arm_specs(env: Any) -> dict[str, Any] | None:
    task = getattr(env.unwrapped if hasattr(env, "unwrapped") else env, "task", None)
    name = getattr(task, "name", None)
    if name is None:
        return None
    from vlapro_envs.bimanual.catalog import UnknownBimanualTaskError, arm_view

    try:
        return {agent: arm_view(name, agent) for agent in env.possible_agents}
    except UnknownBimanualTaskError:
        return None


def check_agent_annotation(infos: Mapping[str, dict[str, Any]], agents: list[str],
                           specs: Mapping[str, Any] | None = None) -> None:
    """Each agent's info passes :func:`~vlapro_envs.testing.check_annotation` (against
    ``specs[agent]``, its own ``D_i``, when given); ``success`` and ``task`` agree across agents."""
    for agent in agents:
        assert agent in infos, f"infos: expected a key for agent {agent!r}, got keys {sorted(infos)}"
        check_annotation(infos[agent], None if specs is None else specs[agent])
    for key in ("success", "task", "instruction"):
        values = {agent: infos[agent][key] for agent in agents}
        assert len(set(values.values())) == 1, f"info[{key!r}]: expected one value for every agent, got {values}"


def check_shared_reward(rewards: Mapping[str, float]) -> None:
    """Every agent got the same reward."""
    assert len({float(r) for r in rewards.values()}) <= 1, f"rewards: expected one shared value, got {dict(rewards)}"


def check_bad_agent_actions(parallel_env_fn: Callable[..., Any], *, seed: int = 0) -> None:
    """Malformed actions raise ``ValueError`` and leave the episode as it was (Box action spaces).

    Tried after ``reset(seed=seed)``: ``None``, a list, an unknown agent key, a missing agent, and
    one agent's action all NaN or of a wrong shape. Then a valid step must give the observations
    of a fresh env (same seed) that never saw the bad actions.
    """
    env, ref = parallel_env_fn(), parallel_env_fn()
    try:
        agents = list(env.possible_agents)
        space = env.action_space(agents[0])
        if getattr(space, "dtype", None) is None or space.dtype.kind != "f":
            return
        zero = {a: np.zeros(env.action_space(a).shape, dtype=np.float32) for a in agents}
        bads = {
            "None": None,
            "a list": [zero[a] for a in agents],
            "an unknown agent key": {**zero, "no-such-agent": zero[agents[0]]},
            "a missing agent": {a: zero[a] for a in agents[1:]},
            f"all NaN for {agents[0]!r}": {**zero, agents[0]: np.full(space.shape, np.nan)},
            f"a wrong shape for {agents[-1]!r}": {**zero, agents[-1]: np.zeros(int(np.prod(space.shape)) + 1)},
        }
        env.reset(seed=seed)
        ref.reset(seed=seed)
        expect_value_errors(env.step, bads, "actions")
        _assert_same(env.step(zero)[0], ref.step(zero)[0], "observations after refused actions vs a fresh env's")
    finally:
        env.close()
        ref.close()


def check_multiagent_env(
    parallel_env_fn: Callable[..., Any],
    *,
    num_cycles: int = 50,
    seed: int = 0,
    specs: Mapping[str, Any] | None = None,
    strict_actions: bool | None = None,
) -> None:
    """Run PettingZoo's conformance tests and the suite's annotation checks on a parallel env.

    Args:
        parallel_env_fn: builds the env; called with no argument and with ``max_cycles=N``.
        num_cycles: steps of the API, seed and annotation checks (PettingZoo's default, 1000,
            is slow on MuJoCo).
        seed: the seed of the annotation rollout.
        specs: per agent, the :class:`~vlapro_envs.catalog.TaskSpec` whose ``D_i`` its info must
            follow; ``None``: derived from the env's bimanual task when it has one.
        strict_actions: run :func:`check_bad_agent_actions`; ``None``: on for this suite's envs.

    Raises ``AssertionError`` (:class:`~vlapro_envs.testing.ConformanceError` from the action
    checks, or PettingZoo's own error) describing the first failure.

    Example:
        >>> from vlapro_envs.bimanual import parallel_env
        >>> from vlapro_envs.testing.multiagent import check_multiagent_env
        >>> check_multiagent_env(lambda **kw: parallel_env("bimanual-lift", **kw), num_cycles=5)
    """
    try:
        from pettingzoo.test import max_cycles_test, parallel_api_test, parallel_seed_test, state_test
        from pettingzoo.utils.conversions import parallel_to_aec
    except ImportError as exc:  # pragma: no cover - depends on the install
        from vlapro_envs.bimanual import PettingZooMissingError

        raise PettingZooMissingError(
            "check_multiagent_env needs PettingZoo: pip install 'vlapro-envs[pettingzoo]'"
        ) from exc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = parallel_env_fn()
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # it prints "Passed Parallel API test"
                parallel_api_test(env, num_cycles=num_cycles)
        finally:
            env.close()
        parallel_seed_test(parallel_env_fn, num_cycles=num_cycles)
        module = types.SimpleNamespace(
            parallel_env=parallel_env_fn,
            env=lambda **kw: parallel_to_aec(parallel_env_fn(**kw)),
        )
        max_cycles_test(module)
        aec, par = parallel_to_aec(parallel_env_fn()), parallel_env_fn()
        try:
            state_test(aec, par, num_cycles=min(num_cycles, 10))
        finally:
            aec.close()
            par.close()

    env = parallel_env_fn()
    try:
        if strict_actions is None:
            strict_actions = type(env).__module__.startswith("vlapro_envs.")
        if strict_actions:
            check_bad_agent_actions(parallel_env_fn, seed=seed)
        agents = list(env.possible_agents)
        first = agents[0]
        for agent in agents[1:]:
            assert env.action_space(agent) == env.action_space(first), (
                f"action_space({agent!r}): expected the same space as {first!r}, got {env.action_space(agent)}"
            )
            assert env.observation_space(agent) == env.observation_space(first), (
                f"observation_space({agent!r}): expected the same space as {first!r}, got {env.observation_space(agent)}"
            )
        specs = _arm_specs(env) if specs is None else specs
        obs, infos = env.reset(seed=seed)
        check_agent_annotation(infos, env.agents, specs)
        state0 = env.state()
        obs_again, infos_again = parallel_env_fn().reset(seed=seed)
        _assert_same(obs, obs_again, f"reset(seed={seed}) observations of two envs")
        rng = np.random.default_rng(seed)
        for _ in range(num_cycles):
            actions = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.agents}
            obs, rewards, terms, truncs, infos = env.step(actions)
            for agent, o in obs.items():
                assert env.observation_space(agent).contains(o), f"observation of {agent!r} outside its space"
            check_shared_reward(rewards)
            check_agent_annotation(infos, list(obs), specs)
            if not env.agents:
                break
        assert not np.array_equal(state0, env.state()), "state(): expected it to change under random actions"
    finally:
        env.close()
