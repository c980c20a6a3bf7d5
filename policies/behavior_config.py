"""BehaviorVLA's stage-2 configuration, the table-3 ablation names and the named model sizes (presets).

:class:`BehaviorVLAConfig` holds the settings of the assembled model and its stage-2 training
(BehaviorVLA appendix B.2; eq. 11, 17, 19 name ``guidance``, ``lambda_prior`` and ``prior_keep``),
validated field by field in ``__post_init__`` and read from JSON by the project's one rule
(:func:`vlapro_envs.config.from_dict`). :data:`ABLATIONS` names table 3's four rows;
:data:`BEHAVIOR_PRESETS` / :func:`behavior_preset` give the ``"small"`` and ``"paper"`` sizes
(stage-1 and stage-2 configs together). The model is :class:`vlapro_envs.policies.behavior_vla.BehaviorVLA`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any, Mapping

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError

from .vision import IMAGE_ENCODERS

__all__ = [
    "BehaviorVLAConfig",
    "BehaviorPreset",
    "BEHAVIOR_PRESETS",
    "behavior_preset",
    "ABLATIONS",
    "VBE_NORMALIZATIONS",
    "FLOW_OBS",
    "CONTEXT_OBS",
    "PROPRIO_DIMS",
]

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
            raise ConfigError("BehaviorVLAConfig.flow_image_targets", t, "must be a non-empty tuple of distinct state "
                                                                  "indices >= 0")
        v = self.flow_image_pretrain
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError("BehaviorVLAConfig.flow_image_pretrain", v, "must be an int >= 0 (steps; 0: no pretraining)")
        if self.flow_image_frozen and not v:
            raise ConfigError("BehaviorVLAConfig.flow_image_frozen", True, "needs flow_image_pretrain > 0: a frozen "
                                                                    "encoder that was never trained reads nothing")
        if v and self.flow_obs == "state":
            raise ConfigError("BehaviorVLAConfig.flow_image_pretrain", v, "pretrains the flow's frame encoder: set "
                                                                   "flow_obs='pixels' or 'pixels+state'")
        if self.flow_obs not in FLOW_OBS:
            raise ConfigError("BehaviorVLAConfig.flow_obs", self.flow_obs, f"must be one of {FLOW_OBS}")
        if self.context_obs not in CONTEXT_OBS:
            raise ConfigError("BehaviorVLAConfig.context_obs", self.context_obs, f"must be one of {CONTEXT_OBS}")
        if self.context_obs == "frame" and self.flow_obs == "state":
            raise ConfigError("BehaviorVLAConfig.context_obs", "frame", "reads frames through the flow's encoder: set "
                                                                 "flow_obs='pixels' or 'pixels+state'")
        if self.flow_image_encoder not in IMAGE_ENCODERS:
            raise ConfigError("BehaviorVLAConfig.flow_image_encoder", self.flow_image_encoder,
                                         f"must be one of {IMAGE_ENCODERS}")
        v = self.flow_image_shift
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError("BehaviorVLAConfig.flow_image_shift", v, "must be an int >= 0 (pixels; 0: no augmentation)")
        if self.preset is not None and self.preset not in ("small", "paper"):
            raise ConfigError("BehaviorVLAConfig.preset", self.preset, "must be None, 'small' or 'paper'")
        v = self.prior_scale_max
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                              or v <= 0):
            raise ConfigError("BehaviorVLAConfig.prior_scale_max", v, "must be None or a finite number > 0")
        if self.normalization not in VBE_NORMALIZATIONS:
            raise ConfigError("BehaviorVLAConfig.normalization", self.normalization, f"must be one of {VBE_NORMALIZATIONS}")
        for name in ("use_vbe", "use_pbd", "progress", "detach_prior", "flow_image_frozen"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"BehaviorVLAConfig.{name}", getattr(self, name), "must be a bool")
        for name in ("horizon", "K", "euler_steps", "flow_hidden", "flow_layers", "pbd_hidden", "context_hidden",
                     "context_dim", "batch_size", "steps", "flow_cnn_width", "flow_image_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"BehaviorVLAConfig.{name}", v, "must be an int >= 1")
        if self.replan is not None and (isinstance(self.replan, bool) or not isinstance(self.replan, int)
                                        or not 1 <= self.replan <= self.horizon):
            raise ConfigError("BehaviorVLAConfig.replan", self.replan, f"must be None or an int in 1..horizon={self.horizon}")
        for name in ("kappa", "lr"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ConfigError(f"BehaviorVLAConfig.{name}", v, "must be a finite number > 0")
        for name in ("lambda_prior", "guidance", "weight_decay", "grad_clip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"BehaviorVLAConfig.{name}", v, "must be a finite number >= 0")
        for name in ("prior_keep", "proto_task_out"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ConfigError(f"BehaviorVLAConfig.{name}", v, "must be a number in [0, 1] (a probability)")
        if self.proto_task_out and not self.use_vbe:
            raise ConfigError("BehaviorVLAConfig.proto_task_out", self.proto_task_out, "draws retrieved prototypes: it needs "
                                                                              "use_vbe=True")

    @property
    def name(self) -> str:
        return {v: k for k, v in ABLATIONS.items()}[(self.use_vbe, self.use_pbd)]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "BehaviorVLAConfig":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`)."""
        return from_dict(cls, d)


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
        raise ConfigError("BehaviorVLAConfig.preset", name, f"must be one of {sorted(BEHAVIOR_PRESETS)}")
    p = BEHAVIOR_PRESETS[name]
    return p.stage1, replace(p.stage2, **stage2_overrides)


BEHAVIOR_PRESETS.update(_presets())
