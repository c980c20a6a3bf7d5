"""Every bimanual Gymnasium id passes check_suite_env; every task's parallel env passes the
multi-agent check (PettingZoo's four tests plus per-agent annotation against each arm's D_i)."""

from __future__ import annotations

import pytest

from vlapro_envs.bimanual import bimanual_ids, list_bimanual_tasks, parallel_env
from vlapro_envs.testing import check_suite_env
from vlapro_envs.testing.multiagent import check_multiagent_env


@pytest.mark.parametrize("env_id", bimanual_ids())
def test_gym_id_conformance(env_id):
    check_suite_env(env_id, steps=20)


@pytest.mark.parametrize("task", [t.name for t in list_bimanual_tasks()])
def test_parallel_env_conformance(task):
    check_multiagent_env(lambda **kw: parallel_env(task, **kw), num_cycles=15)
