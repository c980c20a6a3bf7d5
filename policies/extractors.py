"""The procedural state extractor interface ``z_hat_t = E(O_t, l, H_<t)`` (VLA-Pro eq. 3, sec. 3.2.1) and its history rule.

Every extractor follows :class:`ProceduralStateExtractor`: ``reset(instruction)`` once per
episode, then ``extractor(obs, info, history) -> ProceduralState`` before each action chunk,
where ``history`` is ``H_<t``, the episode's earlier query states with consecutive repeats
removed (:func:`append_dedup`). This module holds what every extractor shares: the protocol, the
history rule, :func:`as_state` and :func:`image_of`, and the extractors' errors. Four implementations
live beside it:

* :class:`~vlapro_envs.policies.oracle_extractor.OracleExtractor`: the suite's ground truth,
  ``info["procedural_state"]``, validated.
* :class:`~vlapro_envs.policies.vlm_extractor.VLMExtractor`: the paper's extractor, a
  vision-language model prompted with the appendix A.1 prompt through any ``client(prompt, image) -> str``.
* :class:`~vlapro_envs.policies.learned_extractor.LearnedExtractor`: a small torch classifier trained
  on seen-task demonstrations (the only one that needs torch, imported on first use).
* :class:`~vlapro_envs.policies.zero_shot_extractor.ZeroShotExtractor`: no training; fields composed from the instruction's words by the text embedder, the stage from the suite's predicates on the state vector.
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from vlapro_envs.errors import VLAProError, short_repr
from vlapro_envs.schema import FIELDS, ProceduralState, ProceduralStateError

from .errors import PolicyInputError, PolicyStateError

__all__ = [
    "ProceduralStateExtractor",
    "ExtractionError",
    "ExtractorFormatError",
    "ExtractorArgumentError",
    "ExtractorStateError",
    "append_dedup",
    "dedup_states",
    "as_state",
    "image_of",
]


class ExtractionError(ProceduralStateError):
    """An extractor could not produce a valid procedural state (e.g. a VLM kept answering badly)."""


class ExtractorFormatError(VLAProError, ValueError):
    """A saved :class:`LearnedExtractor` directory is missing, malformed, or does not fit."""


class ExtractorArgumentError(PolicyInputError):
    """A bad argument to an extractor (type or value); a ``TypeError`` and a ``ValueError``."""


class ExtractorStateError(PolicyStateError):
    """An extractor used out of order (e.g. called before ``reset(instruction)``)."""


@runtime_checkable
class ProceduralStateExtractor(Protocol):
    """The extractor ``E`` of VLA-Pro eq. 3: ``z_hat_t = E(O_t, l, H_<t)``.

    ``reset(instruction)`` starts an episode with its full instruction ``l``;
    ``__call__(obs, info, history)`` returns the current state from the latest observation
    ``O_t`` (and the env's ``info``, which only an oracle may read for the answer) and
    ``history`` = ``H_<t``, the earlier query states of the episode, deduplicated.
    """

    def reset(self, instruction: str) -> None: ...

    def __call__(self, obs: Any, info: Mapping[str, Any], history: Sequence[ProceduralState]) -> ProceduralState: ...


def append_dedup(history: list[ProceduralState], state: ProceduralState) -> bool:
    """Append ``state`` to ``history`` unless it repeats the last entry (VLA-Pro sec. 3.2.1, ``H_<t``).

    "Redundant repeated items removed": a state whose four scored fields equal the last entry's
    is a repeat (``subtask`` is free text and never decides). Non-consecutive repeats are kept,
    so the history keeps the temporal order of subtasks. Returns whether it was appended.

    Example:
        >>> z = lambda a: ProceduralState("", a, "cuboid", "vertical", "center")
        >>> h = []
        >>> [append_dedup(h, s) for s in (z("pick"), z("pick"), z("place"), z("pick"))]
        [True, False, True, True]
    """
    if history and history[-1].key() == state.key():
        return False
    history.append(state)
    return True


def dedup_states(states: Iterable[Any]) -> list[ProceduralState]:
    """The states with consecutive repeats removed (:func:`append_dedup` over a sequence)."""
    out: list[ProceduralState] = []
    for s in states:
        append_dedup(out, as_state(s, "history entry"))
    return out


def as_state(value: Any, what: str) -> ProceduralState:
    """``value`` as a :class:`~vlapro_envs.schema.ProceduralState` (from a mapping, strictly); ``what`` names it in the error."""
    if isinstance(value, ProceduralState):
        return value
    if isinstance(value, Mapping):
        return ProceduralState.from_dict(value)
    raise ProceduralStateError(f"{what} must be a ProceduralState or a mapping with keys {list(FIELDS)}, got {short_repr(value)}")


def image_of(obs: Any) -> Any | None:
    """The image an extractor may look at: ``obs["pixels"]`` of a Dict observation, the observation
    itself when it is an ``(H, W, 3)`` uint8 frame (``obs_mode="pixels"``), else ``None``."""
    if isinstance(obs, Mapping):
        return obs.get("pixels")
    if isinstance(obs, np.ndarray) and obs.dtype == np.uint8 and obs.ndim == 3 and obs.shape[-1] == 3:
        return obs
    return None
