"""The procedural-state schema: allowed field values, versioned, and :class:`ProceduralState`.

VLA-Pro (eq. 2, appendix A.2) abstracts every execution stage into ``z = {a, o, e, p}``:
``action``, ``entity_shape``, ``ee_orientation`` and ``target_point``, plus a free-text
``subtask`` kept for reading only (never embedded, never scored).

The paper's RoboTwin values are kept exactly as spelled in :data:`ROBOTWIN_VALUES`;
:data:`METAWORLD_EXTENSION` adds what Meta-World's 50 tasks need. Both live here, once, so the
suite's annotations and the memory bank speak the same schema. A saved bank records
:data:`SCHEMA_VERSION`; a bank written under another schema version is refused on load.

Meaning of the fields in this suite (the paper leaves them informal):

* ``action``: the verb of the stage (what the end effector does to the entity).
* ``entity_shape``: the geometry of the thing the stage acts on.
* ``ee_orientation``: the direction the end effector approaches and acts along:
  ``vertical`` (from above, along z) or ``horizontal`` (from the side, in the x-y plane).
  Meta-World's gripper keeps a fixed orientation, so this is the approach axis.
* ``target_point``: where on the entity (or relative to the goal marker) the stage acts.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass
from types import MappingProxyType
from typing import Any, Mapping
from vlapro_envs.errors import ConfigError, VLAProError, short_repr

__all__ = [
    "FIELDS",
    "SCORED_FIELDS",
    "SCHEMA_VERSION",
    "ROBOTWIN_VALUES",
    "METAWORLD_EXTENSION",
    "SCHEMA",
    "ProceduralState",
    "ProceduralStateError",
    "allowed_values",
    "encode_field",
    "decode_field",
    "MAX_ANSWER_CHARS",
    "MAX_SUBTASK_CHARS",
    "PAPER_DEFAULT_WEIGHTS",
    "PAPER_ACTION_WEIGHTS",
    "WEIGHT_ROWS",
    "eq5_weights",
    "EMPHASIZED_FIELD",
    "emphasized_field",
]

SCHEMA_VERSION = "vlapro-metaworld/2"
"""Version of the schema: its allowed values and what they mean. Bump it whenever a value is
added, removed, renamed or changes meaning. ``/2``: ``reach`` no longer marks an approach (the
approach belongs to the stage it serves, as in the paper's schema); it is only a task's own
reaching procedure, so states saved under ``/1`` mean something else and are refused."""

SCORED_FIELDS: tuple[str, ...] = ("action", "entity_shape", "ee_orientation", "target_point")
"""The four fields of ``z = {a, o, e, p}`` that retrieval scores (VLA-Pro eq. 2, 5)."""

FIELDS: tuple[str, ...] = ("subtask",) + SCORED_FIELDS
"""Every key of a procedural state, in the order of the appendix A.1 prompt."""

ROBOTWIN_VALUES: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "action": ("pick", "place", "press", "push", "drag"),
        "entity_shape": (
            "open_container",
            "cuboid",
            "spherical",
            "handle",
            "lying_cylindrical",
            "upright_cylindrical",
            "other",
        ),
        "ee_orientation": ("vertical", "horizontal"),
        "target_point": ("front", "back", "left", "right", "center", "midpoint", "end", "top", "rim"),
    }
)
"""VLA-Pro appendix A.2, spelled exactly as the paper does."""

METAWORLD_EXTENSION: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "action": ("pull", "turn", "insert", "reach"),
        "entity_shape": (
            "button",
            "lever",
            "dial",
            "drawer",
            "door",
            "window",
            "faucet",
            "peg",
            "ring",
            "plate",
            "stick",
        ),
        "ee_orientation": (),
        "target_point": ("inside", "bottom"),
    }
)
"""Values Meta-World needs beyond the paper's (schema version :data:`SCHEMA_VERSION`)."""

SCHEMA: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {f: ROBOTWIN_VALUES[f] + METAWORLD_EXTENSION[f] for f in SCORED_FIELDS}
)
"""The allowed values of every scored field: the paper's first, then the extension."""


PAPER_DEFAULT_WEIGHTS: tuple[float, float, float, float] = (0.35, 0.15, 0.15, 0.15)
"""VLA-Pro appendix A.2, "Default" row as printed: ``(w_a, w_o, w_e, w_p)``, action consistency emphasised (sums to 0.8)."""

PAPER_ACTION_WEIGHTS: Mapping[str, tuple[float, float, float, float]] = MappingProxyType(
    {
        # (w_a, w_o, w_e, w_p). Appendix A.2 gives only the emphasised weight (0.35); our choice:
        # start from the default row and raise the emphasised field to 0.35 (action keeps its
        # 0.35, the two other fields 0.15), so these rows sum to 1 as printed.
        "pick": (0.35, 0.35, 0.15, 0.15),
        "place": (0.35, 0.15, 0.15, 0.35),
        "push": (0.35, 0.15, 0.35, 0.15),
    }
)
"""VLA-Pro appendix A.2, the action-aware rows of eq. 5 (the matching-weights table), as printed."""

WEIGHT_ROWS: tuple[str, ...] = ("normalized", "literal")
"""How :func:`eq5_weights` turns appendix A.2's table into eq. 5's weight rows: ``"normalized"``
(the default: each row divided by its sum, so every row sums to 1) or ``"literal"`` (the table as
printed, the ablation: the default row sums to 0.8)."""


def eq5_weights(action: str, rows: str = "normalized", *,
                default: tuple[float, ...] = PAPER_DEFAULT_WEIGHTS,
                table: Mapping[str, tuple[float, ...]] = PAPER_ACTION_WEIGHTS) -> tuple[float, float, float, float]:
    """The action-aware weights ``w_f(a_hat)`` of VLA-Pro eq. 5, field order a, o, e, p (appendix A.2).

    ``Sim(z_hat, z) = sum_f w_f(a_hat) Sim_f(z_hat_f, z_f)`` (eq. 5): ``action``'s row of ``table``
    (pick, place and push: :data:`PAPER_ACTION_WEIGHTS`), else the ``default`` row
    (:data:`PAPER_DEFAULT_WEIGHTS`). ``rows`` (:data:`WEIGHT_ROWS`):

    * ``"normalized"`` (default): the row divided by its sum, so every row sums to 1 and every
      action's scores share one scale, [-1, 1], whatever its row: eq. 6's softmax is as sharp,
      and an absolute floor (``min_score``, a gate's threshold) means the same, for every action.
      The pick / place / push rows sum to 1 already and are unchanged; the default row
      0.35 / 0.15 / 0.15 / 0.15 becomes 0.4375 / 0.1875 / 0.1875 / 0.1875 (7/16, 3/16 x 3).
    * ``"literal"``: the row as given (the ablation; what this build used before: the default
      row's scores lie in [-0.8, 0.8]).

    For one query every state is scored with the same row, so the ranking (eq. 4's top-k) is the
    same under both; the scores' scale, hence eq. 6's weights, differ for default-row actions.

    Example:
        >>> eq5_weights("press"), eq5_weights("press", "literal")
        ((0.4375, 0.1875, 0.1875, 0.1875), (0.35, 0.15, 0.15, 0.15))
        >>> eq5_weights("pick")
        (0.35, 0.35, 0.15, 0.15)
    """
    if rows not in WEIGHT_ROWS:
        raise ConfigError("eq5_weights.rows", rows, f"must be one of {list(WEIGHT_ROWS)}")
    w = tuple(float(v) for v in table.get(action, default))
    if rows == "normalized":
        total = math.fsum(w)
        w = tuple(v / total for v in w)
    return w  # type: ignore[return-value]


EMPHASIZED_FIELD: Mapping[str, str] = MappingProxyType(
    {"pick": "entity_shape", "place": "target_point", "push": "ee_orientation"}
)
"""The field each action emphasises (appendix A.2); every other action emphasises ``action``."""


def emphasized_field(action: str) -> str:
    """The field eq. 5 weighs most for ``action`` (appendix A.2: pick -> shape, place -> point, push -> orientation).

    Example:
        >>> emphasized_field("place"), emphasized_field("press")
        ('target_point', 'action')
    """
    return EMPHASIZED_FIELD.get(action, "action")


class ProceduralStateError(VLAProError, ValueError):
    """A procedural state (or a VLM's answer meant to be one) breaks the schema."""


MAX_ANSWER_CHARS = 100_000
"""Longest text :meth:`ProceduralState.from_json` parses (a state is about 150 characters)."""
MAX_SUBTASK_CHARS = 2_000
"""Longest ``subtask`` accepted (one sentence, read by people; never scored)."""


def allowed_values(field: str) -> tuple[str, ...]:
    """The allowed values of ``field``; raises :class:`ProceduralStateError` for an unknown field."""
    try:
        return SCHEMA[field]
    except KeyError:
        raise ProceduralStateError(
            f"unknown procedural-state field {short_repr(field)}; the scored fields are {list(SCORED_FIELDS)}"
        ) from None


def encode_field(field: str, value: str) -> int:
    """Integer code of ``value`` in ``field`` (its index in :data:`SCHEMA`), for compact storage."""
    values = allowed_values(field)
    try:
        return values.index(value)
    except ValueError:
        raise ProceduralStateError(
            f"{field}={short_repr(value)} is not allowed; allowed values: {list(values)}"
        ) from None


def decode_field(field: str, code: int) -> str:
    """Inverse of :func:`encode_field`."""
    values = allowed_values(field)
    if not 0 <= int(code) < len(values):
        raise ProceduralStateError(f"{field} code {code} is out of range 0..{len(values) - 1}")
    return values[int(code)]


def _no_repeated_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """JSON object hook: a key given twice is an error (``json`` would keep the last silently)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ProceduralStateError(f"key {short_repr(key)} appears twice; a procedural state has exactly the keys {list(FIELDS)}")
        out[key] = value
    return out


_FENCE = re.compile(r"^\s*```(?:json|JSON)?\s*\n?(.*?)\n?\s*```\s*$", re.DOTALL)


@dataclass(frozen=True)
class ProceduralState:
    """One structured procedural state ``z = {a, o, e, p}`` (VLA-Pro eq. 2, appendix A.2).

    ``subtask`` is free text for reading and debugging; it never enters a similarity score.
    The four scored fields must take values from :data:`SCHEMA`; anything else raises
    :class:`ProceduralStateError` naming the field and listing what is allowed.

    Example:
        >>> z = ProceduralState("pick up the puck", "pick", "upright_cylindrical", "vertical", "center")
        >>> z.action, z.key()
        ('pick', ('pick', 'upright_cylindrical', 'vertical', 'center'))
        >>> ProceduralState.from_json(z.to_json()) == z
        True
    """

    subtask: str
    action: str
    entity_shape: str
    ee_orientation: str
    target_point: str

    def __post_init__(self) -> None:
        if not isinstance(self.subtask, str):
            raise ProceduralStateError(f"subtask must be a string, got {type(self.subtask).__name__}")
        if len(self.subtask) > MAX_SUBTASK_CHARS:
            raise ProceduralStateError(
                f"subtask must be at most {MAX_SUBTASK_CHARS} characters (one sentence), got {len(self.subtask)}: "
                f"{short_repr(self.subtask, 80)}"
            )
        for field in SCORED_FIELDS:
            value = getattr(self, field)
            allowed = SCHEMA[field]
            if not isinstance(value, str) or value not in allowed:
                raise ProceduralStateError(
                    f"{field}={short_repr(value)} is not allowed; allowed values: {list(allowed)}"
                )

    def key(self) -> tuple[str, str, str, str]:
        """The four scored fields as a tuple (what retrieval compares; ``subtask`` excluded)."""
        return (self.action, self.entity_shape, self.ee_orientation, self.target_point)

    def to_dict(self) -> dict[str, str]:
        """The five keys as a plain dict (the ``info["procedural_state"]`` form)."""
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ProceduralState":
        """Build from a mapping with exactly the keys of :data:`FIELDS` (strict)."""
        if not isinstance(data, Mapping):
            raise ProceduralStateError(
                f"a procedural state must be a JSON object with keys {list(FIELDS)}, "
                f"got {type(data).__name__}"
            )
        keys = set(data)
        missing = [f for f in FIELDS if f not in keys]
        extra = [k for k in keys if k not in FIELDS]
        if missing or extra:
            parts = []
            if missing:
                parts.append(f"missing keys {missing}")
            if extra:
                shown = sorted(short_repr(k, 40) for k in extra[:1000])[:5]
                more = f" and {len(extra) - 5} more" if len(extra) > 5 else ""
                parts.append(f"unexpected keys [{', '.join(shown)}]{more}")
            raise ProceduralStateError(
                "; ".join(parts) + f"; a procedural state has exactly the keys {list(FIELDS)}"
            )
        return cls(**{f: data[f] for f in FIELDS})

    @classmethod
    def from_json(cls, text: str, *, lenient: bool = False) -> "ProceduralState":
        """Parse a VLM's answer strictly, as VLA-Pro appendix A.1 asks.

        Strict (default): ``text`` must be a JSON object with exactly the five keys and only
        allowed values. ``lenient=True`` additionally strips one surrounding markdown code
        fence (```` ```json ... ``` ````) and surrounding whitespace; it never fills in,
        guesses or corrects a value.
        """
        if not isinstance(text, str):
            raise ProceduralStateError(f"expected the answer as a string, got {type(text).__name__}")
        if len(text) > MAX_ANSWER_CHARS:
            raise ProceduralStateError(
                f"the answer has {len(text)} characters, more than {MAX_ANSWER_CHARS}; a procedural "
                f"state is one small JSON object: {short_repr(text, 80)}"
            )
        if lenient:
            match = _FENCE.match(text)
            if match:
                text = match.group(1)
            text = text.strip()
        try:
            data = json.loads(text, object_pairs_hook=_no_repeated_keys)
        except json.JSONDecodeError as exc:
            if "```" not in text:
                hint = ""
            elif lenient:
                hint = (" (lenient=True strips only a fence around the whole answer; text before or "
                        "after the fence is refused)")
            else:
                hint = " (pass lenient=True to strip a markdown fence)"
            raise ProceduralStateError(
                f"the answer is not valid JSON: {exc.msg} at character {exc.pos}{hint}: {short_repr(text, 120)}"
            ) from None
        except RecursionError:
            raise ProceduralStateError(
                f"the answer nests too deeply to be a procedural state (a flat JSON object): {short_repr(text, 80)}"
            ) from None
        return cls.from_dict(data)
