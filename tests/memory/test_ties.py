"""Exact ties in eq. 4 are never resolved by the bank's insertion order."""

import itertools

import numpy as np
import pytest
import torch

from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, ProceduralState, RetrievalConfig, RetrievalError
from vlapro_envs.memory.retrieval import top_k_ties

SD = {"base_model.model.0.lora_A.weight": torch.zeros(1, 3), "base_model.model.0.lora_B.weight": torch.zeros(2, 1)}

MEMORIES = {  # (action, shape, orientation, point): four tie at place/cuboid/*/* for a place-back query
    "place-a": [("pick", "cuboid", "vertical", "center"), ("place", "cuboid", "vertical", "center")],
    "place-b": [("place", "cuboid", "vertical", "left")],
    "place-c": [("place", "cuboid", "vertical", "right")],
    "zz-best": [("place", "spherical", "vertical", "back")],
    "push-d": [("push", "cuboid", "horizontal", "back")],
}


def _bank(order, ties="fuse"):
    bank = ProceduralMemoryBank(ExactMatchEmbedder(), RetrievalConfig(k=2, ties=ties))
    for task in order:
        bank.add(task, [ProceduralState("", *z) for z in MEMORIES[task]], SD, lora_alpha=1)
    return bank


def _result(bank, q, **kw):
    return [(r.task, r.score, r.weight, r.state.key()) for r in bank.retrieve(q, **kw)]


@pytest.mark.parametrize("ties", ["fuse", "name"])
def test_permuting_insertion_order_gives_same_retrieval_and_weights(ties):
    q = ProceduralState("", "place", "cuboid", "vertical", "back")
    perms = list(itertools.permutations(MEMORIES))
    rng = np.random.default_rng(0)
    picks = [perms[i] for i in rng.choice(len(perms), 12, replace=False)] + [tuple(sorted(MEMORIES, reverse=True))]
    ref = _result(_bank(sorted(MEMORIES), ties), q)
    for order in picks:
        bank = _bank(order, ties)
        assert _result(bank, q) == ref
        for k in (1, 3, 4):
            assert _result(bank, q, k=k) == _result(_bank(sorted(MEMORIES), ties), q, k=k)
        for method in ("exact", "index"):
            assert _result(bank, q, method=method) == ref


def test_fuse_rule_fuses_every_tied_memory_with_equal_weights():
    q = ProceduralState("", "place", "cuboid", "vertical", "back")
    res = _bank(list(MEMORIES)).retrieve(q, k=2)
    # zz-best: 0.35 + 0.15 + 0.35 = 0.85 (shape differs); the three place/cuboid memories tie at 0.65
    assert [r.task for r in res] == ["zz-best", "place-a", "place-b", "place-c"]
    assert res[0].score == pytest.approx(0.85)
    assert len({r.score for r in res[1:]}) == 1 and len({r.weight for r in res[1:]}) == 1
    assert sum(r.weight for r in res) == pytest.approx(1.0)
    assert [r.task for r in _bank(list(MEMORIES)).retrieve(q, k=1)] == ["zz-best"]  # no tie at k=1


def test_name_rule_keeps_k_and_breaks_by_name():
    q = ProceduralState("", "place", "cuboid", "vertical", "back")
    for order in (list(MEMORIES), list(reversed(MEMORIES))):
        assert [r.task for r in _bank(order, "name").retrieve(q, k=2)] == ["zz-best", "place-a"]


def test_top_k_ties_function_and_bad_rule():
    s = np.array([0.3, 0.7, 0.3 + 1e-15, 0.7, 0.1])
    names = np.array([4, 3, 2, 1, 0])
    assert top_k_ties(s, 1, names).tolist() == [3, 1]  # 0.7 tie: both, by name
    assert top_k_ties(s, 3, names).tolist() == [3, 1, 2, 0]  # float noise below TIE_TOL is a tie
    assert top_k_ties(s, 3, names, "name").tolist() == [3, 1, 2]
    with pytest.raises(RetrievalError, match="ties must be one of"):
        RetrievalConfig(ties="first")
    assert RetrievalConfig.from_dict(RetrievalConfig(ties="name").to_dict()).ties == "name"


def test_a_bank_without_a_task_retrieves_as_one_built_without_it():
    """Leave-one-task-out: bank.without(T) ranks like a bank never given T, and the full bank is untouched."""
    q = ProceduralState("", "place", "cuboid", "vertical", "back")
    full = _bank(list(MEMORIES))
    loo = full.without(["zz-best"])
    assert _result(loo, q) == _result(_bank([t for t in MEMORIES if t != "zz-best"]), q)
    assert full.tasks == list(MEMORIES) and _result(full, q)[0][0] == "zz-best"
    assert loo.adapter("push-d") is full.adapter("push-d")  # shared, not copied
    with pytest.raises(Exception, match="not in the bank"):
        full.without(["no-such-task"])
