"""The catalog's rules: schema, families and splits, sources, instructions, lookups."""

import re

import pytest

import vlapro_envs
from vlapro_envs.schema import ROBOTWIN_VALUES, SCHEMA, SCHEMA_VERSION
from vlapro_envs import get_task, list_families, list_tasks
from vlapro_envs.catalog import CatalogError, _parse_task, _validate


def test_every_metaworld_v3_task_once_plus_variants():
    from metaworld.env_dict import ENV_CLS_MAP

    from vlapro_envs.variants import VARIANTS

    stock = [t for t in list_tasks() if not t.variant_of]
    assert sorted(t.metaworld_env for t in stock) == sorted(ENV_CLS_MAP)
    assert sorted(t.metaworld_env for t in list_tasks() if t.variant_of) == sorted(VARIANTS)


def test_schema_keeps_paper_values_and_is_versioned():
    for field, values in ROBOTWIN_VALUES.items():
        assert SCHEMA[field][: len(values)] == values
    for extra in ("pull", "turn", "insert", "reach"):
        assert extra in SCHEMA["action"]
    for extra in ("lever", "dial", "drawer", "door"):
        assert extra in SCHEMA["entity_shape"]
    assert SCHEMA_VERSION


def test_families_and_splits():
    fams = list_families()
    assert {"press", "push", "pick_place", "articulated"} <= set(fams) and len(fams) >= 5
    by = {s: list_tasks(split=s) for s in ("seen", "unseen", "pretrain")}
    assert len(by["seen"]) >= 24 and len(by["unseen"]) >= 14 and len(by["pretrain"]) >= 1
    names = [set(t.name for t in v) for v in by.values()]
    assert not (names[0] & names[1] or names[0] & names[2] or names[1] & names[2])
    for fam, splits in fams.items():
        for split, tasks in splits.items():
            assert all(get_task(t).family == fam and get_task(t).split == split for t in tasks)


@pytest.mark.parametrize("task", [t.name for t in list_tasks(split="unseen")])
def test_unseen_task_rules(task):
    t = get_task(task)
    src = get_task(t.source_task)
    assert src.split == "seen"
    assert {s.action for s in t.procedural_states} & {s.action for s in src.procedural_states}
    mine = [s.key() for s in t.procedural_states]
    for other in list_tasks(split="seen"):
        if other.name != t.source_task:  # only the declared source may share D_i
            assert mine != [s.key() for s in other.procedural_states], f"same D_i as {other.name}"


def test_no_separate_approach_stage_and_versions():
    from vlapro_envs.catalog import CATALOG_VERSION, catalog_version

    assert catalog_version() == CATALOG_VERSION == 2 and SCHEMA_VERSION.endswith("/2")
    for t in list_tasks():
        actions = [z.action for z in t.procedural_states]
        # reach survives only as the task's own procedure: nothing but reaching follows it
        for m, a in enumerate(actions):
            if a == "reach":
                assert set(actions[m:]) == {"reach"}, (t.name, actions)


def _norm(text):
    return re.sub(r"\s+", " ", text.lower()).strip(" .!")


def test_instructions():
    seen_texts = {_norm(i) for t in list_tasks(split="seen") for i in t.instructions}
    for t in list_tasks():
        assert t.instructions[0] == t.instruction
        assert len(t.instructions) >= 11, t.name  # reference + at least 10 paraphrases
        assert len({_norm(i) for i in t.instructions}) == len(t.instructions)
        if t.split == "unseen":
            assert not {_norm(i) for i in t.instructions} & seen_texts, t.name


def test_get_task_suggests_close_matches():
    with pytest.raises(KeyError, match="did you mean.*pick-place"):
        get_task("pick-plac")
    assert get_task("VLAPro/pick-place-v0").name == "pick-place"
    assert get_task("pick-place").env_id == "VLAPro/pick-place-v0"


def test_list_tasks_filters_and_errors():
    assert all(t.family == "press" for t in list_tasks(family="press"))
    with pytest.raises(ValueError, match="split must be one of"):
        list_tasks(split="train")
    with pytest.raises(ValueError, match="unknown family"):
        list_tasks(family="nope")


def _raw(**over):
    raw = {
        "name": "x", "env": "reach-v3", "family": "reach", "split": "seen", "instruction": "Reach.",
        "stages": [{"subtask": "reach", "action": "reach", "entity_shape": "other",
                    "ee_orientation": "vertical", "target_point": "center", "done": [["success"]]}],
    }
    raw.update(over)
    return raw


@pytest.mark.parametrize(
    "over, match",
    [
        ({"split": "train"}, "split"),
        ({"stages": [{"subtask": "s", "action": "fly", "entity_shape": "other", "ee_orientation": "vertical",
                      "target_point": "center", "done": [["success"]]}]}, "action='fly'"),
        ({"stages": [{"subtask": "s", "action": "reach", "entity_shape": "other", "ee_orientation": "vertical",
                      "target_point": "center", "done": [["teleport"]]}]}, "unknown predicate"),
        ({"stages": [{"subtask": "s", "action": "reach", "entity_shape": "other", "ee_orientation": "vertical",
                      "target_point": "center", "done": [["near", "hand", "moon", 0.1]]}]}, "unknown point"),
    ],
)
def test_bad_catalog_entries_raise(over, match):
    with pytest.raises(CatalogError, match=match):
        _parse_task(_raw(**over), {})


def test_validate_rejects_unseen_copy_of_seen():
    seen = _parse_task(_raw(name="a"), {})
    other = _parse_task(_raw(name="c"), {})
    unseen = _parse_task(_raw(name="b", split="unseen", source_task="a", rationale="why"), {})
    _validate({"a": seen, "b": unseen})  # its declared source may share D_i
    with pytest.raises(CatalogError, match="same D_i as seen task 'c'"):
        _validate({"a": seen, "b": unseen, "c": other})
    with pytest.raises(CatalogError, match="seen source_task"):
        _validate({"b": _parse_task(_raw(name="b", split="unseen", source_task=None, rationale="why"), {})})
    with pytest.raises(CatalogError, match="rationale"):
        _validate({"a": seen, "b": _parse_task(_raw(name="b", split="unseen", source_task="a"), {})})


def test_package_doctest_example():
    assert vlapro_envs.get_task("pick-place").procedural_states[0].action == "pick"
