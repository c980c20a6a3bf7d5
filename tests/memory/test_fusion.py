"""Fused LoRA: exact weighted sum of deltas (eq. 6), bit-exact deactivation, any module, peft parity."""

import copy

import numpy as np
import pytest
import torch
from torch import nn

from conftest import mlp, random_lora
from vlapro_envs.memory import (
    AdapterShapeError,
    FusionError,
    LoRAAdapter,
    UnknownTaskError,
    attach,
    reference_merged_weights,
)


def adapters_for(net, n=4, r=4):
    return {f"t{i}": LoRAAdapter.from_state_dict(random_lora(net, r=r, seed=i), lora_alpha=2 * r) for i in range(n)}


def with_weights(net, weights):
    ref = copy.deepcopy(net)
    for name, w in weights.items():
        ref.get_submodule(name).weight.data = w.to(torch.float32)
    return ref


@pytest.mark.parametrize("mode", ["factored", "merged"])
@pytest.mark.parametrize("batch_shape", [(1,), (5,), (2, 3)])
def test_fused_equals_explicit_weight_sum(mode, batch_shape):
    torch.manual_seed(0)
    net = mlp(16)
    ads = adapters_for(net)
    plain = copy.deepcopy(net)
    handle = attach(net, ads, mode=mode)
    alphas = {"t1": 0.6, "t3": 0.4}
    ref = with_weights(plain, reference_merged_weights(plain, ads, alphas))
    x = torch.randn(*batch_shape, 16)
    with torch.no_grad():
        handle.activate(alphas)
        assert (net(x) - ref(x)).abs().max().item() < 1e-5
        handle.deactivate()
        assert torch.equal(net(x), plain(x))


def test_weighted_sum_of_deltas_not_of_factors():
    net = mlp(8, depth=1)
    ads = adapters_for(net, n=2, r=2)
    handle = attach(net, ads)
    x = torch.randn(4, 8)
    lin0 = net[0]
    a, b = ads["t0"].layers["0"], ads["t1"].layers["0"]
    wrong = 0.5 * (a.B + b.B) @ (0.5 * (a.A + b.A)) * a.scaling  # LoraHub-style cross terms
    with torch.no_grad(), handle.fused({"t0": 0.5, "t1": 0.5}):
        y = net(x)
    right = x @ (lin0.weight + 0.5 * a.scaling * a.B @ a.A + 0.5 * b.scaling * b.B @ b.A).T + lin0.bias
    assert torch.allclose(y, right, atol=1e-5)
    assert not torch.allclose(y, x @ (lin0.weight + wrong).T + lin0.bias, atol=1e-3)


def test_context_manager_restores_and_nests():
    net = mlp()
    handle = attach(net, adapters_for(net))
    x = torch.randn(2, 16)
    base = net(x).detach()
    with handle.fused({"t0": 1.0}):
        y0 = net(x).detach()
        with handle.fused({"t2": 1.0}):
            assert not torch.equal(net(x), y0)
        assert torch.equal(net(x), y0) and handle.active == {"t0": 1.0}
    assert torch.equal(net(x), base) and handle.active == {}
    with pytest.raises(RuntimeError):
        with handle.fused({"t1": 0.5}):
            raise RuntimeError("chunk failed")
    assert torch.equal(net(x), base)


def test_retrieval_results_activate_and_empty_means_base(small_bank):
    net = mlp()
    handle = attach(net, small_bank)
    from conftest import state

    res = small_bank.retrieve(state("pick", "upright_cylindrical"), k=2)
    handle.activate(res)
    assert handle.active == {r.task: r.weight for r in res}
    handle.activate([])
    assert handle.active == {}


def test_detach_and_state_dict_untouched():
    net = mlp()
    keys = list(net.state_dict())
    x = torch.randn(3, 16)
    base = net(x).detach()
    handle = attach(net, adapters_for(net))
    assert list(net.state_dict()) == keys and all(isinstance(net[i], nn.Linear) for i in (0, 2, 4))
    with pytest.raises(FusionError, match="already attached"):
        attach(net, adapters_for(net))
    handle.activate({"t0": 1.0})
    handle.detach()
    assert "forward" not in net[0].__dict__ and torch.equal(net(x), base)
    with pytest.raises(FusionError, match="detached"):
        handle.activate({"t0": 1.0})
    attach(net, adapters_for(net))  # attachable again


def test_partial_targets_and_mixed_ranks():
    net = mlp()
    ads = {
        "first": LoRAAdapter.from_state_dict(random_lora(net, r=2, seed=1, names={"0"}), lora_alpha=4),
        "last": LoRAAdapter.from_state_dict(random_lora(net, r=6, seed=2, names={"4"}), lora_alpha=3),
    }
    plain = copy.deepcopy(net)
    handle = attach(net, ads)
    assert handle.layer_names == ["0", "4"]
    alphas = {"first": 0.3, "last": 0.7}
    ref = with_weights(plain, reference_merged_weights(plain, ads, alphas))
    x = torch.randn(4, 16)
    with torch.no_grad(), handle.fused(alphas):
        assert (net(x) - ref(x)).abs().max().item() < 1e-5


def test_stable_baselines3_policy():
    import gymnasium
    import stable_baselines3

    model = stable_baselines3.PPO("MlpPolicy", gymnasium.make("Pendulum-v1"), device="cpu", n_steps=64, batch_size=64)
    policy = model.policy
    ads = {f"t{i}": LoRAAdapter.from_state_dict(random_lora(policy, r=2, seed=i), lora_alpha=4) for i in range(3)}
    plain = copy.deepcopy(policy)
    handle = attach(policy, ads)
    assert "mlp_extractor.policy_net.0" in handle.layer_names and "action_net" in handle.layer_names
    obs = np.array([[0.3, -0.2, 0.1]], dtype=np.float32)
    base_action, _ = model.predict(obs, deterministic=True)
    alphas = {"t0": 0.7, "t2": 0.3}
    ref = with_weights(plain, reference_merged_weights(plain, ads, alphas))
    t = torch.as_tensor(obs)
    with torch.no_grad(), handle.fused(alphas):
        fused_action, _ = model.predict(obs, deterministic=True)
        assert (policy.get_distribution(t).distribution.mean - ref.get_distribution(t).distribution.mean).abs().max() < 1e-5
        assert (policy.predict_values(t) - ref.predict_values(t)).abs().max() < 1e-5
    assert not np.array_equal(fused_action, base_action)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], base_action)


def test_matches_peft_and_peft_loads_our_adapter(tmp_path):
    from peft import PeftModel

    from vlapro_envs.memory import make_lora, save_adapter

    torch.manual_seed(0)
    net = mlp()
    pm = make_lora(net, r=4, alpha=8, init_lora_weights=False)
    save_adapter(pm, tmp_path / "peft_saved")
    ours = LoRAAdapter.from_dir(tmp_path / "peft_saved")
    ours.write(tmp_path / "rewritten")
    x = torch.randn(3, 16)
    with torch.no_grad():
        want = pm(x)
        handle = attach(net, {"task": ours})
        with handle.fused({"task": 1.0}):
            assert (net(x) - want).abs().max().item() < 1e-5
        handle.detach()
        reloaded = PeftModel.from_pretrained(copy.deepcopy(net), str(tmp_path / "rewritten"))
        assert (reloaded(x) - want).abs().max().item() < 1e-5


# ----------------------------------------------------------------- malformed inputs
def test_bad_activations_are_typed():
    net = mlp()
    handle = attach(net, adapters_for(net))
    with pytest.raises(FusionError, match="alpha for task 't0' must be finite, got nan"):
        handle.activate({"t0": float("nan")})
    with pytest.raises(FusionError, match="must be finite, got inf"):
        handle.activate({"t0": float("inf")})
    with pytest.raises(FusionError, match="must be a number, got 'x'"):
        handle.activate({"t0": "x"})
    with pytest.raises(UnknownTaskError, match="task 'nope' is not in the attached bank"):
        handle.activate({"nope": 1.0})
    assert handle.active == {}


def test_adapter_for_another_architecture():
    net = mlp(16)
    other = adapters_for(mlp(8))
    with pytest.raises(AdapterShapeError, match=r"layer '0' is Linear\(16, 16\); the adapter has A \(4, 8\)"):
        attach(net, other)
    conv = nn.Sequential(nn.Conv2d(1, 1, 1))
    bad = {"t": LoRAAdapter.from_state_dict({"0.lora_A.weight": torch.ones(1, 1), "0.lora_B.weight": torch.ones(1, 1)}, lora_alpha=1)}
    with pytest.raises(AdapterShapeError, match="is a Conv2d, not an nn.Linear"):
        attach(conv, bad)
    with pytest.raises(AdapterShapeError, match="'missing' does not exist"):
        attach(net, {"t": LoRAAdapter.from_state_dict({"missing.lora_A.weight": torch.ones(1, 16),
                                                        "missing.lora_B.weight": torch.ones(16, 1)}, lora_alpha=1)})
    with pytest.raises(FusionError, match="mode must be"):
        attach(net, adapters_for(net), mode="lazy")


def test_gradients_flow_through_the_fused_forward():
    net = mlp()
    handle = attach(net, adapters_for(net))
    x = torch.randn(3, 16, requires_grad=True)
    with handle.fused({"t0": 0.5, "t1": 0.5}):
        net(x).sum().backward()
    assert x.grad is not None and net[0].weight.grad.abs().sum() > 0


def test_narrow_layers_merge_at_activation_and_square_layers_stay_factored():
    """A narrow layer (delta at most twice its factors) runs its fused weight W + sum_j alpha_j D_j,
    a square one the factored path; both equal the explicit weight sum, per sample too, and a
    narrow layer follows its weight when it changes in place or needs gradients."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 2))  # square, then narrow (r=4)
    ads = adapters_for(net)
    plain = copy.deepcopy(net)
    handle = attach(net, ads)
    alphas = {"t1": 0.6, "t3": 0.4}
    x = torch.randn(5, 64)
    with torch.no_grad():
        handle.activate(alphas)
        square, narrow = handle._slots
        assert square.W is None and narrow.W is not None  # which path each layer takes
        ref = with_weights(plain, reference_merged_weights(plain, ads, alphas))
        assert (net(x) - ref(x)).abs().max().item() < 1e-5
        per = [alphas, {"t0": 1.0}, {}, alphas, {"t2": 0.3, "t1": 0.7}]
        handle.activate_batch(per)
        assert narrow.W is None  # per-sample sets: factored with per-row scales
        for i, a in enumerate(per):
            ref_i = with_weights(plain, reference_merged_weights(plain, ads, a)) if a else plain
            assert (net(x)[i] - ref_i(x[i])).abs().max().item() < 1e-5
        handle.activate_batch([alphas] * 5)  # one set for all: the single-set forward, batch still checked
        assert narrow.W is not None and (net(x) - ref(x)).abs().max().item() < 1e-5
        with pytest.raises(FusionError, match="5 samples' weights"):
            net(x[:3])
        handle.activate(alphas)
        net[2].weight.mul_(2.0)  # changed in place after activation: the merged weight is stale
        plain[2].weight.mul_(2.0)
        ref = with_weights(plain, reference_merged_weights(plain, ads, alphas))
        assert (net(x) - ref(x)).abs().max().item() < 1e-5
        handle.activate(alphas)  # merged again for the new weight
        assert narrow.W is not None
    out = net(x)  # gradients needed: the factored path, so the narrow layer's weight gets its gradient
    out.sum().backward()
    assert net[2].weight.grad is not None and net[2].weight.grad.abs().sum() > 0
    assert (out.detach() - ref(x)).abs().max().item() < 1e-5
    handle.deactivate()
    with torch.no_grad():
        assert torch.equal(net(x), plain(x))


def test_mixed_sets_batch_equals_each_row_activated_alone():
    """activate_batch with different sets per row (one memory, pairs, k=3, empty, the same set written in
    another key order) gives, row by row, what activate() of that row's set gives on that row alone; in
    eval (no_grad) and with gradients, whose input and weight gradients are the rows' summed."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(6, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 3))
    ads = adapters_for(net, n=5, r=4)
    handle = attach(net, ads)
    handle.activate({"t0": 1.0})  # the reference takes both paths: narrow layers merged, the square one factored
    assert [s.W is not None for s in handle._slots] == [True, False, True]
    rng = np.random.default_rng(0)
    tasks = list(ads)
    for trial in range(4):
        per = []
        for i in range(9):
            k = [1, 2, 3, 0, 2][(i + trial) % 5]
            chosen = rng.choice(tasks, size=k, replace=False)
            w = rng.dirichlet(np.ones(k)) if k else []
            per.append({str(t): float(a) for t, a in zip(chosen, w)})
        per[-1] = dict(reversed(list(per[0].items())))  # an equal set, other key order
        x = torch.randn(len(per), 6)
        with torch.no_grad():
            want = []
            for i, a in enumerate(per):
                handle.activate(a)
                want.append(net(x[i : i + 1]))
            want = torch.cat(want)
            handle.activate_batch(per)
            got = net(x)
        assert handle.active_batch == per and handle.active == {}
        assert (got - want).abs().max().item() < 1e-5
        # gradients: same outputs, and input / weight gradients equal the rows' own, summed
        xg = x.clone().requires_grad_(True)
        net.zero_grad()
        out = net(xg)
        assert out.requires_grad and (out.detach() - want).abs().max().item() < 1e-5
        out.square().sum().backward()
        grads = [p.grad.clone() for p in net.parameters()]
        net.zero_grad()
        xr = x.clone().requires_grad_(True)
        for i, a in enumerate(per):
            handle.activate(a)
            net(xr[i : i + 1]).square().sum().backward()
        assert (xg.grad - xr.grad).abs().max().item() < 1e-4
        for g, p in zip(grads, net.parameters()):
            assert (g - p.grad).abs().max().item() < 1e-4 * max(1.0, p.grad.abs().max().item())
        handle.deactivate()
    plain = copy.deepcopy(net)
    handle.detach()
    with torch.no_grad():
        assert torch.equal(net(x), plain(x))


def test_batch_alphas_are_checked_like_single_sets():
    net = mlp()
    handle = attach(net, adapters_for(net))
    for bad, msg in [({"t0": float("nan")}, "must be finite"), ({"t0": float("inf")}, "must be finite"),
                     ({"t0": 2e3}, r"\|alpha\| <= 1000"), ({"t0": True}, "must be a number"),
                     ({"t0": "0.5"}, "must be a number"), ({"nope": 0.5}, "not in the attached bank")]:
        with pytest.raises((FusionError, UnknownTaskError), match=msg):
            handle.activate_batch([{"t1": 1.0}, bad])
        with pytest.raises((FusionError, UnknownTaskError), match=msg):
            handle.activate(bad)
    handle.activate_batch([{"t1": 1}, {"t2": np.float32(0.5)}])  # ints and numpy scalars are numbers
    assert handle.active_batch == [{"t1": 1.0}, {"t2": 0.5}]
