"""PhasePriorWrapper (BehaviorVLA sec. 3.2.2 / 3.3.1) on a real, tiny trained BehaviorVLA."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import vlapro_envs  # noqa: F401  (registers the VLAPro ids)
from vlapro_envs.memory.embedders import FunctionEmbedder
from vlapro_envs.policies.base import InstructionEncoder
from vlapro_envs.policies.behavior_vla import BehaviorVLA
from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
from vlapro_envs.policies.online_prior import OnlinePrior
from vlapro_envs.experiments.demos import load_demos, record_demos
from vlapro_envs.wrappers import PhasePriorWrapper

from behavior_support import hash_encoder, tiny_prior_models

torch.set_num_threads(1)

DIM = 16
TASK = "VLAPro/push-v0"


EMBED = hash_encoder(DIM)
"""Deterministic 16-dim pseudo-embeddings, so no model loads."""


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    episodes = []
    for task in ("reach", "push"):
        record_demos(task, n_episodes=2, root=root, progress=False)
        episodes += load_demos(task, root=root)
    return tiny_prior_models(episodes, EMBED, DIM)


class Recorder(gym.Wrapper):
    """Keeps every action the env below it receives."""

    def __init__(self, env):
        super().__init__(env)
        self.actions = []

    def step(self, action):
        self.actions.append(np.array(action, copy=True))
        return self.env.step(action)


class NoInstruction(gym.Wrapper):
    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        info.pop("instruction")
        return obs, info


def _actions(n, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, 4)).astype(np.float32)


def _reference(model, actions, seed, *, guidance=None):
    """OnlinePrior driven by hand on a bare env: per step (z_phase, mu_t, sigma_t, executed action)."""
    env = gym.make(TASK)
    obs, info = env.reset(seed=seed)
    op = OnlinePrior(model, EMBED)
    op.begin(obs[None].astype(np.float32), [info["instruction"]])
    z, prior = op.observe(obs[None].astype(np.float32), None)
    out = []
    for t, a in enumerate(actions):
        j = t % model.replan
        mu, sigma = prior.mean[0, j].numpy(), prior.scale[0, j].numpy()
        out.append((z[0].numpy(), mu, sigma))
        executed = a if guidance is None else np.clip(guidance * mu.astype(np.float64) + a, -1, 1).astype(np.float32)
        out[-1] += (executed,)
        obs, *_ = env.step(executed)
        if (t + 1) % model.replan == 0:
            z, prior = op.observe(obs[None].astype(np.float32), executed[None])
    j = len(actions) % model.replan
    out.append((z[0].numpy(), prior.mean[0, j].numpy(), prior.scale[0, j].numpy(), None))
    env.close()
    return out, op


def _rollout(env, actions, seed):
    obs, info = env.reset(seed=seed)
    seen, infos = [obs], [info]
    for a in actions:
        obs, _, _, _, info = env.step(a)
        seen.append(obs)
        infos.append(info)
    return seen, infos


# ------------------------------------------------------------------------------- content
def test_observation_matches_online_prior_driven_by_hand(trained):
    model, _ = trained
    assert model.replan == 4
    actions = _actions(13)
    ref, op = _reference(model, actions, seed=3)
    env = PhasePriorWrapper(gym.make(TASK), model, EMBED)
    assert list(env.observation_space.spaces) == ["observation", "z_phase", "prior_mean", "prior_scale"]
    seen, infos = _rollout(env, actions, seed=3)
    for t, (obs, info, (z, mu, sigma, _)) in enumerate(zip(seen, infos, ref)):
        assert env.observation_space.contains(obs), t
        np.testing.assert_allclose(obs["z_phase"], z, rtol=1e-6, atol=1e-6, err_msg=f"t={t}")
        np.testing.assert_allclose(obs["prior_mean"], mu, rtol=1e-6, atol=1e-6, err_msg=f"t={t}")
        np.testing.assert_allclose(obs["prior_scale"], sigma, rtol=1e-6, atol=1e-6, err_msg=f"t={t}")
        pp = info["phase_prior"]
        assert pp["step_in_chunk"] == t % 4 and pp["phase_step"] == (t % 4 == 0)
        assert pp["tasks"] == op.retrieved[0] and len(pp["tasks"]) == 3
        np.testing.assert_allclose(pp["weights"], op.weights[0].numpy(), rtol=1e-6)
        assert abs(sum(pp["weights"]) - 1) < 1e-5 and pp["weights"] == sorted(pp["weights"], reverse=True)
    # the phase state changes exactly at the phase steps (every replan = 4 env steps)
    changed = [not np.array_equal(seen[t]["z_phase"], seen[t - 1]["z_phase"]) for t in range(1, len(seen))]
    assert changed == [t % 4 == 0 for t in range(1, len(seen))]
    # within a chunk the prior moves along it (entry j, not always entry 0)
    assert not np.allclose(seen[1]["prior_mean"], seen[0]["prior_mean"])
    env.close()


def test_flat_observation_is_the_dict_concatenated(trained):
    model, _ = trained
    actions = _actions(6, seed=1)
    d_env = PhasePriorWrapper(gym.make(TASK), model, EMBED)
    f_env = PhasePriorWrapper(gym.make(TASK), model, EMBED, flat=True)
    assert f_env.observation_space.shape == (39 + model.d + 4 + 4,)
    assert f_env.observation_space.dtype == np.float32
    for d, f in zip(_rollout(d_env, actions, 2)[0], _rollout(f_env, actions, 2)[0]):
        assert f.dtype == np.float32 and f_env.observation_space.contains(f)
        want = np.concatenate([d["observation"].astype(np.float32), d["z_phase"], d["prior_mean"], d["prior_scale"]])
        np.testing.assert_array_equal(f, want)


def test_same_seed_same_observations(trained):
    model, _ = trained
    actions = _actions(9, seed=2)
    a = _rollout(PhasePriorWrapper(gym.make(TASK), model, EMBED, residual=True), actions, 7)[0]
    env = PhasePriorWrapper(gym.make(TASK), model, EMBED, residual=True)
    _rollout(env, _actions(5, seed=9), 1)  # an unrelated episode first: no state may leak
    b = _rollout(env, actions, 7)[0]
    c = _rollout(env, actions, 8)[0]
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert not np.array_equal(a[0]["observation"], c[0]["observation"])


def test_model_without_vbe_reads_the_frame_context(trained):
    model, _ = trained
    frame = BehaviorVLA(BehaviorVLAConfig(use_vbe=False, use_pbd=True, context_dim=8, steps=1, flow_hidden=8,
                                          pbd_hidden=8, progress=False), obs_dim=39, action_dim=4,
                        instruction_dim=DIM, pooled=model.pooled)
    with pytest.raises(ValueError, match="no VBE and no bank"):
        PhasePriorWrapper(gym.make(TASK), frame, EMBED, K=2)
    env = PhasePriorWrapper(gym.make(TASK), frame, EMBED)
    assert env.observation_space["z_phase"].shape == (8,)
    seen, infos = _rollout(env, _actions(5), 0)
    assert infos[0]["phase_prior"]["tasks"] == [] and infos[0]["phase_prior"]["weights"] == []
    assert all(env.observation_space.contains(o) for o in seen)
    assert not np.array_equal(seen[4]["z_phase"], seen[3]["z_phase"])


# ------------------------------------------------------------------------------- residual
def test_residual_executes_clipped_guided_prior_plus_action(trained):
    model, _ = trained
    g = 3.0  # large enough that some entries are clipped
    actions = _actions(11, seed=4)
    ref, _ = _reference(model, actions, seed=5, guidance=g)
    rec = Recorder(gym.make(TASK))
    env = PhasePriorWrapper(rec, model, EMBED, guidance=g, residual=True)
    assert env.action_space == rec.action_space
    seen, infos = _rollout(env, actions, seed=5)
    want = np.stack([r[3] for r in ref[:-1]])
    np.testing.assert_allclose(np.stack(rec.actions), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.stack([i["phase_prior"]["executed_action"] for i in infos[1:]]), want, atol=1e-6)
    assert (np.abs(want) == 1).any() and not np.allclose(want, actions)
    # the phase state was stepped with the executed action, not the policy's correction
    for obs, (z, mu, _, _) in zip(seen, ref):
        np.testing.assert_allclose(obs["z_phase"], z, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(obs["prior_mean"], mu, rtol=1e-6, atol=1e-6)


def test_residual_with_zero_guidance_is_the_plain_env(trained):
    model, _ = trained
    actions = _actions(9, seed=6)
    rec = Recorder(gym.make(TASK))
    res = PhasePriorWrapper(rec, model, EMBED, guidance=0.0, residual=True)
    plain = PhasePriorWrapper(gym.make(TASK), model, EMBED)
    r_obs = _rollout(res, actions, 4)[0]
    p_obs = _rollout(plain, actions, 4)[0]
    np.testing.assert_array_equal(np.stack(rec.actions), actions)
    for x, y in zip(r_obs, p_obs):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])


# ------------------------------------------------------------------------------- conformance
@pytest.mark.parametrize("flat", [False, True])
def test_env_checkers_pass(trained, flat):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    model, _ = trained
    env = PhasePriorWrapper(gym.make(TASK, max_episode_steps=50), model, EMBED, residual=True, flat=flat)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # wrapped-env advice, not failures
        check_env(env)  # env.spec is None (the model is live), so nothing is rebuilt from it
    sb3_check_env(env)
    assert env.spec is None
    assert env._saved_kwargs == {"guidance": 1.0, "residual": True, "flat": flat, "K": None,
                                 "phase_engine": "fused"}
    env.close()
    env.close()


def test_bad_arguments_raise_clear_errors(trained):
    model, no_pbd = trained
    env = gym.make(TASK)
    with pytest.raises(ValueError, match="needs the PBD.*use_pbd=False"):
        PhasePriorWrapper(env, no_pbd, EMBED)
    with pytest.raises(TypeError, match="BehaviorVLA, got str"):
        PhasePriorWrapper(env, "model", EMBED)
    for g in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=rf"guidance .*got {g!r}"):
            PhasePriorWrapper(env, model, EMBED, guidance=g)
    with pytest.raises(ValueError, match="guidance .*got True"):
        PhasePriorWrapper(env, model, EMBED, guidance=True)
    with pytest.raises(TypeError, match="flat must be a bool, got 1"):
        PhasePriorWrapper(env, model, EMBED, flat=1)
    with pytest.raises(TypeError, match="residual must be a bool, got 'yes'"):
        PhasePriorWrapper(env, model, EMBED, residual="yes")
    with pytest.raises(TypeError, match="embed must be a callable"):
        PhasePriorWrapper(env, model, "minilm")
    with pytest.raises(ValueError, match="K=99 exceeds"):
        PhasePriorWrapper(env, model, EMBED, K=99)
    with pytest.raises(ValueError, match="K must be .*got 0"):
        PhasePriorWrapper(env, model, EMBED, K=0)
    with pytest.raises(ValueError, match=r"observation space must be a Box of shape \(39,\)"):
        PhasePriorWrapper(gym.make("CartPole-v1"), model, EMBED)
    with pytest.raises(KeyError, match=r"info\['instruction'\].*'task'"):
        PhasePriorWrapper(NoInstruction(gym.make(TASK)), model, EMBED).reset(seed=0)
    wrong_dim = InstructionEncoder(FunctionEmbedder(lambda texts: [[1.0, 2.0, 3.0]] * len(texts), id="3d"))
    with pytest.raises(ValueError, match=r"shape \(1, 3\); the model needs \(1, 16\)"):
        PhasePriorWrapper(gym.make(TASK), model, wrong_dim).reset(seed=0)
    with pytest.raises(gym.error.ResetNeeded):
        PhasePriorWrapper(gym.make(TASK), model, EMBED).step(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
        res = PhasePriorWrapper(gym.make(TASK), model, EMBED, residual=True)
        res.reset(seed=0)
        res.step(np.zeros(3, np.float32))


def test_docstring_example_runs():
    import doctest

    import vlapro_envs.wrappers.phase_prior

    result = doctest.testmod(vlapro_envs.wrappers.phase_prior, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0


# ------------------------------------------------------------------------------- SB3
@pytest.mark.parametrize("flat,policy", [(True, "MlpPolicy"), (False, "MultiInputPolicy")])
def test_sb3_ppo_trains_a_seeded_correction_under_the_wrapper(trained, tmp_path, flat, policy):
    """SB3 PPO trains on the wrapper's flat and dict observations: its correction leaves zero, a rerun of
    the same seed gives the same weights, and the trained correction is what the env then executes."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    model, _ = trained

    def make_env():
        return Monitor(PhasePriorWrapper(gym.make(TASK, max_episode_steps=50), model, EMBED, residual=True,
                                         guidance=1.0, flat=flat), str(tmp_path / f"monitor_{flat}"))

    def train():
        ppo = PPO(policy, make_env(), n_steps=64, batch_size=32, n_epochs=2, seed=0, device="cpu", verbose=0,
                  tensorboard_log=None, policy_kwargs=dict(net_arch=[32, 32]))
        ppo.learn(total_timesteps=128)
        return ppo

    ppo, again = train(), train()
    assert ppo.num_timesteps == 128
    for (name, p), q in zip(ppo.policy.named_parameters(), again.policy.parameters()):
        assert torch.equal(p, q), name  # seeded through the wrapper: the same run
    env = make_env()
    obs, _ = env.reset(seed=2)
    correction, _ = ppo.predict(obs, deterministic=True)
    assert correction.shape == (4,) and np.abs(correction).max() > 0  # PPO's action head moved off zero
    mu = env.env.prior_action[0].astype(np.float64)  # the wrapper below Monitor executes clip(1.0 * mu + correction)
    _, _, _, _, info = env.step(correction)
    np.testing.assert_allclose(info["phase_prior"]["executed_action"], np.clip(mu + correction, -1, 1), atol=1e-6)
    env.close()


class _Bandit(gym.Env):
    """One-step episodes, a constant observation, reward ``-|a - 0.6|`` per action dimension: the best
    correction is +0.6 everywhere, which a zero correction (reward -1.2) and a random one (about -1.36) miss."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), -float(np.abs(np.asarray(action) - 0.6).sum()), True, False, {}


def test_ppo_learns_a_residual_correction_a_zero_or_random_one_misses():
    from stable_baselines3.common.evaluation import evaluate_policy as evaluate
    from stable_baselines3.common.monitor import Monitor

    from vlapro_envs.policies.residual import make_residual_model

    def evaluate_policy(model, env, n_eval_episodes):
        return evaluate(model, Monitor(env), n_eval_episodes=n_eval_episodes)

    rl = make_residual_model(_Bandit(), "PPO", seed=0, learning_rate=1e-2, n_steps=64, batch_size=64, n_epochs=10,
                             policy_kwargs=dict(net_arch=[8]))
    assert evaluate_policy(rl, _Bandit(), n_eval_episodes=2)[0] == pytest.approx(-1.2)  # zero-initialised
    rl.learn(640)
    learned, _ = evaluate_policy(rl, _Bandit(), n_eval_episodes=2)
    rng = np.random.default_rng(0)
    random = np.mean([-np.abs(rng.uniform(-1, 1, 2) - 0.6).sum() for _ in range(200)])
    assert learned > -0.3 and max(-1.2, random) < -1.0, (learned, random)  # about -0.09 after 640 steps


def test_native_phase_engines_give_the_same_observations(trained):
    model, _ = trained
    actions = _actions(9, seed=4)
    ref = _rollout(PhasePriorWrapper(gym.make(TASK), model, EMBED), actions, 5)[0]
    for engine, tol in (("native", 1e-5), ("native-int8", 0.1)):
        env = PhasePriorWrapper(gym.make(TASK), model, EMBED, phase_engine=engine)
        assert env._saved_kwargs["phase_engine"] == engine
        got = _rollout(env, actions, 5)[0]
        for x, y in zip(ref, got):
            np.testing.assert_allclose(y["z_phase"], x["z_phase"], atol=tol, err_msg=engine)
            np.testing.assert_allclose(y["prior_mean"], x["prior_mean"], atol=tol, err_msg=engine)
    with pytest.raises(ValueError, match="phase_engine must be one of"):
        PhasePriorWrapper(gym.make(TASK), model, EMBED, phase_engine="gpu")


# ------------------------------------------------------------------------------- residual RL
def _residual_env(model, flat, guidance=1.5, max_steps=40):
    return PhasePriorWrapper(gym.make(TASK, max_episode_steps=max_steps), model, EMBED, residual=True,
                             guidance=guidance, flat=flat)


def _rl_kwargs(algo):
    kw = dict(seed=0, policy_kwargs=dict(net_arch=[16, 16]))
    if algo == "PPO":
        return {**kw, "n_steps": 32, "batch_size": 32, "n_epochs": 2}
    return {**kw, "batch_size": 32, "buffer_size": 500}


@pytest.mark.parametrize("algo", ["PPO", "SAC"])
@pytest.mark.parametrize("flat", [True, False])
def test_zero_initialised_correction_executes_exactly_the_prior(trained, algo, flat):
    """At step 0 the residual model's deterministic action is 0: the env runs clip(lambda * mu_t), the prior."""
    from vlapro_envs.policies.residual import make_residual_model

    model, _ = trained
    env = _residual_env(model, flat)
    rl = make_residual_model(env, algo, **_rl_kwargs(algo))
    ref = PhasePriorWrapper(gym.make(TASK, max_episode_steps=40), model, EMBED)  # the prior executed by hand
    obs, _ = env.reset(seed=3)
    robs, _ = ref.reset(seed=3)
    for _ in range(10):
        a, _ = rl.predict(obs, deterministic=True)
        assert a.shape == (4,) and not a.any()
        prior = np.clip(1.5 * ref.prior_action[0].astype(np.float64), -1, 1).astype(np.float32)
        obs, _, _, _, info = env.step(a)
        robs, *_ = ref.step(prior)
        np.testing.assert_array_equal(info["phase_prior"]["executed_action"], prior)
        got = obs[:39] if flat else obs["observation"]
        np.testing.assert_array_equal(got, robs["observation"].astype(got.dtype))
    std = (rl.policy.log_std if algo == "PPO" else rl.actor.log_std.bias).detach().exp()
    np.testing.assert_allclose(std.numpy(), np.exp(-2.0), rtol=1e-6)


@pytest.mark.parametrize("algo", ["PPO", "SAC"])
def test_critic_warmup_trains_the_critic_first_then_the_correction(trained, algo):
    from vlapro_envs.policies.residual import CriticWarmup, _actor_parameters, make_residual_model

    model, _ = trained
    rl = make_residual_model(_residual_env(model, True), algo, **_rl_kwargs(algo))
    actor = [p.detach().clone() for p in _actor_parameters(rl)]
    critic_mod = rl.policy.value_net if algo == "PPO" else rl.critic
    critic = [p.detach().clone() for p in critic_mod.parameters()]
    rl.learn(64, callback=CriticWarmup(10_000))
    assert all(torch.equal(a, b) for a, b in zip(actor, _actor_parameters(rl)))  # the correction is still zero
    assert any(not torch.equal(a, b) for a, b in zip(critic, critic_mod.parameters()))
    assert all(p.requires_grad for p in _actor_parameters(rl))  # unfrozen when learn() ends
    rl.learn(64, callback=CriticWarmup(0), reset_num_timesteps=False)
    assert any(not torch.equal(a, b) for a, b in zip(actor, _actor_parameters(rl)))


def test_residual_helper_refuses_what_would_not_be_a_correction(trained):
    from vlapro_envs.policies.residual import CriticWarmup, ResidualError, make_residual_model, residual_policy_kwargs

    model, _ = trained
    plain = PhasePriorWrapper(gym.make(TASK), model, EMBED, flat=True)
    with pytest.raises(ResidualError, match="residual=True"):
        make_residual_model(plain, "PPO")
    with pytest.raises(ResidualError, match="algo must be one of"):
        make_residual_model(_residual_env(model, True), "DQN")
    with pytest.raises(ResidualError, match="symmetric"):
        make_residual_model(gym.wrappers.RescaleAction(gym.make("MountainCarContinuous-v0"), np.float32(0.0),
                                                       np.float32(1.0)), "SAC")
    with pytest.raises(ResidualError, match="log_std_init"):
        residual_policy_kwargs("PPO", float("nan"))
    with pytest.raises(ResidualError, match="steps"):
        CriticWarmup(-1)


def test_sac_actor_learns_at_its_own_rate(trained):
    """actor_lr_scale: the SAC actor's Adam steps are a fraction of the critic's; PPO refuses it."""
    from vlapro_envs.policies.residual import ResidualError, make_residual_model

    model, _ = trained
    kw = {**_rl_kwargs("SAC"), "learning_rate": 1e-3}
    rl = make_residual_model(_residual_env(model, True), "SAC", actor_lr_scale=0.1, **kw)
    rl.learn(40)
    assert rl.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)
    assert rl.critic.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    with pytest.raises(ResidualError, match="actor_lr_scale is for SAC"):
        make_residual_model(_residual_env(model, True), "PPO", actor_lr_scale=0.1)
    for bad in (0, -1.0, float("nan"), True):
        with pytest.raises(ResidualError, match="actor_lr_scale must be a finite number > 0"):
            make_residual_model(_residual_env(model, True), "SAC", actor_lr_scale=bad, **_rl_kwargs("SAC"))


def _warmup_trace(rl, total, warmup, critic):
    """Parameters after each update: ``[(num_timesteps, actor, critic)]``, learning ``total`` steps under CriticWarmup."""
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from vlapro_envs.policies.residual import CriticWarmup, _actor_parameters

    trace = []

    class Snap(BaseCallback):
        def _snap(self):
            trace.append((self.model.num_timesteps, [p.detach().clone() for p in _actor_parameters(self.model)],
                          [p.detach().clone() for p in critic(self.model)]))

        def _on_rollout_start(self):  # after the previous update
            self._snap()

        def _on_training_end(self):
            self._snap()

        def _on_step(self):
            return True

    rl.learn(total, callback=CallbackList([CriticWarmup(warmup), Snap()]))
    return trace


def _check_warmup(trace, warmup):
    """Before ``warmup`` steps the actor is as initialised while the critic learns; after it the actor learns."""
    same = lambda a, b: all(torch.equal(x, y) for x, y in zip(a, b))  # noqa: E731
    _, actor0, critic0 = trace[0]
    during = [(t, a, c) for t, a, c in trace[1:] if t < warmup]
    assert during and all(same(a, actor0) for _, a, _ in during)  # the hook skipped while the actor was frozen
    assert not same(during[-1][2], critic0)  # the critic trained meanwhile
    assert trace[-1][0] > warmup and not same(trace[-1][1], actor0)  # after the warm-up the correction trains


def test_sac_prior_bc_holds_the_correction_near_the_prior():
    """prior_bc: TD3+BC's term toward a zero correction; the same SAC run moves far less with it."""
    from vlapro_envs.policies.residual import ResidualError, make_residual_model

    obs = np.stack([gym.make("Pendulum-v1").reset(seed=s)[0] for s in range(64)])
    kw = dict(seed=0, learning_rate=3e-3, batch_size=32, buffer_size=1000, policy_kwargs=dict(net_arch=[16, 16]))
    moved = {}
    for bc in (None, 0.05):
        rl = make_residual_model(gym.make("Pendulum-v1"), "SAC", prior_bc=bc, **kw)
        rl.learn(300)
        moved[bc] = float(np.abs(rl.predict(obs, deterministic=True)[0]).mean())
    assert moved[None] > 0.05 and moved[0.05] < 0.1 * moved[None], moved
    held = make_residual_model(gym.make("Pendulum-v1"), "SAC", prior_bc=0.05, **kw)
    _check_warmup(_warmup_trace(held, 120, 60, lambda m: m.critic.parameters()), 60)
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ResidualError, match="prior_bc must be a finite number > 0"):
            make_residual_model(gym.make("Pendulum-v1"), "SAC", prior_bc=bad)


def test_ppo_prior_bc_holds_the_correction_near_the_prior():
    """prior_bc for PPO: TD3+BC's term toward a zero correction inside PPO's loss; the same seeded run moves far less."""
    import torch

    from vlapro_envs.policies.residual import ResidualError, make_residual_model

    obs = np.stack([gym.make("Pendulum-v1").reset(seed=s)[0] for s in range(64)])
    kw = dict(seed=0, learning_rate=3e-3, n_steps=128, batch_size=32, n_epochs=4, policy_kwargs=dict(net_arch=[16, 16]))
    moved = {}
    for bc in (None, 0.05):
        rl = make_residual_model(gym.make("Pendulum-v1"), "PPO", prior_bc=bc, **kw)
        rl.learn(512)
        moved[bc] = float(np.abs(rl.predict(obs, deterministic=True)[0]).mean())
    assert moved[None] > 0.02 and moved[0.05] < 0.25 * moved[None], moved
    again = make_residual_model(gym.make("Pendulum-v1"), "PPO", prior_bc=0.05, **kw)
    again.learn(512)  # seeded: the same run again
    assert np.array_equal(again.predict(obs, deterministic=True)[0], rl.predict(obs, deterministic=True)[0])
    # the term joins PPO's own backward pass (so its gradient-norm clip covers both): grad of the
    # policy's log-prob with the term = grad of the log-prob + grad of mean(mu^2) / alpha
    pol, o = rl.policy, torch.as_tensor(obs[:8])
    act = torch.full((8, 1), 0.3)
    grads = []
    for bc in (0.05, None):
        pol.prior_bc = bc
        pol.optimizer.zero_grad()
        loss = pol.evaluate_actions(o, act)[1].sum()
        if bc is None:
            loss = loss + pol.get_distribution(o).distribution.mean.pow(2).mean() / 0.05
        loss.backward()
        grads.append(torch.cat([q.grad.flatten() for q in pol.action_net.parameters()]))
    assert torch.allclose(grads[0], grads[1], atol=1e-6)
    with pytest.raises(ResidualError, match="normalize_advantage"):
        make_residual_model(gym.make("Pendulum-v1"), "PPO", prior_bc=1.0, normalize_advantage=False)
    held = make_residual_model(gym.make("Pendulum-v1"), "PPO", prior_bc=0.05, **kw)
    # updates after 128 (frozen), 256 and 384 steps (unfrozen at 200)
    value = lambda m: [*m.policy.value_net.parameters(), *m.policy.mlp_extractor.value_net.parameters()]  # noqa: E731
    _check_warmup(_warmup_trace(held, 384, 200, value), 200)


def test_residual_docstring_examples_run():
    import doctest

    import vlapro_envs.policies.residual

    result = doctest.testmod(vlapro_envs.policies.residual, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0


def test_per_task_normalisation_reads_the_task_from_info(trained):
    """With normalization="task" the VBE's inputs use the statistics of info["task"], not of a retrieved prototype."""
    import copy
    from dataclasses import replace

    model, _ = trained
    env = PhasePriorWrapper(gym.make(TASK), model, EMBED)
    assert env.reset(seed=0)[1]["phase_prior"]["normalized_by"] == "pooled"
    per_task = copy.deepcopy(model)  # the same weights, relabelled as trained per task
    per_task.stage1.model.config = replace(per_task.stage1.model.config, normalization="task")
    per_task.config = replace(per_task.config, normalization="task")
    env = PhasePriorWrapper(gym.make(TASK), per_task, EMBED)
    _, info = env.reset(seed=0)
    assert info["task"] == "push" and info["phase_prior"]["normalized_by"] == "push"
    assert env.online._stats[0] is per_task.stage1.stats["push"]
