"""The LeRobot bridge's plain parts (no LeRobot here): reset options, names, observations, frames, the policy adapter."""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import vlapro_envs
from vlapro_envs.env import PASS_THROUGH_RESET_OPTIONS, check_reset_options
from vlapro_envs.errors import ConfigError
from vlapro_envs.experiments.lerobot_bridge import LeRobotObservation, lerobot_available, observation_features
from vlapro_envs.experiments.lerobot_bridge.dataset import code_tables, dataset_features, episode_frames
from vlapro_envs.experiments.lerobot_bridge.names import TaskSpecError, resolve_task_groups
from vlapro_envs.schema import FIELDS

NEW_ROLLOUT = {"lerobot_new_rollout": True}  # what lerobot-eval passes to every reset


# -- the one rule for reset options ------------------------------------------------------------

@pytest.mark.parametrize("env_id", ["VLAPro/reach-v0", "VLAPro/press-unseen-v0", "VLAPro/bimanual-lift-v0"])
def test_lerobot_reset_option_is_accepted_and_changes_nothing(env_id):
    if env_id.startswith("VLAPro/bimanual") and env_id not in gym.registry:
        env_id = next(i for i in gym.registry if i.startswith("VLAPro/bimanual-") and "seen" not in i)
    env = gym.make(env_id)
    a, ia = env.reset(seed=5, options=NEW_ROLLOUT)
    b, ib = env.reset(seed=5)
    env.close()
    assert np.array_equal(a, b) and ia["task"] == ib["task"] and ia["instruction"] == ib["instruction"]


def test_family_takes_task_and_the_pass_through_key_together():
    env = gym.make("VLAPro/press-unseen-v0")
    _, info = env.reset(seed=0, options={"task": "door-lock", **NEW_ROLLOUT})
    env.close()
    assert info["task"] == "door-lock"


@pytest.mark.parametrize("env_id", ["VLAPro/reach-v0", "VLAPro/press-unseen-v0"])
def test_unknown_keys_still_fail_naming_the_pass_through_keys(env_id):
    env = gym.make(env_id)
    with pytest.raises(ConfigError, match="unknown keys.*tsak.*lerobot_new_rollout"):
        env.reset(seed=0, options={"tsak": "reach"})
    env.close()


def test_check_reset_options_drops_only_pass_through_keys():
    assert check_reset_options(None, "x") == {}
    assert check_reset_options({"task": "reach", **NEW_ROLLOUT}, "x") == {"task": "reach"}
    assert "lerobot_new_rollout" in PASS_THROUGH_RESET_OPTIONS
    with pytest.raises(ConfigError, match="must be None or a dict"):
        check_reset_options(["task"], "x")


# -- --env.task names ------------------------------------------------------------------------------

def test_names_resolve_tasks_families_splits_tracks_and_sets():
    fams = vlapro_envs.list_families()
    g = resolve_task_groups("reach, VLAPro/push-v0,press/unseen,VLAPro/pull-unseen-v0,pick-place")
    assert list(g) == ["reach", "push", "press-unseen", "pull-unseen", "pick-place"]
    assert g["press-unseen"] == tuple(fams["press"]["unseen"]) and g["pick-place"] == ("pick-place",)  # the task
    whole = resolve_task_groups("pick_place")["pick_place"]
    assert whole == tuple(fams["pick_place"]["seen"] + fams["pick_place"]["unseen"])
    assert resolve_task_groups("pick-place/unseen") == {"pick_place-unseen": tuple(fams["pick_place"]["unseen"])}
    assert resolve_task_groups("paper/unseen")["paper-unseen"] == tuple(vlapro_envs.tracks.get_track("paper").unseen_tasks)
    assert resolve_task_groups("wide-seen")["wide-seen"] == vlapro_envs.tracks.task_set("wide-seen")


@pytest.mark.parametrize("spec, needle", [("nope", "vlapro tasks"), ("press/bogus", "has splits"), ("reach,reach", "twice"),
                                          ("", "at least one"), (" , ", "at least one"), (3, "at least one")])
def test_bad_names_are_typed_and_say_what_is_allowed(spec, needle):
    with pytest.raises(TaskSpecError, match=needle) as info:
        resolve_task_groups(spec)
    assert isinstance(info.value, ValueError)


# -- observations, info and features in LeRobot's conventions ---------------------------------------

def test_pixels_agent_pos_observation_matches_its_features_and_the_state():
    env = LeRobotObservation(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", width=32, height=24))
    raw = env.unwrapped
    obs, info = env.reset(seed=1, options=NEW_ROLLOUT)
    assert env.observation_space.contains(obs)
    state = raw.unwrapped_metaworld._get_obs()
    np.testing.assert_allclose(obs["agent_pos"], state[:4])
    feats, fmap = observation_features("pixels_agent_pos", ("corner2",), 24, 32)
    assert {k: v[1] for k, v in feats.items() if k != "action"} == {k: v.shape for k, v in obs.items()}
    assert fmap == {"action": "action", "pixels": "observation.image", "agent_pos": "observation.state"}
    assert env.get_wrapper_attr("task_description") == info["instruction"] and env.get_wrapper_attr("task") == "reach"
    obs, _, _, _, info = env.step(np.zeros(4))
    assert info["is_success"] is False and "procedural_state" in info  # the suite's info stays
    env.close()


def test_several_cameras_give_a_dict_of_frames_named_observation_images():
    env = LeRobotObservation(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", width=32, height=32),
                             "pixels", ("corner2", "topview"))
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"pixels"} and set(obs["pixels"]) == {"corner2", "topview"}
    assert not np.array_equal(obs["pixels"]["corner2"], obs["pixels"]["topview"])
    assert env.observation_space.contains(obs)
    env.close()
    _, fmap = observation_features("pixels", ("corner2", "topview"), 32, 32)
    assert fmap["pixels/topview"] == "observation.images.topview"


def test_success_reaches_final_info_of_a_vector_env_as_lerobot_eval_reads_it():
    """terminate_on_success + SAME_STEP autoreset: the success step's info is under final_info['is_success']."""
    from vlapro_envs.experts import make_expert

    def make():
        return LeRobotObservation(gym.make("VLAPro/reach-v0", terminate_on_success=True, max_episode_steps=150),
                                  "environment_state_agent_pos")

    vec = gym.vector.SyncVectorEnv([make], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = vec.reset(seed=[0], options=NEW_ROLLOUT)
    expert = make_expert("reach")
    for _ in range(150):
        obs, _, term, trunc, info = vec.step(expert(obs["environment_state"][0])[None])
        if term[0] or trunc[0]:
            break
    vec.close()
    assert term[0] and info["final_info"]["is_success"][0]


# -- demos as LeRobot frames --------------------------------------------------------------------------

def fake_episode(T=5, pixels=True):
    rng = np.random.default_rng(0)
    state = rng.normal(size=(T + 1, 39))
    subtasks = ["go to the puck", "push it"]
    states = [{"subtask": subtasks[t > 2], "action": "reach" if t <= 2 else "push", "entity_shape": "other",
               "ee_orientation": "vertical", "target_point": "center"} for t in range(T + 1)]
    obs = {"state": state, "pixels": rng.integers(0, 255, (T + 1, 8, 8, 3), dtype=np.uint8)} if pixels else state
    return SimpleNamespace(observations=obs, actions=rng.uniform(-1, 1, (T, 4)).astype(np.float32),
                           rewards=np.arange(T, dtype=float), successes=np.array([False] * T + [True]),
                           stages=np.array([0, 0, 0, 1, 1, 1]), procedural_states=states, instruction="push the puck",
                           task="push", seed=0, success=True)


@pytest.mark.parametrize("pixels", [True, False])
def test_episode_frames_follow_lerobot_alignment_and_the_feature_spec(pixels):
    ep = fake_episode(pixels=pixels)
    tables = code_tables([ep])
    feats = dataset_features((8, 8, 3) if pixels else None)
    frames = list(episode_frames(ep, tables))
    assert len(frames) == len(ep.actions)
    for t, f in enumerate(frames):
        assert set(f) == set(feats) | {"task"} and f["task"] == "push the puck"
        for k, spec in feats.items():  # what LeRobotDataset.add_frame validates
            assert tuple(np.shape(f[k])) == tuple(spec["shape"]), k
        np.testing.assert_array_equal(f["action"], ep.actions[t])
        np.testing.assert_allclose(f["observation.state"], ep.observations["state"][t, :4] if pixels else ep.observations[t, :4],
                                   rtol=1e-6)
        assert f["stage"][0] == ep.stages[t] and f["next.done"][0] == (t == len(frames) - 1)
        assert f["next.success"][0] == ep.successes[t + 1]
        assert {fld: tables[fld][int(f[f"procedural_state.{fld}"][0])] for fld in FIELDS} == ep.procedural_states[t]
    if pixels:
        np.testing.assert_array_equal(frames[2]["observation.image"], ep.observations["pixels"][2])


def test_code_tables_are_one_table_for_every_task():
    a, b = fake_episode(), fake_episode()
    b.procedural_states = [dict(s, subtask="lift it") for s in b.procedural_states]
    assert code_tables([a, b])["subtask"] == ["go to the puck", "lift it", "push it"]


# -- a LeRobot policy under the engine ----------------------------------------------------------------

class StandInPolicy:
    """LeRobot's PreTrainedPolicy interface: select_action pops a per-row action queue refilled every n steps."""

    def __init__(self, n_action_steps=3):
        import torch

        self.config = SimpleNamespace(n_action_steps=n_action_steps)
        self.model = torch.nn.Linear(4, 4)
        self.resets, self.calls, self.queue = 0, [], []

    def reset(self):
        self.resets += 1
        self.queue = []

    def eval(self):
        return self

    def select_action(self, batch):
        import torch

        self.calls.append({k: (tuple(v.shape) if hasattr(v, "shape") else list(v)) for k, v in batch.items()})
        if not self.queue:
            chunk = torch.tanh(self.model(batch["observation.state"]))
            self.queue = [chunk * (1 - 0.1 * j) for j in range(self.config.n_action_steps)]
        return self.queue.pop(0)


def test_lerobot_policy_runs_batched_in_the_engine_with_its_queue_reset_per_job():
    import torch

    from vlapro_envs.experiments.engine import Job, Method, run_job
    from vlapro_envs.experiments.lerobot_bridge.policy import POLICY_CACHE_KEY

    torch.manual_seed(0)
    policy = StandInPolicy()
    cache = {(POLICY_CACHE_KEY, "standin"): (policy, None, None)}
    job = Job(Method("lerobot", params=(("obs_type", "environment_state_agent_pos"),)), "reach", (0, 1, 2),
              run="standin", max_steps=7)
    recs = run_job(job, cache)
    assert [r.steps for r in recs] == [7, 7, 7] and policy.resets == 1
    assert len(policy.calls) == 7 and all(c["observation.state"] == (3, 4) for c in policy.calls)
    assert policy.calls[0]["task"] == [vlapro_envs.get_task("reach").instructions[0]] * 3 or len(policy.calls[0]["task"]) == 3
    # the same episodes by hand: the engine's actions are the policy's, row by row
    envs = [gym.make("VLAPro/reach-v0", max_episode_steps=7) for _ in range(3)]
    obs = np.stack([e.reset(seed=s)[0] for e, s in zip(envs, (0, 1, 2))])
    policy.reset()
    ret = np.zeros(3)
    for _ in range(7):
        with torch.inference_mode():
            a = policy.select_action({"observation.state": torch.as_tensor(obs[:, :4], dtype=torch.float32),
                                      "task": [""] * 3}).numpy().astype(np.float64)
        out = [e.step(np.clip(a[i], -1, 1)) for i, e in enumerate(envs)]
        obs = np.stack([o[0] for o in out])
        ret += [o[1] for o in out]
    np.testing.assert_allclose([r.reward for r in recs], ret)
    recs2 = run_job(job, cache)
    assert policy.resets == 3 and [r.reward for r in recs2] == [r.reward for r in recs]


def test_memory_activates_each_rows_fused_lora_at_chunk_boundaries_only():
    from vlapro_envs.experiments.lerobot_bridge.policy import LeRobotController

    class SpyHandle:
        def __init__(self):
            self.log = []

        def activate_batch(self, weights):
            self.log.append(("batch", weights))

        def deactivate(self):
            self.log.append(("off",))

    policy, handle = StandInPolicy(n_action_steps=2), SpyHandle()
    c = LeRobotController(policy, handle=handle, chunk_len=2)
    obs = {"agent_pos": np.zeros((2, 4))}
    infos = [{"instruction": "a", "memory": {"tasks": ["reach", "push"], "weights": [0.75, 0.25]}},
             {"instruction": "b", "memory": {"tasks": ["push"], "weights": [1.0]}}]
    c.reset(obs, infos)
    for _ in range(4):
        c.act(obs, infos, np.array([True, False]))
    assert handle.log == [("batch", [{"reach": 0.75, "push": 0.25}, {}]), ("off",)] * 2
    assert c.extra(0, infos[0]) == {"retrievals": [[0, ["push", "reach"]], [2, ["push", "reach"]]]}


def test_policy_adapter_refuses_what_is_not_a_lerobot_policy():
    from vlapro_envs.experiments.lerobot_bridge.policy import LeRobotController

    with pytest.raises(ConfigError, match="select_action"):
        LeRobotController(object())


def test_bridge_imports_without_lerobot_and_says_so():
    from vlapro_envs.experiments.lerobot_bridge import envconfig

    assert lerobot_available() is (envconfig.VLAProEnvConfig is not None)
