"""The mended learned extractor (issue 38, item 2): token attention, recombined instructions, a scene stage, soft queries."""

import zlib

import numpy as np
import pytest
import torch

from vlapro_envs.errors import ConfigError
from vlapro_envs.experiments.demos import load_demos, record_demos
from vlapro_envs.memory import FunctionEmbedder
from vlapro_envs.memory.bank import ProceduralMemoryBank
from vlapro_envs.memory.embedders import ExactMatchEmbedder
from vlapro_envs.memory.retrieval import RetrievalConfig, SoftProceduralState, action_weights
from vlapro_envs.policies.extractors import ExtractorArgumentError, ExtractorFormatError, ExtractorStateError
from vlapro_envs.policies.token_extractor import (
    READ_SLOTS,
    TokenExtractor,
    TokenExtractorConfig,
    recombinations,
    stage_features,
)
from vlapro_envs.policies.zero_shot_extractor import GOAL_DIRECTION
from vlapro_envs.schema import SCHEMA, SCORED_FIELDS, ProceduralState, ProceduralStateError

torch.set_num_threads(1)

HIDDEN_SLOTS = [*range(7, 18), *range(25, 36)]


def _bow(texts, dim=256):
    """A bag of words: each word its own direction (words in the same text add up)."""
    out = np.full((len(texts), dim), 1e-3)
    for i, text in enumerate(texts):
        for word in text.lower().replace(".", " ").replace(",", " ").split():
            out[i, zlib.crc32(word.encode()) % dim] += 1.0
    return out


BOW = FunctionEmbedder(_bow, id="bow-256")
TASKS = ("pick-place", "block-place", "pick-place-behind", "push")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("token-demos")
    for task in TASKS:
        record_demos(task, n_episodes=2, root=root, progress=False)
    return [e for t in TASKS for e in load_demos(t, root=root)]


@pytest.fixture(scope="module")
def ext(demos):
    return TokenExtractor.fit(demos, BOW, epochs=8, seed=0, recombinations=30, augment_prob=0.7)


def _state(a, o, e="vertical", p="center"):
    return ProceduralState("", a, o, e, p)


def test_unseen_field_combinations(ext, demos):
    """The block (seen only with "on the blue marker") with "behind" (seen only with the puck): both fields right."""
    pp = next(e for e in demos if e.task == "pick-place")
    obs = np.asarray(pp.observations)
    grasped = next(t for t, s in enumerate(pp.procedural_states) if s["action"] == "place")
    t_mid = (grasped + len(obs)) // 2  # carrying it
    for text, entity, target in (("Pick up the block and place it behind the blue marker.", "cuboid", "back"),
                                 ("Pick up the puck and place it on the blue marker.", "upright_cylindrical", "center")):
        ext.reset(text)
        z = ext(obs[t_mid], {}, [])
        ext.reset(text)
        assert ext(obs[0], {}, []).key() == ("pick", entity, "vertical", "center")


def test_recombinations_follow_the_phrases(demos):
    entries = [(e.task, e.instruction, [ProceduralState.from_dict(s) for s in e.procedural_states]) for e in demos]
    recs = recombinations(entries, 20, seed=3)
    assert recs == recombinations(entries, 20, seed=3)  # seeded
    assert {r.template for r in recs} == set(TASKS)
    ball = [r for r in recs if " ball " in f" {r.text.lower()} "]
    assert ball and all(r.entity == "spherical" for r in ball)
    behind = [r for r in recs if "behind the blue marker" in r.text and r.template != "pick-place-behind"]
    assert all(r.target == "back" for r in behind)
    for r in recs:
        assert r.entity in SCHEMA["entity_shape"]
        assert r.target is None or r.target in SCHEMA["target_point"] or r.target == GOAL_DIRECTION
    scene = [r for r in recs if r.target == GOAL_DIRECTION]
    assert scene and all(r.template == "push" for r in scene)  # only a push takes its direction from the scene


def test_soft_probabilities_and_the_query_score(ext, demos):
    ep = demos[0]
    ext.reset(ep.instruction)
    z = ext(np.asarray(ep.observations[3]), {}, [])
    assert isinstance(z, SoftProceduralState)
    for j, f in enumerate(SCORED_FIELDS):
        p = np.asarray(z.probabilities[j])
        assert p.shape == (len(SCHEMA[f]),) and (p >= 0).all() and abs(p.sum() - 1) < 1e-9
        assert SCHEMA[f][int(np.argmax(p))] == getattr(z, f)
    assert set(z.to_dict()) == {"subtask", *SCORED_FIELDS}
    # the bank scores it by the expected eq. 5 similarity: recompute it independently, state by state
    emb = ExactMatchEmbedder()
    bank = ProceduralMemoryBank(emb)
    lora = {"0.lora_A.weight": torch.zeros(1, 3), "0.lora_B.weight": torch.zeros(2, 1)}
    mem = {"a": [_state("pick", "cuboid"), _state("place", "cuboid", p="back")],
           "b": [_state("push", "upright_cylindrical", p="left")],
           "c": [_state("place", "upright_cylindrical")]}
    for t, states in mem.items():
        bank.add(t, states, lora, lora_alpha=1)
    cfg = RetrievalConfig(k=3)
    got = {r.task: r.score for r in bank.retrieve(z, config=cfg)}
    from vlapro_envs.memory.embedders import field_text

    def vec(f, v):
        return emb([field_text(f, v)])[0]

    want = {}
    for t, states in mem.items():
        best = -np.inf
        for s in states:
            score = 0.0
            for ia, a in enumerate(SCHEMA["action"]):
                pa = z.probabilities[0][ia]
                if pa == 0:
                    continue
                w = action_weights(a, cfg)
                sim = w[0] * float(vec("action", a) @ vec("action", s.action))
                for j, f in enumerate(SCORED_FIELDS[1:], start=1):
                    sim += w[j] * sum(p * float(vec(f, v) @ vec(f, getattr(s, f))) for v, p in zip(SCHEMA[f], z.probabilities[j]))
                score += pa * sim
            best = max(best, score)
        want[t] = best
    assert set(got) == set(want)
    for t in want:
        assert got[t] == pytest.approx(want[t], abs=1e-9)
    # a one-hot distribution scores exactly as the hard state
    hard = _state("place", "cuboid", p="back")
    one = SoftProceduralState.from_probabilities({f: {getattr(hard, f): 1.0} for f in SCORED_FIELDS})
    assert [(r.task, r.score) for r in bank.retrieve(one, config=cfg)] == [(r.task, r.score) for r in bank.retrieve(hard, config=cfg)]
    # soft=False: a plain state
    plain = TokenExtractor(ext.net, BOW, g_mean=ext.g_mean, g_std=ext.g_std, subtasks=ext.subtasks,
                           config=TokenExtractorConfig(soft=False), meta=ext.meta)
    plain.reset(ep.instruction)
    assert type(plain(np.asarray(ep.observations[3]), {}, [])) is ProceduralState


def test_stage_follows_the_observation_not_the_hidden_slots(ext, demos):
    ep = next(e for e in demos if e.task == "pick-place")
    obs = np.asarray(ep.observations)
    t_place = next(t for t, s in enumerate(ep.procedural_states) if s["action"] == "place")
    t_mid = (t_place + len(obs)) // 2  # carrying it
    ext.reset(ep.instruction)
    first = ext(obs[0], {}, [])
    later = ext(obs[t_mid], {}, [first])  # the same episode's extractor: grasped and lifted now
    assert (first.action, later.action) == ("pick", "place")
    rng = np.random.default_rng(0)
    for t in (0, t_mid):
        ext.reset(ep.instruction)
        ext(obs[0], {}, [])
        ref = ext.probabilities(obs[t], [])
        x0, x = obs[0].copy(), obs[t].copy()
        x0[HIDDEN_SLOTS] = 0.0  # the perceived state (privileged="zero")
        x[HIDDEN_SLOTS] = rng.normal(size=len(HIDDEN_SLOTS)) * 5  # or anything else
        ext.reset(ep.instruction)
        ext(x0, {}, [])
        got = ext.probabilities(x, [])
        for f in SCORED_FIELDS:
            assert np.array_equal(got[f], ref[f]), f
    assert not set(HIDDEN_SLOTS) & set(READ_SLOTS)
    f0 = stage_features(obs[5], obs[0])
    y = obs[5].copy()
    y[HIDDEN_SLOTS] = 9.0
    assert np.array_equal(stage_features(y, obs[0]), f0)


def test_save_load_round_trip_is_bit_identical(ext, demos, tmp_path):
    back = TokenExtractor.load(ext.save(tmp_path / "tok"), BOW)
    a, b = ext.net.state_dict(), back.net.state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert np.array_equal(ext.g_mean, back.g_mean) and np.array_equal(ext.g_std, back.g_std)
    assert back.config == ext.config and back.losses == ext.losses
    ep = demos[1]
    for e in (ext, back):
        e.reset(ep.instruction)
    for t in (0, 10, 40):
        pa = ext.probabilities(np.asarray(ep.observations[t]), [])
        pb = back.probabilities(np.asarray(ep.observations[t]), [])
        assert all(np.array_equal(pa[f], pb[f]) for f in SCORED_FIELDS)
    acc = back.evaluate(demos, chunk_len=8)
    assert acc["n"] > 0 and 0 <= acc["all"] <= 1
    with pytest.raises(ExtractorFormatError, match="embedder"):
        TokenExtractor.load(tmp_path / "tok", FunctionEmbedder(_bow, id="other"))
    with pytest.raises(ExtractorFormatError, match="not a saved TokenExtractor"):
        TokenExtractor.load(tmp_path / "nothing", BOW)


def test_bad_arguments_raise_typed_errors(ext, demos):
    with pytest.raises(ConfigError, match="epochs"):
        TokenExtractorConfig(epochs=0)
    with pytest.raises(ConfigError, match="augment_prob"):
        TokenExtractorConfig(augment_prob=1.5)
    with pytest.raises(ConfigError, match="soft"):
        TokenExtractorConfig(soft="yes")
    with pytest.raises(ConfigError, match="unknown"):
        TokenExtractorConfig.from_dict({"epoch": 3})
    with pytest.raises(ExtractorArgumentError, match="no episodes"):
        TokenExtractor.fit([], BOW)
    with pytest.raises(ExtractorArgumentError, match="embedder"):
        TokenExtractor.fit(demos[:1], object())
    with pytest.raises(ExtractorArgumentError, match="config"):
        TokenExtractor.fit(demos[:1], BOW, config=3)
    fresh = TokenExtractor(ext.net, BOW, g_mean=ext.g_mean, g_std=ext.g_std, subtasks={}, config=ext.config, meta=ext.meta)
    with pytest.raises(ExtractorStateError, match="reset"):
        fresh(np.zeros(39), {}, [])
    with pytest.raises(ExtractorArgumentError, match="instruction"):
        ext.reset("")
    ext.reset("Push the puck to the goal.")
    with pytest.raises(ExtractorArgumentError, match="39"):
        ext(np.zeros(5), {}, [])
    with pytest.raises(ExtractorArgumentError, match="state vector"):
        ext({"pixels": np.zeros((8, 8, 3), np.uint8)}, {}, [])
    with pytest.raises(ExtractorArgumentError, match="chunk_len"):
        ext.evaluate(demos[:1], chunk_len=0)
    with pytest.raises(ProceduralStateError, match="summing to 1"):
        SoftProceduralState("", "pick", "cuboid", "vertical", "center",
                            probabilities=tuple((0.5,) * len(SCHEMA[f]) for f in SCORED_FIELDS))
    with pytest.raises(ProceduralStateError, match="one row per scored field"):
        SoftProceduralState("", "pick", "cuboid", "vertical", "center", probabilities=((1.0,),))


def test_run_context_builds_the_row(tmp_path, ext):
    from vlapro_envs.experiments.engine_jobs import EXTRACTORS, Method
    from vlapro_envs.experiments.methods import LEARNED_EXTRACTORS, load_learned_extractor

    assert "learned_tokens" in EXTRACTORS and Method("vlapro", extractor="learned_tokens", k=1).name == "vlapro[learned_tokens,k=1]"
    ext.save(tmp_path / LEARNED_EXTRACTORS["learned_tokens"])
    assert isinstance(load_learned_extractor("learned_tokens", tmp_path, BOW), TokenExtractor)
    from vlapro_envs.experiments.engine import EngineError

    with pytest.raises(EngineError, match="no learned extractor"):
        load_learned_extractor("learned", tmp_path, BOW)


def test_plane_symmetries_move_features_and_directions_together():
    from vlapro_envs.policies.token_augment import direction_codes, plane_symmetries

    rng = np.random.default_rng(1)
    feats = rng.normal(size=(50, 4))  # columns: (x, y) pairs 0/1 and 2/3
    views, maps = plane_symmetries(feats, (0, 2), (1, 3))
    assert len(views) == 8 and np.array_equal(views[0], feats)
    base = direction_codes(feats[:, 2], feats[:, 3])
    for v, m in zip(views, maps):
        assert np.array_equal(direction_codes(v[:, 2], v[:, 3]), m[base])  # the label moves as the scene does
        assert sorted(m.tolist()) == list(range(len(SCHEMA["target_point"])))  # a permutation
    right = SCHEMA["target_point"].index("right")
    assert direction_codes(np.array([0.3]), np.array([0.1]))[0] == right


def test_prepare_fits_the_token_row_per_run_and_reuses_it(tmp_path):
    import json

    from vlapro_envs.experiments.evaluation import EvalError, prepare_learned_extractors

    data = tmp_path / "datasets-quick"
    for task in ("push", "pick-place"):
        record_demos(task, n_episodes=1, root=data, progress=False)
    (tmp_path / "summary.json").write_text(json.dumps({"config": {"seen_tasks": ["push", "pick-place"]}}))
    run = tmp_path / "seed_3"
    run.mkdir()
    first = prepare_learned_extractors(tmp_path, [(3, run)], epochs=1, embedder="hash", extractors=("learned_tokens",))
    assert first[3]["learned_tokens"]["reused"] is False
    assert (run / "learned_tokens_extractor" / "extractor.json").is_file()
    assert not (run / "learned_extractor").exists()  # only the rows asked for
    again = prepare_learned_extractors(tmp_path, [(3, run)], epochs=1, embedder="hash", extractors=("learned_tokens",))
    assert again[3]["learned_tokens"]["reused"] is True
    from vlapro_envs.experiments.embedders import resolve_embedder

    assert TokenExtractor.load(run / "learned_tokens_extractor", resolve_embedder("hash")).config.seed == 3
    with pytest.raises(EvalError, match="fitted extractor rows"):
        prepare_learned_extractors(tmp_path, [(3, run)], epochs=1, embedder="hash", extractors=("zero_shot",))
