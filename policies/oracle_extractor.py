"""The ground-truth procedural state extractor: ``info["procedural_state"]`` (VLA-Pro eq. 3's upper bound).

:class:`OracleExtractor` follows :class:`~vlapro_envs.policies.extractors.ProceduralStateExtractor`
and reads the suite's info contract, validated strictly against the schema.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from vlapro_envs.schema import ProceduralState

from .extractors import ExtractionError, as_state

__all__ = ["OracleExtractor"]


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
        return as_state(info["procedural_state"], "info['procedural_state']")

    def __repr__(self) -> str:
        return "OracleExtractor()"
