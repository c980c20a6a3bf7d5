"""Benchmark-protocol ids (MT / ML-train / ML-test, suite-wide and per family), one env per task,
one-hot task ids, hyphen-only ids with deprecated aliases, and the generated protocol doc."""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import vlapro_envs  # noqa: F401
from vlapro_envs.catalog import NAMESPACE, list_families, list_tasks
from vlapro_envs.errors import ConfigError
from vlapro_envs.protocols import OneHotTaskWrapper, make_family_vec, protocol_ids, protocol_tasks, task_names

ROOT = Path(__file__).resolve().parents[1]


def test_every_current_id_is_spelled_with_hyphens():
    ours = [i for i in gym.registry if i.startswith(NAMESPACE + "/")]
    current = [i for i in ours if "_" not in i]
    assert "VLAPro/pick-place-seen-v0" in current and "VLAPro/pick-place-unseen-v0" in current
    aliases = [i for i in ours if "_" in i]
    assert aliases and all(i.startswith("VLAPro/pick_place-") for i in aliases), aliases


def test_old_spelling_warns_and_builds_the_same_env():
    with pytest.warns(DeprecationWarning, match="use VLAPro/pick-place-seen-v0"):
        old = gym.make("VLAPro/pick_place-seen-v0")
    new = gym.make("VLAPro/pick-place-seen-v0")
    np.testing.assert_array_equal(old.reset(seed=4)[0], new.reset(seed=4)[0])
    old.close(), new.close()


def test_protocol_ids_cover_the_suite_and_each_family():
    ids = protocol_ids()
    assert {"VLAPro/MT-v0", "VLAPro/ML-train-v0", "VLAPro/ML-test-v0"} <= set(ids)
    for family, splits in list_families().items():
        stem = family.replace("_", "-")
        assert (f"VLAPro/{stem}-MT-v0" in ids) == ("seen" in splits)
        assert (f"VLAPro/{stem}-ML-test-v0" in ids) == ("unseen" in splits)
    assert protocol_tasks("MT") == [t.name for t in list_tasks(split="seen")]
    assert protocol_tasks("ML-test") == [t.name for t in list_tasks(split="unseen")]


def test_mt_vector_env_has_one_fixed_task_per_env_and_one_hot_ids():
    envs = gym.make_vec("VLAPro/press-MT-v0", max_episode_steps=3)
    tasks = task_names("press", "seen")
    n = len(tasks)
    assert envs.num_envs == n and envs.single_observation_space.shape == (39 + n,)
    for seed in (0, 1):
        obs, info = envs.reset(seed=seed)
        assert list(info["task"]) == tasks  # fixed task per env, whatever the seed
        np.testing.assert_array_equal(obs[:, 39:], np.eye(n))
    for _ in range(4):  # past the horizon: autoreset keeps each env's task
        obs, _, _, _, info = envs.step(envs.action_space.sample())
    assert list(info["task"]) == tasks
    np.testing.assert_array_equal(obs[:, 39:], np.eye(n))
    envs.close()


def test_ml_ids_have_no_task_id_and_test_ends_on_success():
    train = gym.make_vec("VLAPro/press-ML-train-v0")
    test = gym.make_vec("VLAPro/press-ML-test-v0")
    assert train.single_observation_space.shape == (39,) and test.single_observation_space.shape == (39,)
    assert [e.unwrapped.terminate_on_success for e in test.envs] == [True] * test.num_envs
    assert [e.unwrapped.terminate_on_success for e in train.envs] == [False] * train.num_envs
    assert [e.unwrapped.task.name for e in test.envs] == task_names("press", "unseen")
    train.close(), test.close()


def test_defaults_override_and_bad_arguments_are_typed():
    envs = gym.make_vec("VLAPro/reach-MT-v0", use_one_hot=False)
    assert envs.single_observation_space.shape == (39,)
    envs.close()
    with pytest.raises(ConfigError, match="one env per task"):
        gym.make_vec("VLAPro/press-MT-v0", num_envs=5)
    with pytest.raises(ConfigError, match="vector_strategy"):
        make_family_vec("press", "seen", vector_strategy="threads")
    with pytest.raises(ConfigError, match="family"):
        make_family_vec("nope", "seen")


def test_one_hot_on_a_dict_observation():
    env = OneHotTaskWrapper(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", width=16, height=16), 1, 3)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"state", "pixels", "task_id"} and obs["task_id"].tolist() == [0.0, 1.0, 0.0]
    assert env.observation_space.contains(obs)
    with pytest.raises(ConfigError, match="task_index"):
        OneHotTaskWrapper(gym.make("VLAPro/reach-v0"), 3, 3)


def test_async_protocol_vector_env():
    envs = make_family_vec("press", "unseen", vector_strategy="async", use_one_hot=True, max_episode_steps=5)
    obs, info = envs.reset(seed=0)
    assert obs.shape == (envs.num_envs, 39 + envs.num_envs) and list(info["task"]) == task_names("press", "unseen")
    envs.close()


def test_protocol_doc_counts_come_from_the_registry():
    spec = importlib.util.spec_from_file_location("write_protocols_doc", ROOT / "tools" / "write_protocols_doc.py")
    doc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(doc)
    counts = doc.counts()
    assert counts["tasks"] == len(list_tasks()) and counts["protocol ids"] == len(protocol_ids())
    table = doc.protocol_table()
    assert f"| `VLAPro/MT-v0` | {len(protocol_tasks('MT'))} | seen | yes | no |" in table
    rendered = doc.render((ROOT / "docs" / "protocols.md").read_text())
    assert doc.summary() in rendered
