"""A per-call RetrievalConfig overrides the bank's settings for that call only."""

import pytest

from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, ProceduralState, RetrievalConfig, RetrievalError


def _bank():
    bank = ProceduralMemoryBank(embedder=ExactMatchEmbedder(), config=RetrievalConfig(k=1))
    import torch

    sd = {"base_model.model.0.lora_A.weight": torch.zeros(2, 4), "base_model.model.0.lora_B.weight": torch.zeros(3, 2)}
    for task, target in (("a", "center"), ("b", "back"), ("c", "left")):
        bank.add(task, [ProceduralState("s", "place", "cuboid", "vertical", target)], sd, lora_alpha=2)
    return bank


def test_per_call_config():
    bank = _bank()
    q = ProceduralState("q", "place", "cuboid", "vertical", "back")
    assert [r.task for r in bank.retrieve(q)] == ["b"]
    two = bank.retrieve(q, config=RetrievalConfig(k=2, temperature=0.1))
    assert len(two) == 3 and two[0].task == "b" and two[0].weight > 0.9  # a and c tie at k=2: both fused
    assert bank.retrieve(q, config=RetrievalConfig(k=3, min_score=0.99))[0].task == "b"
    assert len(bank.retrieve(q)) == 1  # the bank's own config is untouched
    with pytest.raises(RetrievalError, match="RetrievalConfig"):
        bank.retrieve(q, config={"k": 2})
