"""Pretraining the flow's frame encoder on state readouts, and sharing it between models (ours, not the paper's).

:func:`pretrain_frame_encoder` trains a frame-reading flow's image encoder with a linear head to
regress state slots (the object's and the goal's xyz by default) from single frames, a stand-in
for pi0.5's pretrained vision backbone, which cannot be downloaded here.
:class:`PretrainedFrameEncoder` holds such an encoder and its readout, so several table-3 rows can
read frames through one and the same encoder (:func:`vlapro_envs.policies.stage2.train_stage2`
``frame_encoder=``); :func:`save_frame_encoder` / :func:`load_frame_encoder` store it in the
project's one checkpoint format (:mod:`vlapro_envs.checkpoint`: ``frame_encoder.json`` +
``frame_encoder.safetensors``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from vlapro_envs.errors import ConfigError

from .behavior_config import BehaviorVLAConfig
from .behavior_frames import frame_batch, frames_to_tensor
from .behavior_vla import BehaviorVLA
from .errors import PolicyInputError
from .vision import fit_readout, random_shift

__all__ = [
    "pretrain_frame_encoder",
    "PretrainedFrameEncoder",
    "save_frame_encoder",
    "load_frame_encoder",
    "FRAME_ENCODER_FORMAT",
    "FRAME_ENCODER_RECIPE",
]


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
        raise ConfigError("BehaviorVLAConfig.flow_image_targets", cfg.flow_image_targets,
                                     f"indices {bad} are outside the {obs.shape[1]}-dim state")
    y = obs[:, list(cfg.flow_image_targets)]
    n_demo = len(y)
    more = None
    if extra is not None:
        frames, states = extra
        states = torch.as_tensor(np.asarray(states), dtype=y.dtype)
        if states.ndim != 2 or states.shape[1] != obs.shape[1] or len(states) != len(frames):
            raise PolicyInputError(f"extra pretraining frames: states must be (N, {obs.shape[1]}) for N = {len(frames)} "
                             f"frames, got {tuple(states.shape)}")
        more = frames_to_tensor(frames, len(frames), model.flow.image_shape, "extra pretraining frames")
        y = torch.cat([y, states[:, list(cfg.flow_image_targets)]])
    mean, std = y.mean(0), y.std(0).clamp_min(1e-6)
    model.readout_mean.copy_(mean)
    model.readout_std.copy_(std)
    y = (y - mean) / std
    enc, head = model.flow.image_encoder, model.readout_head  # the head is drawn from the seed alone (BehaviorVLA)
    gen = torch.Generator().manual_seed(cfg.seed)

    def sample(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if more is None:
            px = frame_batch(feats, idx)
        else:  # demo rows first, then the extra frames, in the batch's own order
            px = torch.empty((len(idx), *more.shape[1:]), dtype=more.dtype)
            demo = idx < n_demo
            if demo.any():
                px[demo] = frame_batch(feats, idx[demo])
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
            raise ConfigError("BehaviorVLAConfig.flow_image_pretrain", model.config.flow_image_pretrain,
                                         "this model holds no pretrained frame encoder: pretrain one first "
                                         "(pretrain_frame_encoder / train_stage2 with flow_image_pretrain > 0)")
        t = {f"encoder.{k}": v.detach().clone() for k, v in model.flow.image_encoder.state_dict().items()}
        t.update({f"head.{k}": v.detach().clone() for k, v in model.readout_head.state_dict().items()})
        t.update(mean=model.readout_mean.detach().clone(), std=model.readout_std.detach().clone())
        return cls(cls.recipe_of(model.config), tuple(model.flow.image_shape), t, list(model.readout_log),
                   int(extra_frames))

    def load_into(self, model: BehaviorVLA) -> None:
        """Copy the encoder and readout into ``model``; :class:`ConfigError` if it was pretrained otherwise."""
        want = self.recipe_of(model.config)
        diff = {k: (self.recipe[k], want[k]) for k in FRAME_ENCODER_RECIPE if self.recipe.get(k) != want[k]}
        if diff:
            raise ConfigError("BehaviorVLAConfig.frame_encoder", sorted(diff), "this shared frame encoder was pretrained "
                                         "under other settings (shared, model): " + ", ".join(
                                             f"{k} {a!r} vs {b!r}" for k, (a, b) in diff.items()))
        if tuple(model.flow.image_shape) != tuple(self.image_shape):
            raise ConfigError("BehaviorVLAConfig.frame_encoder", tuple(self.image_shape),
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
        frames = frames_to_tensor(px, px.shape[0] if px.ndim == 4 else -1, self.image_shape)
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
                                    error=lambda msg: ConfigError("BehaviorVLAConfig.frame_encoder", str(path), msg))
    return PretrainedFrameEncoder(meta["recipe"], tuple(meta["image_shape"]), dict(tensors), meta["readout_log"],
                                  int(meta.get("extra_frames", 0)))
