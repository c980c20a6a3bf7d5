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

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import ActorCriticPolicy, MultiInputActorCriticPolicy
from stable_baselines3.sac.policies import Actor, MultiInputPolicy as SACMultiInputPolicy, SACPolicy

from vlapro_envs.errors import VLAProError, short_repr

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
]

LOG_STD_INIT = -2.0
"""Initial log-std of the correction: std ``exp(-2) = 0.14`` on a [-1, 1] action (SB3 PPO's default is 1)."""
ALGOS = ("PPO", "SAC")


class ResidualError(VLAProError, ValueError):
    """An argument of the residual-RL helpers that cannot be used (the message says what is allowed)."""


def _zero_(layer: torch.nn.Module) -> None:
    with torch.no_grad():
        for p in layer.parameters():
            p.zero_()


class _ZeroMean:
    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)  # type: ignore[misc]
        _zero_(self.action_net)  # type: ignore[attr-defined]  # the correction's mean starts at 0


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
    if isinstance(log_std_init, bool) or not isinstance(log_std_init, (int, float)) or not math.isfinite(log_std_init):
        raise ResidualError(f"log_std_init must be a finite number, got {short_repr(log_std_init)}")
    return {"log_std_init": float(log_std_init), **extra}


def _residual_wrapper(env: Any) -> Any:
    e = env
    while isinstance(e, gym.Wrapper):
        if type(e).__name__ == "PhasePriorWrapper":
            return e
        e = e.env
    return None


def make_residual_model(env: Any, algo: str = "PPO", *, log_std_init: float = LOG_STD_INIT,
                        policy_kwargs: dict[str, Any] | None = None, **algo_kwargs: Any) -> Any:
    """An SB3 ``algo`` model ("PPO" or "SAC") whose residual correction starts at zero (module docstring).

    ``env``: a gymnasium env (or SB3 VecEnv) whose zero action means "no correction", typically
    ``PhasePriorWrapper(..., residual=True)`` (refused with ``residual=False``); its action space
    must be a Box holding 0 (SAC: symmetric, ``low == -high``, since its actor's zero maps to the
    middle). ``policy_kwargs`` are merged over :func:`residual_policy_kwargs`; ``algo_kwargs`` go
    to the SB3 constructor (``seed``, ``n_steps``, ``learning_rate``...; ``device`` defaults to
    ``"cpu"``; SAC's ``learning_starts`` defaults to 0 and ``ent_coef`` to ``"auto_0.1"``). Train with
    ``model.learn(n, callback=CriticWarmup(k))`` for a critic warm-up of ``k`` env steps.
    """
    from stable_baselines3 import PPO, SAC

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
    dict_obs = isinstance(env.observation_space, spaces.Dict)
    kwargs = residual_policy_kwargs(algo, log_std_init, **(policy_kwargs or {}))
    algo_kwargs.setdefault("device", "cpu")
    if algo == "PPO":
        policy = ResidualMultiInputActorCriticPolicy if dict_obs else ResidualActorCriticPolicy
        return PPO(policy, env, policy_kwargs=kwargs, **algo_kwargs)
    algo_kwargs.setdefault("learning_starts", 0)
    algo_kwargs.setdefault("ent_coef", "auto_0.1")
    policy = ResidualMultiInputSACPolicy if dict_obs else ResidualSACPolicy
    return SAC(policy, env, policy_kwargs=kwargs, **algo_kwargs)
