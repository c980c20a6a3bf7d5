"""BehaviorVLA assembled: prototype bank, online phase prior, stage-2 training and the run-time policy.

BehaviorVLA sec. 3 (eq. 1) on top of the pieces: :mod:`vlapro_envs.policies.vbe` (eq. 2-5, 7),
:mod:`vlapro_envs.policies.stage1` (eq. 13-16 and the query of eq. 6), :class:`vlapro_envs.memory.PrototypeBank`
(eq. 6), :mod:`vlapro_envs.policies.pbd` (eq. 8-10, 20) and :mod:`vlapro_envs.policies.flow` (eq. 11-12, 18-19).

* :func:`build_prototype_bank`: one row per demonstration, key ``q = MLP(Phi(O_0, L))``,
  prototype ``z_proto`` (mean behavior token of the frame-skipped, task-normalised demo).
* :func:`with_memory`: the same model with demonstrations of other tasks added to its bank.
* :class:`BehaviorVLA` holds the four ablation configurations of the paper's table 3 with one
  code path: ``use_vbe`` (the flow is conditioned on the retrieved ``z_hat_proto``, eq. 12, and
  the prior reads the VBE's ``z_proto``/``z_phase``) and ``use_pbd`` (the Gaussian prior is
  injected, eq. 11). Without the VBE, PBD reads frame-level features instead (our reading of
  "removing the VBE": ``z_proto`` from an MLP of ``(O_0, L)`` and ``z_phase`` from an MLP of
  ``O_t``, trained in stage 2; no Mamba, no bank).
* :func:`train_stage2` (eq. 17): ``L_flow + lambda_prior L_prior`` over every step of every demo.
  Features are pre-extracted with the frozen VBE (appendix B.2); ``z_hat_proto`` is retrieved
  leave-one-out (the demo's own row excluded), so training sees what inference sees.
* :class:`OnlinePrior`: per episode retrieval (eq. 6) at reset; then every ``replan`` env steps the
  O(1) phase update (eq. 7) from ``(O_t, a_{t-1})`` and the prior (eq. 10) over the next ``H``
  actions. The VBE was trained with frame skip ``k``, so it is stepped every ``k`` env steps
  (``replan = k``) with the action executed just before. How an episode's VBE inputs are
  normalised is :attr:`BehaviorVLAConfig.normalization` (:meth:`BehaviorVLA.vbe_stats`): by
  default with the pooled statistics of the training tasks (the VBE trained so), or the paper's
  per-task statistics looked up by the episode's own task where it is known (pooled otherwise),
  never by which prototype was retrieved; ``"retrieved"`` keeps the earlier build's top-1
  prototype's task as an ablation.
* Vision: the VBE reads states, or frames with a pixel VBE (``VBEConfig(vision="pixels")``,
  demonstrations recorded with pixels); the retrieval query reads states in both cases. The
  flow policy's ``Phi(O_t, L)`` is :attr:`BehaviorVLAConfig.flow_obs`: ``"state"`` (default,
  state + instruction embedding), ``"pixels"`` (a light-CNN embedding of the current frame +
  the robot's proprioceptive state slots :data:`PROPRIO_DIMS` + instruction; object and goal
  positions dropped, as the paper's pi0.5 reads images and proprioception) or
  ``"pixels+state"`` (frame + the whole state). Any table-3 row can read frames this way,
  with or without a pixel VBE. The frame context of the rows without the VBE reads states, or, with
  :attr:`BehaviorVLAConfig.context_obs` ``"frame"``, what the frame-reading flow reads of ``O_0`` and ``O_t``.
* :class:`BehaviorVLAPolicy`: batched run-time policy, an action chunk of ``H`` from the flow
  every ``replan`` steps, of which the first ``replan`` actions are executed.

Checkpoints (:func:`save_behavior_vla` / :func:`load_behavior_vla`): one directory with
``behavior_vla.json`` (configs, statistics, bank rows' tasks, log) and safetensors files
(``model.safetensors``, the bank under ``prototypes/``); the stage-1 checkpoint is stored beside
it in ``stage1/``. No pickle.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from vlapro_envs.errors import ConfigError

from vlapro_envs.memory.prototypes import PrototypeBank, PrototypeConfig, prototype_pooling

from .behavior_data import BehaviorSequences, NormStats
from .flow import FlowConfig, FlowPolicy, FrameShapeError
from .pbd import GaussianPrior, PBDConfig, PhaseBehaviorDecoder, prior_nll
from .stage1 import Stage1Result, load_stage1, save_stage1, vision_inputs
from .vision import IMAGE_ENCODERS, fit_readout, random_shift

__all__ = [
    "BehaviorVLAConfig",
    "BehaviorVLAConfigError",
    "BehaviorVLA",
    "FrameContext",
    "OnlinePrior",
    "BehaviorVLAPolicy",
    "build_prototype_bank",
    "with_memory",
    "stage2_features",
    "train_stage2",
    "save_behavior_vla",
    "load_behavior_vla",
    "PretrainedFrameEncoder",
    "pretrain_shared_frame_encoder",
    "save_frame_encoder",
    "load_frame_encoder",
    "ABLATIONS",
    "VBE_NORMALIZATIONS",
    "FLOW_OBS",
    "CONTEXT_OBS",
    "PROPRIO_DIMS",
    "FrameShapeError",
    "BehaviorPreset",
    "BEHAVIOR_PRESETS",
    "behavior_preset",
]

FORMAT = "behaviorvla/1"
ABLATIONS = {"flow": (False, False), "flow+vbe": (True, False), "flow+pbd": (False, True), "behaviorvla": (True, True)}
"""Table 3's four rows: name -> (use_vbe, use_pbd)."""
VBE_NORMALIZATIONS = ("pooled", "task", "retrieved")
"""How the VBE's inputs are normalised at inference (:attr:`BehaviorVLAConfig.normalization`)."""
FLOW_OBS = ("state", "pixels", "pixels+state")
"""What the flow's ``Phi(O_t, L)`` reads besides the instruction (:attr:`BehaviorVLAConfig.flow_obs`)."""
CONTEXT_OBS = ("state", "frame")
"""What the frame context of the rows without the VBE reads (:attr:`BehaviorVLAConfig.context_obs`)."""
PROPRIO_DIMS = (0, 1, 2, 3, 18, 19, 20, 21)
"""The robot's own slots of the 39-dim Meta-World state: hand xyz and gripper opening, now (0-3) and at the
previous frame (18-21). Object poses (4-17, 22-35) and the goal (36-38) are left out; in the frames they are seen."""


class BehaviorVLAConfigError(ConfigError):
    """A :class:`BehaviorVLAConfig` field has a bad value (``field``, ``value``, ``why``)."""

    def __init__(self, field_name: str, value: Any, why: str) -> None:
        super().__init__(f"BehaviorVLAConfig.{field_name}", value, why)
        self.field = field_name


@dataclass(frozen=True)
class BehaviorVLAConfig:
    """Stage-2 model and training settings; paper defaults where it gives them (appendix B.2).

    ``lr`` 5e-5 constant, ``batch_size`` 256 and ``steps`` 30,000 are the paper's (a pi0.5
    backbone on 8 GPUs); the CPU runs of ``benchmarks/behaviorvla_eval.py`` use fewer steps and
    a larger rate, and say so. ``K`` 5 (fig. 5). ``lambda_prior`` (eq. 17), ``guidance``
    (lambda, eq. 11), ``prior_keep`` (p, eq. 19) and ``kappa`` are not given; ours are 1.0,
    1.0, 0.5 and 0.1 (keys and queries are unit vectors, so ``<q, k>`` is a cosine).
    ``replan`` None means the frame skip of the VBE (4).

    ``normalization`` (:data:`VBE_NORMALIZATIONS`; only the VBE's inputs, the flow and the
    frame context always read pooled-normalised states): ``"pooled"`` (default) one set of
    statistics over the training tasks, the stage-1 VBE trained with them
    (``Stage1Config(normalization="pooled")``); ``"task"`` appendix B.1.1's per-task statistics,
    looked up at inference by the episode's own task where it has statistics (``tasks=`` of
    :meth:`OnlinePrior.begin`, ``info["task"]`` in :class:`~vlapro_envs.wrappers.PhasePriorWrapper`)
    and pooled otherwise; ``"retrieved"`` the earlier build's rule, the statistics of the top-1
    retrieved prototype's task (an ablation: it makes the VBE's input depend on retrieval). The
    last two need a stage-1 VBE trained per task (``Stage1Config(normalization="task")``).

    Prior strength in training (eq. 19, :func:`vlapro_envs.policies.flow.prior_mask`):
    ``prior_keep`` is p, the probability that the prior is injected at all (the mask sweep:
    0.2 / 0.5 / 0.8); ``prior_scale_max`` None is the paper's ``m`` in {0, 1}, a number draws the
    injected strength uniformly in ``[0, prior_scale_max]``, so inference strengths ``guidance``
    up to it were trained (ours, for the lambda sweep of fig. 4). ``detach_prior`` keeps the
    flow loss out of the PBD (it then learns from eq. 20's NLL alone); the paper trains both
    end to end (appendix B.2.1), our default.

    ``flow_obs`` (:data:`FLOW_OBS`): what the flow policy's ``Phi(O_t, L)`` (eq. 12) reads besides
    the instruction. ``"state"`` (default, every row before this field): the pooled-normalised
    state. ``"pixels"``: the current frame through a light CNN (``flow_cnn_width``, ``flow_image_dim``
    features; :class:`~vlapro_envs.policies.vbe.LightCNN`, trained with the flow) plus the robot's
    proprioceptive state slots (:data:`PROPRIO_DIMS`, 39-dim states only), the paper's images +
    proprioception. ``"pixels+state"``: the frame plus the whole state. Frame-reading rows train on
    demos with frames (``BehaviorSequences(pixels=True)``) and act from ``act(obs, pixels=...)``.
    ``flow_image_encoder`` (:data:`~vlapro_envs.policies.vision.IMAGE_ENCODERS`) picks the flow's
    frame encoder: ``"light_cnn"`` (default, global-pooled) or ``"keypoints"`` (spatial
    soft-argmax, ours: it stands in for pi0.5's pretrained backbone); ``flow_image_shift`` > 0
    trains the flow on frames randomly shifted by up to that many pixels (DrQ's augmentation,
    :func:`~vlapro_envs.policies.vision.random_shift`; 0, default: none).
    ``flow_image_pretrain`` > 0 (ours; 0, default: none) first trains the flow's frame encoder
    alone for that many steps to regress the demo states' ``flow_image_targets`` slots
    (standardised; default the object's and the goal's xyz) from single frames, through a linear
    head that the flow does not read (:func:`pretrain_frame_encoder`; the model keeps it,
    :meth:`BehaviorVLA.read_targets`): a stand-in for pi0.5's pretrained
    vision backbone, trained on the suite's own demos since none can be downloaded here, and
    privileged only in training (the policy still acts from frames). ``flow_image_frozen`` keeps
    that encoder fixed in stage 2.

    ``context_obs`` (:data:`CONTEXT_OBS`): what the frame context (:class:`FrameContext`, the stand-in
    for ``z_proto`` / ``z_phase`` of the rows without the VBE; the paper does not say what "without
    the VBE" reads) reads besides the instruction. ``"state"`` (default, every row before this field):
    the pooled-normalised state of ``O_0`` and ``O_t``. ``"frame"`` (needs a frame-reading flow): what
    the flow's ``Phi`` reads of ``O_0`` and ``O_t``, the frame through the flow's own encoder plus its
    state slots (:meth:`FlowPolicy.frame_features`), so that a pixel flow+pbd row sees the scene only
    in the frames, as every row of the paper does; acting then needs the first frame too
    (:meth:`OnlinePrior.begin` ``pixels=``). Read only by rows with the PBD and without the VBE.

    ``proto_task_out`` (ours, 0.0 default: the paper's training, every row reads its episode's leave-one-out
    ``z_hat_proto``): the probability that a stage-2 training row reads instead the prototype retrieved with
    every bank row of the episode's own task left out (:func:`stage2_features`, ``"z_proto_task_out"``), so that
    the readers of ``z_proto`` (the flow's ``Proj``, eq. 12, and the PBD, eq. 8-10) also train on prototypes fused
    from related tasks, which is all that eq. 6 can give an unseen task. The paper evaluates only trained tasks
    and says nothing of this.

    ``preset``: the named size this config was made for (:data:`BEHAVIOR_PRESETS`, ``"small"``
    or ``"paper"``; None: a custom size). A model checks that its VBE has the preset's ``L`` and
    ``D``, so a result that names the preset names the size that produced it
    (:attr:`BehaviorVLA.size`).
    """

    use_vbe: bool = True
    use_pbd: bool = True
    horizon: int = 8
    replan: int | None = None
    K: int = 5
    kappa: float = 0.1
    lambda_prior: float = 1.0
    guidance: float = 1.0
    prior_keep: float = 0.5
    euler_steps: int = 10
    flow_hidden: int = 256
    flow_layers: int = 3
    pbd_hidden: int = 128
    context_hidden: int = 128
    context_dim: int = 64
    batch_size: int = 256
    steps: int = 30000
    lr: float = 5e-5
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    progress: bool = True
    normalization: str = "pooled"
    prior_scale_max: float | None = None
    detach_prior: bool = False
    preset: str | None = None
    flow_obs: str = "state"
    flow_cnn_width: int = 16
    flow_image_dim: int = 64
    flow_image_encoder: str = "light_cnn"
    flow_image_shift: int = 0
    flow_image_pretrain: int = 0
    flow_image_targets: tuple[int, ...] = (4, 5, 6, 36, 37, 38)
    flow_image_frozen: bool = False
    context_obs: str = "state"
    proto_task_out: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.flow_image_targets, list):  # from JSON
            object.__setattr__(self, "flow_image_targets", tuple(self.flow_image_targets))
        t = self.flow_image_targets
        if (not isinstance(t, tuple) or not t
                or any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in t) or len(set(t)) != len(t)):
            raise BehaviorVLAConfigError("flow_image_targets", t, "must be a non-empty tuple of distinct state "
                                                                  "indices >= 0")
        v = self.flow_image_pretrain
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise BehaviorVLAConfigError("flow_image_pretrain", v, "must be an int >= 0 (steps; 0: no pretraining)")
        if self.flow_image_frozen and not v:
            raise BehaviorVLAConfigError("flow_image_frozen", True, "needs flow_image_pretrain > 0: a frozen "
                                                                    "encoder that was never trained reads nothing")
        if v and self.flow_obs == "state":
            raise BehaviorVLAConfigError("flow_image_pretrain", v, "pretrains the flow's frame encoder: set "
                                                                   "flow_obs='pixels' or 'pixels+state'")
        if self.flow_obs not in FLOW_OBS:
            raise BehaviorVLAConfigError("flow_obs", self.flow_obs, f"must be one of {FLOW_OBS}")
        if self.context_obs not in CONTEXT_OBS:
            raise BehaviorVLAConfigError("context_obs", self.context_obs, f"must be one of {CONTEXT_OBS}")
        if self.context_obs == "frame" and self.flow_obs == "state":
            raise BehaviorVLAConfigError("context_obs", "frame", "reads frames through the flow's encoder: set "
                                                                 "flow_obs='pixels' or 'pixels+state'")
        if self.flow_image_encoder not in IMAGE_ENCODERS:
            raise BehaviorVLAConfigError("flow_image_encoder", self.flow_image_encoder,
                                         f"must be one of {IMAGE_ENCODERS}")
        v = self.flow_image_shift
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise BehaviorVLAConfigError("flow_image_shift", v, "must be an int >= 0 (pixels; 0: no augmentation)")
        if self.preset is not None and self.preset not in ("small", "paper"):
            raise BehaviorVLAConfigError("preset", self.preset, "must be None, 'small' or 'paper'")
        v = self.prior_scale_max
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                              or v <= 0):
            raise BehaviorVLAConfigError("prior_scale_max", v, "must be None or a finite number > 0")
        if self.normalization not in VBE_NORMALIZATIONS:
            raise BehaviorVLAConfigError("normalization", self.normalization, f"must be one of {VBE_NORMALIZATIONS}")
        for name in ("use_vbe", "use_pbd", "progress", "detach_prior", "flow_image_frozen"):
            if not isinstance(getattr(self, name), bool):
                raise BehaviorVLAConfigError(name, getattr(self, name), "must be a bool")
        for name in ("horizon", "K", "euler_steps", "flow_hidden", "flow_layers", "pbd_hidden", "context_hidden",
                     "context_dim", "batch_size", "steps", "flow_cnn_width", "flow_image_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise BehaviorVLAConfigError(name, v, "must be an int >= 1")
        if self.replan is not None and (isinstance(self.replan, bool) or not isinstance(self.replan, int)
                                        or not 1 <= self.replan <= self.horizon):
            raise BehaviorVLAConfigError("replan", self.replan, f"must be None or an int in 1..horizon={self.horizon}")
        for name in ("kappa", "lr"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise BehaviorVLAConfigError(name, v, "must be a finite number > 0")
        for name in ("lambda_prior", "guidance", "weight_decay", "grad_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise BehaviorVLAConfigError(name, v, "must be a finite number >= 0")
        for name in ("prior_keep", "proto_task_out"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise BehaviorVLAConfigError(name, v, "must be a number in [0, 1] (a probability)")
        if self.proto_task_out and not self.use_vbe:
            raise BehaviorVLAConfigError("proto_task_out", self.proto_task_out, "draws retrieved prototypes: it needs "
                                                                              "use_vbe=True")

    @property
    def name(self) -> str:
        return {v: k for k, v in ABLATIONS.items()}[(self.use_vbe, self.use_pbd)]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "BehaviorVLAConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise BehaviorVLAConfigError(unknown[0], d[unknown[0]], f"unknown field (known: {sorted(known)})")
        return cls(**d)


@dataclass(frozen=True)
class BehaviorPreset:
    """A named model size: its stage-1 and stage-2 settings and the CPU budget it is sized for.

    ``budget`` states the training cost per training seed as measured here (one torch thread per
    process on a shared 2-core machine); ``stage2`` is the full model's row, the other table-3
    rows are ``dataclasses.replace(stage2, use_vbe=..., use_pbd=...)``.
    """

    name: str
    stage1: Any
    stage2: BehaviorVLAConfig
    budget: str


def _presets() -> dict[str, BehaviorPreset]:
    from .stage1 import Stage1Config
    from .vbe import VBEConfig

    return {
        "small": BehaviorPreset(
            "small", Stage1Config(vbe=VBEConfig(), steps=600, lr=1e-3, vision_lr=1e-3),
            BehaviorVLAConfig(steps=2000, lr=1e-3, preset="small"),
            "L=2, D=64: stage 1 600 steps + 4 table-3 rows x 2,000 stage-2 steps, about 10 CPU-minutes per "
            "training seed on a quiet core (530-585 s per seed, 2 worker processes, 1 thread each); "
            "stage 1 took 12 min on the shared machine under load"),
        "paper": BehaviorPreset(
            "paper", Stage1Config(vbe=VBEConfig.paper(), steps=200, lr=1e-3, vision_lr=1e-3),
            BehaviorVLAConfig(steps=3000, lr=1e-3, pbd_hidden=256, context_hidden=256, context_dim=256,
                              preset="paper"),
            "L=8, D=256 (appendix B.1.2; the paper's 30,000 stage-2 steps on 8 GPUs cut to 3,000 and its 40 "
            "stage-1 epochs to 200 steps): measured here, 200 stage-1 steps took 1,048 s (5.2 s a step at batch "
            "16) and the four table-3 rows 71-216 s each at 2,000 stage-2 steps, 27.5 min per training seed on "
            "one core with two seeds sharing 2 cores; a table-3 evaluation cell of 30 episodes 13-17 s"),
    }


BEHAVIOR_PRESETS: dict[str, BehaviorPreset] = {}
"""``"small"`` (L=2, D=64, today's CPU runs) and ``"paper"`` (L=8, D=256, appendix B.1.2); filled below."""


def behavior_preset(name: str, **stage2_overrides: Any) -> tuple[Any, BehaviorVLAConfig]:
    """``(Stage1Config, BehaviorVLAConfig)`` of a named size (:data:`BEHAVIOR_PRESETS`), the second with overrides.

    Example:
        >>> s1, cfg = behavior_preset("paper", use_pbd=False)
        >>> (s1.vbe.n_layers, s1.vbe.d_model, cfg.preset, cfg.use_pbd)
        (8, 256, 'paper', False)
    """
    if name not in BEHAVIOR_PRESETS:
        raise BehaviorVLAConfigError("preset", name, f"must be one of {sorted(BEHAVIOR_PRESETS)}")
    p = BEHAVIOR_PRESETS[name]
    from dataclasses import replace

    return p.stage1, replace(p.stage2, **stage2_overrides)


# -- the prototype bank ---------------------------------------------------------------------------


@torch.no_grad()
def build_prototype_bank(stage1: Stage1Result, data: BehaviorSequences, embed: Any,
                         config: PrototypeConfig | None = None) -> PrototypeBank:
    """One row per demonstration (BehaviorVLA sec. 3.2.2): key ``q(O_0, L)``, ``z_proto``, task.

    ``z_proto`` is the mean behavior token over the demo's offset-0 frame-skipped sequence,
    normalised as the VBE was trained (:meth:`~vlapro_envs.policies.stage1.Stage1Result.stats_for`).
    """
    model = stage1.model.eval()
    keys, protos = [], []
    for i in range(len(data)):
        seq = data.sequence(i, 0, stats=stage1.stats_for(data.task_names[i]))
        vis = torch.from_numpy(vision_inputs(model.config.vbe, seq))[None]
        out = model.vbe(vis, torch.from_numpy(seq["prev_actions"])[None])
        protos.append(out.z_proto[0])
        obs0 = torch.from_numpy(stage1.pooled.norm_obs(data.obs[i][0]))[None]
        keys.append(model.query(obs0, embed([data.instructions[i]]))[0])
    bank = PrototypeBank(config or PrototypeConfig())
    bank.add(torch.stack(keys), torch.stack(protos), list(data.task_names))
    return bank


def with_memory(model: "BehaviorVLA", episodes: Sequence[Any], embed: Any, *, replace: bool = False) -> "BehaviorVLA":
    """A copy of ``model`` whose prototype bank also holds one row per demonstration in ``episodes``.

    The rows are built as the training rows are (:func:`build_prototype_bank`, BehaviorVLA
    sec. 3.2.2: the frozen stage-1 VBE's mean behavior token and the query key of ``(O_0, L)``);
    nothing is trained. This is the paper's "online manifold expansion" (sec. 6, future work) in
    its simplest form: demonstrations of a task the model was not trained on enter the memory that
    eq. 6 retrieves from. ``model`` itself is not changed (the copy shares its weights and gets a
    new bank); the episodes' observations must be what the VBE reads (with frames for a pixel VBE).
    ``replace=True`` keeps only the new rows: retrieval can then fuse nothing but these demonstrations'
    prototypes (an oracle of retrieval when they are the evaluated task's own).
    """
    if not isinstance(model, BehaviorVLA):
        raise TypeError(f"model must be a BehaviorVLA, got {type(model).__name__}")
    if not model.config.use_vbe:
        raise BehaviorVLAConfigError("use_vbe", False, "with_memory needs a model with a VBE and a prototype bank")
    if not isinstance(replace, bool):
        raise TypeError(f"replace must be a bool, got {replace!r}")
    episodes = list(episodes)
    if not episodes:
        raise ValueError("with_memory needs at least one demonstration")
    data = BehaviorSequences(episodes, frame_skip=model.stage1.frame_skip,
                             pixels=model.stage1.model.config.vbe.vision == "pixels")
    rows = build_prototype_bank(model.stage1, data, embed)
    bank = PrototypeBank(model.bank.config)
    if not replace:
        bank.add(model.bank.keys, model.bank.prototypes, list(model.bank.tasks))
    bank.add(rows.keys, rows.prototypes, list(rows.tasks))
    out = copy.copy(model)  # shares the modules (weights); only the bank attribute differs
    out.bank = bank
    return out


# -- the model ------------------------------------------------------------------------------------


class FrameContext(nn.Module):
    """Frame-level stand-ins for ``z_proto``/``z_phase`` when the VBE is ablated (table 3, "PBD only").

    ``obs_dim`` is the width of what it reads of an observation (:attr:`BehaviorVLAConfig.context_obs`): the
    normalised state, or the flow's :meth:`~FlowPolicy.frame_features`."""

    def __init__(self, obs_dim: int, instruction_dim: int, hidden: int, d: int) -> None:
        super().__init__()
        self.proto = nn.Sequential(nn.Linear(obs_dim + instruction_dim, hidden), nn.GELU(), nn.Linear(hidden, d))
        self.phase = nn.Sequential(nn.Linear(obs_dim, hidden), nn.GELU(), nn.Linear(hidden, d))

    def forward(self, obs0: torch.Tensor, instruction: torch.Tensor, obs_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.proto(torch.cat([obs0, instruction], -1)), self.phase(obs_t)


class BehaviorVLA(nn.Module):
    """The flow policy with the VBE and/or the PBD (BehaviorVLA eq. 1; table 3's four rows).

    ``stage1`` and ``bank`` are required with ``use_vbe`` (the VBE is frozen: stage 2 trains the
    PBD, the flow policy and, without the VBE, the frame context). ``pooled`` normalises the
    task-independent inputs (the flow's state and the frame context). ``image_shape`` (H, W) fixes
    the frame size of a frame-reading flow (:attr:`BehaviorVLAConfig.flow_obs`); None: a pixel
    VBE's training size, else the training frames' (:func:`train_stage2` sets it).
    """

    def __init__(self, config: BehaviorVLAConfig, *, obs_dim: int, action_dim: int, instruction_dim: int,
                 pooled: NormStats, stage1: Stage1Result | None = None, bank: PrototypeBank | None = None,
                 image_shape: tuple[int, int] | None = None) -> None:
        super().__init__()
        if not isinstance(config, BehaviorVLAConfig):
            raise TypeError(f"config must be a BehaviorVLAConfig, got {type(config).__name__}")
        if config.use_vbe and (stage1 is None or bank is None or not len(bank)):
            raise BehaviorVLAConfigError("use_vbe", True, "needs a trained stage-1 VBE and a non-empty prototype bank")
        self.config = config
        self.obs_dim, self.action_dim, self.instruction_dim = obs_dim, action_dim, instruction_dim
        if config.flow_obs == "pixels" and obs_dim != 39:
            raise BehaviorVLAConfigError("flow_obs", config.flow_obs,
                                         f"keeps the proprioceptive slots {PROPRIO_DIMS} of the 39-dim Meta-World state; "
                                         f"this model's states have obs_dim={obs_dim} (use 'pixels+state')")
        self.pooled = pooled
        self.stage1 = stage1 if config.use_vbe else None
        self.bank = bank if config.use_vbe else None
        if self.bank is not None and (self.bank.config.K, self.bank.config.kappa) != (config.K, config.kappa):
            # one source of truth: the model's K and kappa govern retrieval (and are saved with it)
            self.bank.config = PrototypeConfig(K=min(config.K, len(self.bank)), kappa=config.kappa)
        if self.stage1 is not None:
            need = "pooled" if config.normalization == "pooled" else "task"
            if self.stage1.normalization != need:
                raise BehaviorVLAConfigError(
                    "normalization", config.normalization,
                    f"needs a stage-1 VBE trained with Stage1Config(normalization={need!r}); this one was trained "
                    f"with {self.stage1.normalization!r}")
            self.stage1.model.requires_grad_(False).eval()
            if config.preset is not None:
                want = BEHAVIOR_PRESETS[config.preset].stage1.vbe
                got = self.stage1.model.config.vbe
                if (got.n_layers, got.d_model) != (want.n_layers, want.d_model):
                    raise BehaviorVLAConfigError(
                        "preset", config.preset, f"names L={want.n_layers}, D={want.d_model}, but the stage-1 VBE has "
                        f"L={got.n_layers}, D={got.d_model}; set preset=None for a custom size")
        d = self.stage1.model.config.vbe.d_model if config.use_vbe else config.context_dim
        self.d = d
        flow_cfg = FlowConfig(
            obs_dim=obs_dim, instruction_dim=instruction_dim, action_dim=action_dim, horizon=config.horizon,
            hidden=config.flow_hidden, n_layers=config.flow_layers, proto_dim=d if config.use_vbe else 0,
            use_prior=config.use_pbd, prior_keep=config.prior_keep, guidance=config.guidance,
            euler_steps=config.euler_steps, prior_scale_max=config.prior_scale_max, **self._flow_vision(config))
        width = flow_cfg.frame_feature_dim if config.context_obs == "frame" else obs_dim  # what the context reads
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.context = None if config.use_vbe else FrameContext(width, instruction_dim, config.context_hidden, d)
            self.pbd = (PhaseBehaviorDecoder(PBDConfig(d_model=d, horizon=config.horizon, action_dim=action_dim,
                                                       hidden=config.pbd_hidden), seed=config.seed + 1)
                        if config.use_pbd else None)
            self.flow = FlowPolicy(flow_cfg, seed=config.seed + 2)
        self.readout_head = None
        self.readout_log: list[dict[str, float]] = []  # the pretraining's loss per 25 steps (train_stage2)
        if config.flow_image_pretrain:  # the pretraining's linear head (pretrain_frame_encoder), kept to read positions
            with torch.random.fork_rng(devices=[]):  # its draw depends on the seed alone
                torch.manual_seed(config.seed + 2)
                self.readout_head = nn.Linear(config.flow_image_dim, len(config.flow_image_targets))
            n = len(config.flow_image_targets)
            self.register_buffer("readout_mean", torch.zeros(n))
            self.register_buffer("readout_std", torch.ones(n))
        self.flow.set_normalizer(torch.from_numpy(pooled.obs_mean), torch.from_numpy(pooled.obs_std))
        if image_shape is None and self.flow.reads_pixels and self.stage1 is not None:
            image_shape = self.stage1.image_shape
        if image_shape is not None:
            if not self.flow.reads_pixels:
                raise BehaviorVLAConfigError("flow_obs", config.flow_obs, f"image_shape={image_shape!r} given, but "
                                             f"this flow reads no frames")
            self.flow.set_image_shape(*image_shape)

    @staticmethod
    def _flow_vision(config: BehaviorVLAConfig) -> dict[str, Any]:
        """FlowConfig fields of :attr:`BehaviorVLAConfig.flow_obs` (none for ``"state"``: the flow stays as before)."""
        if config.flow_obs == "state":
            return {}
        return dict(vision="pixels", state_dims=PROPRIO_DIMS if config.flow_obs == "pixels" else None,
                    cnn_width=config.flow_cnn_width, image_dim=config.flow_image_dim,
                    image_encoder=config.flow_image_encoder)

    @property
    def flow_reads_pixels(self) -> bool:
        """True when the flow's ``Phi(O_t, L)`` reads frames (:attr:`BehaviorVLAConfig.flow_obs`)."""
        return self.flow.reads_pixels

    @property
    def has_frame_readout(self) -> bool:
        """True when the model keeps a frame readout (:meth:`read_targets`): trained with ``flow_image_pretrain``."""
        return self.readout_head is not None

    @torch.no_grad()
    def read_targets(self, pixels: Any) -> np.ndarray:
        """The ``config.flow_image_targets`` state slots read from frames (B, H, W, 3) uint8, in state units.

        The pretrained frame encoder and its linear head (:func:`pretrain_frame_encoder`), mapped back
        from the standardised targets it was trained on. It reads what the flow's encoder conveys;
        with ``flow_image_frozen`` that is the encoder the flow acts through.
        """
        if self.readout_head is None:
            raise BehaviorVLAConfigError("flow_image_pretrain", self.config.flow_image_pretrain,
                                         "this model keeps no frame readout: train it with flow_image_pretrain > 0")
        px = np.asarray(pixels)
        frames = _frames(px, px.shape[0] if px.ndim == 4 else -1, self.flow.image_shape)
        out = self.readout_head(self.flow.image_encoder(frames)) * self.readout_std + self.readout_mean
        return out.numpy()

    @property
    def needs_pixels(self) -> bool:
        """True when the VBE or the flow reads frames: :meth:`BehaviorVLAPolicy.act` then needs ``pixels``."""
        return self.prior_reads_pixels or self.flow_reads_pixels

    @property
    def context_reads_frames(self) -> bool:
        """True when the frame context reads frames (:attr:`BehaviorVLAConfig.context_obs` ``"frame"``)."""
        return self.context is not None and self.pbd is not None and self.config.context_obs == "frame"

    @property
    def prior_reads_pixels(self) -> bool:
        """True when the prior (:class:`OnlinePrior`) reads frames: a pixel VBE, or a frame context that reads them."""
        vbe_px = self.stage1 is not None and self.stage1.model.config.vbe.vision == "pixels"
        return vbe_px or self.context_reads_frames

    @property
    def image_shape(self) -> tuple[int, int] | None:
        """(H, W) the frames must have: the frame-reading flow's, else a pixel VBE's; None without either."""
        if self.flow_reads_pixels and self.flow.image_shape is not None:
            return self.flow.image_shape
        if self.stage1 is not None and self.stage1.model.config.vbe.vision == "pixels":
            return self.stage1.image_shape
        return None

    @property
    def size(self) -> dict[str, Any]:
        """Which size produced this model, for result rows: preset name, VBE ``L``/``D``, flow width, steps."""
        v = self.stage1.model.config.vbe if self.stage1 is not None else None
        return {"preset": self.config.preset, "vbe_layers": None if v is None else v.n_layers, "d_model": self.d,
                "flow_hidden": self.config.flow_hidden, "flow_layers": self.config.flow_layers,
                "flow_obs": self.config.flow_obs,
                "stage1_steps": None if self.stage1 is None else self.stage1.model.config.steps,
                "stage2_steps": self.config.steps}

    @property
    def frame_skip(self) -> int:
        return self.stage1.frame_skip if self.stage1 is not None else 4

    @property
    def replan(self) -> int:
        return self.config.replan or min(self.frame_skip, self.config.horizon)

    def vbe_stats(self, task: str | None = None, retrieved_task: str | None = None) -> NormStats:
        """Statistics that normalise one episode's VBE inputs (:attr:`BehaviorVLAConfig.normalization`).

        ``"pooled"``: the pooled training statistics; ``"task"``: appendix B.1.1's statistics of
        ``task`` (the episode's own task) where stage 1 has them, pooled otherwise; ``"retrieved"``
        (ablation): those of ``retrieved_task``, the top-1 prototype's task. Only the last reads
        retrieval.
        """
        if self.stage1 is None:
            raise BehaviorVLAConfigError("use_vbe", False, "a model without the VBE normalises nothing for it")
        mode = self.config.normalization
        if mode == "retrieved":
            return self.stage1.stats.get(retrieved_task, self.stage1.pooled)
        return self.stage1.stats_for(task)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Stage 2's parameters: those of the frame context, the PBD and the flow that require grad
        (a frozen frame encoder does not: :func:`train_stage2`)."""
        mods = [m for m in (self.context, self.pbd, self.flow) if m is not None]
        return [p for m in mods for p in m.parameters() if p.requires_grad]

    def prior(self, z_proto: torch.Tensor | None, z_phase: torch.Tensor | None) -> GaussianPrior | None:
        """BehaviorVLA eq. 8-10 (None without the PBD)."""
        return None if self.pbd is None else self.pbd(z_proto, z_phase)

    def retrieve(self, obs0_pooled: torch.Tensor, instruction: torch.Tensor, K: int | None = None,
                 exclude: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Eq. 6 for a batch: (z_hat_proto (B, D), row indices (B, K), weights (B, K)).

        ``exclude`` drops bank rows per query, for stage-2 training: a (B,) tensor of one row index each
        (leave-one-out) or a (B, N) bool mask, True where a row is left out (leave-task-out). ``K`` is then
        capped by the fewest rows a query keeps.
        """
        bank = self.bank
        q = self.stage1.model.query(obs0_pooled, instruction)
        if exclude is None:
            K = min(K or self.config.K, len(bank))
            pooled, idx, w, _ = prototype_pooling(q, bank.keys, bank.prototypes, K, float(self.config.kappa))
            return pooled, idx, w
        if exclude.dtype != torch.bool:
            exclude = torch.nn.functional.one_hot(exclude.long(), len(bank)).bool()
        if exclude.shape != (len(q), len(bank)):
            raise ValueError(f"exclude must be (B,) row indices or a (B, {len(bank)}) bool mask for B={len(q)} "
                             f"queries, got shape {tuple(exclude.shape)}")
        kept = (~exclude).sum(1)
        if bool((kept == 0).any()):
            raise ValueError(f"exclude leaves query {int(torch.nonzero(kept == 0)[0])} no bank row to retrieve")
        K = min(K or self.config.K, int(kept.min()))
        outs = []
        all_rows = torch.arange(len(bank))
        for b in range(len(q)):
            rows = all_rows[~exclude[b]]
            p, i, w, _ = prototype_pooling(q[b:b + 1], bank.keys[rows], bank.prototypes[rows], K, float(self.config.kappa))
            outs.append((p[0], rows[i[0]], w[0]))
        return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs]), torch.stack([o[2] for o in outs])


# -- stage 2 ----------------------------------------------------------------------------------------


@torch.no_grad()
def leave_task_out_prototypes(model: BehaviorVLA, obs0_pooled: torch.Tensor, instruction: torch.Tensor,
                              tasks: Sequence[str]) -> torch.Tensor:
    """Eq. 6 for each episode with every bank row of its own task left out: (B, D) ``z_hat_proto``.

    What retrieval gives a task the bank does not hold, for the training rows of
    :attr:`BehaviorVLAConfig.proto_task_out` (ours, not the paper's).
    """
    own = torch.tensor([[t == r for r in model.bank.tasks] for t in tasks], dtype=torch.bool)
    if bool(own.all(1).any()):
        raise BehaviorVLAConfigError("proto_task_out", model.config.proto_task_out,
                                     "needs a bank with rows of more than one task: leaving out an episode's own "
                                     "task leaves it nothing to retrieve")
    return model.retrieve(obs0_pooled, instruction, exclude=own)[0]


@torch.no_grad()
def stage2_features(model: BehaviorVLA, data: BehaviorSequences, embed: Any) -> dict[str, torch.Tensor]:
    """One training row per step ``t`` of every demo: state, instruction, chunk ``a[t:t+H]`` (+ mask), and
    with the VBE the frozen features: leave-one-out ``z_hat_proto`` of the episode and ``z_phase`` at
    ``t`` (the token at ``t`` of the frame-skipped sequence with offset ``t mod k``). With a
    frame-reading flow also ``step`` (the row's ``t``) and ``pixels``, the episodes' own uint8 frame
    arrays (T+1, H, W, 3) (not copied; :func:`stage2_loss` gathers each batch's frames from them); with a frame
    context that reads frames (:attr:`BehaviorVLAConfig.context_obs`) also ``obs0_state``, each episode's raw
    first state."""
    H = model.config.horizon
    if model.flow_reads_pixels:
        _check_frame_data(model, data)
    obs, instr_ids, eps, steps, chunks, cmask, z_phase = [], [], [], [], [], [], []
    texts = sorted(set(data.instructions))
    tid = {t: i for i, t in enumerate(texts)}
    instr_table = embed(texts).float()
    obs0 = torch.from_numpy(data.pooled.norm_obs(np.stack([o[0] for o in data.obs])))
    z_proto = None
    z_other = None
    if model.config.use_vbe:
        instr0 = instr_table[[tid[t] for t in data.instructions]]
        z_proto, _, _ = model.retrieve(obs0, instr0, exclude=torch.arange(len(data)))
        if model.config.proto_task_out:
            z_other = leave_task_out_prototypes(model, obs0, instr0, data.task_names)
    vbe = model.stage1.model.vbe if model.config.use_vbe else None
    for i in range(len(data)):
        act = data.actions[i]
        T = len(act)
        pad = np.concatenate([act, np.repeat(act[-1:], H, 0)])
        t = np.arange(T)
        chunks.append(np.stack([pad[s:s + H] for s in t]))
        cmask.append((t[:, None] + np.arange(H)[None]) < T)
        obs.append(data.obs[i][:T])
        instr_ids.append(np.full(T, tid[data.instructions[i]]))
        eps.append(np.full(T, i))
        steps.append(t)
        if vbe is not None:
            zp = np.zeros((T, model.d), np.float32)
            st = model.stage1.stats_for(data.task_names[i])  # the demo's task, as the VBE was trained
            for o in range(min(data.frame_skip, T)):
                seq = data.sequence(i, o, stats=st)
                vis = torch.from_numpy(vision_inputs(model.stage1.model.config.vbe, seq))[None]
                out = vbe(vis, torch.from_numpy(seq["prev_actions"])[None])
                zp[seq["frames"]] = out.tokens[0].numpy()
            z_phase.append(zp)
    feats = {
        "obs": torch.from_numpy(np.concatenate(obs).astype(np.float32)),
        "instruction_ids": torch.from_numpy(np.concatenate(instr_ids)),
        "episode": torch.from_numpy(np.concatenate(eps)),
        "chunks": torch.from_numpy(np.concatenate(chunks).astype(np.float32)),
        "chunk_mask": torch.from_numpy(np.concatenate(cmask)),
        "instructions": instr_table,
        "obs0": obs0,
    }
    if vbe is not None:
        feats["z_phase"] = torch.from_numpy(np.concatenate(z_phase))
        feats["z_proto"] = z_proto
    if z_other is not None:
        feats["z_proto_task_out"] = z_other
    if model.flow_reads_pixels:
        feats["step"] = torch.from_numpy(np.concatenate(steps))
        feats["pixels"] = [torch.from_numpy(np.ascontiguousarray(px)) for px in data.pixels]
    if model.context_reads_frames:  # the frame context reads O_0 as the flow reads O_t: raw state and frame
        feats["obs0_state"] = torch.from_numpy(np.stack([o[0] for o in data.obs]).astype(np.float32))
    return feats


def _check_frame_data(model: BehaviorVLA, data: BehaviorSequences) -> None:
    """A frame-reading flow trains on demos with frames of its own size."""
    if not data.has_pixels:
        raise BehaviorVLAConfigError("flow_obs", model.config.flow_obs,
                                     "reads frames: train on BehaviorSequences(..., pixels=True) of demos recorded with "
                                     "pixels (obs_mode='state+pixels', `vlapro demos --pixels`)")
    want = model.flow.image_shape
    if want is not None and tuple(data.image_shape) != tuple(want):
        raise FrameShapeError("the training frames", ("T+1", *want, 3), ("T+1", *data.image_shape, 3),
                              f"this model's flow reads {want[0]}x{want[1]} frames")


def _frames(pixels: Any, B: int, want: tuple[int, int] | None, name: str = "pixels") -> torch.Tensor:
    """Env frames (B, H, W, 3) uint8 -> (B, 3, H, W) uint8 tensor for the flow, checked against ``want``."""
    px = np.asarray(pixels)
    exp = (B, *(want if want is not None else ("H", "W")), 3)
    if px.ndim != 4 or px.shape[0] != B or px.shape[-1] != 3 or (want is not None and tuple(px.shape[1:3]) != tuple(want)):
        hint = "" if want is None else f"render the env at height={want[0]}, width={want[1]}"
        raise FrameShapeError(name, exp, tuple(px.shape), hint)
    if px.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 frames {exp}, got {px.dtype}")
    return torch.from_numpy(np.ascontiguousarray(px.transpose(0, 3, 1, 2)))


def stage2_loss(model: BehaviorVLA, feats: Mapping[str, torch.Tensor], idx: torch.Tensor,
                gen: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """BehaviorVLA eq. 17: ``L_flow (eq. 19) + lambda_prior * L_prior (eq. 20)`` on rows ``idx``.

    With ``config.detach_prior`` the flow reads ``mu_prior`` detached, so ``L_flow`` trains the flow
    (and its ``Proj``) but not the PBD, which then learns from ``L_prior`` alone. A frame-reading
    flow (``flow_obs``) reads each row's frame at ``O_t``, and a frame context that reads frames
    (``context_obs="frame"``) reads the flow's features of ``O_0`` and ``O_t``. In training, with
    ``config.proto_task_out`` = q > 0, each row reads its episode's leave-task-out prototype with probability q.
    """
    obs = feats["obs"][idx]
    ep = feats["episode"][idx]
    instr = feats["instructions"][feats["instruction_ids"][idx]]
    chunk, mask = feats["chunks"][idx], feats["chunk_mask"][idx]
    shift = model.config.flow_image_shift if model.training else 0
    pixels = None
    if model.flow_reads_pixels:
        pixels = _frame_batch(feats, idx)  # (B, 3, H, W), uint8
        if shift:  # no draw at 0: earlier builds keep their stream
            pixels = random_shift(pixels, shift, gen)
    z_proto = z_phase = image_t = None
    if model.config.use_vbe:
        z_proto, z_phase = feats["z_proto"][ep], feats["z_phase"][idx]
        q = model.config.proto_task_out
        if q and model.training:  # no draw at 0: earlier builds keep their stream
            other = torch.rand(len(idx), generator=gen) < q
            z_proto = torch.where(other[:, None], feats["z_proto_task_out"][ep], z_proto)
    elif model.context_reads_frames:
        first = _frame_batch(feats, idx, first=True)
        if shift:
            first = random_shift(first, shift, gen)
        image_t = model.flow.image_features(pixels)  # encoded once: the context and Phi read the same frame
        z_proto, z_phase = model.context(model.flow.frame_features(feats["obs0_state"][ep], first), instr,
                                         model.flow.frame_features(obs, image_features=image_t))
        pixels = None
    elif model.context is not None and model.pbd is not None:
        obs_n = (obs - model.flow.obs_mean) / model.flow.obs_std
        z_proto, z_phase = model.context(feats["obs0"][ep], instr, obs_n)
    prior = model.prior(z_proto, z_phase)
    mu = None if prior is None else (prior.mean.detach() if model.config.detach_prior else prior.mean)
    flow = model.flow.loss(chunk, obs, instr, z_proto=z_proto if model.config.use_vbe else None,
                           prior_mean=mu, action_mask=mask, generator=gen, pixels=pixels, image_features=image_t)
    out = {"flow": flow}
    total = flow
    if prior is not None:
        nll = prior_nll(prior, chunk, mask)
        out["prior_nll"] = nll
        total = total + model.config.lambda_prior * nll
    out["loss"] = total
    return out


def _frame_batch(feats: Mapping[str, Any], idx: torch.Tensor, first: bool = False) -> torch.Tensor:
    """The (B, 3, H, W) uint8 frames at ``O_t`` (``first``: at ``O_0``) of training rows ``idx``
    (:func:`stage2_features`)."""
    frames, ep = feats["pixels"], feats["episode"][idx].tolist()
    t = [0] * len(ep) if first else feats["step"][idx].tolist()
    return torch.stack([frames[e][s] for e, s in zip(ep, t)]).permute(0, 3, 1, 2)


def pretrain_frame_encoder(model: BehaviorVLA, feats: Mapping[str, Any],
                           extra: tuple[Any, Any] | None = None) -> list[float]:
    """Pretrain the flow's frame encoder (ours, ``config.flow_image_pretrain`` steps; not in the paper).

    The encoder plus a linear head regresses the demo states' ``config.flow_image_targets`` slots,
    standardised over the training rows, from each row's frame
    (:func:`~vlapro_envs.policies.vision.fit_readout`: Adam at 1e-3, batch 128, the config's
    seed, DrQ's shift if ``flow_image_shift``). The flow does not read the head; the model keeps it
    and the targets' statistics for :meth:`BehaviorVLA.read_targets`. ``extra``: more labelled
    frames for the pretraining alone, ``(frames (N, H, W, 3) uint8, states (N, obs_dim))``, sampled
    with the demos' rows (in the demos the hand is at the object most of the time, so a readout
    can follow the hand; frames where the two are apart break that shortcut). It stands in for a pretrained
    vision backbone (pi0.5's SigLIP), which cannot be downloaded here. Returns the loss per step.
    """
    cfg = model.config
    obs = feats["obs"]
    bad = [i for i in cfg.flow_image_targets if i >= obs.shape[1]]
    if bad:
        raise BehaviorVLAConfigError("flow_image_targets", cfg.flow_image_targets,
                                     f"indices {bad} are outside the {obs.shape[1]}-dim state")
    y = obs[:, list(cfg.flow_image_targets)]
    n_demo = len(y)
    more = None
    if extra is not None:
        frames, states = extra
        states = torch.as_tensor(np.asarray(states), dtype=y.dtype)
        if states.ndim != 2 or states.shape[1] != obs.shape[1] or len(states) != len(frames):
            raise ValueError(f"extra pretraining frames: states must be (N, {obs.shape[1]}) for N = {len(frames)} "
                             f"frames, got {tuple(states.shape)}")
        more = _frames(frames, len(frames), model.flow.image_shape, "extra pretraining frames")
        y = torch.cat([y, states[:, list(cfg.flow_image_targets)]])
    mean, std = y.mean(0), y.std(0).clamp_min(1e-6)
    model.readout_mean.copy_(mean)
    model.readout_std.copy_(std)
    y = (y - mean) / std
    enc, head = model.flow.image_encoder, model.readout_head  # the head is drawn from the seed alone (BehaviorVLA)
    gen = torch.Generator().manual_seed(cfg.seed)

    def sample(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if more is None:
            px = _frame_batch(feats, idx)
        else:  # demo rows first, then the extra frames, in the batch's own order
            px = torch.empty((len(idx), *more.shape[1:]), dtype=more.dtype)
            demo = idx < n_demo
            if demo.any():
                px[demo] = _frame_batch(feats, idx[demo])
            if (~demo).any():
                px[~demo] = more[idx[~demo] - n_demo]
        if cfg.flow_image_shift:
            px = random_shift(px, cfg.flow_image_shift, gen)
        return px, y[idx]

    losses = fit_readout(nn.Sequential(enc, head), sample, len(y), cfg.flow_image_pretrain, seed=cfg.seed)
    head.requires_grad_(False)
    return losses


FRAME_ENCODER_FORMAT = "behaviorvla-frame-encoder/1"
FRAME_ENCODER_RECIPE = ("seed", "flow_obs", "flow_image_encoder", "flow_cnn_width", "flow_image_dim",
                        "flow_image_targets", "flow_image_pretrain", "flow_image_shift")
"""The :class:`BehaviorVLAConfig` fields that fix what :func:`pretrain_frame_encoder` produces from given frames."""


@dataclass
class PretrainedFrameEncoder:
    """A flow frame encoder and its readout after :func:`pretrain_frame_encoder`, to share between models (ours).

    :func:`train_stage2` ``(frame_encoder=...)`` copies it into a model in place of that model's own
    pretraining, so several rows of a table (with and without the VBE or the PBD) read frames through
    one and the same encoder, and it is pretrained once. ``recipe``: the :data:`FRAME_ENCODER_RECIPE`
    fields of the config it was pretrained under (a model must match them); ``image_shape`` (H, W);
    ``tensors``: ``encoder.*`` (the flow's ``image_encoder``), ``head.*``, ``mean``, ``std`` (the
    readout, :meth:`BehaviorVLA.read_targets`); ``readout_log``: the pretraining's loss per 25 steps;
    ``extra_frames``: how many frames besides the demos' the pretraining pooled.
    """

    recipe: dict[str, Any]
    image_shape: tuple[int, int]
    tensors: dict[str, torch.Tensor]
    readout_log: list[dict[str, float]]
    extra_frames: int = 0

    @staticmethod
    def recipe_of(config: BehaviorVLAConfig) -> dict[str, Any]:
        d = config.to_dict()
        return {k: list(d[k]) if isinstance(d[k], tuple) else d[k] for k in FRAME_ENCODER_RECIPE}

    @classmethod
    def from_model(cls, model: BehaviorVLA, extra_frames: int = 0) -> "PretrainedFrameEncoder":
        """The pretrained encoder and readout of ``model`` (one with :attr:`BehaviorVLA.has_frame_readout`)."""
        if not model.has_frame_readout or not model.readout_log:
            raise BehaviorVLAConfigError("flow_image_pretrain", model.config.flow_image_pretrain,
                                         "this model holds no pretrained frame encoder: pretrain one first "
                                         "(pretrain_frame_encoder / train_stage2 with flow_image_pretrain > 0)")
        t = {f"encoder.{k}": v.detach().clone() for k, v in model.flow.image_encoder.state_dict().items()}
        t.update({f"head.{k}": v.detach().clone() for k, v in model.readout_head.state_dict().items()})
        t.update(mean=model.readout_mean.detach().clone(), std=model.readout_std.detach().clone())
        return cls(cls.recipe_of(model.config), tuple(model.flow.image_shape), t, list(model.readout_log),
                   int(extra_frames))

    def load_into(self, model: BehaviorVLA) -> None:
        """Copy the encoder and readout into ``model``; :class:`BehaviorVLAConfigError` if it was pretrained otherwise."""
        want = self.recipe_of(model.config)
        diff = {k: (self.recipe[k], want[k]) for k in FRAME_ENCODER_RECIPE if self.recipe.get(k) != want[k]}
        if diff:
            raise BehaviorVLAConfigError("frame_encoder", sorted(diff), "this shared frame encoder was pretrained "
                                         "under other settings (shared, model): " + ", ".join(
                                             f"{k} {a!r} vs {b!r}" for k, (a, b) in diff.items()))
        if tuple(model.flow.image_shape) != tuple(self.image_shape):
            raise BehaviorVLAConfigError("frame_encoder", tuple(self.image_shape),
                                         f"was pretrained on {self.image_shape} frames; the model reads "
                                         f"{tuple(model.flow.image_shape)}")
        model.flow.image_encoder.load_state_dict(self.encoder_state(), strict=True)
        model.readout_head.load_state_dict(self._part("head."), strict=True)
        model.readout_head.requires_grad_(False)
        model.readout_mean.copy_(self.tensors["mean"])
        model.readout_std.copy_(self.tensors["std"])
        model.readout_log = list(self.readout_log)


    def _part(self, prefix: str) -> dict[str, torch.Tensor]:
        return {k[len(prefix):]: v for k, v in self.tensors.items() if k.startswith(prefix)}

    def encoder_state(self) -> dict[str, torch.Tensor]:
        """The frame encoder's state dict (no readout): for the flow's ``image_encoder``, or for a pixel
        VBE's vision stream of the same kind and widths (:func:`~vlapro_envs.policies.stage1.train_stage1`
        ``vision_init``)."""
        return self._part("encoder.")

    @functools.cached_property
    def _readout(self) -> nn.Module:
        """The encoder and its linear head, rebuilt once from the recipe and the tensors."""
        from .vision import make_image_encoder

        r = self.recipe
        encoder = make_image_encoder(r["flow_image_encoder"], 3, r["flow_image_dim"], r["flow_cnn_width"])
        encoder.load_state_dict(self.encoder_state(), strict=True)
        head = nn.Linear(r["flow_image_dim"], len(r["flow_image_targets"]))
        head.load_state_dict(self._part("head."), strict=True)
        return nn.Sequential(encoder, head).eval()

    @torch.no_grad()
    def read_targets(self, pixels: Any) -> np.ndarray:
        """The recipe's ``flow_image_targets`` state slots read from frames (B, H, W, 3) uint8, in state units.

        What :meth:`BehaviorVLA.read_targets` gives on a model this encoder was copied into, without
        building one."""
        px = np.asarray(pixels)
        frames = _frames(px, px.shape[0] if px.ndim == 4 else -1, self.image_shape)
        return (self._readout(frames) * self.tensors["std"] + self.tensors["mean"]).numpy()


def save_frame_encoder(encoder: PretrainedFrameEncoder, path: str | Path) -> Path:
    """Write a :class:`PretrainedFrameEncoder` to directory ``path`` atomically (safetensors + JSON)."""
    from vlapro_envs.checkpoint import save_checkpoint

    meta = {"recipe": encoder.recipe, "image_shape": list(encoder.image_shape), "readout_log": encoder.readout_log,
            "extra_frames": encoder.extra_frames}
    return save_checkpoint(path, format=FRAME_ENCODER_FORMAT, meta=meta, tensors=encoder.tensors,
                           meta_file="frame_encoder.json", weights_file="frame_encoder.safetensors")


def load_frame_encoder(path: str | Path) -> PretrainedFrameEncoder:
    """Read a :func:`save_frame_encoder` directory back."""
    from vlapro_envs.checkpoint import load_checkpoint

    meta, tensors = load_checkpoint(path, format=FRAME_ENCODER_FORMAT, meta_file="frame_encoder.json",
                                    weights_file="frame_encoder.safetensors",
                                    error=lambda msg: BehaviorVLAConfigError("frame_encoder", str(path), msg))
    return PretrainedFrameEncoder(meta["recipe"], tuple(meta["image_shape"]), dict(tensors), meta["readout_log"],
                                  int(meta.get("extra_frames", 0)))


def _pretrain_logged(model: BehaviorVLA, feats: Mapping[str, Any], extra: tuple[Any, Any] | None) -> None:
    """:func:`pretrain_frame_encoder`, its loss kept every 25 steps (and the last) in ``model.readout_log``."""
    losses = pretrain_frame_encoder(model, feats, extra)
    model.readout_log = [{"step": i, "readout": v} for i, v in enumerate(losses) if i % 25 == 0 or i == len(losses) - 1]


def _fix_frame_shape(model: BehaviorVLA, data: BehaviorSequences) -> None:
    """Check a frame-reading flow's demos and fix its frame size to theirs (where not fixed already)."""
    if model.flow_reads_pixels:
        _check_frame_data(model, data)
        if model.flow.image_shape is None:
            model.flow.set_image_shape(*data.image_shape)


def pretrain_shared_frame_encoder(model: BehaviorVLA, data: BehaviorSequences, embed: Any, *,
                                  pretrain_frames: tuple[Any, Any] | None = None) -> PretrainedFrameEncoder:
    """Pretrain ``model``'s frame encoder alone (:func:`pretrain_frame_encoder`), to share (ours).

    ``model``: a frame-reading configuration with ``flow_image_pretrain`` > 0; its flow is left
    untrained, so only the returned :class:`PretrainedFrameEncoder` is meant to be kept. Built as the
    table's plain ``flow`` row (no VBE, no PBD), it is exactly that row's own pretraining, so the
    ``flow`` row trained on a copy equals the one that pretrained itself.
    """
    cfg = model.config
    if not (model.flow_reads_pixels and cfg.flow_image_pretrain):
        raise BehaviorVLAConfigError("flow_image_pretrain", cfg.flow_image_pretrain,
                                     "a shared frame encoder needs a frame-reading flow (flow_obs='pixels' or "
                                     "'pixels+state') with flow_image_pretrain > 0")
    _fix_frame_shape(model, data)
    _pretrain_logged(model, stage2_features(model, data, embed), pretrain_frames)
    return PretrainedFrameEncoder.from_model(model, 0 if pretrain_frames is None else len(pretrain_frames[0]))


def train_stage2(model: BehaviorVLA, data: BehaviorSequences, embed: Any, *,
                 pretrain_frames: tuple[Any, Any] | None = None,
                 frame_encoder: PretrainedFrameEncoder | None = None) -> list[dict[str, float]]:
    """Train the flow policy and the PBD (and the frame context) by eq. 17; returns the loss log.

    AdamW at a constant rate (appendix B.2.2), gradient clip, a progress bar; deterministic for a
    given ``config.seed``. A frame-reading flow's frame size is fixed here to the demos' (where not
    fixed already). ``pretrain_frames``: extra labelled frames for the frame encoder's pretraining
    (:func:`pretrain_frame_encoder`'s ``extra``; only with ``flow_image_pretrain``).
    ``frame_encoder``: a :class:`PretrainedFrameEncoder` pretrained under this config's
    :data:`FRAME_ENCODER_RECIPE`, copied in place of the pretraining (``pretrain_frames`` then unused).
    """
    from tqdm.auto import tqdm

    cfg = model.config
    _fix_frame_shape(model, data)
    pretrains = model.flow_reads_pixels and cfg.flow_image_pretrain
    if pretrain_frames is not None and not pretrains:
        raise BehaviorVLAConfigError("flow_image_pretrain", cfg.flow_image_pretrain,
                                     "pretrain_frames were given, but this model pretrains no frame encoder")
    if frame_encoder is not None and not pretrains:
        raise BehaviorVLAConfigError("flow_image_pretrain", cfg.flow_image_pretrain,
                                     "a shared frame_encoder was given, but this model pretrains no frame encoder")
    if frame_encoder is not None and pretrain_frames is not None:
        raise ValueError("give frame_encoder (a pretrained encoder to copy) or pretrain_frames (frames to pretrain "
                         "on), not both")
    if frame_encoder is not None:
        frame_encoder.load_into(model)  # checked before the features are built: a mismatch costs nothing
    feats = stage2_features(model, data, embed)
    if pretrains:
        if frame_encoder is None:
            _pretrain_logged(model, feats, pretrain_frames)
        if cfg.flow_image_frozen:
            model.flow.image_encoder.requires_grad_(False)
    n = len(feats["obs"])
    gen = torch.Generator().manual_seed(cfg.seed)
    params = model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    log: list[dict[str, float]] = []
    model.train()
    if model.stage1 is not None:
        model.stage1.model.eval()
    bar = tqdm(range(cfg.steps), desc=f"stage 2 ({cfg.name})", disable=not cfg.progress)
    for step in bar:
        idx = torch.randint(0, n, (min(cfg.batch_size, n),), generator=gen)
        losses = stage2_loss(model, feats, idx, gen)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        if step % 25 == 0 or step == cfg.steps - 1:
            row = {"step": step, **{k: float(v.detach()) for k, v in losses.items()}}
            log.append(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}")
    model.eval()
    model.log = log
    return log


# -- run time -----------------------------------------------------------------------------------------


class OnlinePrior:
    """Episode-level retrieval and the per-step phase prior for ``B`` envs (BehaviorVLA eq. 6, 7, 8-10).

    ``begin(obs0, instructions, tasks)`` at reset; ``observe(obs, a_prev)`` at each phase step (every
    ``model.replan`` env steps) returns ``(z_phase, prior)``; ``prior`` is None without the PBD,
    ``z_phase`` is None without the VBE and the PBD. Attributes after ``begin``: ``z_proto``
    (B, D) or None, ``retrieved`` (per env, the bank rows' tasks, best first), ``weights`` (B, K),
    ``normalized_by`` (per env, whose statistics normalise the VBE's inputs: ``"pooled"`` or a
    task name).
    ``phase_engine`` picks how eq. 7 is computed (:data:`vlapro_envs.policies.vbe.PHASE_ENGINES`; default
    ``"fused"``, exact; ``"native-int8"`` is the fast one, see :mod:`vlapro_envs.policies.phase_kernel`).
    """

    def __init__(self, model: BehaviorVLA, embed: Any, *, K: int | None = None, phase_engine: str = "fused") -> None:
        from .vbe import PHASE_ENGINES

        if not isinstance(model, BehaviorVLA):
            raise TypeError(f"model must be a BehaviorVLA, got {type(model).__name__}")
        if phase_engine not in PHASE_ENGINES:
            raise ValueError(f"phase_engine must be one of {PHASE_ENGINES}, got {phase_engine!r}")
        if phase_engine.startswith("native") and model.config.use_vbe:
            from .phase_kernel import load_extension

            load_extension()  # build (or load) it now: a missing compiler fails here, not mid-episode
        self.phase_engine = phase_engine
        if K is not None and (isinstance(K, bool) or not isinstance(K, int) or K < 1):
            raise BehaviorVLAConfigError("K", K, "must be an int >= 1")
        if K is not None and model.bank is not None and K > len(model.bank):
            raise BehaviorVLAConfigError("K", K, f"the bank holds {len(model.bank)} prototypes")
        self.model = model.eval()
        self.embed = embed
        self.K = K
        self.instruction: torch.Tensor | None = None
        self.z_proto: torch.Tensor | None = None
        self.retrieved: list[list[str]] = []
        self.weights: torch.Tensor | None = None
        self._state = None
        self._stats: list[NormStats] = []
        self.normalized_by: list[str] = []
        self._ctx_proto: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        return 0 if self.instruction is None else int(self.instruction.shape[0])

    @torch.no_grad()
    def begin(self, obs0: Any, instructions: Sequence[str], tasks: Sequence[str | None] | None = None,
              pixels: Any = None) -> None:
        """Eq. 6 once per episode: retrieve ``z_hat_proto`` from ``(O_0, L)``; reset the phase state.

        ``tasks`` (one per env, ``None`` where unknown) are read only with
        ``normalization="task"``, to pick the episode's own statistics (appendix B.1.1). ``pixels``
        (B, H, W, 3) uint8, the first frames: needed (only) by a frame context that reads frames
        (:attr:`BehaviorVLA.context_reads_frames`).
        """
        m = self.model
        obs0 = np.asarray(obs0, dtype=np.float32)
        if obs0.ndim != 2 or obs0.shape[1] != m.obs_dim or len(obs0) != len(instructions):
            raise ValueError(f"begin needs obs0 (B, {m.obs_dim}) and B instructions, got {obs0.shape} and "
                             f"{len(instructions)}")
        tasks = [None] * len(instructions) if tasks is None else list(tasks)
        if len(tasks) != len(instructions) or not all(t is None or isinstance(t, str) for t in tasks):
            raise ValueError(f"tasks must be None or one str (or None) per env, {len(instructions)} of them; got "
                             f"{tasks!r:.200}")
        m_instr = torch.as_tensor(np.asarray(self.embed(list(instructions)), dtype=np.float32))
        if m_instr.shape != (len(instructions), m.instruction_dim):
            raise ValueError(f"the embedder gave instruction embeddings of shape {tuple(m_instr.shape)}; the model "
                             f"needs {(len(instructions), m.instruction_dim)} (pass the embedder it was trained with)")
        self.instruction = m_instr
        obs0_n = torch.from_numpy(m.pooled.norm_obs(obs0))
        self.z_proto, self.weights, self.retrieved = None, None, [[] for _ in instructions]
        if m.config.use_vbe:
            self.z_proto, idx, self.weights = m.retrieve(obs0_n, m_instr, K=self.K)
            self.retrieved = [[m.bank.tasks[j] for j in row] for row in idx.tolist()]
            self._stats = [m.vbe_stats(t, r[0]) for t, r in zip(tasks, self.retrieved)]
            by = {id(st): name for name, st in m.stage1.stats.items()}
            self.normalized_by = ["pooled" if st is m.stage1.pooled else by[id(st)] for st in self._stats]
            self._state = m.stage1.model.vbe.init_state(len(obs0))
        elif m.context_reads_frames:
            feats = m.flow.frame_features(torch.from_numpy(obs0), self._context_frames(pixels, len(obs0)))
            self._ctx_proto = m.context.proto(torch.cat([feats, m_instr], -1))
        elif m.context is not None:
            self._ctx_proto = m.context.proto(torch.cat([obs0_n, m_instr], -1))

    @property
    def needs_pixels(self) -> bool:
        """True when the VBE's vision stream or the frame context reads frames (``observe`` then needs ``pixels``,
        and with the frame context ``begin`` too): :attr:`BehaviorVLA.prior_reads_pixels`."""
        return self.model.prior_reads_pixels

    def _context_frames(self, pixels: Any, B: int) -> torch.Tensor:
        if pixels is None:
            raise ValueError(f"this model's frame context reads frames (context_obs='frame'): pass pixels=(B, H, W, 3) "
                             f"uint8 frames to begin() and observe(), e.g. from an obs_mode='state+pixels' env")
        return _frames(pixels, B, self.model.flow.image_shape)

    @torch.no_grad()
    def observe(self, obs: Any, a_prev: Any | None, pixels: Any = None, *,
                image_features: torch.Tensor | None = None) -> tuple[torch.Tensor | None, GaussianPrior | None]:
        """Eq. 7 (O(1) phase step from ``(O_t, a_{t-1})``, raw units; ``a_prev`` None at the first step)
        then eq. 8-10. Returns ``(z_phase (B, D), prior)``. ``pixels`` (B, H, W, 3) uint8 frames, needed
        (only) when the VBE or the frame context reads pixels (:attr:`needs_pixels`). A frame context that
        reads frames may be given their flow features instead (``image_features`` (B, image_dim), from
        :meth:`FlowPolicy.image_features`), so that a caller that also runs the flow encodes each frame once."""
        m = self.model
        if self.instruction is None:
            raise RuntimeError("call begin(obs0, instructions) before observe()")
        obs = np.asarray(obs, dtype=np.float32)
        B = self.batch
        if obs.shape != (B, m.obs_dim):
            raise ValueError(f"obs must be ({B}, {m.obs_dim}), got {obs.shape}")
        if image_features is not None and not m.context_reads_frames:
            raise ValueError("image_features are read only by a frame context that reads frames "
                             "(context_obs='frame', no VBE); pass pixels to this model")
        z_phase = None
        if m.config.use_vbe:
            o = np.stack([st.norm_obs(obs[b]) for b, st in enumerate(self._stats)])
            if a_prev is None:
                a = np.zeros((B, m.action_dim), np.float32)
            else:
                a_prev = np.asarray(a_prev, dtype=np.float32).reshape(B, m.action_dim)
                a = np.stack([st.norm_act(a_prev[b]) for b, st in enumerate(self._stats)])
            vis = torch.from_numpy(o)
            if self.needs_pixels:
                if pixels is None:
                    raise ValueError("this model's VBE reads pixels: pass observe(obs, a_prev, pixels=(B, H, W, 3) "
                                     "uint8 frames), e.g. from an obs_mode='state+pixels' env")
                px = np.asarray(pixels)
                if px.dtype != np.uint8 or px.ndim != 4 or px.shape[0] != B or px.shape[-1] != 3:
                    raise ValueError(f"pixels must be uint8 ({B}, H, W, 3), got {px.dtype} {px.shape}")
                want = m.stage1.image_shape
                if want is not None and tuple(px.shape[1:3]) != tuple(want):
                    raise FrameShapeError("pixels", (B, *want, 3), px.shape,
                                          f"the VBE was trained on {tuple(want)} frames, these are "
                                          f"{tuple(px.shape[1:3])}; render the env at that size "
                                          f"(height={want[0]}, width={want[1]})")
                vis = torch.from_numpy(np.ascontiguousarray(px.transpose(0, 3, 1, 2)))
            z_phase, self._state = m.stage1.model.vbe.step(self._state, vis, torch.from_numpy(a),
                                                           engine=self.phase_engine)
            prior = m.prior(self.z_proto, z_phase)
        elif m.context_reads_frames:
            o = torch.from_numpy(obs)
            feats = (m.flow.frame_features(o, self._context_frames(pixels, B)) if image_features is None
                     else m.flow.frame_features(o, image_features=image_features))
            z_phase = m.context.phase(feats)
            prior = m.prior(self._ctx_proto, z_phase)
        elif m.context is not None:
            z_phase = m.context.phase(torch.from_numpy(m.pooled.norm_obs(obs)))
            prior = m.prior(self._ctx_proto, z_phase)
        else:
            prior = None
        return z_phase, prior


class BehaviorVLAPolicy:
    """Batched run-time policy: every ``replan`` steps a new chunk from the flow (eq. 12), guided
    by the prior (eq. 11) with strength ``guidance`` (lambda; default the config's).

    ``reset(obs0, instructions)``, then ``act(obs) -> (B, A)`` each env step, clipped to [-1, 1];
    ``act(obs, pixels)`` when the model reads frames (:attr:`BehaviorVLA.needs_pixels`: a pixel VBE
    or a frame-reading flow, :attr:`BehaviorVLAConfig.flow_obs`).
    Each env's flow noise comes from its own generator (seeded in :meth:`reset`). ``phase_engine``
    as in :class:`OnlinePrior`.
    """

    def __init__(self, model: BehaviorVLA, embed: Any, *, guidance: float | None = None, K: int | None = None,
                 phase_engine: str = "fused") -> None:
        self.model = model.eval()
        self.online = OnlinePrior(model, embed, K=K, phase_engine=phase_engine)
        if guidance is not None and (isinstance(guidance, bool) or not isinstance(guidance, (int, float))
                                     or not math.isfinite(guidance) or guidance < 0):
            raise BehaviorVLAConfigError("guidance", guidance, "must be a finite number >= 0")
        self.guidance = model.config.guidance if guidance is None else float(guidance)
        self._t = 0
        self._chunk: np.ndarray | None = None
        self._a_prev: np.ndarray | None = None
        self._gens: list[torch.Generator] = []

    def reset(self, obs0: Any, instructions: Sequence[str], seeds: Sequence[int] | None = None,
              tasks: Sequence[str | None] | None = None, pixels: Any = None) -> None:
        """Start ``B`` episodes; ``seeds`` (one per env, default 0..B-1) seed each env's flow noise,
        so an episode does not depend on which others share its batch; ``tasks`` and ``pixels`` (the first
        frames) as in :meth:`OnlinePrior.begin` (read only with ``normalization="task"``, and by a frame context
        that reads frames)."""
        self.online.begin(obs0, instructions, tasks, pixels=pixels)
        seeds = list(range(len(instructions))) if seeds is None else [int(s) for s in seeds]
        if len(seeds) != len(instructions):
            raise ValueError(f"{len(instructions)} instructions but {len(seeds)} seeds")
        self._gens = [torch.Generator().manual_seed(s) for s in seeds]
        self._t, self._chunk, self._a_prev = 0, None, None

    @torch.no_grad()
    def act(self, obs: Any, pixels: Any = None) -> np.ndarray:
        """Actions (B, A) for states ``obs`` (B, obs_dim); ``pixels`` (B, H, W, 3) uint8 frames when the VBE or
        the flow reads frames (:attr:`BehaviorVLA.needs_pixels`; a wrong size raises :class:`FrameShapeError`)."""
        m = self.model
        if self._t % m.replan == 0:
            frames = None
            if m.flow_reads_pixels and self.online.batch:  # checked before the VBE steps: a bad frame changes nothing
                if pixels is None:
                    raise ValueError(f"this model's flow reads frames (flow_obs={m.config.flow_obs!r}): pass "
                                     f"act(obs, pixels=(B, H, W, 3) uint8 frames), e.g. from an "
                                     f"obs_mode='state+pixels' env")
                frames = _frames(pixels, self.online.batch, m.flow.image_shape)
            image = None
            if m.context_reads_frames and frames is not None:  # the frame context and Phi read one encoding
                image, frames = m.flow.image_features(frames), None
            _, prior = self.online.observe(obs, self._a_prev, pixels, image_features=image)
            o = torch.from_numpy(np.asarray(obs, dtype=np.float32))
            shape = (m.config.horizon, m.action_dim)
            noise = torch.stack([torch.randn(shape, generator=g) for g in self._gens])
            chunk = m.flow.sample(o, self.online.instruction, z_proto=self.online.z_proto,
                                  prior_mean=None if prior is None else prior.mean, guidance=self.guidance,
                                  noise=noise, pixels=frames, image_features=image)
            self._chunk = chunk.numpy()
        a = np.clip(self._chunk[:, self._t % m.replan], -1.0, 1.0).astype(np.float32)
        self._t += 1
        self._a_prev = a
        return a

    @property
    def previous_action(self) -> np.ndarray | None:
        """The ``a_{t-1}`` (B, A), raw units, that the next phase step (eq. 7) reads; None: none yet (zeros in the
        VBE's normalised units, as at an episode's first step).

        :meth:`act` sets it to the action it returns, as the paper's online phase update reads the
        executed action. Setting it feeds the phase state another action until the next :meth:`act`:
        a diagnostic (``benchmarks/behaviorvla_eval.py``'s ``phase_action`` part feeds the scripted
        expert's action at the same state, or None) that tells how much the prior leans on ``a_{t-1}``.
        """
        return self._a_prev

    @previous_action.setter
    def previous_action(self, value: Any) -> None:
        if value is None:
            self._a_prev = None
            return
        a = np.asarray(value, dtype=np.float32)
        want = (self.online.batch, self.model.action_dim)
        if a.shape != want or not np.all(np.isfinite(a)):
            raise ValueError(f"previous_action must be None or finite {want} actions (raw units), got "
                             f"{a.dtype} {a.shape}")
        self._a_prev = a.copy()


# -- checkpoints ------------------------------------------------------------------------------------


def save_behavior_vla(model: BehaviorVLA, path: str | Path) -> Path:
    """Write the model (and its stage-1 VBE and prototype bank) to directory ``path`` atomically.

    The project's one checkpoint format (:func:`vlapro_envs.checkpoint.save_checkpoint`), with
    the frozen stage-1 checkpoint and the prototype bank written inside the same atomic directory.
    """
    from vlapro_envs.checkpoint import save_checkpoint

    # the frozen stage-1 model is not a submodule: its tensors are saved by save_stage1 below
    meta = {"config": model.config.to_dict(), "obs_dim": model.obs_dim,
            "action_dim": model.action_dim, "instruction_dim": model.instruction_dim,
            "pooled": model.pooled.to_dict(), "log": getattr(model, "log", [])}
    if model.readout_log:  # only models with a pretrained frame encoder
        meta["readout_log"] = model.readout_log

    def nested(tmp: Path) -> None:
        if model.stage1 is not None:
            save_stage1(model.stage1, tmp / "stage1")
            model.bank.save(tmp / "prototypes")

    return save_checkpoint(path, format=FORMAT, meta=meta, tensors=model.state_dict(), meta_file="behavior_vla.json",
                           weights_file="model.safetensors", also=nested)


def load_behavior_vla(path: str | Path) -> BehaviorVLA:
    """Read a :func:`save_behavior_vla` directory back (strict)."""
    from vlapro_envs.checkpoint import load_checkpoint

    path = Path(path)
    meta, tensors = load_checkpoint(path, format=FORMAT, meta_file="behavior_vla.json", weights_file="model.safetensors",
                                    error=lambda msg: BehaviorVLAConfigError("checkpoint", str(path), msg))
    conf = dict(meta["config"])
    conf.setdefault("normalization", "retrieved")  # checkpoints from before the field used the retrieved task
    cfg = BehaviorVLAConfig.from_dict(conf)
    stage1 = bank = None
    if cfg.use_vbe:
        stage1 = load_stage1(path / "stage1")
        bank = PrototypeBank.load(path / "prototypes", PrototypeConfig(K=cfg.K, kappa=cfg.kappa))
    model = BehaviorVLA(cfg, obs_dim=meta["obs_dim"], action_dim=meta["action_dim"],
                        instruction_dim=meta["instruction_dim"], pooled=NormStats.from_dict(meta["pooled"]),
                        stage1=stage1, bank=bank)
    readout = {k for k in model.state_dict() if k.split(".")[0] in ("readout_head", "readout_mean", "readout_std")}
    if readout and not readout & set(tensors):  # a pretrained model saved before the readout was kept
        model.readout_head = None
        del model.readout_mean, model.readout_std
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise BehaviorVLAConfigError("weights", str(path), f"do not fit the config: {exc}") from None
    model.log = meta.get("log", [])
    model.readout_log = meta.get("readout_log", [])
    return model.eval()


BEHAVIOR_PRESETS.update(_presets())
