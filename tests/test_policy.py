"""Base policy (vlapro_envs.policies.base) and VLA-Pro Algorithm 1 training loops (vlapro_envs.policies.train)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from vlapro_envs.errors import ConfigError
from vlapro_envs.memory import LoRAAdapter, attach
from vlapro_envs.memory.embedders import FunctionEmbedder
from vlapro_envs.policies.base import (
    BasePolicy,
    InstructionEncoder,
    PolicyConfig,
    PolicyConfigError,
    PolicyRunner,
    load_policy,
    save_policy,
)
from vlapro_envs.policies.data import DemoWindows
from vlapro_envs.policies.train import (
    LoRATrainConfig,
    TrainConfig,
    TrainingError,
    chunk_loss,
    cosine_with_warmup,
    init_from_base,
    merge_adapter,
    pretrain_backbone,
    residual_memory,
    train_base_lora,
    train_task_lora,
)
from vlapro_envs.memory.lora import make_lora

H = 4
SMALL = PolicyConfig(hidden=(32, 32), horizon=H, language_dim=8, dropout=0.0)


def _hash_vec(text: str, dim: int = 384) -> np.ndarray:
    seed = int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)
    return np.random.default_rng(seed).normal(size=dim)


HASH = FunctionEmbedder(lambda texts: [_hash_vec(t) for t in texts], id="test-hash")


def _episodes(task: str, n: int = 3, T: int = 12, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        obs = rng.normal(size=(T + 1, 39))
        obs[:, 11:18] = 0.0  # a zero-padded slot
        out.append({"observations": obs, "actions": np.tanh(rng.normal(size=(T, 4))).astype(np.float32),
                    "task": task, "instruction": f"do {task} ({i % 2})"})
    return out


def _cfg(**kw) -> TrainConfig:
    base = dict(steps=30, batch_size=16, progress=False, log_every=10, lr=3e-3)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def windows():
    return DemoWindows(_episodes("a") + _episodes("b", seed=1), horizon=H)


@pytest.fixture(scope="module")
def encoder():
    return InstructionEncoder(HASH)


@pytest.fixture(scope="module")
def backbone(windows, encoder):
    policy, _ = pretrain_backbone(windows, policy_config=SMALL, train_config=_cfg(), encoder=encoder)
    return policy


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


# -- the model --------------------------------------------------------------------------------


def test_forward_shapes_and_history():
    p = BasePolicy(SMALL).eval()
    obs, lang = torch.randn(5, 39), torch.randn(5, 384)
    assert p(obs, lang).shape == (5, H, 4)
    hist = torch.stack([torch.randn(5, 39), obs], 1)
    assert torch.equal(p(hist, lang), p(obs, lang))  # reads the last observation


def test_bad_inputs_are_typed_errors():
    p = BasePolicy(SMALL)
    with pytest.raises(PolicyConfigError, match=r"obs must have shape \(B, 39\)"):
        p(torch.zeros(2, 38), torch.zeros(2, 384))
    with pytest.raises(PolicyConfigError, match=r"instruction embedding must have shape \(2, 384\)"):
        p(torch.zeros(2, 39), torch.zeros(3, 384))
    with pytest.raises(PolicyConfigError, match="pixels=False"):
        p(torch.zeros(2, 39), torch.zeros(2, 384), torch.zeros(2, 8, 8, 3))
    for kw, msg in (({"horizon": 0}, "horizon"), ({"hidden": ()}, "hidden"), ({"ignore_obs": (39,)}, "ignore_obs"),
                    ({"dropout": 1.0}, "dropout"), ({"obs_std_floor": 0}, "obs_std_floor")):
        with pytest.raises(PolicyConfigError, match=msg):
            PolicyConfig(**kw)
    with pytest.raises(ConfigError, match="unknown keys"):
        PolicyConfig.from_dict({"horizon": 4, "width": 3})
    assert issubclass(PolicyConfigError, ConfigError)


def test_body_is_linear_layers_lora_adapts():
    from vlapro_envs.memory.lora import linear_names

    names = linear_names(BasePolicy(SMALL))
    assert names == ["obs_in", "lang_in", "blocks.0", "blocks.1", "head"]


def test_quaternion_slots_are_ignored_and_std_floored():
    p = BasePolicy(SMALL).eval()
    data = np.random.default_rng(0).normal(size=(50, 39))
    data[:, 11:18] = 0.0
    p.fit_normalizer(data)
    kept = list(SMALL.kept_obs)
    assert torch.allclose(p.obs_std[[kept.index(i) for i in range(11, 18)]], torch.tensor(SMALL.obs_std_floor))
    obs, lang = torch.randn(3, 39), torch.randn(3, 384)
    other = obs.clone()
    other[:, 7:11] = torch.randn(3, 4)
    other[:, 25:29] = torch.randn(3, 4)
    assert torch.equal(p(obs, lang), p(other, lang))
    with pytest.raises(PolicyConfigError, match="NaN"):
        p.fit_normalizer(np.full((2, 39), np.nan))


def test_pixels_option():
    cfg = PolicyConfig(hidden=(16,), horizon=2, pixels=True, image_size=16, cnn_channels=(4, 8), pixel_dim=8)
    p = BasePolicy(cfg).eval()
    px = torch.randint(0, 255, (2, 24, 24, 3), dtype=torch.uint8)
    assert p(torch.zeros(2, 39), torch.zeros(2, 384), px).shape == (2, 2, 4)
    assert "pix_in" in dict(p.named_modules())
    with pytest.raises(PolicyConfigError, match="pixels=True"):
        p(torch.zeros(2, 39), torch.zeros(2, 384))


def test_checkpoint_round_trip_exact(tmp_path, backbone):
    path = save_policy(backbone, tmp_path / "ckpt", extra={"note": "x"})
    assert sorted(f.name for f in path.iterdir()) == ["config.json", "model.safetensors"]
    loaded = load_policy(path)
    a, b = backbone.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert loaded.config == backbone.config
    assert not list(tmp_path.glob(".ckpt*"))  # atomic: no temporary left
    meta = json.loads((path / "config.json").read_text())
    meta["format"] = "other/9"
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyConfigError, match="format"):
        load_policy(path)
    with pytest.raises(FileNotFoundError, match="lacks"):
        load_policy(tmp_path / "missing")


# -- losses and schedule -------------------------------------------------------------------------


def test_chunk_loss_ignores_padded_steps():
    pred = torch.zeros(2, 3, 4)
    target = torch.ones(2, 3, 4)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    target_far = target.clone()
    target_far[~mask] = 100.0
    assert float(chunk_loss(pred, target, mask)) == pytest.approx(1.0)
    assert float(chunk_loss(pred, target_far, mask)) == pytest.approx(1.0)
    assert float(chunk_loss(pred, target_far, mask, "l1")) == pytest.approx(1.0)
    with pytest.raises(TrainingError, match="must be"):
        chunk_loss(pred, target, mask[:, :2])


def test_windows_mask_reaches_the_loss(windows):
    # the last window of an episode has one real action and H - 1 padded ones
    last = windows[11]
    assert last["action_mask"].tolist() == [True] + [False] * (H - 1)


def test_cosine_schedule_warms_up_then_decays():
    f = cosine_with_warmup(100, 0.2)
    vals = [f(s) for s in range(100)]
    assert vals[0] == pytest.approx(0.05) and vals[19] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(vals[20:], vals[21:]))
    assert vals[-1] < 0.01


def test_train_config_errors():
    with pytest.raises(TrainingError, match="steps"):
        TrainConfig(steps=0)
    with pytest.raises(TrainingError, match="loss"):
        TrainConfig(loss="huber")
    with pytest.raises(TrainingError, match="instruction_dropout"):
        TrainConfig(instruction_dropout=1.5)
    with pytest.raises(TrainingError, match="r must be"):
        LoRATrainConfig(r=0)


# -- training ------------------------------------------------------------------------------------


def test_pretraining_is_seeded_and_lowers_the_loss(windows, encoder, tmp_path):
    p1, r1 = pretrain_backbone(windows, policy_config=SMALL, train_config=_cfg(seed=3), encoder=encoder, out_dir=tmp_path / "b")
    p2, _ = pretrain_backbone(windows, policy_config=SMALL, train_config=_cfg(seed=3), encoder=encoder)
    p3, _ = pretrain_backbone(windows, policy_config=SMALL, train_config=_cfg(seed=4), encoder=encoder)
    s1, s2, s3 = p1.state_dict(), p2.state_dict(), p3.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert not all(torch.equal(s1[k], s3[k]) for k in s1)
    assert r1.log[-1]["loss"] < r1.log[0]["loss"]
    log = json.loads((tmp_path / "b" / "train_log.json").read_text())
    assert log["stage"] == "pretrain_backbone" and len(log["log"]) == 3 and log["config"]["train"]["betas"] == [0.9, 0.95]
    loaded = load_policy(tmp_path / "b")
    assert all(torch.equal(loaded.state_dict()[k], s1[k]) for k in s1)


def test_horizon_mismatch_is_refused(windows, encoder):
    with pytest.raises(TrainingError, match="horizon"):
        pretrain_backbone(windows, policy_config=PolicyConfig(horizon=H + 1), train_config=_cfg(), encoder=encoder)


def test_base_lora_trains_only_adapter_weights(backbone, windows, encoder, tmp_path):
    before = _state(backbone)
    model, result = train_base_lora(backbone, windows, config=LoRATrainConfig(r=2, alpha=2, train=_cfg()),
                                    encoder=encoder, out_dir=tmp_path / "base")
    after = backbone.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # the backbone object is untouched
    inner = model.base_model.model
    for name, p in inner.named_parameters():
        if "lora_" in name:
            assert p.requires_grad
        else:
            assert not p.requires_grad
            key = name.replace(".base_layer", "")
            assert torch.equal(p, before[key]), name  # frozen copy equals the backbone
    ad = LoRAAdapter.from_dir(tmp_path / "base")
    assert set(ad.layers) == {"obs_in", "lang_in", "blocks.0", "blocks.1", "head"}
    assert any(float(l.B.abs().sum()) > 0 for l in ad.layers.values())  # B moved from its zero init
    assert (tmp_path / "base" / "train_log.json").is_file() and result.final_loss > 0


def test_base_lora_is_seeded(backbone, windows, encoder):
    cfg = LoRATrainConfig(r=2, alpha=2, train=_cfg(seed=5))
    a = LoRAAdapter.coerce(train_base_lora(backbone, windows, config=cfg, encoder=encoder)[0]).state_dict()
    b = LoRAAdapter.coerce(train_base_lora(backbone, windows, config=cfg, encoder=encoder)[0]).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("task_rank", [2, 4])
def test_task_lora_starts_from_the_base_lora(backbone, windows, encoder, task_rank):
    base, _ = train_base_lora(backbone, windows, config=LoRATrainConfig(r=2, alpha=2, train=_cfg()), encoder=encoder)
    fresh = make_lora(backbone, r=task_rank, alpha=3.0)
    init_from_base(fresh, base)
    base.eval(), fresh.eval()
    obs, lang = torch.randn(6, 39), torch.randn(6, 384)
    with torch.no_grad():
        torch.testing.assert_close(fresh(obs, lang), base(obs, lang), rtol=1e-5, atol=1e-6)
    with pytest.raises(TrainingError, match="rank 1 is below"):
        init_from_base(make_lora(backbone, r=1, alpha=1.0), base)


def test_task_lora_fine_tunes_on_one_task(backbone, windows, encoder, tmp_path):
    base, _ = train_base_lora(backbone, windows, config=LoRATrainConfig(r=2, alpha=2, train=_cfg()),
                              encoder=encoder, out_dir=tmp_path / "base")
    one = DemoWindows(_episodes("a"), horizon=H)
    model, result = train_task_lora(backbone, tmp_path / "base", one, config=LoRATrainConfig(r=2, alpha=2, train=_cfg(steps=10)),
                                    encoder=encoder, out_dir=tmp_path / "task_a")
    ta, ba = LoRAAdapter.from_dir(tmp_path / "task_a"), LoRAAdapter.from_dir(tmp_path / "base")
    assert any(not torch.equal(ta.layers[n].B, ba.layers[n].B) for n in ta.layers)
    assert result.tasks == ["a"]
    with pytest.raises(TrainingError, match="one task"):
        train_task_lora(backbone, base, windows, config=LoRATrainConfig(r=2, alpha=2, train=_cfg()), encoder=encoder)


def test_residual_memory_on_the_merged_baseline_is_exact(backbone, windows, encoder):
    """Fusing residuals on backbone + base LoRA equals eq. 6 on the backbone."""
    base, _ = train_base_lora(backbone, windows, config=LoRATrainConfig(r=2, alpha=2, train=_cfg()), encoder=encoder)
    ta, _ = train_task_lora(backbone, base, DemoWindows(_episodes("a"), horizon=H),
                            config=LoRATrainConfig(r=2, alpha=4, train=_cfg(steps=10, seed=1)), encoder=encoder)
    tb, _ = train_task_lora(backbone, base, DemoWindows(_episodes("b", seed=1), horizon=H),
                            config=LoRATrainConfig(r=2, alpha=4, train=_cfg(steps=10, seed=2)), encoder=encoder)
    merged = merge_adapter(backbone, base)
    obs, lang = torch.randn(6, 39), torch.randn(6, 384)
    base.eval()
    with torch.no_grad():
        torch.testing.assert_close(merged(obs, lang), base(obs, lang), rtol=1e-5, atol=1e-5)
    res = {"a": residual_memory(ta, base), "b": residual_memory(tb, base)}
    assert res["a"].layers["head"].rank == 4
    handle = attach(merged, res)
    ref = {t: LoRAAdapter.coerce(m) for t, m in (("a", ta), ("b", tb))}
    ref_h = attach(backbone, ref)
    with torch.no_grad():
        with handle.fused({"a": 0.7, "b": 0.3}):
            got = merged(obs, lang)
        with ref_h.fused({"a": 0.7, "b": 0.3}):
            want = backbone(obs, lang)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
        ta.eval()
        with handle.fused({"a": 1.0}):
            torch.testing.assert_close(merged(obs, lang), ta(obs, lang), rtol=1e-4, atol=1e-5)
    handle.detach(), ref_h.detach()


# -- running -------------------------------------------------------------------------------------


class _Counting(torch.nn.Module):
    def __init__(self, policy):
        super().__init__()
        self.policy, self.config, self.calls = policy, policy.config, 0

    def forward(self, obs, lang):
        self.calls += 1
        return self.policy(obs, lang)


def test_runner_replans_every_chunk(backbone, encoder):
    counted = _Counting(backbone)
    runner = PolicyRunner(counted, encoder)
    obs = np.zeros(39)
    chunk = runner.plan(obs, "do a (0)")
    counted.calls = 0
    starts = []
    for _ in range(2 * H + 1):
        starts.append(runner.chunk_start)
        a = runner.act(obs, "do a (0)")
        assert a.shape == (4,) and np.all(np.abs(a) <= 1)
    assert counted.calls == 3 and starts == [True] + [False] * (H - 1) + [True] + [False] * (H - 1) + [True]
    runner.reset()
    assert np.allclose(runner.act(obs, "do a (0)"), np.clip(chunk[0], -1, 1))
    every2 = PolicyRunner(counted, encoder, replan_every=2)
    counted.calls = 0
    for _ in range(4):
        every2.act(obs, "do a (0)")
    assert counted.calls == 2
    ens = PolicyRunner(counted, encoder, temporal_ensemble=0.1)
    counted.calls = 0
    for _ in range(3):
        ens.act(obs, "do a (0)")
    assert counted.calls == 3
    with pytest.raises(PolicyConfigError, match="replan_every"):
        PolicyRunner(backbone, encoder, replan_every=H + 1)
    with pytest.raises(PolicyConfigError, match=r"obs must have shape \(39,\)"):
        runner.act(np.zeros(3), "x")


def test_instruction_encoder_caches_and_checks():
    calls = []

    def fn(texts):
        calls.append(list(texts))
        return [_hash_vec(t) for t in texts]

    enc = InstructionEncoder(FunctionEmbedder(fn, id="count"))
    a = enc(["x", "y", "x"])
    b = enc(["y"])
    assert a.shape == (3, 384) and torch.equal(a[1], b[0]) and len(calls) == 1
    assert torch.allclose(a.norm(dim=1), torch.ones(3))
    with pytest.raises(PolicyConfigError, match="list of instructions"):
        enc("x")
    with pytest.raises(PolicyConfigError, match="non-empty strings"):
        enc([""])


def test_import_policies_stays_light():
    code = "import sys, vlapro_envs.policies; print(sorted(m for m in ('torch', 'peft', 'minari') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
