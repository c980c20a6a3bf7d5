"""The bimanual family with what exists: Minari demonstrations, ProceduralMemoryWrapper and
PhasePriorWrapper on the Gymnasium view, SuperSuit -> SB3 PPO with one shared policy."""

from __future__ import annotations

import hashlib
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import vlapro_envs  # noqa: F401
from vlapro_envs.bimanual import get_bimanual_task, parallel_env, task_view

torch.set_num_threads(1)
TASK = "bimanual-dual-place"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from vlapro_envs.experiments.demos import load_demos, record_demos

    root = tmp_path_factory.mktemp("bimanual_demos")
    summary = record_demos(f"VLAPro/{TASK}-v0", n_episodes=2, root=root, progress=False)
    return summary, load_demos(TASK, root=root)


def test_demos_record_to_minari(demos):
    from minari.dataset.minari_dataset import MinariDataset

    summary, episodes = demos
    assert summary.episodes == 2 and summary.successes == 2

    ds = MinariDataset(summary.path / "data")
    assert ds.total_episodes == 2 and ds.spec.env_spec.id == f"VLAPro/{TASK}-v0"
    ep = episodes[0]
    assert ep.actions.shape[1] == 8 and ep.observations.shape[1] == 86 and ep.success
    spec = task_view(TASK)  # the primary arm's D_i, decoded per step
    assert ep.procedural_states[0] == spec.procedural_states[0].to_dict()
    assert ep.procedural_states[-1] == spec.procedural_states[-1].to_dict()


def _tiny_policy(seed):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(86, 16), nn.Tanh(), nn.Linear(16, 8))


def test_procedural_memory_wrapper_on_the_gym_view(tmp_path):
    from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, make_lora, save_adapter
    from vlapro_envs.policies.oracle_extractor import OracleExtractor
    from vlapro_envs.wrappers import ProceduralMemoryWrapper

    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    for i, name in enumerate(("bimanual-handover", "bimanual-lift", "bimanual-dual-place")):
        torch.manual_seed(10 + i)
        adapter = save_adapter(make_lora(_tiny_policy(0), r=2, alpha=4, init_lora_weights=False), tmp_path / name)
        bank.add(name, task_view(name).procedural_states, adapter)
    policy = _tiny_policy(0)
    env = ProceduralMemoryWrapper(gym.make("VLAPro/bimanual-stack-v0", max_episode_steps=6), bank, OracleExtractor(),
                                  policy, k=1, chunk_len=3)
    obs, info = env.reset(seed=0)
    # stack's primary arm starts by picking a block: the dual-place memory (pick, cuboid, ...) is retrieved
    assert info["memory"]["tasks"] == ["bimanual-dual-place"] and info["memory"]["query_state"] == info["procedural_state"]
    retrieved = [info["memory"]["retrieved_this_step"]]
    for _ in range(6):
        obs, _, _, truncated, info = env.step(np.zeros(8, dtype=np.float32))
        retrieved.append(info["memory"]["retrieved_this_step"])
    assert retrieved == [True, False, False, True, False, False, False] and truncated
    env.close()


def _hash_vec(text: str) -> np.ndarray:
    return np.random.default_rng(int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)).normal(size=16)


def test_phase_prior_wrapper_on_the_gym_view(demos):
    from vlapro_envs.memory.embedders import FunctionEmbedder
    from vlapro_envs.memory.prototypes import PrototypeConfig
    from vlapro_envs.policies.base import InstructionEncoder
    from vlapro_envs.policies.behavior_data import BehaviorSequences
    from vlapro_envs.policies.behavior_vla import BehaviorVLA, build_prototype_bank
    from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
    from vlapro_envs.policies.stage2 import train_stage2
    from vlapro_envs.policies.stage1 import Stage1Config, train_stage1
    from vlapro_envs.policies.vbe import VBEConfig
    from vlapro_envs.wrappers import PhasePriorWrapper

    embed = InstructionEncoder(FunctionEmbedder(lambda texts: [_hash_vec(t) for t in texts], id="test-hash-16"))
    data = BehaviorSequences(demos[1], frame_skip=4)
    s1 = train_stage1(data, embed, Stage1Config(vbe=VBEConfig(obs_dim=86, action_dim=8, d_model=16, n_layers=1, n_heads=2), steps=3,
                                                batch_size=2, instruction_dim=16, progress=False))
    bank = build_prototype_bank(s1, data, embed, PrototypeConfig(K=2, kappa=0.1))
    model = BehaviorVLA(BehaviorVLAConfig(use_vbe=True, use_pbd=True, K=2, steps=3, batch_size=16, flow_hidden=16,
                                          pbd_hidden=16, progress=False),
                        obs_dim=data.obs_dim, action_dim=data.action_dim, instruction_dim=16, pooled=data.pooled,
                        stage1=s1, bank=bank)
    train_stage2(model, data, embed)
    env = PhasePriorWrapper(gym.make(f"VLAPro/{TASK}-v0", max_episode_steps=5), model, embed, residual=True, flat=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from gymnasium.utils.env_checker import check_env

        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and obs.shape[0] > 86
    for _ in range(5):
        obs, _, _, truncated, info = env.step(np.zeros(8, dtype=np.float32))
        assert np.isfinite(obs).all() and info["procedural_state"]["action"] in ("pick", "place")
    assert truncated
    env.close()


def test_supersuit_sb3_ppo_trains_one_shared_policy():
    import supersuit as ss
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    vec = ss.pettingzoo_env_to_vec_env_v1(parallel_env("bimanual-lift", max_cycles=32))
    vec = ss.concat_vec_envs_v1(vec, 1, num_cpus=0, base_class="stable_baselines3")
    assert vec.num_envs == 2  # one shared policy acts for both arms
    set_random_seed(0)  # SB3's own seed= calls VecEnv.seed, which SuperSuit's vector env lacks
    model = PPO("MlpPolicy", vec, n_steps=32, batch_size=32, n_epochs=2, device="cpu", verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(128)
    assert model.num_timesteps >= 128
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))
    assert np.isfinite(model.logger.name_to_value["train/loss"])
    actions, _ = model.predict(vec.reset())
    assert actions.shape == (2, 4)
    vec.close()


def test_every_task_has_a_primary_arm_view():
    for name in ("bimanual-handover", "bimanual-stack"):
        t = get_bimanual_task(name)
        assert task_view(name).procedural_states == t.arms[t.primary].procedural_states
