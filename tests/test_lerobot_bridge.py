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
from vlapro_envs.experiments.lerobot_bridge.dataset import (LeRobotExportError, code_tables, dataset_features,
                                                            episode_frames, export_obs_type)
from vlapro_envs.experiments.lerobot_bridge.observations import PolicyFeaturesError, policy_observation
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


@pytest.mark.parametrize("pixels, state", [(True, None), (True, "none"), (False, None)])
def test_episode_frames_follow_lerobot_alignment_and_the_feature_spec(pixels, state):
    ep = fake_episode(pixels=pixels)
    tables = code_tables([ep])
    feats = dataset_features((8, 8, 3) if pixels else None, state=state)
    frames = list(episode_frames(ep, tables, state))
    assert len(frames) == len(ep.actions)
    for t, f in enumerate(frames):
        assert set(f) == set(feats) | {"task"} and f["task"] == "push the puck"
        for k, spec in feats.items():  # what LeRobotDataset.add_frame validates
            assert tuple(np.shape(f[k])) == tuple(spec["shape"]), k
        np.testing.assert_array_equal(f["action"], ep.actions[t])
        if state != "none":
            np.testing.assert_allclose(f["observation.state"], ep.observations["state"][t, :4] if pixels else ep.observations[t, :4],
                                       rtol=1e-6)
        if not pixels:
            np.testing.assert_allclose(f["observation.environment_state"], ep.observations[t], rtol=1e-6)
        assert f["stage"][0] == ep.stages[t] and f["next.done"][0] == (t == len(frames) - 1)
        assert f["next.success"][0] == ep.successes[t + 1]
        assert {fld: tables[fld][int(f[f"procedural_state.{fld}"][0])] for fld in FIELDS} == ep.procedural_states[t]
    if pixels:
        np.testing.assert_array_equal(frames[2]["observation.image"], ep.observations["pixels"][2])


# -- the export's features are the engine observation's, and nothing privileged with frames ------------

def _policy_features(dataset_feats):
    """A policy config's input_features as lerobot-train makes them from a dataset: images channel-first."""
    out = {}
    for k, spec in dataset_feats.items():
        if k.startswith("observation."):
            shape = tuple(spec["shape"])
            out[k] = (shape[2], shape[0], shape[1]) if spec["dtype"] in ("image", "video") else shape
    return out


@pytest.mark.parametrize("pixels, state, obs_type", [(True, None, "pixels_agent_pos"), (True, "agent_pos", "pixels_agent_pos"),
                                                     (True, "none", "pixels"), (False, None, "environment_state_agent_pos"),
                                                     (False, "full", "environment_state_agent_pos")])
def test_every_export_is_exactly_what_one_engine_observation_feeds(pixels, state, obs_type):
    feats = dataset_features((24, 32, 3) if pixels else None, state=state)
    assert export_obs_type(state, pixels)[1] == obs_type
    _, fmap = observation_features(obs_type, ("corner2",) if pixels else (), 24, 32)
    assert set(fmap.values()) - {"action"} == {k for k in feats if k.startswith("observation.")}
    view = policy_observation(_policy_features(feats))
    assert view.obs_type == obs_type and (view.height, view.width) == ((24, 32) if pixels else (None, None))
    # and the env of that obs_type gives every key the policy reads
    mode = {"obs_mode": "state+pixels", "width": 32, "height": 24} if pixels else {}
    env = LeRobotObservation(gym.make("VLAPro/reach-v0", **mode), obs_type)
    obs, _ = env.reset(seed=0)
    env.close()
    assert {fmap[k] for k in obs} == set(fmap.values()) - {"action"}


def test_pixel_exports_leave_the_full_state_out_by_default_and_refuse_it():
    assert "observation.environment_state" not in dataset_features((8, 8, 3))
    assert "observation.environment_state" in dataset_features(None)
    with pytest.raises(LeRobotExportError, match="cannot read at inference"):
        dataset_features((8, 8, 3), state="full")
    with pytest.raises(LeRobotExportError, match="nothing to see"):
        export_obs_type("agent_pos", False)
    with pytest.raises(LeRobotExportError, match="must be one of"):
        export_obs_type("ful", True)


def test_a_policy_trained_on_frames_and_the_full_state_is_refused_with_the_fix():
    feats = {"observation.image": (3, 64, 64), "observation.state": (4,), "observation.environment_state": (39,)}
    with pytest.raises(PolicyFeaturesError, match="--state agent_pos") as info:
        policy_observation(feats)
    assert isinstance(info.value, ValueError)
    with pytest.raises(PolicyFeaturesError, match="observation.velocity"):
        policy_observation({"observation.image": (3, 8, 8), "observation.velocity": (3,)})
    cams = policy_observation({"observation.images.corner2": (3, 16, 16), "observation.images.topview": (3, 16, 16)})
    assert cams.obs_type == "pixels" and cams.cameras == ("corner2", "topview")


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


class ChunkStandIn(StandInPolicy):
    """A chunking policy (ACT's predict_action_chunk) whose output shows the fused set active when it ran."""

    offset = 0.0

    def predict_action_chunk(self, batch):
        import torch

        self.calls.append({"rows": int(batch["observation.state"].shape[0]), "offset": self.offset,
                           "task": list(batch["task"])})
        x = batch["observation.state"]
        return torch.stack([x * 0 + self.offset + 0.01 * j for j in range(self.config.n_action_steps + 1)], 1)


class OffsetHandle:
    """A FusedLoRAHandle stand-in: activate(w) shifts the policy's output by sum(w[t] * code(t))."""

    codes = {"reach": 0.1, "push": 0.5}

    def __init__(self, policy):
        self.policy, self.log = policy, []

    def activate(self, weights):
        self.log.append(dict(weights))
        self.policy.offset = sum(a * self.codes[t] for t, a in weights.items())

    def deactivate(self):
        self.policy.offset = 0.0


def test_memory_runs_each_group_of_rows_under_its_own_fused_set_once_per_chunk():
    from vlapro_envs.experiments.lerobot_bridge.policy import LeRobotController

    policy = ChunkStandIn(n_action_steps=2)
    handle = OffsetHandle(policy)
    c = LeRobotController(policy, handle=handle)
    obs = {"agent_pos": np.zeros((4, 4))}
    mem = lambda tasks, w: {"memory": {"tasks": tasks, "weights": w}}  # noqa: E731
    infos = [{"instruction": "a", **mem(["reach", "push"], [0.5, 0.5])}, {"instruction": "b", **mem(["push"], [1.0])},
             {"instruction": "c", **mem(["push", "reach"], [0.5, 0.5])}, {"instruction": "d", **mem(["push"], [1.0])}]
    active = np.array([True, True, True, False])
    c.reset(obs, infos)
    acts = [c.act(obs, infos, active) for _ in range(4)]
    # two groups (rows 0+2 share {reach: .5, push: .5}; row 1 {push: 1}); the finished row 3 is not run
    assert handle.log == [{"push": 0.5, "reach": 0.5}, {"push": 1.0}] * 2
    assert [k["rows"] for k in policy.calls] == [2, 1, 2, 1] and policy.calls[0]["task"] == ["a", "c"]
    for t, a in enumerate(acts):
        np.testing.assert_allclose(a[:, 0], [0.3 + 0.01 * (t % 2), 0.5 + 0.01 * (t % 2), 0.3 + 0.01 * (t % 2), 0.0])
    assert policy.offset == 0.0 and c.forwards == 4  # the base is restored after every chunk
    assert c.extra(1, infos[1]) == {"retrievals": [[0, ["push"]], [2, ["push"]]]}


def test_memory_refuses_policies_that_keep_their_own_observation_history():
    from vlapro_envs.experiments.lerobot_bridge.policy import LeRobotController, check_chunk_policy

    policy = ChunkStandIn(n_action_steps=4)
    assert check_chunk_policy(policy) == 4
    policy.config.n_obs_steps = 2  # Diffusion
    with pytest.raises(ConfigError, match="n_obs_steps=2"):
        LeRobotController(policy, handle=OffsetHandle(policy))
    with pytest.raises(ConfigError, match="predict_action_chunk"):
        check_chunk_policy(StandInPolicy())


def test_obs_type_follows_the_policys_features_and_a_wrong_one_is_refused():
    from vlapro_envs.experiments.lerobot_bridge.policy import resolve_observation

    policy = StandInPolicy()
    policy.config.input_features = {"observation.image": (3, 64, 64), "observation.state": (4,)}
    assert resolve_observation(policy).obs_type == "pixels_agent_pos" and resolve_observation(policy).height == 64
    assert resolve_observation(policy, size=32).width == 32
    with pytest.raises(PolicyFeaturesError, match="need 'pixels_agent_pos'"):
        resolve_observation(policy, "environment_state_agent_pos")
    with pytest.raises(ConfigError, match="cannot be 'auto'"):
        resolve_observation(StandInPolicy())


def test_policy_adapter_refuses_what_is_not_a_lerobot_policy():
    from vlapro_envs.experiments.lerobot_bridge.policy import LeRobotController

    with pytest.raises(ConfigError, match="select_action"):
        LeRobotController(object())


def test_bridge_imports_without_lerobot_and_says_so():
    from vlapro_envs.experiments.lerobot_bridge import envconfig

    assert lerobot_available() is (envconfig.VLAProEnvConfig is not None)


def test_bank_states_decode_the_exports_codes_and_lora_skips_what_attention_bypasses():
    import torch

    from vlapro_envs.experiments.lerobot_bridge.bank import decode_states, lora_targets

    ep = fake_episode()
    tables = code_tables([ep])
    frames = list(episode_frames(ep, tables))
    codes = {f"procedural_state.{f}": [fr[f"procedural_state.{f}"] for fr in frames] for f in FIELDS}
    states = decode_states(codes, tables)
    assert states == [ep.procedural_states[0], ep.procedural_states[3]]  # each distinct state once, in order
    with pytest.raises(ConfigError, match="code tables"):
        decode_states(codes, {**tables, "action": ["push"]})

    class Block(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.attn = torch.nn.MultiheadAttention(8, 2)
            self.linear1 = torch.nn.Linear(8, 8)

    assert lora_targets(torch.nn.Sequential(Block(), torch.nn.Linear(8, 2))) == ["0.linear1", "1"]
