"""Training loops of VLA-Pro's Algorithm 1, scaled down: backbone, base LoRA, task LoRAs.

* :func:`pretrain_backbone`: full training of :class:`~vlapro_envs.policies.base.BasePolicy` on the
  **pretrain** split (the stand-in for the VLA's pretraining data; VLA-Pro starts from a
  pretrained checkpoint independent of the benchmark, sec. 4.2).
* :func:`train_base_lora`: one LoRA ``dtheta_base`` on all seen tasks on top of the frozen
  backbone: the baseline (Algorithm 1, lines 1-2).
* :func:`train_task_lora`: per seen task, a LoRA initialised from ``dtheta_base`` and fine-tuned
  on that task's demonstrations only: the procedural memory ``dtheta_i`` (lines 3-7).
* :func:`residual_memory`: ``dtheta_i`` re-expressed on the base-merged policy, so that a bank
  attached to the baseline policy fuses exactly eq. 6 on top of the backbone.

Optimiser (VLA-Pro appendix C, the π0.5 recipe): AdamW, betas (0.9, 0.95), cosine schedule with
linear warm-up, gradient-norm clip 1.0. Peak learning rates are scaled to our size: the paper's
2.5e-5 is for a 3B-parameter model at batch 32-64; for a 0.3M-parameter MLP at batch 256 the
usual stable peak is 1e-3 (backbone) and a few times higher for LoRA factors (3e-3), whose
B starts at zero. Warm-up is the paper's 1,000 of 5,000 steps (20 %), as a fraction.

Loss: mean squared error (or L1) over the action chunk, counting only the steps the
:class:`~vlapro_envs.policies.data.DemoWindows` ``action_mask`` marks as inside the episode.

Instructions: every window's instruction is drawn, per sample, from its task's paraphrase list
(``instructions``; the env draws one paraphrase per episode, so the policy must accept them all),
then replaced by the null (all-zero) embedding with probability ``instruction_dropout`` (0 by
default: VLA-Pro fine-tunes on the demonstrations with their instructions; dropout is an ablation).

Every run is seeded (parameters, LoRA init, batches, dropout, paraphrase draws): the same seed
gives bit-identical weights on the same machine and thread count. Checkpoints are safetensors
plus JSON (no pickle), written atomically; the loss log is written as ``train_log.json``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from vlapro_envs.memory.lora import LoRAAdapter, make_lora, save_adapter
from vlapro_envs.storage import atomic_write_text, dumps_json

from .base import BasePolicy, InstructionEncoder, PolicyConfig, PolicyConfigError, load_policy, save_policy
from .data import DemoWindows
from vlapro_envs.config import from_dict
from vlapro_envs.errors import VLAProError

__all__ = [
    "TrainConfig",
    "LoRATrainConfig",
    "TrainResult",
    "TrainingError",
    "cosine_with_warmup",
    "chunk_loss",
    "WindowTensors",
    "pretrain_backbone",
    "train_base_lora",
    "train_task_lora",
    "init_from_base",
    "merge_adapter",
    "residual_memory",
    "fit",
]

LOG_FILE = "train_log.json"


class TrainingError(VLAProError, ValueError):
    """A training input or configuration that cannot be used (the message says what and what is allowed)."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation of one training stage (VLA-Pro appendix C, scaled; see the module docstring).

    Args:
        steps: optimiser steps.
        batch_size: windows per step.
        lr: peak learning rate (after warm-up).
        warmup_frac: fraction of ``steps`` with linear warm-up (paper: 1,000 of 5,000).
        min_lr_frac: the cosine decays to ``lr * min_lr_frac``.
        weight_decay: AdamW's decoupled weight decay.
        betas: AdamW's betas (paper: 0.9, 0.95).
        grad_clip: max global gradient norm (paper: 1.0).
        loss: ``"mse"`` or ``"l1"`` over the masked action chunk.
        instruction_dropout: probability of replacing a window's instruction with the null embedding
            (paper: none; an ablation option).
        seed: seeds parameters, batches, dropout and paraphrase draws.
        log_every: steps per logged mean loss.
        progress: show a tqdm bar.
        num_threads: torch CPU threads during the run (``None``: leave as is).
    """

    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    warmup_frac: float = 0.2
    min_lr_frac: float = 0.0
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0
    loss: str = "mse"
    instruction_dropout: float = 0.0
    seed: int = 0
    log_every: int = 50
    progress: bool = True
    num_threads: int | None = 1

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise TrainingError(f"{name} must be an int >= 1, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise TrainingError(f"seed must be an int, got {self.seed!r}")
        rules = {"lr": (0, False), "grad_clip": (0, False), "weight_decay": (0, True),
                 "warmup_frac": (0, True), "min_lr_frac": (0, True), "instruction_dropout": (0, True)}
        for name, (lo, closed) in rules.items():
            v = getattr(self, name)
            hi = 1.0 if name.endswith(("_frac", "_dropout")) else math.inf
            ok = (not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
                  and (v >= lo if closed else v > lo) and v <= hi)
            if not ok:
                where = f"{'[' if closed else '('}{lo}, {hi}{']' if hi != math.inf else ')'}"
                raise TrainingError(f"{name} must be a finite number in {where}, got {v!r}")
        if self.loss not in ("mse", "l1"):
            raise TrainingError(f"loss must be 'mse' or 'l1', got {self.loss!r}")
        b = tuple(self.betas)
        if len(b) != 2 or not all(isinstance(x, (int, float)) and 0 <= x < 1 for x in b):
            raise TrainingError(f"betas must be two numbers in [0, 1), got {self.betas!r}")
        object.__setattr__(self, "betas", (float(b[0]), float(b[1])))
        if self.num_threads is not None and (isinstance(self.num_threads, bool) or not isinstance(self.num_threads, int) or self.num_threads < 1):
            raise TrainingError(f"num_threads must be None or an int >= 1, got {self.num_threads!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`)."""
        return from_dict(cls, d, convert={"betas": tuple})


@dataclass(frozen=True)
class LoRATrainConfig:
    """A LoRA stage: peft LoRA shape (``r``, ``alpha``, ``dropout``, ``target_modules``) and its :class:`TrainConfig`.

    Paper (π0.5, appendix C): rank 32, alpha 32 on the attention and MLP projections of the
    Gemma backbone and the action expert; each task adapter is fine-tuned from the base
    adapter, so it has the base's rank. Ours: every ``nn.Linear`` (``target_modules=None``:
    the state, language, body and head projections; our policy has no attention), rank 8 and
    alpha 8 for the base and every task LoRA (scaling 1, as the paper's alpha = r); our widest
    layer has 256 features, so 8 keeps the paper's ratio of rank to width in the same small
    range (32 / 2048 for Gemma-2B's MLP).
    """

    r: int = 8
    alpha: float = 8.0
    dropout: float = 0.0
    target_modules: tuple[str, ...] | None = None
    train: TrainConfig = field(default_factory=lambda: TrainConfig(lr=3e-3))

    def __post_init__(self) -> None:
        if isinstance(self.r, bool) or not isinstance(self.r, int) or self.r < 1:
            raise TrainingError(f"r must be an int >= 1, got {self.r!r}")
        if isinstance(self.alpha, bool) or not isinstance(self.alpha, (int, float)) or not math.isfinite(self.alpha) or self.alpha <= 0:
            raise TrainingError(f"alpha must be a finite number > 0, got {self.alpha!r}")
        if not isinstance(self.dropout, (int, float)) or not 0 <= self.dropout < 1:
            raise TrainingError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if not isinstance(self.train, TrainConfig):
            raise TrainingError(f"train must be a TrainConfig, got {type(self.train).__name__}")
        if self.target_modules is not None:
            object.__setattr__(self, "target_modules", tuple(self.target_modules))

    def to_dict(self) -> dict[str, Any]:
        return {"r": self.r, "alpha": self.alpha, "dropout": self.dropout,
                "target_modules": None if self.target_modules is None else list(self.target_modules),
                "train": self.train.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LoRATrainConfig":
        """Inverse of :meth:`to_dict` by the project's one rule (:func:`vlapro_envs.config.from_dict`); ``train`` nested."""
        return from_dict(cls, d, convert={"train": TrainConfig.from_dict})


@dataclass
class TrainResult:
    """What a training stage returns: the losses (``log``: step, mean loss, lr), wall time, paths."""

    stage: str
    log: list[dict[str, float]]
    wall_s: float
    steps: int
    windows: int
    tasks: list[str]
    config: dict[str, Any]
    path: str | None = None

    @property
    def final_loss(self) -> float:
        return float(self.log[-1]["loss"]) if self.log else float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "final_loss": self.final_loss, "wall_s": self.wall_s, "steps": self.steps,
                "windows": self.windows, "tasks": self.tasks, "config": self.config, "path": self.path, "log": self.log}


# -- schedule and loss ---------------------------------------------------------------------------


def cosine_with_warmup(total_steps: int, warmup_frac: float, min_lr_frac: float = 0.0) -> Callable[[int], float]:
    """Learning-rate multiplier: linear warm-up, then cosine decay to ``min_lr_frac`` (VLA-Pro appendix C).

    Example:
        >>> f = cosine_with_warmup(10, 0.2)
        >>> [round(f(s), 2) for s in (0, 1, 2, 6, 9)]
        [0.5, 1.0, 1.0, 0.5, 0.04]
    """
    warm = int(round(total_steps * warmup_frac))

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        span = max(1, total_steps - warm)
        progress = min(1.0, (step - warm) / span)
        return min_lr_frac + (1 - min_lr_frac) * 0.5 * (1 + math.cos(math.pi * progress))

    return factor


def chunk_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, kind: str = "mse") -> torch.Tensor:
    """Mean error over the chunk steps inside the episode (``mask`` ``(B, H)``; padded steps count 0).

    Example:
        >>> p, t = torch.zeros(1, 2, 1), torch.tensor([[[1.0], [5.0]]])
        >>> float(chunk_loss(p, t, torch.tensor([[True, False]])))
        1.0
    """
    if pred.shape != target.shape or mask.shape != pred.shape[:2]:
        raise TrainingError(f"pred {tuple(pred.shape)}, target {tuple(target.shape)} and mask {tuple(mask.shape)} "
                            "must be (B, H, A), (B, H, A) and (B, H)")
    err = (pred - target).pow(2) if kind == "mse" else (pred - target).abs()
    m = mask.to(err.dtype).unsqueeze(-1)
    return (err * m).sum() / (m.sum() * err.shape[-1]).clamp_min(1.0)


# -- data ---------------------------------------------------------------------------------------


class WindowTensors:
    """A :class:`DemoWindows` as tensors, with a paraphrase table per task for instruction sampling.

    ``instructions``: ``{task: [paraphrase, ...]}`` (default: the instructions the episodes
    recorded, per task); every window of a task draws from its task's list.
    """

    def __init__(self, windows: DemoWindows, encoder: InstructionEncoder,
                 instructions: Mapping[str, Sequence[str]] | None = None) -> None:
        if not isinstance(windows, DemoWindows):
            raise TrainingError(f"windows must be a vlapro_envs.policies.DemoWindows, got {type(windows).__name__}")
        a = windows.arrays()
        obs = a["obs"]
        self.pixels = None
        if isinstance(obs, dict):
            if "state" not in obs:
                raise TrainingError(f"dict observations need a 'state' key, got {sorted(obs)}")
            self.pixels = torch.from_numpy(np.ascontiguousarray(obs["pixels"][:, -1])) if "pixels" in obs else None
            obs = obs["state"]
        self.obs = torch.from_numpy(np.ascontiguousarray(obs[:, -1], dtype=np.float32))
        self.actions = torch.from_numpy(np.ascontiguousarray(a["actions"], dtype=np.float32))
        self.mask = torch.from_numpy(np.ascontiguousarray(a["action_mask"]))
        self.task_id = torch.from_numpy(a["task_id"].astype(np.int64))
        self.tasks = list(windows.tasks)
        self.horizon = windows.horizon
        if instructions is None:
            per_task: dict[str, set[str]] = {}
            for tid, text in zip(a["task_id"], a["instruction"]):
                per_task.setdefault(self.tasks[int(tid)], set()).add(str(text))
            instructions = {t: sorted(v) for t, v in per_task.items()}
        missing = [t for t in self.tasks if not instructions.get(t)]
        if missing:
            raise TrainingError(f"instructions lack paraphrases for tasks {missing}; give {{task: [text, ...]}} for every task")
        lists = [list(instructions[t]) for t in self.tasks]
        p_max = max(len(x) for x in lists)
        dim = None
        table = []
        for texts in lists:
            e = encoder(texts)
            dim = e.shape[1]
            table.append(torch.cat([e, e[:1].expand(p_max - len(texts), -1)]) if len(texts) < p_max else e)
        self.table = torch.stack(table)  # (tasks, p_max, dim)
        self.n_para = torch.tensor([len(x) for x in lists])
        self.instruction_dim = int(dim)

    def __len__(self) -> int:
        return len(self.obs)

    def batch(self, idx: torch.Tensor, gen: torch.Generator, instruction_dropout: float) -> dict[str, torch.Tensor]:
        tid = self.task_id[idx]
        k = (torch.rand(len(idx), generator=gen) * self.n_para[tid]).long()
        emb = self.table[tid, k]
        if instruction_dropout > 0:
            keep = torch.rand(len(idx), generator=gen) >= instruction_dropout
            emb = emb * keep[:, None].to(emb.dtype)
        out = {"obs": self.obs[idx], "instruction": emb, "actions": self.actions[idx], "mask": self.mask[idx]}
        if self.pixels is not None:
            out["pixels"] = self.pixels[idx]
        return out


# -- the loop ------------------------------------------------------------------------------------


def fit(model: nn.Module, data: WindowTensors, cfg: TrainConfig, desc: str = "train") -> tuple[list[dict[str, float]], float]:
    """AdamW + cosine warm-up + grad clip over the trainable parameters of ``model``; returns (log, wall s)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise TrainingError(f"{desc}: the model has no trainable parameters")
    threads = torch.get_num_threads()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    try:
        gen = torch.Generator().manual_seed(int(cfg.seed))
        torch.manual_seed(int(cfg.seed) + 1)  # dropout masks
        opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_with_warmup(cfg.steps, cfg.warmup_frac, cfg.min_lr_frac))
        model.train()
        log: list[dict[str, float]] = []
        acc, n_acc = 0.0, 0
        t0 = time.perf_counter()
        bar = None
        if cfg.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=cfg.steps, desc=desc, leave=False, dynamic_ncols=True)
        n = len(data)
        for step in range(cfg.steps):
            idx = torch.randint(n, (cfg.batch_size,), generator=gen)
            b = data.batch(idx, gen, cfg.instruction_dropout)
            args = (b["obs"], b["instruction"]) + ((b["pixels"],) if "pixels" in b else ())
            loss = chunk_loss(model(*args), b["actions"], b["mask"], cfg.loss)
            if not torch.isfinite(loss):
                raise TrainingError(f"{desc}: loss became {float(loss)} at step {step}; lower lr (now {cfg.lr})")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            sched.step()
            acc += float(loss.detach())
            n_acc += 1
            if n_acc == cfg.log_every or step == cfg.steps - 1:
                log.append({"step": step + 1, "loss": acc / n_acc, "lr": float(opt.param_groups[0]["lr"])})
                if bar is not None:
                    bar.set_postfix(loss=f"{acc / n_acc:.4f}")
                acc, n_acc = 0.0, 0
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        model.eval()
        return log, time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)


def _write_log(out_dir: Path | None, result: TrainResult) -> None:
    if out_dir is not None:
        atomic_write_text(out_dir / LOG_FILE, dumps_json(result.to_dict()))


def _encoder(encoder: Any) -> InstructionEncoder:
    return encoder if isinstance(encoder, InstructionEncoder) else InstructionEncoder(encoder)


# -- Algorithm 1 stages -------------------------------------------------------------------------


def pretrain_backbone(
    windows: DemoWindows,
    *,
    policy_config: PolicyConfig | None = None,
    train_config: TrainConfig | None = None,
    encoder: Any = None,
    instructions: Mapping[str, Sequence[str]] | None = None,
    out_dir: str | Path | None = None,
) -> tuple[BasePolicy, TrainResult]:
    """Full training of the backbone on pretrain-split windows (VLA-Pro sec. 4.2: the pretrained VLA).

    The state normaliser is fitted on these windows and then stays fixed (a buffer LoRA never
    touches). With ``out_dir`` the policy is saved there (:func:`~vlapro_envs.policies.base.save_policy`)
    with ``train_log.json``. Returns the policy (eval mode) and the :class:`TrainResult`.
    """
    policy_config = PolicyConfig() if policy_config is None else policy_config
    cfg = TrainConfig() if train_config is None else train_config
    if windows.horizon != policy_config.horizon:
        raise TrainingError(f"windows have horizon {windows.horizon}, the policy config {policy_config.horizon}; build them equal")
    data = WindowTensors(windows, _encoder(encoder), instructions)
    if data.instruction_dim != policy_config.instruction_dim:
        raise TrainingError(f"the encoder gives {data.instruction_dim}-dim embeddings, the policy expects {policy_config.instruction_dim}")
    torch.manual_seed(int(cfg.seed))
    policy = BasePolicy(policy_config)
    policy.fit_normalizer(data.obs.numpy())
    log, wall = fit(policy, data, cfg, desc="pretrain backbone")
    result = TrainResult("pretrain_backbone", log, wall, cfg.steps, len(data), data.tasks,
                         {"policy": policy_config.to_dict(), "train": cfg.to_dict()})
    if out_dir is not None:
        out = Path(out_dir)
        save_policy(policy, out, extra={"stage": "pretrain_backbone", "tasks": data.tasks})
        result.path = str(out)
        _write_log(out, result)
    return policy, result


def _check_backbone(backbone: Any) -> BasePolicy:
    if isinstance(backbone, (str, Path)):
        return load_policy(backbone)
    if not isinstance(backbone, BasePolicy):
        raise TrainingError(f"backbone must be a BasePolicy or a checkpoint folder, got {type(backbone).__name__}")
    return backbone


def _lora_model(backbone: BasePolicy, lcfg: LoRATrainConfig) -> Any:
    torch.manual_seed(int(lcfg.train.seed))  # LoRA A init (kaiming), reproducible
    model = make_lora(backbone, r=lcfg.r, alpha=lcfg.alpha, dropout=lcfg.dropout, target_modules=lcfg.target_modules)
    for name, p in model.named_parameters():  # peft freezes the base; make sure nothing else trains
        p.requires_grad_("lora_" in name)
    return model


def train_base_lora(
    backbone: BasePolicy | str | Path,
    windows: DemoWindows,
    *,
    config: LoRATrainConfig | None = None,
    encoder: Any = None,
    instructions: Mapping[str, Sequence[str]] | None = None,
    out_dir: str | Path | None = None,
) -> tuple[Any, TrainResult]:
    """VLA-Pro Algorithm 1, line 1: train the base LoRA ``dtheta_base`` on all seen tasks (frozen backbone).

    ``backbone`` is not modified (peft wraps a deep copy). Returns the ``PeftModel`` (the
    baseline policy of line 2) and the :class:`TrainResult`; with ``out_dir`` the adapter is
    saved there in peft's format (:func:`vlapro_envs.memory.save_adapter`) with ``train_log.json``.
    """
    return _lora_stage("train_base_lora", backbone, windows, None, config, encoder, instructions, out_dir)


def _lora_stage(stage: str, backbone: Any, windows: DemoWindows, base_lora: Any, config: LoRATrainConfig | None,
                encoder: Any, instructions: Any, out_dir: Any) -> tuple[Any, TrainResult]:
    """A LoRA stage: peft model on the frozen backbone, optional init from the base, fit, save."""
    backbone = _check_backbone(backbone)
    lcfg = LoRATrainConfig() if config is None else config
    if not isinstance(lcfg, LoRATrainConfig):
        raise TrainingError(f"config must be a LoRATrainConfig, got {type(lcfg).__name__}")
    data = WindowTensors(windows, _encoder(encoder), instructions)
    model = _lora_model(backbone, lcfg)
    if base_lora is not None:
        init_from_base(model, base_lora)
    desc = "base LoRA" if base_lora is None else f"task LoRA {data.tasks[0]}"
    log, wall = fit(model, data, lcfg.train, desc=desc)
    result = TrainResult(stage, log, wall, lcfg.train.steps, len(data), data.tasks, lcfg.to_dict())
    if out_dir is not None:
        out = Path(out_dir)
        save_adapter(model, out)
        result.path = str(out)
        _write_log(out, result)
    return model, result


def _lora_modules(model: Any) -> dict[str, Any]:
    inner = model.base_model.model
    return {name: m for name, m in inner.named_modules() if hasattr(m, "lora_A") and "default" in getattr(m, "lora_A", {})}


@torch.no_grad()
def init_from_base(model: Any, base: Any) -> None:
    """Set the task LoRA of ``model`` (a fresh peft model) to ``dtheta_base`` (VLA-Pro Algorithm 1, line 5).

    ``base``: the base ``PeftModel``, a peft adapter folder or a :class:`vlapro_envs.memory.LoRAAdapter`.
    The task rank must be at least the base rank: the base factors fill the leading rows of A
    and columns of B (B rescaled by ``s_base / s_task``, so ``s_task B A`` equals the base
    delta exactly); the remaining B columns are zero, the remaining A rows keep peft's init.
    """
    ad = LoRAAdapter.coerce(base, where="base LoRA")
    mods = _lora_modules(model)
    missing = sorted(set(ad.layers) - set(mods))
    extra = sorted(set(mods) - set(ad.layers))
    if missing or extra:
        raise TrainingError(f"the task LoRA adapts {sorted(mods)}, the base LoRA {sorted(ad.layers)}; they must adapt the same layers")
    for name, m in mods.items():
        layer = ad.layers[name]
        A, B = m.lora_A["default"].weight, m.lora_B["default"].weight
        r_task, r_base = A.shape[0], layer.rank
        if r_task < r_base:
            raise TrainingError(f"task LoRA rank {r_task} is below the base LoRA's {r_base} at {name!r}; use r >= {r_base}")
        if tuple(A.shape[1:]) != tuple(layer.A.shape[1:]) or B.shape[0] != layer.B.shape[0]:
            raise TrainingError(f"layer {name!r}: base LoRA shapes {tuple(layer.A.shape)}/{tuple(layer.B.shape)} do not fit")
        s_task = float(m.scaling["default"])
        A[:r_base].copy_(layer.A.to(A.dtype))
        B.zero_()
        B[:, :r_base].copy_((layer.B.double() * (layer.scaling / s_task)).to(B.dtype))


def train_task_lora(
    backbone: BasePolicy | str | Path,
    base_lora: Any,
    windows: DemoWindows,
    *,
    config: LoRATrainConfig | None = None,
    encoder: Any = None,
    instructions: Mapping[str, Sequence[str]] | None = None,
    out_dir: str | Path | None = None,
) -> tuple[Any, TrainResult]:
    """VLA-Pro Algorithm 1, line 5: fine-tune from ``dtheta_base`` on one seen task's demos -> ``dtheta_i``.

    ``windows`` must hold exactly one task. With ``out_dir`` the task LoRA is saved in peft's
    format (:func:`vlapro_envs.memory.save_adapter`), with ``train_log.json``.
    """
    if not isinstance(windows, DemoWindows) or len(windows.tasks) != 1:
        raise TrainingError(f"a task LoRA trains on one task's windows, got tasks {list(getattr(windows, 'tasks', []))}")
    return _lora_stage("train_task_lora", backbone, windows, base_lora, config, encoder, instructions, out_dir)


# -- adapters on the base-merged policy ---------------------------------------------------------


@torch.no_grad()
def merge_adapter(backbone: BasePolicy, adapter: Any) -> BasePolicy:
    """A copy of ``backbone`` with ``W + s B A`` written into every adapted layer (the baseline, Algorithm 1 line 2).

    A plain :class:`BasePolicy` (no peft at run time): the module a memory bank attaches to.
    """
    ad = LoRAAdapter.coerce(adapter, where="adapter to merge")
    ad.check_module(backbone, where="adapter to merge")
    merged = copy.deepcopy(backbone)
    for name, layer in ad.layers.items():
        lin = merged.get_submodule(name)
        lin.weight.copy_((lin.weight.double() + layer.delta()).to(lin.weight.dtype))
    merged.eval()
    return merged


def residual_memory(task_lora: Any, base_lora: Any) -> LoRAAdapter:
    """``dtheta_i`` as a LoRA on the base-merged policy: ``s_i B_i A_i - s_b B_b A_b``, exactly, rank ``r_i + r_b``.

    VLA-Pro Algorithm 1, line 13 and eq. 6 load ``sum_j alpha_j dtheta_j`` on the backbone. Our
    run-time module is the baseline (backbone + ``dtheta_base`` merged); since the softmax
    weights sum to 1, ``theta_0 + sum_j alpha_j dtheta_j = (theta_0 + dtheta_base) + sum_j
    alpha_j (dtheta_j - dtheta_base)``, so the bank stores the residuals and any fusion of them
    on the baseline is exactly eq. 6 on the backbone. The difference is written as one LoRA:
    ``A = [A_i; A_b]``, ``B = [s_i B_i, -s_b B_b]``, scaling 1.
    """
    t = LoRAAdapter.coerce(task_lora, where="task LoRA")
    b = LoRAAdapter.coerce(base_lora, where="base LoRA")
    if set(t.layers) != set(b.layers):
        raise TrainingError(f"task LoRA adapts {sorted(t.layers)}, base LoRA {sorted(b.layers)}; they must match")
    sd: dict[str, torch.Tensor] = {}
    ranks = set()
    for name, lt in t.layers.items():
        lb = b.layers[name]
        A = torch.cat([lt.A.float(), lb.A.float()], 0)
        B = torch.cat([(lt.B.double() * lt.scaling).float(), (-lb.B.double() * lb.scaling).float()], 1)
        sd[f"base_model.model.{name}.lora_A.weight"] = A.contiguous()
        sd[f"base_model.model.{name}.lora_B.weight"] = B.contiguous()
        ranks.add(A.shape[0])
    if len(ranks) != 1:
        raise TrainingError(f"layers have different ranks {sorted(ranks)}; residual memories need one rank per adapter")
    r = ranks.pop()
    return LoRAAdapter.from_state_dict(sd, lora_alpha=float(r), where="residual memory")
