"""BehaviorVLA's phase prior in the observation: the retrieved prototype's Gaussian action prior, step by step."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable, Sequence, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.core import ActType, ObsType
from gymnasium.error import ResetNeeded

from .errors import InfoContractError, SpaceMismatchError, WrapperArgumentError

if TYPE_CHECKING:  # torch and the policies load only when a wrapper is built
    from vlapro_envs.policies.behavior_vla import BehaviorVLA

__all__ = ["PhasePriorWrapper"]

KEYS = ("observation", "z_phase", "prior_mean", "prior_scale")
"""The Dict observation's keys, in the order ``flat=True`` concatenates them."""


class PhasePriorWrapper(gym.Wrapper[Any, ActType, ObsType, ActType], gym.utils.RecordConstructorArgs):
    """Adds BehaviorVLA's online phase state and Gaussian action prior to every observation.

    This runs the inference side of BehaviorVLA's predictor (sec. 3.2.2 and 3.3.1, eq. 6-10) for
    any policy (an SB3 model, a scripted expert, a torch module) through the wrapped env:

    1. at ``reset``, the episode's prototype ``z_hat_proto`` is retrieved once from ``(O_0, L)``
       (eq. 6; ``L`` is ``info["instruction"]``), and the phase state is started from ``O_0``;
    2. every ``model.replan`` env steps (the VBE was trained with frame skip 4, so by default
       every 4 steps) the phase state makes its O(1) step from ``(O_t, a_{t-1})`` (eq. 7), where
       ``a_{t-1}`` is the action the wrapped env executed just before (clipped to its action
       space, as the suite does), and the PBD emits the prior ``N(mu, diag(sigma^2))`` over the
       next ``H`` actions (eq. 8-10);
    3. in between, the same chunk is read: at env step ``t`` the current prior action is its
       entry ``j = t mod replan``, ``mu_t = mean[j]`` and ``sigma_t = scale[j]``.

    The observation is a Dict (for SB3's ``MultiInputPolicy``), all entries but the env's own
    observation float32:

    * ``"observation"``: the wrapped env's observation, unchanged;
    * ``"z_phase"`` ``(D,)``: the phase state of the last phase step (constant for ``replan`` steps);
    * ``"prior_mean"`` ``(A,)``: ``mu_t``, the *current step's* entry of the prior chunk, in the
      env's action units;
    * ``"prior_scale"`` ``(A,)``: ``sigma_t = exp(0.5 * log_var)``, the same entry's standard
      deviation (> 0).

    With ``flat=True`` it is one float32 Box, ``concat(observation, z_phase, prior_mean,
    prior_scale)`` in that order (for ``MlpPolicy``).

    An env with ``obs_mode="state+pixels"`` (Dict ``state``, ``pixels``) works too, and is required
    when the model's prior reads pixels (a pixel VBE, or ``context_obs="frame"``): the Dict then
    holds the env's own entries at the top level (``state``, ``pixels``, ``z_phase``, ...; SB3's
    ``MultiInputPolicy`` puts a CNN on the image),
    and ``flat=True`` concatenates ``state`` (not the frame) with the prior's entries.

    With ``residual=True`` the action is a *correction*: the wrapped env executes
    ``clip(guidance * mu_t + a, low, high)`` (the action space is unchanged), so an RL policy
    learns on top of the prior, the residual-policy reading of eq. 11's ``lambda * mu_prior``.
    Train the correction with :func:`vlapro_envs.policies.residual.make_residual_model` (SB3 PPO or
    SAC whose correction starts at exactly zero with small noise, plus an optional
    :class:`~vlapro_envs.policies.residual.CriticWarmup`): SB3's defaults (std 1, a random output
    layer) wash the prior out in the first updates.
    Without it, actions pass through unchanged and ``guidance`` is unused.

    ``info["phase_prior"]`` at reset and after every step: ``tasks`` and ``weights``, the
    retrieved prototypes' tasks, best first, and their eq. 6 weights (empty for a model without
    the VBE); ``normalized_by``, whose statistics normalise the VBE's inputs (``"pooled"`` or a
    task name, ``None`` without the VBE; ``info["task"]`` is read at reset for a model that
    normalises per task); ``step_in_chunk`` ``j``; ``phase_step`` (the phase state was updated for this
    observation); ``executed_action``, the action the wrapped env received (``None`` at reset;
    in residual mode ``clip(guidance * mu_t + a)``).

    The prior is deterministic, so the same seed gives the same observations.

    Args:
        env: an env with a 1-D Box observation of ``model.obs_dim`` and a Box action of
            ``model.action_dim`` (the suite's ``VLAPro/<task>-v0``: 39 and 4), and
            ``info["instruction"]`` at reset (the suite's info contract).
        model: a trained :class:`vlapro_envs.policies.behavior_vla.BehaviorVLA` with ``config.use_pbd``
            (a prior needs the PBD); with ``use_vbe`` the prototype is retrieved from its bank,
            without it the PBD reads the frame-level context the model was trained with.
        embed: ``list[str] -> (n, model.instruction_dim)`` tensor (or array), the embedder the
            model was trained with; ``None``: :class:`vlapro_envs.policies.base.InstructionEncoder` (the real
            all-MiniLM-L6-v2, offline, loaded at the first reset).
        guidance: ``lambda >= 0``, the prior's weight in residual mode.
        residual: execute ``clip(guidance * mu_t + a)`` instead of ``a``.
        flat: one flat Box observation instead of the Dict.
        K: prototypes pooled by eq. 6 (``None``: the model's ``config.K``; at most the bank's size).
        phase_engine: how eq. 7 is computed each step, one of ``vlapro_envs.policies.vbe.PHASE_ENGINES``
            (default ``"fused"``, exact; ``"native-int8"``, the fast one, runs in one C++ call with
            int8 weights, see ``vlapro_envs.policies.phase_kernel``).

    ``env.spec`` is ``None``: the model and embedder are live objects, so no spec could rebuild the wrapper
    (``guidance``, ``residual``, ``flat``, ``K`` and ``phase_engine`` are still kept by ``RecordConstructorArgs``).

    Example:
        >>> import gymnasium as gym, numpy as np, torch
        >>> from vlapro_envs.memory import FunctionEmbedder
        >>> from vlapro_envs.memory.prototypes import PrototypeConfig
        >>> from vlapro_envs.policies.base import InstructionEncoder
        >>> from vlapro_envs.policies.behavior_data import BehaviorSequences
        >>> from vlapro_envs.policies import BehaviorVLA, BehaviorVLAConfig, build_prototype_bank, train_stage2
        >>> from vlapro_envs.policies.stage1 import Stage1Config, train_stage1
        >>> from vlapro_envs.policies.vbe import VBEConfig
        >>> rng = np.random.default_rng(0)  # four made-up 30-step demos of two tasks
        >>> demos = [{"observations": rng.normal(size=(31, 39)), "actions": rng.uniform(-1, 1, (30, 4)),
        ...           "task": t, "instruction": f"do {t}"} for t in ("reach", "push") for _ in range(2)]
        >>> data = BehaviorSequences(demos, frame_skip=4)
        >>> embed = InstructionEncoder(FunctionEmbedder(lambda texts: [[len(t), 1.0, 0.5, t.count("u")]
        ...                                                            for t in texts], id="toy"))
        >>> s1 = train_stage1(data, embed, Stage1Config(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2),
        ...                   steps=2, batch_size=4, instruction_dim=4, progress=False))
        >>> cfg = BehaviorVLAConfig(K=2, steps=2, batch_size=16, flow_hidden=16, pbd_hidden=16, progress=False)
        >>> bank = build_prototype_bank(s1, data, embed, PrototypeConfig(K=2, kappa=0.1))
        >>> model = BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=4, pooled=data.pooled,
        ...                     stage1=s1, bank=bank)
        >>> _ = train_stage2(model, data, embed)
        >>> env = PhasePriorWrapper(gym.make("VLAPro/reach-v0", max_episode_steps=20), model, embed,
        ...                         residual=True, guidance=0.5)
        >>> {k: s.shape for k, s in env.observation_space.items()}
        {'observation': (39,), 'z_phase': (16,), 'prior_mean': (4,), 'prior_scale': (4,)}
        >>> obs, info = env.reset(seed=0)
        >>> len(info["phase_prior"]["tasks"]), info["phase_prior"]["step_in_chunk"]
        (2, 0)
        >>> for _ in range(5):
        ...     obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        >>> info["phase_prior"]["step_in_chunk"], bool((obs["prior_scale"] > 0).all())
        (1, True)
        >>> env.close()
    """

    @property
    def spec(self) -> None:
        """``None``: the model and embedder are live objects a spec cannot hold, so no spec can rebuild
        this wrapper; Gymnasium's ``check_env`` then skips its rebuild checks (as for any env without
        a spec), and wrappers above this one report no spec either."""
        return None

    def __init__(
        self,
        env: gym.Env[ObsType, ActType],
        model: "BehaviorVLA",
        embed: Callable[[Sequence[str]], Any] | None = None,
        *,
        guidance: float = 1.0,
        residual: bool = False,
        flat: bool = False,
        K: int | None = None,
        phase_engine: str = "fused",
    ) -> None:
        from vlapro_envs.policies.behavior_vla import BehaviorVLA
        from vlapro_envs.policies.online_prior import OnlinePrior

        if not isinstance(model, BehaviorVLA):
            raise WrapperArgumentError(f"model must be a vlapro_envs.policies.behavior_vla.BehaviorVLA, got {type(model).__name__}: {model!r:.200}")
        if not model.config.use_pbd or model.pbd is None:
            raise WrapperArgumentError(
                f"a phase prior needs the PBD: this model's config has use_pbd={model.config.use_pbd!r} "
                f"(ablation {model.config.name!r}); train one with BehaviorVLAConfig(use_pbd=True)"
            )
        if embed is not None and not callable(embed):
            raise WrapperArgumentError(f"embed must be a callable list[str] -> (n, d) tensor, or None, got {embed!r}")
        if isinstance(guidance, bool) or not isinstance(guidance, (int, float, np.integer, np.floating)) \
                or not math.isfinite(guidance) or guidance < 0:
            raise WrapperArgumentError(f"guidance (lambda) must be a finite number >= 0, got {guidance!r}")
        for name, v in (("residual", residual), ("flat", flat)):
            if not isinstance(v, bool):
                raise WrapperArgumentError(f"{name} must be a bool, got {v!r}")
        if K is not None:
            if isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1:
                raise WrapperArgumentError(f"K must be None or an int >= 1 (prototypes pooled by eq. 6), got {K!r}")
            if model.bank is None:
                raise WrapperArgumentError(f"K={K!r} sets the prototypes retrieved, but this model has no VBE and no bank "
                                           f"(ablation {model.config.name!r}); leave K=None")
            if K > len(model.bank):
                raise WrapperArgumentError(f"K={K!r} exceeds the prototype bank's {len(model.bank)} rows")
            K = int(K)
        inner_obs, inner_act = env.observation_space, env.action_space
        self._dict_obs = isinstance(inner_obs, spaces.Dict)
        state_space = inner_obs["state"] if self._dict_obs and "state" in inner_obs.spaces else inner_obs
        if not isinstance(state_space, spaces.Box) or state_space.shape != (model.obs_dim,):
            raise SpaceMismatchError(f"the env's observation space must be a Box of shape ({model.obs_dim},) (the model's "
                                     f"obs_dim), or a Dict with such a 'state' entry (obs_mode='state+pixels'), got {inner_obs}")
        if model.prior_reads_pixels and not (self._dict_obs and "pixels" in inner_obs.spaces):
            raise SpaceMismatchError(f"this model's prior reads pixels (a pixel VBE, or context_obs='frame'): wrap an env "
                                     f"made with obs_mode='state+pixels' "
                                     f"(a Dict observation with 'state' and 'pixels'), got {inner_obs}")
        if not isinstance(inner_act, spaces.Box) or inner_act.shape != (model.action_dim,):
            raise SpaceMismatchError(f"the env's action space must be a Box of shape ({model.action_dim},) (the model's "
                                     f"action_dim), got {inner_act}")

        gym.utils.RecordConstructorArgs.__init__(self, guidance=guidance, residual=residual, flat=flat, K=K,
                                                 phase_engine=phase_engine)
        gym.Wrapper.__init__(self, env)

        if embed is None:
            from vlapro_envs.policies.base import InstructionEncoder

            embed = InstructionEncoder()
        self.model = model
        self.embed = embed
        self.guidance = float(guidance)
        self.residual = residual
        self.flat = flat
        self.replan = int(model.replan)
        # it checks the embeddings' shape and the phase engine's name
        self.online = OnlinePrior(model, embed, K=K, phase_engine=phase_engine)

        D, A = int(model.d), int(model.action_dim)
        f32 = np.float32
        parts = {
            "z_phase": spaces.Box(-np.inf, np.inf, (D,), dtype=f32),
            "prior_mean": spaces.Box(-np.inf, np.inf, (A,), dtype=f32),
            "prior_scale": spaces.Box(0.0, np.inf, (A,), dtype=f32),
        }
        if flat:
            self.observation_space = spaces.Box(
                np.concatenate([state_space.low.astype(f32)] + [p.low for p in parts.values()]),
                np.concatenate([state_space.high.astype(f32)] + [p.high for p in parts.values()]),
                dtype=f32,
            )
        elif self._dict_obs:
            # the env's own entries first ('state', 'pixels'), one level, as SB3's MultiInputPolicy needs
            self.observation_space = spaces.Dict([*inner_obs.spaces.items(), *parts.items()])
        else:
            # a sequence of pairs keeps this order (a plain dict would be sorted by key)
            self.observation_space = spaces.Dict([("observation", inner_obs), *parts.items()])
        self._low = np.asarray(inner_act.low, dtype=np.float64)
        self._high = np.asarray(inner_act.high, dtype=np.float64)

        self._t = 0
        self._z_phase: np.ndarray | None = None
        self._mean: np.ndarray | None = None  # (H, A) of the last phase step
        self._scale: np.ndarray | None = None
        self._needs_reset = True

    # ----------------------------------------------------------------- BehaviorVLA eq. 6-10
    def _state(self, obs: Any) -> np.ndarray:
        return np.asarray(obs["state"] if self._dict_obs else obs, dtype=np.float32)

    def _phase_step(self, obs: Any, a_prev: np.ndarray | None) -> None:
        """Eq. 7 from ``(O_t, a_{t-1})``, then eq. 8-10: the prior over the next ``H`` actions."""
        o = self._state(obs)[None]
        px = np.asarray(obs["pixels"])[None] if self.online.needs_pixels else None
        z_phase, prior = self.online.observe(o, None if a_prev is None else a_prev[None], px)
        self._z_phase = z_phase[0].numpy().astype(np.float32)
        self._mean = prior.mean[0].numpy().astype(np.float32)
        self._scale = prior.scale[0].numpy().astype(np.float32)

    @property
    def step_in_chunk(self) -> int:
        """``j = t mod replan``: the prior chunk's entry that is the current step's prior action."""
        return self._t % self.replan

    @property
    def prior_action(self) -> tuple[np.ndarray, np.ndarray]:
        """``(mu_t, sigma_t)``, the current step's prior mean and standard deviation, each ``(A,)``."""
        if self._mean is None:
            raise ResetNeeded("PhasePriorWrapper: call reset() first")
        j = self.step_in_chunk
        return self._mean[j].copy(), self._scale[j].copy()

    def _observation(self, obs: Any) -> Any:
        mu, sigma = self.prior_action
        if self.flat:
            return np.concatenate([self._state(obs), self._z_phase, mu, sigma]).astype(np.float32)
        parts = {"z_phase": self._z_phase.copy(), "prior_mean": mu, "prior_scale": sigma}
        if self._dict_obs:
            return {**obs, **parts}
        return {"observation": obs, **parts}

    def _annotate(self, info: dict[str, Any], phase_step: bool, executed: np.ndarray | None) -> dict[str, Any]:
        weights = self.online.weights
        info["phase_prior"] = {
            "tasks": list(self.online.retrieved[0]) if self.online.retrieved else [],
            "weights": [] if weights is None else [float(w) for w in weights[0]],
            "normalized_by": self.online.normalized_by[0] if self.online.normalized_by else None,
            "step_in_chunk": self.step_in_chunk,
            "phase_step": phase_step,
            "executed_action": None if executed is None else np.array(executed, copy=True),
        }
        return info

    # ----------------------------------------------------------------- gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env, retrieve the episode's prototype (eq. 6) and compute the first prior."""
        obs, info = self.env.reset(seed=seed, options=options)
        instruction = info.get("instruction")
        if instruction is None:
            raise InfoContractError(f"PhasePriorWrapper needs info['instruction'] at reset (the suite's info contract); "
                                    f"this env's info has {sorted(info)}")
        if not isinstance(instruction, str) or not instruction.strip():
            raise InfoContractError(f"info['instruction'] must be a non-empty str, got {instruction!r}")
        task = info.get("task")  # read only by a model normalising per task (BehaviorVLAConfig.normalization)
        self.online.begin(self._state(obs)[None], [instruction], [task if isinstance(task, str) else None],
                          pixels=np.asarray(obs["pixels"])[None] if self.online.needs_pixels else None)
        self._t = 0
        self._phase_step(obs, None)
        self._needs_reset = False
        return self._observation(obs), self._annotate(info, True, None)

    def step(self, action: ActType) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Execute ``action`` (residual: ``clip(guidance * mu_t + action)``); every ``replan`` steps a phase step."""
        if self._needs_reset:
            raise ResetNeeded("PhasePriorWrapper: call reset() before step() (and after an episode ends)")
        if self.residual:
            a = np.asarray(action, dtype=np.float64)
            if a.shape != self._low.shape:
                from vlapro_envs.env import ActionError

                raise ActionError(f"action must have shape {self._low.shape}, got {a.shape}: {action!r}")
            mu, _ = self.prior_action
            executed = np.clip(self.guidance * mu.astype(np.float64) + a, self._low, self._high)
            executed = executed.astype(self.action_space.dtype)
        else:
            executed = action
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self._t += 1
        phase_step = self._t % self.replan == 0
        if phase_step:
            a_prev = np.clip(np.asarray(executed, dtype=np.float64), self._low, self._high).astype(np.float32)
            self._phase_step(obs, a_prev)
        if terminated or truncated:
            self._needs_reset = True
        return self._observation(obs), reward, terminated, truncated, self._annotate(info, phase_step, executed)
