"""A gate that can learn (issue 38, item 4): the threshold search, per-chunk credit from branched
continuations, leave-one-task-out bases, and the gated rows' fit on the tiny pipeline."""

from __future__ import annotations

import doctest
import json
import math

import gymnasium as gym
import numpy as np
import pytest

import vlapro_envs
from vlapro_envs.policies.gate import (
    GATE_FORMAT,
    MIN_GAP,
    GateError,
    GateFeatures,
    GateSample,
    RetrievalGate,
    best_gate,
    fit_gate,
    threshold_candidates,
)

from gate_support import drive_credit_job
from pipeline_support import tiny_pipeline

F = GateFeatures
TASKS = ("a", "b", "c", "d")


def _margin_case(rng, n=40, cut=0.06):
    """Chunks whose credit is +1 where the margin is above ``cut`` and -1 below (the scores say nothing)."""
    out = []
    for t in TASKS:
        for _ in range(n):
            margin = float(rng.uniform(0.0, 0.12))
            out.append(GateSample(t, F(float(rng.uniform(0.85, 1.0)), margin, bool(rng.random() < 0.7)),
                                  1.0 if margin > cut else -1.0))
    return out


def _gap_to_samples(gate, samples):
    """The least distance from a finite threshold to a sample's value of the same feature."""
    gaps = [abs(s.features.score - gate.min_score) for s in samples if gate.min_score > -math.inf]
    gaps += [abs(s.features.margin - gate.min_margin) for s in samples if gate.min_margin > -math.inf]
    return min(gaps, default=math.inf)


# -- the threshold search -----------------------------------------------------------------------------


def test_gate_opens_exactly_where_memories_help():
    """Memories help on the high-margin chunks and hurt on the low-margin ones: the gate opens on the first only."""
    samples = _margin_case(np.random.default_rng(0))
    gate = fit_gate(samples, seen_tasks=TASKS)
    assert not gate.closed and gate.min_margin > -math.inf
    assert all(gate.opens(s.features) == (s.gain > 0) for s in samples)
    low = max(s.features.margin for s in samples if s.gain < 0)
    high = min(s.features.margin for s in samples if s.gain > 0)
    assert gate.min_margin == pytest.approx((low + high) / 2)  # halfway across the gap the credits show
    assert gate.report["fit_gain"] == sum(s.gain > 0 for s in samples) and gate.report["loto_gain"] > 0
    assert gate.report["always_open_gain"] < gate.report["fit_gain"]
    assert gate.describe().startswith("open iff margin >= ")


def test_all_hurt_is_always_closed_and_all_help_is_always_open():
    rng = np.random.default_rng(1)
    feats = [F(float(rng.uniform(0.5, 1.0)), float(rng.uniform(0, 0.2)), bool(rng.random() < 0.5)) for _ in range(60)]
    hurt = fit_gate([GateSample(TASKS[i % 3], f, -1.0) for i, f in enumerate(feats)], seen_tasks=TASKS)
    assert hurt.closed and hurt.describe() == "always closed" and not any(hurt.opens(f) for f in feats)
    assert hurt.report["loto_gain"] == 0 and hurt.report["opened"] == 0
    helped = fit_gate([GateSample(TASKS[i % 3], f, 1.0) for i, f in enumerate(feats)], seen_tasks=TASKS)
    assert not helped.closed and helped.describe() == "always open"
    assert (helped.min_score, helped.min_margin, helped.require_action_agreement) == (-math.inf, -math.inf, False)
    # credits that sum to nothing wherever the gate could open: a tie, and a tie goes to "closed"
    zero = fit_gate([GateSample("a", f, 0.0) for f in feats], seen_tasks=TASKS)
    assert zero.closed
    tie = [GateSample("a", F(0.9, 0.1, True), 1.0), GateSample("a", F(0.9, 0.1, True), -1.0)]
    assert best_gate(tie)[0].closed


def test_a_chunk_counts_once_by_its_own_credit():
    """One long failed episode's many chunks no longer outweigh the short successes: each chunk is one credit."""
    # three chunks where the memories helped (+1 each) against one where they hurt (-1) at a lower margin
    samples = [GateSample("a", F(0.9, m, True), g) for m, g in ((0.10, 1.0), (0.11, 1.0), (0.12, 1.0), (0.02, -1.0))]
    gate, total = best_gate(samples)
    assert total == 3.0 and [gate.opens(s.features) for s in samples] == [True, True, True, False]


def test_thresholds_keep_room_from_every_sample():
    """No threshold within float noise of a sample: exact-match scores (1 +- 1e-7 in float32) are one value."""
    rng = np.random.default_rng(2)
    noise = np.float32(1.0) + np.array([-1, 0, 1, 2], dtype=np.float32) * np.finfo(np.float32).eps
    samples = []
    for i in range(200):
        exact = rng.random() < 0.5
        score = float(rng.choice(noise)) if exact else float(rng.uniform(0.6, 0.95))
        # within the exact-match cluster, the credit follows the float noise: no gate may split on it
        gain = (1.0 if score >= 1.0 else -1.0) if exact else float(rng.choice([-1.0, 1.0]))
        samples.append(GateSample(TASKS[i % 4], F(score, float(rng.uniform(0, 0.3)), True), gain))
    gate = fit_gate(samples, seen_tasks=TASKS)
    assert _gap_to_samples(gate, samples) >= MIN_GAP / 2 > 1e-6
    for t in threshold_candidates([s.features.score for s in samples]):
        assert min(abs(t - s.features.score) for s in samples) >= MIN_GAP / 2
    assert not any(0.999 < t < 1.001 for t in threshold_candidates(noise.tolist()))  # the cluster is one value
    for t in range(5):  # and on random credits and features, whatever the fit picks
        rs = np.random.default_rng(10 + t)
        ss = [GateSample(TASKS[i % 4], F(float(rs.uniform(0, 1)), float(rs.uniform(0, 0.2)), True),
                         float(rs.choice([-1.0, 0.0, 1.0]))) for i in range(80)]
        assert _gap_to_samples(fit_gate(ss, seen_tasks=TASKS), ss) >= MIN_GAP / 2
    with pytest.raises(GateError, match="min_gap must be > 0"):
        threshold_candidates([0.1, 0.2], min_gap=0.0)


def test_old_gate_files_load_and_the_new_format_round_trips(tmp_path):
    old = {"format": "vlapro-retrieval-gate/1", "min_score": 1.0000000076, "min_margin": None,
           "require_action_agreement": False, "fitted_on": ["push", "reach"], "report": {"loto_gain": -3.0}}
    (tmp_path / "old.json").write_text(json.dumps(old))
    gate = RetrievalGate.load(tmp_path / "old.json")
    assert gate == RetrievalGate(1.0000000076, -math.inf, False, fitted_on=("push", "reach"))
    assert not gate.closed and gate.report == {"loto_gain": -3.0}
    closed = RetrievalGate(closed=True, fitted_on=("push",))
    back = RetrievalGate.load(closed.save(tmp_path / "closed.json"))
    assert back == closed and back.closed and json.loads((tmp_path / "closed.json").read_text())["format"] == GATE_FORMAT
    with pytest.raises(GateError, match="closed must be a bool"):
        RetrievalGate(closed=1)


def test_docstring_examples_run():
    import vlapro_envs.experiments.gate_fit
    import vlapro_envs.experiments.gating
    import vlapro_envs.policies.gate

    for module in (vlapro_envs.policies.gate, vlapro_envs.experiments.gate_fit, vlapro_envs.experiments.gating):
        result = doctest.testmod(module)
        assert result.failed == 0 and result.attempted > 0, module.__name__


def test_gate_fit_config_is_validated_the_projects_way():
    from vlapro_envs.errors import ConfigError
    from vlapro_envs.experiments.gate_fit import GateFitConfig, GateFitError, chunk_credit

    c = GateFitConfig(chunks=2, credit="switch", continuation=100)
    assert GateFitConfig.from_dict(c.to_dict()) == c
    for bad in (dict(chunks=0), dict(credit="episode"), dict(loto_base=1), dict(min_gap=0), dict(continuation=0)):
        with pytest.raises(GateFitError):
            GateFitConfig(**bad)
    with pytest.raises(ConfigError, match="unknown keys"):
        GateFitConfig.from_dict({"chunk": 3})
    e = {"memory": {"success": True}, "base": {"success": True}}
    assert chunk_credit(e, trunk_success=False) == 0.0 and chunk_credit(e, trunk_success=False, credit="switch") == -1.0
    with pytest.raises(GateFitError, match="step limit"):
        chunk_credit(e, trunk_success=False, credit="return")
    # the shaped return: mean reward per step of the window, a success worth the bound (10) for the steps it saves
    e = {"limit": 100, "memory": {"success": True, "steps": 50, "reward": 250.0},
         "base": {"success": False, "steps": 100, "reward": 400.0}}
    assert chunk_credit(e, trunk_success=False, credit="return") == pytest.approx(((250 + 500) / 100 - 4.0) / 10)
    assert chunk_credit(e, trunk_success=False) == 1.0


# -- branching an episode --------------------------------------------------------------------------------


def test_a_restored_episode_continues_bit_identically():
    """snapshot_episode at a chunk start, restore into another env made alike: the same steps, step count and end."""
    from vlapro_envs.envstate import EnvCopyError, restore_episode, snapshot_episode

    make = lambda: gym.make("VLAPro/pick-place-v0", max_episode_steps=60, terminate_on_success=True)  # noqa: E731
    a, b = make(), make()
    a.reset(seed=3)
    b.reset(seed=11)  # another episode entirely: the restore must overwrite all of it
    rng = np.random.default_rng(0)
    for _ in range(16):
        a.step(rng.uniform(-1, 1, 4))
    restore_episode(b, snapshot_episode(a))
    n = 0
    for act in rng.uniform(-1, 1, (60, 4)):
        ra, rb = a.step(act), b.step(act)
        n += 1
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]
        assert {k: ra[4][k] for k in ("stage", "procedural_state", "success")} == {k: rb[4][k] for k in ("stage", "procedural_state", "success")}
        if ra[2] or ra[3]:
            break
    assert n == 60 - 16 and ra[3]  # truncated at the same step: TimeLimit's count came along
    with pytest.raises(EnvCopyError, match="wrappers"):
        restore_episode(gym.make("VLAPro/pick-place-v0").unwrapped, snapshot_episode(a))  # no gym.make wrappers here
    from gymnasium.wrappers import RecordEpisodeStatistics

    with pytest.raises(EnvCopyError, match="RecordEpisodeStatistics"):
        snapshot_episode(RecordEpisodeStatistics(make()))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.experiments.pipeline import build
    from vlapro_envs.memory.embedders import ExactMatchEmbedder

    root = tmp_path_factory.mktemp("gate_fit")
    build(root, train_seeds=[0], config=tiny_pipeline(), embedder=ExactMatchEmbedder(),
          instruction_embedder=resolve_embedder("hash"), progress=False)
    return root


def test_the_memory_continuation_of_the_last_chunk_is_the_trunk_itself(tiny_run):
    """On the last chunk "memories on, then the base" is what the trunk did: same steps, bit-identical rewards."""
    from vlapro_envs.experiments.engine import Job
    from vlapro_envs.experiments.gate_fit import credit_method

    run = str(tiny_run / "seed_0")
    opts = (("embedder", "hash"), ("exclude", "push"), ("source", "push"), ("credit_chunks", 3), ("credit_seed", 0))
    job = Job(credit_method("oracle", 1), "push", (2000, 2001), 0, run, 24, options=opts)
    ctrl, rewards, _ = drive_credit_job(job, {})
    for i, per in enumerate(rewards):
        entries = {e["chunk"]: e for e in ctrl.credit[i]}
        assert set(entries) == {0, 1, 2}  # 3 chunks of 8 in 24 steps, all credited
        last = entries[2]["memory"]
        assert last["steps"] == 8 and last["reward"] == sum(per[16:24])  # exact: the restored state is the trunk's
        for c, e in entries.items():  # every continuation runs to the episode's end (24 steps), truncated there
            assert e["step"] == 8 * c and e["memory"]["steps"] == e["base"]["steps"] == 24 - 8 * c
            assert set(e["features"]) == {"score", "margin", "action_agreement"}
    # the memory continuation from chunk 0 differs from the base one only by its first chunk
    e0 = {e["chunk"]: e for e in ctrl.credit[0]}[0]
    assert e0["memory"]["reward"] != e0["base"]["reward"]


# -- leave-one-task-out bases and the gated rows' fit -----------------------------------------------------------


def test_loto_base_follows_the_runs_recipe(tiny_run):
    """No task held out reproduces the run's base exactly; holding one out trains on the others only."""
    import torch

    from vlapro_envs.experiments.gate_fit import GateFitError, build_loto_bases, loto_folder, train_loto_base
    from vlapro_envs.policies.base import load_policy

    run = tiny_run / "seed_0"
    same, info = train_loto_base(run, None, datasets=tiny_run / "datasets", embedder="hash")
    ref = load_policy(run / "policy").state_dict()
    assert info["tasks"] == ["reach", "push"] and all(torch.equal(v, ref[k]) for k, v in same.state_dict().items())
    built = build_loto_bases(run, ["push"], datasets=tiny_run / "datasets", embedder="hash")
    assert built["push"]["tasks"] == ["reach"] and not built["push"]["reused"]
    loto = load_policy(loto_folder(run, "push") / "policy").state_dict()
    assert any(not torch.equal(v, ref[k]) for k, v in loto.items())
    assert build_loto_bases(run, ["push"], datasets=tiny_run / "datasets", embedder="hash")["push"]["reused"]
    with pytest.raises(GateFitError, match="not among the tasks"):
        train_loto_base(run, "pick-place", datasets=tiny_run / "datasets", embedder="hash")


def test_gated_rows_fit_on_loto_bases_with_chunk_credit(tiny_run, tmp_path):
    """End to end on the tiny pipeline: LOTO bases, credit rollouts, the saved gate, its reuse, a gated row reading it."""
    from vlapro_envs.experiments.engine import Job, LocalBackend, Method, gate_path, run_job
    from vlapro_envs.experiments.eval_config import EvalConfig, table1_methods
    from vlapro_envs.experiments.evaluation import _fit_gates
    from vlapro_envs.experiments.gate_fit import GATE_FIT, credit_method, loto_folder
    from vlapro_envs.experiments.gating import EPISODE_FIT, episode_gate_name, gate_name

    run = tiny_run / "seed_0"
    methods = (*table1_methods(("base", "gated"), extractors=("oracle",), k=2),
               Method("vlapro", extractor="oracle", k=2, gate=episode_gate_name("oracle", 2)))
    cfg = EvalConfig(tasks=("reach-wall", "push-wall"), methods=methods, trials=2, max_steps=24, gate_trials=2,
                     train_seeds=(0,), build_config=tiny_pipeline(), instruction_embedder="hash", workers=1,
                     progress=False, bootstrap=10, command="test")
    root = tmp_path / "root"
    root.mkdir()
    (root / "datasets").symlink_to(tiny_run / "datasets")
    out = _fit_gates(root, [(0, run)], cfg, LocalBackend(1))
    g = out[gate_name("oracle", 2)]
    gate = RetrievalGate.load(gate_path(run, gate_name("oracle", 2)))
    assert not g["reused"] and g["gates"]["0"] == gate.to_dict() and gate.fitted_on == ("push", "reach")
    assert gate.report["fit"]["method"] == GATE_FIT and gate.report["fit"]["loto_base"] is True
    cost = g["cost"][credit_method("oracle", 2).name]["0"]
    assert cost["episodes"] == 4 and cost["chunks"] == gate.report["samples"] > 0 and cost["branch_steps"] > 0
    assert set(g["loto"]["0"]) == {"push", "reach"} and (loto_folder(run, "push") / "policy").is_dir()
    ablation = RetrievalGate.load(gate_path(run, episode_gate_name("oracle", 2)))
    assert ablation.report["fit"]["method"] == EPISODE_FIT
    again = _fit_gates(root, [(0, run)], cfg, LocalBackend(1))  # same settings: both reused from the saved files
    assert again[gate_name("oracle", 2)]["reused"] and again[episode_gate_name("oracle", 2)]["reused"]
    # a gate of the former format under the gated row's name is fitted again, never reused
    RetrievalGate(min_score=1.0000000076).save(gate_path(run, gate_name("oracle", 2)))
    refit = _fit_gates(root, [(0, run)], cfg, LocalBackend(1))
    assert not refit[gate_name("oracle", 2)]["reused"] and refit[episode_gate_name("oracle", 2)]["reused"]
    gate = RetrievalGate.load(gate_path(run, gate_name("oracle", 2)))
    gated = run_job(Job(Method("vlapro", extractor="oracle", k=2, gate=gate_name("oracle", 2)), "push-wall", (1000, 1001),
                        0, str(run), max_steps=24, options=(("embedder", "hash"),)))
    qs = [q for r in gated for q in r.extra["queries"]]
    assert qs and all(q[4] == (not gate.opens(GateFeatures(**q[5]))) for q in qs)
    from vlapro_envs.experiments.evaluation import gates_markdown

    md = gates_markdown(refit)
    assert "Gate-fit cost" in md and gate_name("oracle", 2) in md and episode_gate_name("oracle", 2) in md
