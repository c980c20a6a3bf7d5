"""BehaviorVLA assembled (eq. 1): the flow policy with the VBE and/or the PBD, its prototype bank and checkpoints.

BehaviorVLA sec. 3 on top of the pieces: :mod:`vlapro_envs.policies.vbe` (eq. 2-5, 7),
:mod:`vlapro_envs.policies.stage1` (eq. 13-16 and the query of eq. 6), :class:`vlapro_envs.memory.PrototypeBank`
(eq. 6), :mod:`vlapro_envs.policies.pbd` (eq. 8-10, 20) and :mod:`vlapro_envs.policies.flow` (eq. 11-12, 18-19).

* :func:`build_prototype_bank`: one row per demonstration, key ``q = MLP(Phi(O_0, L))``,
  prototype ``z_proto`` (mean behavior token of the frame-skipped, task-normalised demo).
* :func:`with_memory`: the same model with demonstrations of other tasks added to its bank.
* :class:`BehaviorVLA` holds the four ablation configurations of the paper's table 3 with one
  code path: ``use_vbe`` (the flow is conditioned on the retrieved ``z_hat_proto``, eq. 12, and
  the prior reads the VBE's ``z_proto``/``z_phase``) and ``use_pbd`` (the Gaussian prior is
  injected, eq. 11). Without the VBE, PBD reads frame-level features instead (:class:`FrameContext`,
  our reading of "removing the VBE": ``z_proto`` from an MLP of ``(O_0, L)`` and ``z_phase`` from
  an MLP of ``O_t``, trained in stage 2; no Mamba, no bank).
* Vision: the VBE reads states, or frames with a pixel VBE (``VBEConfig(vision="pixels")``). The
  retrieval query reads what the VBE reads (:attr:`~vlapro_envs.policies.stage1.Stage1Config.query_input`):
  a state VBE's the first state (privileged: object and goal positions), a pixel VBE's the first frame
  and proprioception, never the object or goal slots (:attr:`BehaviorVLA.retrieval_reads_frames`). The flow's ``Phi(O_t, L)`` is
  :attr:`~vlapro_envs.policies.behavior_config.BehaviorVLAConfig.flow_obs` (states, frames +
  proprioception, or frames + state).

The rest of BehaviorVLA lives beside it: the configuration and presets in
:mod:`~vlapro_envs.policies.behavior_config`, stage 2 (eq. 17) in :mod:`~vlapro_envs.policies.stage2`,
the frame-encoder pretraining in :mod:`~vlapro_envs.policies.frame_encoder`, the online prior
(eq. 6-10 at run time) in :mod:`~vlapro_envs.policies.online_prior` and the batched run-time policy
in :mod:`~vlapro_envs.policies.behavior_policy`.

Checkpoints (:func:`save_behavior_vla` / :func:`load_behavior_vla`): one directory with
``behavior_vla.json`` (configs, statistics, bank rows' tasks, log) and safetensors files
(``model.safetensors``, the bank under ``prototypes/``); the stage-1 checkpoint is stored beside
it in ``stage1/``. No pickle.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from vlapro_envs.errors import ConfigError
from vlapro_envs.memory.prototypes import PrototypeBank, PrototypeConfig, prototype_pooling

from .behavior_config import BEHAVIOR_PRESETS, PROPRIO_DIMS, BehaviorVLAConfig
from .behavior_data import BehaviorSequences, NormStats
from .behavior_frames import frames_to_tensor
from .errors import PolicyInputError
from .flow import FlowConfig, FlowPolicy, FrameShapeError
from .pbd import GaussianPrior, PBDConfig, PhaseBehaviorDecoder
from .stage1 import Stage1Result, first_frames, load_stage1, save_stage1, vision_inputs

__all__ = [
    "BehaviorVLA",
    "FrameContext",
    "build_prototype_bank",
    "with_memory",
    "save_behavior_vla",
    "load_behavior_vla",
]

FORMAT = "behaviorvla/1"


@torch.no_grad()
def build_prototype_bank(stage1: Stage1Result, data: BehaviorSequences, embed: Any,
                         config: PrototypeConfig | None = None) -> PrototypeBank:
    """One row per demonstration (BehaviorVLA sec. 3.2.2): key ``q(O_0, L)``, ``z_proto``, task.

    ``z_proto`` is the mean behavior token over the demo's offset-0 frame-skipped sequence,
    normalised as the VBE was trained (:meth:`~vlapro_envs.policies.stage1.Stage1Result.stats_for`).
    The key reads what the query reads (:meth:`~vlapro_envs.policies.stage1.Stage1Model.query_features`):
    with a frame query, the demo's first frame and proprioception.
    """
    model = stage1.model.eval()
    if model.query_reads_frames and not data.has_pixels:
        raise ConfigError("Stage1Config.query_input", "frame", "the retrieval query reads the first frame but the "
                          "demonstrations have none; build BehaviorSequences(..., pixels=True)")
    keys, protos = [], []
    for i in range(len(data)):
        seq = data.sequence(i, 0, stats=stage1.stats_for(data.task_names[i]))
        vis = torch.from_numpy(vision_inputs(model.config.vbe, seq))[None]
        out = model.vbe(vis, torch.from_numpy(seq["prev_actions"])[None])
        protos.append(out.z_proto[0])
        obs0 = torch.from_numpy(stage1.pooled.norm_obs(data.obs[i][0]))[None]
        frame0 = first_frames(data, [i]) if model.query_reads_frames else None
        keys.append(model.retrieval_query(obs0, embed([data.instructions[i]]), frame0)[0])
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
        raise PolicyInputError(f"model must be a BehaviorVLA, got {type(model).__name__}")
    if not model.config.use_vbe:
        raise ConfigError("BehaviorVLAConfig.use_vbe", False, "with_memory needs a model with a VBE and a prototype bank")
    if not isinstance(replace, bool):
        raise PolicyInputError(f"replace must be a bool, got {replace!r}")
    episodes = list(episodes)
    if not episodes:
        raise PolicyInputError("with_memory needs at least one demonstration")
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


# -- the model -------------------------------------------------------------------------------------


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
            raise PolicyInputError(f"config must be a BehaviorVLAConfig, got {type(config).__name__}")
        if config.use_vbe and (stage1 is None or bank is None or not len(bank)):
            raise ConfigError("BehaviorVLAConfig.use_vbe", True, "needs a trained stage-1 VBE and a non-empty prototype bank")
        self.config = config
        self.obs_dim, self.action_dim, self.instruction_dim = obs_dim, action_dim, instruction_dim
        if config.flow_obs == "pixels" and obs_dim != 39:
            raise ConfigError("BehaviorVLAConfig.flow_obs", config.flow_obs,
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
                raise ConfigError(
                    "normalization", config.normalization,
                    f"needs a stage-1 VBE trained with Stage1Config(normalization={need!r}); this one was trained "
                    f"with {self.stage1.normalization!r}")
            self.stage1.model.requires_grad_(False).eval()
            if config.preset is not None:
                want = BEHAVIOR_PRESETS[config.preset].stage1.vbe
                got = self.stage1.model.config.vbe
                if (got.n_layers, got.d_model) != (want.n_layers, want.d_model):
                    raise ConfigError(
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
                raise ConfigError("BehaviorVLAConfig.flow_obs", config.flow_obs, f"image_shape={image_shape!r} given, but "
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
            raise ConfigError("BehaviorVLAConfig.flow_image_pretrain", self.config.flow_image_pretrain,
                                         "this model keeps no frame readout: train it with flow_image_pretrain > 0")
        px = np.asarray(pixels)
        frames = frames_to_tensor(px, px.shape[0] if px.ndim == 4 else -1, self.flow.image_shape)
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
    def retrieval_reads_frames(self) -> bool:
        """True when eq. 6's query reads the first frame (a pixel VBE's, :attr:`Stage1Config.query_input`):
        :meth:`retrieve` and :meth:`OnlinePrior.begin` then need the first frames, and no object or goal
        slot of the state reaches retrieval. False for a state VBE (its query reads the true state)."""
        return self.stage1 is not None and self.stage1.model.query_reads_frames

    @property
    def privileged_inputs(self) -> tuple[str, ...]:
        """The parts of this model that read the state's true object or goal slots at inference, ``()`` for none:
        ``"vbe"`` (a state VBE's vision stream), ``"retrieval"`` (a state query, :attr:`retrieval_reads_frames`),
        ``"context"`` (a frame context on the state or on a ``"pixels+state"`` flow's features), ``"flow"``
        (:attr:`BehaviorVLAConfig.flow_obs` ``"state"`` or ``"pixels+state"``). A model with ``()`` acts from
        frames, proprioception and the instruction alone."""
        out = []
        if self.stage1 is not None:
            if self.stage1.model.config.vbe.vision != "pixels":
                out.append("vbe")
            if not self.retrieval_reads_frames:
                out.append("retrieval")
        if self.context is not None and self.pbd is not None and (
                self.config.context_obs != "frame" or self.config.flow_obs != "pixels"):
            out.append("context")
        if self.config.flow_obs != "pixels":
            out.append("flow")
        return tuple(out)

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
            raise ConfigError("BehaviorVLAConfig.use_vbe", False, "a model without the VBE normalises nothing for it")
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
                 exclude: torch.Tensor | None = None, frames0: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Eq. 6 for a batch: (z_hat_proto (B, D), row indices (B, K), weights (B, K)).

        ``frames0`` (B, 3, H, W) uint8, the first frames: read (and needed) only when
        :attr:`retrieval_reads_frames`; the state then gives the query its proprioceptive slots alone.

        ``exclude`` drops bank rows per query, for stage-2 training: a (B,) tensor of one row index each
        (leave-one-out) or a (B, N) bool mask, True where a row is left out (leave-task-out). ``K`` is then
        capped by the fewest rows a query keeps.
        """
        bank = self.bank
        if frames0 is not None and self.stage1.image_shape is not None \
                and tuple(frames0.shape[-2:]) != tuple(self.stage1.image_shape):
            raise FrameShapeError("frames0", (len(obs0_pooled), 3, *self.stage1.image_shape), tuple(frames0.shape),
                                  f"the VBE was trained on {tuple(self.stage1.image_shape)} frames")
        q = self.stage1.model.retrieval_query(obs0_pooled, instruction, frames0)
        if exclude is None:
            K = min(K or self.config.K, len(bank))
            pooled, idx, w, _ = prototype_pooling(q, bank.keys, bank.prototypes, K, float(self.config.kappa))
            return pooled, idx, w
        if exclude.dtype != torch.bool:
            exclude = torch.nn.functional.one_hot(exclude.long(), len(bank)).bool()
        if exclude.shape != (len(q), len(bank)):
            raise PolicyInputError(f"exclude must be (B,) row indices or a (B, {len(bank)}) bool mask for B={len(q)} "
                             f"queries, got shape {tuple(exclude.shape)}")
        kept = (~exclude).sum(1)
        if bool((kept == 0).any()):
            raise PolicyInputError(f"exclude leaves query {int(torch.nonzero(kept == 0)[0])} no bank row to retrieve")
        K = min(K or self.config.K, int(kept.min()))
        outs = []
        all_rows = torch.arange(len(bank))
        for b in range(len(q)):
            rows = all_rows[~exclude[b]]
            p, i, w, _ = prototype_pooling(q[b:b + 1], bank.keys[rows], bank.prototypes[rows], K, float(self.config.kappa))
            outs.append((p[0], rows[i[0]], w[0]))
        return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs]), torch.stack([o[2] for o in outs])


# -- checkpoints -----------------------------------------------------------------------------------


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
    from vlapro_envs.checkpoint import check_tensors, load_checkpoint

    path = Path(path)
    meta, tensors = load_checkpoint(path, format=FORMAT, meta_file="behavior_vla.json", weights_file="model.safetensors",
                                    error=lambda msg: ConfigError("BehaviorVLAConfig.checkpoint", str(path), msg))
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
    check_tensors(tensors, model.state_dict(), file=path / "model.safetensors",
                  error=lambda msg: ConfigError("BehaviorVLAConfig.weights", str(path), msg))
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise ConfigError("BehaviorVLAConfig.weights", str(path), f"do not fit the config: {exc}") from None
    model.log = meta.get("log", [])
    model.readout_log = meta.get("readout_log", [])
    return model.eval()
