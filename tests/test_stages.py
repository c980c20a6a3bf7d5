"""Under each task's scripted expert the ground-truth stage trace follows D_i in order and is on
the last stage by success (annotation read from the simulator, not from the policy)."""

import gymnasium as gym
import numpy as np
import pytest

from vlapro_envs import get_task, list_tasks
from vlapro_envs.experts import make_expert

SEEDS = (0, 1)


@pytest.mark.parametrize("task", [t.name for t in list_tasks()])
def test_expert_stage_trace(task):
    spec = get_task(task)
    env = gym.make(spec.env_id)
    successes = 0
    for seed in SEEDS:
        expert = make_expert(task)
        obs, info = env.reset(seed=seed)
        trace = [info["stage"]]
        for _ in range(500):
            obs, _, _, truncated, info = env.step(expert(obs))
            trace.append(info["stage"])
            assert info["procedural_state"] == spec.procedural_states[info["stage"]].to_dict()
            if info["success"] or truncated:
                break
        steps = np.diff(trace)
        assert trace[0] == 0 and (steps >= 0).all() and (steps <= 1).all(), f"seed {seed}: {trace}"
        if info["success"]:
            successes += 1
            assert trace[-1] == spec.num_stages - 1
            assert sorted(set(trace)) == list(range(spec.num_stages)), f"seed {seed} skipped a stage"
    assert successes >= 1, f"expert failed every seed of {SEEDS}"
    env.close()


def test_random_policy_rarely_advances():
    env = gym.make("VLAPro/pick-place-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        *_, info = env.step(rng.uniform(-1, 1, 4))
    assert info["stage"] == 0 and not info["success"]
