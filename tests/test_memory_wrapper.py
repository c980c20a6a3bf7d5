"""ProceduralMemoryWrapper (VLA-Pro Algorithm 1, lines 8-15) and InstructionEmbeddingWrapper."""

from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from torch import nn

import vlapro_envs
from vlapro_envs.memory import (
    AdapterShapeError,
    EmptyBankError,
    ExactMatchEmbedder,
    FunctionEmbedder,
    FusionError,
    ProceduralMemoryBank,
    ProceduralState,
    RetrievalError,
    attach,
    make_lora,
    reference_merged_weights,
    save_adapter,
)
from vlapro_envs.memory.retrieval import fusion_weights
from vlapro_envs.policies.oracle_extractor import OracleExtractor
from vlapro_envs.policies.extractors import dedup_states
from vlapro_envs.wrappers import InstructionEmbeddingWrapper, ProceduralMemoryWrapper

torch.set_num_threads(1)

SEEN = ("reach", "button-press", "push")  # D_i from the catalog; the query on reach-v0 is (reach, other, vertical, center)


def z(action="reach", shape="other", orient="vertical", point="center", subtask=""):
    return ProceduralState(subtask, action, shape, orient, point)


def tiny_policy(seed=0):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(39, 16), nn.Tanh(), nn.Linear(16, 4))


@pytest.fixture(scope="module")
def adapters(tmp_path_factory):
    """One peft LoRA per seen task on tiny_policy(), random A and B, saved in peft's format."""
    root = tmp_path_factory.mktemp("adapters")
    out = {}
    for i, task in enumerate(SEEN):
        torch.manual_seed(100 + i)
        out[task] = save_adapter(make_lora(tiny_policy(), r=2, alpha=4, init_lora_weights=False), root / task)
    return out


def make_bank(adapters, tasks=SEEN):
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    for task in tasks:
        bank.add(task, vlapro_envs.get_task(task).procedural_states, adapters[task])
    return bank


class SpyHandle:
    """Records every activate / deactivate of a FusedLoRAHandle, in order."""

    def __init__(self, handle):
        self.log = []
        activate, deactivate = handle.activate, handle.deactivate
        handle.activate = lambda alphas: (self.log.append(("activate", dict(alphas))), activate(alphas))[1]
        handle.deactivate = lambda: (self.log.append(("deactivate", handle.active)), deactivate())[1]

    def count(self, what):
        return sum(1 for name, _ in self.log if name == what)


def run_episode(env, seed=0):
    infos = []
    obs, info = env.reset(seed=seed)
    infos.append(info)
    while True:
        obs, _, term, trunc, info = env.step(np.zeros(4, np.float32))
        infos.append(info)
        if term or trunc:
            return infos


# ------------------------------------------------------------------------------------ Algorithm 1
@pytest.mark.parametrize("n_steps,chunk_len", [(23, 5), (20, 5), (7, 1), (3, 10)])
def test_activation_exactly_at_chunk_boundaries(adapters, n_steps, chunk_len):
    policy = tiny_policy()
    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0", max_episode_steps=n_steps), make_bank(adapters),
                                  OracleExtractor(), policy, k=2, chunk_len=chunk_len)
    spy = SpyHandle(env.handle)
    infos = run_episode(env)
    assert len(infos) == n_steps + 1
    assert spy.count("activate") == math.ceil(n_steps / chunk_len)
    # load, unload, load, unload, ...: each chunk's adapter is unloaded before the next retrieval
    assert [name for name, _ in spy.log] == ["activate", "deactivate"] * math.ceil(n_steps / chunk_len)
    assert all(active for name, active in spy.log if name == "deactivate")
    for t, info in enumerate(infos):
        m = info["memory"]
        boundary = t % chunk_len == 0 and t < n_steps
        assert m["retrieved_this_step"] == boundary, t
        assert m["chunk_index"] == min(t, n_steps - 1) // chunk_len
        assert m["active"] == (t < n_steps)
        assert m["tasks"] == ["reach", "push"] and m["query_state"]["action"] == "reach"
    assert env.handle.active == {}
    env.close()


def test_fused_output_equals_explicit_weighted_sum_and_base_is_restored_exactly(adapters):
    policy = tiny_policy()
    plain = copy.deepcopy(policy)
    bank = make_bank(adapters)
    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0", max_episode_steps=6), bank, OracleExtractor(), policy,
                                  k=3, chunk_len=4)
    x = torch.randn(5, 39)
    obs, info = env.reset(seed=1)
    m = info["memory"]
    alphas = dict(zip(m["tasks"], m["weights"]))
    assert len(alphas) == 3 and env.handle.active == alphas and abs(sum(m["weights"]) - 1) < 1e-12
    ref = reference_merged_weights(plain, bank, alphas)
    expected = F.linear(torch.tanh(F.linear(x.double(), ref["0"], plain[0].bias.double())), ref["2"],
                        plain[2].bias.double())
    with torch.no_grad():
        assert (policy(x).double() - expected).abs().max() < 1e-5
        assert not torch.equal(policy(x), plain(x))
    for _ in range(6):
        *_, term, trunc, info = env.step(env.action_space.sample())
    assert trunc and not info["memory"]["active"]
    with torch.no_grad():
        assert torch.equal(policy(x), plain(x))  # the episode's end unloads: bit-identical base
    env.close()
    assert "forward" not in policy[0].__dict__  # close() detaches what the wrapper attached
    with torch.no_grad():
        assert torch.equal(policy(x), plain(x))


def test_history_is_the_deduplicated_earlier_queries(adapters):
    schedule = [z("reach"), z("reach"), z("press", "button"), z("press", "button"), z("reach"),
                z("push", "cuboid"), z("push", "cuboid"), z("push", "cuboid")]

    class ScriptedStates(gym.Env):
        """Any env keeping the info contract: procedural_state follows `schedule`, one per step."""

        observation_space = spaces.Box(-1, 1, (39,), np.float64)
        action_space = spaces.Box(-1, 1, (4,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(39), self._info()

        def step(self, action):
            self.t += 1
            return np.zeros(39), 0.0, False, self.t == len(schedule) - 1, self._info()

        def _info(self):
            return {"instruction": "do things", "procedural_state": schedule[self.t].to_dict()}

    class Recording(OracleExtractor):
        def __init__(self):
            self.seen = []

        def reset(self, instruction):
            self.seen.append(instruction)

        def __call__(self, obs, info, history):
            self.seen.append(tuple(history))
            return super().__call__(obs, info, history)

    ex = Recording()
    env = ProceduralMemoryWrapper(ScriptedStates(), make_bank(adapters), ex, chunk_len=1)
    run_episode(env)
    assert ex.seen[0] == "do things"
    histories = ex.seen[1:]
    assert len(histories) == len(schedule) - 1
    for t, h in enumerate(histories):
        assert list(h) == dedup_states(schedule[:t]), t
    assert env.history == tuple(dedup_states(schedule[:-1]))


def test_module_none_annotates_retrieval_only(adapters):
    bank = make_bank(adapters)
    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0", max_episode_steps=4), bank, OracleExtractor(), chunk_len=2)
    assert env.handle is None and env.module is None
    infos = run_episode(env)
    for info in infos:
        m = info["memory"]
        assert set(m) == {"query_state", "tasks", "scores", "weights", "chunk_index", "retrieved_this_step", "active",
                          "gated", "gate_features"}
        assert m["gated"] is False and m["gate_features"] is None  # no gate: always fused (the paper)
        assert m["active"] is False and m["tasks"] == ["reach", "push"]
        if m["retrieved_this_step"]:
            assert m["query_state"] == info["procedural_state"]
    assert [i["memory"]["retrieved_this_step"] for i in infos] == [True, False, True, False, False]
    env.close()


def test_wrapper_retrieval_settings_override_the_banks(adapters):
    bank = make_bank(adapters)
    before = bank.config
    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0"), bank, OracleExtractor(), k=3, temperature=0.1,
                                  chunk_len=1)
    m = env.reset(seed=0)[1]["memory"]
    assert m["tasks"] == ["reach", "push", "button-press"]
    assert np.allclose(m["weights"], fusion_weights(np.array(m["scores"]), 0.1))
    assert m["scores"] == [r.score for r in bank.retrieve(z(), k=3)]
    assert bank.config is before  # restored after the call
    one = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0"), make_bank(adapters, ["reach"]), OracleExtractor(),
                                  k=2, chunk_len=1)
    assert one.reset(seed=0)[1]["memory"]["weights"] == [1.0]  # k is capped at the bank's size


def test_min_score_fallback_runs_the_base_module(adapters):
    policy = tiny_policy()
    plain = copy.deepcopy(policy)
    x = torch.randn(3, 39)
    # no memory of reaching the goal: button-press and push score 0.0 and 0.3 (no approach stages) ...
    bank = make_bank(adapters, ["button-press", "push"])
    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0", max_episode_steps=5), bank, OracleExtractor(), policy,
                                  chunk_len=2, min_score=0.4)
    spy = SpyHandle(env.handle)
    for info in run_episode(env):
        m = info["memory"]
        assert m["tasks"] == [] and m["weights"] == [] and m["active"] is False
        assert m["query_state"]["action"] == "reach"
        with torch.no_grad():
            assert torch.equal(policy(x), plain(x))
    assert spy.count("activate") == 0
    env.close()
    # ... while a floor between the two keeps only the better one, at weight 1
    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0"), bank, OracleExtractor(), tiny_policy(), chunk_len=2,
                                  min_score=0.2)
    m = env.reset(seed=0)[1]["memory"]
    assert m["tasks"] == ["push"] and m["weights"] == [1.0] and m["active"]
    env.close()


def test_bad_arguments_raise_typed_errors(adapters):
    bank = make_bank(adapters)
    env = gym.make("VLAPro/reach-v0")
    ok = dict(bank=bank, extractor=OracleExtractor(), chunk_len=2)
    for kwargs, error, message in (
        (dict(k=0), RetrievalError, "k must be an int >= 1, got 0"),
        (dict(k=1.5), RetrievalError, "got 1.5"),
        (dict(chunk_len=0), ValueError, "chunk_len must be an int >= 1 .*got 0"),
        (dict(chunk_len=2.0), ValueError, "got 2.0"),
        (dict(temperature=0), RetrievalError, "temperature must be a finite number > 0; got 0"),
        (dict(min_score=float("nan")), RetrievalError, "min_score must be a finite number or None, got nan"),
        (dict(bank={"reach": adapters["reach"]}), TypeError, "bank must be a vlapro_envs.memory.ProceduralMemoryBank, got dict"),
        (dict(bank=ProceduralMemoryBank(ExactMatchEmbedder())), EmptyBankError, "no memories"),
        (dict(extractor=lambda o, i, h: z()), TypeError, "extractor must have reset"),
        (dict(module=nn.Sequential(nn.Linear(10, 4))), AdapterShapeError, "Linear\\(10, 4\\)"),
        (dict(module="policy"), FusionError, "module must be a torch nn.Module, got str"),
    ):
        with pytest.raises(error, match=message):
            ProceduralMemoryWrapper(env, **{**ok, **kwargs})
    with pytest.raises(TypeError, match="chunk_len"):
        ProceduralMemoryWrapper(env, bank, OracleExtractor())  # chunk_len has no default: it is the policy's H
    policy = tiny_policy()
    first = ProceduralMemoryWrapper(env, module=policy, **ok)
    with pytest.raises(FusionError, match="already attached"):
        ProceduralMemoryWrapper(env, module=policy, **ok)
    with pytest.raises(ResetNeeded):
        first.step(np.zeros(4, np.float32))
    first.close()  # closes env too: a closed env refuses reset/step, so the checks below get a new one
    env = gym.make("VLAPro/reach-v0")
    ProceduralMemoryWrapper(env, module=policy, **ok).close()  # attachable again after close()
    env = gym.make("VLAPro/reach-v0")

    class Liar(OracleExtractor):
        def __call__(self, obs, info, history):
            return info["procedural_state"]  # a dict, not a ProceduralState

    with pytest.raises(TypeError, match="must return a ProceduralState, got dict"):
        ProceduralMemoryWrapper(env, bank, Liar(), chunk_len=1).reset(seed=0)


def test_handle_as_module_and_reset_mid_chunk(adapters):
    policy = tiny_policy()
    bank = make_bank(adapters)
    handle = attach(policy, bank, mode="merged")
    spy = SpyHandle(handle)
    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0"), bank, OracleExtractor(), handle, chunk_len=10)
    assert env.module is policy
    env.reset(seed=0)
    env.step(np.zeros(4, np.float32))
    env.reset(seed=1)  # mid-chunk: unload, then load for the new episode's first chunk
    assert [name for name, _ in spy.log] == ["activate", "deactivate", "activate"]
    env.close()
    assert handle.active == {} and "forward" in policy[0].__dict__  # a handle given is not detached
    handle.detach()
    with pytest.raises(FusionError, match="lacks the bank's tasks"):
        ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0"), bank, OracleExtractor(),
                                attach(tiny_policy(), make_bank(adapters, ["reach"])), chunk_len=1)


def test_no_spec_to_rebuild_and_gymnasium_check_env_passes(adapters):
    from gymnasium.utils.env_checker import check_env

    env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0"), make_bank(adapters), OracleExtractor(), k=1,
                                  chunk_len=4, min_score=0.1)
    assert env.spec is None  # the bank and extractor are live objects: no spec could rebuild it
    assert env._saved_kwargs == {"k": 1, "chunk_len": 4, "temperature": 1.0, "min_score": 0.1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # wrapped-env advice, not failures
        check_env(env)
    env.close()


# ------------------------------------------------------------------------------------ instruction
LENGTHS = FunctionEmbedder(lambda texts: [[len(t), t.count(" ") + 1.0, 1.0] for t in texts], id="lengths")


def test_instruction_embedding_wrapper():
    flat = InstructionEmbeddingWrapper(gym.make("VLAPro/reach-v0"), LENGTHS, flatten=True)
    assert flat.observation_space.shape == (42,) and flat.observation_space.dtype == np.float64
    obs, info = flat.reset(seed=0)
    assert flat.observation_space.contains(obs)
    emb = np.asarray(LENGTHS([info["instruction"]])[0])
    assert np.allclose(obs[39:], emb / np.linalg.norm(emb), atol=1e-6)
    obs2 = flat.step(np.zeros(4, np.float32))[0]
    assert np.array_equal(obs2[39:], obs[39:])

    d = InstructionEmbeddingWrapper(gym.make("VLAPro/reach-v0"), LENGTHS, dim=3)
    obs, _ = d.reset(seed=0)
    assert set(obs) == {"state", "instruction"} and d.observation_space.contains(obs)
    with pytest.raises(ResetNeeded):
        InstructionEmbeddingWrapper(gym.make("VLAPro/reach-v0"), LENGTHS).observation(np.zeros(39))
    with pytest.raises(TypeError, match="embedder must be callable"):
        InstructionEmbeddingWrapper(gym.make("VLAPro/reach-v0"), lambda texts: texts)
    with pytest.raises(ValueError, match="dim must be an int >= 1 or None, got 0"):
        InstructionEmbeddingWrapper(gym.make("VLAPro/reach-v0"), LENGTHS, dim=0)
    with pytest.raises(ValueError, match="1-D Box"):
        InstructionEmbeddingWrapper(d, LENGTHS, flatten=True)
    with pytest.raises(ValueError, match="dimension 3, this wrapper has dim=5"):
        InstructionEmbeddingWrapper(gym.make("VLAPro/reach-v0"), LENGTHS, dim=5).reset(seed=0)
    from stable_baselines3.common.env_checker import check_env

    check_env(flat)

    inner = gym.make("VLAPro/reach-v0")
    as_dict = gym.wrappers.TransformObservation(inner, lambda o: {"state": o, "extra": o[:3]},
                                                spaces.Dict({"state": inner.observation_space,
                                                             "extra": spaces.Box(-3, 3, (3,), np.float64)}))
    both = InstructionEmbeddingWrapper(as_dict, LENGTHS)
    obs, _ = both.reset(seed=0)
    assert set(obs) == {"state", "extra", "instruction"} and both.observation_space.contains(obs)
    with pytest.raises(ValueError, match="already has an 'instruction' key"):
        InstructionEmbeddingWrapper(both, LENGTHS)


def test_docstring_examples_run():
    import doctest

    import vlapro_envs.policies.extractors
    import vlapro_envs.wrappers.instruction
    import vlapro_envs.wrappers.memory

    for module in (vlapro_envs.wrappers.memory, vlapro_envs.wrappers.instruction, vlapro_envs.policies.extractors):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.failed == 0 and result.attempted > 0, module.__name__


def test_import_wrappers_is_light():
    # the installed .pth hook registers the VLAPro ids (importing vlapro_envs' catalog) whenever
    # gymnasium is imported; switched off here, what is left is what `wrappers` itself imports
    code = "import sys, vlapro_envs.wrappers; print(sorted(m for m in ('torch', 'peft', 'mujoco', 'vlapro_envs.experiments', 'vlapro_envs.env') if m in sys.modules))"
    env = {**os.environ, "VLAPRO_ENVS_NO_AUTOREGISTER": "1"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------------------------ SB3
def test_sb3_policy_runs_adapted_under_the_wrapper(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    def make_env():
        return InstructionEmbeddingWrapper(Monitor(gym.make("VLAPro/reach-v0", max_episode_steps=50)), LENGTHS,
                                           flatten=True)

    model = PPO("MlpPolicy", make_env(), n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu",
                policy_kwargs=dict(net_arch=[32, 32]))
    model.learn(total_timesteps=256)
    # SB3 keeps the last training distribution (non-leaf tensors) on policy.action_dist, which
    # deepcopy (make_lora copies the module) refuses; one no-grad predict replaces it.
    model.predict(make_env().reset(seed=0)[0], deterministic=True)

    targets = ["mlp_extractor.policy_net.0", "mlp_extractor.policy_net.2", "action_net"]
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    for i, task in enumerate(("reach", "button-press")):
        lora = make_lora(model.policy, r=2, alpha=4, target_modules=targets)
        torch.manual_seed(i)
        with torch.no_grad():  # perturb B (peft initialises it to zero, i.e. no change)
            for name, p in lora.named_parameters():
                if "lora_B" in name:
                    p.normal_(0, 0.5)
        bank.add(task, vlapro_envs.get_task(task).procedural_states, save_adapter(lora, tmp_path / task))

    plain = copy.deepcopy(model.policy)
    env = ProceduralMemoryWrapper(make_env(), bank, OracleExtractor(), model.policy, k=2, chunk_len=10)
    checks = []

    def during_predict(locals_, globals_):
        info, obs = locals_["info"], locals_["new_observations"]
        assert info["memory"]["tasks"] == ["reach", "button-press"]
        assert env.handle.active  # the next predict runs adapted (a new episode has begun after a done)
        fused = model.predict(obs, deterministic=True)[0]
        base = plain.predict(obs, deterministic=True)[0]
        checks.append(not np.array_equal(fused, base))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mean, _ = evaluate_policy(model, env, n_eval_episodes=2, deterministic=True, callback=during_predict)
    assert len(checks) == 100 and all(checks) and np.isfinite(mean)
    obs = np.asarray(env.reset(seed=5)[0])[None]
    env.close()  # unload and detach: the SB3 policy is its base again, bit for bit
    assert np.array_equal(model.predict(obs, deterministic=True)[0], plain.predict(obs, deterministic=True)[0])
    with torch.no_grad():
        t = torch.as_tensor(obs, dtype=torch.float32)
        assert torch.equal(model.policy.get_distribution(t).distribution.mean, plain.get_distribution(t).distribution.mean)
