"""The procedural state extractor interface ``z_hat_t = E(O_t, l, H_<t)`` (VLA-Pro eq. 3, sec. 3.2.1) and its history rule.

Every extractor follows :class:`ProceduralStateExtractor`: ``reset(instruction)`` once per
episode, then ``extractor(obs, info, history) -> ProceduralState`` before each action chunk,
where ``history`` is ``H_<t``, the episode's earlier query states with consecutive repeats
removed (:func:`append_dedup`). This module holds what every extractor shares: the protocol, the
history rule, :func:`as_state` and :func:`image_of`, and the extractors' errors. Five implementations
live beside it:

* :class:`~vlapro_envs.policies.oracle_extractor.OracleExtractor`: the suite's ground truth,
  ``info["procedural_state"]``, validated.
* :class:`~vlapro_envs.policies.vlm_extractor.VLMExtractor`: the paper's extractor, a
  vision-language model prompted with the appendix A.1 prompt through any ``client(prompt, image) -> str``.
* :class:`~vlapro_envs.policies.learned_extractor.LearnedExtractor`: a small torch classifier trained
  on seen-task demonstrations (the only one that needs torch, imported on first use).
* :class:`~vlapro_envs.policies.token_extractor.TokenExtractor`: the learned one mended (the
  ``learned_tokens`` row): token attention per field, recombined instructions, a scene signal for the
  stage, soft per-field probabilities in the query.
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
    "episode_parts",
    "field_accuracy",
    "field_accuracy_by_task",
    "FieldAccuracy",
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


def episode_parts(ep: Any, i: int, task_states: Mapping[str, Sequence[Any]] | None):
    """``(state observations (T+1, d), procedural states (T+1), instruction)`` of one demonstration episode
    (a :class:`~vlapro_envs.experiments.demo_load.DemoEpisode` or a mapping with the same names; ``stages`` are
    decoded with ``task_states`` when it has no ``procedural_states``)."""

    def get(name: str) -> Any:
        return ep.get(name) if isinstance(ep, Mapping) else getattr(ep, name, None)

    obs = get("observations")
    if obs is None:
        raise ExtractorArgumentError(f"episode {i} has no 'observations'")
    obs = np.asarray(obs["state"] if isinstance(obs, Mapping) else obs, dtype=np.float64)
    if obs.ndim != 2:
        raise ExtractorArgumentError(f"episode {i}: observations must be (T+1, d) state vectors, got shape {obs.shape}")
    states = get("procedural_states")
    if states is not None:
        states = [as_state(s, f"episode {i} procedural state") for s in states]
    else:
        stages, task = get("stages"), get("task")
        d = None if task_states is None else task_states.get(task)
        if stages is None or d is None:
            raise ExtractorArgumentError(
                f"episode {i} (task {short_repr(task)}) has no 'procedural_states'; give episodes that carry them "
                f"(vlapro_envs.experiments.demos.load_demos) or pass task_states={{task: D_i}} to decode its 'stages'"
            )
        d = [as_state(s, f"task_states[{task!r}]") for s in d]
        stages = np.asarray(stages, dtype=np.int64)
        if stages.min() < 0 or stages.max() >= len(d):
            raise ExtractorArgumentError(f"episode {i}: stages span {stages.min()}..{stages.max()}, task {short_repr(task)} has {len(d)} states")
        states = [d[s] for s in stages]
    n = min(len(obs), len(states))
    if n == 0:
        raise ExtractorArgumentError(f"episode {i} has no observations with procedural states")
    instruction = get("instruction")
    if not isinstance(instruction, str):
        raise ExtractorArgumentError(f"episode {i} needs its instruction as a string, got {short_repr(instruction)}")
    return obs[:n], states[:n], instruction

def field_accuracy(extractor: Any, episodes: Iterable[Any], *, chunk_len: int = 1, teacher_forcing: bool = False,
                   task_states: Mapping[str, Sequence[Any]] | None = None) -> dict[str, float]:
    """Per-field accuracy of ``extractor`` on ``episodes``, run as the memory wrapper runs it.

    At every chunk boundary (``t = 0, chunk_len, 2 chunk_len, ...``) the state is predicted from
    ``obs[t]``, the instruction and the history, and compared with the ground truth at ``t``; the
    history grows by the *predicted* states (deduplicated, :func:`append_dedup`), as at run time, or by
    the true ones with ``teacher_forcing=True``. Returns each scored field's accuracy, ``"all"`` (all
    four right) and ``"n"`` (states scored).
    """
    from vlapro_envs.schema import SCORED_FIELDS

    if isinstance(chunk_len, bool) or not isinstance(chunk_len, int) or chunk_len < 1:
        raise ExtractorArgumentError(f"chunk_len must be an int >= 1, got {short_repr(chunk_len)}")
    right = np.zeros(len(SCORED_FIELDS) + 1)
    count = 0
    for i, ep in enumerate(episodes):
        obs, states, instruction = episode_parts(ep, i, task_states)
        extractor.reset(instruction)
        history: list[ProceduralState] = []
        for t in range(0, len(states), chunk_len):
            pred = extractor(obs[t], {}, history)
            hit = np.asarray(pred.key()) == np.asarray(states[t].key())
            right += np.append(hit, hit.all())
            count += 1
            append_dedup(history, states[t] if teacher_forcing else pred)
    if count == 0:
        raise ExtractorArgumentError("no episodes given to evaluate")
    acc = right / count
    return {**{f: float(a) for f, a in zip(SCORED_FIELDS, acc[:-1])}, "all": float(acc[-1]), "n": count}


def field_accuracy_by_task(extractor: Any, episodes: Iterable[Any], **kwargs: Any) -> dict[str, dict[str, float]]:
    """:func:`field_accuracy` per task (``ep.task``), e.g. on unseen tasks' demonstrations, plus ``"mean"``
    (the unweighted mean over tasks of each field's and ``"all"``'s accuracy)."""
    from vlapro_envs.schema import SCORED_FIELDS

    groups: dict[str, list[Any]] = {}
    for i, ep in enumerate(episodes):
        task = ep.get("task") if isinstance(ep, Mapping) else getattr(ep, "task", None)
        if not isinstance(task, str):
            raise ExtractorArgumentError(f"episode {i} has no task name; evaluate_by_task groups episodes by task")
        groups.setdefault(task, []).append(ep)
    if not groups:
        raise ExtractorArgumentError("no episodes given to evaluate")
    out = {t: field_accuracy(extractor, eps, **kwargs) for t, eps in groups.items()}
    keys = (*SCORED_FIELDS, "all")
    out["mean"] = {k: float(np.mean([out[t][k] for t in groups])) for k in keys}
    out["mean"]["n"] = int(sum(out[t]["n"] for t in groups))
    return out


class FieldAccuracy:
    """``evaluate`` / ``evaluate_by_task`` for an extractor class (:func:`field_accuracy`, :func:`field_accuracy_by_task`)."""

    def evaluate(self, episodes: Iterable[Any], **kwargs: Any) -> dict[str, float]:
        """Per-field accuracy along ``episodes``, run as the memory wrapper runs it (:func:`field_accuracy`)."""
        return field_accuracy(self, episodes, **kwargs)

    def evaluate_by_task(self, episodes: Iterable[Any], **kwargs: Any) -> dict[str, dict[str, float]]:
        """:meth:`evaluate` per task, plus ``"mean"`` (:func:`field_accuracy_by_task`)."""
        return field_accuracy_by_task(self, episodes, **kwargs)
