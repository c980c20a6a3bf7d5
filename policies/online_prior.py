"""BehaviorVLA's online phase prior: retrieval once per episode (eq. 6), then the O(1) phase step (eq. 7) and the prior (eq. 8-10).

:class:`OnlinePrior` runs for ``B`` envs at once: ``begin`` at reset retrieves ``z_hat_proto``
from ``(O_0, L)``; every ``replan`` env steps ``observe`` advances the phase state from
``(O_t, a_{t-1})`` and gives the Gaussian prior over the next ``H`` actions. The VBE was trained
with frame skip ``k``, so it is stepped every ``k`` env steps (``replan = k``) with the action
executed just before. How an episode's VBE inputs are normalised is
:attr:`~vlapro_envs.policies.behavior_config.BehaviorVLAConfig.normalization`
(:meth:`~vlapro_envs.policies.behavior_vla.BehaviorVLA.vbe_stats`).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from vlapro_envs.errors import ConfigError

from .behavior_data import NormStats
from .behavior_frames import frames_to_tensor
from .behavior_vla import BehaviorVLA
from .errors import PolicyInputError, PolicyStateError
from .flow import FrameShapeError
from .pbd import GaussianPrior

__all__ = ["OnlinePrior"]


class OnlinePrior:
    """Episode-level retrieval and the per-step phase prior for ``B`` envs (BehaviorVLA eq. 6, 7, 8-10).

    ``begin(obs0, instructions, tasks)`` at reset; ``observe(obs, a_prev)`` at each phase step (every
    ``model.replan`` env steps) returns ``(z_phase, prior)``; ``prior`` is None without the PBD,
    ``z_phase`` is None without the VBE and the PBD. Attributes after ``begin``: ``z_proto``
    (B, D) or None, ``retrieved`` (per env, the bank rows' tasks, best first), ``weights`` (B, K),
    ``normalized_by`` (per env, whose statistics normalise the VBE's inputs: ``"pooled"`` or a
    task name).
    ``phase_engine`` picks how eq. 7 is computed (:data:`vlapro_envs.policies.vbe.PHASE_ENGINES`; default
    ``"fused"``, exact; ``"native-int8"`` is the fast one, see :mod:`vlapro_envs.policies.phase_kernel`).
    """

    def __init__(self, model: BehaviorVLA, embed: Any, *, K: int | None = None, phase_engine: str = "fused") -> None:
        from .vbe import PHASE_ENGINES

        if not isinstance(model, BehaviorVLA):
            raise PolicyInputError(f"model must be a BehaviorVLA, got {type(model).__name__}")
        if phase_engine not in PHASE_ENGINES:
            raise PolicyInputError(f"phase_engine must be one of {PHASE_ENGINES}, got {phase_engine!r}")
        if phase_engine.startswith("native") and model.config.use_vbe:
            from .phase_kernel import load_extension

            load_extension()  # build (or load) it now: a missing compiler fails here, not mid-episode
        self.phase_engine = phase_engine
        if K is not None and (isinstance(K, bool) or not isinstance(K, int) or K < 1):
            raise ConfigError("BehaviorVLAConfig.K", K, "must be an int >= 1")
        if K is not None and model.bank is not None and K > len(model.bank):
            raise ConfigError("BehaviorVLAConfig.K", K, f"the bank holds {len(model.bank)} prototypes")
        self.model = model.eval()
        self.embed = embed
        self.K = K
        self.instruction: torch.Tensor | None = None
        self.z_proto: torch.Tensor | None = None
        self.retrieved: list[list[str]] = []
        self.weights: torch.Tensor | None = None
        self._state = None
        self._stats: list[NormStats] = []
        self.normalized_by: list[str] = []
        self._ctx_proto: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        return 0 if self.instruction is None else int(self.instruction.shape[0])

    @torch.no_grad()
    def begin(self, obs0: Any, instructions: Sequence[str], tasks: Sequence[str | None] | None = None,
              pixels: Any = None) -> None:
        """Eq. 6 once per episode: retrieve ``z_hat_proto`` from ``(O_0, L)``; reset the phase state.

        ``tasks`` (one per env, ``None`` where unknown) are read only with
        ``normalization="task"``, to pick the episode's own statistics (appendix B.1.1). ``pixels``
        (B, H, W, 3) uint8, the first frames: needed (only) by a pixel VBE's retrieval query
        (:attr:`BehaviorVLA.retrieval_reads_frames`: it then reads the frame and the proprioceptive slots
        of ``obs0``, never its object or goal positions) and by a frame context that reads frames
        (:attr:`BehaviorVLA.context_reads_frames`).
        """
        m = self.model
        obs0 = np.asarray(obs0, dtype=np.float32)
        if obs0.ndim != 2 or obs0.shape[1] != m.obs_dim or len(obs0) != len(instructions):
            raise PolicyInputError(f"begin needs obs0 (B, {m.obs_dim}) and B instructions, got {obs0.shape} and "
                             f"{len(instructions)}")
        tasks = [None] * len(instructions) if tasks is None else list(tasks)
        if len(tasks) != len(instructions) or not all(t is None or isinstance(t, str) for t in tasks):
            raise PolicyInputError(f"tasks must be None or one str (or None) per env, {len(instructions)} of them; got "
                             f"{tasks!r:.200}")
        m_instr = torch.as_tensor(np.asarray(self.embed(list(instructions)), dtype=np.float32))
        if m_instr.shape != (len(instructions), m.instruction_dim):
            raise PolicyInputError(f"the embedder gave instruction embeddings of shape {tuple(m_instr.shape)}; the model "
                             f"needs {(len(instructions), m.instruction_dim)} (pass the embedder it was trained with)")
        self.instruction = m_instr
        obs0_n = torch.from_numpy(m.pooled.norm_obs(obs0))
        self.z_proto, self.weights, self.retrieved = None, None, [[] for _ in instructions]
        if m.config.use_vbe:
            frames0 = None
            if m.retrieval_reads_frames:
                if pixels is None:
                    raise PolicyInputError("this model's retrieval query reads the first frame (a pixel VBE, "
                                           "query_input='frame'): pass begin(obs0, instructions, pixels=(B, H, W, 3) "
                                           "uint8 frames), e.g. from an obs_mode='state+pixels' env")
                frames0 = self._vbe_frames(pixels, len(obs0))
            self.z_proto, idx, self.weights = m.retrieve(obs0_n, m_instr, K=self.K, frames0=frames0)
            self.retrieved = [[m.bank.tasks[j] for j in row] for row in idx.tolist()]
            self._stats = [m.vbe_stats(t, r[0]) for t, r in zip(tasks, self.retrieved)]
            by = {id(st): name for name, st in m.stage1.stats.items()}
            self.normalized_by = ["pooled" if st is m.stage1.pooled else by[id(st)] for st in self._stats]
            self._state = m.stage1.model.vbe.init_state(len(obs0))
        elif m.context_reads_frames:
            feats = m.flow.frame_features(torch.from_numpy(obs0), self._context_frames(pixels, len(obs0)))
            self._ctx_proto = m.context.proto(torch.cat([feats, m_instr], -1))
        elif m.context is not None:
            self._ctx_proto = m.context.proto(torch.cat([obs0_n, m_instr], -1))

    @property
    def needs_pixels(self) -> bool:
        """True when the VBE's vision stream or the frame context reads frames (``observe`` then needs ``pixels``,
        and with the frame context ``begin`` too): :attr:`BehaviorVLA.prior_reads_pixels`."""
        return self.model.prior_reads_pixels

    def _vbe_frames(self, pixels: Any, B: int) -> torch.Tensor:
        """Frames (B, H, W, 3) uint8 for the pixel VBE (its vision stream, its retrieval query) -> (B, 3, H, W)."""
        return frames_to_tensor(pixels, B, self.model.stage1.image_shape, trained="VBE")

    def _context_frames(self, pixels: Any, B: int) -> torch.Tensor:
        if pixels is None:
            raise PolicyInputError(f"this model's frame context reads frames (context_obs='frame'): pass pixels=(B, H, W, 3) "
                             f"uint8 frames to begin() and observe(), e.g. from an obs_mode='state+pixels' env")
        return frames_to_tensor(pixels, B, self.model.flow.image_shape)

    @torch.no_grad()
    def observe(self, obs: Any, a_prev: Any | None, pixels: Any = None, *,
                image_features: torch.Tensor | None = None) -> tuple[torch.Tensor | None, GaussianPrior | None]:
        """Eq. 7 (O(1) phase step from ``(O_t, a_{t-1})``, raw units; ``a_prev`` None at the first step)
        then eq. 8-10. Returns ``(z_phase (B, D), prior)``. ``pixels`` (B, H, W, 3) uint8 frames, needed
        (only) when the VBE or the frame context reads pixels (:attr:`needs_pixels`). A frame context that
        reads frames may be given their flow features instead (``image_features`` (B, image_dim), from
        :meth:`FlowPolicy.image_features`), so that a caller that also runs the flow encodes each frame once."""
        m = self.model
        if self.instruction is None:
            raise PolicyStateError("call begin(obs0, instructions) before observe()")
        obs = np.asarray(obs, dtype=np.float32)
        B = self.batch
        if obs.shape != (B, m.obs_dim):
            raise PolicyInputError(f"obs must be ({B}, {m.obs_dim}), got {obs.shape}")
        if image_features is not None and not m.context_reads_frames:
            raise PolicyInputError("image_features are read only by a frame context that reads frames "
                             "(context_obs='frame', no VBE); pass pixels to this model")
        z_phase = None
        if m.config.use_vbe:
            o = np.stack([st.norm_obs(obs[b]) for b, st in enumerate(self._stats)])
            if a_prev is None:
                a = np.zeros((B, m.action_dim), np.float32)
            else:
                a_prev = np.asarray(a_prev, dtype=np.float32).reshape(B, m.action_dim)
                a = np.stack([st.norm_act(a_prev[b]) for b, st in enumerate(self._stats)])
            vis = torch.from_numpy(o)
            if self.needs_pixels:
                if pixels is None:
                    raise PolicyInputError("this model's VBE reads pixels: pass observe(obs, a_prev, pixels=(B, H, W, 3) "
                                     "uint8 frames), e.g. from an obs_mode='state+pixels' env")
                vis = self._vbe_frames(pixels, B)
            z_phase, self._state = m.stage1.model.vbe.step(self._state, vis, torch.from_numpy(a),
                                                           engine=self.phase_engine)
            prior = m.prior(self.z_proto, z_phase)
        elif m.context_reads_frames:
            o = torch.from_numpy(obs)
            feats = (m.flow.frame_features(o, self._context_frames(pixels, B)) if image_features is None
                     else m.flow.frame_features(o, image_features=image_features))
            z_phase = m.context.phase(feats)
            prior = m.prior(self._ctx_proto, z_phase)
        elif m.context is not None:
            z_phase = m.context.phase(torch.from_numpy(m.pooled.norm_obs(obs)))
            prior = m.prior(self._ctx_proto, z_phase)
        else:
            prior = None
        return z_phase, prior
