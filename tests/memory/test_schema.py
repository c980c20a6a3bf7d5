"""The procedural-state schema: strict keys, allowed values, lenient fence stripping only."""

import json

import pytest

import vlapro_envs.memory
from vlapro_envs.memory import ProceduralState, ProceduralStateError
from vlapro_envs.schema import FIELDS, ROBOTWIN_VALUES, SCHEMA, SCORED_FIELDS, decode_field, encode_field

GOOD = {"subtask": "grab the mug", "action": "pick", "entity_shape": "handle",
        "ee_orientation": "horizontal", "target_point": "rim"}


def test_paper_values_kept_first_and_spelled_exactly():
    for f in SCORED_FIELDS:
        assert SCHEMA[f][: len(ROBOTWIN_VALUES[f])] == ROBOTWIN_VALUES[f]
    assert ROBOTWIN_VALUES["action"] == ("pick", "place", "press", "push", "drag")


def test_strict_round_trip_and_public_names():
    z = ProceduralState.from_json(json.dumps(GOOD))
    assert z.to_dict() == GOOD and vlapro_envs.memory.ProceduralState is ProceduralState
    assert issubclass(vlapro_envs.memory.ProceduralStateError, ValueError)
    assert FIELDS == ("subtask",) + SCORED_FIELDS


@pytest.mark.parametrize(
    "text, needle",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({**GOOD, "extra": 1}), "unexpected keys ['extra']"),
        (json.dumps({k: v for k, v in GOOD.items() if k != "target_point"}), "missing keys ['target_point']"),
        (json.dumps({**GOOD, "action": "grab"}), "action='grab' is not allowed; allowed values: ['pick'"),
        (json.dumps({**GOOD, "ee_orientation": "Vertical"}), "ee_orientation='Vertical'"),
        (json.dumps({**GOOD, "entity_shape": 3}), "entity_shape=3"),
        (json.dumps([GOOD]), "must be a JSON object"),
        ("```json\n" + json.dumps(GOOD) + "\n```", "lenient=True"),
        (json.dumps(GOOD)[:-1] + ', "action": "place"}', "key 'action' appears twice"),
    ],
)
def test_strict_parsing_rejects_with_named_reason(text, needle):
    with pytest.raises(ProceduralStateError) as info:
        ProceduralState.from_json(text)
    assert needle in str(info.value)


def test_lenient_strips_fence_but_never_invents():
    fenced = "```json\n" + json.dumps(GOOD) + "\n```\n"
    assert ProceduralState.from_json(fenced, lenient=True).action == "pick"
    with pytest.raises(ProceduralStateError, match="missing keys"):
        ProceduralState.from_json("```json\n{\"action\": \"pick\"}\n```", lenient=True)
    with pytest.raises(ProceduralStateError, match="not allowed"):
        ProceduralState.from_json("```\n" + json.dumps({**GOOD, "action": "Pick"}) + "\n```", lenient=True)


def test_codes_round_trip():
    for f in SCORED_FIELDS:
        for v in SCHEMA[f]:
            assert decode_field(f, encode_field(f, v)) == v
    with pytest.raises(ProceduralStateError, match="allowed values"):
        encode_field("action", "fly")
