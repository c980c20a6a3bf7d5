"""BehaviorVLA's Phase-Conditioned Behavior Decoder: anchors, progress attention, Gaussian chunk prior.

BehaviorVLA sec. 3.3.1 (eq. 8-10) and its training loss, sec. 3.4.2 (eq. 20). The *Predictor* of
the predictor-corrector pair: the retrieved prototype ``z_proto`` is unfolded into ``H`` latent
anchors ``M = G(z_proto) (+) P_pos`` (eq. 8); the online phase state ``z_phase`` queries them,
``c_t = Progress-Attn(Q=z_phase, K=M, V=M)`` (eq. 9); two heads map ``c_t`` to a diagonal
Gaussian over the next action chunk, ``N(mu(c_t), diag(exp(sigma(c_t))))`` (eq. 10). Its mean is
the ``mu_prior`` that :mod:`vlapro_envs.policies.flow` injects into the flow policy (eq. 11).

Choices the paper leaves open (ours, documented):

- ``(+)`` in eq. 8 is addition of a learned ``(H, D)`` positional table (init ``N(0, 0.02^2)``);
  ``G`` is an MLP ``D -> hidden -> H*D`` (GELU).
- Progress-Attn is standard multi-head attention (:class:`torch.nn.MultiheadAttention`) with
  ``z_phase`` as a single query token over the ``H`` anchors; query and anchors are LayerNorm'ed
  first (pre-norm, as in :mod:`vlapro_envs.policies.vbe`). ``c_t`` is the attention output itself, no residual
  (eq. 9 as written). The head-averaged attention weights (B, H) are returned on request.
- ``sigma`` of eq. 10 is a *log-variance* (the covariance is ``diag(exp(sigma))``). It is
  squashed softly into ``[log_var_min, log_var_max]`` by a scaled ``tanh`` so that the NLL can
  neither collapse to ``-inf`` nor flatten out; ``mu`` is unconstrained.
- Eq. 20's expectation is a mean over the batch of the log-density summed over the ``H`` chunk
  steps and the action dimensions; steps with ``mask`` False (padding past an episode's end) are
  left out of the sum. The full Gaussian log-density, ``0.5*log(2*pi)`` included, is used.

Shapes: ``z_proto``, ``z_phase`` (B, D); prior mean and log-variance (B, H, A); actions are the
chunk ``a_{t:t+H}`` in whatever units the caller trains in.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping, NamedTuple

import torch
from torch import nn

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError

from ._seeded import seeded_build
from .errors import PolicyInputError

__all__ = [
    "PBDConfig",
    "GaussianPrior",
    "PhaseBehaviorDecoder",
    "prior_nll",
]

_LOG_2PI = math.log(2.0 * math.pi)




@dataclass(frozen=True)
class PBDConfig:
    """Sizes of the PBD (BehaviorVLA sec. 3.3.1).

    Fields: ``d_model`` D, the size of ``z_proto`` and ``z_phase`` (the VBE's ``d_model``);
    ``horizon`` H, the prior's chunk length; ``action_dim`` A; ``n_heads`` heads of eq. 9's
    progress attention (must divide D); ``hidden`` width of the generator ``G`` and of the mean
    and log-variance heads; ``log_var_min`` < ``log_var_max`` bounds of the log-variance.

    Example:
        >>> PBDConfig(d_model=32, horizon=4).horizon
        4
        >>> try:
        ...     PBDConfig(n_heads=3)
        ... except ConfigError as e:
        ...     print(e.field)
        PBDConfig.n_heads
    """

    d_model: int = 64
    horizon: int = 8
    action_dim: int = 4
    n_heads: int = 4
    hidden: int = 128
    log_var_min: float = -8.0
    log_var_max: float = 2.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.startswith("log_var"):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"PBDConfig.{f.name}", v, "must be a finite float")
                continue
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"PBDConfig.{f.name}", v, "must be an int")
            if v < 1:
                raise ConfigError(f"PBDConfig.{f.name}", v, "must be >= 1")
        if self.d_model % self.n_heads:
            raise ConfigError("PBDConfig.n_heads", self.n_heads, f"must divide d_model={self.d_model}")
        if not self.log_var_min < self.log_var_max:
            raise ConfigError("PBDConfig.log_var_max", self.log_var_max,
                                 f"must be > log_var_min={self.log_var_min}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PBDConfig":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`)."""
        return from_dict(cls, d)


class GaussianPrior(NamedTuple):
    """BehaviorVLA eq. 10: ``N(mean, diag(exp(log_var)))`` over a chunk; both (B, H, A)."""

    mean: torch.Tensor
    log_var: torch.Tensor

    @property
    def scale(self) -> torch.Tensor:
        """Standard deviation ``exp(0.5 * log_var)``, (B, H, A)."""
        return torch.exp(0.5 * self.log_var)


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


class PhaseBehaviorDecoder(nn.Module):
    """Phase-Conditioned Behavior Decoder (BehaviorVLA sec. 3.3.1, eq. 8-10).

    ``forward(z_proto, z_phase)`` -> :class:`GaussianPrior` over the next H-step action chunk;
    train it with :func:`prior_nll` (eq. 20).

    Example:
        >>> import torch
        >>> pbd = PhaseBehaviorDecoder(PBDConfig(d_model=32, horizon=4, action_dim=4), seed=0)
        >>> z_proto, z_phase = torch.randn(2, 32), torch.randn(2, 32)
        >>> prior, attn = pbd(z_proto, z_phase, return_attention=True)
        >>> tuple(prior.mean.shape), tuple(prior.log_var.shape), tuple(attn.shape)
        ((2, 4, 4), (2, 4, 4), (2, 4))
        >>> bool(torch.allclose(attn.sum(-1), torch.ones(2)))
        True
        >>> loss = prior_nll(prior, torch.zeros(2, 4, 4))
        >>> loss.backward()
    """

    def __init__(self, config: PBDConfig | None = None, *, seed: int | None = None):
        super().__init__()
        cfg = config if config is not None else PBDConfig()
        if not isinstance(cfg, PBDConfig):
            raise PolicyInputError(f"config must be a PBDConfig, got {type(cfg).__name__}")
        self.config = cfg
        seeded_build(self._build, seed)

    def _build(self) -> None:
        cfg = self.config
        D, H, A = cfg.d_model, cfg.horizon, cfg.action_dim
        self.generator = _mlp(D, cfg.hidden, H * D)  # G_phi of eq. 8
        self.pos = nn.Parameter(torch.randn(H, D) * 0.02)  # P_pos of eq. 8
        self.norm_q = nn.LayerNorm(D)
        self.norm_kv = nn.LayerNorm(D)
        self.attn = nn.MultiheadAttention(D, cfg.n_heads, batch_first=True)  # eq. 9
        self.mean_head = _mlp(D, cfg.hidden, H * A)  # mu_psi of eq. 10
        self.log_var_head = _mlp(D, cfg.hidden, H * A)  # sigma_psi of eq. 10

    def _check(self, name: str, x: torch.Tensor, shape: tuple) -> None:
        if not isinstance(x, torch.Tensor):
            raise PolicyInputError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() != len(shape) or any(s is not None and x.shape[i] != s
                                        for i, s in enumerate(shape)):
            want = tuple("B" if s is None else s for s in shape)
            raise PolicyInputError(f"{name} must have shape {want}, got {tuple(x.shape)}")

    def anchors(self, z_proto: torch.Tensor) -> torch.Tensor:
        """BehaviorVLA eq. 8: ``M = G(z_proto) (+) P_pos``; (B, D) -> (B, H, D)."""
        cfg = self.config
        self._check("z_proto", z_proto, (None, cfg.d_model))
        M = self.generator(z_proto).unflatten(-1, (cfg.horizon, cfg.d_model))
        return M + self.pos

    def context(self, z_phase: torch.Tensor, anchors: torch.Tensor,
                return_attention: bool = False):
        """BehaviorVLA eq. 9: ``c_t = Progress-Attn(Q=z_phase, K=M, V=M)``; -> (B, D).

        ``z_phase`` (B, D) is one query token over the H anchors (B, H, D). With
        ``return_attention`` also returns the head-averaged attention weights (B, H).
        """
        cfg = self.config
        self._check("z_phase", z_phase, (None, cfg.d_model))
        self._check("anchors", anchors, (z_phase.shape[0], cfg.horizon, cfg.d_model))
        q = self.norm_q(z_phase).unsqueeze(1)  # (B, 1, D)
        kv = self.norm_kv(anchors)
        c, w = self.attn(q, kv, kv, need_weights=return_attention, average_attn_weights=True)
        c = c.squeeze(1)
        if return_attention:
            return c, w.squeeze(1)
        return c

    def forward(self, z_proto: torch.Tensor, z_phase: torch.Tensor,
                return_attention: bool = False):
        """BehaviorVLA eq. 8-10: the Gaussian prior over the next chunk ``a_{t:t+H}``.

        Returns a :class:`GaussianPrior` (mean, log_var both (B, H, A)); with
        ``return_attention`` a pair ``(prior, attention)``, attention (B, H) from eq. 9.
        """
        cfg = self.config
        self._check("z_proto", z_proto, (None, cfg.d_model))
        self._check("z_phase", z_phase, (z_proto.shape[0], cfg.d_model))
        c, w = self.context(z_phase, self.anchors(z_proto), return_attention=True)
        shape = (cfg.horizon, cfg.action_dim)
        mean = self.mean_head(c).unflatten(-1, shape)
        raw = self.log_var_head(c).unflatten(-1, shape)
        lo, hi = cfg.log_var_min, cfg.log_var_max
        log_var = lo + (hi - lo) * 0.5 * (torch.tanh(raw) + 1.0)  # soft clamp into [lo, hi]
        prior = GaussianPrior(mean, log_var)
        return (prior, w) if return_attention else prior


def prior_nll(prior: GaussianPrior, actions: torch.Tensor,
              mask: torch.Tensor | None = None) -> torch.Tensor:
    """BehaviorVLA eq. 20: ``-E[sum_k log N(a_0^(k) | mu^(k), sigma^(k))]``, a scalar.

    ``prior`` from :class:`PhaseBehaviorDecoder` (mean, log_var (B, H, A)); ``actions`` the
    expert chunk (B, H, A); ``mask`` (B, H) bool, True on valid steps (None: all valid). The
    negative log-density is summed over valid steps and action dims, then averaged over B.

    Example:
        >>> import torch
        >>> p = GaussianPrior(torch.zeros(1, 2, 1), torch.zeros(1, 2, 1))
        >>> round(float(prior_nll(p, torch.zeros(1, 2, 1))), 4)  # 2 * 0.5 * log(2 pi)
        1.8379
    """
    if not isinstance(prior, tuple) or len(prior) != 2:
        raise PolicyInputError(f"prior must be a GaussianPrior, got {type(prior).__name__}")
    mean, log_var = prior
    if mean.dim() != 3 or log_var.shape != mean.shape:
        raise PolicyInputError(f"prior mean and log_var must both be (B, H, A); got "
                         f"{tuple(mean.shape)} and {tuple(log_var.shape)}")
    if actions.shape != mean.shape:
        raise PolicyInputError(f"actions must have shape {tuple(mean.shape)} (B, H, A) like the "
                         f"prior, got {tuple(actions.shape)}")
    if mask is not None:
        if mask.shape != mean.shape[:2]:
            raise PolicyInputError(f"mask must have shape {tuple(mean.shape[:2])} (B, H), "
                             f"got {tuple(mask.shape)}")
        mask = mask.to(torch.bool)
        # padded steps may hold anything (NaN included): zero them before the density
        actions = actions.masked_fill(~mask.unsqueeze(-1), 0.0)
    nll = 0.5 * (_LOG_2PI + log_var + (actions - mean).pow(2) * torch.exp(-log_var))
    per_step = nll.sum(-1)  # (B, H)
    if mask is not None:
        per_step = torch.where(mask, per_step, torch.zeros_like(per_step))
    return per_step.sum(-1).mean()
