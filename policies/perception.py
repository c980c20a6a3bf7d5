"""The perception backbone: a spatial-softmax keypoint ResNet on RGB-D that reads the scene's labels from one frame.

The architecture is robomimic's visual encoder trained from scratch (Mandlekar et al. 2021; the
encoder of Diffusion Policy): a residual convolutional trunk with GroupNorm, a 1x1 convolution to
keypoint maps and their spatial soft-argmax (Levine et al. 2016), so positions come out as image
coordinates. Two readouts (:attr:`PerceptionConfig.readout`):

* ``"camera"`` (default): one keypoint per position target (object, goal, hand...), on maps at
  half the input's resolution (the trunk's coarse stage upsampled onto its fine one, as a feature
  pyramid does). Each keypoint's expected pixel and its expected depth (the frame's depth under the
  attention plus a learned offset to the target's centre) are back-projected through the frames'
  calibrated camera (:class:`~vlapro_envs.rendering.CameraGeometry`) to a world point, so the net
  learns to find the target in the image, not the camera's geometry; the loss is the world
  error. The texture and colour axes of :mod:`vlapro_envs.visual` leave the depth untouched.
* ``"mlp"``: ``keypoints`` free keypoints (x, y and, with depth, their depth) and the trunk's pool
  into an MLP that regresses every target, standardised (the first recipe, kept as an ablation).

Scalar targets (gripper opening, contact) come from an MLP on the pooled trunk and the keypoints in
both. Training uses DrQ's random shift (Kostrikov et al. 2020,
:func:`~vlapro_envs.policies.vision.random_shift`; with the camera readout the keypoints are
shifted back by the same pixels) and AdamW with a cosine schedule.

:func:`train_perception` trains it on frames of :func:`~vlapro_envs.policies.frame_shards.load_frames`;
:func:`evaluate_perception` gives the median error per target (in cm), overall, per task and per
visual condition, beside a baseline that predicts the training mean; :func:`save_perception` /
:func:`load_perception` store it through :mod:`vlapro_envs.checkpoint` (JSON + safetensors).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import nn

from vlapro_envs.config import from_dict
from vlapro_envs.errors import ConfigError, check_int, check_number
from vlapro_envs.rendering import CameraGeometry

from .errors import PolicyInputError
from .frame_shards import DEPTH_SCALE
from .vision import random_shift

__all__ = ["PerceptionConfig", "PerceptionNet", "Perception", "TARGET_DIMS", "POSITIONS", "INPUTS", "READOUTS",
           "PERCEPTION_FORMAT", "backproject", "perception_loss", "heatmap_loss",
           "train_perception", "evaluate_perception", "save_perception", "load_perception", "default_perception",
           "DEFAULT_PERCEPTION", "frames_to_input",
           "inference_ms"]

TARGET_DIMS = {"obj": 3, "goal": 3, "hand": 3, "grip": 1, "obj2": 3, "hand2": 3, "grip2": 1, "contact": 1}
"""Label columns the backbone can regress, and their widths."""
POSITIONS = ("obj", "goal", "hand", "obj2", "hand2")
"""The targets that are world points (the camera readout finds each as a keypoint)."""
INPUTS = ("rgb", "depth", "rgbd")
READOUTS = ("camera", "mlp")
PERCEPTION_FORMAT = "vlapro-perception/2"
DEFAULT_PERCEPTION = "data/perception"
"""Where the shipped backbone lies inside the ``vlapro_envs`` package (its card: ``CARD.md`` beside it)."""


@dataclass(frozen=True)
class PerceptionConfig:
    """The backbone and its training recipe.

    Attributes:
        inputs: ``"rgbd"`` (default), ``"rgb"`` or ``"depth"``.
        readout: ``"camera"`` (default: position targets as keypoints back-projected through
            ``camera``; needs depth) or ``"mlp"`` (every target regressed by an MLP).
        camera: the frames' :class:`~vlapro_envs.rendering.CameraGeometry` as a dict (``to_dict``);
            :func:`train_perception` takes it from the dataset's index.
        targets: label columns to regress (:data:`TARGET_DIMS`).
        width: channels of the first stage (the second has twice as many).
        keypoints: spatial-softmax keypoints.
        hidden: the head's hidden width.
        depth_max: metres; depth is clipped there and scaled to [0, 1].
        steps, batch, lr, weight_decay: Adam's training run.
        shift: DrQ's random-shift padding in pixels (0: off).
        heatmap: weight of :func:`heatmap_loss` beside the world error (camera readout; 0: off).
        seed: initialisation, batches and shifts.
    """

    inputs: str = "rgbd"
    readout: str = "camera"
    camera: Mapping[str, Any] | None = None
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
    heatmap: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "targets", tuple(self.targets))
        if self.inputs not in INPUTS:
            raise ConfigError("PerceptionConfig.inputs", self.inputs, f"must be one of {list(INPUTS)}")
        if self.readout not in READOUTS:
            raise ConfigError("PerceptionConfig.readout", self.readout, f"must be one of {list(READOUTS)}")
        if self.readout == "camera" and self.inputs == "rgb":
            raise ConfigError("PerceptionConfig.readout", self.readout, "the camera readout needs depth: inputs "
                              "'rgbd' or 'depth' (or readout='mlp' for RGB alone)")
        if self.camera is not None:
            object.__setattr__(self, "camera", CameraGeometry.from_dict(self.camera).to_dict())
        bad = [t for t in self.targets if t not in TARGET_DIMS]
        if bad or not self.targets or len(set(self.targets)) != len(self.targets):
            raise ConfigError("PerceptionConfig.targets", list(self.targets), f"must be distinct names among {list(TARGET_DIMS)}")
        for name, low in (("width", 4), ("keypoints", 1), ("hidden", 8), ("steps", 0), ("batch", 1), ("shift", 0),
                          ("seed", 0)):
            check_int(f"PerceptionConfig.{name}", getattr(self, name), low=low)
        check_number("PerceptionConfig.depth_max", self.depth_max, low=0.0, low_open=True)
        check_number("PerceptionConfig.heatmap", self.heatmap, low=0.0)
        check_number("PerceptionConfig.lr", self.lr, low=0.0, low_open=True, high=1.0)
        check_number("PerceptionConfig.weight_decay", self.weight_decay, low=0.0, high=1.0)

    @property
    def channels(self) -> int:
        return {"rgb": 3, "depth": 1, "rgbd": 4}[self.inputs]

    @property
    def out_dim(self) -> int:
        return sum(TARGET_DIMS[t] for t in self.targets)

    @property
    def points(self) -> tuple[str, ...]:
        """The targets the camera readout finds as keypoints (none with the MLP readout)."""
        return tuple(t for t in self.targets if t in POSITIONS) if self.readout == "camera" else ()

    @property
    def geometry(self) -> CameraGeometry:
        if self.camera is None:
            raise ConfigError("PerceptionConfig.camera", None, "the camera readout needs the frames' camera geometry "
                              "(train on a dataset whose index.json has 'camera', or pass it)")
        return CameraGeometry.from_dict(self.camera)

    @classmethod
    def from_dict(cls, data: Any) -> "PerceptionConfig":
        return from_dict(cls, data, convert={"targets": tuple})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["targets"] = list(self.targets)
        d["camera"] = None if self.camera is None else dict(self.camera)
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


def backproject(uvz: torch.Tensor, geometry: CameraGeometry) -> torch.Tensor:
    """(..., 3) of ``(u, v, depth)`` in the (cropped) frame -> (..., 3) world points: the inverse of
    :meth:`CameraGeometry.project <vlapro_envs.rendering.CameraGeometry.project>` (the pinhole model)."""
    u, v, z = uvz.unbind(-1)
    top, left = geometry.offset
    u, v = u + left, v + top
    if geometry.rotate180:
        u, v = geometry.size - 1 - u, geometry.size - 1 - v
    half, f = geometry.size / 2, geometry.focal
    cam = torch.stack([(u + 0.5 - half) * z / f, -(v + 0.5 - half) * z / f, -z], dim=-1)
    xmat = torch.as_tensor(geometry.xmat, dtype=uvz.dtype, device=uvz.device)
    return torch.as_tensor(geometry.pos, dtype=uvz.dtype, device=uvz.device) + cam @ xmat.T


def _soft_argmax(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(N, K, h, w) logits -> the attention (N, K, h*w) and its expected column and row in cells (N, K) each."""
    n, k, h, w = logits.shape
    attn = torch.softmax(logits.flatten(2), dim=-1)
    cols = torch.arange(w, device=logits.device, dtype=logits.dtype).repeat(h)
    rows = torch.arange(h, device=logits.device, dtype=logits.dtype).repeat_interleave(w)
    return attn, attn @ cols, attn @ rows


class PerceptionNet(nn.Module):
    """(N, C, H, W) float frames in [0, 1] (depth last when present) -> (N, out_dim) targets in their units
    (metres for positions). With ``shift`` (N, 2) (how far :func:`random_shift` moved each frame), the
    camera readout's keypoints are moved back before back-projection."""

    def __init__(self, config: PerceptionConfig) -> None:
        super().__init__()
        w = config.width
        self.config = config
        self.has_depth = config.inputs != "rgb"
        self.points = config.points
        self.scalars = tuple(t for t in config.targets if t not in self.points)
        self.fine = nn.Sequential(_down(config.channels, w), _Block(w))
        self.coarse = nn.Sequential(_down(w, 2 * w), _Block(2 * w), _Block(2 * w))
        d = config.out_dim
        self.register_buffer("mean", torch.zeros(d))
        self.register_buffer("std", torch.ones(d))
        if self.points:
            self.geometry = config.geometry
            self.lateral = nn.Conv2d(2 * w, w, 1)
            self.merge = _Block(w)
            self.heat = nn.Conv2d(w, len(self.points), 1)
            self.offset = nn.Conv2d(w, len(self.points), 1)  # metres from the visible surface to the target's point
            self.log_temperature = nn.Parameter(torch.zeros(len(self.points)))
            k = len(self.points)
            feats = 3 * k + 3 * w
        else:
            k = config.keypoints
            self.to_keypoints = nn.Conv2d(2 * w, k, 1)
            self.log_temperature = nn.Parameter(torch.zeros(()))
            feats = 2 * k + (k if self.has_depth else 0) + 2 * w
        out = d if not self.points else sum(TARGET_DIMS[t] for t in self.scalars)
        self.head = nn.Sequential(nn.Linear(feats, config.hidden), nn.ReLU(), nn.Linear(config.hidden, config.hidden),
                                  nn.ReLU(), nn.Linear(config.hidden, out)) if out else None

    def _depth(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """The frame's depth in metres at the maps' resolution: the nearest surface in each cell (a min-pool)."""
        depth = x[:, -1:] * self.config.depth_max
        return -nn.functional.adaptive_max_pool2d(-depth, size)[:, 0]

    def _mlp(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        maps = self.coarse(self.fine(x))
        n, _, h, w = maps.shape
        attn, col, row = _soft_argmax(self.to_keypoints(maps) / self.log_temperature.exp())
        parts = [col / max(w - 1, 1) * 2 - 1, row / max(h - 1, 1) * 2 - 1]
        if self.has_depth:
            parts.append((attn * self._depth(x, (h, w)).flatten(1)[:, None]).sum(-1) / self.config.depth_max)
        feats = torch.cat(parts + [maps.mean((2, 3))], dim=-1)
        return feats, self.head(feats) * self.std + self.mean

    def keypoints(self, x: torch.Tensor, shift: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The camera readout's ``(u, v, depth)`` per position target, (N, K, 3) in the unshifted frame's
        pixels and metres, the features the scalar head reads (N, F) and the keypoint maps' logits
        (N, K, h, w), before the temperature (what :func:`heatmap_loss` reads)."""
        fine = self.fine(x)
        coarse = self.coarse(fine)
        maps = self.merge(fine + nn.functional.interpolate(self.lateral(coarse), size=fine.shape[-2:], mode="bilinear",
                                                           align_corners=False))
        n, _, h, w = maps.shape
        logits = self.heat(maps)
        attn, col, row = _soft_argmax(logits / self.log_temperature.exp()[:, None, None])
        scale_x, scale_y = x.shape[-1] / w, x.shape[-2] / h
        u, v = (col + 0.5) * scale_x - 0.5, (row + 0.5) * scale_y - 0.5  # cells -> input pixels
        if shift is not None:
            u, v = u - shift[:, :1], v - shift[:, 1:]
        surface = self._depth(x, (h, w)).flatten(1)[:, None]  # (N, 1, h*w)
        depth = (attn * (surface + self.offset(maps).flatten(2))).sum(-1)
        uvz = torch.stack([u, v, depth], dim=-1)
        feats = torch.cat([torch.stack([u / x.shape[-1], v / x.shape[-2], depth / self.config.depth_max], -1).flatten(1),
                           coarse.mean((2, 3)), fine.mean((2, 3))], dim=-1)
        return uvz, feats, logits

    def forward(self, x: torch.Tensor, shift: torch.Tensor | None = None, *, with_logits: bool = False
                ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor | None]:
        """The targets (N, out_dim); with ``with_logits``, ``(targets, logits)``: the camera readout's
        keypoint logits (N, K, h, w) for :func:`heatmap_loss` (None with the MLP readout, which has no
        map per target). Nothing of a batch is kept on the module."""
        if not self.points:
            out = self._mlp(x)[1]
            return (out, None) if with_logits else out
        uvz, feats, logits = self.keypoints(x, shift)
        world = backproject(uvz, self.geometry)  # (N, K, 3)
        scal = self.head(feats) if self.head is not None else None
        out, p, q, j = [], 0, 0, 0
        for t in self.config.targets:
            dim = TARGET_DIMS[t]
            if t in self.points:
                out.append(world[:, p])
                p += 1
            else:
                out.append(scal[:, q:q + dim] * self.std[j:j + dim] + self.mean[j:j + dim])
                q += dim
            j += dim
        pred = torch.cat(out, dim=-1)
        return (pred, logits) if with_logits else pred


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

    ``mean`` / ``std``: the training targets' statistics (the MLP head regresses standardised
    targets); ``log``: training loss per 50 steps; ``info``: what it was trained on and measured.
    """

    def __init__(self, config: PerceptionConfig, net: PerceptionNet | None = None,
                 log: list[dict[str, float]] | None = None, info: dict[str, Any] | None = None) -> None:
        self.config = config
        self.net = net if net is not None else PerceptionNet(config)
        self.log = list(log or [])
        self.info = dict(info or {})

    @property
    def mean(self) -> torch.Tensor:
        return self.net.mean

    @property
    def std(self) -> torch.Tensor:
        return self.net.std

    @property
    def frame_shape(self) -> tuple[int, int] | None:
        """``(height, width)`` of the frames it reads (the camera's crop), when its camera is known."""
        if self.config.camera is None:
            return None
        g = self.config.geometry
        return (g.size, g.size) if g.crop is None else (g.crop[2], g.crop[3])

    @torch.no_grad()
    def predict(self, rgb: Any, depth: Any = None, *, batch: int = 256) -> dict[str, np.ndarray]:
        """``{target: (N, dim) array}`` read from ``rgb`` uint8 (N, H, W, 3) and ``depth`` uint16 mm (N, H, W)."""
        self.net.eval()
        n = len(rgb if rgb is not None else depth)
        outs = []
        for i in range(0, n, batch):
            x = frames_to_input(None if rgb is None else rgb[i:i + batch], None if depth is None else depth[i:i + batch],
                                self.config)
            outs.append(self.net(x))
        y = torch.cat(outs).numpy()
        out, j = {}, 0
        for t in self.config.targets:
            out[t] = y[:, j:j + TARGET_DIMS[t]]
            j += TARGET_DIMS[t]
        return out


def heatmap_loss(logits: torch.Tensor, true: torch.Tensor, config: PerceptionConfig, frame: tuple[int, int],
                 shift: torch.Tensor | None = None, sigma: float = 1.0) -> torch.Tensor:
    """Cross-entropy of each keypoint's map (N, K, h, w) against a Gaussian (``sigma`` cells) at the cell
    its target projects to (the heatmap loss of keypoint detectors; targets outside the frame are
    left out): it teaches where to look long before the soft-argmax's regression can."""
    n, k, h, w = logits.shape
    g = config.geometry
    cols = torch.arange(w, dtype=logits.dtype)
    rows = torch.arange(h, dtype=logits.dtype)
    terms = []
    for p, t in enumerate(config.points):
        j = _offset(config, t)
        uvz = torch.as_tensor(g.project(true[:, j:j + 3].detach().numpy()), dtype=logits.dtype)
        u, v = uvz[:, 0], uvz[:, 1]
        if shift is not None:
            u, v = u + shift[:, 0], v + shift[:, 1]
        cu, cv = (u + 0.5) * w / frame[1] - 0.5, (v + 0.5) * h / frame[0] - 0.5  # pixels -> cells
        inside = (cu >= 0) & (cu <= w - 1) & (cv >= 0) & (cv <= h - 1) & (uvz[:, 2] > 0)
        if not bool(inside.any()):
            continue
        target = torch.exp(-((rows[None, :, None] - cv[:, None, None]) ** 2 + (cols[None, None, :] - cu[:, None, None]) ** 2)
                           / (2 * sigma ** 2)).flatten(1)
        target = target / target.sum(1, keepdim=True).clamp_min(1e-12)
        ce = -(target * torch.log_softmax(logits[:, p].flatten(1), dim=-1)).sum(1)
        terms.append(ce[inside].mean())
    return torch.stack(terms).mean() if terms else logits.sum() * 0.0


def _offset(config: PerceptionConfig, target: str) -> int:
    j = 0
    for t in config.targets:
        if t == target:
            return j
        j += TARGET_DIMS[t]
    raise PolicyInputError(f"{target!r} is not among the targets {list(config.targets)}")


def perception_loss(pred: torch.Tensor, true: torch.Tensor, config: PerceptionConfig, std: torch.Tensor) -> torch.Tensor:
    """The training loss: the camera readout's world points by a Huber loss in centimetres (quadratic
    within 1 cm), every other target by its standardised squared error; the mean over targets."""
    terms, j = [], 0
    for t in config.targets:
        dim = TARGET_DIMS[t]
        if t in config.points:
            terms.append(nn.functional.smooth_l1_loss(pred[:, j:j + dim] * 100.0, true[:, j:j + dim] * 100.0, beta=1.0))
        else:
            terms.append(((pred[:, j:j + dim] - true[:, j:j + dim]) / std[j:j + dim]).pow(2).mean())
        j += dim
    return torch.stack(terms).mean()


def train_perception(frames: Mapping[str, Any], config: PerceptionConfig | None = None, *,
                     callback: Callable[[int, float], None] | None = None,
                     checkpoint: Callable[[Perception, int], None] | None = None, checkpoint_every: int = 1000
                     ) -> Perception:
    """Train a backbone on ``frames`` (the dict of :func:`~vlapro_envs.policies.frame_shards.load_frames`).

    The camera readout takes the camera from ``frames["index"]["camera"]`` when ``config.camera`` is
    None. ``callback(step, loss)`` runs every 50 steps and after the last; ``checkpoint(model, step)``
    every ``checkpoint_every`` steps (the model in eval mode; training resumes after it).
    Deterministic for a seed on one thread.
    """
    cfg = config or PerceptionConfig()
    if cfg.readout == "camera" and cfg.camera is None:
        camera = (frames.get("index") or {}).get("camera")
        if camera is None:
            raise PolicyInputError("the camera readout needs the frames' camera geometry: this dataset's index.json has "
                                   "no 'camera' (regenerate it with `vlapro frames`, or train with readout='mlp')")
        cfg = replace(cfg, camera=camera)
    torch.manual_seed(cfg.seed)
    model = Perception(cfg)
    y = torch.as_tensor(_targets(frames, cfg.targets))
    model.net.mean.copy_(y.mean(0))
    model.net.std.copy_(y.std(0).clamp_min(1e-4))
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
        x, shift = random_shift(x, cfg.shift, gen, return_shift=True)
        pred, logits = model.net(x, shift, with_logits=True)
        loss = perception_loss(pred, y[idx], cfg, model.std)
        if cfg.points and cfg.heatmap > 0:
            loss = loss + cfg.heatmap * heatmap_loss(logits, y[idx], cfg, tuple(x.shape[-2:]), shift)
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
        if checkpoint is not None and (step + 1) % checkpoint_every == 0 and step + 1 < cfg.steps:
            model.info.update(train_frames=int(n), cpu_s=round(time.process_time() - t0, 1), steps_done=step + 1)
            model.net.eval()
            checkpoint(model, step + 1)
            model.net.train()
    model.info.update(train_frames=int(n), cpu_s=round(time.process_time() - t0, 1), threads=torch.get_num_threads(),
                      camera_name=((frames.get("index") or {}).get("config") or {}).get("camera", "corner2"))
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


def inference_ms(model: Perception, size: int | tuple[int, int], *, repeats: int = 50) -> float:
    """Milliseconds per frame, one frame at a time, on one thread (the median of ``repeats``)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        h, w = (size, size) if isinstance(size, int) else size
        x = torch.rand(1, model.config.channels, h, w)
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


def save_perception(model: Perception, path: str | Path, *, files: Mapping[str, str] | None = None) -> Path:
    """Write ``model`` to folder ``path`` atomically: ``perception.json`` + ``perception.safetensors``
    (+ ``files``, ``{name: text}`` written in the same atomic step: the model card, its results file)."""
    from vlapro_envs.checkpoint import save_checkpoint

    tensors = {f"net.{k}": v for k, v in model.net.state_dict().items()}
    meta = {"config": model.config.to_dict(), "log": model.log, "info": model.info}
    def also(folder: Path) -> None:
        for name, text in (files or {}).items():
            if Path(name).name != name or name in ("perception.json", "perception.safetensors"):
                raise ConfigError("save_perception(files)", name, "must be plain file names other than the checkpoint's own")
            (folder / name).write_text(text, encoding="utf-8")

    return save_checkpoint(path, format=PERCEPTION_FORMAT, meta=meta, tensors=tensors, meta_file="perception.json",
                           weights_file="perception.safetensors", also=also if files else None)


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
    return Perception(config, net, meta.get("log"), meta.get("info"))


_DEFAULT: list[Perception] = []


def default_perception() -> Perception:
    """The backbone shipped inside the package (:data:`DEFAULT_PERCEPTION`), loaded once per process.

    Every pixel model of the suite reads it unless given another; its card (``CARD.md`` beside the
    weights) gives the data, the command that reproduces it, its CPU time and its accuracy.
    """
    if not _DEFAULT:
        from importlib.resources import files

        path = Path(str(files("vlapro_envs").joinpath(DEFAULT_PERCEPTION)))
        if not (path / "perception.json").is_file():
            raise ConfigError("default perception", str(path), "is missing from this install (reinstall vlapro-envs, or "
                              "pass a model trained with `vlapro perception train`)")
        _DEFAULT.append(load_perception(path))
    return _DEFAULT[0]
