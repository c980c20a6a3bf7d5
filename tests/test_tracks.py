"""The paper-protocol track: the table-4 rule holds (exact-match and MiniLM eq. 4), breaks are caught."""

import dataclasses

import gymnasium as gym
import pytest

import vlapro_envs
from vlapro_envs.catalog import CatalogError, _catalog
from vlapro_envs.registration import registered_ids
from vlapro_envs.tracks import MIN_MEMORIES, MIN_UNSEEN, TrackPair, check_track, get_track, list_tracks, pair_check

PAPER = get_track("paper")


def test_paper_track_shape_and_registration():
    assert "paper" in list_tracks()
    assert len(PAPER.memories) >= MIN_MEMORIES and len(PAPER.unseen) >= MIN_UNSEEN
    assert set(PAPER.memories) <= set(PAPER.seen)
    assert all(vlapro_envs.get_task(t).split == "seen" for t in PAPER.seen)
    assert all(vlapro_envs.get_task(t).split == "unseen" for t in PAPER.unseen_tasks)
    assert {"VLAPro/paper-seen-v0", "VLAPro/paper-unseen-v0"} <= set(registered_ids())
    env = gym.make("VLAPro/paper-unseen-v0")
    drawn = {env.reset(seed=s)[1]["task"] for s in range(12)}
    assert drawn <= set(PAPER.unseen_tasks) and len(drawn) > 1
    env.close()


def test_rule_holds_with_exact_match_fields():
    checks = check_track(PAPER, _catalog())
    assert len(checks) == len(PAPER.unseen)
    for c, p in zip(checks, PAPER.unseen):
        assert c.top == p.source and c.margin > 0 and c.shares_field
        assert c.habit is not None and c.habit != (c.query.ee_orientation, c.query.target_point)


def _broken(**changes):
    return dataclasses.replace(PAPER, **changes)


def test_ties_wrong_sources_and_unbiased_sets_are_refused():
    tasks = _catalog()
    # block-push places the block on the marker: it ties with push-behind for block-push-behind
    with pytest.raises(CatalogError, match=r"block-push-behind .*ties with \['block-push'\]"):
        check_track(_broken(seen=PAPER.seen + ("block-push",), memories=PAPER.memories + ("block-push",)), tasks)
    pairs = tuple(TrackPair(p.task, "pick-place" if p.task == "block-place-behind" else p.source, p.stage, p.rationale)
                  for p in PAPER.unseen)
    with pytest.raises(CatalogError, match="block-place-behind .*top-1 memory is 'pick-place-behind'"):
        check_track(_broken(unseen=pairs), tasks)
    # without block-place the seen set's place habit (V, center) is no longer dominant
    no_habit = tuple(t for t in PAPER.seen if t != "block-place")
    with pytest.raises(CatalogError, match="no dominant habit for 'place'"):
        check_track(_broken(seen=no_habit, memories=no_habit), tasks)
    with pytest.raises(CatalogError, match="needs >= 8 memories"):
        check_track(_broken(memories=PAPER.memories[:5]), tasks)
    with pytest.raises(CatalogError, match="'reach' is a seen task, expected unseen"):
        check_track(_broken(unseen=PAPER.unseen + (TrackPair("reach", "push", 0, ""),)), tasks)


def test_pair_check_reports_scores_best_first():
    tasks = _catalog()
    c = pair_check(tasks["block-place-behind"], 1, [tasks[m] for m in PAPER.memories], [tasks[s] for s in PAPER.seen])
    assert list(c.scores)[0] == "pick-place-behind" and c.scores["pick-place-behind"] == pytest.approx(0.85)
    assert c.scores["block-place"] == pytest.approx(0.65) and c.margin == pytest.approx(0.2)


def test_rule_holds_under_the_minilm_bank():
    """The real retrieval path (MiniLM field embeddings, the bank's eq. 4) keeps every source unique top-1."""
    torch = pytest.importorskip("torch")
    from vlapro_envs.memory import MiniLMEmbedder, ProceduralMemoryBank, RetrievalConfig

    sd = {"base_model.model.0.lora_A.weight": torch.zeros(1, 3), "base_model.model.0.lora_B.weight": torch.zeros(2, 1)}
    bank = ProceduralMemoryBank(MiniLMEmbedder(), RetrievalConfig(k=2))
    for m in PAPER.memories:
        bank.add(m, vlapro_envs.get_task(m).procedural_states, sd, lora_alpha=1)
    for p in PAPER.unseen:
        z = vlapro_envs.get_task(p.task).procedural_states[p.stage]
        top, second = bank.retrieve(z, k=2)[:2]
        assert top.task == p.source and top.score - second.score > 1e-6, (p.task, top, second)


def test_task_sets_are_named_once_as_data():
    """Every fixed task set of the experiments is read from data/tracks.json; the catalog checks them."""
    from vlapro_envs.experiments import behavior, behavior_cells, eval_config, pipeline
    from vlapro_envs.tracks import UnknownTrackError, _check_task_sets, list_task_sets, task_set

    sets = list_task_sets()
    assert pipeline.QUICK_SEEN == behavior.BEHAVIOR_SEEN == sets["relational-seen"]
    assert pipeline.EVAL_UNSEEN == behavior.BEHAVIOR_UNSEEN == eval_config.QUICK_TASKS == sets["relational-unseen"]
    assert eval_config.FULL_TASKS[:4] == eval_config.QUICK_TASKS and len(eval_config.FULL_TASKS) == 9
    assert pipeline.QUICK_PRETRAIN == sets["quick-pretrain"] and behavior.BEHAVIOR_SEEN_WIDE == sets["wide-seen"]
    # the two former EVAL_SEENs: distinct sets under distinct names
    assert pipeline.EVAL_SEEN == sets["pipeline-check-seen"] != behavior_cells.BEHAVIOR_EVAL_SEEN == sets["behaviorvla-eval-seen"]
    for name, tasks in sets.items():
        assert len(set(tasks)) == len(tasks) and all(vlapro_envs.get_task(t).name == t for t in tasks), name
    with pytest.raises(KeyError, match="unknown task set 'nope'"):
        task_set("nope")
    with pytest.raises(UnknownTrackError):
        get_track("nope")
    tasks = _catalog()
    with pytest.raises(CatalogError, match="'reach' is a seen task, the set takes \\['unseen'\\]"):
        _check_task_sets({"x": {"splits": ["unseen"], "tasks": ["reach"]}}, tasks)
    with pytest.raises(CatalogError, match="unknown task 'nope'.*lists a task twice|lists a task twice.*unknown task 'nope'"):
        _check_task_sets({"x": {"splits": ["seen"], "tasks": ["nope", "reach", "reach"]}}, tasks)
