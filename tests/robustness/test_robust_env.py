"""Malformed input at the suite's public entry points: actions, env kwargs, reset options, catalog
look-ups. Every case must give a typed error (VLAProError) naming what is wrong, in a short message."""

from __future__ import annotations

import logging
import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vlapro_envs
from vlapro_envs.catalog import UnknownTaskError
from vlapro_envs.env import ActionError, EnvClosedError, VLAProTaskEnv, check_action, make_observation_space
from vlapro_envs.errors import ConfigError, VLAProError

from robust_helpers import assert_clear  # noqa: E402


class Weird:
    def __array__(self, *a, **k):
        raise RuntimeError("broken __array__")


BAD_ACTIONS = [
    ([2, math.nan, 0, 0], "finite"),  # NaN behind a finite out-of-range value
    ([math.nan, 0, 0, 0], "finite"),
    ([5, -math.inf, 0, 0], "finite"),
    ([0, 0, 0, math.inf], "finite"),
    (np.array([0.5, 0, 0, np.nan], dtype=np.float32), "finite"),
    (np.array([1j, 0, 0, 0]), "complex128"),
    (np.array([True, False, True, False]), "bool"),
    ([True, False, True, False], "bool"),
    (np.array(["a", "b", "c", "d"]), "<U1"),
    ([1, 2, "x", 3], "refused"),
    ({"dx": 1}, "4 finite real numbers"),
    (None, "4 finite real numbers"),
    ("abcd", "4 finite real numbers"),
    (b"abcd", "4 finite real numbers"),
    ({1, 2, 3, 4}, "4 finite real numbers"),
    ([1, 2, 3], "shape must be (4,)"),
    ([[0, 0, 0, 0]], "shape must be (4,)"),
    (np.zeros((2, 4)), "shape must be (4,)"),
    (np.zeros(0), "shape must be (4,)"),
    (7.0, "shape must be (4,)"),
    ([[0, 0], [0, 0, 0]], "4 finite real numbers"),  # ragged
    ([2**100, 0, 0, 0], "object"),
    ([None, 0, 0, 0], "object"),
    (Weird(), "4 finite real numbers"),
    (np.zeros(10**6), "shape must be (4,)"),  # message stays short
]


@pytest.fixture(scope="module")
def env():
    e = gym.make("VLAPro/reach-v0")
    e.reset(seed=0)
    yield e
    e.close()


@pytest.mark.parametrize("action, needle", BAD_ACTIONS, ids=[f"a{i}" for i in range(len(BAD_ACTIONS))])
def test_bad_actions_are_refused_before_mujoco(env, action, needle):
    qpos = env.unwrapped.unwrapped_metaworld.data.qpos.copy()
    with pytest.raises(ActionError) as info:
        env.step(action)
    assert_clear(info.value, "action", needle)
    assert isinstance(info.value, ValueError)
    assert np.array_equal(env.unwrapped.unwrapped_metaworld.data.qpos, qpos)  # the sim did not move


@pytest.mark.parametrize("action", [[3, 0, 0, 0], [-1e300, 1e300, 0, 0.5], np.array([2, 0, 0, 0], np.float16),
                                    np.array([1, 0, 0, 1], np.int64), [0, 0, 0, 1]])
def test_finite_actions_are_clipped(action):
    a = check_action(action)
    assert a.dtype == np.float64 and a.shape == (4,) and np.all(np.abs(a) <= 1)


def test_check_action_does_not_touch_the_callers_array():
    x = np.array([3.0, 0, 0, 0])
    check_action(x)
    assert x[0] == 3.0


BAD_KWARGS = [
    ({"width": 0}, "width must be an int in [16, 2048]"),
    ({"width": 10000}, "width"),
    ({"width": "64"}, "width"),
    ({"width": 64.0}, "width"),
    ({"width": True}, "width"),
    ({"height": -1}, "height"),
    ({"obs_mode": "pixels", "width": 10**6, "height": 10**6}, "width"),  # refused before allocating
    ({"obs_mode": "state+pixels", "height": 2**40}, "height"),
    ({"camera_name": "nope"}, "camera_name must be one of"),
    ({"camera_name": None}, "camera_name"),
    ({"camera_name": ["corner"]}, "camera_name"),
    ({"terminate_on_success": "no"}, "terminate_on_success must be True or False"),
    ({"terminate_on_success": 1}, "terminate_on_success"),
    ({"obs_mode": "rgb"}, "obs_mode must be one of"),
    ({"obs_mode": None}, "obs_mode"),
    ({"obs_mode": ["state"]}, "obs_mode"),
    ({"render_mode": "rgb"}, "render_mode must be one of"),
    ({"render_mode": True}, "render_mode"),
    ({"obs_mode": "x" * 10**6}, "obs_mode"),
]


@pytest.mark.parametrize("kwargs, needle", BAD_KWARGS, ids=[f"k{i}" for i in range(len(BAD_KWARGS))])
def test_bad_env_kwargs(kwargs, needle):
    with pytest.raises(ConfigError) as info:
        VLAProTaskEnv("reach", **kwargs)
    assert_clear(info.value, needle, "got")
    if "render_mode" not in kwargs:  # gym.make reads render_mode itself before our check runs
        with pytest.raises(ConfigError):  # the same check through gym.make
            gym.make("VLAPro/reach-v0", **kwargs)


def test_make_observation_space_checks_too():
    with pytest.raises(ConfigError, match="width"):
        make_observation_space("pixels", 10**6, 10**6)
    with pytest.raises(ConfigError, match="obs_mode"):
        make_observation_space("rgb", 64, 64)
    assert make_observation_space("pixels", 32, 16).shape == (16, 32, 3)


BAD_TASKS = [None, 5, "", "nope", "x" * 10**6, ["reach"], "VLAPro/nope-v0", "press-unseen", "VLAPro/press-unseen-v0",
             b"reach", 3.5, "reach\x00", "REACH"]


@pytest.mark.parametrize("task", BAD_TASKS, ids=[f"t{i}" for i in range(len(BAD_TASKS))])
def test_bad_task_names(task):
    with pytest.raises(UnknownTaskError) as info:
        vlapro_envs.get_task(task)
    assert_clear(info.value, "unknown task")
    assert isinstance(info.value, KeyError)
    assert not str(info.value).startswith('"')  # not KeyError's quoted repr
    with pytest.raises(UnknownTaskError):
        VLAProTaskEnv(task)


def test_family_id_hint():
    with pytest.raises(UnknownTaskError, match="family env"):
        vlapro_envs.get_task("VLAPro/press-unseen-v0")


@pytest.mark.parametrize("kwargs, needle", [({"split": "x"}, "split"), ({"split": ["seen"]}, "split"),
                                            ({"family": "nope"}, "unknown family"), ({"family": ["press"]}, "family"),
                                            ({"family": None, "split": 3}, "split")])
def test_bad_list_tasks(kwargs, needle):
    with pytest.raises(ConfigError) as info:
        vlapro_envs.list_tasks(**kwargs)
    assert_clear(info.value, needle)


BAD_RESET = [
    ({"seed": True}, "seed"),
    ({"seed": -1}, "seed"),
    ({"seed": 1.5}, "seed"),
    ({"seed": "0"}, "seed"),
    ({"options": {"task": None}}, "options"),
    ({"options": {"task": "push"}}, "accepts options"),
    ({"options": {"task": ["reach"]}}, "options"),
    ({"options": {"other": 1}}, "options"),
    ({"options": [1]}, "options"),
    ({"options": "task"}, "options"),
]


@pytest.mark.parametrize("kwargs, needle", BAD_RESET, ids=[f"r{i}" for i in range(len(BAD_RESET))])
def test_bad_reset_task_env(env, kwargs, needle):
    with pytest.raises(ConfigError) as info:
        env.reset(**kwargs)
    assert_clear(info.value, needle)


FAMILY_BAD_RESET = BAD_RESET[:4] + [
    ({"options": {"task": None}}, "choose one of"),  # no silent random draw
    ({"options": {"task": "pick-place"}}, "choose one of"),
    ({"options": {"task": 3}}, "choose one of"),
    ({"options": {"other": 1}}, "unknown keys"),
    ({"options": ("task",)}, "options"),
]


@pytest.mark.parametrize("kwargs, needle", FAMILY_BAD_RESET, ids=[f"f{i}" for i in range(len(FAMILY_BAD_RESET))])
def test_bad_reset_family_env(kwargs, needle):
    e = gym.make("VLAPro/press-unseen-v0")
    with pytest.raises(ConfigError) as info:
        e.reset(**kwargs)
    assert_clear(info.value, needle)
    e.close()


def test_numpy_seed_and_empty_options_are_fine(env):
    a = env.reset(seed=np.int64(3), options={})[0]
    b = env.reset(seed=3)[0]
    assert np.array_equal(a, b)


@pytest.mark.parametrize("obs_mode", ["state", "pixels"])
def test_closed_env_refuses_everything(obs_mode):
    e = gym.make("VLAPro/reach-v0", obs_mode=obs_mode, width=32, height=32)
    e.reset(seed=0)
    e.close()
    e.close()  # idempotent
    for call in (lambda: e.step(np.zeros(4)), lambda: e.reset(seed=0), lambda: e.unwrapped.render()):
        with pytest.raises(EnvClosedError) as info:
            call()
        assert_clear(info.value, "closed")


def test_step_before_reset_is_typed():
    raw = VLAProTaskEnv("reach")
    with pytest.raises(EnvClosedError, match="reset"):
        raw.step(np.zeros(4))
    raw.close()


def test_mujoco_warnings_go_to_logging_not_the_cwd(tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(tmp_path)
    e = VLAProTaskEnv("reach")
    e.reset(seed=0)
    e.unwrapped_metaworld.data.qvel[:] = 1e30  # an unstable simulation, as a bad model would make
    with caplog.at_level(logging.WARNING, logger="vlapro_envs.mujoco"):
        e.step(np.zeros(4))
    e.close()
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT
    assert any("unstable" in r.getMessage() or "Nan, Inf" in r.getMessage() for r in caplog.records)
    assert mujoco.get_mju_user_warning() is None  # MuJoCo's own handler is back after the call
