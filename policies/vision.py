"""Image encoders for frame-reading models, and the random-shift augmentation.

Two encoders map (N, C, H, W) frames (float in [0, 1] or uint8) to D features:

* ``"light_cnn"`` (:class:`LightCNN`): BehaviorVLA appendix B.1.2's
  "LightweightCNN" as we build it, three stride-2 convolutions and a global average pool. The
  pool keeps *what* is in the frame and discards *where* it is.
* ``"keypoints"`` (:class:`KeypointCNN`): a convolutional trunk whose feature maps are turned
  into 2-D keypoints by a spatial soft-argmax (:class:`SpatialSoftmax`; Levine et al. 2016,
  "End-to-end training of deep visuomotor policies", the encoder of robomimic and Diffusion
  Policy for policies trained from scratch). The keypoints are image coordinates, so an object's
  position reaches the policy directly. It stands in for a pretrained vision backbone (the
  paper's pi0.5 reads SigLIP patch tokens, which keep position), which cannot be downloaded here.

:func:`random_shift` is DrQ's augmentation (Kostrikov et al. 2020): pad by ``pad`` pixels
(replicating the border) and crop back at a random offset per frame.

:func:`fit_readout` trains an encoder (with a head) to regress targets from single frames: the
readout probe of ``benchmarks/studies/pixel_readout.py`` and the flow's optional encoder pretraining
(``BehaviorVLAConfig.flow_image_pretrain``).
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import nn

from .errors import PolicyInputError

IMAGE_ENCODERS = ("light_cnn", "keypoints")
"""Names accepted by :func:`make_image_encoder` (and the configs' ``image_encoder`` fields)."""

__all__ = ["IMAGE_ENCODERS", "KeypointCNN", "LightCNN", "SpatialSoftmax", "fit_readout", "make_image_encoder",
           "random_shift"]


def _convs(channels: int, layers: tuple[tuple[int, int], ...]) -> list[nn.Module]:
    """3x3 convolutions (padding 1) of the given ``(width, stride)`` each, each followed by a ReLU."""
    out: list[nn.Module] = []
    for width, stride in layers:
        out += [nn.Conv2d(channels, width, 3, stride, 1), nn.ReLU()]
        channels = width
    return out


def _float_frames(x: torch.Tensor) -> torch.Tensor:
    return x.float() / 255.0 if x.dtype == torch.uint8 else x


class LightCNN(nn.Module):
    """Light CNN for pixel observations (BehaviorVLA appendix B.1.2, "LightweightCNN"), -> D.

    Three stride-2 3x3 convolutions (width w, 2w, 4w), ReLU, global average pool, linear to D.
    Input (N, C, H, W), float in [0, 1] or uint8 (divided by 255).
    """

    def __init__(self, channels: int, d_model: int, width: int = 16):
        super().__init__()
        w = width
        self.net = nn.Sequential(*_convs(channels, ((w, 2), (2 * w, 2), (4 * w, 2))),
                                 nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(4 * w, d_model))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(_float_frames(x))


class SpatialSoftmax(nn.Module):
    """Spatial soft-argmax: (N, K, H, W) feature maps -> (N, 2K) expected (x, y) in [-1, 1].

    Per map, a softmax over its H*W positions at a learned temperature (initial 1) and the
    expectation of the pixel coordinates under it (Levine et al. 2016, sec. 4.1).
    """

    def __init__(self) -> None:
        super().__init__()
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, k, h, w = x.shape
        attn = torch.softmax(x.flatten(2) / self.log_temperature.exp(), dim=-1).view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        ex = (attn.sum(2) * xs).sum(-1)  # (N, K): marginal over rows, then E[x]
        ey = (attn.sum(3) * ys).sum(-1)
        return torch.cat([ex, ey], dim=-1)


class KeypointCNN(nn.Module):
    """Convolutional trunk + :class:`SpatialSoftmax` keypoints -> D features.

    Two stride-2 3x3 convolutions (width w, 2w) and a stride-1 one (2w), ReLU, a 1x1 convolution
    to ``keypoints`` maps, their soft-argmax (2 * ``keypoints`` coordinates, finer than the maps'
    grid) and a linear map to D. A 64x64 frame gives 16x16 maps; a training step (forward and
    backward, 256 frames of 64x64, one CPU thread) costs about 1.5x the light CNN's. Input
    (N, C, H, W), float in [0, 1] or uint8 (divided by 255).
    """

    def __init__(self, channels: int, d_model: int, width: int = 16, keypoints: int = 32):
        super().__init__()
        w = width
        self.trunk = nn.Sequential(*_convs(channels, ((w, 2), (2 * w, 2), (2 * w, 1))), nn.Conv2d(2 * w, keypoints, 1))
        self.keypoints = SpatialSoftmax()
        self.out = nn.Linear(2 * keypoints, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.keypoints(self.trunk(_float_frames(x))))


def make_image_encoder(kind: str, channels: int, d_model: int, width: int) -> nn.Module:
    """The encoder named ``kind`` (:data:`IMAGE_ENCODERS`) from ``channels`` inputs to ``d_model``."""
    if kind == "light_cnn":
        return LightCNN(channels, d_model, width)
    if kind == "keypoints":
        return KeypointCNN(channels, d_model, width)
    raise PolicyInputError(f"image encoder {kind!r} is not one of {IMAGE_ENCODERS}")


def random_shift(frames: torch.Tensor, pad: int, generator: torch.Generator | None = None, *,
                 return_shift: bool = False) -> Any:
    """DrQ's random shift: each (C, H, W) frame of ``frames`` (N, C, H, W) padded by ``pad``
    pixels (border replicated) and cropped back to H x W at an offset drawn from ``generator``
    in ``0..2*pad`` per axis. ``pad`` 0 returns ``frames`` itself. Keeps the dtype (uint8 too).

    With ``return_shift``, also the (N, 2) float tensor of ``(dx, dy)``, how far each frame's
    content moved right and down (a pixel at column ``u`` is now at ``u + dx``).
    """
    if isinstance(pad, bool) or not isinstance(pad, int) or pad < 0:
        raise PolicyInputError(f"pad must be an int >= 0, got {pad!r}")
    if frames.dim() != 4:
        raise PolicyInputError(f"frames must have shape (N, C, H, W), got {tuple(frames.shape)}")
    if pad == 0:
        return (frames, torch.zeros(frames.shape[0], 2)) if return_shift else frames
    n, _, h, w = frames.shape
    dtype = frames.dtype
    padded = nn.functional.pad(frames.float(), (pad, pad, pad, pad), mode="replicate").to(dtype)
    dy, dx = torch.randint(0, 2 * pad + 1, (2, n), generator=generator)
    rows = (torch.arange(h) + dy[:, None]).to(frames.device)  # (N, H)
    cols = (torch.arange(w) + dx[:, None]).to(frames.device)  # (N, W)
    b = torch.arange(n, device=frames.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[b, rows[:, :, None], cols[:, None, :]]  # (N, H, W, C)
    out = out.permute(0, 3, 1, 2).contiguous()
    if return_shift:
        return out, torch.stack([pad - dx, pad - dy], dim=1).float()
    return out


def fit_readout(model: nn.Module, sample: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]], n: int,
                steps: int, *, batch: int = 128, lr: float = 1e-3, seed: int = 0, every: int = 0,
                callback: Callable[[int], None] | None = None) -> list[float]:
    """Regress targets from frames: ``steps`` Adam steps (rate ``lr``) on the mean squared error of
    ``model(x)`` against ``y``, where ``sample(idx)`` gives the ``(x, y)`` of rows ``idx`` of ``n``
    (``batch`` drawn uniformly per step from a generator seeded with ``seed``). ``callback(step)``
    runs every ``every`` steps (0: never) and after the last. Returns the training loss per step.
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise PolicyInputError(f"steps must be an int >= 0, got {steps!r}")
    if n < 1:
        raise PolicyInputError(f"n (the rows to sample from) must be >= 1, got {n!r}")
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr)
    gen = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    for step in range(steps + 1):
        if callback is not None and ((every and step % every == 0) or step == steps):
            callback(step)
        if step == steps:
            break
        x, y = sample(torch.randint(0, n, (batch,), generator=gen))
        loss = (model(x) - y).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses
