"""Behaviour of one task env and the family envs beyond the generic conformance checks."""

import os
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import vlapro_envs
from vlapro_envs.env import VLAProTaskEnv
from vlapro_envs.rendering import CAMERAS, UPSIDE_DOWN, FastRenderer


def test_readme_snippet():
    env = gym.make("VLAPro/pick-place-v0")
    obs, info = env.reset(seed=3)
    assert set(info["procedural_state"]) == {"subtask", "action", "entity_shape", "ee_orientation", "target_point"}
    assert info["procedural_state"]["action"] == "pick" and info["stage"] == 0 and info["success"] is False
    assert info["task"] == "pick-place" and info["instruction"] in vlapro_envs.get_task("pick-place").instructions
    assert obs.shape == (39,) and env.observation_space.contains(obs)
    env.close()


def test_seed_fixes_positions_and_instruction():
    env = gym.make("VLAPro/pick-place-v0")
    firsts = {}
    for seed in range(8):
        obs, info = env.reset(seed=seed)
        firsts[seed] = (obs[4:7].copy(), obs[36:39].copy(), info["instruction"])
    for seed in (0, 5):
        obs, info = env.reset(seed=seed)
        assert np.array_equal(obs[4:7], firsts[seed][0]) and np.array_equal(obs[36:39], firsts[seed][1])
        assert info["instruction"] == firsts[seed][2]
    assert len({tuple(v[0]) for v in firsts.values()}) == 8  # positions differ across seeds
    assert len({v[2] for v in firsts.values()}) > 1  # and so do paraphrases
    # unseeded resets continue the seeded stream: reproducible too
    a = gym.make("VLAPro/pick-place-v0")
    b = gym.make("VLAPro/pick-place-v0")
    a.reset(seed=11)
    b.reset(seed=11)
    assert np.array_equal(a.reset()[0], b.reset()[0])
    np.random.seed(0)  # the global numpy state no longer matters
    o1 = a.reset(seed=4)[0]
    np.random.seed(123)
    o2 = b.reset(seed=4)[0]
    assert np.array_equal(o1, o2)


def test_reset_observation_is_current():
    # stock Meta-World returns pre-reset object positions for articulated tasks
    env = gym.make("VLAPro/drawer-open-v0")
    obs, _ = env.reset(seed=0)
    mw = env.unwrapped.unwrapped_metaworld
    mujoco.mj_forward(mw.model, mw.data)
    assert np.allclose(obs[4:7], mw._get_pos_objects()[:3])
    obs1, *_ = env.step(np.zeros(4))
    assert np.allclose(obs1[18:25], obs[0:7], atol=1e-2)  # previous frame matches reset obs


def test_truncates_at_limit_without_metaworld_error():
    env = gym.make("VLAPro/reach-v0", max_episode_steps=520)
    env.reset(seed=0)
    for t in range(1, 521):
        *_, truncated, _ = env.step(np.zeros(4))
    assert truncated
    assert gym.spec("VLAPro/reach-v0").max_episode_steps == 500


def test_terminate_on_success():
    from vlapro_envs.experts import make_expert

    env = gym.make("VLAPro/reach-v0", terminate_on_success=True)
    expert = make_expert("reach")
    obs, _ = env.reset(seed=0)
    for _ in range(500):
        obs, _, terminated, truncated, info = env.step(expert(obs))
        if terminated or truncated:
            break
    assert terminated and info["success"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"obs_mode": "rgb"}, "obs_mode must be one of"),
        ({"render_mode": "rgb"}, "render_mode must be"),
        ({"render_mode": "rgb_array", "camera_name": "nope"}, "camera_name must be one of"),
        ({"obs_mode": "pixels", "width": 3}, "width must be"),
    ],
)
def test_bad_kwargs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VLAProTaskEnv("reach", **kwargs)


def test_bad_reset_option():
    env = gym.make("VLAPro/reach-v0")
    with pytest.raises(ValueError, match="accepts options"):
        env.reset(options={"task": "push"})


@pytest.mark.parametrize("mode", ["pixels", "state+pixels"])
def test_pixel_observations(mode):
    env = gym.make("VLAPro/reach-v0", obs_mode=mode, width=96, height=64)
    obs, _ = env.reset(seed=0)
    frame = obs if mode == "pixels" else obs["pixels"]
    assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8 and frame.std() > 5
    assert env.observation_space.contains(obs)
    obs2, *_ = env.step(np.array([1.0, 0, 0, 0]))
    frame2 = obs2 if mode == "pixels" else obs2["pixels"]
    assert not np.array_equal(frame, frame2)  # the arm moved
    env.close()


def test_render_rgb_array_default_size():
    env = gym.make("VLAPro/reach-v0", render_mode="rgb_array")
    env.reset(seed=0)
    assert env.render().shape == (224, 224, 3)
    env.close()


def test_upside_down_cameras_match_camera_poses():
    """A camera whose pose maps world-up to image-down is rotated 180 degrees, no other."""
    env = gym.make("VLAPro/pick-place-v0")
    env.reset(seed=0)
    data = env.unwrapped.unwrapped_metaworld.data
    for cam in CAMERAS:
        up_in_cam = data.camera(cam).xmat.reshape(3, 3).T @ np.array([0.0, 0.0, 1.0])
        assert (up_in_cam[1] < 0) == (cam in UPSIDE_DOWN), cam


def test_rotation_is_not_a_mirror():
    env = gym.make("VLAPro/pick-place-v0")
    env.reset(seed=0)
    mw = env.unwrapped.unwrapped_metaworld
    ours = FastRenderer(mw.model, width=64, height=48, camera_name="corner2")  # sets offsamples=0
    raw = mujoco.Renderer(mw.model, 48, 64)
    try:
        raw.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        raw.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        raw.update_scene(mw.data, camera="corner2")
        expected = np.rot90(raw.render(), 2)
        assert np.array_equal(ours.render(mw.data), expected)
        assert not np.array_equal(expected, expected[::-1])  # a mirror would differ
    finally:
        raw.close()
        ours.close()


def test_family_env_draws_and_picks_tasks():
    env = gym.make("VLAPro/press-unseen-v0")
    tasks = vlapro_envs.list_families()["press"]["unseen"]
    drawn = [env.reset(seed=s)[1]["task"] for s in range(12)]
    assert set(drawn) <= set(tasks) and len(set(drawn)) > 1
    assert [env.reset(seed=s)[1]["task"] for s in range(12)] == drawn  # seeded draw
    _, info = env.reset(seed=0, options={"task": tasks[0]})
    assert info["task"] == tasks[0]
    with pytest.raises(ValueError, match="choose one of"):
        env.reset(options={"task": "pick-place"})
    with pytest.raises(ValueError, match="unknown family"):
        gym.make("VLAPro/press-unseen-v0").unwrapped.__class__("nope", "seen")


def test_registered_without_import_in_fresh_interpreter():
    """Installed (not editable), `gym.make("VLAPro/...")` works without importing vlapro_envs."""
    code = "import gymnasium as gym, sys; gym.make('VLAPro/reach-v0'); print('vlapro_envs' in sys.modules)"
    site = [p for p in sys.path if p.endswith("site-packages")]
    pth = [os.path.join(p, "vlapro_envs_autoregister.pth") for p in site]
    if not any(os.path.exists(p) for p in pth):
        pytest.skip("package installed in editable mode: the .pth hook ships only in the wheel")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("True")
    light = subprocess.run([sys.executable, "-c", "import sys; print('gymnasium' in sys.modules)"],
                           capture_output=True, text=True, timeout=60)
    assert light.stdout.strip() == "False"  # the hook imports nothing at start-up
