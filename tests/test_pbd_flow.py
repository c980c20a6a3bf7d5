"""BehaviorVLA's PBD (eq. 8-10, 20) and geometry-guided flow policy (eq. 11-12, 18-19)."""

import json
import math

import pytest
import torch

from vlapro_envs.errors import ConfigError
from vlapro_envs.policies.flow import FlowConfig, FlowPolicy, prior_mask, time_embedding
from vlapro_envs.policies.pbd import (GaussianPrior, PBDConfig, PhaseBehaviorDecoder,
                          prior_nll)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # the training tests are tiny; one thread is faster than contending for shared cores
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _pbd(**kw):
    cfg = dict(d_model=16, horizon=4, action_dim=2, n_heads=2, hidden=64)
    cfg.update(kw)
    return PhaseBehaviorDecoder(PBDConfig(**cfg), seed=0)


def _flow_cfg(**kw):
    cfg = dict(obs_dim=39, instruction_dim=8, horizon=4, action_dim=2, hidden=64, n_layers=2)
    cfg.update(kw)
    return FlowConfig(**cfg)


def _inputs(B=3, proto_dim=0, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, 39, generator=g)
    instr = torch.randn(B, 8, generator=g)
    z = torch.randn(B, proto_dim, generator=g) if proto_dim else None
    return obs, instr, z


# ----------------------------------------------------------------------------- PBD


def test_pbd_shapes_and_attention():
    pbd = _pbd()
    z_proto, z_phase = torch.randn(5, 16), torch.randn(5, 16)
    M = pbd.anchors(z_proto)
    assert M.shape == (5, 4, 16)
    c, w = pbd.context(z_phase, M, return_attention=True)
    assert c.shape == (5, 16) and w.shape == (5, 4)
    assert torch.allclose(w.sum(-1), torch.ones(5), atol=1e-6) and (w >= 0).all()
    prior, w2 = pbd(z_proto, z_phase, return_attention=True)
    assert isinstance(prior, GaussianPrior)
    assert prior.mean.shape == prior.log_var.shape == (5, 4, 2)
    assert torch.allclose(w, w2)
    assert torch.allclose(prior.scale, torch.exp(0.5 * prior.log_var))
    assert torch.allclose(pbd(z_proto, z_phase).mean, prior.mean)


def test_pbd_anchors_use_positional_table():
    # eq. 8: the same prototype gives different anchors at different chunk positions via P_pos
    pbd = _pbd()
    with torch.no_grad():
        for p in pbd.generator.parameters():
            p.zero_()
    M = pbd.anchors(torch.randn(2, 16))
    assert torch.allclose(M[0], pbd.pos) and torch.allclose(M[1], pbd.pos)


def test_pbd_seed_reproducible_and_rng_untouched():
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a, b = _pbd(), _pbd()
    after = torch.rand(1)
    assert torch.equal(before, after)  # fork_rng: building with a seed leaves the global RNG
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)


def test_pbd_log_var_bounded():
    pbd = _pbd(log_var_min=-3.0, log_var_max=1.0)
    prior = pbd(torch.randn(4, 16) * 100, torch.randn(4, 16) * 100)
    assert (prior.log_var >= -3.0).all() and (prior.log_var <= 1.0).all()


def test_pbd_shape_errors():
    pbd = _pbd()
    with pytest.raises(ValueError, match=r"z_proto must have shape \('B', 16\), got \(2, 15\)"):
        pbd(torch.randn(2, 15), torch.randn(2, 16))
    with pytest.raises(ValueError, match=r"z_phase must have shape \(2, 16\), got \(3, 16\)"):
        pbd(torch.randn(2, 16), torch.randn(3, 16))
    with pytest.raises(ValueError, match="anchors"):
        pbd.context(torch.randn(2, 16), torch.randn(2, 5, 16))


@pytest.mark.parametrize("kw, name", [
    (dict(d_model=0), "d_model"), (dict(horizon=2.0), "horizon"), (dict(n_heads=3), "n_heads"),
    (dict(hidden=True), "hidden"), (dict(log_var_min=float("nan")), "log_var_min"),
    (dict(log_var_min=1.0, log_var_max=0.0), "log_var_max"), (dict(action_dim=-1), "action_dim"),
])
def test_pbd_config_errors_name_field(kw, name):
    with pytest.raises(ConfigError) as ei:
        PBDConfig(**kw)
    assert ei.value.field == f"PBDConfig.{name}"
    assert isinstance(ei.value, ValueError)
    assert name in str(ei.value)
    assert ei.value.value == kw.get(name, ei.value.value) or math.isnan(ei.value.value)


def test_pbd_config_roundtrip():
    cfg = PBDConfig(d_model=32, horizon=6)
    assert PBDConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError) as ei:
        PBDConfig.from_dict({"bogus": 1})
    assert ei.value.value == ["bogus"] and "allowed" in str(ei.value)


def test_prior_nll_matches_torch_normal_and_ignores_masked_steps():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(3, 4, 2, generator=g)
    log_var = torch.randn(3, 4, 2, generator=g)
    acts = torch.randn(3, 4, 2, generator=g)
    prior = GaussianPrior(mean, log_var)
    normal = torch.distributions.Normal(mean, torch.exp(0.5 * log_var))
    ref = -normal.log_prob(acts).sum(dim=(1, 2)).mean()
    assert torch.allclose(prior_nll(prior, acts), ref, atol=1e-5)

    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    ref_m = -(normal.log_prob(acts).sum(-1) * mask).sum(-1).mean()
    assert torch.allclose(prior_nll(prior, acts, mask), ref_m, atol=1e-5)
    # whatever sits in the padded steps (NaN included) changes neither the value nor the grads
    junk = acts.clone()
    junk[~mask] = float("nan")
    m2 = mean.clone().requires_grad_(True)
    val = prior_nll(GaussianPrior(m2, log_var), junk, mask)
    val.backward()
    assert torch.allclose(val, ref_m, atol=1e-5)
    assert torch.isfinite(m2.grad).all()
    assert (m2.grad[~mask] == 0).all() and (m2.grad[mask] != 0).any()


def test_prior_nll_shape_errors():
    prior = GaussianPrior(torch.zeros(2, 4, 2), torch.zeros(2, 4, 2))
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 4, 2\).*got \(2, 4, 3\)"):
        prior_nll(prior, torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match=r"mask must have shape \(2, 4\).*got \(2, 3\)"):
        prior_nll(prior, torch.zeros(2, 4, 2), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="log_var"):
        prior_nll(GaussianPrior(torch.zeros(2, 4, 2), torch.zeros(2, 4)), torch.zeros(2, 4, 2))


def _phase_data(n, g):
    # z_phase encodes a progress scalar p; the expert chunk is a smooth function of p
    p = torch.rand(n, generator=g)
    freqs = torch.arange(1, 9, dtype=torch.float32)
    z_phase = torch.cat([torch.sin(p[:, None] * freqs), torch.cos(p[:, None] * freqs)], -1)
    k = torch.arange(4, dtype=torch.float32)
    target = 0.8 * torch.stack([torch.sin(3 * p[:, None] + 0.3 * k),
                                torch.cos(2 * p[:, None] - 0.2 * k)], -1)
    return z_phase, target


def test_pbd_nll_training_fits_phase_dependent_chunks():
    pbd = _pbd()
    g = torch.Generator().manual_seed(1)
    z_proto = torch.randn(1, 16, generator=g).expand(64, -1)
    z_phase, target = _phase_data(64, g)
    with torch.no_grad():
        prior0 = pbd(z_proto, z_phase)
        nll0 = prior_nll(prior0, target).item()
        err0 = (prior0.mean - target).pow(2).mean().item()
    opt = torch.optim.Adam(pbd.parameters(), lr=3e-3)
    for _ in range(150):
        loss = prior_nll(pbd(z_proto, z_phase), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        prior = pbd(z_proto, z_phase)
        nll = prior_nll(prior, target).item()
        err = (prior.mean - target).pow(2).mean().item()
        # unseen phases: the mean follows z_phase, it is not one average chunk
        z2, t2 = _phase_data(32, g)
        err2 = (pbd(z_proto[:32], z2).mean - t2).pow(2).mean().item()
    assert nll < nll0 - 20
    assert err < 0.05 * target.var().item() and err < 0.1 * err0
    assert err2 < 0.05 * t2.var().item()


# ---------------------------------------------------------------------------- flow


@pytest.mark.parametrize("kw, name", [
    (dict(obs_dim=0), "obs_dim"), (dict(horizon=1.5), "horizon"), (dict(proto_dim=-1), "proto_dim"),
    (dict(use_prior=1), "use_prior"), (dict(prior_keep=1.5), "prior_keep"),
    (dict(prior_keep=-0.1), "prior_keep"), (dict(guidance=float("inf")), "guidance"),
    (dict(euler_steps=0), "euler_steps"), (dict(time_dim=7), "time_dim"),
    (dict(n_layers=True), "n_layers"), (dict(prior_scale_max=0.0), "prior_scale_max"),
    (dict(prior_scale_max=float("nan")), "prior_scale_max"), (dict(prior_scale_max=True), "prior_scale_max"),
])
def test_flow_config_errors_name_field(kw, name):
    with pytest.raises(ConfigError) as ei:
        FlowConfig(**kw)
    assert isinstance(ei.value, ValueError)
    assert ei.value.field == f"FlowConfig.{name}" and name in str(ei.value)


def test_flow_config_json_roundtrip():
    cfg = FlowConfig(horizon=6, proto_dim=32, use_prior=True, prior_keep=0.3, guidance=0.7)
    assert FlowConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError) as ei:
        FlowConfig.from_dict({"horizn": 8})
    assert ei.value.value == ["horizn"] and "allowed" in str(ei.value)


def test_flow_shapes():
    pol = FlowPolicy(_flow_cfg(proto_dim=16, use_prior=True), seed=0)
    obs, instr, z = _inputs(3, 16)
    cond = pol.condition(obs, instr, z)
    assert cond.shape == (3, 64)
    a = torch.randn(3, 4, 2)
    mu = torch.randn(3, 4, 2)
    assert pol.embed(a, mu, 0.5).shape == (3, 64)
    assert pol.velocity(a, torch.rand(3), cond, mu, torch.ones(3)).shape == (3, 4, 2)
    assert pol.sample(obs, instr, z, mu, steps=3).shape == (3, 4, 2)
    assert time_embedding(torch.rand(3), 32).shape == (3, 32)
    loss = pol.loss(a, obs, instr, z, mu)
    assert loss.dim() == 0 and torch.isfinite(loss)


def test_flow_no_prior_has_no_proj_and_refuses_prior_mean():
    pol = FlowPolicy(_flow_cfg(use_prior=False), seed=0)
    assert pol.prior_proj is None
    assert not any("prior_proj" in n for n, _ in pol.named_parameters())
    obs, instr, _ = _inputs(2)
    mu = torch.zeros(2, 4, 2)
    with pytest.raises(ValueError, match="use_prior"):
        pol.sample(obs, instr, prior_mean=mu)
    with pytest.raises(ValueError, match="use_prior"):
        pol.loss(torch.zeros(2, 4, 2), obs, instr, prior_mean=mu)
    with pytest.raises(ValueError, match="use_prior"):
        pol.embed(torch.zeros(2, 4, 2), mu, 0.0)


def test_flow_z_proto_required_iff_proto_dim():
    obs, instr, z = _inputs(2, 16)
    with pytest.raises(ValueError, match="proto_dim=0"):
        FlowPolicy(_flow_cfg(), seed=0).condition(obs, instr, z)
    with pytest.raises(ValueError, match="required"):
        FlowPolicy(_flow_cfg(proto_dim=16), seed=0).condition(obs, instr, None)
    with pytest.raises(ValueError, match=r"z_proto must have shape \(2, 16\), got \(2, 8\)"):
        FlowPolicy(_flow_cfg(proto_dim=16), seed=0).condition(obs, instr, z[:, :8])


def test_flow_shape_errors():
    pol = FlowPolicy(_flow_cfg(use_prior=True), seed=0)
    obs, instr, _ = _inputs(2)
    with pytest.raises(ValueError, match=r"obs must have shape \('B', 39\), got \(2, 38\)"):
        pol.condition(obs[:, :38], instr)
    with pytest.raises(ValueError, match=r"instruction must have shape \(2, 8\), got \(3, 8\)"):
        pol.condition(obs, torch.zeros(3, 8))
    with pytest.raises(ValueError, match=r"actions must have shape \('B', 4, 2\), got \(2, 5, 2\)"):
        pol.loss(torch.zeros(2, 5, 2), obs, instr)
    with pytest.raises(ValueError, match=r"prior_mean must have shape \(2, 4, 2\)"):
        pol.sample(obs, instr, prior_mean=torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match=r"action_mask must have shape \(2, 4\)"):
        pol.loss(torch.zeros(2, 4, 2), obs, instr, action_mask=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"noise must have shape \(2, 4, 2\)"):
        pol.sample(obs, instr, noise=torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match=r"guidance must be a float or have shape \(2,\)"):
        pol.embed(torch.zeros(2, 4, 2), torch.zeros(2, 4, 2), torch.ones(3))
    with pytest.raises(ValueError, match="steps"):
        pol.sample(obs, instr, steps=0)


def test_set_normalizer_floors_std_and_is_used():
    pol = FlowPolicy(_flow_cfg(), seed=0)
    std = torch.ones(39)
    std[10:] = 0.0  # all-zero slots of the Meta-World state
    mean = torch.arange(39, dtype=torch.float32)
    pol.set_normalizer(mean, std)
    assert torch.equal(pol.obs_std[10:], torch.full((29,), 1e-2))
    assert torch.equal(pol.obs_mean, mean)
    assert "obs_mean" in pol.state_dict() and "obs_std" in pol.state_dict()
    _, instr, _ = _inputs(1)
    # the condition sees (obs - mean) / std: shifting obs and mean together changes nothing
    obs = torch.randn(1, 39)
    c1 = pol.condition(obs + mean, instr)
    pol.set_normalizer(torch.zeros(39), std)
    assert torch.allclose(pol.condition(obs, instr), c1, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"std must have shape \(39,\)"):
        pol.set_normalizer(mean, torch.ones(38))


def test_sample_deterministic_under_generator_and_noise():
    pol = FlowPolicy(_flow_cfg(), seed=0)
    obs, instr, _ = _inputs(3)
    a = pol.sample(obs, instr, generator=torch.Generator().manual_seed(7))
    b = pol.sample(obs, instr, generator=torch.Generator().manual_seed(7))
    c = pol.sample(obs, instr, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    noise = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(7))
    assert torch.equal(pol.sample(obs, instr, noise=noise), a)  # same draw as generator 7
    assert torch.equal(pol.sample(obs, instr, noise=noise), pol.sample(obs, instr, noise=noise))


def test_sample_is_euler_from_one_to_zero():
    pol = FlowPolicy(_flow_cfg(), seed=0)
    obs, instr, _ = _inputs(2)
    noise = torch.randn(2, 4, 2)
    with torch.no_grad():
        cond = pol.condition(obs, instr)
        a = noise.clone()
        for s in (1.0, 0.5):
            a = a - 0.5 * pol.velocity(a, torch.full((2,), s), cond)
    assert torch.allclose(pol.sample(obs, instr, noise=noise, steps=2), a, atol=1e-6)


def test_zero_guidance_equals_no_prior():
    pol = FlowPolicy(_flow_cfg(proto_dim=16, use_prior=True), seed=0)
    obs, instr, z = _inputs(3, 16)
    noise = torch.randn(3, 4, 2)
    mu = torch.randn(3, 4, 2)
    base = pol.sample(obs, instr, z, noise=noise)
    assert torch.equal(pol.sample(obs, instr, z, mu, guidance=0.0, noise=noise), base)
    assert torch.equal(pol.sample(obs, instr, z, mu, guidance=torch.zeros(3), noise=noise), base)
    a = torch.randn(3, 4, 2)
    assert torch.equal(pol.embed(a, mu, 0.0), pol.embed(a, None))
    assert torch.equal(pol.embed(a, mu, torch.zeros(3)), pol.embed(a, None))
    # non-zero guidance does use the prior, linearly in lambda (eq. 11)
    guided = pol.sample(obs, instr, z, mu, guidance=1.0, noise=noise)
    assert not torch.allclose(guided, base)
    e0, e1, e2 = pol.embed(a, None), pol.embed(a, mu, 1.0), pol.embed(a, mu, 2.0)
    assert torch.allclose(e2 - e0, 2 * (e1 - e0), atol=1e-5)
    # per-sample lambda: sample 0 guided, sample 1 not
    lam = torch.tensor([1.0, 0.0, 2.0])
    e = pol.embed(a, mu, lam)
    assert torch.allclose(e[0], e1[0]) and torch.equal(e[1], e0[1]) and torch.allclose(e[2], e2[2])
    # the config's guidance is the default
    pol2 = FlowPolicy(_flow_cfg(proto_dim=16, use_prior=True, guidance=0.0), seed=0)
    assert torch.equal(pol2.sample(obs, instr, z, mu, noise=noise), base)


def _proj_grad(prior_keep):
    pol = FlowPolicy(_flow_cfg(use_prior=True, prior_keep=prior_keep), seed=0)
    obs, instr, _ = _inputs(16)
    acts = torch.randn(16, 4, 2)
    mu = torch.randn(16, 4, 2, requires_grad=True)
    pol.loss(acts, obs, instr, prior_mean=mu, generator=torch.Generator().manual_seed(0)).backward()
    return pol, mu


def test_bernoulli_mask_gates_gradient_into_proj():
    pol, mu = _proj_grad(0.0)
    for p in pol.prior_proj.parameters():
        assert p.grad is None or torch.count_nonzero(p.grad) == 0
    assert mu.grad is None or torch.count_nonzero(mu.grad) == 0
    assert torch.count_nonzero(pol.action_embed.weight.grad) > 0
    pol, mu = _proj_grad(1.0)
    assert torch.count_nonzero(pol.prior_proj.weight.grad) > 0
    assert torch.count_nonzero(mu.grad) > 0  # prior_mean is used as given: not detached
    # p=0.5: about half the samples carry the prior; the rows of mu.grad say which
    pol, mu = _proj_grad(0.5)
    kept = (mu.grad.flatten(1).abs().sum(-1) > 0).sum().item()
    assert 2 <= kept <= 14


@pytest.mark.parametrize("keep", [0.2, 0.5, 0.8])
def test_prior_mask_keeps_p_and_spans_the_trained_scale(keep):
    """Eq. 19's m: Bernoulli(p) in {0, 1}; with prior_scale_max, zero with prob 1-p else U(0, max)."""
    g = torch.Generator().manual_seed(1)
    m = prior_mask(20000, keep, generator=g)
    assert set(m.unique().tolist()) <= {0.0, 1.0}
    assert abs(float(m.mean()) - keep) < 0.02
    m = prior_mask(20000, keep, 4.0, generator=g)
    on = m[m > 0]
    assert abs(len(on) / len(m) - keep) < 0.02
    assert float(on.max()) <= 4.0 and float(on.min()) < 0.1 and float(on.max()) > 3.9
    assert abs(float(on.mean()) - 2.0) < 0.1
    for lam in (0.5, 2.0, 3.5):  # every strength of the sweep has training mass around it
        assert ((on - lam).abs() < 0.25).float().mean() > 0.1


@pytest.mark.parametrize("scale_max", [None, 4.0])
def test_flow_loss_injects_the_prior_at_the_drawn_scales(scale_max, monkeypatch):
    """L_flow's eq. 11 embedding gets lambda = m from prior_mask: {0, 1}, or [0, max] with a range."""
    cfg = FlowConfig(obs_dim=3, instruction_dim=2, action_dim=2, horizon=4, hidden=16, n_layers=1, use_prior=True,
                     prior_keep=0.5, prior_scale_max=scale_max)
    pol = FlowPolicy(cfg, seed=0)
    seen = []
    embed = pol.embed
    monkeypatch.setattr(pol, "embed", lambda a, mu, g: seen.append(g) or embed(a, mu, g))
    pol.loss(torch.randn(4096, 4, 2), torch.randn(4096, 3), torch.randn(4096, 2), prior_mean=torch.randn(4096, 4, 2),
             generator=torch.Generator().manual_seed(0))
    (m,) = seen
    assert m.shape == (4096,) and abs(float((m > 0).float().mean()) - 0.5) < 0.05
    if scale_max is None:
        assert set(m.unique().tolist()) == {0.0, 1.0}
    else:
        on = m[m > 0]
        assert float(on.max()) <= 4.0 and float(on.max()) > 3.8 and ((on > 1.5) & (on < 2.5)).any()


def test_flow_loss_masks_padded_steps():
    pol = FlowPolicy(_flow_cfg(), seed=0)
    obs, instr, _ = _inputs(4)
    acts = torch.randn(4, 4, 2)
    mask = torch.ones(4, 4, dtype=torch.bool)
    mask[1, 2:] = False
    mask[3, 1:] = False
    junk = acts.clone()
    junk[~mask] = float("nan")
    l1 = pol.loss(acts, obs, instr, action_mask=mask, generator=torch.Generator().manual_seed(0))
    l2 = pol.loss(junk, obs, instr, action_mask=mask, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(l2) and torch.allclose(l1, l2)
    l3 = pol.loss(acts, obs, instr, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(l1, l3)
    # loss is deterministic under a generator
    l4 = pol.loss(acts, obs, instr, generator=torch.Generator().manual_seed(0))
    assert torch.equal(l3, l4)


def test_flow_training_fits_conditional_chunks():
    # the chunk is a deterministic function of the state; 300 Adam steps should learn it
    g = torch.Generator().manual_seed(1)
    n = 16
    obs = torch.randn(n, 39, generator=g)
    obs[:, 20:] = 0.0  # constant slots, like Meta-World's unused ones
    instr = torch.randn(1, 8, generator=g).expand(n, -1)
    W = torch.randn(39, 8, generator=g) * 0.3
    acts = torch.tanh(obs @ W).view(n, 4, 2)
    pol = FlowPolicy(_flow_cfg(), seed=0)
    pol.set_normalizer(obs.mean(0), obs.std(0))
    O, I, A = obs.repeat(8, 1), instr.repeat(8, 1), acts.repeat(8, 1, 1)
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 300)
    gen = torch.Generator().manual_seed(2)
    losses = []
    for _ in range(300):
        loss = pol.loss(A, O, I, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    start, end = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert end < 0.15 * start
    out = pol.sample(obs, instr, generator=torch.Generator().manual_seed(3))
    err = (out - acts).abs()
    assert err.mean() < 0.06 and err.max() < 0.35
    # an untrained policy is nowhere near
    fresh = FlowPolicy(_flow_cfg(), seed=0).sample(obs, instr,
                                                   generator=torch.Generator().manual_seed(3))
    assert (fresh - acts).abs().mean() > 5 * err.mean()
