"""BehaviorVLA's batched run-time policy: an action chunk from the guided flow every ``replan`` steps (eq. 11-12).

:class:`BehaviorVLAPolicy` steps ``B`` envs at once: :class:`~vlapro_envs.policies.online_prior.OnlinePrior`
gives the prior from the executed action ``a_{t-1}`` (eq. 7), the flow samples a chunk of ``H``
actions guided by it (eq. 11), and the first ``replan`` of them are executed.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch

from vlapro_envs.errors import ConfigError

from .behavior_frames import frames_to_tensor
from .behavior_vla import BehaviorVLA
from .errors import PolicyInputError
from .online_prior import OnlinePrior

__all__ = ["BehaviorVLAPolicy"]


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
            raise ConfigError("BehaviorVLAConfig.guidance", guidance, "must be a finite number >= 0")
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
            raise PolicyInputError(f"{len(instructions)} instructions but {len(seeds)} seeds")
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
                    raise PolicyInputError(f"this model's flow reads frames (flow_obs={m.config.flow_obs!r}): pass "
                                     f"act(obs, pixels=(B, H, W, 3) uint8 frames), e.g. from an "
                                     f"obs_mode='state+pixels' env")
                frames = frames_to_tensor(pixels, self.online.batch, m.flow.image_shape)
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
