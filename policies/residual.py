"""Residual RL on a prior: SB3 PPO and SAC whose correction starts at exactly zero, with small noise.

Under :class:`vlapro_envs.wrappers.PhasePriorWrapper` with ``residual=True`` the env executes
``clip(lambda * mu_t + a)``: the RL action ``a`` is a *correction* of BehaviorVLA's prior mean
``mu_t`` (sec. 3.3.1, eq. 10). Residual policy learning (Silver et al. 2018, "Residual Policy
Learning"; Johannink et al. 2019, "Residual Reinforcement Learning for Robot Control") starts the
correction at zero, explores with little noise, and lets the critic learn the prior's returns
before the actor moves, so the first updates do not wash the prior out. SB3's defaults do the
opposite (PPO: std 1 on a [-1, 1] action and an output layer with random weights). This module
makes the residual recipe the default:

* :class:`ResidualActorCriticPolicy` / :class:`ResidualMultiInputActorCriticPolicy` (PPO, A2C):
  the action-mean layer (``action_net``) is zero-initialised, weights and bias, so the mean
  correction is 0 for every observation until the first update; ``log_std_init`` sets the
  initial exploration std (``exp(-2) = 0.14`` by default, :data:`LOG_STD_INIT`).
* :class:`ResidualSACPolicy` / :class:`ResidualMultiInputSACPolicy` (SAC): the actor's mean layer
  ``mu`` is zero-initialised (``tanh(0) = 0``, the middle of a symmetric action space) and its
  state-dependent log-std layer starts constant at ``log_std_init`` (zero weights, that bias).
* :class:`CriticWarmup`: a callback that freezes the actor's parameters for the first
  ``steps`` env steps, so only the critic (PPO's value head; SAC's Q-networks) learns while the
  prior acts.
* :class:`BoundedCorrection` (``make_residual_model(..., bound=b)``): the agent acts in
  ``[-1, 1]`` and the env receives ``b * a``, so the correction can never move an action by more
  than ``b`` (the bounded residual of Yuan et al. 2024, "Policy Decorator"): an early, badly
  informed update cannot wash the prior out, only nudge it.
* ``prior_bc`` (``make_residual_model(..., prior_bc=alpha)``, PPO and SAC): TD3+BC's
  behaviour-cloning term in the actor's loss with the prior as the behaviour policy, so the
  correction leaves zero only where the critic's (SAC) or the advantage's (PPO) gain is worth it.
* :func:`save_correction` / :class:`ResidualCorrection`: a trained correction's policy weights as
  safetensors plus a JSON of what rebuilds it (no pickle, unlike SB3's ``.zip``), loaded for
  batched deterministic acting, e.g. by the rollout engine's ``residual`` method kind.
* :func:`make_residual_model`: ``"PPO"`` or ``"SAC"`` on an env, the right policy class for its
  observation space (Box or Dict), checks that a zero action means "no correction", and
  residual-friendly defaults (SAC: ``learning_starts=0``, so its first steps are the prior with
  small noise instead of uniform random corrections, and ``ent_coef="auto_0.1"``, an entropy
  temperature starting at 0.1 instead of 1, which would first push the small std up). :func:`residual_policy_kwargs` gives the
  ``policy_kwargs`` alone for users who build the SB3 model themselves.

At step 0, ``model.predict(obs, deterministic=True)`` is exactly zero, so the wrapped env executes
exactly ``clip(lambda * mu_t)``, the prior's own action.

Example:
    >>> import gymnasium as gym, numpy as np
    >>> env = gym.make("Pendulum-v1")  # any env whose zero action means "no correction"
    >>> model = make_residual_model(env, "PPO", seed=0, n_steps=64, batch_size=32)
    >>> obs, _ = env.reset(seed=0)
    >>> model.predict(obs, deterministic=True)[0]
    array([0.], dtype=float32)
    >>> round(float(model.policy.log_std.detach().exp()[0]), 3)
    0.135
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy, MultiInputActorCriticPolicy
from stable_baselines3.sac.policies import Actor, MultiInputPolicy as SACMultiInputPolicy, SACPolicy

from vlapro_envs.errors import ConfigError, VLAProError, check_number, short_repr

__all__ = [
    "ResidualError",
    "LOG_STD_INIT",
    "ALGOS",
    "ResidualActorCriticPolicy",
    "ResidualMultiInputActorCriticPolicy",
    "ResidualSACPolicy",
    "ResidualMultiInputSACPolicy",
    "CriticWarmup",
    "residual_policy_kwargs",
    "make_residual_model",
    "BoundedCorrection",
    "CorrectionPenalty",
    "CORRECTION_FORMAT",
    "save_correction",
    "ResidualCorrection",
]

LOG_STD_INIT = -2.0
"""Initial log-std of the correction: std ``exp(-2) = 0.14`` on a [-1, 1] action (SB3 PPO's default is 1)."""
ALGOS = ("PPO", "SAC")


class ResidualError(VLAProError, ValueError):
    """An argument of the residual-RL helpers that cannot be used (the message says what is allowed)."""


class _ResidualArgError(ConfigError, ResidualError):
    """A numeric argument out of range (:func:`vlapro_envs.errors.check_number`), still a :class:`ResidualError`."""


def _zero_(layer: torch.nn.Module) -> None:
    with torch.no_grad():
        for p in layer.parameters():
            p.zero_()


class _AddToLoss(torch.autograd.Function):
    """Identity on ``x`` whose backward also back-propagates the scalar ``extra`` with gradient 1.

    So a term computed where only the output ``x`` reaches the loss (a policy's ``evaluate_actions``)
    joins the same ``loss.backward()``, before the caller's gradient-norm clip."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        ctx.extra_shape = extra.shape
        return x.clone()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return grad, grad.new_ones(ctx.extra_shape)


class _ZeroMean:
    prior_bc: float | None = None
    """``ResidualPPO.hold_to_prior``'s alpha (None: PPO's own loss)."""

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)  # type: ignore[misc]
        _zero_(self.action_net)  # type: ignore[attr-defined]  # the correction's mean starts at 0

    def evaluate_actions(self, obs: Any, actions: torch.Tensor) -> tuple[Any, torch.Tensor, Any]:
        values, log_prob, entropy = super().evaluate_actions(obs, actions)  # type: ignore[misc]
        if self.prior_bc is not None and torch.is_grad_enabled():
            mean = self.get_distribution(obs).distribution.mean  # type: ignore[attr-defined]
            if mean.requires_grad:  # not while CriticWarmup freezes the actor
                log_prob = _AddToLoss.apply(log_prob, mean.pow(2).mean() / self.prior_bc)
        return values, log_prob, entropy


class ResidualActorCriticPolicy(_ZeroMean, ActorCriticPolicy):
    """SB3 ``MlpPolicy`` for PPO/A2C with a zero-initialised action mean (a residual correction starting at 0)."""


class ResidualMultiInputActorCriticPolicy(_ZeroMean, MultiInputActorCriticPolicy):
    """SB3 ``MultiInputPolicy`` (Dict observations) for PPO/A2C with a zero-initialised action mean."""


class _ZeroActor:
    def make_actor(self, features_extractor: Any = None) -> Actor:
        actor = super().make_actor(features_extractor)  # type: ignore[misc]
        if actor.use_sde:
            raise ResidualError("the residual SAC policies do not support use_sde=True (gSDE); leave it False")
        _zero_(actor.mu)  # tanh(0) = 0: no correction
        with torch.no_grad():  # a constant initial std exp(log_std_init), state-dependent after updates
            actor.log_std.weight.zero_()
            actor.log_std.bias.fill_(float(actor.log_std_init))
        return actor


class ResidualSACPolicy(_ZeroActor, SACPolicy):
    """SB3 SAC ``MlpPolicy`` whose actor starts at a zero mean correction and std ``exp(log_std_init)``."""


class ResidualMultiInputSACPolicy(_ZeroActor, SACMultiInputPolicy):
    """SB3 SAC ``MultiInputPolicy`` (Dict observations), zero mean correction and std ``exp(log_std_init)``."""


def _actor_parameters(model: Any) -> list[torch.nn.Parameter]:
    pol = model.policy
    if hasattr(pol, "actor"):  # SAC / TD3: the actor network (its own features extractor included)
        return list(pol.actor.parameters())
    params = list(pol.action_net.parameters()) + list(pol.mlp_extractor.policy_net.parameters())
    if isinstance(getattr(pol, "log_std", None), torch.nn.Parameter):
        params.append(pol.log_std)
    if not getattr(pol, "share_features_extractor", True):
        params += list(pol.pi_features_extractor.parameters())
    return params


class CriticWarmup(BaseCallback):
    """Train only the critic for the first ``steps`` env steps (the actor's parameters are frozen).

    PPO: the policy head (``mlp_extractor.policy_net``, ``action_net``, ``log_std``) gets no
    gradient, so its updates leave the correction at zero while the value head learns the
    prior's returns. SAC: the actor gets no gradient while the Q-networks learn (its entropy
    coefficient still adapts). After ``steps`` everything trains as usual.

    Example:
        >>> cb = CriticWarmup(2048)
        >>> cb.steps
        2048
    """

    def __init__(self, steps: int, verbose: int = 0) -> None:
        super().__init__(verbose)
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
            raise ResidualError(f"CriticWarmup steps must be an int >= 0, got {short_repr(steps)}")
        self.steps = int(steps)
        self.frozen = False
        self._params: list[torch.nn.Parameter] = []

    def _set(self, frozen: bool) -> None:
        for p in self._params:
            p.requires_grad_(not frozen)
        self.frozen = frozen

    def _on_training_start(self) -> None:
        self._params = _actor_parameters(self.model)
        if self.model.num_timesteps < self.steps:
            self._set(True)

    def _on_step(self) -> bool:
        if self.frozen and self.num_timesteps >= self.steps:
            self._set(False)
        return True

    def _on_training_end(self) -> None:
        if self.frozen:
            self._set(False)


class BoundedCorrection(gym.ActionWrapper):
    """The agent's action ``a`` in ``[-1, 1]^d`` reaches the env as the correction ``bound * a``.

    Wrap a residual env (``PhasePriorWrapper(residual=True)``, whose action is the correction): a
    correction then moves no executed action by more than ``bound``. ``make_residual_model(env,
    algo, bound=b)`` adds it; :func:`save_correction` records the bound and
    :class:`ResidualCorrection` applies it, so a saved correction acts as it was trained.

    Example:
        >>> env = BoundedCorrection(gym.make("Pendulum-v1"), 0.5)
        >>> env.action_space.low.tolist(), env.action(np.array([1.0], np.float32)).tolist()
        ([-1.0], [0.5])
    """

    def __init__(self, env: Any, bound: float) -> None:
        bound = check_number("bound", bound, low=0, low_open=True, error=_ResidualArgError)
        space = env.action_space
        if not isinstance(space, spaces.Box):
            raise ResidualError(f"a bounded correction needs a Box action space, got {short_repr(space)}")
        super().__init__(env)
        self.correction_bound = bound
        self.action_space = spaces.Box(-1.0, 1.0, space.shape, np.float32)

    def action(self, action: Any) -> np.ndarray:
        return (self.correction_bound * np.asarray(action, np.float32)).astype(self.env.action_space.dtype)


class CorrectionPenalty(gym.Wrapper):
    """Subtract ``beta * sum(a ** 2)`` from the reward for the agent's correction ``a`` (the action it sends).

    An L2 penalty on the residual: the critic learns from data what a large correction costs, so
    the actor has a reason to stay at the prior where the task reward does not say otherwise.
    ``make_residual_model(..., penalty=beta)`` adds it (inside :class:`BoundedCorrection`, so ``a``
    is in the agent's units). The env's own reward stays in ``info["task_reward"]``.

    Example:
        >>> env = CorrectionPenalty(gym.make("Pendulum-v1"), 0.5)
        >>> _ = env.reset(seed=0)
        >>> _, r, *_, info = env.step(np.array([2.0], np.float32))
        >>> round(info["task_reward"] - r, 3)
        2.0
    """

    def __init__(self, env: Any, beta: float) -> None:
        beta = check_number("penalty", beta, low=0, error=_ResidualArgError)
        super().__init__(env)
        self.correction_penalty = beta

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["task_reward"] = float(reward)
        cost = self.correction_penalty * float(np.sum(np.square(np.asarray(action, np.float64))))
        return obs, float(reward) - cost, terminated, truncated, info


def _residual_sac_class() -> type:
    from stable_baselines3 import SAC

    class ResidualSAC(SAC):
        """SB3 SAC whose actor may learn at its own rate (``actor_lr_scale`` times the critic's) and be held
        near the prior (``prior_bc``, :meth:`hold_to_prior`)."""

        actor_lr_scale: float = 1.0
        prior_bc: float | None = None

        def _update_learning_rate(self, optimizers: Any) -> None:
            super()._update_learning_rate(optimizers)
            if self.actor_lr_scale != 1.0:
                for group in self.actor.optimizer.param_groups:
                    group["lr"] = group["lr"] * self.actor_lr_scale

        def hold_to_prior(self, alpha: float) -> None:
            """TD3+BC's behaviour-cloning term (Fujimoto & Gu 2021) with the prior as the behaviour policy.

            TD3+BC maximises ``lambda * Q(s, pi(s)) - (pi(s) - a)^2`` with ``lambda = alpha / mean|Q|``.
            Here the behaviour action is the prior's own, a zero correction, so each actor update
            also descends ``mean|Q| / alpha * mean(pi_det(s)^2)`` (the same objective on SAC's
            actor-loss scale) on a fresh replay batch: the correction moves only where the critic's
            gain outweighs leaving the prior. Smaller ``alpha`` holds it closer (TD3+BC's default: 2.5).
            Added as a step pre-hook of the actor's optimizer, so SB3's ``train`` runs unchanged.
            """
            if self.prior_bc is None:
                self.actor.optimizer.register_step_pre_hook(self._prior_bc_hook)
            self.prior_bc = float(alpha)

        def _prior_bc_hook(self, optimizer: Any, args: Any, kwargs: Any) -> None:
            data = self.replay_buffer.sample(self.batch_size, env=self._vec_normalize_env)
            mean_actions = self.actor(data.observations, deterministic=True)
            if not mean_actions.requires_grad:  # the actor is frozen (CriticWarmup): nothing to hold
                return
            with torch.no_grad():
                q = torch.cat(self.critic(data.observations, mean_actions), dim=1).min(dim=1).values
                weight = q.abs().mean() / self.prior_bc
            (weight * mean_actions.pow(2).mean()).backward()

    return ResidualSAC


def _residual_ppo_class() -> type:
    from stable_baselines3 import PPO

    class ResidualPPO(PPO):
        """SB3 PPO that may be held near the prior (``prior_bc``, :meth:`hold_to_prior`)."""

        @property
        def prior_bc(self) -> float | None:
            """The term's alpha, held by the policy whose ``evaluate_actions`` adds it (None: PPO's own loss)."""
            return self.policy.prior_bc

        def hold_to_prior(self, alpha: float) -> None:
            """TD3+BC's behaviour-cloning term (Fujimoto & Gu 2021) with the prior as the behaviour policy, for PPO.

            TD3+BC minimises ``-lambda * Q(s, pi(s)) + (pi(s) - a)^2`` with ``lambda = alpha / mean|Q|``,
            i.e. ``-Q / mean|Q| + (pi(s) - a)^2 / alpha``. PPO's surrogate ``A * ratio`` plays the role of
            ``Q``, and its advantages are normalised per minibatch (``normalize_advantage``), so each
            minibatch's loss gains ``mean(mu(s)^2) / alpha`` (``mu``: the Gaussian's mean, the
            deterministic correction; the behaviour action: a zero correction). The correction leaves
            zero only where the advantage is worth it, however many updates there are; PPO's clip and
            ``target_kl`` bound each update but not where the updates drift. The term enters the same
            backward pass as PPO's loss, before its gradient-norm clip (the policy's ``evaluate_actions``
            adds it), so both are clipped together and SB3's ``train`` runs unchanged.
            """
            if not self.normalize_advantage:
                raise ResidualError("prior_bc for PPO weighs the term against normalised advantages: keep "
                                    "normalize_advantage=True")
            self.policy.prior_bc = float(alpha)

    return ResidualPPO


def _check_algo(algo: str) -> str:
    if not isinstance(algo, str) or algo.upper() not in ALGOS:
        raise ResidualError(f"algo must be one of {ALGOS}, got {short_repr(algo)}")
    return algo.upper()


def residual_policy_kwargs(algo: str, log_std_init: float = LOG_STD_INIT, **extra: Any) -> dict[str, Any]:
    """``policy_kwargs`` of a residual correction for ``algo`` ("PPO" or "SAC"): the initial noise.

    Pass them with the matching policy class (:class:`ResidualActorCriticPolicy` or
    :class:`ResidualSACPolicy`, or their multi-input twins), which zero-initialise the mean;
    :func:`make_residual_model` does both. ``extra`` (e.g. ``net_arch``) is added unchanged.

    Example:
        >>> residual_policy_kwargs("SAC", net_arch=[64, 64])
        {'log_std_init': -2.0, 'net_arch': [64, 64]}
    """
    _check_algo(algo)
    return {"log_std_init": check_number("log_std_init", log_std_init, error=_ResidualArgError), **extra}


def _residual_wrapper(env: Any) -> Any:
    e = env
    while isinstance(e, gym.Wrapper):
        if type(e).__name__ == "PhasePriorWrapper":
            return e
        e = e.env
    return None


def make_residual_model(env: Any, algo: str = "PPO", *, log_std_init: float = LOG_STD_INIT,
                        policy_kwargs: dict[str, Any] | None = None, bound: float | None = None,
                        actor_lr_scale: float = 1.0, penalty: float | None = None, prior_bc: float | None = None,
                        **algo_kwargs: Any) -> Any:
    """An SB3 ``algo`` model ("PPO" or "SAC") whose residual correction starts at zero (module docstring).

    ``env``: a gymnasium env (or SB3 VecEnv) whose zero action means "no correction", typically
    ``PhasePriorWrapper(..., residual=True)`` (refused with ``residual=False``); its action space
    must be a Box holding 0 (SAC: symmetric, ``low == -high``, since its actor's zero maps to the
    middle). ``policy_kwargs`` are merged over :func:`residual_policy_kwargs`; ``algo_kwargs`` go
    to the SB3 constructor (``seed``, ``n_steps``, ``learning_rate``...; ``device`` defaults to
    ``"cpu"``; SAC's ``learning_starts`` defaults to 0 and ``ent_coef`` to ``"auto_0.1"``). Train with
    ``model.learn(n, callback=CriticWarmup(k))`` for a critic warm-up of ``k`` env steps.
    ``bound``: the largest correction (:class:`BoundedCorrection` is put around a gymnasium ``env``;
    None, the default, leaves the correction free in the env's action space).
    ``penalty``: an L2 cost ``penalty * sum(a ** 2)`` on the correction, subtracted from the reward
    (:class:`CorrectionPenalty`; in the agent's units, inside the bound).
    ``actor_lr_scale`` (SAC): the actor's learning rate as a fraction of the critic's. Adam moves
    every weight by about the learning rate per step whatever the gradient's size, so an actor
    following an early, poorly fitted critic saturates a zero-initialised correction within a few
    thousand steps; a small scale keeps it near the prior while the critic catches up.
    ``prior_bc``: TD3+BC's ``alpha`` with the prior as the behaviour policy: the actor's loss also
    pulls the correction toward zero, weighted by ``mean|Q| / alpha`` (SAC, ``ResidualSAC.hold_to_prior``)
    or ``mean|A| / alpha`` (PPO, ``ResidualPPO.hold_to_prior``); None, the default, leaves the
    algorithm's own loss; TD3+BC uses 2.5.
    """
    algo = _check_algo(algo)
    space = env.action_space
    if not isinstance(space, spaces.Box):
        raise ResidualError(f"a residual correction needs a Box action space, got {short_repr(space)}")
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    if algo == "SAC" and not np.allclose(low, -high):
        raise ResidualError(f"SAC's zero action is the middle of the action space: it must be symmetric "
                            f"(low == -high), got low={short_repr(low.tolist())} high={short_repr(high.tolist())}")
    if not ((low <= 0) & (0 <= high)).all():
        raise ResidualError(f"the action space must contain 0 (no correction), got low={short_repr(low.tolist())} "
                            f"high={short_repr(high.tolist())}")
    wrapper = _residual_wrapper(env)
    if wrapper is not None and not wrapper.residual:
        raise ResidualError("the env's PhasePriorWrapper has residual=False: the action would replace the prior, "
                            "not correct it; build it with PhasePriorWrapper(..., residual=True)")
    actor_lr_scale = check_number("actor_lr_scale", actor_lr_scale, low=0, low_open=True, error=_ResidualArgError)
    if algo == "PPO" and actor_lr_scale != 1.0:
        raise ResidualError("actor_lr_scale is for SAC (its actor and critics have their own optimizers); PPO has "
                            "one optimizer: lower learning_rate or target_kl instead")
    if prior_bc is not None:
        prior_bc = check_number("prior_bc", prior_bc, low=0, low_open=True, error=_ResidualArgError)
    if (bound is not None or penalty is not None) and not isinstance(env, gym.Env):
        raise ResidualError("bound= and penalty= wrap a gymnasium env (BoundedCorrection, CorrectionPenalty); with a "
                            "VecEnv, wrap each env yourself")
    if bound is not None:
        env = BoundedCorrection(env, bound)
    if penalty is not None:
        env = CorrectionPenalty(env, penalty)
    dict_obs = isinstance(env.observation_space, spaces.Dict)
    kwargs = residual_policy_kwargs(algo, log_std_init, **(policy_kwargs or {}))
    algo_kwargs.setdefault("device", "cpu")
    if algo == "PPO":
        policy = ResidualMultiInputActorCriticPolicy if dict_obs else ResidualActorCriticPolicy
        model = _residual_ppo_class()(policy, env, policy_kwargs=kwargs, **algo_kwargs)
    else:
        algo_kwargs.setdefault("learning_starts", 0)
        algo_kwargs.setdefault("ent_coef", "auto_0.1")
        policy = ResidualMultiInputSACPolicy if dict_obs else ResidualSACPolicy
        model = _residual_sac_class()(policy, env, policy_kwargs=kwargs, **algo_kwargs)
        model.actor_lr_scale = actor_lr_scale
    if prior_bc is not None:
        model.hold_to_prior(prior_bc)
    return model


CORRECTION_FORMAT = "vlapro-residual-correction/1"


def _algo_of(model: Any) -> str:
    from stable_baselines3 import PPO, SAC

    if isinstance(model, PPO):
        return "PPO"
    if isinstance(model, SAC):
        return "SAC"
    raise ResidualError(f"save_correction takes an SB3 PPO or SAC model, got {type(model).__name__}")


def _policy_class(algo: str) -> type:
    return ResidualActorCriticPolicy if algo == "PPO" else ResidualSACPolicy


def save_correction(model: Any, path: Any) -> Path:
    """Save a residual correction (a :func:`make_residual_model` PPO or SAC) for acting: its policy's
    weights (``model.safetensors``) and ``config.json`` (algo, spaces, ``policy_kwargs``, the
    :class:`BoundedCorrection` bound, env steps trained), written atomically. Only flat Box observations (``PhasePriorWrapper(flat=True)``).

    Load it with :meth:`ResidualCorrection.load`.
    """
    import json

    from vlapro_envs.checkpoint import save_checkpoint

    algo = _algo_of(model)
    obs, act = model.observation_space, model.action_space
    if not isinstance(obs, spaces.Box) or not isinstance(act, spaces.Box):
        raise ResidualError(f"save_correction needs Box observation and action spaces (PhasePriorWrapper(flat=True)), "
                            f"got {short_repr(obs)} and {short_repr(act)}")
    kwargs = dict(model.policy_kwargs)
    try:
        json.dumps(kwargs)
    except TypeError:
        raise ResidualError(f"the model's policy_kwargs must be plain JSON values (numbers, strings, lists) to be "
                            f"saved without pickle, got {short_repr(kwargs)}") from None
    bound, venv = None, model.get_env()
    if venv is not None:
        try:
            bound = float(venv.get_attr("correction_bound")[0])
        except AttributeError:  # no BoundedCorrection around the env
            pass
    meta = {"algo": algo, "policy_kwargs": kwargs, "observation_shape": list(obs.shape), "bound": bound,
            "action_low": np.asarray(act.low, np.float64).tolist(),
            "action_high": np.asarray(act.high, np.float64).tolist(),
            "num_timesteps": int(model.num_timesteps)}
    return save_checkpoint(path, format=CORRECTION_FORMAT, meta=meta, tensors=model.policy.state_dict())


class ResidualCorrection:
    """A saved correction for acting: ``predict(obs)`` gives the deterministic corrections of a batch.

    Example:
        >>> import tempfile, gymnasium as gym
        >>> env = gym.make("Pendulum-v1")
        >>> path = save_correction(make_residual_model(env, "PPO", seed=0, n_steps=64, batch_size=32),
        ...                        tempfile.mkdtemp() + "/c")
        >>> c = ResidualCorrection.load(path)
        >>> c.algo, c.predict(np.zeros((2, 3), np.float32)).tolist()
        ('PPO', [[0.0], [0.0]])
    """

    def __init__(self, algo: str, policy: Any, meta: dict[str, Any]) -> None:
        self.algo, self.policy, self.meta = algo, policy, meta

    @property
    def num_timesteps(self) -> int:
        """Env steps the correction was trained for when it was saved."""
        return int(self.meta["num_timesteps"])

    @classmethod
    def load(cls, path: Any) -> "ResidualCorrection":
        """The correction saved at ``path`` by :func:`save_correction` (typed errors for a wrong folder)."""
        from vlapro_envs.checkpoint import check_tensors, load_checkpoint

        meta, tensors = load_checkpoint(path, format=CORRECTION_FORMAT, error=ResidualError)
        algo = _check_algo(meta.get("algo"))
        obs = spaces.Box(-np.inf, np.inf, tuple(meta["observation_shape"]), np.float32)
        act = spaces.Box(np.asarray(meta["action_low"], np.float32), np.asarray(meta["action_high"], np.float32),
                         dtype=np.float32)
        policy = _policy_class(algo)(obs, act, lambda _: 0.0, **meta["policy_kwargs"])
        check_tensors(tensors, policy.state_dict(), file=Path(path) / "model.safetensors", error=ResidualError)
        try:
            policy.load_state_dict(tensors)
        except RuntimeError as exc:
            raise ResidualError(f"{path}: the weights do not fit a {algo} policy with {meta['policy_kwargs']} "
                                f"({str(exc).splitlines()[0]})") from None
        policy.set_training_mode(False)
        return cls(algo, policy, meta)

    def predict(self, obs: Any) -> np.ndarray:
        """Deterministic corrections ``(B, action_dim)`` for observations ``(B, obs_dim)``, as the env receives
        them (times the :class:`BoundedCorrection` bound the model was trained with, if any)."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2 or x.shape[1:] != tuple(self.meta["observation_shape"]):
            raise ResidualError(f"observations must be shaped (batch, {self.meta['observation_shape'][0]}), "
                                f"got {x.shape}")
        with torch.no_grad():
            a, _ = self.policy.predict(x, deterministic=True)
        a = np.asarray(a, dtype=np.float32)
        bound = self.meta.get("bound")
        return a if bound is None else (np.float32(bound) * a).astype(np.float32)
