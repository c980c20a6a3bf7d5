"""Camera frames for BehaviorVLA: env frames to tensors, the frames of stage-2 training rows, checks.

:func:`frames_to_tensor` turns env frames (B, H, W, 3) uint8 into the (B, 3, H, W) uint8 tensor the
frame encoders read, checked against the size the model was trained on (:class:`FrameShapeError`
otherwise); :func:`frame_batch` gathers the frames at ``O_t`` (or ``O_0``) of stage-2 training rows
from :func:`vlapro_envs.policies.stage2.stage2_features`; :func:`check_frame_data` checks that
training demos carry frames of the model's size.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import torch

from vlapro_envs.errors import ConfigError

from .errors import PolicyInputError
from .flow import FrameShapeError

if TYPE_CHECKING:
    from .behavior_data import BehaviorSequences
    from .behavior_vla import BehaviorVLA

__all__ = ["frames_to_tensor", "frame_batch", "check_frame_data"]


def frames_to_tensor(pixels: Any, B: int, want: tuple[int, int] | None, name: str = "pixels", *,
                     trained: str = "") -> torch.Tensor:
    """Env frames (B, H, W, 3) uint8 -> (B, 3, H, W) uint8 tensor for a frame-reading model, checked against ``want``.

    ``trained`` names the model whose training fixed ``want`` (said in the error: "the VBE was trained on ...")."""
    px = np.asarray(pixels)
    exp = (B, *(want if want is not None else ("H", "W")), 3)
    if px.ndim != 4 or px.shape[0] != B or px.shape[-1] != 3 or (want is not None and tuple(px.shape[1:3]) != tuple(want)):
        hint = "" if want is None else f"render the env at height={want[0]}, width={want[1]}"
        if trained and want is not None:
            hint = f"the {trained} was trained on {tuple(want)} frames; {hint}"
        raise FrameShapeError(name, exp, tuple(px.shape), hint)
    if px.dtype != np.uint8:
        raise PolicyInputError(f"{name} must be uint8 frames {exp}, got {px.dtype}")
    return torch.from_numpy(np.ascontiguousarray(px.transpose(0, 3, 1, 2)))


def frame_batch(feats: Mapping[str, Any], idx: torch.Tensor, first: bool = False) -> torch.Tensor:
    """The (B, 3, H, W) uint8 frames at ``O_t`` (``first``: at ``O_0``) of training rows ``idx``
    (:func:`stage2_features`)."""
    frames, ep = feats["pixels"], feats["episode"][idx].tolist()
    t = [0] * len(ep) if first else feats["step"][idx].tolist()
    return torch.stack([frames[e][s] for e, s in zip(ep, t)]).permute(0, 3, 1, 2)


def check_frame_data(model: BehaviorVLA, data: BehaviorSequences) -> None:
    """A frame-reading flow trains on demos with frames of its own size."""
    if not data.has_pixels:
        raise ConfigError("BehaviorVLAConfig.flow_obs", model.config.flow_obs,
                                     "reads frames: train on BehaviorSequences(..., pixels=True) of demos recorded with "
                                     "pixels (obs_mode='state+pixels', `vlapro demos --pixels`)")
    want = model.flow.image_shape
    if want is not None and tuple(data.image_shape) != tuple(want):
        raise FrameShapeError("the training frames", ("T+1", *want, 3), ("T+1", *data.image_shape, 3),
                              f"this model's flow reads {want[0]}x{want[1]} frames")
