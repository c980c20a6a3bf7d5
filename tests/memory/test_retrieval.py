"""Retrieval: action-aware weights (eq. 5), task max (eq. 4), top-k, softmax (eq. 6), both paths."""

import math

import numpy as np
import pytest
import torch

from conftest import mlp, random_embedder, random_lora, random_states, state
from vlapro_envs.memory import (
    EmbeddingError,
    EmptyBankError,
    ExactMatchEmbedder,
    FunctionEmbedder,
    ProceduralMemoryBank,
    RetrievalConfig,
    RetrievalError,
)
from vlapro_envs.memory.embedders import embed_texts, field_text
from vlapro_envs.memory.retrieval import action_weights, fusion_weights, top_k
from vlapro_envs.schema import SCHEMA

TINY = {"0.lora_A.weight": torch.zeros(1, 2), "0.lora_B.weight": torch.zeros(2, 1)}


def test_paper_weight_table_and_sums():
    assert action_weights("press") == (0.4375, 0.1875, 0.1875, 0.1875)  # the default row over its sum, 0.8
    assert action_weights("pick")[1] == 0.35
    assert action_weights("place")[3] == 0.35
    assert action_weights("push")[2] == 0.35
    assert all(math.isclose(sum(action_weights(a)), 1.0) for a in SCHEMA["action"])
    literal = RetrievalConfig(weight_rows="literal")  # the ablation: the table as printed
    assert action_weights("press", literal) == (0.35, 0.15, 0.15, 0.15)
    assert math.isclose(sum(action_weights("press", literal)), 0.8)
    for a in ("pick", "place", "push"):
        assert action_weights(a, literal) == action_weights(a)  # these rows sum to 1 as printed


# appendix A.2's table (w_a, w_o, w_e, w_p), typed out here as the independent reference: pick
# stresses the object shape, place the target point, push the end-effector orientation; every
# other action takes the default row, which the paper prints as summing to 0.8 and which the
# default config divides by its sum (tests/test_eq5_eq6.py checks every row)
PAPER_TABLE = {"pick": (0.35, 0.35, 0.15, 0.15), "place": (0.35, 0.15, 0.15, 0.35), "push": (0.35, 0.15, 0.35, 0.15)}
PAPER_DEFAULT = (0.4375, 0.1875, 0.1875, 0.1875)
FIELDS4 = ("action", "entity_shape", "ee_orientation", "target_point")


def _reference_retrieve(query, memories, vectors, k):
    """Eq. 4-6 in plain numpy: per-field cosine, w_f(a_hat), max over states, top-k, softmax."""
    w = np.array(PAPER_TABLE.get(query.action, PAPER_DEFAULT))
    cos = lambda a, b: float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))  # noqa: E731
    scores = {}
    for task, states in memories.items():
        per_state = [sum(w[j] * cos(vectors[f, getattr(query, f)], vectors[f, getattr(z, f)]) for j, f in enumerate(FIELDS4))
                     for z in states]  # eq. 5 for each of the memory's states
        scores[task] = max(per_state)  # eq. 4
    ranked = sorted(scores, key=lambda t: -scores[t])[:k]  # stable: ties keep insertion order
    s = np.array([scores[t] for t in ranked])
    e = np.exp(s - s.max())
    return ranked, s, e / e.sum()  # eq. 6's softmax over the k scores


@pytest.mark.parametrize("seed", [0, 1])
def test_bank_scores_match_equations_4_and_5(seed):
    rng = np.random.default_rng(seed)
    vectors = {(f, v): rng.normal(size=16) for f in FIELDS4 for v in SCHEMA[f]}
    by_text = {f"{f.replace('_', ' ')}: {v.replace('_', ' ')}": x for (f, v), x in vectors.items()}
    bank = ProceduralMemoryBank(FunctionEmbedder(lambda texts: [by_text[t] for t in texts], id=f"ref-{seed}"))
    memories = {f"task{i}": random_states(rng, int(rng.integers(1, 6))) for i in range(7)}
    for task, states in memories.items():
        bank.add(task, states, TINY, lora_alpha=1)
    queries = random_states(rng, 20) + [state(a) for a in ("pick", "place", "push", "press")]
    for q in queries:
        want_tasks, want_scores, want_weights = _reference_retrieve(q, memories, vectors, k=3)
        for method in ("exact", "index"):
            got = bank.retrieve(q, k=3, method=method)
            assert [r.task for r in got] == want_tasks, (q, method)
            np.testing.assert_allclose([r.score for r in got], want_scores, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose([r.weight for r in got], want_weights, rtol=1e-5, atol=1e-6)
            for r in got:
                assert r.state in memories[r.task]


def test_exact_match_scores_are_the_matching_fields_weights(small_bank):
    """With one-hot embeddings eq. 5 is the sum of w_f(a_hat) over the fields that match."""
    q = state("pick", "upright_cylindrical", point="top")
    res = small_bank.retrieve(q, k=3, method="exact")
    assert [r.task for r in res][0] == "pick-puck"
    assert res[0].score == pytest.approx(0.35 + 0.35 + 0.15)  # a, o, e match; p does not
    assert sum(r.weight for r in res) == pytest.approx(1.0)


def test_subtask_is_never_scored(small_bank):
    a = small_bank.retrieve(state("push", "cuboid", "horizontal", "back", subtask="push it"), k=3)
    b = small_bank.retrieve(state("push", "cuboid", "horizontal", "back", subtask="something else entirely"), k=3)
    assert [(r.task, r.score) for r in a] == [(r.task, r.score) for r in b]


def test_temperature_sharpens_and_default_is_plain_softmax():
    s = np.array([0.6, 0.5])
    assert fusion_weights(s, 1.0) == pytest.approx(np.exp(s) / np.exp(s).sum())
    assert fusion_weights(s, 0.01)[0] > 0.99
    assert RetrievalConfig().temperature == 1.0 and RetrievalConfig().k == 2


def test_min_score_falls_back_to_nothing(small_bank):
    q = state("pick", "upright_cylindrical", point="top")
    small_bank.config = RetrievalConfig(min_score=0.5)
    assert [r.task for r in small_bank.retrieve(q, k=3)] == ["pick-puck"]
    small_bank.config = RetrievalConfig(min_score=0.99)
    assert small_bank.retrieve(q, k=3) == []


def test_top_k_is_deterministic_on_ties():
    assert top_k(np.array([0.5, 0.5, 0.5, 0.1]), 2).tolist() == [0, 1]
    assert top_k(np.array([0.1, 0.9]), 2).tolist() == [1, 0]
    assert top_k(np.zeros(5000), 3).tolist() == [0, 1, 2]  # the partition path
    big = np.random.default_rng(0).integers(0, 50, size=5000) / 50.0
    assert top_k(big, 40).tolist() == np.argsort(-big, kind="stable")[:40].tolist()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_index_path_returns_the_brute_force_top_k(seed):
    rng = np.random.default_rng(seed)
    bank = ProceduralMemoryBank(random_embedder(seed=seed))
    for t in range(12):
        bank.add(f"task{t}", random_states(rng, int(rng.integers(1, 40))), TINY, lora_alpha=1)
    for q in random_states(rng, 25):
        exact = bank.retrieve(q, k=5, method="exact")
        index = bank.retrieve(q, k=5, method="index")
        assert [r.task for r in exact] == [r.task for r in index]
        assert [r.score for r in exact] == [r.score for r in index]  # bit for bit
        assert [r.weight for r in exact] == [r.weight for r in index]


def test_auto_uses_index_for_large_banks_and_agrees():
    rng = np.random.default_rng(5)
    bank = ProceduralMemoryBank(random_embedder(), RetrievalConfig(index_min_states=100))
    for t in range(4):
        bank.add(f"t{t}", random_states(rng, 60), TINY, lora_alpha=1)
    q = random_states(rng, 1)[0]
    assert [r.task for r in bank.retrieve(q, k=4)] == [r.task for r in bank.retrieve(q, k=4, method="exact")]


def test_minilm_embedder_ranks_related_values():
    from vlapro_envs.memory import MiniLMEmbedder

    emb = MiniLMEmbedder()
    v = embed_texts(emb, [field_text("entity_shape", s) for s in ("lying_cylindrical", "upright_cylindrical", "button")])
    assert v.shape == (3, 384) and emb.id == "sentence-transformers/all-MiniLM-L6-v2"
    assert v[0] @ v[1] > v[0] @ v[2]


# ----------------------------------------------------------------- malformed inputs
def test_k_out_of_range_and_empty_bank(small_bank):
    q = state()
    with pytest.raises(RetrievalError, match="k=4 is larger than the bank, which holds 3 tasks"):
        small_bank.retrieve(q, k=4)
    with pytest.raises(RetrievalError, match="k must be an int >= 1, got 0"):
        small_bank.retrieve(q, k=0)
    with pytest.raises(RetrievalError, match="method must be"):
        small_bank.retrieve(q, k=1, method="faiss")
    with pytest.raises(EmptyBankError, match="no memories"):
        ProceduralMemoryBank(ExactMatchEmbedder()).retrieve(q)
    assert len(small_bank.retrieve(q)) == 2  # default k = config.k


@pytest.mark.parametrize(
    "fn, needle",
    [
        (lambda texts: [[float("nan"), 1.0] for _ in texts], "NaN or inf for 'action: pick'"),
        (lambda texts: [[1.0, 2.0]], "expected (40, d)"),
        (lambda texts: [[0.0, 0.0] for _ in texts], "zero vector"),
        (lambda texts: "nope", "not an array"),
    ],
)
def test_bad_user_embedder_is_refused_with_the_text(fn, needle):
    bank = ProceduralMemoryBank(FunctionEmbedder(fn, id="bad"))
    bank.add("t", [state()], TINY, lora_alpha=1)
    with pytest.raises(EmbeddingError) as info:
        bank.retrieve(state())
    assert needle in str(info.value)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        (dict(temperature=0.0), "temperature must be a finite number > 0; got 0.0"),
        (dict(temperature=float("nan")), "temperature"),
        (dict(default_weights=(0.5, 0.5)), "default_weights must be 4 finite numbers"),
        (dict(action_weights={"fly": (0.25,) * 4}), "unknown action 'fly'"),
        (dict(min_score=float("inf")), "min_score"),
        (dict(k=2.5), "k must be an int >= 1, got 2.5"),
    ],
)
def test_config_checks_show_the_value(kwargs, needle):
    with pytest.raises(RetrievalError) as info:
        RetrievalConfig(**kwargs)
    assert needle in str(info.value)


def test_bad_query_and_bad_states(small_bank):
    from vlapro_envs.memory import MemoryBankError, ProceduralStateError

    with pytest.raises(ProceduralStateError, match="not allowed"):
        small_bank.retrieve({**state().to_dict(), "action": "grab"})
    with pytest.raises(MemoryBankError, match="at least one"):
        small_bank.add("new", [], TINY, lora_alpha=1)
    with pytest.raises(MemoryBankError, match="bare state dict needs lora_alpha"):
        small_bank.add("new", [state()], TINY)


def test_exact_match_vocabulary_is_checked():
    with pytest.raises(EmbeddingError, match="no entry for 'colour: red'"):
        ExactMatchEmbedder()(["colour: red"])
    assert ExactMatchEmbedder().id == ExactMatchEmbedder().id


def test_random_lora_fixture_covers_every_linear_with_nonzero_factors():
    net = mlp(width=16, depth=3)
    sd = random_lora(net, r=4, seed=0)
    linears = [n for n, m in net.named_modules() if isinstance(m, torch.nn.Linear)]
    assert sorted(sd) == sorted(f"base_model.model.{n}.lora_{x}.weight" for n in linears for x in "AB")
    for n in linears:
        a, b = sd[f"base_model.model.{n}.lora_A.weight"], sd[f"base_model.model.{n}.lora_B.weight"]
        assert a.shape == (4, 16) and b.shape == (16, 4)
        assert (b @ a).abs().sum() > 0  # a real residual, not peft's zero-initialised B
    assert all(torch.equal(sd[k], v) for k, v in random_lora(net, r=4, seed=0).items())
    assert not torch.equal(sd[f"base_model.model.{linears[0]}.lora_A.weight"],
                           random_lora(net, r=4, seed=1)[f"base_model.model.{linears[0]}.lora_A.weight"])
    assert list(random_lora(net, names={linears[1]})) == [f"base_model.model.{linears[1]}.lora_{x}.weight" for x in "AB"]
