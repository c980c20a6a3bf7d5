"""The perception backbone fine-tuned through the policy's loss (issue 37, item 4, the second pixel row).

:func:`finetune_perception` (``vlapro perception finetune``) starts from a backbone (the shipped one by
default) and trains it jointly with the project's :class:`~vlapro_envs.policies.base.BasePolicy` on the
build's demonstrations:

1. the demos' frames (:func:`.demo_frames.record_demo_frames`: each recorded episode replayed behind
   :class:`~vlapro_envs.wrappers.perceived_state.PerceivedStateWrapper`, physics checked, clean and
   ``visual="randomized"`` frames alternating, the simulator's labels);
2. joint training (:class:`JointTrainer`): the backbone reads each window's frame; its object and goal
   fill the state slots the wrapper fills (4-6, 36-38; the previous frame's object reading, slots
   22-24, is the backbone's reading of the previous frame, without gradient), the privileged slots
   (7-17, 25-35) are zero, proprioception is the recording's; the policy's behaviour-cloning loss on
   the action chunk (:func:`~vlapro_envs.policies.train.chunk_loss`) is back-propagated into the
   backbone, beside the backbone's own perception loss against the simulator's labels
   (:func:`~vlapro_envs.policies.perception.perception_loss` + ``heatmap`` x
   :func:`~vlapro_envs.policies.perception.heatmap_loss`), weighted by ``aux_weight``, so the readout
   keeps meaning positions. DrQ's random shift as in the backbone's training. With
   ``policy_weight=0`` the step is the backbone's own training step (the policy is not touched);
3. the fine-tuned backbone saved with :func:`~vlapro_envs.policies.perception.save_perception` (same
   format; ``info["finetuned"]`` names its parent's sha256, the demos, the config, the command and the
   CPU time) with ``eval.json`` beside it: :func:`~vlapro_envs.policies.perception.evaluate_perception`
   of the parent and the fine-tuned backbone on the same held-out frames.

The policy trained jointly is a means, not the row: the row (``vlapro eval --perception <out>
--train-on perceived``) perceives the demos with the fine-tuned backbone and trains the whole VLA-Pro
build on them, as the frozen row does with the shipped backbone. A rerun with the same settings keeps
the saved model (:class:`FinetuneExistsError` for other settings, unless ``overwrite``).
"""

from __future__ import annotations

import copy
import hashlib
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError, VLAProError, check_int, check_number
from vlapro_envs.policies.base import BasePolicy
from vlapro_envs.policies.perception import (TARGET_DIMS, Perception, frames_to_input, heatmap_loss,
                                             perception_loss)
from vlapro_envs.policies.train import WindowTensors, chunk_loss, cosine_with_warmup
from vlapro_envs.policies.vision import random_shift
from vlapro_envs.wrappers.perceived_state import BACKBONE_SLOTS, PRIVILEGED_SLOTS

__all__ = ["FinetuneConfig", "FinetuneError", "FinetuneExistsError", "JointData", "JointTrainer", "joint_data",
           "finetune_perception", "format_finetune", "FINETUNE_EVAL"]

FINETUNE_EVAL = "eval.json"
"""The file beside the fine-tuned weights: the parent's and the fine-tuned backbone's held-out errors."""
PREVIOUS_OBJ = tuple(s + 18 for s in BACKBONE_SLOTS["obj"])
"""Slots 22-24: the previous frame's object reading (the wrapper's previous-frame copy)."""


class FinetuneError(VLAProError, ValueError):
    """Inputs the fine-tuning cannot use (frames that do not match the demos, a backbone without an object
    or goal readout...): the message names it."""


class FinetuneExistsError(VLAProError, FileExistsError):
    """The output folder holds a backbone fine-tuned with other settings; pass overwrite=True (--overwrite)."""


@dataclass(frozen=True)
class FinetuneConfig:
    """The joint run.

    Attributes:
        steps: optimiser steps; batch: windows per step (each reads two frames: its own, with
            gradient, and the previous one, without).
        lr: the backbone's peak learning rate (AdamW, cosine with linear warm-up); policy_lr: the policy's.
        warmup_frac: fraction of ``steps`` of linear learning-rate warm-up (Adam's first steps would
            otherwise jolt the trained keypoint maps).
        policy_weight: weight of the behaviour-cloning loss (0: the backbone's own training).
        aux_weight: weight of the backbone's perception loss against the simulator's labels (0: policy loss alone).
        heatmap: weight of the heatmap term inside the perception loss (as the backbone's training).
        policy_warmup: first steps in which only the policy learns (the backbone frozen): a fresh policy's
            first gradients are noise to the backbone.
        replay_weight: weight of the perception loss on a batch of rehearsal frames (the parent's own training
            frames, ``role="train"`` of a ``vlapro frames`` dataset: every catalog task, every randomisation axis,
            arm poses decorrelated from the objects) added at every step the backbone trains; 0: none. The demos'
            frames hold only the build's tasks with the hand at the object, so without it the backbone forgets
            what the rest taught it (measured: the control run of ``docs/perception.md``).
        replay_batch: rehearsal frames per step.
        shift: DrQ's random-shift padding in pixels.
        grad_clip: max global gradient norm of each network.
        weight_decay: AdamW's, both networks.
        seed: batches, shifts and paraphrase draws.
        threads: torch CPU threads.
        log_every: steps per logged mean.
    """

    steps: int = 1500
    batch: int = 32
    lr: float = 1e-4
    policy_lr: float = 3e-4
    warmup_frac: float = 0.1
    policy_weight: float = 1.0
    aux_weight: float = 0.1
    heatmap: float = 1.0
    policy_warmup: int = 0
    replay_weight: float = 0.0
    replay_batch: int = 32
    shift: int = 4
    grad_clip: float = 1.0
    weight_decay: float = 1e-5
    seed: int = 0
    threads: int = 2
    log_every: int = 50

    def __post_init__(self) -> None:
        for name, low in (("steps", 1), ("batch", 1), ("policy_warmup", 0), ("replay_batch", 1), ("shift", 0),
                          ("seed", 0), ("threads", 1), ("log_every", 1)):
            check_int(f"FinetuneConfig.{name}", getattr(self, name), low=low)
        for name in ("lr", "policy_lr", "grad_clip"):
            check_number(f"FinetuneConfig.{name}", getattr(self, name), low=0.0, low_open=True, high=10.0)
        check_number("FinetuneConfig.warmup_frac", self.warmup_frac, low=0.0, high=1.0)
        for name in ("policy_weight", "aux_weight", "heatmap", "weight_decay", "replay_weight"):
            check_number(f"FinetuneConfig.{name}", getattr(self, name), low=0.0)
        if self.policy_weight == 0 and self.aux_weight == 0:
            raise ConfigError("FinetuneConfig.aux_weight", self.aux_weight, "policy_weight and aux_weight are both 0: "
                              "nothing to train; give one of them a weight > 0")
        if self.policy_warmup >= self.steps:
            raise ConfigError("FinetuneConfig.policy_warmup", self.policy_warmup,
                              f"must be below steps ({self.steps}): the backbone would never train")

    @classmethod
    def from_dict(cls, data: Any) -> "FinetuneConfig":
        return from_dict(cls, data)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.replay_weight == 0:  # a run without rehearsal keeps the fingerprint it had before the field existed
            del d["replay_weight"], d["replay_batch"]
        return d


def _offsets(backbone: Perception) -> dict[str, int]:
    out, j = {}, 0
    for t in backbone.config.targets:
        out[t] = j
        j += TARGET_DIMS[t]
    return out


def _labels(frames: Mapping[str, Any], backbone: Perception) -> torch.Tensor:
    """The frames' labels in ``backbone``'s target order, (frames, D) float32."""
    return torch.as_tensor(np.concatenate([np.asarray(frames[t], dtype=np.float32).reshape(len(frames[t]), -1)
                                           for t in backbone.config.targets], 1))


@dataclass
class ReplayData:
    """Rehearsal frames (``rgb``, ``depth``) and their ``labels`` in the backbone's target order."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: torch.Tensor

    def __len__(self) -> int:
        return len(self.rgb)


def replay_data(frames: Mapping[str, Any], backbone: Perception) -> ReplayData:
    """Rehearsal frames from a frame dataset (:func:`load_frames`' dict, e.g. ``role="train"`` of the parent's own
    dataset); they must hold the backbone's targets and its frame size (:class:`FinetuneError` otherwise)."""
    missing = [t for t in backbone.config.targets if t not in frames]
    if missing:
        raise FinetuneError(f"the rehearsal frames lack the backbone's targets {missing}")
    want = backbone.frame_shape
    got = tuple(np.asarray(frames["rgb"]).shape[1:3])
    if want is not None and got != tuple(want):
        raise FinetuneError(f"the rehearsal frames are {got[0]}x{got[1]}, the backbone reads {want[0]}x{want[1]} "
                            "(its camera's crop); record them with the backbone's size and crop")
    if backbone.config.inputs != "rgb" and "depth" not in frames:
        raise FinetuneError("the backbone reads depth and the rehearsal frames have none; record them with depth")
    return ReplayData(frames["rgb"], frames.get("depth"), _labels(frames, backbone))


@dataclass
class JointData:
    """Windows aligned with frames: ``windows`` (the BC data), ``row`` / ``prev`` (each window's frame row and
    its previous step's, (N,) int64), the frames (``rgb``, ``depth``), the labels (``labels``, (frames, D) in
    the backbone's target order) and ``state`` (each window's recorded state, privileged slots zeroed)."""

    windows: WindowTensors
    row: np.ndarray
    prev: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    labels: torch.Tensor
    state: torch.Tensor

    def __len__(self) -> int:
        return len(self.row)


def joint_data(frames: Mapping[str, Any], episodes: Sequence[Any], backbone: Perception, encoder: Any,
               instructions: Mapping[str, Sequence[str]], horizon: int) -> JointData:
    """The windows (``horizon``-step chunks) of ``episodes`` (recorded :class:`~.demo_load.DemoEpisode` s) aligned
    with ``frames`` (:func:`.demo_frames.record_demo_frames`' dataset, as :func:`load_frames` returns it) by task,
    seed and step; every window's recorded hand must equal its frame's label (:class:`FinetuneError` otherwise)."""
    from vlapro_envs.policies.data import DemoWindows

    missing = [t for t in backbone.config.targets if t not in frames]
    if missing or not {"obj", "goal"} <= set(backbone.config.targets):
        raise FinetuneError(f"the backbone must read 'obj' and 'goal' and the frames hold its targets; targets "
                            f"{list(backbone.config.targets)}, frames lack {missing}")
    names = list(frames["task_names"])
    key = {(names[int(t)], int(s), int(k)): i for i, (t, s, k) in
           enumerate(zip(frames["task"], frames["seed"], frames["step"]))}
    windows = DemoWindows(list(episodes), horizon=horizon)
    wt = WindowTensors(windows, encoder, instructions)
    a = windows.arrays()
    seeds = np.asarray([int(e.seed) for e in episodes])[a["episode"]]
    tasks = [windows.tasks[int(t)] for t in a["task_id"]]
    try:
        row = np.asarray([key[(tk, int(s), int(t))] for tk, s, t in zip(tasks, seeds, a["t"])], dtype=np.int64)
    except KeyError as exc:
        raise FinetuneError(f"the frames hold no row for (task, seed, step) {exc.args[0]}: record them from these "
                            "demos (vlapro_envs.experiments.demo_frames.record_demo_frames)") from None
    prev = np.where(a["t"] > 0, row - 1, row)
    state = np.asarray(a["obs"][:, -1], dtype=np.float32).copy()
    if not np.allclose(state[:, 0:3], np.asarray(frames["hand"])[row], atol=1e-5):
        raise FinetuneError("the frames' hand labels differ from the demos' recorded hand: the frames were recorded "
                            "from other demos; record them again")
    state[:, list(PRIVILEGED_SLOTS)] = 0.0
    return JointData(wt, row, prev, frames["rgb"], frames["depth"], _labels(frames, backbone), torch.as_tensor(state))


class JointTrainer:
    """One backbone and one policy trained together (module doc): :meth:`step` is one optimiser step,
    :meth:`losses` the losses of a batch without training (no shift, eval mode). ``replay``: rehearsal frames,
    required when ``config.replay_weight > 0`` and refused otherwise."""

    def __init__(self, backbone: Perception, policy: BasePolicy, data: JointData, config: FinetuneConfig,
                 replay: ReplayData | None = None) -> None:
        if not isinstance(config, FinetuneConfig):
            raise FinetuneError(f"config must be a FinetuneConfig, got {type(config).__name__}")
        if (replay is None) != (config.replay_weight == 0):
            raise FinetuneError(f"replay_weight is {config.replay_weight} and rehearsal frames were "
                                f"{'not ' if replay is None else ''}given: give both (a weight > 0 and the frames) "
                                "or neither")
        if replay is not None and len(replay) == 0:
            raise FinetuneError("the rehearsal frames are empty")
        self.replay = replay
        if policy.config.horizon != data.windows.horizon:
            raise FinetuneError(f"the policy's horizon is {policy.config.horizon}, the windows' {data.windows.horizon}")
        self.backbone, self.policy, self.data, self.config = backbone, policy, data, config
        self.bcfg = backbone.config
        off = _offsets(backbone)
        self.obj, self.goal = off["obj"], off["goal"]
        self.gen = torch.Generator().manual_seed(config.seed)
        wd = config.weight_decay
        self.opt_b = torch.optim.AdamW(backbone.net.parameters(), config.lr, weight_decay=wd)
        self.opt_p = torch.optim.AdamW(policy.parameters(), config.policy_lr, betas=(0.9, 0.95), weight_decay=wd)
        self.factor = cosine_with_warmup(config.steps, config.warmup_frac)  # set per step: either net may sit one out
        self.steps_done = 0

    def _input(self, rows: np.ndarray) -> torch.Tensor:
        return frames_to_input(self.data.rgb[rows], self.data.depth[rows], self.bcfg)

    def _losses(self, idx: torch.Tensor, shift: int, gen: torch.Generator | None, backbone_grad: bool = True
                ) -> dict[str, torch.Tensor]:
        d, c = self.data, self.config
        i = idx.numpy()
        x = self._input(d.row[i])
        xs = None
        if shift:
            x, xs = random_shift(x, shift, gen, return_shift=True)
        with torch.set_grad_enabled(backbone_grad and torch.is_grad_enabled()):
            pred, logits = self.backbone.net(x, xs, with_logits=True)
        with torch.no_grad():
            xp = self._input(d.prev[i])
            ps = None
            if shift:
                xp, ps = random_shift(xp, shift, gen, return_shift=True)
            prev = self.backbone.net(xp, ps)
        aux = self._perception_loss(pred, logits, d.labels[d.row[i]], x, xs)
        state = d.state[idx].clone()
        state[:, list(BACKBONE_SLOTS["obj"])] = pred[:, self.obj:self.obj + 3]
        state[:, list(BACKBONE_SLOTS["goal"])] = pred[:, self.goal:self.goal + 3]
        state[:, list(PREVIOUS_OBJ)] = prev[:, self.obj:self.obj + 3]
        b = d.windows.batch(idx, gen if gen is not None else torch.Generator().manual_seed(0), 0.0)
        bc = chunk_loss(self.policy(state, b["instruction"]), b["actions"], b["mask"])
        return {"bc": bc, "aux": aux, "total": c.policy_weight * bc + c.aux_weight * aux}

    def _replay_loss(self, rows: np.ndarray, shift: int, gen: torch.Generator) -> torch.Tensor:
        """The backbone's own perception loss (its training's, heatmap term included) on rehearsal frames ``rows``."""
        r = self.replay
        x = frames_to_input(r.rgb[rows], None if r.depth is None else r.depth[rows], self.bcfg)
        xs = None
        if shift:
            x, xs = random_shift(x, shift, gen, return_shift=True)
        pred, logits = self.backbone.net(x, xs, with_logits=True)
        return self._perception_loss(pred, logits, r.labels[rows], x, xs)

    def _perception_loss(self, pred: torch.Tensor, logits: torch.Tensor, true: torch.Tensor, x: torch.Tensor,
                         xs: torch.Tensor | None) -> torch.Tensor:
        """The backbone's own training loss on input ``x`` (shift ``xs``): readout, plus the heatmap term."""
        loss = perception_loss(pred, true, self.bcfg, self.backbone.std)
        if self.bcfg.points and self.config.heatmap > 0:
            loss = loss + self.config.heatmap * heatmap_loss(logits, true, self.bcfg, tuple(x.shape[-2:]), xs)
        return loss

    def losses(self, idx: torch.Tensor) -> dict[str, float]:
        """The losses of windows ``idx`` without shift, in eval mode (the first paraphrase of each instruction
        draw is seeded, so a fixed batch gives fixed losses)."""
        self.policy.eval()
        self.backbone.net.eval()
        with torch.no_grad():
            out = self._losses(idx, 0, None)
        return {k: float(v) for k, v in out.items()}

    def step(self, idx: torch.Tensor | None = None) -> dict[str, float]:
        """One optimiser step on windows ``idx`` (default: a random batch); returns its losses."""
        c = self.config
        if idx is None:
            idx = torch.randint(0, len(self.data), (c.batch,), generator=self.gen)
        warm = self.steps_done < c.policy_warmup
        train_backbone = not warm
        train_policy = c.policy_weight > 0
        self.policy.train()
        self.backbone.net.train()
        out = self._losses(idx, c.shift, self.gen, backbone_grad=not warm)
        loss = out["total"] if not warm else c.policy_weight * out["bc"]
        if self.replay is not None and train_backbone:
            rows = torch.randint(0, len(self.replay), (c.replay_batch,), generator=self.gen).numpy()
            out["replay"] = self._replay_loss(rows, c.shift, self.gen)
            loss = loss + c.replay_weight * out["replay"]
        if not torch.isfinite(loss):
            raise FinetuneError(f"the joint loss became {float(loss)} at step {self.steps_done}; lower lr (now {c.lr})")
        self.opt_b.zero_grad(set_to_none=True)
        self.opt_p.zero_grad(set_to_none=True)
        loss.backward()
        f = self.factor(min(self.steps_done, c.steps - 1))
        for opt, lr, on, params in ((self.opt_b, c.lr, train_backbone, self.backbone.net.parameters()),
                                    (self.opt_p, c.policy_lr, train_policy, self.policy.parameters())):
            if on:
                torch.nn.utils.clip_grad_norm_(params, c.grad_clip)
                for g in opt.param_groups:
                    g["lr"] = lr * f
                opt.step()
        self.steps_done += 1
        return {k: float(v.detach()) for k, v in out.items()}


def _fingerprint(parts: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _existing(out: Path) -> dict[str, Any] | None:
    from vlapro_envs.policies.perception import load_perception

    if not (out / "perception.json").is_file():
        return None
    return dict(load_perception(out).info.get("finetuned") or {"fingerprint": None})


def finetune_perception(
    root: str | Path,
    out: str | Path,
    *,
    frames: str | Path | None = None,
    test_frames: str | Path | None = None,
    replay_frames: str | Path | None = None,
    config: FinetuneConfig | None = None,
    perception: Any = "default",
    policy: str | Path | None = None,
    track: str = "paper",
    quick: bool = True,
    build: Any = None,
    instruction_embedder: str = "minilm",
    overwrite: bool = False,
    progress: bool = True,
    command: str = "",
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Fine-tune ``perception`` through the policy's loss on the demos of the build of ``track`` (module doc).

    Args:
        root: the build's root: its demos are ``root/datasets[-quick]`` (recorded there where missing).
        out: the fine-tuned backbone's folder (:func:`save_perception`'s format, ``eval.json`` beside it).
        frames: the demos' frame dataset (default ``<out>-frames``; written where missing, kept on a rerun).
        test_frames: a frame dataset whose ``test`` role is the held-out set (``artifacts/perception/frames128``
            for the shipped backbone's card); ``None``: no accuracy is measured.
        replay_frames: a frame dataset whose ``train`` role is rehearsed at every step (``config.replay_weight``;
            the parent's own training frames, ``artifacts/perception/frames128`` for the shipped backbone).
        config: :class:`FinetuneConfig`; perception: the parent (``"default"``, a folder).
        policy: the policy to start from (a :func:`save_policy` folder, e.g. a pixel run's ``policy``);
            ``None``: a fresh :class:`BasePolicy` (the build's config), its normaliser fitted on the windows'
            true states with the privileged slots zeroed.
        track, quick: which build's tasks and demos (:meth:`.pipeline.PipelineConfig.for_track`); ``build``: a
            :class:`.pipeline.PipelineConfig` in their place (its tasks, demos and policy config).
        instruction_embedder: the policy's instruction embedder by name (:mod:`.embedders`).
        overwrite: replace a model fine-tuned with other settings; command: recorded in the metadata.
        callback: ``callback(step, losses)`` every ``log_every`` steps.

    Returns a summary: the out folder, whether it was kept, the metadata (log, CPU and wall seconds...), the
    accuracy and the fine-tuned ``model`` (not when kept).
    """
    from vlapro_envs.policies.base import InstructionEncoder, load_policy
    from vlapro_envs.policies.frame_shards import load_frames
    from vlapro_envs.policies.perception import evaluate_perception, save_perception
    from vlapro_envs.storage import dumps_json

    from .demo_frames import record_demo_frames
    from .demo_load import load_demos
    from .demo_perceive import backbone as resolve_backbone
    from .embedders import resolve_embedder
    from .pipeline import PipelineConfig, datasets_dir, record_build_demos, task_instructions

    cfg = FinetuneConfig() if config is None else config
    if not isinstance(cfg, FinetuneConfig):
        raise FinetuneError(f"config must be a FinetuneConfig, got {type(cfg).__name__}")
    root, out = Path(root).expanduser(), Path(out).expanduser()
    frames_dir = Path(frames).expanduser() if frames is not None else out.with_name(out.name + "-frames")
    parent, parent_name, parent_sha = resolve_backbone(perception)
    policy_sha = None
    if policy is not None:
        if not (Path(policy) / "model.safetensors").is_file():
            raise FinetuneError(f"policy {str(policy)!r} is not a policy folder (no model.safetensors)")
        policy_sha = hashlib.sha256((Path(policy) / "model.safetensors").read_bytes()).hexdigest()
    if (replay_frames is None) != (cfg.replay_weight == 0):
        raise FinetuneError(f"replay_weight is {cfg.replay_weight} and replay_frames is {replay_frames!r}: give both "
                            "(--replay-weight W > 0 --replay-frames DIR) or neither")
    replay_index = None
    if replay_frames is not None:
        from vlapro_envs.policies.frame_shards import read_index

        replay_index = hashlib.sha256(json.dumps(read_index(Path(replay_frames)), sort_keys=True).encode()).hexdigest()
    if build is not None and not isinstance(build, PipelineConfig):
        raise FinetuneError(f"build must be None or a PipelineConfig, got {type(build).__name__}")
    which: dict[str, Any] = {"track": track} if build is None else {"build": build.to_dict()}
    if build is None:  # the build is its track and preset
        build = PipelineConfig.for_track(track, quick=quick)
    seen, pre, _ = build.resolved()
    tasks = [*pre, *seen]
    datasets = datasets_dir(root, quick)
    fingerprint = _fingerprint({"config": cfg.to_dict(), "parent": parent_sha, "policy": policy_sha, "tasks": tasks,
                                **which, "quick": quick, "embedder": instruction_embedder,
                                **({} if replay_index is None else {"replay": replay_index})})
    have = None if overwrite else _existing(out)
    if have is not None:
        if have.get("fingerprint") == fingerprint:
            return {"out": out, "kept": True, "finetuned": have}
        raise FinetuneExistsError(f"{out}: holds a backbone fine-tuned with other settings (or another model); pass "
                                  "overwrite=True (--overwrite) to replace it, or choose another out")
    if out.exists() and not (out / "perception.json").is_file() and any(out.iterdir()) and not overwrite:
        raise FinetuneExistsError(f"{out}: is a folder that holds no backbone; choose an empty or new out")
    record_build_demos(build, datasets, progress=progress)
    record_demo_frames(tasks, datasets, frames_dir, perception=parent, progress=progress)
    data_frames = load_frames(frames_dir)
    episodes = [ep for t in sorted(tasks) for ep in load_demos(t, datasets)]
    encoder = InstructionEncoder(resolve_embedder(instruction_embedder))
    torch.manual_seed(cfg.seed)
    pol = load_policy(policy) if policy is not None else BasePolicy(build.policy)
    model = Perception(parent.config, copy.deepcopy(parent.net), parent.log, parent.info)
    data = joint_data(data_frames, episodes, model, encoder, task_instructions(tasks), pol.config.horizon)
    if policy is None:  # the recorded states (true object and goal), privileged slots zeroed
        pol.fit_normalizer(data.state.numpy())
    replay = None if replay_frames is None else replay_data(load_frames(replay_frames, role="train"), model)
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        trainer = JointTrainer(model, pol, data, cfg, replay)
        fixed = torch.randint(0, len(data), (256,), generator=torch.Generator().manual_seed(cfg.seed + 1))
        before = trainer.losses(fixed)
        log: list[dict[str, float]] = []
        acc: dict[str, list[float]] = {}
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, desc="fine-tune backbone", unit="step", dynamic_ncols=True, file=sys.stderr)
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        for step in range(cfg.steps):
            for k, v in trainer.step().items():
                acc.setdefault(k, []).append(v)
            if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
                log.append({"step": step + 1, **{k: float(np.mean(v)) for k, v in acc.items()}})
                acc = {}
                if bar is not None:
                    bar.set_postfix(bc=f"{log[-1]['bc']:.4f}", aux=f"{log[-1]['aux']:.3f}")
                if callback is not None:
                    callback(step + 1, log[-1])
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        cpu_s, wall_s = time.process_time() - t_cpu, time.perf_counter() - t_wall
        after = trainer.losses(fixed)
    finally:
        torch.set_num_threads(threads)
    model.net.eval()
    accuracy = None
    if test_frames is not None:
        test = load_frames(test_frames, role="test")
        accuracy = {"parent": evaluate_perception(parent, test), "finetuned": evaluate_perception(model, test),
                    "frames": _portable(test_frames)}
    model.info = {**parent.info, "finetuned": {
        "fingerprint": fingerprint, "parent": parent_name if parent_name != "default" else "default (shipped)",
        "parent_sha256": parent_sha, "demos": _portable(datasets), "frames": _portable(frames_dir), "tasks": tasks,
        "track": track, "quick": quick, "windows": len(data), "frames_count": int(len(data_frames["rgb"])),
        "policy_init": None if policy is None else {"path": _portable(policy), "sha256": policy_sha},
        "instruction_embedder": instruction_embedder, "config": cfg.to_dict(), "command": command,
        "replay": None if replay is None else {"frames": _portable(replay_frames), "count": len(replay),
                                               "index_sha256": replay_index},
        "cpu_s": round(cpu_s, 1), "wall_s": round(wall_s, 1), "threads": cfg.threads,
        "fixed_batch_losses": {"before": before, "after": after}, "log": log}}
    files = {FINETUNE_EVAL: dumps_json({"finetuned": model.info["finetuned"], "accuracy": accuracy})}
    save_perception(model, out, files=files)
    return {"out": out, "kept": False, "finetuned": model.info["finetuned"], "accuracy": accuracy, "model": model}


def format_finetune(result: Mapping[str, Any]) -> str:
    """:func:`finetune_perception`'s result in a few lines: the run, and the held-out accuracy of parent and child."""
    f = result["finetuned"]
    if result["kept"]:
        return f"kept {result['out']} (fine-tuned with these settings already; --overwrite to redo)"
    loss = f["fixed_batch_losses"]
    lines = [f"fine-tuned {f['parent']} ({f['parent_sha256'][:12]}) on {f['windows']} windows of {len(f['tasks'])} tasks: "
             f"{f['config']['steps']} steps in {f['wall_s']} s wall, {f['cpu_s']} s CPU; fixed-batch BC loss "
             f"{loss['before']['bc']:.4f} -> {loss['after']['bc']:.4f}, perception loss {loss['before']['aux']:.3f} -> "
             f"{loss['after']['aux']:.3f}"]
    acc = result.get("accuracy")
    if acc:
        lines += ["| target | condition | parent median (cm) | fine-tuned median (cm) |", "|---|---|---|---|"]
        for t, row in acc["finetuned"]["targets"].items():
            par = acc["parent"]["targets"][t]
            lines.append(f"| {t} | all | {par['median']:.2f} | {row['median']:.2f} |")
            lines += [f"| {t} | {v} | {par['per_visual'][v]:.2f} | {m:.2f} |"
                      for v, m in row.get("per_visual", {}).items() if v in ("clean", "medium")]
    lines.append(f"saved to {result['out']} (eval.json beside the weights)")
    return "\n".join(lines)


def _portable(path: Any) -> str:
    """A path as the metadata records it: relative to the working folder when inside it (no machine paths)."""
    p = Path(path).expanduser()
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return p.name
