"""The bimanual family's inputs: its Gymnasium view and its PettingZoo envs go through the suite's one
argument check, so every malformed input gets the single-arm env's typed, short error (issue 40 item 5),
and a tensor that requires grad is named as such (item 6)."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import vlapro_envs  # noqa: F401  (registers the ids)
from vlapro_envs.bimanual import parallel_env
from vlapro_envs.bimanual.gym_env import BimanualGymEnv
from vlapro_envs.bimanual.inputs import IgnoredOptionWarning
from vlapro_envs.env import ActionError, EnvClosedError, VLAProTaskEnv
from vlapro_envs.errors import ConfigError, VLAProError

TASK = "bimanual-lift"
from robust_helpers import assert_clear  # noqa: E402


@pytest.fixture(scope="module")
def genv():
    e = BimanualGymEnv(TASK)
    e.reset(seed=0)
    yield e
    e.close()


@pytest.fixture(scope="module")
def penv():
    e = parallel_env(TASK)
    e.reset(seed=0)
    yield e
    e.close()


# -- reset: seeds and options ------------------------------------------------------------------
BAD_SEEDS = [True, False, -1, 1.5, "0", np.bool_(True), [0]]


@pytest.mark.parametrize("seed", BAD_SEEDS, ids=[f"s{i}" for i in range(len(BAD_SEEDS))])
def test_bad_seed_is_refused_by_both_views_as_by_the_single_arm_env(genv, penv, seed):
    for e in (genv, penv):
        with pytest.raises(ConfigError) as info:
            e.reset(seed=seed)
        assert_clear(info.value, "reset(seed=...) must be None or an int >= 0 (not a bool)")
    with pytest.raises(ConfigError):  # the single-arm env's own answer, for comparison
        VLAProTaskEnv("reach").reset(seed=seed)


BAD_OPTIONS = [
    ([1], "options must be None"),
    ("task", "options must be None"),
    (("task",), "options must be None"),
    ({"task": None}, "accepts options {'task': 'bimanual-lift'} only"),
    ({"task": "bimanual-stack"}, "accepts options"),
    ({"task": ["bimanual-lift"]}, "accepts options"),
]


@pytest.mark.parametrize("options, needle", BAD_OPTIONS, ids=[f"o{i}" for i in range(len(BAD_OPTIONS))])
def test_bad_options_are_refused_by_both_views(genv, penv, options, needle):
    for e in (genv, penv):
        with pytest.raises(ConfigError) as info:
            e.reset(seed=0, options=options)
        assert_clear(info.value, needle)


def test_gym_view_refuses_unknown_option_keys_as_the_single_arm_env(genv):
    for options in ({"other": 1}, {"task": TASK, "taks": TASK}):
        with pytest.raises(ConfigError) as info:
            genv.reset(seed=0, options=options)
        assert_clear(info.value, "options has unknown keys", "accepts 'task'")
        with pytest.raises(ConfigError):
            VLAProTaskEnv("reach").reset(seed=0, options=options)
    a = genv.reset(seed=4, options={"task": TASK})[0]
    b = genv.reset(seed=4, options={})[0]
    assert np.array_equal(a, b)


def test_pass_through_options_are_accepted_by_both_views_as_by_the_single_arm_env(genv, penv):
    """The suite's one rule (vlapro_envs.env.check_reset_options): LeRobot's key is ignored, silently."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = genv.reset(seed=4, options={"lerobot_new_rollout": True})[0]
        p = penv.reset(seed=4, options={"lerobot_new_rollout": True, "task": TASK})[0]
    assert np.array_equal(a, genv.reset(seed=4)[0])
    q = penv.reset(seed=4)[0]
    assert all(np.array_equal(p[k], q[k]) for k in q)


def test_parallel_view_warns_once_per_unknown_key_and_ignores_it():
    """PettingZoo's own parallel_api_test calls reset(options={"options": 1}): refusing would fail it."""
    e = parallel_env(TASK)
    with pytest.warns(IgnoredOptionWarning, match="reset option 'options' .*is ignored"):
        obs, _ = e.reset(seed=3, options={"options": 1})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same key again: no second warning
        e.reset(seed=3, options={"options": 2})
    with pytest.warns(IgnoredOptionWarning, match="'seeds'"):  # another key: its own warning
        e.reset(seed=3, options={"seeds": 1})
    with pytest.raises(ConfigError, match="accepts options"):  # a known key's wrong value is still refused
        e.reset(seed=3, options={"options": 1, "task": "bimanual-stack"})
    plain, _ = parallel_env(TASK).reset(seed=3)
    assert all(np.array_equal(obs[a], plain[a]) for a in obs)  # ignored: the same episode
    e.close()


# -- actions -----------------------------------------------------------------------------------
BAD_JOINT_ACTIONS = [
    (None, "8 finite real numbers"),
    ([0.0] * 4, "shape must be (8,), not (4,)"),
    ([[0.0] * 4, [0.0] * 4], "shape must be (8,), not (2, 4)"),
    ({"left": [0] * 4, "right": [0] * 4}, "8 finite real numbers"),
    ([0, 0, 0, 0, 0, 0, 0, math.nan], "finite"),
    ([5, 0, 0, 0, 0, 0, 0, -math.inf], "finite"),
    ("abcdefgh", "8 finite real numbers"),
    ([True] * 8, "dtype bool is refused"),
    ([[0] * 4, [0] * 3], "does not convert to a numpy array"),
]


@pytest.mark.parametrize("action, needle", BAD_JOINT_ACTIONS, ids=[f"a{i}" for i in range(len(BAD_JOINT_ACTIONS))])
def test_gym_view_refuses_bad_actions_before_the_physics(genv, action, needle):
    genv.reset(seed=0)
    qpos = genv.core.sim.data.qpos.copy()
    with pytest.raises(ActionError) as info:
        genv.step(action)
    assert_clear(info.value, "action", needle)
    assert isinstance(info.value, ValueError)
    assert np.array_equal(genv.core.sim.data.qpos, qpos)  # the sim did not move


def test_gym_view_clips_finite_actions_as_the_single_arm_env(genv):
    genv.reset(seed=0)
    big = genv.step(np.full(8, 50.0))[0]
    genv.reset(seed=0)
    one = genv.step(np.ones(8))[0]
    assert np.array_equal(big, one)


def _agents(left, right):
    return {"left": left, "right": right}


BAD_AGENT_ACTIONS = [
    (None, "actions must be a dict {agent: action}"),
    ([np.zeros(4), np.zeros(4)], "actions must be a dict"),
    (np.zeros((2, 4)), "actions must be a dict"),
    ({"left": np.zeros(4), "right": np.zeros(4), "third": np.zeros(4)}, "unknown agent keys ['third']"),
    ({"left": np.zeros(4), "rigth": np.zeros(4)}, "unknown agent keys ['rigth'] and lack agents ['right']"),
    ({"left": np.zeros(4), "right": np.zeros(4), 0: np.zeros(4)}, "unknown agent keys [0]"),
    ({"left": np.zeros(4)}, "lack agents ['right']"),
    ({}, "lack agents ['left', 'right']"),
    (_agents(None, np.zeros(4)), "agent 'left''s action must be 4 finite real numbers"),
    (_agents(np.zeros(4), [0, 0, 0, math.nan]), "agent 'right''s action must be 4 finite"),
    (_agents(np.zeros(4), np.zeros(8)), "shape must be (4,), not (8,)"),
    (_agents("left", np.zeros(4)), "agent 'left''s action"),
]


@pytest.mark.parametrize("actions, needle", BAD_AGENT_ACTIONS, ids=[f"p{i}" for i in range(len(BAD_AGENT_ACTIONS))])
def test_parallel_view_refuses_bad_actions_before_the_physics(penv, actions, needle):
    penv.reset(seed=0)
    qpos = penv.core.sim.data.qpos.copy()
    with pytest.raises(ActionError) as info:
        penv.step(actions)
    assert_clear(info.value, needle)
    assert np.array_equal(penv.core.sim.data.qpos, qpos)
    assert penv.agents == ["left", "right"]  # still live: a refused step is no step


def test_a_tensor_that_requires_grad_is_named_in_every_env(genv, penv):
    """Item 6: the real cause (a tensor in an autograd graph) and the fix, not "not 4 finite numbers"."""
    single = VLAProTaskEnv("reach")
    single.reset(seed=0)
    genv.reset(seed=0)
    penv.reset(seed=0)
    calls = [
        (lambda: single.step(torch.zeros(4, requires_grad=True)), "action is a torch tensor that requires grad"),
        (lambda: genv.step(torch.zeros(8, requires_grad=True) * 1.0), "action is a torch tensor that requires grad"),
        (lambda: penv.step(_agents(torch.zeros(4, requires_grad=True), np.zeros(4))),
         "agent 'left''s action is a torch tensor that requires grad"),
    ]
    for call, needle in calls:
        with pytest.raises(ActionError) as info:
            call()
        assert_clear(info.value, needle, ".detach()", "torch.no_grad()")
    # detached (or made under no_grad), the same tensor is a fine action
    single.step(torch.zeros(4, requires_grad=True).detach())
    genv.step(torch.zeros(8))
    penv.step(_agents(torch.zeros(4), torch.zeros(4, dtype=torch.float64)))
    single.close()


# -- the order of calls ------------------------------------------------------------------------
def test_step_render_and_state_before_the_first_reset_are_typed():
    g = BimanualGymEnv(TASK, render_mode="rgb_array", width=32, height=32)
    p = parallel_env(TASK, render_mode="rgb_array", width=32, height=32)
    for call in (lambda: g.step(np.zeros(8)), g.render, lambda: p.step(_agents(np.zeros(4), np.zeros(4))),
                 p.render, p.state):
        with pytest.raises(EnvClosedError) as info:
            call()
        assert_clear(info.value, "call reset() before the first")
    g.reset(seed=0)
    p.reset(seed=0)
    assert g.render().shape == p.render().shape == (32, 32, 3)
    g.close()
    p.close()


@pytest.mark.parametrize("obs_mode", ["state", "pixels"])
def test_closed_envs_refuse_everything(obs_mode):
    g = BimanualGymEnv(TASK, obs_mode=obs_mode, width=32, height=32)
    p = parallel_env(TASK, render_mode=None if obs_mode == "state" else "rgb_array", width=32, height=32)
    fam = gym.make("VLAPro/bimanual-seen-v0", obs_mode=obs_mode, width=32, height=32)
    for e in (g, p, fam):
        e.reset(seed=0)
        e.close()
        e.close()  # idempotent
    calls = [lambda: g.step(np.zeros(8)), lambda: g.reset(seed=0), g.render,
             lambda: p.step(_agents(np.zeros(4), np.zeros(4))), lambda: p.reset(seed=0), p.render, p.state,
             lambda: fam.step(np.zeros(8))]
    for call in calls:
        with pytest.raises(EnvClosedError) as info:
            call()
        assert_clear(info.value, "closed env")
    assert p.agents == []


def test_step_after_the_episode_ended_is_typed():
    p = parallel_env(TASK, max_cycles=2)
    p.reset(seed=0)
    for _ in range(2):
        p.step(_agents(np.zeros(4), np.zeros(4)))
    with pytest.raises(EnvClosedError) as info:
        p.step(_agents(np.zeros(4), np.zeros(4)))
    assert_clear(info.value, "episode ended", "reset()")
    p.reset(seed=0)
    p.step(_agents(np.zeros(4), np.zeros(4)))
    p.close()


# -- constructor arguments ---------------------------------------------------------------------
BAD_KWARGS = [
    ({"render_mode": "human"}, "render_mode must be one of None, 'rgb_array'"),
    ({"render_mode": True}, "render_mode"),
    ({"camera_name": "behindGripper"}, "camera_name must be one of"),  # an arm camera: not unprefixed here
    ({"camera_name": None}, "camera_name"),
    ({"width": 0}, "width must be an int in [16, 2048]"),
    ({"height": 10**6}, "height"),
    ({"terminate_on_success": 1}, "terminate_on_success must be True or False"),
]


@pytest.mark.parametrize("kwargs, needle", BAD_KWARGS, ids=[f"k{i}" for i in range(len(BAD_KWARGS))])
def test_bad_constructor_arguments_in_both_views(kwargs, needle):
    for make in (lambda **kw: BimanualGymEnv(TASK, **kw), lambda **kw: parallel_env(TASK, **kw)):
        with pytest.raises(ConfigError) as info:
            make(**kwargs)
        assert_clear(info.value, needle, "got")


@pytest.mark.parametrize("kwargs, needle", [({"obs_mode": "rgb"}, "obs_mode must be one of"),
                                            ({"obs_mode": None}, "obs_mode")])
def test_bad_obs_mode_in_the_gym_view(kwargs, needle):
    with pytest.raises(ConfigError) as info:
        gym.make(f"VLAPro/{TASK}-v0", **kwargs)
    assert_clear(info.value, needle)


@pytest.mark.parametrize("max_cycles", [0, -3, True, "5", 2.0])
def test_bad_max_cycles(max_cycles):
    with pytest.raises(ConfigError) as info:
        parallel_env(TASK, max_cycles=max_cycles)
    assert_clear(info.value, "max_cycles must be an int >= 1")


@pytest.mark.parametrize("split", ["nope", None, ["seen"]])
def test_bad_family_split(split):
    from vlapro_envs.bimanual.gym_env import BimanualFamilyEnv

    with pytest.raises(ConfigError) as info:
        BimanualFamilyEnv(split)
    assert_clear(info.value, "split must be one of")


class _FakeCudaTensor:
    """What numpy sees of a torch tensor on a GPU (no GPU needed): __array__ refuses, naming .cpu()."""

    device = "cuda:0"

    def __init__(self, requires_grad: bool) -> None:
        self.requires_grad = requires_grad

    def __array__(self, *args, **kwargs):
        raise TypeError("can't convert cuda:0 device type tensor to numpy. Use Tensor.cpu() to copy the tensor to "
                        "host memory first.")


def test_a_gpu_tensor_is_named_too(genv):
    genv.reset(seed=0)
    with pytest.raises(ActionError) as info:
        genv.step(_FakeCudaTensor(requires_grad=True))
    assert_clear(info.value, "requires grad", "action.detach().cpu()")
    with pytest.raises(ActionError) as info:
        genv.step(_FakeCudaTensor(requires_grad=False))
    assert_clear(info.value, "8 finite real numbers", "does not convert to a numpy array", "Tensor.cpu()")
