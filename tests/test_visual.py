"""Seeded visual randomisation: same seed same frames, nothing physical or annotated changes,
distractors clear of the task's objects, bounded camera moves, typed option errors, exact copies."""

from __future__ import annotations

import copy
import math
import pickle

import gymnasium as gym
import numpy as np
import pytest

import vlapro_envs  # noqa: F401
from vlapro_envs.errors import ConfigError
from vlapro_envs.visual import LEVELS, VisualConfig, resolve_visual

SIZE = dict(width=48, height=48)


def _pixels(task: str, seed: int, visual, steps: int = 0) -> list[np.ndarray]:
    env = gym.make(f"VLAPro/{task}-v0", obs_mode="pixels", visual=visual, **SIZE)
    frames = [env.reset(seed=seed)[0]]
    for _ in range(steps):
        frames.append(env.step(np.array([0.3, -0.2, 0.1, 0.5]))[0])
    env.close()
    return frames


def test_same_seed_same_frames_and_another_seed_another_look():
    a = _pixels("pick-place", 3, "randomized", steps=3)
    b = _pixels("pick-place", 3, "randomized", steps=3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    other = _pixels("pick-place", 4, "randomized")[0]
    clean = _pixels("pick-place", 3, None)[0]
    assert np.abs(a[0].astype(int) - other).mean() > 3 and np.abs(a[0].astype(int) - clean).mean() > 3


@pytest.mark.parametrize("task", ["pick-place", "drawer-open", "push-behind"])
def test_states_rewards_and_annotation_equal_the_clean_env(task):
    clean = gym.make(f"VLAPro/{task}-v0")
    rand = gym.make(f"VLAPro/{task}-v0", obs_mode="state+pixels", visual="high", **SIZE)
    rng = np.random.default_rng(0)
    for seed in (0, None):  # a seeded episode, then the next one from the env's own generator
        a, ia = clean.reset(seed=seed)
        b, ib = rand.reset(seed=seed)
        np.testing.assert_array_equal(a, b["state"])
        assert ia == ib
        for _ in range(30):
            act = rng.uniform(-1, 1, 4)
            oa, ra, ta, tra, ia = clean.step(act)
            ob, rb, tb, trb, ib = rand.step(act)
            np.testing.assert_array_equal(oa, ob["state"])
            assert (ra, ta, tra, ia) == (rb, tb, trb, ib)
    clean.close(), rand.close()


def test_distractors_are_scene_only_and_clear_of_the_task_objects():
    for task in ("pick-place", "door-open", "shelf-place", "assembly", "sweep-into"):
        env = gym.make(f"VLAPro/{task}-v0", visual={"level": "high", "distractors": 6}).unwrapped
        clean = gym.make(f"VLAPro/{task}-v0").unwrapped
        model = env.unwrapped_metaworld.model
        assert model.ngeom == clean.unwrapped_metaworld.model.ngeom  # nothing added to the simulated model
        for seed in range(4):
            obs, _ = env.reset(seed=seed)
            placed = env._visual.distractors
            assert placed, (task, seed)
            for d in placed:
                for p in (obs[4:7], obs[36:39]):  # object and goal at the start
                    assert math.hypot(*(d["pos"][:2] - p[:2])) > d["radius"] + 0.05, (task, seed, d["pos"], p)
                assert -0.5 < d["pos"][0] < 0.5 and 0.3 < d["pos"][1] < 0.95 and 0 < d["pos"][2] < 0.1
        env.close(), clean.close()


def test_camera_moves_within_the_configured_bounds():
    cfg = LEVELS["high"]
    env = gym.make("VLAPro/reach-v0", visual="high").unwrapped
    model = env.unwrapped_metaworld.model
    cam = model.camera("corner2").id
    pos0, quat0 = model.cam_pos[cam].copy(), model.cam_quat[cam].copy()
    moved = 0.0
    for seed in range(10):
        env.reset(seed=seed)
        shift = np.abs(model.cam_pos[cam] - pos0)
        assert shift.max() <= cfg.camera_shift + 1e-12
        angle = math.degrees(2 * math.acos(min(1.0, abs(float(model.cam_quat[cam] @ quat0)))))
        assert angle <= cfg.camera_tilt + 1e-6
        moved = max(moved, shift.max())
    assert moved > cfg.camera_shift / 4


def test_levels_overrides_and_bad_options():
    assert resolve_visual(None) is None and resolve_visual("clean") is None
    assert resolve_visual("randomized") == LEVELS["medium"]
    cfg = resolve_visual({"level": "low", "distractors": 5, "textures": True})
    assert (cfg.distractors, cfg.textures, cfg.camera_tilt) == (5, True, LEVELS["low"].camera_tilt)
    assert resolve_visual(VisualConfig(distractors=1)).distractors == 1
    with pytest.raises(ConfigError, match="one of"):
        gym.make("VLAPro/reach-v0", visual="psychedelic")
    with pytest.raises(ConfigError, match="unknown axes \\['fog'\\]"):
        gym.make("VLAPro/reach-v0", visual={"fog": 1})
    with pytest.raises(ConfigError, match="camera_shift"):
        VisualConfig(camera_shift=2.0)


def test_copies_keep_the_look():
    env = gym.make("VLAPro/pick-place-v0", obs_mode="pixels", visual="randomized", **SIZE)
    env.reset(seed=5)
    env.step(np.zeros(4))
    twins = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    a = np.array([0.2, 0.1, 0.0, 0.0])
    ref = env.step(a)[0]
    for twin in twins:
        np.testing.assert_array_equal(twin.step(a)[0], ref)
        twin.close()
    env.close()


def test_family_and_protocol_envs_take_the_option():
    env = gym.make("VLAPro/press-unseen-v0", obs_mode="pixels", visual="randomized", **SIZE)
    assert env.reset(seed=0)[0].shape == (48, 48, 3)
    env.close()
