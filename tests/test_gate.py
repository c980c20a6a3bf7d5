"""The retrieval gate: features, fitting on seen tasks by leave-one-task-out, JSON, and the wrapper's gated chunks."""

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import vlapro_envs
from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, ProceduralState, make_lora, save_adapter
from vlapro_envs.policies.oracle_extractor import OracleExtractor
from vlapro_envs.policies.gate import GateError, GateFeatures, GateSample, RetrievalGate, fit_gate, gate_features
from vlapro_envs.wrappers.memory import ProceduralMemoryWrapper

F = GateFeatures


def _samples(rng, task, n, good):
    """Chunks whose gain is +1 when retrieval is sure (high score, clear margin) and -1 otherwise."""
    out = []
    for _ in range(n):
        sure = rng.random() < 0.5
        score = rng.uniform(0.8, 1.0) if sure else rng.uniform(0.3, 0.7)
        margin = rng.uniform(0.1, 0.3) if sure else rng.uniform(0.0, 0.05)
        out.append(GateSample(task, F(score, margin, True), 1.0 if sure == good else -1.0))
    return out


def test_fit_on_seen_tasks_opens_where_memories_help():
    rng = np.random.default_rng(0)
    samples = [s for t in ("a", "b", "c", "d") for s in _samples(rng, t, 40, good=True)]
    gate = fit_gate(samples, seen_tasks=["a", "b", "c", "d", "e"])
    assert gate.fitted_on == ("a", "b", "c", "d")
    assert gate.opens(F(0.9, 0.2, True)) and not gate.opens(F(0.5, 0.02, True))
    r = gate.report
    assert r["loto_gain"] > 0 > r["always_open_gain"] - r["loto_gain"]  # the held-out tasks gain from the gate
    assert set(r["tasks"]) == {"a", "b", "c", "d"} and r["samples"] == 160
    # a gate can never be fitted with an unseen task's chunks
    with pytest.raises(GateError, match=r"samples of \['zz'\] are not seen tasks"):
        fit_gate(samples + [GateSample("zz", F(0.9, 0.2, True), 1.0)], seen_tasks=["a", "b", "c", "d"])
    with pytest.raises(GateError, match="at least one sample"):
        fit_gate([], seen_tasks=["a"])


def test_always_helping_memories_leave_the_gate_open():
    rng = np.random.default_rng(1)
    samples = [GateSample(t, F(rng.uniform(0, 1), rng.uniform(0, 0.3), bool(rng.random() < 0.5)), 1.0)
               for t in "abc" for _ in range(20)]
    gate = fit_gate(samples, seen_tasks="abc")
    assert gate.min_score == -math.inf and gate.min_margin == -math.inf and not gate.require_action_agreement


def test_json_round_trip_and_bad_input(tmp_path):
    gate = RetrievalGate(0.6, 0.05, True, fitted_on=("push",), report={"loto_gain": 3.0})
    back = RetrievalGate.load(gate.save(tmp_path / "gate.json"))
    assert back == gate and back.report == {"loto_gain": 3.0}
    assert RetrievalGate.load(RetrievalGate().save(tmp_path / "open.json")).min_score == -math.inf
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(GateError, match="not a retrieval gate"):
        RetrievalGate.load(tmp_path / "bad.json")
    with pytest.raises(GateError, match="no gate file"):
        RetrievalGate.load(tmp_path / "none.json")
    for bad in (dict(min_score=float("nan")), dict(min_margin="0.1"), dict(require_action_agreement=1)):
        with pytest.raises(GateError):
            RetrievalGate(**bad)
    with pytest.raises(GateError, match="needs at least one"):
        gate_features(ProceduralState("", "push", "cuboid", "vertical", "back"), [])


def test_wrapper_runs_the_base_on_gated_chunks(tmp_path):
    torch.manual_seed(0)
    policy = nn.Sequential(nn.Linear(39, 16), nn.Tanh(), nn.Linear(16, 4))
    plain = copy.deepcopy(policy)
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    for task in ("reach", "push"):
        bank.add(task, vlapro_envs.get_task(task).procedural_states,
                 save_adapter(make_lora(policy, r=2, init_lora_weights=False), tmp_path / task))
    x = torch.randn(3, 39)
    # reach's oracle state matches the reach memory exactly (score 1.0 under the default row over its sum,
    # margin 0.625 over push: its action differs, weight 0.35 / 0.8)
    for gate, gated in ((RetrievalGate(min_score=0.5), False), (RetrievalGate(min_margin=0.7), True), (None, False)):
        env = ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0", max_episode_steps=6), bank, OracleExtractor(),
                                      policy, k=1, chunk_len=2, gate=gate)
        _, info = env.reset(seed=0)
        m = info["memory"]
        assert m["tasks"] == ["reach"] and m["gated"] is gated and m["active"] is (not gated)
        if gate is not None:
            assert m["gate_features"] == {"score": pytest.approx(1.0), "margin": pytest.approx(0.625),
                                          "action_agreement": True}
        with torch.no_grad():
            assert torch.equal(policy(x), plain(x)) is gated
        env.close()
    with pytest.raises(TypeError, match="gate must be a vlapro_envs.policies.gate.RetrievalGate"):
        ProceduralMemoryWrapper(gym.make("VLAPro/reach-v0"), bank, OracleExtractor(), chunk_len=2, gate={"min_score": 1})
