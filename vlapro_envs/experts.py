"""Scripted experts: ``make_expert(task) -> obs -> action`` for every task of the suite.

They wrap Meta-World's own scripted policies (``metaworld.policies``), which read the 39-dim
state; the returned action is clipped to the action space. Per-task success over 50 seeds is
measured by ``benchmarks/bench_experts.py`` and reported in the README.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from .catalog import get_task

__all__ = ["make_expert", "Expert"]

Expert = Callable[[np.ndarray], np.ndarray]


def make_expert(task_name: str) -> Expert:
    """The scripted expert of ``task_name``: a callable from the state observation to an action.

    A ``dict`` observation (``obs_mode="state+pixels"``) is accepted and its ``"state"`` used.
    """
    from metaworld.policies import ENV_POLICY_MAP

    task = get_task(task_name)
    policy = ENV_POLICY_MAP[task.metaworld_env]()

    def expert(obs: Any) -> np.ndarray:
        if isinstance(obs, dict):
            obs = obs["state"]
        return np.clip(policy.get_action(np.asarray(obs, dtype=np.float64)), -1.0, 1.0).astype(np.float32)

    expert.__name__ = f"expert_{task.name.replace('-', '_')}"
    expert.__qualname__ = expert.__name__
    return expert
