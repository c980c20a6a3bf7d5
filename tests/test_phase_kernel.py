"""The native eq. 7 step (vlapro_envs.policies.phase_kernel, csrc/phase_step.cpp): exactness, int8 bound, contract."""

from __future__ import annotations

import os

import pytest
import torch

from vlapro_envs.policies.phase_kernel import NativePhaseStep, PhaseKernelUnavailable, load_extension, quantize_rows
from vlapro_envs.policies.vbe import PHASE_ENGINES, VBE, VBEConfig, shift_actions

torch.set_num_threads(1)


@pytest.fixture(scope="module", autouse=True)
def extension():
    try:
        return load_extension()
    except PhaseKernelUnavailable as e:  # a user's machine without a C++ compiler; never in CI
        if os.environ.get("CI"):
            raise
        pytest.skip(str(e))


def _seq(B, T, cfg, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, cfg.obs_dim, generator=g), shift_actions(torch.randn(B, T, cfg.action_dim, generator=g))


def _steps(vbe, obs, prev, engine):
    state = vbe.init_state(obs.shape[0])
    zs = []
    with torch.no_grad():
        for t in range(obs.shape[1]):
            z, state = vbe.step(state, obs[:, t], prev[:, t], engine=engine)
            zs.append(z)
    return torch.stack(zs, 1), state


# d_model 40 and d_state 8 take the kernel's non-multiple-of-16 tails
@pytest.mark.parametrize("cfg", [VBEConfig(d_model=32, n_layers=2), VBEConfig(d_model=40, n_layers=3, d_state=8),
                                 VBEConfig(d_model=48, n_layers=1, d_conv=2, expand=1, n_heads=3)])
def test_native_step_equals_forward(cfg):
    vbe = VBE(cfg, seed=0).eval()
    obs, prev = _seq(3, 30, cfg)
    with torch.no_grad():
        full = vbe(obs, prev).tokens
    zs, state = _steps(vbe, obs, prev, "native")
    assert (zs - full).abs().max() < 1e-4
    assert state.t == 30 and torch.equal(state.z_phase, zs[:, -1])
    fz, fstate = _steps(vbe, obs, prev, "fused")
    for a, b in zip(state.h + state.inputs, fstate.h + fstate.inputs):
        assert a.shape == b.shape and (a - b).abs().max() < 1e-4


def test_native_int8_stays_close_at_paper_size():
    cfg = VBEConfig.paper()
    vbe = VBE(cfg, seed=0).eval()
    obs, prev = _seq(2, 12, cfg)
    with torch.no_grad():
        full = vbe(obs, prev).tokens
    zs, _ = _steps(vbe, obs, prev, "native-int8")
    err = (zs - full).abs().max().item()
    cos = torch.nn.functional.cosine_similarity(zs, full, dim=-1).min().item()
    # measured here: max |diff| 0.03-0.04 on unit-variance tokens, cosine > 0.9999
    assert err < 0.1 and cos > 0.999, (err, cos)
    assert err > 1e-5  # it really runs the int8 weights
    eng = vbe.step_engine("native-int8")
    assert eng.weight_bytes < 0.35 * vbe.step_engine("native").weight_bytes


def test_quantize_rows_error_is_half_a_step():
    w = torch.randn(64, 48) * torch.logspace(-3, 1, 64).unsqueeze(1)
    q, s = quantize_rows(w)
    assert q.dtype == torch.int8 and s.shape == (64,) and q.abs().max() <= 127
    assert ((q.float() * s.unsqueeze(1) - w).abs() <= s.unsqueeze(1) / 2 + 1e-7).all()


def test_batched_envs_are_independent():
    cfg = VBEConfig(d_model=32, n_layers=2)
    vbe = VBE(cfg, seed=0).eval()
    obs, prev = _seq(4, 9, cfg)
    for engine in ("native", "native-int8"):
        together, _ = _steps(vbe, obs, prev, engine)
        alone = torch.cat([_steps(vbe, obs[i:i + 1], prev[i:i + 1], engine)[0] for i in range(4)])
        assert (together - alone).abs().max() < 1e-5, engine


def test_follows_weight_changes_and_leaves_state_untouched():
    cfg = VBEConfig(d_model=16)
    vbe = VBE(cfg, seed=0).eval()
    obs, prev = _seq(1, 6, cfg)
    _steps(vbe, obs, prev, "native")
    with torch.no_grad():
        vbe.blocks[0].mamba[2].mixer.in_proj.weight.mul_(1.3)
        full = vbe(obs, prev).tokens
    zs, state = _steps(vbe, obs, prev, "native")
    assert (zs - full).abs().max() < 1e-4
    before = [t.clone() for t in state.h + state.inputs]
    with torch.no_grad():
        z1, _ = vbe.step(state, obs[:, 0], prev[:, 0], engine="native")
        z2, _ = vbe.step(state, obs[:, 0], prev[:, 0], engine="native")
    assert torch.equal(z1, z2)
    assert all(torch.equal(a, b) for a, b in zip(before, state.h + state.inputs))


def test_restores_the_callers_float_mode():
    # the kernel flushes subnormals while it runs (the decaying SSM state) and must restore the mode
    torch.set_flush_denormal(False)
    cfg = VBEConfig(d_model=16)
    vbe = VBE(cfg, seed=0).eval()
    obs, prev = _seq(1, 2, cfg)
    _steps(vbe, obs, prev, "native")
    tiny = torch.tensor([1e-39]) * torch.tensor([1.0])
    assert tiny.item() != 0.0


def test_bad_engine_and_weights_raise_clear_errors():
    vbe = VBE(VBEConfig(d_model=16), seed=0).eval()
    obs, prev = _seq(1, 1, vbe.config)
    with pytest.raises(ValueError, match="engine must be one of"):
        vbe.step(vbe.init_state(1), obs[:, 0], prev[:, 0], engine="cuda")
    assert PHASE_ENGINES == ("mambapy", "fused", "native", "native-int8")
    with pytest.raises(ValueError, match="weights must be one of"):
        NativePhaseStep(vbe.fused_engine(), weights="int4")
    with pytest.raises(ValueError, match="batch mismatch"):
        with torch.no_grad():
            vbe.step(vbe.init_state(2), obs[:, 0], prev[:, 0], engine="native")


def test_state_of_another_size_is_refused():
    small, big = VBE(VBEConfig(d_model=16), seed=0).eval(), VBE(VBEConfig(d_model=32), seed=0).eval()
    obs, prev = _seq(1, 1, small.config)
    with torch.no_grad(), pytest.raises(RuntimeError, match="does not match this VBE's sizes"):
        small.step(big.init_state(1), obs[:, 0], prev[:, 0], engine="native")


def test_a_killed_builds_leftover_lock_is_cleared_and_the_build_is_serialised(tmp_path):
    import fcntl

    from vlapro_envs.policies.phase_kernel import _build_lock

    (tmp_path / "lock").write_text("")  # torch's baton, left by a build killed midway
    with _build_lock(tmp_path):
        assert not (tmp_path / "lock").exists()  # else cpp_extension.load would wait on it forever
        with open(tmp_path / ".build.flock") as other, pytest.raises(BlockingIOError):
            fcntl.flock(other.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # a second builder waits for this one
    with open(tmp_path / ".build.flock") as other:
        fcntl.flock(other.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # released on exit
