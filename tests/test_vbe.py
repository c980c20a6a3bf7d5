"""BehaviorVLA's Visuomotor Behavior Encoder (vlapro_envs.policies.vbe): shapes, causality, eq. 7 step == forward."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.vbe import VBE, PhaseState, VBEConfig, prototype_mean, shift_actions

torch.set_num_threads(1)


def _seq(B=2, T=40, cfg=VBEConfig(), seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, cfg.obs_dim, generator=g), torch.randn(B, T, cfg.action_dim, generator=g)


def _run_steps(vbe, obs, prev, fused):
    state = vbe.init_state(obs.shape[0])
    zs = []
    for t in range(obs.shape[1]):
        z, state = vbe.step(state, obs[:, t], prev[:, t], fused=fused)
        zs.append(z)
    return torch.stack(zs, 1), state


def test_shapes_and_paper_config():
    cfg = VBEConfig(d_model=32)
    vbe = VBE(cfg, seed=0)
    obs, act = _seq(3, 7, cfg)
    out = vbe(obs, shift_actions(act))
    assert out.tokens.shape == (3, 7, 32)
    assert out.z_proto.shape == (3, 32) and out.z_phase.shape == (3, 32)
    assert torch.allclose(out.z_phase, out.tokens[:, -1])
    assert torch.allclose(out.z_proto, out.tokens.mean(1), atol=1e-6)
    p = VBEConfig.paper()
    assert (p.n_layers, p.d_model, p.d_state, p.d_conv, p.expand) == (8, 256, 16, 4, 2)
    # each stream of each block is a real mambapy layer
    from mambapy.mamba import ResidualBlock

    assert all(isinstance(m, ResidualBlock) for b in vbe.blocks for m in b.mamba)
    assert len(vbe.blocks) == cfg.n_layers and all(len(b.mamba) == 3 for b in vbe.blocks)


def test_shift_actions():
    act = torch.arange(6.0).view(1, 3, 2)
    assert shift_actions(act).tolist() == [[[0, 0], [0, 1], [2, 3]]]


def test_causal():
    cfg = VBEConfig(d_model=32)
    vbe = VBE(cfg, seed=0).eval()
    obs, prev = _seq(2, 20, cfg)
    obs2, prev2 = obs.clone(), prev.clone()
    obs2[:, 11:] += 5.0
    prev2[:, 11:] -= 3.0
    with torch.no_grad():
        a, b = vbe(obs, prev).tokens, vbe(obs2, prev2).tokens
    assert torch.equal(a[:, :11], b[:, :11]) or (a[:, :11] - b[:, :11]).abs().max() < 1e-6
    assert (a[:, 11:] - b[:, 11:]).abs().max() > 1e-3


@pytest.mark.parametrize("n_layers,d_model", [(2, 64), (8, 32)])
@pytest.mark.parametrize("fused", [False, True])
def test_step_equals_forward(n_layers, d_model, fused):
    cfg = VBEConfig(n_layers=n_layers, d_model=d_model)
    vbe = VBE(cfg, seed=0).eval()
    obs, act = _seq(2, 40, cfg)
    prev = shift_actions(act)
    with torch.no_grad():
        full = vbe(obs, prev)
        zs, state = _run_steps(vbe, obs, prev, fused)
    assert (zs - full.tokens).abs().max() < 1e-4
    assert state.t == 40 and torch.equal(state.z_phase, zs[:, -1])
    # O(1) state: its size does not grow with t
    assert len(state.h) == n_layers and state.h[0].shape == (3, 2, 2 * d_model, cfg.d_state)
    assert state.inputs[0].shape == (3, 2, 2 * d_model, cfg.d_conv - 1)


def test_step_with_grad_uses_mambapy_step():
    cfg = VBEConfig(d_model=16)
    vbe = VBE(cfg, seed=0)
    obs, act = _seq(1, 5, cfg)
    z, _ = _run_steps(vbe, obs, act, fused=None)  # grad on -> mambapy's step per stream
    z.sum().backward()
    assert vbe.blocks[0].mamba[0].mixer.in_proj.weight.grad is not None


def test_fused_engine_follows_weight_changes():
    cfg = VBEConfig(d_model=16)
    vbe = VBE(cfg, seed=0).eval()
    obs, act = _seq(1, 6, cfg)
    with torch.no_grad():
        _run_steps(vbe, obs, act, fused=True)
        vbe.blocks[0].mamba[1].mixer.out_proj.weight.mul_(1.5)
        full = vbe(obs, act).tokens
        zs, _ = _run_steps(vbe, obs, act, fused=True)
    assert (zs - full).abs().max() < 1e-4


def test_mask_and_padding():
    cfg = VBEConfig(d_model=32)
    vbe = VBE(cfg, seed=0).eval()
    obs, act = _seq(2, 12, cfg)
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[1, 7:] = False
    obs_pad = obs.clone()
    obs_pad[1, 7:] = 1e3  # garbage in the padding must not matter
    with torch.no_grad():
        out = vbe(obs_pad, act, mask)
        short = vbe(obs[1:, :7], act[1:, :7])
    assert (out.z_proto[1] - short.z_proto[0]).abs().max() < 1e-5
    assert (out.z_phase[1] - short.z_phase[0]).abs().max() < 1e-5
    assert torch.allclose(out.z_proto, prototype_mean(out.tokens, mask))
    bad = mask.clone()
    bad[0, 3] = False
    with pytest.raises(ValueError, match="prefix"):
        vbe(obs, act, bad)


def test_seeded_init_is_deterministic():
    a, b = VBE(VBEConfig(d_model=16), seed=3), VBE(VBEConfig(d_model=16), seed=3)
    c = VBE(VBEConfig(d_model=16), seed=4)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize("field,value", [("d_model", 0), ("n_layers", -1), ("d_state", 2.5),
                                         ("vision", "lidar"), ("n_heads", 5), ("d_conv", 1),
                                         ("expand", True)])
def test_bad_config_names_field(field, value):
    with pytest.raises(ConfigError) as e:
        VBEConfig(**{field: value})
    assert e.value.field == f"VBEConfig.{field}" and field in str(e.value)
    assert isinstance(e.value, ValueError)


def test_bad_inputs():
    vbe = VBE(VBEConfig(d_model=16), seed=0)
    with pytest.raises(ValueError, match="obs"):
        vbe(torch.randn(1, 3, 10), torch.randn(1, 3, 4))
    with pytest.raises(TypeError):
        vbe.step("state", torch.randn(1, 39), torch.randn(1, 4))
    with pytest.raises(ValueError, match="batch"):
        vbe.step(vbe.init_state(2), torch.randn(1, 39), torch.randn(1, 4))


def test_pixels_option():
    cfg = VBEConfig(d_model=16, vision="pixels", cnn_width=4)
    vbe = VBE(cfg, seed=0).eval()
    g = torch.Generator().manual_seed(0)
    pix = torch.randint(0, 256, (1, 6, 3, 32, 32), dtype=torch.uint8, generator=g)
    act = torch.randn(1, 6, 4, generator=g)
    with torch.no_grad():
        full = vbe(pix, act).tokens
        zs, _ = _run_steps(vbe, pix, act, fused=True)
    assert full.shape == (1, 6, 16) and (zs - full).abs().max() < 1e-4


def test_import_policies_stays_light():
    code = ("import sys, vlapro_envs.policies as policies; assert 'torch' not in sys.modules; "
            "assert 'VBE' in dir(policies)")
    subprocess.run([sys.executable, "-c", code], check=True)
    import vlapro_envs.policies

    assert vlapro_envs.policies.VBE is VBE and vlapro_envs.policies.PhaseState is PhaseState


@pytest.mark.parametrize("fused", [False, True])
def test_step_leaves_input_state_untouched(fused):
    cfg = VBEConfig(d_model=16)
    vbe = VBE(cfg, seed=0).eval()
    obs, act = _seq(1, 4, cfg)
    with torch.no_grad():
        _, s = _run_steps(vbe, obs, act, fused)
        z1, _ = vbe.step(s, obs[:, 0], act[:, 0], fused=fused)
        z2, _ = vbe.step(s, obs[:, 0], act[:, 0], fused=fused)
    assert torch.equal(z1, z2)
