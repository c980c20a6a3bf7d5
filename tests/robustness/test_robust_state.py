"""Malformed procedural states and VLM answers: typed, short errors; no RecursionError; a bounded
retry prompt."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlapro_envs.errors import VLAProError
from vlapro_envs.memory import ProceduralMemoryBank
from vlapro_envs.memory.embedders import ExactMatchEmbedder
from vlapro_envs.schema import MAX_ANSWER_CHARS, ProceduralState, ProceduralStateError
from vlapro_envs.policies.extractors import ExtractionError, ExtractorArgumentError, ExtractorStateError
from vlapro_envs.policies.oracle_extractor import OracleExtractor
from vlapro_envs.policies.vlm_extractor import VLMExtractor, build_prompt

GOOD = {"subtask": "press the button", "action": "press", "entity_shape": "button",
        "ee_orientation": "horizontal", "target_point": "front"}
MAX_MESSAGE = 700


def with_(**kw):
    return json.dumps({**GOOD, **kw})


BAD_JSON = [
    ("", "not valid JSON"),
    ("{not json", "not valid JSON"),
    ("null", "must be a JSON object"),
    ("[]", "must be a JSON object"),
    ('"pick"', "must be a JSON object"),
    ("1e400", "must be a JSON object"),
    (with_(action="x" * 5_000_000), "characters, more than"),  # 5 MB value
    (json.dumps({**GOOD, **{f"k{i}": 1 for i in range(50_000)}}), "characters, more than"),
    (json.dumps({**GOOD, **{f"k{i}": 1 for i in range(5_000)}}), "and 4995 more"),  # under the size cap
    ("[" * 100_000, "nests too deeply"),
    ("[" * 50_000 + "]" * 50_000, "nests too deeply"),
    ('{"a":' * 15_000 + "1" + "}" * 15_000, "nests too deeply"),
    (with_(action="grab"), "action='grab' is not allowed"),
    (with_(action=None), "action=None is not allowed"),
    (with_(action=["pick"]), "is not allowed"),
    (with_(action={"deep": [[[["pick"]]]]}), "is not allowed"),
    (with_(subtask=5), "subtask must be a string"),
    (with_(subtask="s" * 10_000), "at most 2000 characters"),
    (json.dumps({k: v for k, v in GOOD.items() if k != "action"}), "missing keys ['action']"),
    ('{"subtask": "a", "subtask": "b", "action": "press"}', "appears twice"),
    (with_(**{"x" * 100_000: 1})[:MAX_ANSWER_CHARS], "not valid JSON"),
    (with_(action="NaN").replace('"NaN"', "NaN"), "is not allowed"),
    ("```json\n" + with_() + "\n```", "pass lenient=True"),
    ("Sure! " + with_(), "not valid JSON"),
]


@pytest.mark.parametrize("text, needle", BAD_JSON, ids=[f"j{i}" for i in range(len(BAD_JSON))])
def test_bad_procedural_state_json(text, needle):
    with pytest.raises(ProceduralStateError) as info:
        ProceduralState.from_json(text)
    msg = str(info.value)
    assert isinstance(info.value, VLAProError) and len(msg) <= MAX_MESSAGE and needle in msg, msg[:300]


def test_lenient_message_is_about_lenient():
    text = "Here it is:\n```json\n" + with_() + "\n```"
    with pytest.raises(ProceduralStateError) as info:
        ProceduralState.from_json(text, lenient=True)
    assert "pass lenient=True" not in str(info.value) and "text before or after the fence" in str(info.value)
    assert ProceduralState.from_json("```json\n" + with_() + "\n```", lenient=True).action == "press"


FROM_DICT = [None, 5, "pick", [GOOD], {**GOOD, "action": "x" * 10**6}, {f"k{i}": i for i in range(50_000)},
             {1: 2, (3,): 4}]


@pytest.mark.parametrize("obj", FROM_DICT, ids=[f"d{i}" for i in range(len(FROM_DICT))])
def test_bad_from_dict(obj):
    with pytest.raises(ProceduralStateError) as info:
        ProceduralState.from_dict(obj)
    assert len(str(info.value)) <= MAX_MESSAGE


QUERIES = [None, 5, b"{}", object(), "x" * 10**6, [1, 2]]


@pytest.mark.parametrize("obj", QUERIES, ids=[f"q{i}" for i in range(len(QUERIES))])
def test_bank_queries_are_typed(obj):
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    with pytest.raises(ProceduralStateError) as info:
        bank.retrieve(obj)
    assert len(str(info.value)) <= MAX_MESSAGE


BAD_ANSWERS = [None, 42, b"bytes", {"action": "press"}, "", "x" * 1_000_000, "[" * 100_000,
               with_(action="y" * 200_000), "```json\n{}\n```", with_(target_point="nowhere")]


@pytest.mark.parametrize("answer", BAD_ANSWERS, ids=[f"v{i}" for i in range(len(BAD_ANSWERS))])
def test_vlm_bad_answers_give_bounded_extraction_errors(answer):
    prompts = []
    ex = VLMExtractor(lambda p, i: prompts.append(p) or answer, retries=4, lenient=True)
    ex.reset("press the button")
    with pytest.raises(ExtractionError) as info:
        ex(np.zeros(39), {}, [])
    assert len(str(info.value)) <= 600 and "5 attempt(s)" in str(info.value)
    assert len(prompts) == 5
    assert max(map(len, prompts)) <= len(prompts[0]) + 600  # the retry prompt stays bounded
    assert len(set(map(len, prompts[1:]))) <= 1 or max(map(len, prompts[1:])) - min(map(len, prompts[1:])) <= 600


def test_vlm_retry_prompt_does_not_grow_with_each_bad_answer():
    answers = iter(["z" * (10**5 * k) for k in range(1, 7)])
    prompts = []
    ex = VLMExtractor(lambda p, i: prompts.append(p) or next(answers), retries=5)
    ex.reset("x")
    with pytest.raises(ExtractionError):
        ex(None, {}, [])
    assert max(map(len, prompts)) < len(prompts[0]) + 600  # was 1.6 k -> 1 M characters


VLM_KWARGS = [{"client": None}, {"client": 5}, {"client": print, "lenient": "yes"},
              {"client": print, "retries": -1}, {"client": print, "retries": True}, {"client": print, "retries": 1.5}]


@pytest.mark.parametrize("kwargs", VLM_KWARGS, ids=[f"c{i}" for i in range(len(VLM_KWARGS))])
def test_vlm_constructor_arguments(kwargs):
    kwargs = dict(kwargs)
    client = kwargs.pop("client")
    with pytest.raises(ExtractorArgumentError) as info:
        VLMExtractor(client, **kwargs)
    assert isinstance(info.value, (TypeError, ValueError)) and len(str(info.value)) <= MAX_MESSAGE


def test_vlm_order_and_instruction_checks():
    ex = VLMExtractor(lambda p, i: with_())
    with pytest.raises(ExtractorStateError, match="reset"):
        ex(None, {}, [])
    with pytest.raises(ExtractorArgumentError):
        ex.reset(None)
    with pytest.raises(ExtractorArgumentError):
        build_prompt(b"bytes", [])
    with pytest.raises(ProceduralStateError):
        build_prompt("x", [object()])
    with pytest.raises(ProceduralStateError):
        build_prompt("x", [{"action": "x" * 10**6}])


ORACLE_INFO = [None, {}, {"procedural_state": None}, {"procedural_state": "x" * 10**6},
               {"procedural_state": {**GOOD, "action": "fly"}}, [1, 2]]


@pytest.mark.parametrize("info", ORACLE_INFO, ids=[f"o{i}" for i in range(len(ORACLE_INFO))])
def test_oracle_on_bad_info(info):
    with pytest.raises(ProceduralStateError) as exc:
        OracleExtractor()(None, info, [])
    assert len(str(exc.value)) <= MAX_MESSAGE
