"""BehaviorVLA stage 1, behavior manifold learning: the VBE's losses, EMA target and training loop.

BehaviorVLA sec. 3.4.1 (eq. 13-16) and appendix B.1. ``L = L_rec + alpha L_global + beta L_local``:

* :func:`reconstruction_loss` (eq. 14, JEPA): from the behavior token at kept frame ``t`` predict
  the next action ``a_t`` (the action that follows ``O_t``; eq. 14 writes ``a_{t+1}`` in an
  indexing where the input action of step ``t`` is ``a_t``) and the EMA target encoder's latent
  of the next kept observation, ``SG(Phi_ema(O_{t+k}))``. Predicting both from the *behavior*
  token (not from the vision/action streams) is our reading: it is the token that becomes
  ``z_phase`` and ``z_proto``, so the dynamics must pass through it.
* :func:`supervised_contrastive_loss` (eq. 15) over the task-identity head's projection of
  ``z_proto``, positives = same task (appendix B.1.1: behavior classes are the tasks);
* :func:`temporal_infonce_loss` (eq. 16) over the temporal-progress head's projection of every
  behavior token, other steps of the same sequence as negatives;
* :func:`ema_update` (decay 0.99, appendix B.1.2) of the target vision encoder ``Phi_ema``.

The retrieval query of eq. 6, ``q = MLP(Phi(O_0, L))``, is trained here too (the paper does not
say how): :class:`QueryNet` reads ``Phi(O_0)`` (:attr:`Stage1Config.query_input`) and the instruction
embedding. A state VBE's ``Phi(O_0)`` is the pooled-normalised first state, true object and goal
positions included (a privileged model). A pixel VBE's is the first *frame* through the VBE's own
vision encoder (detached) plus proprioception (hand xyz and gripper, :data:`QUERY_PROPRIO_DIMS`):
no object or goal slot of the state reaches its retrieval. The query is trained to point at its own demonstration's (detached) ``z_proto`` by an
in-batch InfoNCE (:func:`query_loss`); its output is unit-norm, and a bank row's key is the
query of that demonstration, so ``<q, k_i>`` is a cosine. It does not change the VBE.

Heads are two-layer MLPs 256 -> 128 (appendix B.1.2). Optimiser: AdamW, weight decay 1e-4,
layer-wise learning rates (vision encoder 1e-5, the rest 1e-4), gradient clip 1.0, batch 16,
40 epochs (appendix B.1.3); those are :class:`Stage1Config`'s defaults. Our vision encoder is a
linear state embedding trained from scratch, not a pretrained CNN, so the CPU runs in
``benchmarks/behaviorvla_eval.py`` raise both rates (documented there). Batches hold pairs of
episodes per task so eq. 15 has positives; each sequence gets a random frame-skip offset.

Vision stream: states by default; with ``VBEConfig(vision="pixels")`` the light CNN reads the
demonstrations' frames (:class:`~vlapro_envs.policies.behavior_data.BehaviorSequences` with ``pixels=True``)
and the EMA target is a copy of that CNN.

Checkpoints (:func:`save_stage1` / :func:`load_stage1`): one directory, ``stage1.json`` (config,
task list, normalisation statistics, loss log) and ``stage1.safetensors``. No pickle.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError

from .errors import PolicyInputError
from .behavior_data import NORMALIZATIONS, BehaviorSequences, NormStats
from .vbe import VBE, VBEConfig

__all__ = [
    "Stage1Config",
    "Stage1Model",
    "Stage1Result",
    "QueryNet",
    "QUERY_INPUTS",
    "QUERY_PROPRIO_DIMS",
    "first_frames",
    "reconstruction_loss",
    "supervised_contrastive_loss",
    "temporal_infonce_loss",
    "query_loss",
    "ema_update",
    "vision_inputs",
    "drop_prev_actions",
    "train_stage1",
    "save_stage1",
    "load_stage1",
]

FORMAT = "behaviorvla-stage1/1"
_META, _WEIGHTS = "stage1.json", "stage1.safetensors"

QUERY_INPUTS = ("state", "frame")
"""What the retrieval query reads of ``O_0`` (:attr:`Stage1Config.query_input`)."""

QUERY_PROPRIO_DIMS = (0, 1, 2, 3)
"""The state slots a frame query reads beside the frame: hand xyz and gripper opening (Meta-World's ``obs[0:4]``)."""



@dataclass(frozen=True)
class Stage1Config:
    """Stage-1 settings; defaults are the paper's (appendix B.1) where it gives one.

    ``alpha``/``beta`` (eq. 13), ``gamma`` (eq. 15) and ``tau`` (eq. 16) are not given in the
    paper; ours are 0.5, 0.1, 0.1 and 0.1. ``epochs`` counts passes over the episodes;
    ``steps`` (if set) overrides it. ``instruction_dim`` is the text embedding's size (MiniLM 384).

    ``normalization`` (:data:`~vlapro_envs.policies.behavior_data.NORMALIZATIONS`): how the VBE's
    training sequences are normalised. ``"task"`` is appendix B.1.1 (each demo by its task's
    statistics); ``"pooled"`` (our default) uses one set of statistics over all training tasks, so
    at inference the VBE's inputs need neither the task's identity nor the retrieved prototype's.

    ``prev_action_dropout`` (ours; 0.0, default, is the paper's): the probability that a step's
    ``a_{t-1}`` input (eq. 2's action stream, read again by eq. 7's phase update) is zeroed in
    training, each step of each sequence on its own draw. The expert's actions change slowly, so a
    VBE that reads ``a_{t-1}`` can predict ``a_t`` from it alone (the copycat shortcut of behaviour
    cloning with action history); in closed loop the prior then echoes the policy's own last action.
    Dropping it makes the tokens carry what the observations say. Inference always reads the action.

    ``query_input`` (:data:`QUERY_INPUTS`; ours): what eq. 6's query reads of ``O_0``. ``"state"``: the
    whole first state (object and goal positions included: privileged). ``"frame"``: the first frame
    through the VBE's vision encoder plus proprioception (:data:`QUERY_PROPRIO_DIMS`), nothing
    privileged; needs a pixel VBE. ``None`` (default): ``"frame"`` for a pixel VBE, ``"state"`` for a
    state VBE (:attr:`query_reads`). Checkpoints saved before the field load as ``"state"``.
    """

    vbe: VBEConfig = field(default_factory=VBEConfig)
    frame_skip: int = 4
    alpha: float = 0.5
    beta: float = 0.1
    gamma: float = 0.1
    tau: float = 0.1
    ema_decay: float = 0.99
    head_hidden: int = 256
    head_out: int = 128
    query_hidden: int = 256
    instruction_dim: int = 384
    batch_size: int = 16
    epochs: int = 40
    steps: int | None = None
    lr: float = 1e-4
    vision_lr: float = 1e-5
    query_lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    progress: bool = True
    normalization: str = "pooled"
    prev_action_dropout: float = 0.0
    query_input: str | None = None

    def __post_init__(self) -> None:
        if self.query_input is not None and self.query_input not in QUERY_INPUTS:
            raise ConfigError("Stage1Config.query_input", self.query_input, f"must be None (by the VBE's vision) or one "
                              f"of {QUERY_INPUTS}")
        if isinstance(self.vbe, VBEConfig) and self.query_input == "frame" and self.vbe.vision != "pixels":
            raise ConfigError("Stage1Config.query_input", self.query_input, "'frame' reads the first frame through the "
                              "VBE's vision encoder: it needs a pixel VBE (VBEConfig(vision='pixels')); a state VBE's "
                              "query reads the state ('state' or None)")
        if isinstance(self.vbe, VBEConfig) and self.query_reads == "frame" and self.vbe.obs_dim < len(QUERY_PROPRIO_DIMS):
            raise ConfigError("Stage1Config.query_input", "frame", f"reads the proprioceptive state slots "
                              f"{QUERY_PROPRIO_DIMS}; the VBE's obs_dim is {self.vbe.obs_dim}")
        v = self.prev_action_dropout
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1:
            raise ConfigError("Stage1Config.prev_action_dropout", v, "must be a number in [0, 1) (0: the paper's, no dropout)")
        if self.normalization not in NORMALIZATIONS:
            raise ConfigError("Stage1Config.normalization", self.normalization, f"must be one of {NORMALIZATIONS}")
        if not isinstance(self.vbe, VBEConfig):
            raise ConfigError("Stage1Config.vbe", self.vbe, "must be a VBEConfig")
        for name in ("frame_skip", "head_hidden", "head_out", "query_hidden", "instruction_dim", "batch_size", "epochs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"Stage1Config.{name}", v, "must be an int >= 1")
        if self.batch_size < 2:
            raise ConfigError("Stage1Config.batch_size", self.batch_size, "must be >= 2 (eq. 15 needs positives)")
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1):
            raise ConfigError("Stage1Config.steps", self.steps, "must be None or an int >= 1")
        for name in ("alpha", "beta"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"Stage1Config.{name}", v, "must be a finite number >= 0")
        for name in ("gamma", "tau", "lr", "vision_lr", "query_lr", "grad_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ConfigError(f"Stage1Config.{name}", v, "must be a finite number > 0")
        if not (isinstance(self.weight_decay, (int, float)) and self.weight_decay >= 0):
            raise ConfigError("Stage1Config.weight_decay", self.weight_decay, "must be >= 0")
        if not (isinstance(self.ema_decay, (int, float)) and 0 <= self.ema_decay < 1):
            raise ConfigError("Stage1Config.ema_decay", self.ema_decay, "must be in [0, 1)")

    @property
    def query_reads(self) -> str:
        """What the retrieval query reads of ``O_0``: :attr:`query_input`, or by the VBE's vision when None."""
        if self.query_input is not None:
            return self.query_input
        return "frame" if self.vbe.vision == "pixels" else "state"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["vbe"] = self.vbe.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Stage1Config":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`); ``vbe`` nested."""
        return from_dict(cls, d, convert={"vbe": VBEConfig.from_dict})


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


class QueryNet(nn.Module):
    """``q = MLP(Phi(O_0, L))`` of BehaviorVLA sec. 3.2.2 / eq. 6, unit-norm output of size D.

    ``in_dim`` is the width of ``Phi(O_0)`` (:meth:`Stage1Model.query_features`): the state's, or the
    vision embedding's plus the proprioceptive slots'."""

    def __init__(self, in_dim: int, instruction_dim: int, hidden: int, d_out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim + instruction_dim, hidden), nn.GELU(),
                                 nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, d_out))

    def forward(self, obs0: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(torch.cat([obs0, instruction], dim=-1)), dim=-1)


class Stage1Model(nn.Module):
    """The VBE plus what stage 1 trains around it: EMA target encoder, prediction and projection heads, query."""

    def __init__(self, config: Stage1Config) -> None:
        super().__init__()
        self.config = config
        v = config.vbe
        D = v.d_model
        self.vbe = VBE(v, seed=config.seed)
        self.target_vision = copy.deepcopy(self.vbe.vision_embed).requires_grad_(False)
        self.action_head = _mlp(D, config.head_hidden, v.action_dim)
        self.latent_head = _mlp(D, config.head_hidden, D)
        self.task_head = _mlp(D, config.head_hidden, config.head_out)
        self.progress_head = _mlp(D, config.head_hidden, config.head_out)
        q_in = v.obs_dim if config.query_reads == "state" else D + len(QUERY_PROPRIO_DIMS)
        self.query = QueryNet(q_in, config.instruction_dim, config.query_hidden, D)

    @property
    def query_reads_frames(self) -> bool:
        """True when the retrieval query reads the first frame (:attr:`Stage1Config.query_reads` ``"frame"``)."""
        return self.config.query_reads == "frame"

    def query_features(self, obs0: torch.Tensor, frames0: torch.Tensor | None = None) -> torch.Tensor:
        """``Phi(O_0)`` of eq. 6's query: ``obs0`` (B, obs_dim) pooled-normalised first states, ``frames0``
        (B, 3, H, W) uint8 first frames (read, and needed, only when :attr:`query_reads_frames`).

        A frame query reads the VBE's vision embedding of the frame (no gradient: the query does not train
        the VBE) and the proprioceptive slots :data:`QUERY_PROPRIO_DIMS` of the state, nothing else of it."""
        if not self.query_reads_frames:
            return obs0
        if frames0 is None:
            raise PolicyInputError("this stage-1 model's retrieval query reads the first frame (query_input='frame'): "
                                   "pass the first frames (B, 3, H, W) uint8, e.g. from an obs_mode='state+pixels' env")
        if frames0.dim() != 4 or frames0.shape[0] != obs0.shape[0]:
            raise PolicyInputError(f"first frames must be ({obs0.shape[0]}, 3, H, W), got {tuple(frames0.shape)}")
        with torch.no_grad():
            v = self.vbe.vision_embed(frames0)
        return torch.cat([v, obs0[:, list(QUERY_PROPRIO_DIMS)]], dim=-1)

    def retrieval_query(self, obs0: torch.Tensor, instruction: torch.Tensor,
                        frames0: torch.Tensor | None = None) -> torch.Tensor:
        """Eq. 6's unit-norm query ``q = MLP(Phi(O_0), L)`` (:meth:`query_features`)."""
        return self.query(self.query_features(obs0, frames0), instruction)


def ema_update(target: nn.Module, online: nn.Module, decay: float) -> None:
    """EMA target of the JEPA loss (BehaviorVLA appendix B.1.2): ``t <- decay * t + (1 - decay) * o``."""
    with torch.no_grad():
        for pt, po in zip(target.parameters(), online.parameters()):
            pt.mul_(decay).add_(po.detach(), alpha=1.0 - decay)


def reconstruction_loss(pred_actions: torch.Tensor, actions: torch.Tensor, pred_latents: torch.Tensor,
                        target_latents: torch.Tensor, mask: torch.Tensor, next_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """BehaviorVLA eq. 14: ``||a_hat_t - a_next||^2 + ||v_hat_t - SG(Phi_ema(O_next))||^2``.

    Squared errors summed over dims, averaged over valid steps (``mask`` for the action term,
    ``next_mask`` for the latent term). Returns (action term, latent term).
    """
    m = mask.to(pred_actions.dtype)
    act = (((pred_actions - actions) ** 2).sum(-1) * m).sum() / m.sum().clamp_min(1.0)
    nm = next_mask.to(pred_latents.dtype)
    lat = (((pred_latents - target_latents.detach()) ** 2).sum(-1) * nm).sum() / nm.sum().clamp_min(1.0)
    return act, lat


def supervised_contrastive_loss(z: torch.Tensor, labels: torch.Tensor, gamma: float) -> torch.Tensor:
    """BehaviorVLA eq. 15 (supervised contrastive): ``-1/|P(i)| sum_p log softmax_{k != i}(z_i . z_k / gamma)[p]``.

    ``z`` (B, d) is normalised here; anchors without a positive in the batch are skipped; the
    mean over anchors is returned (eq. 15 sums; the mean keeps the scale batch-independent).
    """
    z = F.normalize(z, dim=-1)
    B = z.shape[0]
    logits = z @ z.T / gamma
    eye = torch.eye(B, dtype=torch.bool, device=z.device)
    logits = logits.masked_fill(eye, float("-inf"))
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    pos = (labels[:, None] == labels[None, :]) & ~eye
    n_pos = pos.sum(1)
    keep = n_pos > 0
    if not keep.any():
        return z.sum() * 0.0
    per = -(log_prob.masked_fill(~pos, 0.0)).sum(1)[keep] / n_pos[keep]
    return per.mean()


def temporal_infonce_loss(z: torch.Tensor, mask: torch.Tensor, tau: float) -> torch.Tensor:
    """BehaviorVLA eq. 16: ``-sum_t log exp(z_t.z_t/tau) / sum_t' exp(z_t.z_t'/tau)`` within each sequence.

    ``z`` (B, T, d) normalised here; ``t'`` runs over the valid steps of the same sequence;
    averaged over valid steps. The positive is the token itself, so the loss pushes the steps of
    one episode apart (temporal distinctiveness, against collapse).
    """
    z = F.normalize(z, dim=-1)
    logits = torch.einsum("btd,bsd->bts", z, z) / tau
    valid = mask.to(torch.bool)
    logits = logits.masked_fill(~valid[:, None, :], float("-inf"))
    diag = torch.diagonal(logits, dim1=1, dim2=2)
    lse = torch.logsumexp(logits, dim=2)
    per = (lse - diag).masked_fill(~valid, 0.0)
    return per.sum() / valid.sum().clamp_min(1)


def query_loss(q: torch.Tensor, z_proto: torch.Tensor, labels: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """Train ``q = MLP(Phi(O_0, L))`` (eq. 6's query) to point at its own demonstration's ``SG(z_proto)``.

    In-batch InfoNCE over cosine similarities; other episodes of the same task are not counted
    as negatives (``labels``), so the query learns the task's prototype, not one episode's.
    """
    zp = F.normalize(z_proto.detach(), dim=-1)
    logits = q @ zp.T / temperature
    same = (labels[:, None] == labels[None, :]) & ~torch.eye(len(q), dtype=torch.bool, device=q.device)
    logits = logits.masked_fill(same, float("-inf"))
    return F.cross_entropy(logits, torch.arange(len(q), device=q.device))


@dataclass
class Stage1Result:
    model: Stage1Model
    tasks: list[str]
    stats: dict[str, NormStats]
    pooled: NormStats
    log: list[dict[str, float]]
    frame_skip: int
    image_shape: tuple[int, int] | None = None  # (H, W) of the training frames with a pixel VBE

    @property
    def normalization(self) -> str:
        """How the VBE was trained: ``"pooled"`` or ``"task"`` (:attr:`Stage1Config.normalization`)."""
        return self.model.config.normalization

    def stats_for(self, task: str | None) -> NormStats:
        """Statistics that normalise the VBE's inputs for an episode of ``task`` as in training.

        Pooled training: :attr:`pooled` whatever the task. Task training (appendix B.1.1): the
        task's own statistics, :attr:`pooled` for ``None`` or a task without statistics (unseen).
        """
        if self.normalization == "pooled" or task is None:
            return self.pooled
        return self.stats.get(task, self.pooled)

    def to_meta(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "config": self.model.config.to_dict(),
            "tasks": self.tasks,
            "stats": {t: s.to_dict() for t, s in self.stats.items()},
            "pooled": self.pooled.to_dict(),
            "log": self.log,
            "image_shape": None if self.image_shape is None else list(self.image_shape),
        }


def _task_pairs(task_ids: np.ndarray, batch: int, rng: np.random.Generator) -> np.ndarray:
    """Indices with two episodes per task where possible (eq. 15 needs positives)."""
    tasks = np.unique(task_ids)
    n_tasks = max(1, min(len(tasks), batch // 2))
    chosen = rng.choice(tasks, size=n_tasks, replace=False)
    out: list[int] = []
    for t in chosen:
        pool = np.flatnonzero(task_ids == t)
        out.extend(rng.choice(pool, size=2, replace=len(pool) < 2).tolist())
    while len(out) < batch:
        out.append(int(rng.integers(len(task_ids))))
    return np.array(out[:batch])


def vision_inputs(config: VBEConfig, batch: Mapping[str, Any], key: str = "obs") -> Any:
    """What the VBE's vision stream reads from a batch or sequence: states, or frames for ``vision="pixels"``."""
    if config.vision == "pixels":
        name = key.replace("obs", "pixels")
        if name not in batch:
            raise ConfigError("Stage1Config.vbe", config.vision, "the VBE reads pixels but the data has none; build "
                                    "BehaviorSequences(..., pixels=True) from pixel demonstrations")
        return batch[name]
    return batch[key]


def _encode(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a vision encoder to (B, T, ...) inputs (a CNN takes (N, C, H, W))."""
    if x.dim() <= 3:
        return module(x)
    B, T = x.shape[:2]
    return module(x.reshape(B * T, *x.shape[2:])).reshape(B, T, -1)


def stage1_losses(model: Stage1Model, batch: Mapping[str, torch.Tensor], instr: torch.Tensor) -> dict[str, torch.Tensor]:
    """BehaviorVLA eq. 13: every stage-1 term for one padded batch (plus the query's loss)."""
    cfg = model.config
    out = model.vbe(vision_inputs(cfg.vbe, batch), batch["prev_actions"], batch["mask"])
    with torch.no_grad():
        target = _encode(model.target_vision, vision_inputs(cfg.vbe, batch, "next_obs"))
    act, lat = reconstruction_loss(model.action_head(out.tokens), batch["actions"], model.latent_head(out.tokens),
                                   target, batch["mask"], batch["next_mask"] & batch["mask"])
    glob = supervised_contrastive_loss(model.task_head(out.z_proto), batch["task_ids"], cfg.gamma)
    loc = temporal_infonce_loss(model.progress_head(out.tokens), batch["mask"], cfg.tau)
    q = model.retrieval_query(batch["obs0"], instr, batch.get("pixels0"))
    ql = query_loss(q, out.z_proto, batch["task_ids"])
    total = act + lat + cfg.alpha * glob + cfg.beta * loc
    return {"loss": total, "action": act, "latent": lat, "global": glob, "local": loc, "query": ql}


def drop_prev_actions(prev_actions: torch.Tensor, p: float, rng: np.random.Generator) -> torch.Tensor:
    """``prev_actions`` (B, T, A) with each step's ``a_{t-1}`` zeroed with probability ``p``
    (:attr:`Stage1Config.prev_action_dropout`; ours, not the paper's), one draw per (sequence, step)."""
    drop = torch.from_numpy(rng.random(prev_actions.shape[:2]) < p)
    return prev_actions.masked_fill(drop[..., None], 0.0)


def first_frames(data: BehaviorSequences, indices: Any = None) -> torch.Tensor | None:
    """The first frames ``O_0`` (B, 3, H, W) uint8 of demos ``indices`` (default all); None without pixels."""
    if not data.has_pixels:
        return None
    idx = range(len(data)) if indices is None else indices
    return torch.from_numpy(np.ascontiguousarray(np.stack([data.pixels[int(i)][0] for i in idx]).transpose(0, 3, 1, 2)))


def _to_torch(b: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.asarray(v)) for k, v in b.items() if k != "instructions"}


def train_stage1(data: BehaviorSequences, embed: Any, config: Stage1Config | None = None,
                 vision_init: Mapping[str, torch.Tensor] | None = None) -> Stage1Result:
    """Train the VBE (eq. 13-16) and the retrieval query on ``data``.

    ``embed``: callable ``list[str] -> (n, instruction_dim) tensor`` (e.g.
    :class:`vlapro_envs.policies.base.InstructionEncoder`). Deterministic for a given ``config.seed``.

    ``vision_init``: a pretrained state dict for the pixel VBE's vision encoder (and its EMA target),
    e.g. :meth:`~vlapro_envs.policies.frame_encoder.PretrainedFrameEncoder.encoder_state`; it then trains
    at ``config.vision_lr``, as appendix B.1.3 trains its pretrained CNN (1e-5). Default: from scratch.
    """
    from tqdm.auto import tqdm

    cfg = config if config is not None else Stage1Config()
    if not isinstance(cfg, Stage1Config):
        raise PolicyInputError(f"config must be a Stage1Config, got {type(cfg).__name__}")
    if not isinstance(data, BehaviorSequences):
        raise PolicyInputError(f"data must be BehaviorSequences, got {type(data).__name__}")
    if data.frame_skip != cfg.frame_skip:
        raise ConfigError("Stage1Config.frame_skip", cfg.frame_skip, f"the data was built with frame_skip={data.frame_skip}")
    if cfg.vbe.vision == "pixels" and not data.has_pixels:
        raise ConfigError("Stage1Config.vbe", cfg.vbe.vision, "the VBE reads pixels but the data has none; build "
                                "BehaviorSequences(..., pixels=True) from pixel demonstrations")
    if data.obs_dim != cfg.vbe.obs_dim or data.action_dim != cfg.vbe.action_dim:
        raise ConfigError("Stage1Config.vbe", (cfg.vbe.obs_dim, cfg.vbe.action_dim),
                                f"the data has obs_dim={data.obs_dim}, action_dim={data.action_dim}")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = Stage1Model(cfg)
    if vision_init is not None:
        _init_vision(model, vision_init)
    instr_all = embed(sorted(set(data.instructions)))
    if instr_all.shape[-1] != cfg.instruction_dim:
        raise ConfigError("Stage1Config.instruction_dim", cfg.instruction_dim, f"the embedder gives {instr_all.shape[-1]}")
    vision = list(model.vbe.vision_embed.parameters())
    vision_ids = {id(p) for p in vision}
    rest = [p for n, p in model.named_parameters() if p.requires_grad and id(p) not in vision_ids
            and not n.startswith("query.")]
    opt = torch.optim.AdamW([{"params": vision, "lr": cfg.vision_lr}, {"params": rest, "lr": cfg.lr}],
                            weight_decay=cfg.weight_decay)
    qopt = torch.optim.AdamW(model.query.parameters(), lr=cfg.query_lr, weight_decay=cfg.weight_decay)
    steps = cfg.steps or cfg.epochs * max(1, math.ceil(len(data) / cfg.batch_size))
    log: list[dict[str, float]] = []
    model.train()
    bar = tqdm(range(steps), desc="stage 1 (VBE)", disable=not cfg.progress)
    for step in bar:
        idx = _task_pairs(data.task_ids, cfg.batch_size, rng)
        offs = rng.integers(0, cfg.frame_skip, size=len(idx))
        nb = data.batch(idx, offs, normalization=cfg.normalization)
        b = _to_torch(nb)
        if model.query_reads_frames:
            b["pixels0"] = first_frames(data, idx)
        if cfg.prev_action_dropout > 0:  # no extra draw at 0: the paper's setting trains as before
            b["prev_actions"] = drop_prev_actions(b["prev_actions"], cfg.prev_action_dropout, rng)
        instr = embed(nb["instructions"])
        losses = stage1_losses(model, b, instr)
        opt.zero_grad(set_to_none=True)
        qopt.zero_grad(set_to_none=True)
        (losses["loss"] + losses["query"]).backward()
        torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], cfg.grad_clip)
        opt.step()
        qopt.step()
        ema_update(model.target_vision, model.vbe.vision_embed, cfg.ema_decay)
        if step % 10 == 0 or step == steps - 1:
            row = {"step": step, **{k: float(v.detach()) for k, v in losses.items()}}
            log.append(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}", q=f"{row['query']:.3f}")
    model.eval()
    return Stage1Result(model, list(data.tasks), dict(data.stats), data.pooled, log, data.frame_skip,
                        data.image_shape if cfg.vbe.vision == "pixels" else None)


def _init_vision(model: Stage1Model, state: Mapping[str, torch.Tensor]) -> None:
    """Load a pretrained pixel encoder into the VBE's vision stream and its EMA target (typed errors)."""
    vbe = model.vbe.config
    if vbe.vision != "pixels":
        raise ConfigError("Stage1Config.vbe", vbe.vision, "vision_init is a pretrained frame encoder: the VBE must read "
                                "pixels (VBEConfig(vision='pixels'))")
    want = {k: tuple(v.shape) for k, v in model.vbe.vision_embed.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if want != got:
        bad = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
        raise ConfigError("Stage1Config.vbe", (vbe.image_encoder, vbe.d_model, vbe.cnn_width),
                                f"vision_init does not fit the VBE's {vbe.image_encoder} encoder (d_model "
                                f"{vbe.d_model}, cnn_width {vbe.cnn_width}): {len(bad)} tensors differ, e.g. "
                                f"{bad[0]} {got.get(bad[0])} vs the VBE's {want.get(bad[0])}")
    model.vbe.vision_embed.load_state_dict(state, strict=True)
    model.target_vision.load_state_dict(state, strict=True)


def save_stage1(result: Stage1Result, path: str | Path) -> Path:
    """Write ``stage1.json`` and ``stage1.safetensors`` to directory ``path`` atomically.

    The project's one checkpoint format (:func:`vlapro_envs.checkpoint.save_checkpoint`).
    """
    from vlapro_envs.checkpoint import save_checkpoint

    meta = {k: v for k, v in result.to_meta().items() if k != "format"}
    return save_checkpoint(path, format=FORMAT, meta=meta, tensors=result.model.state_dict(), meta_file=_META,
                           weights_file=_WEIGHTS)


def load_stage1(path: str | Path) -> Stage1Result:
    """Read a :func:`save_stage1` directory (strict: every tensor, no extra key)."""
    from vlapro_envs.checkpoint import check_tensors, load_checkpoint

    path = Path(path)
    meta, tensors = load_checkpoint(path, format=FORMAT, meta_file=_META, weights_file=_WEIGHTS,
                                    error=lambda msg: ConfigError("Stage1Config.checkpoint", str(path), msg))
    conf = dict(meta["config"])
    conf.setdefault("normalization", "task")  # checkpoints from before the field were trained per task
    conf.setdefault("query_input", "state")  # checkpoints from before the field: the query read the state
    cfg = Stage1Config.from_dict(conf)
    model = Stage1Model(cfg)
    check_tensors(tensors, model.state_dict(), file=path / _WEIGHTS,
                  error=lambda msg: ConfigError("Stage1Config.checkpoint", str(path), msg))
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise ConfigError("Stage1Config.checkpoint", str(path), f"weights do not fit the config: {exc}") from None
    model.eval()
    stats = {t: NormStats.from_dict(s) for t, s in meta["stats"].items()}
    shape = meta.get("image_shape")
    return Stage1Result(model, list(meta["tasks"]), stats, NormStats.from_dict(meta["pooled"]), list(meta["log"]),
                        cfg.frame_skip, None if shape is None else (int(shape[0]), int(shape[1])))
