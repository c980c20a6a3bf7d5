"""check_suite_env on third-party envs: a 2-d Box action, a Discrete action, a Dict observation.

A correct env of each kind passes; each kind of mistake fails with a message that says what
was expected and what came."""

from __future__ import annotations

import re
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from vlapro_envs.testing import check_annotation, check_suite_env

STATE = {"subtask": "reach the origin", "action": "reach", "entity_shape": "other",
         "ee_orientation": "vertical", "target_point": "center"}


class Point(gym.Env):
    """A point on a plane moved toward the origin; the suite's info contract with numpy scalars.

    ``mistake`` injects one defect at a time (the tests check each one's message)."""

    metadata = {"render_modes": []}

    def __init__(self, action: str = "box2", dict_obs: bool = False, mistake: str | None = None) -> None:
        self.kind, self.dict_obs, self.mistake = action, dict_obs, mistake
        if action == "box2":
            self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        else:
            self.action_space = spaces.Discrete(4)
        pos = spaces.Box(-10.0, 10.0, (2,), dtype=np.float64)
        self.observation_space = spaces.Dict({"state": pos, "step": spaces.Box(0, 1000, (1,), np.int64)}) if dict_obs else pos
        self.pos = np.zeros(2)
        self.t = 0

    def _obs(self) -> Any:
        pos = self.pos.copy()
        if self.mistake == "out_of_bounds":
            pos[1] = 99.0
        if self.dict_obs:
            return {"state": pos, "step": np.array([self.t], dtype=np.int64)}
        return pos

    def _info(self) -> dict[str, Any]:
        success = np.bool_(np.linalg.norm(self.pos) < 0.2)
        info = {"task": "point", "instruction": "reach the origin", "stage": np.int64(0),
                "procedural_state": dict(STATE), "success": success, "is_success": bool(success)}
        if self.mistake == "tuple_state":
            info["procedural_state"] = tuple(STATE.values())
        if self.mistake == "no_success":
            del info["success"]
        if self.mistake == "float_stage":
            info["stage"] = 0.5
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-2, 2, 2)
        if self.mistake == "unseeded":
            self.pos = np.random.default_rng().uniform(-2, 2, 2)
        self.t = 0
        return self._obs(), self._info()

    def step(self, action: Any):
        if self.kind == "box2":
            a = np.asarray(action, dtype=np.float64)
            if a.shape != (2,) or not np.all(np.isfinite(a)):
                if self.mistake != "accepts_nan":
                    raise ValueError(f"action must be 2 finite numbers, got {a!r}")
                a = np.zeros(2)
            a = np.clip(a, -1, 1)
        else:
            a = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]][int(action)], dtype=np.float64)
        self.pos = np.clip(self.pos - 0.1 * np.sign(self.pos) * np.abs(a), -10, 10)
        self.t += 1
        terminated = bool(self.mistake == "ends_early" and self.t >= 3)
        return self._obs(), -float(np.linalg.norm(self.pos)), terminated, False, self._info()


def _register(name: str, **kwargs: Any) -> str:
    env_id = f"ThirdParty/{name}-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=Point, kwargs=kwargs, max_episode_steps=40)
    return env_id


@pytest.mark.parametrize("kwargs", [{"action": "box2"}, {"action": "discrete"}, {"action": "box2", "dict_obs": True},
                                    {"action": "discrete", "dict_obs": True}],
                         ids=["box2", "discrete", "dict-obs", "discrete-dict-obs"])
def test_a_correct_third_party_env_passes(kwargs):
    env_id = _register("point-" + "-".join(f"{k}{v}" for k, v in kwargs.items()), **kwargs)
    check_suite_env(env_id, steps=30, sb3=True)
    check_suite_env(env_id, steps=30, sb3=False, strict_actions=kwargs["action"] == "box2", seeds_differ=True)


def test_early_termination_is_a_legal_end():
    check_suite_env(_register("point-ends-early", mistake="ends_early"), steps=10, sb3=False)


@pytest.mark.parametrize("mistake, options, message", [
    ("tuple_state", {}, "info['procedural_state']: expected a dict with keys ['action', 'ee_orientation', "
                        "'entity_shape', 'subtask', 'target_point'], got tuple"),
    ("no_success", {}, "info: expected the annotation keys ['task', 'instruction', 'stage', 'procedural_state', "
                       "'success'], missing ['success']"),
    ("float_stage", {}, "info['stage']: expected an int >= 0 (or a numpy integer), got float 0.5"),
    ("out_of_bounds", {}, "expected values in [low, high], got np.float64(99.0) at index (1,) outside"),
    ("unseeded", {}, "reset(seed=0) observation: expected the same array in both runs"),
    ("accepts_nan", {"strict_actions": True}, "action (all NaN): expected ValueError, got no error"),
])
@pytest.mark.filterwarnings("ignore:.*not within the observation space")
def test_each_mistake_gets_its_message(mistake, options, message):
    env_id = _register(f"point-{mistake}", mistake=mistake)
    with pytest.raises(AssertionError, match=re.escape(message)):
        check_suite_env(env_id, steps=10, sb3=False, **options)


def test_the_nan_rule_is_an_option_off_for_third_party_envs():
    check_suite_env(_register("point-accepts_nan", mistake="accepts_nan"), steps=10, sb3=False)


def test_the_nan_rule_is_on_for_suite_envs():
    """The suite's own env, with its action check removed, fails the default check."""
    from vlapro_envs.env import VLAProTaskEnv

    class Lax(VLAProTaskEnv):
        def step(self, action):
            a = np.nan_to_num(np.asarray(action, dtype=np.float64).reshape(-1)[:4])
            return super().step(np.resize(a, 4))

    if "ThirdParty/lax-reach-v0" not in gym.registry:
        gym.register("ThirdParty/lax-reach-v0", entry_point=Lax, kwargs={"task": "reach"}, max_episode_steps=50)
    with pytest.raises(AssertionError, match=re.escape("action (all NaN): expected ValueError, got no error")):
        check_suite_env("ThirdParty/lax-reach-v0", steps=5, sb3=False)


def test_annotation_accepts_numpy_scalars_and_checks_is_success():
    info = {"task": "point", "instruction": "go", "stage": np.int64(1), "procedural_state": dict(STATE),
            "success": np.bool_(True), "is_success": np.bool_(True)}
    check_annotation(info)
    with pytest.raises(AssertionError, match=re.escape("info['is_success']: expected the same as info['success'] (True)")):
        check_annotation({**info, "is_success": False})
    with pytest.raises(AssertionError, match=re.escape("info['procedural_state']: expected keys")):
        check_annotation({**info, "procedural_state": {"action": "reach"}})
