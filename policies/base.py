"""The base policy: state (+ optional pixels) and an instruction embedding -> an action chunk.

A stand-in, scaled to a laptop, for the VLA that VLA-Pro adapts (VLA-Pro sec. 3, Algorithm 1):
a network whose body is plain ``nn.Linear`` layers, so :func:`vlapro_envs.memory.make_lora` (every
``nn.Linear`` by default) and :func:`vlapro_envs.memory.attach` adapt all of it.

Inputs:

* the 39-dim Meta-World state, normalised per dimension with statistics fitted on the training
  data (:meth:`BasePolicy.fit_normalizer`) and a floor on the std: zero-padded slots (object 2
  of one-object tasks) would otherwise be divided by ~0. The object quaternions (``obs[7:11]``
  and their previous-frame copy ``obs[25:29]``) are dropped by default: they differ by object
  type and leak task identity (DESIGN, "What prototypes here found"), which would let the
  network ignore the instruction on seen tasks and mislead it on unseen ones;
* the instruction's embedding from a real text embedder (all-MiniLM-L6-v2, 384-dim, through
  :class:`InstructionEncoder`), fed through a narrow projection (``language_dim``): language
  steers the policy only through a few features, as in a VLA whose action expert reads a
  compressed context;
* optionally an RGB frame through a small CNN (``pixels=True``; default off, state only).

Output: ``H`` future actions (``horizon``, default 8). Why 8: Meta-World's scripted experts are
proportional controllers at 80 Hz (frame skip 5 at dt 2.5 ms): 8 steps (0.1 s) move the hand at
most ~8 cm, short enough to run open loop through a grasp, long enough that a chunk spans a
procedural stage's micro-motion, so VLA-Pro's per-chunk adapter switch (Algorithm 1, lines
8-14) has chunks to act on; π0.5 and RDT use chunks of similar duration.

:class:`PolicyRunner` executes a chunk open loop and re-plans every ``replan_every`` steps
(default ``H``: the chunk's boundary is where a memory wrapper swaps adapters), or with ACT's
temporal ensembling (re-plans every step and averages the overlapping chunks' predictions).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError

__all__ = [
    "PolicyConfig",
    "PolicyConfigError",
    "BasePolicy",
    "InstructionEncoder",
    "PolicyRunner",
    "save_policy",
    "load_policy",
    "QUATERNION_SLOTS",
    "CHECKPOINT_FORMAT",
]

CHECKPOINT_FORMAT = "vlapro-policy/1"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"

QUATERNION_SLOTS = (7, 8, 9, 10, 25, 26, 27, 28)
"""Object-1 quaternion in the current (7:11) and previous (25:29) frame of Meta-World's state."""


class PolicyConfigError(ConfigError):
    """A policy configuration, checkpoint or input that cannot be used (the message says why).

    A :class:`~vlapro_envs.errors.ConfigError` raised with one message: ``field`` is what was
    wrong where the raise names it (default ``"PolicyConfig"``), ``why`` the message.
    """

    def __init__(self, message: str, field: str = "PolicyConfig", value: Any = None, why: str | None = None) -> None:
        self.field, self.value, self.why = field, value, message if why is None else why
        ValueError.__init__(self, message)

    def __reduce__(self):  # picklable across process pools
        return (type(self), (str(self), self.field, self.value, self.why))


def _pos_int(name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise PolicyConfigError(f"{name} must be an int >= 1, got {v!r}")
    return int(v)


@dataclass(frozen=True)
class PolicyConfig:
    """Shape and capacity of :class:`BasePolicy` (all sizes scaled to a 2-core laptop).

    Args:
        obs_dim: state size (Meta-World: 39).
        action_dim: action size (Meta-World: 4, xyz delta + gripper).
        horizon: ``H``, actions per chunk (see the module docstring for why 8).
        instruction_dim: text-embedding size (all-MiniLM-L6-v2: 384).
        language_dim: width of the instruction projection (the language bottleneck).
        hidden: widths of the body's hidden layers (``nn.Linear`` each).
        dropout: dropout after every hidden layer.
        ignore_obs: state slots the policy never reads (default: the object quaternions).
        obs_std_floor: lower bound on the per-dimension std used to normalise the state.
        obs_clip: normalised state is clipped to ``[-obs_clip, obs_clip]``.
        pixels: also read an RGB frame through a small CNN (default off).
        image_size: the frame is resized to ``image_size x image_size``.
        cnn_channels: channels of the CNN's stride-2 convolutions.
        pixel_dim: width of the CNN's output projection.
    """

    obs_dim: int = 39
    action_dim: int = 4
    horizon: int = 8
    instruction_dim: int = 384
    language_dim: int = 32
    hidden: tuple[int, ...] = (256, 256, 256)
    dropout: float = 0.1
    ignore_obs: tuple[int, ...] = QUATERNION_SLOTS
    obs_std_floor: float = 0.05
    obs_clip: float = 5.0
    pixels: bool = False
    image_size: int = 64
    cnn_channels: tuple[int, ...] = (16, 32, 32)
    pixel_dim: int = 64

    def __post_init__(self) -> None:
        for name in ("obs_dim", "action_dim", "horizon", "instruction_dim", "language_dim", "image_size", "pixel_dim"):
            _pos_int(name, getattr(self, name))
        for name in ("hidden", "cnn_channels", "ignore_obs"):
            v = getattr(self, name)
            if isinstance(v, (str, bytes)) or not isinstance(v, Sequence):
                raise PolicyConfigError(f"{name} must be a sequence of ints, got {v!r}")
            object.__setattr__(self, name, tuple(int(x) for x in v))
        if not self.hidden:
            raise PolicyConfigError("hidden must list at least one layer width, got ()")
        for name in ("hidden", "cnn_channels"):
            for x in getattr(self, name):
                _pos_int(f"{name} entry", x)
        bad = [i for i in self.ignore_obs if not 0 <= i < self.obs_dim]
        if bad or len(set(self.ignore_obs)) != len(self.ignore_obs):
            raise PolicyConfigError(f"ignore_obs must be distinct slots in [0, {self.obs_dim}), got {self.ignore_obs}")
        if len(self.ignore_obs) >= self.obs_dim:
            raise PolicyConfigError("ignore_obs drops every state slot; keep at least one")
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise PolicyConfigError(f"dropout must be in [0, 1), got {self.dropout!r}")
        for name in ("obs_std_floor", "obs_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise PolicyConfigError(f"{name} must be a finite number > 0, got {v!r}")
        if not isinstance(self.pixels, bool):
            raise PolicyConfigError(f"pixels must be a bool, got {self.pixels!r}")

    @property
    def kept_obs(self) -> tuple[int, ...]:
        drop = set(self.ignore_obs)
        return tuple(i for i in range(self.obs_dim) if i not in drop)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PolicyConfig":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`); JSON lists
        come back as tuples."""
        if isinstance(d, Mapping):
            d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return from_dict(cls, d)


class BasePolicy(nn.Module):
    """``(state, instruction embedding[, frame]) -> (H, action_dim)`` action chunk; a body of ``nn.Linear``.

    Layers (the names LoRA adapters use): ``obs_in``, ``lang_in``, ``blocks.<i>`` and ``head``;
    with pixels also ``pix_in`` (the CNN's convolutions are not LoRA targets).

    Example:
        >>> p = BasePolicy(PolicyConfig(hidden=(32,), horizon=4))
        >>> p(torch.zeros(2, 39), torch.zeros(2, 384)).shape
        torch.Size([2, 4, 4])
    """

    def __init__(self, config: PolicyConfig | None = None) -> None:
        super().__init__()
        config = PolicyConfig() if config is None else config
        if not isinstance(config, PolicyConfig):
            raise PolicyConfigError(f"config must be a PolicyConfig, got {type(config).__name__}")
        self.config = config
        kept = config.kept_obs
        self.register_buffer("obs_keep", torch.tensor(kept, dtype=torch.long))
        self.register_buffer("obs_mean", torch.zeros(len(kept)))
        self.register_buffer("obs_std", torch.ones(len(kept)))
        h = config.hidden
        self.obs_in = nn.Linear(len(kept), h[0])
        self.lang_in = nn.Linear(config.instruction_dim, config.language_dim)
        width = h[0] + config.language_dim
        if config.pixels:
            layers: list[nn.Module] = []
            c_in = 3
            for c in config.cnn_channels:
                layers += [nn.Conv2d(c_in, c, 4, stride=2, padding=1), nn.GELU()]
                c_in = c
            self.cnn = nn.Sequential(*layers)
            side = config.image_size // (2 ** len(config.cnn_channels))
            if side < 1:
                raise PolicyConfigError(
                    f"image_size {config.image_size} is too small for {len(config.cnn_channels)} stride-2 convolutions"
                )
            self.pix_in = nn.Linear(c_in * side * side, config.pixel_dim)
            width += config.pixel_dim
        widths = [width, *h[1:]] if len(h) > 1 else [width]
        self.blocks = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths, [*h[1:], h[-1]]))
        self.drop = nn.Dropout(config.dropout)
        self.head = nn.Linear(h[-1], config.horizon * config.action_dim)

    # -- normalisation ---------------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalizer(self, obs: np.ndarray | torch.Tensor) -> None:
        """Per-dimension mean and std of the kept state slots, std floored at ``obs_std_floor``."""
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float64)
        if x.ndim != 2 or x.shape[1] != self.config.obs_dim or len(x) < 1:
            raise PolicyConfigError(f"normaliser data must have shape (N >= 1, {self.config.obs_dim}), got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise PolicyConfigError("normaliser data holds NaN or inf")
        x = x[:, self.obs_keep]
        self.obs_mean.copy_(x.mean(0).float())
        self.obs_std.copy_(x.std(0, unbiased=False).clamp_min(self.config.obs_std_floor).float())

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        x = (obs.index_select(-1, self.obs_keep) - self.obs_mean) / self.obs_std
        return x.clamp(-self.config.obs_clip, self.config.obs_clip)

    # -- forward ---------------------------------------------------------------------------------
    def _check(self, obs: torch.Tensor, instruction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        if obs.ndim == 3:  # (B, history, obs_dim): the policy reads the last observation
            obs = obs[:, -1]
        if obs.ndim != 2 or obs.shape[-1] != c.obs_dim:
            raise PolicyConfigError(f"obs must have shape (B, {c.obs_dim}) or (B, history, {c.obs_dim}), got {tuple(obs.shape)}")
        if instruction.ndim != 2 or instruction.shape != (obs.shape[0], c.instruction_dim):
            raise PolicyConfigError(
                f"instruction embedding must have shape ({obs.shape[0]}, {c.instruction_dim}), got {tuple(instruction.shape)}"
            )
        return obs, instruction

    def forward(self, obs: torch.Tensor, instruction: torch.Tensor, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """``obs (B, obs_dim)``, ``instruction (B, instruction_dim)``, ``pixels (B, H, W, 3)`` uint8 -> ``(B, H, A)``."""
        obs, instruction = self._check(obs, instruction)
        parts = [F.gelu(self.obs_in(self.normalize(obs.float()))), F.gelu(self.lang_in(instruction.float()))]
        if self.config.pixels:
            if pixels is None:
                raise PolicyConfigError("this policy was built with pixels=True; pass pixels (B, H, W, 3)")
            parts.append(F.gelu(self.pix_in(self._encode_pixels(pixels))))
        elif pixels is not None:
            raise PolicyConfigError("this policy was built with pixels=False; it takes no pixels")
        x = self.drop(torch.cat(parts, -1))
        for block in self.blocks:
            x = self.drop(F.gelu(block(x)))
        return self.head(x).view(-1, self.config.horizon, self.config.action_dim)

    def _encode_pixels(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.ndim == 5:  # (B, history, H, W, 3)
            pixels = pixels[:, -1]
        if pixels.ndim != 4 or pixels.shape[-1] != 3:
            raise PolicyConfigError(f"pixels must have shape (B, H, W, 3), got {tuple(pixels.shape)}")
        x = pixels.permute(0, 3, 1, 2).float() / 255.0
        s = self.config.image_size
        if x.shape[-2:] != (s, s):
            x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
        return self.cnn(x).flatten(1)


# -- checkpoints ---------------------------------------------------------------------------------


def save_policy(policy: BasePolicy, path: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``config.json`` and ``model.safetensors`` to directory ``path`` atomically (no pickle).

    The project's one checkpoint format (:func:`vlapro_envs.checkpoint.save_checkpoint`).
    """
    from vlapro_envs.checkpoint import save_checkpoint

    if not isinstance(policy, BasePolicy):
        raise PolicyConfigError(f"save_policy takes a BasePolicy, got {type(policy).__name__}")
    return save_checkpoint(path, format=CHECKPOINT_FORMAT, meta={"config": policy.config.to_dict(), "extra": dict(extra or {})},
                           tensors=policy.state_dict(), meta_file=CONFIG_FILE, weights_file=WEIGHTS_FILE)


def load_policy(path: str | Path) -> BasePolicy:
    """Read a :func:`save_policy` directory back exactly (strict: every tensor, no extra key)."""
    from vlapro_envs.checkpoint import check_tensors, load_checkpoint

    meta, tensors = load_checkpoint(path, format=CHECKPOINT_FORMAT, meta_file=CONFIG_FILE, weights_file=WEIGHTS_FILE,
                                    error=PolicyConfigError)
    policy = BasePolicy(PolicyConfig.from_dict(meta.get("config", {})))
    check_tensors(tensors, policy.state_dict(), file=Path(path) / WEIGHTS_FILE, error=PolicyConfigError)
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise PolicyConfigError(f"{Path(path) / WEIGHTS_FILE} does not fit the config in {CONFIG_FILE}: {exc}") from None
    policy.eval()
    return policy


# -- instructions --------------------------------------------------------------------------------


class InstructionEncoder:
    """Instruction text -> unit embedding (float32 tensor), cached per text.

    ``embedder``: any :class:`vlapro_envs.memory.Embedder` (default :class:`vlapro_envs.memory.MiniLMEmbedder`, the real
    all-MiniLM-L6-v2, loaded offline on first use).
    """

    def __init__(self, embedder: Any = None) -> None:
        if embedder is None:
            from vlapro_envs.memory.embedders import MiniLMEmbedder

            embedder = MiniLMEmbedder()
        self.embedder = embedder
        self._cache: dict[str, torch.Tensor] = {}

    @property
    def id(self) -> str:
        return str(getattr(self.embedder, "id", type(self.embedder).__name__))

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        from vlapro_envs.memory.embedders import embed_texts

        if isinstance(texts, str):
            raise PolicyConfigError("InstructionEncoder takes a list of instructions, got one str; wrap it in a list")
        texts = list(texts)
        for t in texts:
            if not isinstance(t, str) or not t.strip():
                raise PolicyConfigError(f"instructions must be non-empty strings, got {t!r}")
        new = sorted(set(t for t in texts if t not in self._cache))
        if new:
            for t, v in zip(new, embed_texts(self.embedder, new)):
                self._cache[t] = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
        if not texts:
            return torch.zeros(0, 0)
        return torch.stack([self._cache[t] for t in texts])

    def table(self, texts: Sequence[str]) -> dict[str, np.ndarray]:
        """``{text: embedding}`` for ``texts`` (embedded now where not cached): what :meth:`from_table` takes."""
        vectors = self(list(texts))
        return {t: vectors[i].numpy().copy() for i, t in enumerate(texts)}

    @classmethod
    def from_table(cls, table: Mapping[str, Any], id: str) -> "InstructionEncoder":
        """An encoder that answers exactly ``table``'s texts with its vectors and has no model to load: a
        worker process's copy of a parent's encoder (:meth:`table`), same ``id``, same vectors bit for bit.
        Any other text raises :class:`~vlapro_envs.memory.errors.EmbeddingError`."""
        enc = cls(_TableEmbedder(table, id))
        for t, v in table.items():
            enc._cache[t] = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
        return enc


class _TableEmbedder:
    """The embedder of :meth:`InstructionEncoder.from_table`: it knows its table's texts and refuses others."""

    def __init__(self, table: Mapping[str, Any], id: str) -> None:
        self.texts = frozenset(table)
        self.id = str(id)

    def __call__(self, texts: list[str]) -> np.ndarray:
        from vlapro_envs.memory.errors import EmbeddingError

        unknown = sorted(set(texts) - self.texts)
        raise EmbeddingError(f"instruction(s) {unknown[:3]} are not in this encoder's table of {len(self.texts)} "
                                f"texts ({self.id}); build it with InstructionEncoder.table over every instruction it will see")


# -- running ------------------------------------------------------------------------------------


class PolicyRunner:
    """Run a :class:`BasePolicy` step by step: plan a chunk, execute it, re-plan.

    Args:
        policy: the policy (any module with :class:`BasePolicy`'s call signature and ``config``).
        encoder: :class:`InstructionEncoder` (default: MiniLM).
        replan_every: steps executed open loop from each chunk before re-planning (``1..H``;
            default ``H``: the whole chunk, VLA-Pro's unit of adapter switching).
        temporal_ensemble: ``None`` (default) for open-loop chunks; a number ``m >= 0`` re-plans
            every step and averages every chunk's prediction for the current step with ACT's
            weights ``w_i = exp(-m * i)``, ``i = 0`` the oldest chunk (Zhao et al. 2023).

    :attr:`chunk_start` is True when the next :meth:`act` plans a new chunk: a memory wrapper
    activates its fused adapter there and keeps it until the next boundary.
    """

    def __init__(self, policy: nn.Module, encoder: InstructionEncoder | None = None, *,
                 replan_every: int | None = None, temporal_ensemble: float | None = None) -> None:
        cfg = getattr(policy, "config", None)
        if not isinstance(cfg, PolicyConfig):
            raise PolicyConfigError(f"policy must carry a PolicyConfig as .config, got {type(policy).__name__}")
        self.policy = policy
        self.config = cfg
        self.encoder = encoder if encoder is not None else InstructionEncoder()
        h = cfg.horizon
        if replan_every is None:
            replan_every = h
        if isinstance(replan_every, bool) or not isinstance(replan_every, (int, np.integer)) or not 1 <= replan_every <= h:
            raise PolicyConfigError(f"replan_every must be an int in [1, horizon={h}], got {replan_every!r}")
        if temporal_ensemble is not None and (
            isinstance(temporal_ensemble, bool) or not isinstance(temporal_ensemble, (int, float))
            or not math.isfinite(temporal_ensemble) or temporal_ensemble < 0
        ):
            raise PolicyConfigError(f"temporal_ensemble must be None or a number >= 0, got {temporal_ensemble!r}")
        self.replan_every = int(replan_every)
        self.temporal_ensemble = temporal_ensemble
        self.reset()

    def reset(self) -> None:
        """Forget the current chunk(s): call at every episode start."""
        self._chunk: np.ndarray | None = None
        self._i = 0
        self._t = 0
        self._chunks: deque[tuple[int, np.ndarray]] = deque(maxlen=self.config.horizon)

    @property
    def chunk_start(self) -> bool:
        return self.temporal_ensemble is not None or self._chunk is None or self._i >= self.replan_every

    @torch.no_grad()
    def plan(self, obs: Any, instruction: str, pixels: Any = None) -> np.ndarray:
        """One forward pass: the ``(H, action_dim)`` chunk for this observation and instruction."""
        o = np.asarray(obs, dtype=np.float32)
        if o.shape != (self.config.obs_dim,):
            raise PolicyConfigError(f"obs must have shape ({self.config.obs_dim},), got {o.shape}")
        if not np.isfinite(o).all():
            raise PolicyConfigError("obs holds NaN or inf")
        emb = self.encoder([instruction])
        px = None if pixels is None else torch.as_tensor(np.asarray(pixels))[None]
        was = self.policy.training
        self.policy.eval()
        try:
            out = self.policy(torch.from_numpy(o)[None], emb, px) if px is not None else self.policy(torch.from_numpy(o)[None], emb)
        finally:
            self.policy.train(was)
        return out[0].numpy().astype(np.float64)

    def act(self, obs: Any, instruction: str, pixels: Any = None) -> np.ndarray:
        """The next action (clipped to ``[-1, 1]``), re-planning at chunk boundaries."""
        if np.shape(obs) != (self.config.obs_dim,):
            raise PolicyConfigError(f"obs must have shape ({self.config.obs_dim},), got {np.shape(obs)}")
        if self.temporal_ensemble is not None:
            self._chunks.append((self._t, self.plan(obs, instruction, pixels)))
            preds = np.stack([c[self._t - s] for s, c in self._chunks])  # oldest first
            w = np.exp(-self.temporal_ensemble * np.arange(len(preds)))
            action = (w[:, None] * preds).sum(0) / w.sum()
        else:
            if self.chunk_start:
                self._chunk, self._i = self.plan(obs, instruction, pixels), 0
            action = self._chunk[self._i]
            self._i += 1
        self._t += 1
        return np.clip(action, -1.0, 1.0)
