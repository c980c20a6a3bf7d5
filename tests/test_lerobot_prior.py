"""BehaviorVLA's phase prior as a LeRobot policy's input (lerobot_bridge.prior): export, observation, engine.

No LeRobot here: the export's frames (episode_frames), the observation wrapper and the engine's
adapter are plain code; the LeRobotDataset writing itself runs in tools/lerobot_lane.sh.
"""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import vlapro_envs  # noqa: F401  (registers the VLAPro ids)
from vlapro_envs.experiments.demos import load_demos, record_demos
from vlapro_envs.experiments.lerobot_bridge import LeRobotObservation, observation_features
from vlapro_envs.experiments.lerobot_bridge.dataset import (LeRobotExportError, code_tables, dataset_features,
                                                            episode_frames)
from vlapro_envs.experiments.lerobot_bridge.prior import (PRIOR_CACHE_KEY, PhasePriorError, check_prior_model,
                                                          episode_prior, load_prior_model, prior_dim, prior_names)
from vlapro_envs.policies.behavior_vla import save_behavior_vla
from vlapro_envs.policies.online_prior import OnlinePrior
from vlapro_envs.wrappers import PhasePriorWrapper

from behavior_support import hash_encoder, tiny_prior_models

DIM = 16
EMBED = hash_encoder(DIM)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    torch.manual_seed(0)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("demos")
    episodes = []
    for task in ("reach", "push"):
        record_demos(task, n_episodes=2, root=root, progress=False)
        episodes += load_demos(task, root=root)
    model, no_pbd = tiny_prior_models(episodes, EMBED, DIM)
    folder = save_behavior_vla(model, tmp_path_factory.mktemp("prior") / "model")
    torch.set_num_threads(n)
    return SimpleNamespace(model=model, folder=folder, no_pbd=no_pbd, episodes=episodes, root=root)


def _reference_prior(model, episode) -> np.ndarray:
    """BehaviorVLA's online schedule (sec. 3.3.1) from the recording alone, no env: the prototype retrieved from
    (O_0, L); a phase step (eq. 7) on (O_t, a_{t-1}) every `replan` steps; step t reads entry t mod replan."""
    online = OnlinePrior(model, EMBED)
    obs = np.asarray(episode.observations, dtype=np.float32)
    online.begin(obs[:1], [episode.instruction], [episode.task])
    rows, mean = [], None
    for t in range(len(episode.actions)):
        if t % model.replan == 0:
            a_prev = None if t == 0 else np.clip(np.asarray(episode.actions[t - 1], np.float64), -1, 1).astype(np.float32)[None]
            z, prior = online.observe(obs[t:t + 1], a_prev, None)
            z, mean, scale = z[0].numpy(), prior.mean[0].numpy(), prior.scale[0].numpy()
        j = t % model.replan
        rows.append(np.concatenate([z, mean[j], scale[j]]).astype(np.float32))
    return np.stack(rows)


def test_episode_prior_is_the_papers_online_schedule_over_the_recording(setup):
    for ep in setup.episodes[::2]:
        got = episode_prior(setup.model, ep, EMBED)
        assert got.shape == (len(ep.actions), prior_dim(setup.model))
        np.testing.assert_allclose(got, _reference_prior(setup.model, ep), rtol=1e-5, atol=1e-6)
        assert np.all(got[:, -setup.model.action_dim:] > 0)  # the prior's scale


def test_a_replay_that_leaves_the_recording_is_refused(setup):
    ep = setup.episodes[0]
    bad = SimpleNamespace(**{**vars(ep), "actions": np.asarray(ep.actions)[::-1].copy()})
    with pytest.raises(PhasePriorError, match="leaves the recording at step"):
        episode_prior(setup.model, bad, EMBED)
    other = SimpleNamespace(**{**vars(ep), "instruction": "something else entirely"})
    with pytest.raises(PhasePriorError, match="replays with instruction"):
        episode_prior(setup.model, other, EMBED)


def test_export_frames_carry_agent_pos_then_the_prior_as_the_features_name_them(setup):
    ep = setup.episodes[1]
    prior = episode_prior(setup.model, ep, EMBED)
    names = prior_names(setup.model)
    feats = dataset_features(None, state="full", prior_names=names)
    assert feats["observation.state"]["shape"] == (4 + prior_dim(setup.model),) and feats["observation.state"]["names"] == names
    frames = list(episode_frames(ep, code_tables([ep]), "full", prior))
    assert len(frames) == len(ep.actions)
    for t in (0, 5, len(frames) - 1):
        st = frames[t]["observation.state"]
        assert st.shape == (len(names),) and st.dtype == np.float32
        np.testing.assert_array_equal(st[:4], np.asarray(ep.observations)[t, :4].astype(np.float32))
        np.testing.assert_array_equal(st[4:], prior[t])
    with pytest.raises(LeRobotExportError, match="one row per action"):
        list(episode_frames(ep, code_tables([ep]), "full", prior[:-1]))
    with pytest.raises(LeRobotExportError, match="observation.state to carry"):
        dataset_features((32, 32, 3), state="none", prior_names=names)


def test_observation_appends_the_wrappers_prior_to_agent_pos(setup):
    env = LeRobotObservation(PhasePriorWrapper(gym.make("VLAPro/push-v0"), setup.model, EMBED),
                             "environment_state_agent_pos")
    inner = env.env
    obs, _ = env.reset(seed=4)
    p = prior_dim(setup.model)
    assert env.observation_space["agent_pos"].shape == (4 + p,) and env.observation_space.contains(obs)
    for _ in range(6):
        mu, sigma = inner.prior_action
        np.testing.assert_array_equal(obs["agent_pos"][4:], np.concatenate([inner._z_phase, mu, sigma]).astype(np.float64))
        np.testing.assert_array_equal(obs["agent_pos"][:4], obs["environment_state"][:4])
        obs, *_ = env.step(env.action_space.sample())
    f, _ = observation_features("environment_state_agent_pos", (), 0, 0, prior_dim=p)
    assert f["agent_pos"] == ("STATE", (4 + p,))
    env.close()
    with pytest.raises(Exception, match="no agent_pos to carry"):
        observation_features("pixels", ("corner2",), 32, 32, prior_dim=p)


class PriorStandIn:
    """LeRobot's policy interface, reading a (4 + prior)-float observation.state; logs what it was fed."""

    def __init__(self, width):
        self.config = SimpleNamespace(n_action_steps=1, input_features={"observation.state": {"shape": (width,)},
                                                                        "observation.environment_state": {"shape": (39,)}})
        self.fed, self.resets = [], 0
        torch.manual_seed(1)
        self.head = torch.nn.Linear(width, 4)

    def reset(self):
        self.resets += 1

    def eval(self):
        return self

    def select_action(self, batch):
        self.fed.append(batch["observation.state"].clone())
        return torch.tanh(self.head(batch["observation.state"]))


def test_engine_runs_a_lerobot_policy_on_the_prior_as_a_hand_run_under_the_wrapper_does(setup):
    from vlapro_envs.experiments.engine import Job, Method, run_job
    from vlapro_envs.experiments.lerobot_bridge.policy import POLICY_CACHE_KEY

    policy = PriorStandIn(4 + prior_dim(setup.model))
    cache = {(POLICY_CACHE_KEY, "standin"): (policy, None, None),
             (PRIOR_CACHE_KEY, str(setup.folder)): (setup.model, EMBED)}
    job = Job(Method("lerobot", params=(("phase_prior", str(setup.folder)),)), "push", (0, 1), run="standin", max_steps=9)
    recs = run_job(job, cache)
    assert [r.steps for r in recs] == [9, 9]
    assert recs[0].extra["phase_prior"]["dim"] == prior_dim(setup.model)
    assert "privileged" in recs[0].extra["phase_prior"]["observes"]
    # the same episodes by hand, one env each under the wrapper: the policy is fed the same state
    fed = torch.stack(policy.fed)  # (steps, 2, width)
    for row, seed in enumerate((0, 1)):
        env = PhasePriorWrapper(gym.make("VLAPro/push-v0", max_episode_steps=9), setup.model, EMBED)
        obs, _ = env.reset(seed=seed)
        for t in range(9):
            want = np.concatenate([obs["observation"][:4], obs["z_phase"], obs["prior_mean"], obs["prior_scale"]])
            np.testing.assert_allclose(fed[t, row].numpy(), want.astype(np.float32), rtol=1e-6, atol=1e-6)
            with torch.inference_mode():
                a = torch.tanh(policy.head(torch.as_tensor(want, dtype=torch.float32)[None]))[0].numpy()
            obs, *_ = env.step(np.clip(a.astype(np.float64), -1, 1))
        env.close()


def test_the_adapter_refuses_a_prior_the_policy_was_not_trained_on(setup):
    from vlapro_envs.experiments.engine import Job, Method, run_job
    from vlapro_envs.experiments.lerobot_bridge.policy import POLICY_CACHE_KEY

    p = prior_dim(setup.model)
    key = (PRIOR_CACHE_KEY, str(setup.folder))
    wide = {(POLICY_CACHE_KEY, "wide"): (PriorStandIn(4 + p), None, None), key: (setup.model, EMBED)}
    with pytest.raises(PhasePriorError, match="is needed"):  # trained with a prior, run without
        run_job(Job(Method("lerobot"), "push", (0,), run="wide", max_steps=3), wide)
    narrow = {(POLICY_CACHE_KEY, "narrow"): (PriorStandIn(4 + p - 1), None, None), key: (setup.model, EMBED)}
    with pytest.raises(PhasePriorError, match=f"reads {4 + p - 1}"):
        run_job(Job(Method("lerobot", params=(("phase_prior", str(setup.folder)),)), "push", (0,), run="narrow",
                    max_steps=3), narrow)


def test_models_that_serve_no_state_prior_are_refused_with_the_reason(setup, tmp_path):
    with pytest.raises(PhasePriorError, match="has no PBD"):
        check_prior_model(setup.no_pbd)
    with pytest.raises(PhasePriorError, match="BehaviorVLA checkpoint folder"):
        load_prior_model(tmp_path)
    assert prior_dim(load_prior_model(setup.folder)) == prior_dim(setup.model)
