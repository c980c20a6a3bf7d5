"""BehaviorVLA's Visuomotor Behavior Encoder: causal three-stream Mamba blocks and the online phase state.

BehaviorVLA sec. 3.2 (eq. 2-5, 7) and appendix B.1.2. Each block holds three streams (vision,
action, behavior); each stream is one real :class:`mambapy.mamba.ResidualBlock` (RMSNorm, Mamba
mixer with d_state 16, d_conv 4, expand 2, residual), then vision<->action mutual attention
(eq. 4) and behavior -> [vision; action] attention (eq. 5).

Reading of eq. 4-5 used here (documented choice): the attention is *per step*. At step ``t`` a
stream attends only to the other streams' tokens at the same step ``t`` -- eq. 4's key set is one
token (``h~_t^(a)`` or ``h~_t^(v)``), eq. 5's is two (``K_t = [h~_t^(v); h~_t^(a)]``). This keeps
the encoder causal and every env step O(1), as eq. 7 needs; all history reaches step ``t``
through the Mamba states. With one key, softmax is identically 1, so eq. 4's ``Attn`` equals
``W_o (W_v k + b_v) + b_o`` exactly: :class:`MutualAttention` holds only those projections (query
and key projections would get no gradient). Eq. 4's two updates are simultaneous (both read the
pre-update tokens); eq. 5 reads the updated ones. Queries and keys are LayerNorm'ed before
attention (pre-norm; the paper does not say); eq. 3's ``LayerNorm`` is mambapy's RMSNorm.

Inputs: ``obs`` (B, T, obs_dim) states, or (B, T, C, H, W) pixels with ``vision="pixels"``;
``prev_actions`` (B, T, action_dim) where ``prev_actions[:, t] = a_{t-1}`` (zeros at t=0; see
:func:`shift_actions`). The behavior stream starts from one learned token repeated each step.

Outputs (:class:`VBEOutput`): behavior tokens per step; ``z_proto`` = mean of the behavior tokens
over the valid steps (sec. 3.2.2); ``z_phase`` = the behavior token at the last valid step.
:meth:`VBE.step` is eq. 7: ``z_phase_t, state = vbe.step(state, obs_t, a_prev)`` in O(1) per step
through Mamba's recurrent step; under ``torch.no_grad`` it runs a fused path that batches the
three streams of a layer (stacked weights, one ``bmm`` per projection), and ``engine="native"``
/ ``"native-int8"`` run the same step as one C++ call (:mod:`vlapro_envs.policies.phase_kernel`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Mapping, NamedTuple

import torch
import torch.nn.functional as F
from mambapy.mamba import MambaConfig, ResidualBlock
from torch import nn

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError

from ._seeded import seeded_build
from .errors import PolicyInputError, UnsupportedModelError
from .vision import IMAGE_ENCODERS, LightCNN, make_image_encoder

__all__ = [
    "VBEConfig",
    "VBE",
    "VBEOutput",
    "PhaseState",
    "CausalThreeStreamBlock",
    "MutualAttention",
    "BehaviorQuery",
    "LightCNN",
    "shift_actions",
    "prototype_mean",
    "PHASE_ENGINES",
]

STREAMS = ("vision", "action", "behavior")
PHASE_ENGINES = ("mambapy", "fused", "native", "native-int8")




@dataclass(frozen=True)
class VBEConfig:
    """Sizes of the VBE.

    Defaults are CPU-friendly (L=2 blocks, D=64); :meth:`paper` gives appendix B.1.2's sizes
    (L=8, D=256, d_state 16, d_conv 4, expand 2).

    Fields: ``obs_dim`` state size (Meta-World: 39); ``action_dim`` (Meta-World: 4);
    ``d_model`` D; ``n_layers`` L, the number of three-stream blocks; ``d_state``, ``d_conv``,
    ``expand`` the Mamba layers' SSM sizes; ``n_heads`` heads of eq. 5's attention (divides D);
    ``vision`` ``"state"`` (linear embedding of the state) or ``"pixels"`` (:class:`LightCNN`);
    ``image_channels``, ``cnn_width`` the CNN's input channels and first width; ``image_encoder``
    (:data:`~vlapro_envs.policies.vision.IMAGE_ENCODERS`) ``"light_cnn"`` (default, the paper's
    "LightweightCNN" as we build it) or ``"keypoints"`` (spatial soft-argmax, ours).
    """

    obs_dim: int = 39
    action_dim: int = 4
    d_model: int = 64
    n_layers: int = 2
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    n_heads: int = 4
    vision: str = "state"
    image_channels: int = 3
    cnn_width: int = 16
    image_encoder: str = "light_cnn"

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "vision":
                if v not in ("state", "pixels"):
                    raise ConfigError("VBEConfig.vision", v, "must be 'state' or 'pixels'")
                continue
            if f.name == "image_encoder":
                if v not in IMAGE_ENCODERS:
                    raise ConfigError("VBEConfig.image_encoder", v, f"must be one of {IMAGE_ENCODERS}")
                continue
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"VBEConfig.{f.name}", v, "must be an int")
            if v < 1:
                raise ConfigError(f"VBEConfig.{f.name}", v, "must be >= 1")
        if self.d_conv < 2:
            raise ConfigError("VBEConfig.d_conv", self.d_conv, "must be >= 2")
        if self.d_model % self.n_heads:
            raise ConfigError("VBEConfig.n_heads", self.n_heads, f"must divide d_model={self.d_model}")

    @classmethod
    def paper(cls, **overrides) -> "VBEConfig":
        """BehaviorVLA appendix B.1.2: L=8 blocks, D=256, d_state 16, d_conv 4, expand 2."""
        kw = dict(d_model=256, n_layers=8, d_state=16, d_conv=4, expand=2, n_heads=8)
        kw.update(overrides)
        return cls(**kw)

    def mamba_config(self) -> MambaConfig:
        return MambaConfig(d_model=self.d_model, n_layers=1, d_state=self.d_state,
                           expand_factor=self.expand, d_conv=self.d_conv)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "VBEConfig":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`)."""
        return from_dict(cls, d)


class MutualAttention(nn.Module):
    """BehaviorVLA eq. 4, one direction, per step: ``h_q + Attn(Q=h_q, K=h_k, V=h_k)``.

    The key set at step t is the other stream's single token at step t, so softmax over it is 1
    and ``Attn = W_o (W_v h_k + b_v) + b_o`` exactly (see the module docstring). Returns the
    attention term; the caller adds the residual.
    """

    def __init__(self, d_model: int):
        super().__init__()
        self.v_proj = nn.Linear(d_model, d_model)
        self.o_proj = nn.Linear(d_model, d_model)

    def forward(self, key: torch.Tensor) -> torch.Tensor:
        return self.o_proj(self.v_proj(key))


class BehaviorQuery(nn.Module):
    """BehaviorVLA eq. 5, per step: ``Attn(Q=h~_t^(z), K=K_t, V=K_t)``, ``K_t = [h~_t^(v); h~_t^(a)]``.

    Multi-head attention of one query over the S tokens of step t. ``q`` (..., D), ``kv``
    (..., S, D) -> (..., D). Returns the attention term; the caller adds the residual.
    """

    def __init__(self, d_model: int, n_heads: int):
        super().__init__()
        self.n_heads = n_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.kv_proj = nn.Linear(d_model, 2 * d_model)
        self.o_proj = nn.Linear(d_model, d_model)

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        H = self.n_heads
        D = q.shape[-1]
        dh = D // H
        qh = self.q_proj(q).unflatten(-1, (H, dh))  # (..., H, dh)
        k, v = self.kv_proj(kv).chunk(2, dim=-1)  # (..., S, D)
        k = k.unflatten(-1, (H, dh))
        v = v.unflatten(-1, (H, dh))
        scores = torch.einsum("...hd,...shd->...hs", qh, k) / math.sqrt(dh)
        w = scores.softmax(dim=-1)
        out = torch.einsum("...hs,...shd->...hd", w, v).flatten(-2)
        return self.o_proj(out)


class CausalThreeStreamBlock(nn.Module):
    """One causal three-stream block (BehaviorVLA sec. 3.2.1, eq. 2-5).

    Eq. 2-3: each stream is a mambapy ``ResidualBlock`` (ZOH-discretised selective SSM, gate,
    residual). Eq. 4: vision <-> action mutual attention at each step. Eq. 5: the behavior stream
    attends to ``[vision; action]`` of the same step. ``forward`` takes (B, T, D) streams; ``step``
    takes (B, D) tokens and one mambapy cache ``(h, inputs)`` per stream.
    """

    def __init__(self, cfg: VBEConfig):
        super().__init__()
        D = cfg.d_model
        mc = cfg.mamba_config()
        self.mamba = nn.ModuleList([ResidualBlock(mc) for _ in STREAMS])  # v, a, z
        self.norm_v = nn.LayerNorm(D)
        self.norm_a = nn.LayerNorm(D)
        self.attn_v = MutualAttention(D)  # vision queries action
        self.attn_a = MutualAttention(D)  # action queries vision
        self.norm_z = nn.LayerNorm(D)
        self.norm_k = nn.LayerNorm(D)
        self.attn_z = BehaviorQuery(D, cfg.n_heads)

    def fuse(self, v: torch.Tensor, a: torch.Tensor, z: torch.Tensor):
        """Eq. 4 then eq. 5 on the Mamba outputs; works on (..., D) tokens of any leading shape."""
        nv, na = self.norm_v(v), self.norm_a(a)
        v, a = v + self.attn_v(na), a + self.attn_a(nv)  # eq. 4 (simultaneous)
        keys = self.norm_k(torch.stack([v, a], dim=-2))  # K_t, (..., 2, D)
        z = z + self.attn_z(self.norm_z(z), keys)  # eq. 5
        return v, a, z

    def forward(self, v, a, z):
        v, a, z = (m(x) for m, x in zip(self.mamba, (v, a, z)))  # eq. 2-3 per stream
        return self.fuse(v, a, z)

    def step(self, v, a, z, caches):
        outs, new = [], []
        for m, x, c in zip(self.mamba, (v, a, z), caches):
            y, c = m.step(x, c)
            outs.append(y)
            new.append(c)
        return (*self.fuse(*outs), new)


class VBEOutput(NamedTuple):
    tokens: torch.Tensor  # (B, T, D) behavior tokens h~_t^(z) after the last block
    z_proto: torch.Tensor  # (B, D) mean over valid steps (sec. 3.2.2)
    z_phase: torch.Tensor  # (B, D) token at the last valid step (eq. 7)


@dataclass
class PhaseState:
    """Recurrent state of eq. 7: per layer the three streams' mambapy caches, stacked.

    ``h[l]`` (3, B, ED, N) SSM states and ``inputs[l]`` (3, B, ED, d_conv-1) the last conv
    inputs of layer ``l`` (streams in order vision, action, behavior); ``t`` steps taken;
    ``z_phase`` the last output (None before the first step). Size is independent of ``t``.
    """

    h: list[torch.Tensor]
    inputs: list[torch.Tensor]
    t: int = 0
    z_phase: torch.Tensor | None = None


def shift_actions(actions: torch.Tensor) -> torch.Tensor:
    """``a_{t-1}`` aligned with ``O_t`` (eq. 7): prepend zeros, drop the last action. (B, T, A)."""
    return torch.cat([torch.zeros_like(actions[:, :1]), actions[:, :-1]], dim=1)


def prototype_mean(tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """BehaviorVLA sec. 3.2.2: ``z_proto = 1/T sum_t h~_t^(z)`` over the valid (mask True) steps."""
    if mask is None:
        return tokens.mean(dim=1)
    m = mask.to(tokens.dtype).unsqueeze(-1)
    return (tokens * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)


class VBE(nn.Module):
    """Visuomotor Behavior Encoder (BehaviorVLA sec. 3.2, eq. 2-5 and 7; appendix B.1.2).

    Example:
        >>> import torch
        >>> vbe = VBE(VBEConfig(d_model=32, n_layers=2), seed=0).eval()
        >>> obs, act = torch.randn(2, 5, 39), torch.randn(2, 5, 4)
        >>> out = vbe(obs, shift_actions(act))
        >>> tuple(out.tokens.shape), tuple(out.z_proto.shape), tuple(out.z_phase.shape)
        ((2, 5, 32), (2, 32), (2, 32))
        >>> state = vbe.init_state(2)
        >>> with torch.no_grad():
        ...     for t in range(5):
        ...         z, state = vbe.step(state, obs[:, t], shift_actions(act)[:, t])
        >>> bool((z - out.z_phase).abs().max() < 1e-4)
        True
    """

    def __init__(self, config: VBEConfig | None = None, *, seed: int | None = None):
        super().__init__()
        cfg = config if config is not None else VBEConfig()
        if not isinstance(cfg, VBEConfig):
            raise PolicyInputError(f"config must be a VBEConfig, got {type(cfg).__name__}")
        self.config = cfg
        seeded_build(self._build, seed)
        self._fused = None
        self._fused_key = None
        self._native: dict = {}
        self._step_params: list | None = None

    def __getstate__(self) -> dict:
        """Copies and pickles drop the derived step engines (the native one holds a loaded C++ module)."""
        state = self.__dict__.copy()
        state.update(_fused=None, _fused_key=None, _native={}, _step_params=None)
        return state

    def _build(self) -> None:
        cfg = self.config
        D = cfg.d_model
        if cfg.vision == "state":
            self.vision_embed = nn.Linear(cfg.obs_dim, D)
        else:
            self.vision_embed = make_image_encoder(cfg.image_encoder, cfg.image_channels, D, cfg.cnn_width)
        self.action_embed = nn.Linear(cfg.action_dim, D)
        self.behavior_token = nn.Parameter(torch.randn(D) * 0.02)
        self.blocks = nn.ModuleList([CausalThreeStreamBlock(cfg) for _ in range(cfg.n_layers)])
        self.out_norm = nn.LayerNorm(D)

    # ------------------------------------------------------------------ inputs
    def _embed_obs(self, obs: torch.Tensor, lead: int) -> torch.Tensor:
        cfg = self.config
        if cfg.vision == "state":
            if obs.shape[-1] != cfg.obs_dim or obs.dim() != lead + 1:
                raise PolicyInputError(f"obs must be (*, {cfg.obs_dim}) with {lead} leading dims, "
                                 f"got {tuple(obs.shape)}")
            return self.vision_embed(obs)
        if obs.dim() != lead + 3 or obs.shape[-3] != cfg.image_channels:
            raise PolicyInputError(f"pixel obs must be (*, {cfg.image_channels}, H, W) with {lead} "
                             f"leading dims, got {tuple(obs.shape)}")
        shape = obs.shape[:lead]
        return self.vision_embed(obs.reshape(-1, *obs.shape[lead:])).reshape(*shape, -1)

    def _embed_act(self, a: torch.Tensor, lead: int) -> torch.Tensor:
        if a.dim() != lead + 1 or a.shape[-1] != self.config.action_dim:
            raise PolicyInputError(f"prev_actions must be (*, {self.config.action_dim}) with {lead} "
                             f"leading dims, got {tuple(a.shape)}")
        return self.action_embed(a)

    # ----------------------------------------------------------------- forward
    def forward(self, obs: torch.Tensor, prev_actions: torch.Tensor,
                mask: torch.Tensor | None = None) -> VBEOutput:
        """Whole sequences: ``obs`` (B, T, ...), ``prev_actions`` (B, T, A) = a_{t-1}.

        ``mask`` (B, T) bool, True on valid steps; padding must come after the valid steps (the
        model is causal, so padded steps never change the valid ones).
        """
        v = self._embed_obs(obs, 2)
        a = self._embed_act(prev_actions, 2)
        B, T = v.shape[:2]
        if a.shape[:2] != (B, T):
            raise PolicyInputError(f"obs has (B, T)={(B, T)}, prev_actions {tuple(a.shape[:2])}")
        z = self.behavior_token.expand(B, T, -1)
        for blk in self.blocks:
            v, a, z = blk(v, a, z)
        tokens = self.out_norm(z)
        if mask is None:
            return VBEOutput(tokens, tokens.mean(dim=1), tokens[:, -1])
        mask = mask.to(torch.bool)
        if mask.shape != (B, T):
            raise PolicyInputError(f"mask must be (B, T)={(B, T)}, got {tuple(mask.shape)}")
        if (mask[:, 1:] & ~mask[:, :-1]).any():
            raise PolicyInputError("mask must be True on a prefix of each sequence (pad at the end)")
        n = mask.sum(dim=1)
        if (n == 0).any():
            raise PolicyInputError("every sequence needs at least one valid step")
        z_phase = tokens[torch.arange(B, device=tokens.device), n - 1]
        return VBEOutput(tokens, prototype_mean(tokens, mask), z_phase)

    # -------------------------------------------------------------- eq. 7 step
    def init_state(self, batch: int, device=None, dtype=torch.float32) -> PhaseState:
        """Empty phase state for ``batch`` envs (zeros == mambapy's fresh cache)."""
        cfg = self.config
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise PolicyInputError(f"batch must be an int >= 1, got {batch!r}")
        ed = cfg.expand * cfg.d_model
        if device is None:
            device = self.behavior_token.device
        h = [torch.zeros(3, batch, ed, cfg.d_state, device=device, dtype=dtype)
             for _ in range(cfg.n_layers)]
        inp = [torch.zeros(3, batch, ed, cfg.d_conv - 1, device=device, dtype=dtype)
               for _ in range(cfg.n_layers)]
        return PhaseState(h, inp)

    def step(self, state: PhaseState, obs_t: torch.Tensor, a_prev: torch.Tensor,
             fused: bool | None = None, engine: str | None = None) -> tuple[torch.Tensor, PhaseState]:
        """BehaviorVLA eq. 7: ``z_phase^(t) = VBE_causal(z_phase^(t-1), O_t, a_{t-1})``, O(1).

        ``obs_t`` (B, obs_dim) or (B, C, H, W); ``a_prev`` (B, A). Returns ``z_phase_t`` (B, D)
        and the new state (the input state is not modified).

        ``engine`` (one of :data:`PHASE_ENGINES`): ``"mambapy"`` calls mambapy's own ``step`` per
        stream (differentiable); ``"fused"`` batches the three streams of a layer in eager
        PyTorch; ``"native"`` runs all blocks in one C++ call (:mod:`vlapro_envs.policies.phase_kernel`,
        compiled on first use; same result to float rounding); ``"native-int8"`` does so with
        int8 weight-only projections (about 3x less weight traffic; not exact, see that module).
        ``None`` means ``"fused"`` when autograd is off, else ``"mambapy"``; the older
        ``fused=True/False`` still selects ``"fused"`` / ``"mambapy"``. The non-mambapy engines
        run under ``torch.no_grad``.
        """
        if not isinstance(state, PhaseState):
            raise PolicyInputError(f"state must be a PhaseState, got {type(state).__name__}")
        if engine is None:
            if fused is None:
                fused = not torch.is_grad_enabled()
            engine = "fused" if fused else "mambapy"
        elif engine not in PHASE_ENGINES:
            raise PolicyInputError(f"engine must be one of {PHASE_ENGINES}, got {engine!r}")
        v = self._embed_obs(obs_t, 1)
        a = self._embed_act(a_prev, 1)
        if v.shape[0] != state.h[0].shape[1] or a.shape[0] != v.shape[0]:
            raise PolicyInputError(f"batch mismatch: state {state.h[0].shape[1]}, obs {v.shape[0]}, "
                             f"a_prev {a.shape[0]}")
        z = self.behavior_token.expand(v.shape[0], -1)
        if engine != "mambapy":
            with torch.no_grad():
                z, hs, ins = self.step_engine(engine).step(v, a, z, state.h, state.inputs)
        else:
            hs, ins = [], []
            for l, blk in enumerate(self.blocks):
                caches = [(state.h[l][s], state.inputs[l][s]) for s in range(3)]
                v, a, z, new = blk.step(v, a, z, caches)
                hs.append(torch.stack([c[0] for c in new]))
                ins.append(torch.stack([c[1] for c in new]))
        z = self.out_norm(z)
        return z, PhaseState(hs, ins, state.t + 1, z)

    def _apply(self, fn, *args, **kwargs):
        # .to() / .float() / .cuda() may swap parameter storage: rebuild the step engines
        self._fused, self._step_params = None, None
        return super()._apply(fn, *args, **kwargs)

    def fused_engine(self) -> "_FusedStep":
        """The fused eq. 2-5 step of all layers (weights packed once; rebuilt when a parameter changed)."""
        # The key is every parameter's in-place version counter (optimiser steps and
        # load_state_dict bump it), read from a cached parameter list: walking the module tree
        # each env step would cost ~0.5 ms at the paper's size.
        if self._step_params is None:
            self._step_params = list(self.parameters())
        key = tuple(p._version for p in self._step_params)
        if self._fused is None or self._fused_key != key:
            self._fused = _FusedStep(self)
            self._fused_key = key
            self._native = {}
        return self._fused

    def step_engine(self, engine: str):
        """The step engine (rebuilt from the current parameters whenever one has changed)."""
        fused = self.fused_engine()
        if engine == "fused":
            return fused
        weights = "int8" if engine == "native-int8" else "fp32"
        if weights not in self._native:
            from .phase_kernel import NativePhaseStep

            self._native[weights] = NativePhaseStep(fused, weights)
        return self._native[weights]


class _FusedStep:
    """Eq. 2-5 for one step with the three streams of each layer batched (stacked weights).

    Same parameters as the mambapy layers and attention modules, copied and pre-folded (RMSNorm
    and LayerNorm gains into the next projection, ``W_o W_v`` of eq. 4 into one matrix, the
    1/sqrt(d_head) scale into the query); equality with the whole-sequence forward is tested.
    Rebuilt by :meth:`VBE.fused_engine` whenever a parameter changes.
    """

    def __init__(self, vbe: VBE):
        cfg = vbe.config
        self.N, self.H = cfg.d_state, cfg.n_heads
        self.layers = []
        D = cfg.d_model
        dh = D // cfg.n_heads
        with torch.no_grad():
            for blk in vbe.blocks:
                ms = [rb.mixer for rb in blk.mamba]
                norms = [rb.norm for rb in blk.mamba]
                if any(m.config.bias for m in ms) or ms[0].dt_layernorm is not None:
                    raise UnsupportedModelError("fused step supports mambapy's default layers")
                self.R = ms[0].config.dt_rank
                # eq. 4: fold LayerNorm gains of the key stream and W_o W_v into one matrix;
                # slot 0 = vision queries action (reads norm_a(a)), slot 1 = action queries vision
                va_w, va_b = [], []
                for at, ln in ((blk.attn_v, blk.norm_a), (blk.attn_a, blk.norm_v)):
                    W = at.o_proj.weight @ at.v_proj.weight  # (D, D)
                    b = at.o_proj.weight @ at.v_proj.bias + at.o_proj.bias
                    va_w.append((W * ln.weight).t())
                    va_b.append(W @ ln.bias + b)
                q, kv = blk.attn_z.q_proj, blk.attn_z.kv_proj
                scale = 1.0 / math.sqrt(dh)
                L = dict(
                    eps=norms[0].eps,
                    in_w=torch.stack([(m.in_proj.weight * n.weight).t()
                                      for m, n in zip(ms, norms)]).contiguous(),  # (3,D,2ED)
                    conv_w=torch.stack([m.conv1d.weight[:, 0, :] for m in ms]).unsqueeze(1),
                    conv_b=torch.stack([m.conv1d.bias for m in ms]).unsqueeze(1),  # (3,1,ED)
                    x_w=torch.stack([m.x_proj.weight.t() for m in ms]).contiguous(),  # (3,ED,R+2N)
                    dt_w=torch.stack([m.dt_proj.weight.t() for m in ms]).contiguous(),  # (3,R,ED)
                    dt_b=torch.stack([m.dt_proj.bias for m in ms]).unsqueeze(1),  # (3,1,ED)
                    A=torch.stack([-torch.exp(m.A_log.float()) for m in ms]).unsqueeze(1),
                    Dp=torch.stack([m.D.float() for m in ms]).unsqueeze(1),  # (3,1,ED)
                    out_w=torch.stack([m.out_proj.weight.t() for m in ms]).contiguous(),  # (3,ED,D)
                    va_w=torch.stack(va_w).contiguous(), va_b=torch.stack(va_b).unsqueeze(1),
                    ln_eps=blk.norm_v.eps,
                    q_w=(q.weight * blk.norm_z.weight * scale).t().contiguous(),
                    q_b=(q.weight @ blk.norm_z.bias + q.bias) * scale,
                    kv_w=(kv.weight * blk.norm_k.weight).t().contiguous(),
                    kv_b=kv.weight @ blk.norm_k.bias + kv.bias,
                    o_w=blk.attn_z.o_proj.weight.t().contiguous(), o_b=blk.attn_z.o_proj.bias,
                )
                self.layers.append(L)

    def step(self, v, a, z, hs, ins):
        N, R, H = self.N, self.R, self.H
        x = torch.stack([v, a, z])  # (3, B, D)
        B, D = x.shape[1], x.shape[2]
        new_h, new_in = [], []
        for L, h, inputs in zip(self.layers, hs, ins):
            # eq. 2-3, three streams at once (mambapy ResidualBlock.step, batched); the RMSNorm
            # gain is folded into in_w, its 1/rms applied after the projection
            r = torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + L["eps"])
            xz = torch.bmm(x, L["in_w"]).mul_(r)  # (3, B, 2ED)
            xi, g = xz.chunk(2, dim=-1)
            win = torch.cat([inputs, xi.unsqueeze(-1)], dim=-1)  # (3, B, ED, K)
            xc = F.silu((win * L["conv_w"]).sum(-1).add_(L["conv_b"]), inplace=True)
            dbc = torch.bmm(xc, L["x_w"])
            dt, Bm, Cm = torch.split(dbc, [R, N, N], dim=-1)
            dt = F.softplus(torch.baddbmm(L["dt_b"], dt, L["dt_w"]))  # (3, B, ED)
            dA = torch.mul(dt.unsqueeze(-1), L["A"]).exp_()  # eq. 2 (ZOH, A diagonal)
            h = ((dt * xc).unsqueeze(-1) * Bm.unsqueeze(2)).addcmul_(dA, h)  # eq. 3
            y = torch.matmul(h, Cm.unsqueeze(-1)).squeeze(-1).addcmul_(L["Dp"], xc)
            x = torch.baddbmm(x, y.mul_(F.silu(g)), L["out_w"])
            new_h.append(h)
            new_in.append(win[..., 1:])
            # eq. 4: vision <-> action, per step (one key each; LayerNorm gains folded)
            va = x[:2]
            va = torch.baddbmm(va + L["va_b"], F.layer_norm(va, (D,), eps=L["ln_eps"]).flip(0),
                               L["va_w"])
            # eq. 5: behavior queries K_t = [vision; action] of this step (two keys)
            zt = x[2]
            q = torch.addmm(L["q_b"], F.layer_norm(zt, (D,), eps=L["ln_eps"]), L["q_w"])
            kv = torch.matmul(F.layer_norm(va, (D,), eps=L["ln_eps"]), L["kv_w"]).add_(L["kv_b"])
            k, vv = kv.view(2, B, 2, H, D // H).unbind(2)  # (2, B, H, dh) each
            s = (k * q.view(1, B, H, -1)).sum(-1)  # (2, B, H)
            w0 = torch.sigmoid(s[0] - s[1]).unsqueeze(-1)  # softmax over the two keys
            att = torch.addcmul(vv[1], w0, vv[0] - vv[1]).reshape(B, D)
            zt = torch.addmm(zt + L["o_b"], att, L["o_w"])
            x = torch.cat([va, zt.unsqueeze(0)])
        return x[2], new_h, new_in
