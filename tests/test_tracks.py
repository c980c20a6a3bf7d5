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
