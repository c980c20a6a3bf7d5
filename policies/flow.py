"""BehaviorVLA's geometry-guided conditional flow-matching policy over action chunks.

BehaviorVLA sec. 3.3.2 (eq. 11-12) and its training objective, sec. 3.4.2 (eq. 18-19). The
*Corrector* of the predictor-corrector pair: a velocity field ``v_theta`` over the action chunk,
conditioned on the state and instruction ``Phi(O_t, L)`` and (optionally) the retrieved prototype
``z_hat_proto`` (eq. 12), whose noisy-action embedding is biased by the PBD's prior mean,
``e~(a_s) = e(a_s) + lambda * Proj(mu_prior)`` (eq. 11; :mod:`vlapro_envs.policies.pbd` gives ``mu_prior``).

Training (eq. 18-19): the optimal-transport path ``a_s = s*a_1 + (1-s)*a_0`` from the expert chunk
``a_0`` (s=0) to noise ``a_1 ~ N(0, I)`` (s=1), regression target ``u = a_1 - a_0``, and ``lambda``
replaced by a per-sample mask ``m ~ Bernoulli(p)``. Inference: integrate ``da = v ds`` from s=1
(noise) to s=0 with Euler steps.

Choices the paper leaves open (ours, documented):

- ``p = prior_keep = 0.5`` (the paper gives no value); ``m`` is drawn once per sample
  (:func:`prior_mask`). ``m`` in {0, 1} trains the flow only at ``lambda`` 0 and 1, so an
  inference sweep over ``lambda`` (fig. 4) leaves training elsewhere; ``prior_scale_max`` (ours,
  off by default) draws ``m = b * u``, ``b ~ Bernoulli(p)``, ``u ~ U(0, prior_scale_max)``, so
  every ``lambda`` in ``[0, prior_scale_max]`` is inside training.
- The flow time ``s`` is uniform on [0, 1] in training and enters through a sinusoidal embedding
  of ``time_dim`` features (frequencies geometric from 1 to 1000 rad per unit ``s``) and an MLP.
- Actions are the chunk ``a_{t:t+H}`` (B, H, A) in the env's own ``[-1, 1]`` units; no action
  normalisation and no clipping in :meth:`FlowPolicy.sample` (callers clip for the env).
- ``e`` and ``Proj`` are ``Linear(H*A -> hidden)`` over the flattened chunk. ``Proj`` exists only
  with ``use_prior=True``; ``use_prior=False`` (no prior injection) has no ``Proj`` parameters
  and refuses a ``prior_mean``. A missing ``prior_mean`` (or ``lambda = 0``) embeds ``e(a_s)``
  alone, exactly.
- ``prior_mean`` is used as given: pass ``prior.mean.detach()`` to keep the flow loss out of the
  PBD, or the live tensor for eq. 17's joint objective.
- ``Phi(O_t, L)``: the state normalised by the ``obs_mean``/``obs_std`` buffers
  (:meth:`FlowPolicy.set_normalizer`; the std is floored since the 39-dim Meta-World state has
  all-zero slots), concatenated with the instruction embedding (MiniLM, 384) and ``z_hat_proto``
  (``proto_dim`` > 0), through an MLP to ``hidden``.
- ``vision="pixels"`` (ours; the paper's pi0.5 reads images): ``Phi(O_t, L)`` also holds
  ``image_dim`` features of the current frame from the VBE's light CNN
  (:class:`vlapro_envs.policies.vbe.LightCNN`, a separate copy trained with the flow), and
  ``state_dims`` picks which slots of the normalised state are kept (``None``: all; the
  BehaviorVLA model keeps the robot's proprioceptive slots only, see
  :data:`vlapro_envs.policies.behavior_config.PROPRIO_DIMS`). Frames are (B, C, H, W), uint8 (divided
  by 255) or float in [0, 1]; once :meth:`FlowPolicy.set_image_shape` has fixed ``(H, W)`` (the
  training frames' size), any other size raises :class:`FrameShapeError`. ``vision="state"``
  (default) builds exactly the state-only flow, parameter for parameter.
- ``v_theta``: ``n_layers`` pre-LayerNorm residual MLP blocks over ``[e~(a_s); cond + t(s)]``,
  each block also adding its own projection of ``cond + t(s)``; a LayerNorm'ed linear output head
  to ``H*A``. The flow loss is the MSE over valid (unmasked) steps and action dims.
"""

from __future__ import annotations

from typing import Any, Mapping

import math
import numbers
from dataclasses import asdict, dataclass

import torch
from torch import nn

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError, VLAProError

from ._seeded import seeded_build
from .errors import PolicyInputError
from .vision import IMAGE_ENCODERS, make_image_encoder

__all__ = [
    "FlowConfig",
    "FlowPolicy",
    "FrameShapeError",
    "FLOW_VISIONS",
    "time_embedding",
    "prior_mask",
]




class FrameShapeError(VLAProError, ValueError):
    """Frames whose shape is not the one a frame-reading policy needs; ``expected``/``got`` are the shapes.

    ``expected`` holds ``"B"`` for the batch and ``"H"``/``"W"`` where any size is accepted.
    """

    def __init__(self, name: str, expected: tuple, got: tuple, hint: str = "") -> None:
        self.name, self.expected, self.got, self.hint = name, tuple(expected), tuple(got), hint
        super().__init__(f"{name} must have shape {self.expected}, got {self.got}" + (f"; {hint}" if hint else ""))

    def __reduce__(self):  # picklable across process pools (the default replays args=(message,))
        return (type(self), (self.name, self.expected, self.got, self.hint))


FLOW_VISIONS = ("state", "pixels")
"""What ``Phi(O_t, L)`` reads besides the instruction: the state, or a frame (plus ``state_dims`` of the state)."""

_POSITIVE_INTS = ("obs_dim", "instruction_dim", "action_dim", "horizon", "hidden", "n_layers",
                  "euler_steps", "time_dim", "image_channels", "cnn_width", "image_dim")


@dataclass(frozen=True)
class FlowConfig:
    """Sizes and knobs of the flow policy (BehaviorVLA sec. 3.3.2, 3.4.2).

    Fields: ``obs_dim`` state size (Meta-World: 39); ``instruction_dim`` instruction embedding
    size (MiniLM: 384); ``action_dim`` A; ``horizon`` H, the chunk length; ``hidden`` width of
    the velocity net; ``n_layers`` its residual blocks; ``proto_dim`` size of ``z_hat_proto`` in
    eq. 12 (0: no prototype conditioning, the "flow alone" ablation); ``use_prior`` eq. 11's
    prior injection; ``prior_keep`` p of eq. 19's ``m ~ Bernoulli(p)`` (ours: 0.5);
    ``guidance`` lambda of eq. 11 at inference; ``euler_steps`` Euler steps from s=1 to 0;
    ``time_dim`` (even) size of the sinusoidal embedding of s; ``prior_scale_max`` None (the
    paper's ``m`` in {0, 1}) or the top of the prior scale drawn in training (:func:`prior_mask`);
    ``vision`` (:data:`FLOW_VISIONS`) ``"state"`` (default: ``Phi`` reads the state) or
    ``"pixels"`` (``Phi`` also reads a frame through an image encoder of ``image_channels``
    inputs, first width ``cnn_width``, ``image_dim`` outputs; ``image_encoder`` names it,
    :data:`~vlapro_envs.policies.vision.IMAGE_ENCODERS`: ``"light_cnn"``, default, or
    ``"keypoints"``, a spatial soft-argmax CNN that keeps where things are in the frame);
    ``state_dims`` None (every state slot) or the indices of the normalised state kept in
    ``Phi`` (a tuple; may be empty with ``vision="pixels"``: the frame alone).

    Example:
        >>> cfg = FlowConfig(horizon=4, use_prior=True)
        >>> FlowConfig.from_dict(cfg.to_dict()) == cfg
        True
        >>> try:
        ...     FlowConfig(prior_keep=1.5)
        ... except ConfigError as e:
        ...     print(e.field)
        FlowConfig.prior_keep
    """

    obs_dim: int = 39
    instruction_dim: int = 384
    action_dim: int = 4
    horizon: int = 8
    hidden: int = 256
    n_layers: int = 3
    proto_dim: int = 0
    use_prior: bool = False
    prior_keep: float = 0.5
    guidance: float = 1.0
    euler_steps: int = 10
    time_dim: int = 32
    prior_scale_max: float | None = None
    vision: str = "state"
    state_dims: tuple[int, ...] | None = None
    image_channels: int = 3
    cnn_width: int = 16
    image_dim: int = 64
    image_encoder: str = "light_cnn"

    def __post_init__(self) -> None:
        if self.vision not in FLOW_VISIONS:
            raise ConfigError("FlowConfig.vision", self.vision, f"must be one of {FLOW_VISIONS}")
        if self.image_encoder not in IMAGE_ENCODERS:
            raise ConfigError("FlowConfig.image_encoder", self.image_encoder, f"must be one of {IMAGE_ENCODERS}")
        v = self.prior_scale_max
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                              or v <= 0):
            raise ConfigError("FlowConfig.prior_scale_max", v, "must be None or a finite number > 0")
        for name in _POSITIVE_INTS + ("proto_dim",):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"FlowConfig.{name}", v, "must be an int")
            if v < (0 if name == "proto_dim" else 1):
                raise ConfigError(f"FlowConfig.{name}", v, f"must be >= {0 if name == 'proto_dim' else 1}")
        if not isinstance(self.use_prior, bool):
            raise ConfigError("FlowConfig.use_prior", self.use_prior, "must be a bool")
        for name in ("prior_keep", "guidance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"FlowConfig.{name}", v, "must be a finite float")
            if v < 0:
                raise ConfigError(f"FlowConfig.{name}", v, "must be >= 0")
        if self.prior_keep > 1:
            raise ConfigError("FlowConfig.prior_keep", self.prior_keep, "must be in [0, 1]")
        if self.time_dim % 2:
            raise ConfigError("FlowConfig.time_dim", self.time_dim, "must be even")
        dims = self.state_dims
        if dims is not None:
            if isinstance(dims, (str, bytes)) or not hasattr(dims, "__iter__"):
                raise ConfigError("FlowConfig.state_dims", dims, "must be None or a sequence of state indices")
            dims = tuple(dims)
            if not all(isinstance(i, numbers.Integral) and not isinstance(i, bool) and 0 <= i < self.obs_dim
                       for i in dims):
                raise ConfigError("FlowConfig.state_dims", dims, f"must hold ints in 0..obs_dim-1={self.obs_dim - 1}")
            dims = tuple(int(i) for i in dims)
            if len(set(dims)) != len(dims):
                raise ConfigError("FlowConfig.state_dims", dims, "must not repeat an index")
            if not dims and self.vision == "state":
                raise ConfigError("FlowConfig.state_dims", dims, "is empty: with vision='state' Phi would read no observation")
            object.__setattr__(self, "state_dims", dims)  # a JSON list comes back as the tuple

    @property
    def state_width(self) -> int:
        """How many state slots ``Phi(O_t, L)`` reads."""
        return self.obs_dim if self.state_dims is None else len(self.state_dims)

    @property
    def frame_feature_dim(self) -> int:
        """Width of :meth:`FlowPolicy.frame_features`: the kept state slots plus the frame encoder's features."""
        return self.state_width + self.image_dim

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields (for checkpoints)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "FlowConfig":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`)."""
        return from_dict(cls, d)


def time_embedding(s: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features of the flow time ``s`` (B,) -> (B, dim) (frequencies 1 .. 1000)."""
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(1000.0), half, device=s.device,
                                     dtype=s.dtype))
    x = s.unsqueeze(-1) * freqs
    return torch.cat([torch.sin(x), torch.cos(x)], dim=-1)


def prior_mask(batch: int, keep: float, scale_max: float | None = None, *,
               generator: torch.Generator | None = None, device: Any = None,
               dtype: torch.dtype | None = None) -> torch.Tensor:
    """BehaviorVLA eq. 19: the stochastic stand-in ``m`` for eq. 11's ``lambda`` in training; (batch,).

    ``scale_max`` None: the paper's ``m ~ Bernoulli(keep)``, so the flow is trained at ``lambda``
    0 and 1 only. A number (ours): ``m = b * u`` with ``b ~ Bernoulli(keep)`` and
    ``u ~ U(0, scale_max)``, the dropout of eq. 19 kept (``m = 0`` with probability
    ``1 - keep``) and every strength in ``[0, scale_max]`` seen in training, so an inference
    ``lambda`` there (fig. 4's sweep) is in distribution. ``b`` is drawn first, from the same
    generator stream as before, so ``scale_max=None`` reproduces the earlier masks exactly.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> m = prior_mask(10000, 0.5, 4.0, generator=g)
        >>> bool((m >= 0).all() and (m <= 4).all()), round(float((m == 0).float().mean()), 1)
        (True, 0.5)
        >>> sorted(set(prior_mask(100, 0.5, generator=g).tolist()))
        [0.0, 1.0]
    """
    kw = dict(generator=generator, device=device, dtype=dtype)
    m = (torch.rand(batch, **kw) < keep).to(dtype or torch.get_default_dtype())
    if scale_max is not None:
        m = m * torch.rand(batch, **kw) * float(scale_max)
    return m


class _Block(nn.Module):
    """Pre-LN residual MLP block with an additive conditioning projection."""

    def __init__(self, hidden: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.fc1 = nn.Linear(hidden, 2 * hidden)
        self.cond = nn.Linear(hidden, 2 * hidden)
        self.fc2 = nn.Linear(2 * hidden, hidden)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(self.act(self.fc1(self.norm(x)) + self.cond(c)))


class FlowPolicy(nn.Module):
    """Geometry-guided conditional flow-matching policy (BehaviorVLA sec. 3.3.2, eq. 11-12, 18-19).

    :meth:`loss` is eq. 19; :meth:`sample` integrates eq. 12 from noise at s=1 to s=0.

    Example:
        >>> import torch
        >>> cfg = FlowConfig(obs_dim=39, instruction_dim=8, horizon=4, hidden=32, n_layers=1,
        ...                  proto_dim=16, use_prior=True)
        >>> pol = FlowPolicy(cfg, seed=0)
        >>> obs, instr, z = torch.randn(2, 39), torch.randn(2, 8), torch.randn(2, 16)
        >>> mu = torch.zeros(2, 4, 4)
        >>> loss = pol.loss(torch.zeros(2, 4, 4), obs, instr, z_proto=z, prior_mean=mu)
        >>> loss.backward()
        >>> g = torch.Generator().manual_seed(0)
        >>> pol.sample(obs, instr, z_proto=z, prior_mean=mu, steps=4, generator=g).shape
        torch.Size([2, 4, 4])
    """

    def __init__(self, config: FlowConfig | None = None, *, seed: int | None = None):
        super().__init__()
        cfg = config if config is not None else FlowConfig()
        if not isinstance(cfg, FlowConfig):
            raise PolicyInputError(f"config must be a FlowConfig, got {type(cfg).__name__}")
        self.config = cfg
        seeded_build(self._build, seed)
        self.register_buffer("obs_mean", torch.zeros(cfg.obs_dim))
        self.register_buffer("obs_std", torch.ones(cfg.obs_dim))
        if cfg.vision == "pixels":
            # (H, W) of the training frames, saved with the weights; (0, 0): not fixed yet, any size
            self.register_buffer("image_hw", torch.zeros(2, dtype=torch.int64))
        if cfg.state_dims is not None:  # derived from the config, so not saved with the weights
            self.register_buffer("state_index", torch.tensor(cfg.state_dims, dtype=torch.long), persistent=False)

    def _build(self) -> None:
        cfg = self.config
        h, ha = cfg.hidden, cfg.horizon * cfg.action_dim
        d_cond = cfg.state_width + cfg.instruction_dim + cfg.proto_dim
        if cfg.vision == "pixels":
            d_cond += cfg.image_dim
        self.cond_net = nn.Sequential(nn.Linear(d_cond, h), nn.GELU(), nn.Linear(h, h))  # Phi
        self.time_net = nn.Sequential(nn.Linear(cfg.time_dim, h), nn.GELU(), nn.Linear(h, h))
        self.action_embed = nn.Linear(ha, h)  # e of eq. 11
        self.prior_proj = nn.Linear(ha, h) if cfg.use_prior else None  # Proj_phi of eq. 11
        self.in_proj = nn.Linear(2 * h, h)
        self.blocks = nn.ModuleList([_Block(h) for _ in range(cfg.n_layers)])
        self.out_norm = nn.LayerNorm(h)
        self.out = nn.Linear(h, ha)
        if cfg.vision == "pixels":  # built last: the state-only flow's parameters are drawn as before
            self.image_encoder = make_image_encoder(cfg.image_encoder, cfg.image_channels, cfg.image_dim,
                                                    cfg.cnn_width)

    # --------------------------------------------------------------- checks
    def _ref(self) -> torch.Tensor:
        return self.out.weight

    def _check(self, name: str, x, shape: tuple) -> None:
        if not isinstance(x, torch.Tensor):
            raise PolicyInputError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() != len(shape) or any(s is not None and x.shape[i] != s
                                        for i, s in enumerate(shape)):
            want = tuple("B" if s is None else s for s in shape)
            raise PolicyInputError(f"{name} must have shape {want}, got {tuple(x.shape)}")

    def _chunk_shape(self, B: int | None) -> tuple:
        return (B, self.config.horizon, self.config.action_dim)

    def _guidance(self, guidance, B: int):
        """``lambda`` as a python float or a (B, 1) tensor."""
        if isinstance(guidance, torch.Tensor):
            if guidance.dim() == 0:
                guidance = guidance.expand(B)
            if guidance.shape != (B,):
                raise PolicyInputError(f"guidance must be a float or have shape ({B},), "
                                 f"got {tuple(guidance.shape)}")
            return guidance.to(self._ref().dtype).unsqueeze(-1)
        if isinstance(guidance, bool) or not isinstance(guidance, (int, float)):
            raise PolicyInputError(f"guidance must be a float or a tensor, got {type(guidance).__name__}")
        if not math.isfinite(guidance):
            raise PolicyInputError(f"guidance must be finite, got {guidance!r}")
        return float(guidance)

    # ------------------------------------------------------------ normaliser
    def set_normalizer(self, mean, std, std_floor: float = 1e-2) -> None:
        """Set the state normaliser ``(obs - mean) / max(std, std_floor)``; both (obs_dim,)."""
        d = self.config.obs_dim
        mean = torch.as_tensor(mean, dtype=self.obs_mean.dtype)
        std = torch.as_tensor(std, dtype=self.obs_std.dtype)
        for name, x in (("mean", mean), ("std", std)):
            if x.shape != (d,):
                raise PolicyInputError(f"{name} must have shape ({d},), got {tuple(x.shape)}")
            if not torch.isfinite(x).all():
                raise PolicyInputError(f"{name} has non-finite entries")
        if not std_floor > 0:
            raise PolicyInputError(f"std_floor must be > 0, got {std_floor!r}")
        self.obs_mean.copy_(mean)
        self.obs_std.copy_(std.clamp_min(std_floor))

    # ---------------------------------------------------------------- frames
    @property
    def reads_pixels(self) -> bool:
        """True with ``vision="pixels"``: :meth:`condition`, :meth:`loss` and :meth:`sample` need ``pixels``."""
        return self.config.vision == "pixels"

    @property
    def image_shape(self) -> tuple[int, int] | None:
        """(H, W) the frames must have (set by :meth:`set_image_shape`); None: not fixed, or a state flow."""
        if not self.reads_pixels:
            return None
        h, w = (int(v) for v in self.image_hw.tolist())
        return None if h == 0 else (h, w)

    def set_image_shape(self, height: int, width: int) -> None:
        """Fix the frame size (the training frames'): later frames of another size raise :class:`FrameShapeError`."""
        if not self.reads_pixels:
            raise PolicyInputError("set_image_shape needs FlowConfig(vision='pixels'); this flow reads states")
        for name, v in (("height", height), ("width", width)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise PolicyInputError(f"{name} must be an int >= 1, got {v!r}")
        self.image_hw.copy_(torch.tensor([int(height), int(width)], dtype=torch.int64))

    def _check_pixels(self, pixels, B: int) -> torch.Tensor:
        cfg = self.config
        if not isinstance(pixels, torch.Tensor):
            raise PolicyInputError(f"pixels must be a torch.Tensor (B, C, H, W), got {type(pixels).__name__}")
        hw = self.image_shape
        want = (B, cfg.image_channels, *(hw if hw is not None else ("H", "W")))
        got = tuple(pixels.shape)
        if pixels.dim() != 4 or got[0] != B or got[1] != cfg.image_channels or (hw is not None and got[2:] != hw):
            hint = "" if hw is None or got[2:] == hw else (
                f"this flow was trained on {hw[0]}x{hw[1]} frames: render the env at height={hw[0]}, width={hw[1]}")
            raise FrameShapeError("pixels", want, got, hint)
        if pixels.dtype != torch.uint8 and not pixels.is_floating_point():
            raise PolicyInputError(f"pixels must be uint8 or float, got {pixels.dtype}")
        return pixels

    # ---------------------------------------------------------------- eq. 12
    def condition(self, obs: torch.Tensor, instruction: torch.Tensor,
                  z_proto: torch.Tensor | None = None, pixels: torch.Tensor | None = None,
                  image_features: torch.Tensor | None = None) -> torch.Tensor:
        """BehaviorVLA eq. 12's conditioning ``Phi(O_t, L)`` and ``z_hat_proto``; -> (B, hidden).

        ``obs`` (B, obs_dim) raw state (normalised here; only ``state_dims`` of it are read),
        ``instruction`` (B, instruction_dim), ``z_proto`` (B, proto_dim), required when
        ``proto_dim`` > 0 and refused when it is 0; ``pixels`` (B, C, H, W) the current frame,
        required with ``vision="pixels"`` (its CNN features join ``Phi``) and refused otherwise.
        ``image_features`` (B, image_dim), :meth:`image_features` of that frame, may stand in for
        ``pixels`` (one or the other) when a caller has already encoded it.
        """
        cfg = self.config
        self._check("obs", obs, (None, cfg.obs_dim))
        B = obs.shape[0]
        self._check("instruction", instruction, (B, cfg.instruction_dim))
        parts = [self._state_part(obs), instruction]
        if cfg.vision == "pixels":
            parts.append(self._image_input(pixels, image_features, B))
        elif pixels is not None or image_features is not None:
            raise PolicyInputError(f"{'pixels' if pixels is not None else 'image_features'} given but "
                             "FlowConfig.vision='state' (Phi reads no frames); build with vision='pixels' to use them")
        if cfg.proto_dim == 0:
            if z_proto is not None:
                raise PolicyInputError("z_proto given but FlowConfig.proto_dim=0 (no prototype "
                                 "conditioning); build with proto_dim=D to use it")
        else:
            if z_proto is None:
                raise PolicyInputError(f"z_proto (B, {cfg.proto_dim}) is required: "
                                 f"FlowConfig.proto_dim={cfg.proto_dim}")
            self._check("z_proto", z_proto, (B, cfg.proto_dim))
            parts.append(z_proto)
        return self.cond_net(torch.cat(parts, dim=-1))

    def _state_part(self, obs: torch.Tensor) -> torch.Tensor:
        state = (obs - self.obs_mean) / self.obs_std
        return state if self.config.state_dims is None else state.index_select(-1, self.state_index)

    def _image_part(self, pixels: torch.Tensor | None, B: int) -> torch.Tensor:
        if pixels is None:
            raise PolicyInputError(f"pixels (B, {self.config.image_channels}, H, W) are required: FlowConfig.vision='pixels'")
        return self.image_encoder(self._check_pixels(pixels, B).to(self._ref().device))

    def _image_input(self, pixels: torch.Tensor | None, image_features: torch.Tensor | None, B: int) -> torch.Tensor:
        """The frame's features: encoded from ``pixels``, or ``image_features`` as given (not both)."""
        if image_features is None:
            return self._image_part(pixels, B)
        if pixels is not None:
            raise PolicyInputError("pass pixels or image_features, not both")
        self._check("image_features", image_features, (B, self.config.image_dim))
        return image_features

    def image_features(self, pixels: torch.Tensor) -> torch.Tensor:
        """The frame encoder's features of ``pixels`` (B, C, H, W) -> (B, ``image_dim``): what ``Phi`` reads of a
        frame. Pass them back as ``image_features=`` to :meth:`condition`, :meth:`sample`, :meth:`loss` or
        :meth:`frame_features` to encode a frame once for several readers. Needs ``vision="pixels"``."""
        if self.config.vision != "pixels":
            raise PolicyInputError("image_features needs FlowConfig(vision='pixels'); this flow reads states")
        B = pixels.shape[0] if isinstance(pixels, torch.Tensor) and pixels.dim() == 4 else "B"
        return self._image_part(pixels, B)  # type: ignore[arg-type]  # "B" only names the batch in the error

    @property
    def frame_feature_dim(self) -> int:
        """Width of :meth:`frame_features` (:attr:`FlowConfig.frame_feature_dim`)."""
        return self.config.frame_feature_dim

    def frame_features(self, obs: torch.Tensor, pixels: torch.Tensor | None = None,
                       image_features: torch.Tensor | None = None) -> torch.Tensor:
        """What ``Phi(O_t, L)`` reads of an observation, without the instruction: the kept slots of the normalised
        state ``obs`` (B, obs_dim) and the frame encoder's features of ``pixels`` (B, C, H, W), or those features
        as given (``image_features`` (B, image_dim), from :meth:`image_features`); -> (B,
        :attr:`frame_feature_dim`). Needs ``vision="pixels"``."""
        if self.config.vision != "pixels":
            raise PolicyInputError("frame_features needs FlowConfig(vision='pixels'); this flow reads states")
        self._check("obs", obs, (None, self.config.obs_dim))
        return torch.cat([self._state_part(obs), self._image_input(pixels, image_features, obs.shape[0])], dim=-1)

    # ---------------------------------------------------------------- eq. 11
    def embed(self, a_s: torch.Tensor, prior_mean: torch.Tensor | None = None,
              guidance: float | torch.Tensor = 1.0) -> torch.Tensor:
        """BehaviorVLA eq. 11: ``e~(a_s) = e(a_s) + lambda * Proj(mu_prior)``; -> (B, hidden).

        ``a_s`` (B, H, A); ``prior_mean`` (B, H, A) or None (then ``e(a_s)`` alone);
        ``guidance`` lambda, a float or a (B,) tensor (eq. 19's mask in training, from
        :func:`prior_mask`: keep inference strengths inside what it drew, ``[0, 1]`` or
        ``[0, prior_scale_max]``). A float ``lambda = 0`` skips ``Proj`` altogether; a tensor of
        zeros gives the same values.
        """
        self._check("a_s", a_s, self._chunk_shape(None))
        B = a_s.shape[0]
        e = self.action_embed(a_s.flatten(1))
        if prior_mean is None:
            return e
        if self.prior_proj is None:
            raise PolicyInputError("prior_mean given but FlowConfig.use_prior=False (no Proj of "
                             "eq. 11); build with use_prior=True to inject the prior")
        self._check("prior_mean", prior_mean, self._chunk_shape(B))
        lam = self._guidance(guidance, B)
        if isinstance(lam, float) and lam == 0.0:
            return e
        return e + lam * self.prior_proj(prior_mean.flatten(1))

    def velocity(self, a_s: torch.Tensor, s: torch.Tensor, cond: torch.Tensor,
                 prior_mean: torch.Tensor | None = None,
                 guidance: float | torch.Tensor = 1.0) -> torch.Tensor:
        """BehaviorVLA eq. 12: ``v_theta(e~(a_s), s, Phi(O_t, L), z_hat_proto)``; -> (B, H, A).

        ``s`` (B,) flow times in [0, 1]; ``cond`` (B, hidden) from :meth:`condition`.
        """
        h = self.embed(a_s, prior_mean, guidance)
        B = a_s.shape[0]
        self._check("s", s, (B,))
        self._check("cond", cond, (B, self.config.hidden))
        c = cond + self.time_net(time_embedding(s.to(h.dtype), self.config.time_dim))
        x = self.in_proj(torch.cat([h, c], dim=-1))
        for blk in self.blocks:
            x = blk(x, c)
        return self.out(self.out_norm(x)).unflatten(-1, self._chunk_shape(None)[1:])

    # ---------------------------------------------------------------- eq. 19
    def loss(self, actions: torch.Tensor, obs: torch.Tensor, instruction: torch.Tensor,
             z_proto: torch.Tensor | None = None, prior_mean: torch.Tensor | None = None,
             action_mask: torch.Tensor | None = None,
             generator: torch.Generator | None = None, pixels: torch.Tensor | None = None,
             image_features: torch.Tensor | None = None) -> torch.Tensor:
        """BehaviorVLA eq. 18-19: the conditional flow-matching loss, a scalar.

        ``a_1 ~ N(0, I)``, ``s ~ U(0, 1)``, ``a_s = s*a_1 + (1-s)*a_0`` (eq. 18) with ``a_0`` =
        ``actions`` (B, H, A); ``h_s = e(a_s) + m * Proj(mu_prior)``, ``m`` from :func:`prior_mask`
        per sample (``Bernoulli(prior_keep)``, times ``U(0, prior_scale_max)`` when set); the MSE of ``v_theta`` against ``u = a_1 - a_0`` over the steps where
        ``action_mask`` (B, H) is True (None: all). ``generator`` draws a_1, s and m. ``pixels``
        (B, C, H, W) frames at ``O_t``, or their ``image_features``, as in :meth:`condition` (``vision="pixels"`` only).
        """
        cfg = self.config
        self._check("actions", actions, self._chunk_shape(None))
        B = actions.shape[0]
        ref = self._ref()
        a0 = actions.to(ref.dtype)
        mask = None
        if action_mask is not None:
            self._check("action_mask", action_mask, (B, cfg.horizon))
            mask = action_mask.to(torch.bool)
            a0 = a0.masked_fill(~mask.unsqueeze(-1), 0.0)  # padding may hold anything
        cond = self.condition(obs, instruction, z_proto, pixels, image_features)
        kw = dict(generator=generator, device=ref.device, dtype=ref.dtype)
        a1 = torch.randn(a0.shape, **kw)
        s = torch.rand(B, **kw)
        m = None
        if prior_mean is not None:
            if self.prior_proj is None:
                raise PolicyInputError("prior_mean given but FlowConfig.use_prior=False (no Proj of "
                                 "eq. 11); build with use_prior=True to inject the prior")
            m = prior_mask(B, cfg.prior_keep, cfg.prior_scale_max, **kw)  # eq. 19's m
        st = s.view(B, 1, 1)
        a_s = st * a1 + (1.0 - st) * a0  # eq. 18
        u = a1 - a0
        v = self.velocity(a_s, s, cond, prior_mean, m if m is not None else 1.0)
        err = (v - u).pow(2)
        if mask is None:
            return err.mean()
        w = mask.unsqueeze(-1).to(err.dtype)
        denom = (w.sum() * cfg.action_dim).clamp_min(1.0)
        return (err * w).sum() / denom

    # ------------------------------------------------------------- inference
    @torch.no_grad()
    def sample(self, obs: torch.Tensor, instruction: torch.Tensor,
               z_proto: torch.Tensor | None = None, prior_mean: torch.Tensor | None = None,
               guidance: float | torch.Tensor | None = None, steps: int | None = None,
               generator: torch.Generator | None = None,
               noise: torch.Tensor | None = None, pixels: torch.Tensor | None = None,
               image_features: torch.Tensor | None = None) -> torch.Tensor:
        """BehaviorVLA eq. 12: integrate ``da = v_theta ds`` from s=1 to s=0; -> (B, H, A).

        Starts from ``noise`` (B, H, A) if given, else ``a_1 ~ N(0, I)`` drawn with
        ``generator``; ``steps`` Euler steps (None: ``euler_steps``); ``guidance`` lambda of
        eq. 11 (None: the config's); ``pixels`` the current frames, or their ``image_features``
        (``vision="pixels"`` only, see :meth:`condition`). The result is not clipped.
        """
        cfg = self.config
        steps = cfg.euler_steps if steps is None else steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise PolicyInputError(f"steps must be an int >= 1, got {steps!r}")
        lam = cfg.guidance if guidance is None else guidance
        cond = self.condition(obs, instruction, z_proto, pixels, image_features)
        B = cond.shape[0]
        ref = self._ref()
        if noise is None:
            a = torch.randn(self._chunk_shape(B), generator=generator, device=ref.device,
                            dtype=ref.dtype)
        else:
            self._check("noise", noise, self._chunk_shape(B))
            a = noise.to(device=ref.device, dtype=ref.dtype).clone()
        dt = 1.0 / steps
        for i in range(steps):
            s = torch.full((B,), 1.0 - i * dt, device=ref.device, dtype=ref.dtype)
            a = a - dt * self.velocity(a, s, cond, prior_mean, lam)
        return a
