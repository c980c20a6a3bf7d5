"""The perception backbone: a spatial-softmax keypoint ResNet on RGB-D that regresses the scene's labels from one frame.

The architecture is robomimic's visual encoder trained from scratch (Mandlekar et al. 2021; the
encoder of Diffusion Policy): a residual convolutional trunk with GroupNorm, a 1x1 convolution to
``keypoints`` maps and their spatial soft-argmax (Levine et al. 2016), so positions reach the
head as image coordinates. With depth among the inputs (``inputs="rgbd"`` or ``"depth"``) each
keypoint also carries the expected depth under its attention, a 3-D point like DP3's point-cloud
input, which the texture and colour axes of :mod:`vlapro_envs.visual` leave untouched. A global
average pool of the trunk joins the keypoints; an MLP reads both and regresses the
:attr:`PerceptionConfig.targets` (object, goal and hand xyz, gripper opening...), standardised
over the training frames. Training uses DrQ's random shift (Kostrikov et al. 2020,
:func:`~vlapro_envs.policies.vision.random_shift`) and Adam.

:func:`train_perception` trains it on frames of :func:`~vlapro_envs.policies.frame_shards.load_frames`;
:func:`evaluate_perception` gives the median error per target (in cm), overall, per task and per
visual condition, beside a baseline that predicts the training mean; :func:`save_perception` /
:func:`load_perception` store it through :mod:`vlapro_envs.checkpoint` (JSON + safetensors).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import nn

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError, check_int, check_number

from .errors import PolicyInputError
from .frame_shards import DEPTH_SCALE
from .vision import random_shift

__all__ = ["PerceptionConfig", "PerceptionNet", "Perception", "TARGET_DIMS", "INPUTS", "PERCEPTION_FORMAT",
           "train_perception", "evaluate_perception", "save_perception", "load_perception", "frames_to_input",
           "inference_ms"]

TARGET_DIMS = {"obj": 3, "goal": 3, "hand": 3, "grip": 1, "obj2": 3, "hand2": 3, "grip2": 1, "contact": 1}
"""Label columns the backbone can regress, and their widths."""
INPUTS = ("rgb", "depth", "rgbd")
PERCEPTION_FORMAT = "vlapro-perception/1"


@dataclass(frozen=True)
class PerceptionConfig:
    """The backbone and its training recipe.

    Attributes:
        inputs: ``"rgbd"`` (default), ``"rgb"`` or ``"depth"``.
        targets: label columns to regress (:data:`TARGET_DIMS`).
        width: channels of the first stage (the second has twice as many).
        keypoints: spatial-softmax keypoints.
        hidden: the head's hidden width.
        depth_max: metres; depth is clipped there and scaled to [0, 1].
        steps, batch, lr, weight_decay: Adam's training run.
        shift: DrQ's random-shift padding in pixels (0: off).
        seed: initialisation, batches and shifts.
    """

    inputs: str = "rgbd"
    targets: tuple[str, ...] = ("obj", "goal", "hand", "grip")
    width: int = 32
    keypoints: int = 32
    hidden: int = 256
    depth_max: float = 3.0
    steps: int = 3000
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    shift: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "targets", tuple(self.targets))
        if self.inputs not in INPUTS:
            raise ConfigError("PerceptionConfig.inputs", self.inputs, f"must be one of {list(INPUTS)}")
        bad = [t for t in self.targets if t not in TARGET_DIMS]
        if bad or not self.targets or len(set(self.targets)) != len(self.targets):
            raise ConfigError("PerceptionConfig.targets", list(self.targets), f"must be distinct names among {list(TARGET_DIMS)}")
        for name, low in (("width", 4), ("keypoints", 1), ("hidden", 8), ("steps", 0), ("batch", 1), ("shift", 0),
                          ("seed", 0)):
            check_int(f"PerceptionConfig.{name}", getattr(self, name), low=low)
        check_number("PerceptionConfig.depth_max", self.depth_max, low=0.0, low_open=True)
        check_number("PerceptionConfig.lr", self.lr, low=0.0, low_open=True, high=1.0)
        check_number("PerceptionConfig.weight_decay", self.weight_decay, low=0.0, high=1.0)

    @property
    def channels(self) -> int:
        return {"rgb": 3, "depth": 1, "rgbd": 4}[self.inputs]

    @property
    def out_dim(self) -> int:
        return sum(TARGET_DIMS[t] for t in self.targets)

    @classmethod
    def from_dict(cls, data: Any) -> "PerceptionConfig":
        return from_dict(cls, data, convert={"targets": tuple})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["targets"] = list(self.targets)
        return d


class _Block(nn.Module):
    """ResNet's basic block (two 3x3 convolutions and the identity), GroupNorm in place of BatchNorm."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.GroupNorm(8, c), nn.ReLU(),
                                  nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.GroupNorm(8, c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.body(x))


def _down(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 2, 1, bias=False), nn.GroupNorm(8, cout), nn.ReLU())


class PerceptionNet(nn.Module):
    """(N, C, H, W) float frames in [0, 1] (depth last when present) -> (N, out_dim) standardised targets."""

    def __init__(self, config: PerceptionConfig) -> None:
        super().__init__()
        w, k = config.width, config.keypoints
        self.config = config
        self.trunk = nn.Sequential(_down(config.channels, w), _Block(w), _down(w, 2 * w), _Block(2 * w), _Block(2 * w))
        self.to_keypoints = nn.Conv2d(2 * w, k, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.has_depth = config.inputs != "rgb"
        feats = 2 * k + (k if self.has_depth else 0) + 2 * w
        self.head = nn.Sequential(nn.Linear(feats, config.hidden), nn.ReLU(), nn.Linear(config.hidden, config.hidden),
                                  nn.ReLU(), nn.Linear(config.hidden, config.out_dim))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The keypoints (x, y and, with depth, their expected depth) and the pooled trunk: (N, F)."""
        maps = self.trunk(x)
        n, _, h, w = maps.shape
        logits = self.to_keypoints(maps).flatten(2) / self.log_temperature.exp()
        attn = torch.softmax(logits, dim=-1)  # (N, K, h*w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid_x, grid_y = xs.repeat(h), ys.repeat_interleave(w)
        parts = [attn @ grid_x, attn @ grid_y]
        if self.has_depth:
            depth = nn.functional.adaptive_avg_pool2d(x[:, -1:], (h, w)).flatten(1)  # (N, h*w)
            parts.append((attn * depth[:, None]).sum(-1))
        parts.append(maps.mean((2, 3)))
        return torch.cat(parts, dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def frames_to_input(rgb: Any, depth: Any, config: PerceptionConfig) -> torch.Tensor:
    """Stored frames -> the network's (N, C, H, W) float input: ``rgb`` uint8 (N, H, W, 3),
    ``depth`` uint16 millimetres (N, H, W) (or None when ``config.inputs == "rgb"``)."""
    parts = []
    n = None
    if config.inputs != "depth":
        r = torch.as_tensor(np.asarray(rgb))
        if r.dim() != 4 or r.shape[-1] != 3 or r.dtype != torch.uint8:
            raise PolicyInputError(f"rgb must be uint8 (N, H, W, 3), got {tuple(r.shape)} {r.dtype}")
        parts.append(r.permute(0, 3, 1, 2).float() / 255.0)
        n = r.shape[0]
    if config.inputs != "rgb":
        if depth is None:
            raise PolicyInputError(f"inputs={config.inputs!r} needs depth frames; the dataset has none "
                                   "(generate it with depth, or train with inputs='rgb')")
        d = torch.as_tensor(np.asarray(depth).astype(np.float32))
        if d.dim() != 3 or (n is not None and d.shape[0] != n):
            raise PolicyInputError(f"depth must be (N, H, W) beside rgb's N, got {tuple(d.shape)}")
        parts.append((d / DEPTH_SCALE / config.depth_max).clamp(0.0, 1.0)[:, None])
    return torch.cat(parts, dim=1).contiguous()


def _targets(frames: Mapping[str, Any], targets: tuple[str, ...]) -> np.ndarray:
    missing = [t for t in targets if t not in frames]
    if missing:
        raise PolicyInputError(f"the frames lack the label columns {missing} (they have {sorted(frames)})")
    return np.concatenate([np.asarray(frames[t], dtype=np.float32).reshape(len(frames[t]), -1) for t in targets], 1)


class Perception:
    """A trained backbone: :meth:`predict` reads labels from frames, in metres (``grip`` in [0, 1]).

    ``mean`` / ``std``: the training targets' statistics (the net regresses standardised targets);
    ``log``: training loss per 50 steps; ``info``: what it was trained on and measured.
    """

    def __init__(self, config: PerceptionConfig, net: PerceptionNet | None = None, mean: Any = None, std: Any = None,
                 log: list[dict[str, float]] | None = None, info: dict[str, Any] | None = None) -> None:
        self.config = config
        self.net = net if net is not None else PerceptionNet(config)
        d = config.out_dim
        self.mean = torch.zeros(d) if mean is None else torch.as_tensor(mean, dtype=torch.float32)
        self.std = torch.ones(d) if std is None else torch.as_tensor(std, dtype=torch.float32)
        self.log = list(log or [])
        self.info = dict(info or {})

    @torch.no_grad()
    def predict(self, rgb: Any, depth: Any = None, *, batch: int = 256) -> dict[str, np.ndarray]:
        """``{target: (N, dim) array}`` read from ``rgb`` uint8 (N, H, W, 3) and ``depth`` uint16 mm (N, H, W)."""
        self.net.eval()
        n = len(rgb if rgb is not None else depth)
        outs = []
        for i in range(0, n, batch):
            x = frames_to_input(None if rgb is None else rgb[i:i + batch], None if depth is None else depth[i:i + batch],
                                self.config)
            outs.append(self.net(x) * self.std + self.mean)
        y = torch.cat(outs).numpy()
        out, j = {}, 0
        for t in self.config.targets:
            out[t] = y[:, j:j + TARGET_DIMS[t]]
            j += TARGET_DIMS[t]
        return out


def train_perception(frames: Mapping[str, Any], config: PerceptionConfig | None = None, *,
                     callback: Callable[[int, float], None] | None = None) -> Perception:
    """Train a backbone on ``frames`` (the dict of :func:`~vlapro_envs.policies.frame_shards.load_frames`).

    ``callback(step, loss)`` runs every 50 steps and after the last. Deterministic for a seed on one thread.
    """
    cfg = config or PerceptionConfig()
    torch.manual_seed(cfg.seed)
    model = Perception(cfg)
    y = torch.as_tensor(_targets(frames, cfg.targets))
    model.mean, model.std = y.mean(0), y.std(0).clamp_min(1e-4)
    y = (y - model.mean) / model.std
    rgb = None if cfg.inputs == "depth" else np.asarray(frames["rgb"])
    depth = None if cfg.inputs == "rgb" else frames.get("depth")
    n = len(y)
    opt = torch.optim.AdamW(model.net.parameters(), cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(cfg.steps, 1))
    gen = torch.Generator().manual_seed(cfg.seed)
    model.net.train()
    t0, running = time.process_time(), []
    for step in range(cfg.steps):
        idx = torch.randint(0, n, (cfg.batch,), generator=gen).numpy()
        x = frames_to_input(None if rgb is None else rgb[idx], None if depth is None else depth[idx], cfg)
        x = random_shift(x, cfg.shift, gen)
        loss = (model.net(x) - y[idx]).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        running.append(float(loss.detach()))
        if (step + 1) % 50 == 0 or step + 1 == cfg.steps:
            model.log.append({"step": step + 1, "loss": float(np.mean(running))})
            running = []
            if callback is not None:
                callback(step + 1, model.log[-1]["loss"])
    model.info.update(train_frames=int(n), cpu_s=round(time.process_time() - t0, 1), threads=torch.get_num_threads())
    model.net.eval()
    return model


def _median_cm(pred: np.ndarray, true: np.ndarray) -> float:
    return float(np.median(np.linalg.norm(pred - true, axis=1)) * 100.0)


def evaluate_perception(model: Perception, frames: Mapping[str, Any], *, baseline_mean: Mapping[str, Any] | None = None
                        ) -> dict[str, Any]:
    """Median error of each target on ``frames`` (cm for positions; ``grip``/``contact`` in their own units x 100),
    overall, per task and per visual condition, beside the baseline that predicts ``baseline_mean``
    (default: the model's training mean)."""
    pred = model.predict(frames.get("rgb"), frames.get("depth"))
    names = list(frames.get("task_names", []))
    visuals = list((frames.get("index") or {}).get("visuals", {}))
    out: dict[str, Any] = {"frames": int(len(frames["rgb"])), "targets": {}}
    j = 0
    for t in model.config.targets:
        dim = TARGET_DIMS[t]
        true = np.asarray(frames[t], dtype=np.float32).reshape(-1, dim)
        base = (np.asarray(baseline_mean[t], dtype=np.float32) if baseline_mean is not None
                else model.mean[j:j + dim].numpy())
        j += dim
        row = {"median": _median_cm(pred[t], true), "baseline": _median_cm(np.broadcast_to(base, true.shape), true)}
        if "task" in frames and names:
            row["per_task"] = {names[k]: _median_cm(pred[t][frames["task"] == k], true[frames["task"] == k])
                               for k in np.unique(frames["task"])}
        if "visual" in frames and visuals:
            row["per_visual"] = {visuals[k]: _median_cm(pred[t][frames["visual"] == k], true[frames["visual"] == k])
                                 for k in np.unique(frames["visual"])}
        out["targets"][t] = row
    return out


def inference_ms(model: Perception, size: int, *, repeats: int = 50) -> float:
    """Milliseconds per frame, one frame at a time, on one thread (the median of ``repeats``)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x = torch.rand(1, model.config.channels, size, size)
        model.net.eval()
        times = []
        with torch.no_grad():
            for _ in range(repeats + 5):
                t0 = time.perf_counter()
                model.net(x)
                times.append(time.perf_counter() - t0)
        return float(np.median(times[5:]) * 1000.0)
    finally:
        torch.set_num_threads(threads)


def save_perception(model: Perception, path: str | Path) -> Path:
    """Write ``model`` to folder ``path`` atomically: ``perception.json`` + ``perception.safetensors``."""
    from vlapro_envs.checkpoint import save_checkpoint

    tensors = {f"net.{k}": v for k, v in model.net.state_dict().items()}
    tensors.update(mean=model.mean, std=model.std)
    meta = {"config": model.config.to_dict(), "log": model.log, "info": model.info}
    return save_checkpoint(path, format=PERCEPTION_FORMAT, meta=meta, tensors=tensors, meta_file="perception.json",
                           weights_file="perception.safetensors")


def load_perception(path: str | Path) -> Perception:
    """Read a :func:`save_perception` folder back (a :class:`ConfigError` names what is wrong with it)."""
    from vlapro_envs.checkpoint import load_checkpoint

    meta, tensors = load_checkpoint(path, format=PERCEPTION_FORMAT, meta_file="perception.json",
                                    weights_file="perception.safetensors",
                                    error=lambda msg: ConfigError("perception checkpoint", str(path), msg))
    config = PerceptionConfig.from_dict(meta["config"])
    net = PerceptionNet(config)
    net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")}, strict=True)
    net.eval()
    return Perception(config, net, tensors["mean"], tensors["std"], meta.get("log"), meta.get("info"))
