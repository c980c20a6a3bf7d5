"""BehaviorVLA's data, stage-1 losses, assembled model, online prior and run-time policy (synthetic demos, no env)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from pipeline_support import HASH
from vlapro_envs.policies.base import InstructionEncoder
from vlapro_envs.policies.behavior_data import BehaviorDataError, BehaviorSequences, NormStats
from vlapro_envs.policies.behavior_config import ABLATIONS, BehaviorVLAConfig
from vlapro_envs.policies.behavior_vla import BehaviorVLA, build_prototype_bank, load_behavior_vla, save_behavior_vla
from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy
from vlapro_envs.policies.online_prior import OnlinePrior
from vlapro_envs.policies.stage2 import stage2_features, train_stage2
from vlapro_envs.policies.stage1 import (Stage1Config, ema_update, load_stage1, save_stage1,
                             supervised_contrastive_loss, temporal_infonce_loss, train_stage1)
from vlapro_envs.policies.vbe import VBEConfig

EMBED = InstructionEncoder(HASH)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _episodes(n_per_task=4, tasks=("a", "b"), T=23, seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for k, task in enumerate(tasks):
        for i in range(n_per_task):
            T_i = T + i
            obs = np.cumsum(rng.normal(size=(T_i + 1, 39)) * 0.05, 0) + k
            act = np.tanh(rng.normal(size=(T_i, 4)) * 0.5 + (0.5 if k else -0.5)).astype(np.float32)
            eps.append({"observations": obs, "actions": act, "task": task, "instruction": f"do {task} #{i % 2}"})
    return eps


def _stage1_cfg(**kw):
    base = dict(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2), steps=12, batch_size=4, head_hidden=16,
                head_out=8, query_hidden=16, lr=3e-3, vision_lr=3e-3, progress=False)
    base.update(kw)
    return Stage1Config(**base)


def _vla_cfg(name="behaviorvla", **kw):
    v, p = ABLATIONS[name]
    base = dict(use_vbe=v, use_pbd=p, steps=30, batch_size=64, lr=3e-3, flow_hidden=32, flow_layers=1,
                pbd_hidden=16, context_hidden=16, context_dim=16, K=3, euler_steps=4, progress=False)
    base.update(kw)
    return BehaviorVLAConfig(**base)


@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(1)
    data = BehaviorSequences(_episodes(), frame_skip=4)
    s1 = train_stage1(data, EMBED, _stage1_cfg())
    bank = build_prototype_bank(s1, data, EMBED)
    return data, s1, bank


def _model(trained, name="behaviorvla", train=True, **kw):
    data, s1, bank = trained
    cfg = _vla_cfg(name, **kw)
    m = BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled,
                    stage1=s1 if cfg.use_vbe else None, bank=bank if cfg.use_vbe else None)
    if train:
        train_stage2(m, data, EMBED)
    return m


# -- data -------------------------------------------------------------------------------------------


def test_offsets_cover_every_step_once_and_align_actions():
    eps = _episodes(1, ("a",), T=13)
    data = BehaviorSequences(eps, frame_skip=4)
    frames = np.concatenate([data.frames(0, o) for o in range(4)])
    assert sorted(frames.tolist()) == list(range(13))
    st = data.stats["a"]
    seq = data.sequence(0, 1)
    assert seq["frames"].tolist() == [1, 5, 9]
    np.testing.assert_allclose(seq["prev_actions"], st.norm_act(eps[0]["actions"][[0, 4, 8]]), rtol=1e-6)
    np.testing.assert_allclose(seq["actions"], st.norm_act(eps[0]["actions"][[1, 5, 9]]), rtol=1e-6)
    np.testing.assert_allclose(seq["next_obs"][:2], st.norm_obs(eps[0]["observations"][[5, 9]]), rtol=1e-5)
    assert seq["next_mask"].tolist() == [True, True, True]  # 9 + 4 = 13 = T: O_13 exists
    s0 = data.sequence(0, 0)
    assert (s0["prev_actions"][0] == 0).all() and s0["next_mask"].tolist() == [True, True, True, False]


def test_per_task_statistics_and_padding():
    data = BehaviorSequences(_episodes(), frame_skip=4)
    assert data.tasks == ["a", "b"]
    a_obs = np.concatenate([e for e, n in zip(data.obs, data.task_names) if n == "a"])
    np.testing.assert_allclose(data.stats["a"].obs_mean, a_obs.mean(0), rtol=1e-4, atol=1e-5)
    assert not np.allclose(data.stats["a"].act_mean, data.stats["b"].act_mean)
    b = data.batch([0, 7], offsets=[0, 3])
    lengths = [len(data.frames(0, 0)), len(data.frames(7, 3))]
    assert b["obs"].shape == (2, max(lengths), 39)
    assert b["mask"].sum(1).tolist() == lengths
    assert (b["obs"][~b["mask"]] == 0).all()
    assert NormStats.from_dict(data.pooled.to_dict()).obs_std.tolist() == data.pooled.obs_std.tolist()


def test_bad_sequences_are_refused():
    with pytest.raises(BehaviorDataError, match="frame_skip"):
        BehaviorSequences(_episodes(), frame_skip=0)
    bad = _episodes(1, ("a",))
    bad[0]["actions"] = bad[0]["actions"][:-2]
    with pytest.raises(BehaviorDataError, match=r"\(T\+1, d\)"):
        BehaviorSequences(bad)
    with pytest.raises(BehaviorDataError, match="offset"):
        BehaviorSequences(_episodes(1, ("a",))).frames(0, 4)


# -- stage-1 losses -----------------------------------------------------------------------------------


def test_supcon_prefers_clustered_labels_and_matches_the_formula():
    labels = torch.tensor([0, 0, 1, 1])
    clustered = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.1, 0.9]])
    mixed = clustered[[0, 2, 1, 3]]
    assert supervised_contrastive_loss(clustered, labels, 0.1) < supervised_contrastive_loss(mixed, labels, 0.1)
    z = torch.nn.functional.normalize(torch.randn(4, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    sims = z @ z.T / 0.5
    expected = []
    for i in range(4):
        others = [k for k in range(4) if k != i]
        denom = torch.logsumexp(sims[i, others], 0)
        pos = [p for p in others if labels[p] == labels[i]]
        expected.append(-sum(sims[i, p] - denom for p in pos) / len(pos))
    assert torch.allclose(supervised_contrastive_loss(z, labels, 0.5), torch.stack(expected).mean(), atol=1e-6)


def test_temporal_infonce_ignores_padding_and_matches_the_formula():
    z = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(1))
    mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
    z2 = z.clone()
    z2[1, 3:] = 100.0
    a, b = temporal_infonce_loss(z, mask, 0.2), temporal_infonce_loss(z2, mask, 0.2)
    assert torch.allclose(a, b)
    zn = torch.nn.functional.normalize(z, dim=-1)
    terms = []
    for bi, n in ((0, 5), (1, 3)):
        s = zn[bi, :n] @ zn[bi, :n].T / 0.2
        terms.append(torch.logsumexp(s, 1) - torch.diagonal(s))
    assert torch.allclose(a, torch.cat(terms).mean(), atol=1e-6)


def test_ema_update_moves_the_target_by_one_minus_decay():
    t, o = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = t.weight.detach().clone()
    ema_update(t, o, 0.99)
    assert torch.allclose(t.weight, 0.99 * before + 0.01 * o.weight)


def test_stage1_learns_is_deterministic_and_round_trips(trained, tmp_path):
    data, s1, _ = trained
    first, last = s1.log[0], s1.log[-1]
    assert last["action"] < first["action"] and last["latent"] < first["latent"]
    again = train_stage1(data, EMBED, _stage1_cfg())
    for (k, v), (_, w) in zip(s1.model.state_dict().items(), again.model.state_dict().items()):
        assert torch.equal(v, w), k
    back = load_stage1(save_stage1(s1, tmp_path / "s1"))
    for (k, v), (_, w) in zip(s1.model.state_dict().items(), back.model.state_dict().items()):
        assert torch.equal(v, w), k
    assert back.stats["b"].act_mean.tolist() == s1.stats["b"].act_mean.tolist()
    with pytest.raises(match="batch_size"):
        _stage1_cfg(batch_size=1)
    with pytest.raises(match="frame_skip"):
        train_stage1(BehaviorSequences(_episodes(), frame_skip=2), EMBED, _stage1_cfg())


def test_prev_action_dropout_zeroes_whole_steps_and_trains_seeded(trained):
    from vlapro_envs.policies.stage1 import drop_prev_actions

    prev = torch.randn(64, 50, 4)
    out = drop_prev_actions(prev, 0.3, np.random.default_rng(0))
    dropped = (out == 0).all(-1)
    assert torch.equal(out[~dropped], prev[~dropped])  # kept steps are untouched, dropped ones zeroed whole
    assert 0.25 < dropped.float().mean() < 0.35
    assert torch.equal(out, drop_prev_actions(prev, 0.3, np.random.default_rng(0)))
    data, s1, _ = trained
    cfg = _stage1_cfg(prev_action_dropout=0.5)
    a, b = train_stage1(data, EMBED, cfg), train_stage1(data, EMBED, cfg)
    assert all(torch.equal(v, b.model.state_dict()[k]) for k, v in a.model.state_dict().items())  # seeded
    assert not all(torch.equal(v, s1.model.state_dict()[k]) for k, v in a.model.state_dict().items())
    assert Stage1Config.from_dict(cfg.to_dict()) == cfg
    for bad in (1.0, -0.1, True, "0.5"):
        with pytest.raises(match="prev_action_dropout"):
            _stage1_cfg(prev_action_dropout=bad)


def test_bank_holds_one_unit_key_per_demo(trained):
    data, s1, bank = trained
    assert len(bank) == len(data) and bank.tasks == data.task_names
    assert torch.allclose(bank.keys.norm(dim=1), torch.ones(len(bank)), atol=1e-5)
    assert bank.prototypes.shape == (len(data), 16)


# -- stage 2, online prior, policy --------------------------------------------------------------------


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_every_ablation_trains(trained, name):
    m = _model(trained, name, steps=40)
    assert m.log[-1]["loss"] < m.log[0]["loss"]
    assert ("prior_nll" in m.log[0]) == m.config.use_pbd
    assert (m.flow.config.proto_dim > 0) == m.config.use_vbe


def test_leave_one_out_retrieval_never_returns_the_demo_itself(trained):
    data, s1, bank = trained
    m = _model(trained, train=False)
    instr = EMBED(data.instructions)
    obs0 = torch.from_numpy(data.pooled.norm_obs(np.stack([o[0] for o in data.obs])))
    _, idx, w = m.retrieve(obs0, instr, exclude=torch.arange(len(data)))
    assert not (idx == torch.arange(len(data))[:, None]).any()
    assert torch.allclose(w.sum(1), torch.ones(len(data)))


def test_leave_task_out_prototypes_fuse_only_other_tasks(trained):
    from vlapro_envs.policies.stage2 import leave_task_out_prototypes

    data, _, bank = trained
    m = _model(trained, train=False, proto_task_out=0.5)
    instr = EMBED(data.instructions)
    obs0 = torch.from_numpy(data.pooled.norm_obs(np.stack([o[0] for o in data.obs])))
    own = torch.tensor([[t == r for r in bank.tasks] for t in data.task_names])
    z, idx, w = m.retrieve(obs0, instr, exclude=own)
    assert all(bank.tasks[j] != t for row, t in zip(idx.tolist(), data.task_names) for j in row)
    assert torch.allclose(w.sum(1), torch.ones(len(data)))
    for b in (0, len(data) - 1):  # eq. 6 over the other task's rows alone, one query at a time
        rows = torch.nonzero(~own[b]).flatten()
        sub = copy.copy(m)
        sub.bank = type(bank)(bank.config)
        sub.bank.add(bank.keys[rows], bank.prototypes[rows], [bank.tasks[int(r)] for r in rows])
        alone, _, _ = sub.retrieve(obs0[b:b + 1], instr[b:b + 1], K=3)
        assert torch.allclose(alone[0], z[b], atol=1e-6)
    assert torch.allclose(leave_task_out_prototypes(m, obs0, instr, data.task_names), z)
    feats = stage2_features(m, data, EMBED)
    assert torch.allclose(feats["z_proto_task_out"], z)
    assert "z_proto_task_out" not in stage2_features(_model(trained, train=False), data, EMBED)
    with pytest.raises(ValueError, match="bool mask"):
        m.retrieve(obs0, instr, exclude=own[:, :2])


def test_task_out_rows_read_the_other_tasks_prototypes(trained):
    from vlapro_envs.policies.stage2 import stage2_loss

    data, _, _ = trained
    idx = torch.arange(64)
    every = _model(trained, train=False, proto_task_out=1.0)  # q = 1: every row reads the leave-task-out prototype
    plain = _model(trained, train=False)
    plain.load_state_dict(every.state_dict())
    every.train(), plain.train()
    feats = stage2_features(every, data, EMBED)
    gen = torch.Generator().manual_seed(0)
    got = stage2_loss(every, feats, idx, gen)["loss"].detach()
    gen = torch.Generator().manual_seed(0)
    torch.rand(len(idx), generator=gen)  # the row draw q > 0 takes first
    want = stage2_loss(plain, {**feats, "z_proto": feats["z_proto_task_out"]}, idx, gen)["loss"].detach()
    assert float(got) == pytest.approx(float(want), rel=1e-6)
    gen = torch.Generator().manual_seed(0)
    torch.rand(len(idx), generator=gen)
    assert float(stage2_loss(plain, feats, idx, gen)["loss"].detach()) != pytest.approx(float(want), rel=1e-6)
    m = _model(trained, steps=20, proto_task_out=0.5)  # trains, and seeded: the same log twice
    assert m.log == _model(trained, steps=20, proto_task_out=0.5).log
    assert m.log != _model(trained, steps=20).log
    with pytest.raises(ConfigError, match="proto_task_out"):
        BehaviorVLAConfig(proto_task_out=1.5)
    with pytest.raises(ConfigError, match="proto_task_out"):
        BehaviorVLAConfig(use_vbe=False, proto_task_out=0.5)


@pytest.fixture(scope="module")
def trained_per_task():
    """The same data with a stage-1 VBE trained on per-task statistics (appendix B.1.1)."""
    torch.set_num_threads(1)
    data = BehaviorSequences(_episodes(), frame_skip=4)
    s1 = train_stage1(data, EMBED, _stage1_cfg(normalization="task"))
    return data, s1, build_prototype_bank(s1, data, EMBED)


@pytest.mark.parametrize("normalization", ["pooled", "task"])
def test_online_phase_steps_equal_the_offline_training_features(trained, trained_per_task, normalization):
    """The run-time prior (eq. 7 every k steps) sees exactly what stage 2 trained on (offset 0 rows)."""
    fixture = trained if normalization == "pooled" else trained_per_task
    data, s1, bank = fixture
    m = _model(fixture, train=False, K=1, normalization=normalization)
    feats = stage2_features(m, data, EMBED)
    i = 2  # an episode of task "a"
    online = OnlinePrior(m, EMBED, K=1)
    obs, act = data.obs[i], data.actions[i]
    online.begin(obs[:1], [data.instructions[i]], tasks=[data.task_names[i]])
    assert online.normalized_by == ["pooled" if normalization == "pooled" else "a"]
    rows = torch.nonzero(feats["episode"] == i).flatten()
    for f in data.frames(i, 0):
        z, prior = online.observe(obs[f:f + 1], None if f == 0 else act[f - 1:f])
        assert torch.allclose(z[0], feats["z_phase"][rows[f]], atol=1e-4)
        assert prior.mean.shape == (1, m.config.horizon, 4)


def test_policy_is_deterministic_per_seed_whatever_the_batch(trained):
    data, _, _ = trained
    m = _model(trained, steps=10)
    obs = np.stack([data.obs[0][0], data.obs[5][0]]).astype(np.float32)
    instr = [data.instructions[0], data.instructions[5]]
    pol = BehaviorVLAPolicy(m, EMBED)
    pol.reset(obs, instr, seeds=[7, 8])
    a = np.stack([pol.act(obs) for _ in range(6)])
    pol.reset(obs[1:], instr[1:], seeds=[8])
    b = np.stack([pol.act(obs[1:]) for _ in range(6)])
    np.testing.assert_allclose(a[:, 1], b[:, 0], atol=1e-5)
    assert np.abs(a).max() <= 1.0
    pol.reset(obs, instr, seeds=[7, 9])
    c = np.stack([pol.act(obs) for _ in range(6)])
    assert np.allclose(a[:, 0], c[:, 0], atol=1e-5) and not np.allclose(a[:, 1], c[:, 1])


@pytest.mark.parametrize("name", ["behaviorvla", "flow+pbd"])
def test_checkpoint_round_trip_gives_the_same_actions(trained, tmp_path, name):
    data, _, _ = trained
    m = _model(trained, name, steps=10)
    back = load_behavior_vla(save_behavior_vla(m, tmp_path / name))
    obs = np.stack([data.obs[3][0]]).astype(np.float32)
    out = []
    for model in (m, back):
        pol = BehaviorVLAPolicy(model, EMBED, guidance=0.5)
        pol.reset(obs, [data.instructions[3]], seeds=[1])
        out.append(np.stack([pol.act(obs) for _ in range(5)]))
    np.testing.assert_array_equal(out[0], out[1])
    assert not any(p.name.endswith((".pkl", ".pt", ".pth")) for p in (tmp_path / name).rglob("*"))


def test_config_errors_name_the_field(trained):
    with pytest.raises(ConfigError, match="replan"):
        BehaviorVLAConfig(replan=9, horizon=8)
    with pytest.raises(ConfigError, match="prior_keep"):
        BehaviorVLAConfig(prior_keep=1.5)
    data, _, _ = trained
    with pytest.raises(ConfigError, match="use_vbe"):
        BehaviorVLA(BehaviorVLAConfig(), obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled)
    m = _model(trained, train=False)
    with pytest.raises(ConfigError, match="K"):
        OnlinePrior(m, EMBED, K=len(m.bank) + 1)
    with pytest.raises(ConfigError, match="guidance"):
        BehaviorVLAPolicy(m, EMBED, guidance=-1.0)


# -- normalisation independent of retrieval -----------------------------------------------------------


def _run(m, data, i, tasks, steps=9, K=None):
    pol = BehaviorVLAPolicy(m, EMBED, K=K)
    pol.reset(data.obs[i][:1].astype(np.float32), [data.instructions[i]], seeds=[3], tasks=tasks)
    return np.stack([pol.act(data.obs[i][t:t + 1].astype(np.float32)) for t in range(steps)]), pol.online


@pytest.mark.parametrize("normalization", ["pooled", "task", "retrieved"])
def test_actions_do_not_depend_on_the_retrieved_prototypes_task(trained, trained_per_task, normalization):
    """Same prototypes, bank rows relabelled with the other task: only the 'retrieved' ablation changes."""
    fixture = trained if normalization == "pooled" else trained_per_task
    data, _, bank = fixture
    m = _model(fixture, steps=10, normalization=normalization, K=1)
    i = 0  # task "a"
    labels = list(bank.tasks)
    try:
        base, online = _run(m, data, i, ["a"])
        top1 = online.retrieved[0][0]
        bank.tasks = ["b" if t == "a" else "a" for t in labels]
        relabelled, online2 = _run(m, data, i, ["a"])
        assert online2.retrieved[0][0] != top1
    finally:
        bank.tasks = labels
    if normalization == "retrieved":
        assert online.normalized_by == [top1] and online2.normalized_by != online.normalized_by
        assert not np.allclose(base, relabelled)
    else:
        assert online.normalized_by == online2.normalized_by == ["pooled" if normalization == "pooled" else "a"]
        np.testing.assert_array_equal(base, relabelled)


@pytest.mark.parametrize("normalization", ["pooled", "task", "retrieved"])
def test_bank_order_does_not_change_the_actions(trained, trained_per_task, normalization):
    from vlapro_envs.memory.prototypes import PrototypeBank

    fixture = trained if normalization == "pooled" else trained_per_task
    data, _, bank = fixture
    m = _model(fixture, steps=10, normalization=normalization, K=3)
    base, _ = _run(m, data, 5, ["b"])
    perm = torch.randperm(len(bank), generator=torch.Generator().manual_seed(0))
    shuffled = PrototypeBank(bank.config)
    shuffled.add(bank.keys[perm], bank.prototypes[perm], [bank.tasks[j] for j in perm.tolist()])
    m.bank = shuffled
    got, _ = _run(m, data, 5, ["b"])
    np.testing.assert_allclose(got, base, atol=1e-5)


def test_per_task_normalisation_falls_back_to_pooled_where_the_task_is_unknown(trained_per_task):
    data, s1, _ = trained_per_task
    m = _model(trained_per_task, train=False, normalization="task", K=1)
    for tasks, want in ((None, "pooled"), (["unseen-task"], "pooled"), (["b"], "b")):
        _, online = _run(m, data, 0, tasks, steps=1)
        assert online.normalized_by == [want]
    assert m.vbe_stats("b") is s1.stats["b"] and m.vbe_stats(None) is s1.pooled


def test_normalisation_must_match_how_the_vbe_was_trained(trained, trained_per_task, tmp_path):
    with pytest.raises(ConfigError, match="normalization"):
        _model(trained, train=False, normalization="task")  # a pooled VBE
    with pytest.raises(ConfigError, match="normalization"):
        _model(trained_per_task, train=False, normalization="pooled")
    with pytest.raises(ConfigError, match="normalization"):
        BehaviorVLAConfig(normalization="per-prototype")
    with pytest.raises(match="normalization"):
        Stage1Config(normalization="retrieved")
    data, s1, _ = trained_per_task
    assert load_stage1(save_stage1(s1, tmp_path / "s1")).normalization == "task"


@pytest.mark.parametrize("name", ["behaviorvla", "flow+pbd"])
def test_detached_prior_keeps_the_flow_loss_out_of_the_pbd(trained, name):
    from vlapro_envs.policies.stage2 import stage2_loss

    data, _, _ = trained
    grads = {}
    for detach in (False, True):
        m = _model(trained, name, train=False, detach_prior=detach, prior_keep=1.0)
        feats = stage2_features(m, data, EMBED)
        losses = stage2_loss(m, feats, torch.arange(64), torch.Generator().manual_seed(0))
        losses["flow"].backward()
        upstream = [p for mod in (m.pbd, m.context) if mod is not None for p in mod.parameters()]
        grads[detach] = sum(float(p.grad.abs().sum()) for p in upstream if p.grad is not None)
        assert m.flow.prior_proj.weight.grad.abs().sum() > 0  # the flow's Proj still learns
    assert grads[False] > 0 and grads[True] == 0


def test_new_training_options_round_trip(trained, trained_per_task, tmp_path):
    m = _model(trained_per_task, steps=3, normalization="task", prior_scale_max=4.0, prior_keep=0.2,
               detach_prior=True, proto_task_out=0.5)
    back = load_behavior_vla(save_behavior_vla(m, tmp_path / "m"))
    assert back.config == m.config and back.flow.config.prior_scale_max == 4.0
    with pytest.raises(ConfigError, match="prior_scale_max"):
        BehaviorVLAConfig(prior_scale_max=-1.0)


def test_presets_name_the_size_that_produced_a_model(trained):
    import doctest

    import vlapro_envs.policies.behavior_config as bv
    from vlapro_envs.policies.behavior_config import BEHAVIOR_PRESETS, behavior_preset

    s1cfg, cfg = behavior_preset("paper")
    assert (s1cfg.vbe.n_layers, s1cfg.vbe.d_model, cfg.preset) == (8, 256, "paper")
    s1cfg, cfg = behavior_preset("small", use_vbe=False, steps=5)
    assert (s1cfg.vbe.n_layers, s1cfg.vbe.d_model, cfg.preset, cfg.use_vbe, cfg.steps) == (2, 64, "small", False, 5)
    assert all(p.budget for p in BEHAVIOR_PRESETS.values())
    with pytest.raises(ConfigError, match="preset"):
        behavior_preset("huge")
    with pytest.raises(ConfigError, match="L=2, D=64"):
        _model(trained, train=False, preset="small")  # this VBE is L=1, D=16
    m = _model(trained, train=False)
    assert (m.size["preset"], m.size["vbe_layers"], m.size["d_model"], m.size["stage2_steps"]) == (None, 1, 16, 30)
    res = doctest.testmod(bv)
    assert res.failed == 0 and res.attempted > 0


# -- the pixel vision stream --------------------------------------------------------------------------


def _pixel_episodes(**kw):
    eps = _episodes(**kw)
    rng = np.random.default_rng(5)
    for e in eps:
        n = len(e["observations"])
        e["observations"] = {"state": e["observations"],
                             "pixels": rng.integers(0, 255, size=(n, 16, 16, 3), dtype=np.uint8)}
    return eps


def test_pixel_sequences_keep_frames_aligned_with_states():
    eps = _pixel_episodes(n_per_task=1, tasks=("a",))
    data = BehaviorSequences(eps, frame_skip=4, pixels=True)
    assert data.image_shape == (16, 16)
    seq = data.sequence(0, 2)
    frames = eps[0]["observations"]["pixels"]
    np.testing.assert_array_equal(seq["pixels"], frames[seq["frames"]].transpose(0, 3, 1, 2))
    np.testing.assert_array_equal(seq["next_pixels"][0], frames[seq["frames"][0] + 4].transpose(2, 0, 1))
    b = data.batch([0, 0], offsets=[0, 3])
    assert b["pixels"].shape[:2] == b["obs"].shape[:2] and b["pixels"].dtype == np.uint8
    with pytest.raises(BehaviorDataError, match="pixels=True needs observations"):
        BehaviorSequences(_episodes(1, ("a",)), pixels=True)


def test_pixel_vbe_trains_and_its_online_steps_equal_the_offline_features():
    data = BehaviorSequences(_pixel_episodes(n_per_task=2), frame_skip=4, pixels=True)
    cfg = _stage1_cfg(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2, vision="pixels", cnn_width=4), steps=6)
    with pytest.raises(match="reads pixels"):
        train_stage1(BehaviorSequences(_episodes(2), frame_skip=4), EMBED, cfg)
    s1 = train_stage1(data, EMBED, cfg)
    assert s1.image_shape == (16, 16)
    bank = build_prototype_bank(s1, data, EMBED)
    m = BehaviorVLA(_vla_cfg(K=1), obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled,
                    stage1=s1, bank=bank)
    feats = stage2_features(m, data, EMBED)
    online = OnlinePrior(m, EMBED, K=1)
    assert online.needs_pixels
    i = 1
    obs, act, px = data.obs[i], data.actions[i], data.pixels[i]
    with pytest.raises(ValueError, match="retrieval query reads the first frame"):  # a pixel VBE's query reads O_0's frame
        online.begin(obs[:1], [data.instructions[i]])
    online.begin(obs[:1], [data.instructions[i]], pixels=px[:1])
    assert online.normalized_by == ["pooled"]
    with pytest.raises(ValueError, match="reads pixels"):
        online.observe(obs[:1], None)
    rows = torch.nonzero(feats["episode"] == i).flatten()
    for f in data.frames(i, 0):
        z, _ = online.observe(obs[f:f + 1], None if f == 0 else act[f - 1:f], px[f:f + 1])
        assert torch.allclose(z[0], feats["z_phase"][rows[f]], atol=1e-4)


def test_docstring_examples_run():
    import doctest

    import vlapro_envs.policies._seeded
    import vlapro_envs.policies.behavior_data
    import vlapro_envs.policies.flow
    import vlapro_envs.policies.pbd
    import vlapro_envs.policies.vbe

    for module in (vlapro_envs.policies._seeded, vlapro_envs.policies.behavior_data, vlapro_envs.policies.vbe, vlapro_envs.policies.pbd, vlapro_envs.policies.flow):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.failed == 0 and result.attempted > 0, module.__name__
