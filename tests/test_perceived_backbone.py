"""PerceivedStateWrapper on the perception backbone: the env's RGB-D sensor, the slots it fills, and no leak of hidden state."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import vlapro_envs  # noqa: E402,F401
from vlapro_envs.policies.frame_shards import depth_to_mm  # noqa: E402
from vlapro_envs.rendering import camera_geometry, crop_frame  # noqa: E402
from vlapro_envs.wrappers import PerceivedStateWrapper  # noqa: E402
from vlapro_envs.wrappers.errors import SpaceMismatchError, WrapperArgumentError  # noqa: E402

from perception_support import ENV  # noqa: E402
from perception_support import tiny_backbone as _backbone  # noqa: E402


def test_render_rgbd_is_the_observation_camera_with_metric_depth():
    env = gym.make(ENV, obs_mode="pixels", width=64, height=64)
    frame, _ = env.reset(seed=3)
    rgb, depth = env.unwrapped.render_rgbd()
    np.testing.assert_array_equal(rgb, frame)  # the same camera and draw as the observation
    mw = env.unwrapped.unwrapped_metaworld
    g = camera_geometry(mw.model, mw.data, "corner2", 64)
    u, v, z = g.project(mw.data.body("hand").xpos)[0]
    near = depth[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2]
    assert abs(float(near.min()) - z) < 0.15  # the gripper's surface, within its size of the hand's point
    big, big_depth = env.unwrapped.render_rgbd(96, 96)
    assert big.shape == (96, 96, 3) and big_depth.shape == (96, 96) and big_depth.dtype == np.float32
    env.close()
    with pytest.raises(Exception, match="reset"):
        gym.make(ENV).unwrapped.render_rgbd()


def test_visual_randomisation_reaches_the_rgbd_sensor_episode_by_episode():
    frames = {}
    for visual in (None, "randomized"):
        env = gym.make(ENV, visual=visual)
        env.reset(seed=5)
        frames[visual] = env.unwrapped.render_rgbd(64, 64)
        env.close()
    assert np.abs(frames[None][0].astype(int) - frames["randomized"][0].astype(int)).mean() > 5
    used = gym.make(ENV, visual="randomized")  # its sensor made in episode 5, then textures redrawn for episode 6
    used.reset(seed=5)
    used.unwrapped.render_rgbd(64, 64)
    used.reset(seed=6)
    fresh = gym.make(ENV, visual="randomized")
    fresh.reset(seed=6)
    np.testing.assert_array_equal(used.unwrapped.render_rgbd(64, 64)[0], fresh.unwrapped.render_rgbd(64, 64)[0])
    used.close()
    fresh.close()


def test_the_object_and_goal_slots_hold_the_backbone_reading_of_the_sensor():
    model = _backbone()
    env = PerceivedStateWrapper(gym.make(ENV), model)
    assert env.slots == [4, 5, 6, 36, 37, 38] and env.previous == [22, 23, 24]
    obs, info = env.reset(seed=1)
    rgb, depth = env.unwrapped.render_rgbd(64, 64)
    crop = model.config.geometry.crop
    pred = model.predict(crop_frame(rgb, crop)[None], crop_frame(depth_to_mm(depth), crop)[None])
    np.testing.assert_allclose(obs[4:7], pred["obj"][0], atol=1e-6)
    np.testing.assert_allclose(obs[36:39], pred["goal"][0], atol=1e-6)
    np.testing.assert_allclose(obs[22:25], obs[4:7])  # at reset the previous frame is the current one
    true = info["perceived_state"]["true"]
    raw = env.unwrapped.unwrapped_metaworld._get_obs()
    np.testing.assert_allclose(true, raw[[4, 5, 6, 36, 37, 38]], atol=1e-6)
    np.testing.assert_allclose(obs[0:4], raw[0:4], atol=1e-6)  # proprioception is the env's
    first = obs[4:7].copy()
    obs, *_ = env.step(np.array([0.5, 0.0, 0.0, 0.0], np.float32))
    np.testing.assert_allclose(obs[22:25], first)  # the previous step's reading
    env.close()


def test_the_perceived_state_ignores_the_hidden_simulator_state(monkeypatch):
    """Same frame, same proprioception, the object moved in the simulator alone: the same perceived state."""
    model = _backbone()
    env = PerceivedStateWrapper(gym.make(ENV), model)
    env.reset(seed=2)
    frame = env.unwrapped.render_rgbd(64, 64)
    monkeypatch.setattr(env.unwrapped, "render_rgbd", lambda *a, **k: frame)
    mw = env.unwrapped.unwrapped_metaworld
    a, _ = env.reset(seed=2)
    qpos = mw.data.qpos.copy()
    qpos[9:12] += np.array([0.08, -0.05, 0.0])  # the object's free joint: moved in the simulator only
    mw.set_state(qpos, mw.data.qvel.copy())
    mujoco.mj_forward(mw.model, mw.data)
    b = env.observation(mw._get_obs())
    assert np.abs(mw._get_obs()[4:7] - a[4:7]).max() > 0.04  # the true object did move
    np.testing.assert_array_equal(b[[4, 5, 6, 36, 37, 38]], a[[4, 5, 6, 36, 37, 38]])
    env.close()


def test_bad_envs_and_slots_are_refused():
    model = _backbone()
    with pytest.raises(WrapperArgumentError, match="slots"):
        PerceivedStateWrapper(gym.make(ENV), model, slots=(7,))
    with pytest.raises(WrapperArgumentError, match="render_rgbd"):
        PerceivedStateWrapper(gym.make("CartPole-v1"), model)
    with pytest.raises(SpaceMismatchError, match="state"):
        PerceivedStateWrapper(gym.make(ENV, obs_mode="pixels"), model)
    part = PerceivedStateWrapper(gym.make(ENV), model, slots=(36, 37, 38))
    obs, info = part.reset(seed=0)
    raw = part.unwrapped.unwrapped_metaworld._get_obs()
    np.testing.assert_allclose(obs[4:7], raw[4:7], atol=1e-6)  # the object left to the simulator
    part.close()


def test_the_shipped_backbone_is_the_default_and_its_card_is_rendered_from_its_results():
    import json
    from importlib.resources import files

    from vlapro_envs.experiments.perception_card import RESULTS_FILE, perception_card
    from vlapro_envs.policies.perception import DEFAULT_PERCEPTION, default_perception

    model = default_perception()
    folder = files("vlapro_envs").joinpath(DEFAULT_PERCEPTION)
    result = json.loads(folder.joinpath(RESULTS_FILE).read_text())
    assert folder.joinpath("CARD.md").read_text() == perception_card(model, result, result["frames_config"])
    assert model.config.readout == "camera" and model.frame_shape == (96, 96)
    assert result["config"] == model.config.to_dict()


def test_the_default_wrapper_reads_the_object_within_centimetres_on_clean_scenes():
    """Against the simulator (the independent reference): the shipped backbone's object on pick-place resets."""
    env = PerceivedStateWrapper(gym.make(ENV))
    errors = []
    for seed in range(6):
        _, info = env.reset(seed=seed)
        read, true = info["perceived_state"]["read"], info["perceived_state"]["true"]
        errors.append(float(np.linalg.norm(read[:3] - true[:3])))
    env.close()
    assert np.median(errors) < 0.03, errors  # metres; the card reports ~1.4 cm on held-out block tasks


def test_an_engine_job_with_the_perception_option_runs_on_perceived_state(tmp_path):
    """`vlapro eval --perception PATH`: the option reaches every table-1 job and wraps its env in the backbone."""
    from vlapro_envs.experiments.eval_config import EvalConfig
    from vlapro_envs.experiments.evaluation import table1_jobs
    from vlapro_envs.experiments.methods import perceived_state_wrap
    from vlapro_envs.policies.perception import save_perception

    model = _backbone(seed=3)
    save_perception(model, tmp_path / "p")
    config = EvalConfig(quick=True, perception=str(tmp_path / "p"), visual="randomized", trials=2)
    assert config.name == "vlapro_table1_perceived_randomized"  # never the state report's name
    assert "perceived" in config.to_dict()["observations"] and config.to_dict()["visual"] == "randomized"
    jobs = table1_jobs(config, [(0, tmp_path)])
    assert jobs and all(j.option("perception") == str(tmp_path / "p") and dict(j.env_kwargs) == {"visual": "randomized"}
                        for j in jobs if j.method.kind != "source_expert")
    cache: dict = {}
    wrap = perceived_state_wrap(jobs[0], cache)
    env = wrap(gym.make(ENV))
    obs, info = env.reset(seed=4)
    np.testing.assert_allclose(obs[4:7], info["perceived_state"]["read"][:3])
    assert np.abs(obs[4:7] - info["perceived_state"]["true"][:3]).max() > 1e-4  # an untrained backbone: not the simulator's
    env.close()
    assert perceived_state_wrap(jobs[0].__class__(jobs[0].method, jobs[0].task, (0,)), cache) is None
    with pytest.raises(Exception, match="visual"):
        EvalConfig(quick=True, visual="sparkly")
