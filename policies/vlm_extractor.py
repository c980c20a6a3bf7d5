"""The paper's procedural state extractor: a vision-language model prompted with VLA-Pro appendix A.1.

:func:`build_prompt` fills the appendix A.1 prompt from the schema, the instruction and the
deduplicated history ``H_<t``; :class:`VLMExtractor` sends it (with the frame, :func:`~vlapro_envs.policies.extractors.image_of`)
through any ``client(prompt, image) -> str`` and parses the answer strictly, retrying with the
rejection reason if asked to.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

from vlapro_envs.errors import short_repr
from vlapro_envs.schema import FIELDS, SCHEMA, SCORED_FIELDS, ProceduralState, ProceduralStateError

from .extractors import ExtractionError, ExtractorArgumentError, ExtractorStateError, as_state, image_of

__all__ = ["VLMExtractor", "build_prompt", "FIELD_CONSTRAINTS", "MAX_REJECTION_CHARS"]

MAX_REJECTION_CHARS = 400
"""Characters of a rejection reason repeated to the VLM in a retry prompt (the prompt stays bounded)."""


def _clip_text(text: str, limit: int) -> str:
    """``text`` cut to about ``limit`` characters (plain text, not a repr), its length said when cut."""
    return text if len(text) <= limit else f"{text[: limit - 30]}... ({len(text)} chars in all)"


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
    states = [as_state(s, "history entry") for s in history]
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
