"""Procedural state extractors ``z_hat_t = E(O_t, l, H_<t)`` (VLA-Pro eq. 3, sec. 3.2.1): oracle, VLM, learned.

Every extractor follows :class:`ProceduralStateExtractor`: ``reset(instruction)`` once per
episode, then ``extractor(obs, info, history) -> ProceduralState`` before each action chunk,
where ``history`` is ``H_<t``, the episode's earlier query states with consecutive repeats
removed (:func:`append_dedup`). Three implementations:

* :class:`OracleExtractor`: the suite's ground truth, ``info["procedural_state"]``, validated.
* :class:`VLMExtractor`: the paper's extractor, a vision-language model prompted with the
  appendix A.1 prompt (:func:`build_prompt`) through any ``client(prompt, image) -> str``.
* :class:`LearnedExtractor`: a small torch classifier trained on seen-task demonstrations.

Only :class:`LearnedExtractor` needs torch, and imports it on first use.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from vlapro_envs.schema import FIELDS, SCHEMA, SCHEMA_VERSION, SCORED_FIELDS, ProceduralState, ProceduralStateError
from vlapro_envs.errors import VLAProError, short_repr

__all__ = [
    "ProceduralStateExtractor",
    "ExtractionError",
    "ExtractorFormatError",
    "ExtractorArgumentError",
    "ExtractorStateError",
    "append_dedup",
    "dedup_states",
    "image_of",
    "build_prompt",
    "OracleExtractor",
    "VLMExtractor",
    "LearnedExtractor",
    "FIELD_CONSTRAINTS",
    "ARCHITECTURES",
    "DEFAULT_VIEWS",
    "INPUT_SEGMENTS",
]

logger = logging.getLogger(__name__)


class ExtractionError(ProceduralStateError):
    """An extractor could not produce a valid procedural state (e.g. a VLM kept answering badly)."""


class ExtractorFormatError(VLAProError, ValueError):
    """A saved :class:`LearnedExtractor` directory is missing, malformed, or does not fit."""


class ExtractorArgumentError(VLAProError, TypeError, ValueError):
    """A bad argument to an extractor (type or value); a ``TypeError`` and a ``ValueError``."""


class ExtractorStateError(VLAProError, RuntimeError):
    """An extractor used out of order (e.g. called before ``reset(instruction)``)."""


MAX_REJECTION_CHARS = 400
"""Characters of a rejection reason repeated to the VLM in a retry prompt (the prompt stays bounded)."""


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
        append_dedup(out, _as_state(s, "history entry"))
    return out


def _as_state(value: Any, what: str) -> ProceduralState:
    if isinstance(value, ProceduralState):
        return value
    if isinstance(value, Mapping):
        return ProceduralState.from_dict(value)
    raise ProceduralStateError(f"{what} must be a ProceduralState or a mapping with keys {list(FIELDS)}, got {short_repr(value)}")


def _clip_text(text: str, limit: int) -> str:
    """``text`` cut to about ``limit`` characters (plain text, not a repr), its length said when cut."""
    return text if len(text) <= limit else f"{text[: limit - 30]}... ({len(text)} chars in all)"


def image_of(obs: Any) -> Any | None:
    """The image an extractor may look at: ``obs["pixels"]`` of a Dict observation, the observation
    itself when it is an ``(H, W, 3)`` uint8 frame (``obs_mode="pixels"``), else ``None``."""
    if isinstance(obs, Mapping):
        return obs.get("pixels")
    if isinstance(obs, np.ndarray) and obs.dtype == np.uint8 and obs.ndim == 3 and obs.shape[-1] == 3:
        return obs
    return None


# ------------------------------------------------------------------------------------ oracle
class OracleExtractor:
    """The ground-truth extractor: ``info["procedural_state"]`` of the suite's info contract.

    The paper's upper bound on extraction (its RQ3 asks how retrieval accuracy matters): the
    annotation tracker's state, checked strictly against the schema (exactly the five keys,
    allowed values only), so an env that breaks the contract fails loudly.

    Example:
        >>> info = {"procedural_state": {"subtask": "reach the goal", "action": "reach",
        ...         "entity_shape": "other", "ee_orientation": "vertical", "target_point": "center"}}
        >>> OracleExtractor()(None, info, []).key()
        ('reach', 'other', 'vertical', 'center')
    """

    def reset(self, instruction: str) -> None:
        """Nothing to do: the oracle reads every answer from ``info``."""

    def __call__(self, obs: Any, info: Mapping[str, Any], history: Sequence[ProceduralState]) -> ProceduralState:
        if not isinstance(info, Mapping) or "procedural_state" not in info:
            keys = sorted(info) if isinstance(info, Mapping) else type(info).__name__
            raise ExtractionError(
                f"OracleExtractor needs info['procedural_state'] (the suite's info contract: task, instruction, "
                f"stage, procedural_state, success); this info has {keys}"
            )
        return _as_state(info["procedural_state"], "info['procedural_state']")

    def __repr__(self) -> str:
        return "OracleExtractor()"


# ------------------------------------------------------------------------------------ VLM prompt
FIELD_CONSTRAINTS: Mapping[str, str] = {
    "action": "the verb of the current stage: what the end effector does to the entity now",
    "entity_shape": "the geometry of the thing the current stage acts on",
    "ee_orientation": (
        "the axis the end effector approaches and acts along: vertical = from above, along z; "
        "horizontal = from the side, in the table plane"
    ),
    "target_point": (
        "where on the entity (or relative to the goal) the current stage acts; front/back = toward/away "
        "from the robot, left/right as the robot sees them"
    ),
}
"""The "(constraints)" lines of the appendix A.1 prompt, which the paper leaves to the schema:
this suite's meaning of each field (see :mod:`vlapro_envs.schema`)."""

_SYSTEM_PROMPT = """\
Role: Embodied AI subtask target-point predictor with vision-language input.

Task: Given one image and one instruction, output ONE JSON describing the CURRENT subtask target point only.
Do not output any extra text.

Output must be a single strictly valid JSON object with exactly this schema:
{template}

Allowed Definitions:
- subtask: A concise verb-noun phrase describing the current subtask.

Allowed Enum Values:
{enums}

Hard constraints:
1) Output JSON only. No markdown, no comments, no trailing commas.
2) Do not add/remove keys. Keep exactly the keys shown above.
3) Use ONLY one of the allowed enum values."""


def build_prompt(instruction: str, history: Sequence[Any]) -> str:
    """The extraction prompt of VLA-Pro appendix A.1, filled from the schema, the instruction and ``H_<t``.

    The system part is the paper's, with the JSON template's keys in :data:`~vlapro_envs.schema.FIELDS`
    order, each scored field's allowed values from :data:`~vlapro_envs.schema.SCHEMA` and its
    constraint from :data:`FIELD_CONSTRAINTS`. Then the full instruction, and the history as
    one JSON object per line, oldest first (the paper also shows the earlier images; this prompt
    carries their states only, the current image goes with the call).

    Example:
        >>> p = build_prompt("Reach the goal.", [])
        >>> '"entity_shape": "word"' in p, "- ee_orientation: [vertical, horizontal]" in p
        (True, True)
        >>> p.splitlines()[-1]
        'History: none (this is the first subtask of the episode).'
    """
    if not isinstance(instruction, str):
        raise ExtractorArgumentError(f"instruction must be a string, got {type(instruction).__name__}: {short_repr(instruction)}")
    template = "{\n" + ",\n".join(
        f'  "{f}": "{"sentence" if f == "subtask" else "word"}"' for f in FIELDS
    ) + "\n}"
    enums = "\n".join(
        f"- {f}: [{', '.join(SCHEMA[f])}]\n  - ({FIELD_CONSTRAINTS[f]})" for f in SCORED_FIELDS
    )
    lines = [_SYSTEM_PROMPT.format(template=template, enums=enums), "", f"Instruction: {instruction}"]
    states = [_as_state(s, "history entry") for s in history]
    if states:
        lines.append("History (earlier procedural states of this episode, oldest first, repeats removed):")
        lines += [f"{i}. {s.to_json()}" for i, s in enumerate(states, 1)]
    else:
        lines.append("History: none (this is the first subtask of the episode).")
    return "\n".join(lines)


class VLMExtractor:
    """VLA-Pro's extractor (sec. 3.2.1, appendix A.1): a vision-language model answers the A.1 prompt.

    Args:
        client: ``client(prompt: str, image) -> str``, your call to a VLM; ``image`` is
            :func:`image_of` the observation (a uint8 ``(H, W, 3)`` array, or ``None`` for
            state-only observations). Exceptions it raises (network, quota) propagate unchanged.
        lenient: also accept an answer wrapped in one markdown code fence
            (:meth:`ProceduralState.from_json`); values are never guessed or corrected.
        retries: how many times a rejected answer is asked again; each retry appends the
            rejection reason to the prompt. After the last, :class:`ExtractionError` (a
            :class:`~vlapro_envs.schema.ProceduralStateError`) names the last rejection and the first, bounded.

    A client for an OpenAI-compatible endpoint, for example (not part of this package)::

        import base64, io, openai
        from PIL import Image
        api = openai.OpenAI(base_url="http://localhost:8000/v1", api_key="...")

        def client(prompt, image):
            content = [{"type": "text", "text": prompt}]
            if image is not None:
                buf = io.BytesIO(); Image.fromarray(image).save(buf, format="PNG")
                url = "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()
                content.append({"type": "image_url", "image_url": {"url": url}})
            reply = api.chat.completions.create(model="qwen2.5-vl-7b", temperature=0,
                                                messages=[{"role": "user", "content": content}])
            return reply.choices[0].message.content

        extractor = VLMExtractor(client, lenient=True, retries=2)

    Example:
        >>> answer = '{"subtask": "reach the goal", "action": "reach", "entity_shape": "other", ' \\
        ...          '"ee_orientation": "vertical", "target_point": "center"}'
        >>> ex = VLMExtractor(lambda prompt, image: answer)
        >>> ex.reset("Reach the goal.")
        >>> ex(np.zeros(39), {}, []).action
        'reach'
    """

    def __init__(self, client: Callable[[str, Any | None], str], *, lenient: bool = False, retries: int = 0) -> None:
        if not callable(client):
            raise ExtractorArgumentError(f"client must be callable as client(prompt, image) -> str, got {short_repr(client)}")
        if not isinstance(lenient, bool):
            raise ExtractorArgumentError(f"lenient must be a bool, got {short_repr(lenient)}")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ExtractorArgumentError(f"retries must be an int >= 0, got {short_repr(retries)}")
        self.client = client
        self.lenient = lenient
        self.retries = retries
        self.instruction: str | None = None
        self.calls = 0

    def reset(self, instruction: str) -> None:
        if not isinstance(instruction, str):
            raise ExtractorArgumentError(f"instruction must be a string, got {type(instruction).__name__}: {short_repr(instruction)}")
        self.instruction = instruction

    def build_prompt(self, instruction: str, history: Sequence[Any]) -> str:
        """:func:`build_prompt` (the A.1 prompt for ``instruction`` and ``history``)."""
        return build_prompt(instruction, history)

    def __call__(self, obs: Any, info: Mapping[str, Any], history: Sequence[ProceduralState]) -> ProceduralState:
        if self.instruction is None:
            raise ExtractorStateError("VLMExtractor: call reset(instruction) at the start of the episode first")
        prompt = build_prompt(self.instruction, history)
        image = image_of(obs)
        errors: list[str] = []
        for _ in range(self.retries + 1):
            asked = prompt
            if errors:  # only the last reason, bounded: the prompt does not grow with bad answers
                asked += (f"\n\nYour previous answer was rejected: {_clip_text(errors[-1], MAX_REJECTION_CHARS)}"
                          "\nAnswer again with the JSON object only.")
            self.calls += 1
            answer = self.client(asked, image)
            try:
                return ProceduralState.from_json(answer, lenient=self.lenient)
            except ProceduralStateError as exc:
                errors.append(f"{exc} (answer: {short_repr(answer, 120)})")
        earlier = f"; the first was: {_clip_text(errors[0], 120)}" if len(errors) > 1 else ""
        raise ExtractionError(
            f"the VLM gave no valid procedural state in {len(errors)} attempt(s); the last was rejected: "
            f"{_clip_text(errors[-1], 330)}{earlier}"
        )

    def __repr__(self) -> str:
        return f"VLMExtractor(client={self.client!r}, lenient={self.lenient}, retries={self.retries})"


# ------------------------------------------------------------------------------------ learned
_FORMAT = "vlapro-learned-extractor/1"
_CONFIG_FILE = "extractor.json"
_WEIGHTS_FILE = "model.safetensors"
_SIZES = tuple(len(SCHEMA[f]) for f in SCORED_FIELDS)
_OFFSETS = tuple(int(x) for x in np.cumsum((0,) + _SIZES[:-1]))
HISTORY_DIM = 2 * sum(_SIZES) + 1
"""Length of the history feature (:func:`history_features`)."""


def state_codes(state: ProceduralState) -> tuple[int, int, int, int]:
    """Index of each scored field's value in :data:`~vlapro_envs.schema.SCHEMA`."""
    return tuple(SCHEMA[f].index(getattr(state, f)) for f in SCORED_FIELDS)  # type: ignore[return-value]


def history_features(history: Sequence[ProceduralState]) -> np.ndarray:
    """The learned extractor's view of ``H_<t``: a bag and the last state, per field, one-hot.

    ``[multi-hot of every value in the history | one-hot of the last state | history empty]``,
    each field's block in :data:`~vlapro_envs.schema.SCHEMA` order; :data:`HISTORY_DIM` floats.
    """
    out = np.zeros(HISTORY_DIM, dtype=np.float32)
    if not history:
        out[-1] = 1.0
        return out
    n = sum(_SIZES)
    for i, s in enumerate(history):
        for off, c in zip(_OFFSETS, state_codes(s)):
            out[off + c] = 1.0
            if i == len(history) - 1:
                out[n + off + c] = 1.0
    return out


def _state_vector(obs: Any) -> np.ndarray:
    x = obs["state"] if isinstance(obs, Mapping) else obs
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ExtractorArgumentError(f"LearnedExtractor reads a 1-D state observation (or a Dict with 'state'), got shape {x.shape}")
    return x


def _episode_parts(ep: Any, i: int, task_states: Mapping[str, Sequence[Any]] | None):
    """(state observations (T+1, d), procedural states (T+1), instruction) of one episode."""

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
        states = [_as_state(s, f"episode {i} procedural state") for s in states]
    else:
        stages, task = get("stages"), get("task")
        d = None if task_states is None else task_states.get(task)
        if stages is None or d is None:
            raise ExtractorArgumentError(
                f"episode {i} (task {short_repr(task)}) has no 'procedural_states'; give episodes that carry them "
                f"(vlapro_envs.experiments.demos.load_demos) or pass task_states={{task: D_i}} to decode its 'stages'"
            )
        d = [_as_state(s, f"task_states[{task!r}]") for s in d]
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


def _cosine_warmup(step: int, total: int, warmup: int) -> float:
    """Learning-rate factor: linear warm-up over ``warmup`` steps, then cosine decay to 0."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


ARCHITECTURES = ("factored", "shared")
"""``"factored"``: one network per field, each on its own input view (composes); ``"shared"``: one trunk, four heads."""

INPUT_SEGMENTS = ("obs", "instruction", "history")
"""The parts of the learned extractor's input a field's view may read."""

DEFAULT_VIEWS: Mapping[str, tuple[str, ...]] = {
    "action": ("obs", "instruction", "history"),
    "entity_shape": ("instruction",),
    "ee_orientation": ("instruction", "history"),
    "target_point": ("instruction", "history"),
}
"""Default input view per field of the factored extractor. The state observation identifies
a seen task, and with it every field's value, so only the action (whose stage the state shows:
grasped, lifted, near) reads it; the entity is named by the instruction; orientation and
target point read the instruction and the history (the last state gives the stage). On the
paper track's unseen tasks this view beat giving those two fields the state as well: retrieval
agreement 0.54 vs 0.46, all four 0.38 vs 0.36 (2 seeds; ``benchmarks/extractor_compose.py``)."""


def _segment_index(views: Mapping[str, Sequence[str]], obs_dim: int, emb_dim: int) -> dict[str, list[int]]:
    """Input columns each field reads, from its view (segments in :data:`INPUT_SEGMENTS` order)."""
    spans = {"obs": (0, obs_dim), "instruction": (obs_dim, obs_dim + emb_dim),
             "history": (obs_dim + emb_dim, obs_dim + emb_dim + HISTORY_DIM)}
    return {f: [i for seg in INPUT_SEGMENTS if seg in views[f] for i in range(*spans[seg])] for f in SCORED_FIELDS}


def _check_views(views: Any) -> dict[str, tuple[str, ...]]:
    if views is None:
        return {f: tuple(v) for f, v in DEFAULT_VIEWS.items()}
    if not isinstance(views, Mapping) or set(views) != set(SCORED_FIELDS):
        raise ExtractorArgumentError(f"views must map each of {list(SCORED_FIELDS)} to input segments, got {short_repr(views)}")
    out = {}
    for f in SCORED_FIELDS:
        v = views[f]
        if isinstance(v, str) or not v or not set(v) <= set(INPUT_SEGMENTS):
            raise ExtractorArgumentError(f"views[{f!r}] must be a non-empty list of {list(INPUT_SEGMENTS)}, got {short_repr(v)}")
        out[f] = tuple(seg for seg in INPUT_SEGMENTS if seg in v)
    return out


def _build_net(in_dim: int, hidden: int, architecture: str = "shared", columns: Mapping[str, Sequence[int]] | None = None):
    import torch
    from torch import nn

    if architecture == "factored":

        class _FactoredNet(nn.Module):
            """One small network per field on its own input columns: no hidden unit is shared, so a
            field's prediction cannot carry another field's evidence (and an unseen combination of
            seen values can come out)."""

            def __init__(self) -> None:
                super().__init__()
                for f in SCORED_FIELDS:
                    self.register_buffer(f"cols_{f}", torch.tensor(list(columns[f]), dtype=torch.long), persistent=False)
                self.nets = nn.ModuleDict({
                    f: nn.Sequential(nn.Linear(len(columns[f]), hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                     nn.Linear(hidden, n))
                    for f, n in zip(SCORED_FIELDS, _SIZES)
                })

            def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
                return {f: net(x.index_select(1, getattr(self, f"cols_{f}"))) for f, net in self.nets.items()}

        return _FactoredNet()

    class _Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.trunk = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU())
            self.heads = nn.ModuleDict({f: nn.Linear(hidden, n) for f, n in zip(SCORED_FIELDS, _SIZES)})

        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            h = self.trunk(x)
            return {f: head(h) for f, head in self.heads.items()}

    return _Net()


class LearnedExtractor:
    """A learned ``E(O_t, l, H_<t)`` (VLA-Pro eq. 3): a small classifier over the schema's values.

    Input: the state observation normalised by the training mean and std (the std floored at
    ``std_floor``, as constant slots need), the instruction's embedding (any
    :class:`vlapro_envs.memory.Embedder`; :class:`vlapro_envs.memory.MiniLMEmbedder` in real use) and
    :func:`history_features` of ``H_<t``. One softmax output per scored field, over that field's
    values in :data:`~vlapro_envs.schema.SCHEMA`; the prediction is each output's argmax.

    ``architecture="factored"`` (default): one two-layer GELU network per field, each reading
    only its view of the input (:data:`DEFAULT_VIEWS`: the entity from the instruction alone,
    orientation and target point from instruction and history, the action from all three). Nothing is
    shared between fields, so the four predictions can form a combination no seen task has (an
    unseen task's block from "block", its "behind" from "behind"), which one shared trunk,
    learning task identity, does not produce. ``"shared"``: one trunk feeding four heads. ``subtask`` is the most frequent training subtask of the predicted four
    fields, or ``""`` for a combination never seen in training (it is for reading only).

    Build one with :meth:`fit` or :meth:`load`. Training samples every step of every
    demonstration; each sample's history is the deduplicated ground-truth states up to a random
    lag of 1..``history_lag`` steps earlier (redrawn every epoch), because at run time ``H_<t``
    was extracted at earlier chunk boundaries, so its last entry is sometimes the current state
    and sometimes the one before: the model must read the observation to tell.
    """

    def __init__(self, net: Any, embedder: Any, *, obs_mean: np.ndarray, obs_std: np.ndarray,
                 subtasks: Mapping[tuple[str, ...], str], config: Mapping[str, Any],
                 losses: Sequence[float] = ()) -> None:
        self.net = net.eval()
        self.embedder = embedder
        self.obs_mean = np.asarray(obs_mean, dtype=np.float64)
        self.obs_std = np.asarray(obs_std, dtype=np.float64)
        self.subtasks = dict(subtasks)
        self.config = dict(config)
        self.losses = list(losses)
        self.instruction: str | None = None
        self._emb_cache: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------- features
    def _embed(self, texts: Sequence[str]) -> np.ndarray:
        from vlapro_envs.memory.embedders import embed_texts

        new = [t for t in dict.fromkeys(texts) if t not in self._emb_cache]
        if new:
            vecs = embed_texts(self.embedder, new)
            dim = self.config.get("embedding_dim")
            if dim is not None and vecs.shape[1] != dim:
                raise ExtractorArgumentError(f"embedder {short_repr(self.embedder.id)} gives dimension {vecs.shape[1]}, the extractor was trained with {dim}")
            self._emb_cache.update(zip(new, vecs))
        return np.stack([self._emb_cache[t] for t in texts])

    def _inputs(self, obs: np.ndarray, emb: np.ndarray, hist: np.ndarray) -> np.ndarray:
        x = ((obs - self.obs_mean) / self.obs_std).astype(np.float32)
        return np.concatenate([x, emb.astype(np.float32), hist.astype(np.float32)], axis=1)

    def _predict(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self.net(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)))
        return np.stack([out[f].argmax(-1).numpy() for f in SCORED_FIELDS], axis=1)

    def _decode(self, codes: Sequence[int]) -> ProceduralState:
        key = tuple(SCHEMA[f][int(c)] for f, c in zip(SCORED_FIELDS, codes))
        return ProceduralState(self.subtasks.get(key, ""), *key)

    # ------------------------------------------------------------------- extractor API
    def reset(self, instruction: str) -> None:
        if not isinstance(instruction, str):
            raise ExtractorArgumentError(f"instruction must be a string, got {type(instruction).__name__}: {short_repr(instruction)}")
        self.instruction = instruction
        self._embed([instruction])

    def __call__(self, obs: Any, info: Mapping[str, Any], history: Sequence[ProceduralState]) -> ProceduralState:
        if self.instruction is None:
            raise ExtractorStateError("LearnedExtractor: call reset(instruction) at the start of the episode first")
        x = _state_vector(obs)
        if x.shape != self.obs_mean.shape:
            raise ExtractorArgumentError(f"state observation has shape {x.shape}, the extractor was trained on {self.obs_mean.shape}")
        hist = history_features([_as_state(s, "history entry") for s in history])
        inp = self._inputs(x[None], self._embed([self.instruction]), hist[None])
        return self._decode(self._predict(inp)[0])

    # ------------------------------------------------------------------- training
    @classmethod
    def fit(
        cls,
        episodes: Iterable[Any],
        embedder: Any,
        *,
        epochs: int,
        seed: int,
        lr: float = 3e-3,
        weight_decay: float = 1e-4,
        batch_size: int = 256,
        hidden: int = 128,
        warmup_frac: float = 0.05,
        std_floor: float = 1e-2,
        history_lag: int = 16,
        task_states: Mapping[str, Sequence[Any]] | None = None,
        progress: bool = True,
        architecture: str = "factored",
        views: Mapping[str, Sequence[str]] | None = None,
    ) -> "LearnedExtractor":
        """Train on demonstrations; returns the extractor, its per-epoch mean losses in ``.losses``.

        ``episodes``: :class:`vlapro_envs.experiments.demos.DemoEpisode` s (their ``procedural_states``), or
        :func:`vlapro_envs.policies.data.load_minari_episodes` dicts with ``task_states={task: D_i}`` to
        decode their ``stages``. AdamW (``lr``, ``weight_decay``), linear warm-up over
        ``warmup_frac`` of the steps then cosine decay, summed cross-entropy of the four heads.
        Seeded: the same arguments give the same weights (on one machine and thread count).
        ``architecture`` and ``views``: see the class docstring (``views`` only for ``"factored"``).
        """
        import torch
        from tqdm.auto import tqdm

        for name, value, low in (("epochs", epochs, 1), ("batch_size", batch_size, 1), ("hidden", hidden, 1),
                                 ("history_lag", history_lag, 1), ("seed", seed, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ExtractorArgumentError(f"{name} must be an int >= {low}, got {short_repr(value)}")
        for name, value in (("lr", lr), ("std_floor", std_floor)):
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ExtractorArgumentError(f"{name} must be a finite number > 0, got {short_repr(value)}")
        if not isinstance(weight_decay, (int, float)) or not math.isfinite(weight_decay) or weight_decay < 0:
            raise ExtractorArgumentError(f"weight_decay must be a finite number >= 0, got {short_repr(weight_decay)}")
        if not isinstance(warmup_frac, (int, float)) or not 0 <= warmup_frac < 1:
            raise ExtractorArgumentError(f"warmup_frac must be in [0, 1), got {short_repr(warmup_frac)}")
        if architecture not in ARCHITECTURES:
            raise ExtractorArgumentError(f"architecture must be one of {list(ARCHITECTURES)}, got {short_repr(architecture)}")
        views = _check_views(views)
        if not (callable(embedder) and isinstance(getattr(embedder, "id", None), str)):
            raise ExtractorArgumentError(f"embedder must be callable as embedder(list[str]) -> array with a string `id`, got {short_repr(embedder)}")

        parts = [_episode_parts(ep, i, task_states) for i, ep in enumerate(episodes)]
        if not parts:
            raise ExtractorArgumentError("no episodes given; the learned extractor needs at least one demonstration")
        dims = {p[0].shape[1] for p in parts}
        if len(dims) != 1:
            raise ExtractorArgumentError(f"episodes have state observations of different sizes {sorted(dims)}")

        obs = np.concatenate([p[0] for p in parts])
        targets = np.asarray([state_codes(s) for p in parts for s in p[1]], dtype=np.int64)
        subtask_counts: dict[tuple[str, ...], Counter] = {}
        for p in parts:
            for s in p[1]:
                subtask_counts.setdefault(s.key(), Counter())[s.subtask] += 1
        subtasks = {k: min(c, key=lambda t: (-c[t], t)) for k, c in subtask_counts.items()}

        # History tables: prefix n of an episode's deduplicated states -> its features, so a
        # sample's history at lag d is one gather (run_idx[t - d] + 1 states of its episode).
        prefix_rows: list[np.ndarray] = []
        run_idx, prefix_base, ep_start, steps = [], [], [], []
        base = offset = 0
        for _, states, _ in parts:
            runs: list[ProceduralState] = []
            for s in states:
                append_dedup(runs, s)
                run_idx.append(len(runs) - 1)
            prefix_rows += [history_features(runs[:m]) for m in range(len(runs) + 1)]
            prefix_base += [base] * len(states)
            ep_start += [offset] * len(states)
            steps += range(len(states))
            base += len(runs) + 1
            offset += len(states)
        prefix_table = np.stack(prefix_rows)
        run_idx, prefix_base, ep_start, steps = (np.asarray(a) for a in (run_idx, prefix_base, ep_start, steps))

        from vlapro_envs.memory.embedders import embed_texts

        texts = list(dict.fromkeys(p[2] for p in parts))
        vecs = embed_texts(embedder, texts)
        emb_cache = dict(zip(texts, vecs))
        emb_rows = np.concatenate([np.repeat(emb_cache[p[2]][None], len(p[1]), axis=0) for p in parts])
        mean = obs.mean(0)
        std = np.maximum(obs.std(0), std_floor)
        static = np.concatenate([((obs - mean) / std).astype(np.float32), emb_rows], axis=1)
        config = {
            "obs_dim": int(obs.shape[1]),
            "embedder_id": embedder.id,
            "embedding_dim": int(vecs.shape[1]),
            "hidden": int(hidden),
            "std_floor": float(std_floor),
            "architecture": architecture,
            "views": {f: list(v) for f, v in views.items()},
            "fit": {"epochs": int(epochs), "seed": int(seed), "lr": float(lr), "weight_decay": float(weight_decay),
                    "batch_size": int(batch_size), "warmup_frac": float(warmup_frac), "history_lag": int(history_lag),
                    "episodes": len(parts), "samples": int(len(obs))},
        }

        rng = np.random.default_rng(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = _build_net(static.shape[1] + HISTORY_DIM, hidden, architecture,
                             _segment_index(views, int(obs.shape[1]), int(vecs.shape[1])))
        opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
        n = len(static)
        per_epoch = math.ceil(n / batch_size)
        total = per_epoch * epochs
        warmup = max(1, int(round(warmup_frac * total))) if warmup_frac > 0 else 0
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _cosine_warmup(step, total, warmup))
        y = torch.from_numpy(targets)
        static_t = torch.from_numpy(static)
        losses: list[float] = []
        net.train()
        bar = tqdm(range(epochs), desc="learned extractor", unit="epoch", disable=not progress, leave=False)
        for epoch in bar:
            lag = rng.integers(1, history_lag + 1, size=n)
            src = steps - lag
            n_prefix = np.where(src >= 0, run_idx[np.maximum(src, 0) + ep_start] + 1, 0)
            hist_t = torch.from_numpy(prefix_table[prefix_base + n_prefix])
            x_all = torch.cat([static_t, hist_t], dim=1)
            order = torch.from_numpy(rng.permutation(n))
            total_loss = 0.0
            for b in range(per_epoch):
                idx = order[b * batch_size:(b + 1) * batch_size]
                out = net(x_all[idx])
                loss = sum(torch.nn.functional.cross_entropy(out[f], y[idx, j]) for j, f in enumerate(SCORED_FIELDS))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total_loss += float(loss.detach()) * len(idx)
            losses.append(total_loss / n)
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
            logger.info("learned extractor epoch %d/%d: loss %.5f", epoch + 1, epochs, losses[-1])
        ext = cls(net, embedder, obs_mean=mean, obs_std=std, subtasks=subtasks, config=config, losses=losses)
        ext._emb_cache = emb_cache
        return ext

    # ------------------------------------------------------------------- evaluation
    def evaluate(self, episodes: Iterable[Any], *, chunk_len: int = 1, teacher_forcing: bool = False,
                 task_states: Mapping[str, Sequence[Any]] | None = None) -> dict[str, float]:
        """Per-field accuracy on ``episodes``, run as the memory wrapper runs it.

        At every chunk boundary (``t = 0, chunk_len, 2 chunk_len, ...``) the state is predicted
        from ``obs[t]``, the instruction and the history, and compared with the ground truth at
        ``t``; the history grows by the *predicted* states (deduplicated), as at run time, or by
        the true ones with ``teacher_forcing=True``. Returns each scored field's accuracy,
        ``"all"`` (all four right) and ``"n"`` (states scored).
        """
        if isinstance(chunk_len, bool) or not isinstance(chunk_len, int) or chunk_len < 1:
            raise ExtractorArgumentError(f"chunk_len must be an int >= 1, got {short_repr(chunk_len)}")
        right = np.zeros(len(SCORED_FIELDS) + 1)
        count = 0
        for i, ep in enumerate(episodes):
            obs, states, instruction = _episode_parts(ep, i, task_states)
            self.reset(instruction)
            history: list[ProceduralState] = []
            for t in range(0, len(states), chunk_len):
                pred = self(obs[t], {}, history)
                hit = np.asarray(pred.key()) == np.asarray(states[t].key())
                right += np.append(hit, hit.all())
                count += 1
                append_dedup(history, states[t] if teacher_forcing else pred)
        if count == 0:
            raise ExtractorArgumentError("no episodes given to evaluate")
        acc = right / count
        return {**{f: float(a) for f, a in zip(SCORED_FIELDS, acc[:-1])}, "all": float(acc[-1]), "n": count}

    def evaluate_by_task(self, episodes: Iterable[Any], **kwargs: Any) -> dict[str, dict[str, float]]:
        """:meth:`evaluate` per task (``ep.task``), e.g. on unseen tasks' demonstrations, plus ``"mean"``
        (the unweighted mean over tasks of each field's and ``"all"``'s accuracy)."""
        groups: dict[str, list[Any]] = {}
        for i, ep in enumerate(episodes):
            task = ep.get("task") if isinstance(ep, Mapping) else getattr(ep, "task", None)
            if not isinstance(task, str):
                raise ExtractorArgumentError(f"episode {i} has no task name; evaluate_by_task groups episodes by task")
            groups.setdefault(task, []).append(ep)
        if not groups:
            raise ExtractorArgumentError("no episodes given to evaluate")
        out = {t: self.evaluate(eps, **kwargs) for t, eps in groups.items()}
        keys = (*SCORED_FIELDS, "all")
        out["mean"] = {k: float(np.mean([out[t][k] for t in groups])) for k in keys}
        out["mean"]["n"] = int(sum(out[t]["n"] for t in groups))
        return out

    # ------------------------------------------------------------------- storage
    def save(self, path: str | Path) -> Path:
        """Write ``extractor.json`` and ``model.safetensors`` into directory ``path`` atomically.

        The project's one checkpoint format (:func:`vlapro_envs.checkpoint.save_checkpoint`).
        """
        import torch

        from vlapro_envs.checkpoint import save_checkpoint

        tensors = {f"net.{k}": v for k, v in self.net.state_dict().items()}
        tensors["obs_mean"] = torch.from_numpy(self.obs_mean.copy())
        tensors["obs_std"] = torch.from_numpy(self.obs_std.copy())
        meta = {
            "schema_version": SCHEMA_VERSION,
            "fields": list(SCORED_FIELDS),
            "values": {f: list(SCHEMA[f]) for f in SCORED_FIELDS},
            **self.config,
            "subtasks": [[*k, v] for k, v in sorted(self.subtasks.items())],
            "losses": self.losses,
        }
        return save_checkpoint(path, format=_FORMAT, meta=meta, tensors=tensors, meta_file=_CONFIG_FILE,
                               weights_file=_WEIGHTS_FILE)

    @classmethod
    def load(cls, path: str | Path, embedder: Any) -> "LearnedExtractor":
        """Load a directory written by :meth:`save`; ``embedder`` must have the recorded ``id``.

        Raises :class:`ExtractorFormatError` naming the file and the problem (missing, not JSON,
        other format or schema version, wrong tensors, another embedder).
        """
        from vlapro_envs.checkpoint import CheckpointNotFoundError, load_checkpoint

        path = Path(path)
        cfg_path, w_path = path / _CONFIG_FILE, path / _WEIGHTS_FILE
        try:
            meta, tensors = load_checkpoint(path, format=_FORMAT, meta_file=_CONFIG_FILE, weights_file=_WEIGHTS_FILE,
                                            error=ExtractorFormatError)
        except CheckpointNotFoundError as exc:
            raise ExtractorFormatError(f"{exc}: missing; {path} is not a saved LearnedExtractor") from None
        if meta.get("schema_version") != SCHEMA_VERSION or meta.get("values") != {f: list(SCHEMA[f]) for f in SCORED_FIELDS}:
            raise ExtractorFormatError(
                f"{cfg_path}: trained under procedural-state schema {short_repr(meta.get('schema_version'))}; this code uses "
                f"{short_repr(SCHEMA_VERSION)} (retrain the extractor)"
            )
        need = ("obs_dim", "embedder_id", "embedding_dim", "hidden", "subtasks", "losses")
        missing = [k for k in need if k not in meta]
        if missing:
            raise ExtractorFormatError(f"{cfg_path}: missing keys {missing}")
        if getattr(embedder, "id", None) != meta["embedder_id"]:
            raise ExtractorFormatError(
                f"{cfg_path}: trained with embedder {short_repr(meta['embedder_id'])}, the embedder given is "
                f"{short_repr(getattr(embedder, 'id', None))}"
            )
        try:
            mean, std = tensors.pop("obs_mean").numpy(), tensors.pop("obs_std").numpy()
            arch = meta.get("architecture", "shared")  # files written before the factored design
            if arch not in ARCHITECTURES:
                raise ValueError(f"architecture {arch!r} is not one of {list(ARCHITECTURES)}")
            views = _check_views(meta.get("views")) if arch == "factored" else _check_views(None)
            net = _build_net(int(meta["obs_dim"]) + int(meta["embedding_dim"]) + HISTORY_DIM, int(meta["hidden"]), arch,
                             _segment_index(views, int(meta["obs_dim"]), int(meta["embedding_dim"])))
            net.load_state_dict({k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")}, strict=True)
            subtasks = {tuple(row[:4]): str(row[4]) for row in meta["subtasks"]}
        except (KeyError, RuntimeError, TypeError, ValueError, IndexError, ExtractorArgumentError) as exc:
            raise ExtractorFormatError(f"{w_path}: tensors do not fit the recorded config: {exc}") from None
        if mean.shape != (meta["obs_dim"],) or std.shape != mean.shape or not (std > 0).all():
            raise ExtractorFormatError(f"{w_path}: obs_mean/obs_std must be ({meta['obs_dim']},) with std > 0")
        config = {k: meta[k] for k in ("obs_dim", "embedder_id", "embedding_dim", "hidden", "std_floor", "fit",
                                       "architecture", "views") if k in meta}
        config.setdefault("architecture", "shared")
        return cls(net, embedder, obs_mean=mean, obs_std=std, subtasks=subtasks, config=config, losses=meta["losses"])

    def __repr__(self) -> str:
        return (f"LearnedExtractor(obs_dim={self.config.get('obs_dim')}, embedder={self.config.get('embedder_id')!r}, "
                f"hidden={self.config.get('hidden')}, architecture={self.config.get('architecture', 'shared')!r})")
