"""Procedural state extractors (vlapro_envs.policies.extractors): oracle, VLM prompt and parsing, learned classifier."""

from __future__ import annotations

import json
import warnings
import zlib

import gymnasium as gym
import numpy as np
import pytest
import torch

import vlapro_envs
from vlapro_envs.memory import FunctionEmbedder, ProceduralState, ProceduralStateError
from vlapro_envs.schema import FIELDS, SCHEMA, SCORED_FIELDS
from vlapro_envs.policies import load_minari_episodes
from vlapro_envs.policies.vlm_extractor import FIELD_CONSTRAINTS, VLMExtractor, build_prompt
from vlapro_envs.policies.extractors import ExtractionError, ExtractorFormatError, ProceduralStateExtractor, append_dedup, dedup_states, image_of
from vlapro_envs.policies.learned_extractor import LearnedExtractor
from vlapro_envs.policies.oracle_extractor import OracleExtractor
from vlapro_envs.experiments.demos import dataset_id, load_demos, record_demos

torch.set_num_threads(1)

TASKS = ("pick-place", "button-press", "drawer-open")  # actions pick/place, reach/press, reach/pull
N_TRAIN, N_TEST = 5, 3


def z(action="pick", shape="cuboid", orient="vertical", point="center", subtask=""):
    return ProceduralState(subtask, action, shape, orient, point)


def bag_of_words(texts, dim=64):
    """A user-style instruction embedder: hashed word counts (paraphrases share words)."""
    out = np.full((len(texts), dim), 1e-3)
    for i, text in enumerate(texts):
        for word in text.lower().replace(".", " ").replace(",", " ").split():
            out[i, zlib.crc32(word.encode()) % dim] += 1.0
    return out


BOW = FunctionEmbedder(bag_of_words, id="bow-64")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("extractor-demos")
    for task in TASKS:
        record_demos(task, n_episodes=N_TRAIN + N_TEST, root=root, progress=False)
    eps = {task: load_demos(task, root=root) for task in TASKS}
    train = [e for t in TASKS for e in eps[t][:N_TRAIN]]
    test = [e for t in TASKS for e in eps[t][N_TRAIN:]]
    return root, train, test


@pytest.fixture(scope="module")
def learned(demos):
    _, train, _ = demos
    return LearnedExtractor.fit(train, BOW, epochs=30, seed=0, progress=False)


# ------------------------------------------------------------------------------------ history
def test_history_dedup_removes_consecutive_repeats_only():
    h = []
    assert [append_dedup(h, s) for s in (z("pick"), z("pick", subtask="again"), z("place"), z("pick"))] == [
        True, False, True, True]
    assert [s.action for s in h] == ["pick", "place", "pick"]
    assert dedup_states([z("pick").to_dict(), z("pick"), z("push")]) == [z("pick"), z("push")]
    with pytest.raises(ProceduralStateError, match="history entry"):
        dedup_states(["pick"])


def test_image_of():
    frame = np.zeros((8, 8, 3), np.uint8)
    assert image_of({"state": np.zeros(39), "pixels": frame}) is frame
    assert image_of(frame) is frame
    assert image_of(np.zeros(39)) is None and image_of(np.zeros((8, 8, 3))) is None


# ------------------------------------------------------------------------------------ oracle
def test_oracle_reads_and_validates_the_ground_truth():
    ex = OracleExtractor()
    assert isinstance(ex, ProceduralStateExtractor)
    env = gym.make("VLAPro/pick-place-v0", max_episode_steps=5)
    obs, info = env.reset(seed=1)
    ex.reset(info["instruction"])
    assert ex(obs, info, []) == ProceduralState.from_dict(info["procedural_state"])
    env.close()
    with pytest.raises(ExtractionError, match=r"info\['procedural_state'\].*this info has \['stage'\]"):
        ex(None, {"stage": 0}, [])
    bad = dict(info["procedural_state"], action="fly")
    with pytest.raises(ProceduralStateError, match="action='fly' is not allowed"):
        ex(None, {"procedural_state": bad}, [])
    with pytest.raises(ProceduralStateError, match="unexpected keys"):
        ex(None, {"procedural_state": dict(info["procedural_state"], extra=1)}, [])


# ------------------------------------------------------------------------------------ VLM
def test_prompt_follows_appendix_a1():
    history = [z("pick", "upright_cylindrical", subtask="pick up the puck"), z("place")]
    p = build_prompt("Put the puck on the goal.", history)
    assert p.startswith("Role: Embodied AI subtask target-point predictor with vision-language input.")
    template = json.loads(p[p.index("{"):p.index("}") + 1])
    assert list(template) == list(FIELDS) and template["subtask"] == "sentence" and template["action"] == "word"
    for f in SCORED_FIELDS:
        assert f"- {f}: [{', '.join(SCHEMA[f])}]" in p and FIELD_CONSTRAINTS[f] in p
    for rule in ("1) Output JSON only. No markdown, no comments, no trailing commas.",
                 "2) Do not add/remove keys. Keep exactly the keys shown above.",
                 "3) Use ONLY one of the allowed enum values."):
        assert rule in p
    assert "Instruction: Put the puck on the goal." in p
    lines = p.splitlines()
    start = lines.index(next(line for line in lines if line.startswith("History (")))
    assert [ProceduralState.from_json(line.split(". ", 1)[1]) for line in lines[start + 1:]] == history
    assert build_prompt("x", []).endswith("History: none (this is the first subtask of the episode).")
    with pytest.raises(TypeError, match="instruction must be a string"):
        build_prompt(None, [])


ANSWER = z("press", "button", "horizontal", "front", subtask="press the button").to_json()


def test_vlm_extractor_calls_the_client_with_prompt_and_image():
    calls = []
    ex = VLMExtractor(lambda prompt, image: calls.append((prompt, image)) or ANSWER)
    with pytest.raises(RuntimeError, match="reset"):
        ex(np.zeros(39), {}, [])
    ex.reset("Press the button.")
    frame = np.ones((4, 4, 3), np.uint8)
    history = (z("reach", "button", "horizontal", "front"),)
    assert ex({"state": np.zeros(39), "pixels": frame}, {}, history) == ProceduralState.from_json(ANSWER)
    assert ex(np.zeros(39), {}, history).action == "press"
    assert calls[0][0] == build_prompt("Press the button.", history) == ex.build_prompt("Press the button.", history)
    assert calls[0][1] is frame and calls[1][1] is None and ex.calls == 2


def test_vlm_extractor_is_strict_lenient_on_request_and_retries():
    fenced = f"```json\n{ANSWER}\n```"
    ex = VLMExtractor(lambda p, i: fenced)
    ex.reset("x")
    with pytest.raises(ExtractionError, match="1 attempt.*not valid JSON.*lenient=True"):
        ex(None, {}, [])
    lenient = VLMExtractor(lambda p, i: fenced, lenient=True)
    lenient.reset("x")
    assert lenient(None, {}, []).action == "press"

    answers = iter(['{"action": "press"}', json.dumps(dict(json.loads(ANSWER), action="hover")), ANSWER])
    prompts = []
    ex = VLMExtractor(lambda p, i: prompts.append(p) or next(answers), retries=2)
    ex.reset("x")
    assert ex(None, {}, []).action == "press" and ex.calls == 3
    assert "Your previous answer was rejected: missing keys" in prompts[1]
    assert "action='hover' is not allowed" in prompts[2]

    ex = VLMExtractor(lambda p, i: "no", retries=1)
    ex.reset("x")
    with pytest.raises(ProceduralStateError, match="in 2 attempt"):
        ex(None, {}, [])
    with pytest.raises(ValueError, match="retries must be an int >= 0, got -1"):
        VLMExtractor(lambda p, i: "", retries=-1)
    with pytest.raises(TypeError, match="client must be callable"):
        VLMExtractor("http://localhost")


# ------------------------------------------------------------------------------------ learned
def test_learned_extractor_beats_chance_on_held_out_episodes(demos, learned):
    _, _, test = demos
    assert len(learned.losses) == 30 and learned.losses[-1] < 0.1 * learned.losses[0]
    for chunk_len in (1, 8):
        acc = learned.evaluate(test, chunk_len=chunk_len)
        assert acc["action"] > 0.9 and acc["all"] > 0.85, acc  # chance: 1/9 for action
        assert acc["entity_shape"] > 0.95 and acc["n"] >= N_TEST * len(TASKS)
    # every seen combination gets its training subtask back
    ex = learned
    ep = test[0]
    ex.reset(ep.instruction)
    first = ex(ep.observations[0], {}, [])
    assert first.subtask == ep.procedural_states[0]["subtask"]


def test_learned_extractor_save_load_round_trip(demos, learned, tmp_path):
    _, _, test = demos
    path = learned.save(tmp_path / "ext")
    assert sorted(p.name for p in path.iterdir()) == ["extractor.json", "model.safetensors"]
    back = LearnedExtractor.load(path, BOW)
    for (k, v), (k2, v2) in zip(learned.net.state_dict().items(), back.net.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    assert np.array_equal(back.obs_mean, learned.obs_mean) and np.array_equal(back.obs_std, learned.obs_std)
    assert back.subtasks == learned.subtasks and back.losses == learned.losses
    assert back.evaluate(test, chunk_len=4) == learned.evaluate(test, chunk_len=4)
    learned.save(path)  # overwrite in place (atomic)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]

    with pytest.raises(ExtractorFormatError, match="trained with embedder 'bow-64'.*'other'"):
        LearnedExtractor.load(path, FunctionEmbedder(bag_of_words, id="other"))
    with pytest.raises(ExtractorFormatError, match="missing"):
        LearnedExtractor.load(tmp_path / "nowhere", BOW)
    cfg = path / "extractor.json"
    meta = json.loads(cfg.read_text())
    cfg.write_text(json.dumps(dict(meta, schema_version="vlapro-metaworld/0")))
    with pytest.raises(ExtractorFormatError, match="schema 'vlapro-metaworld/0'"):
        LearnedExtractor.load(path, BOW)
    cfg.write_text(json.dumps(dict(meta, hidden=7)))
    with pytest.raises(ExtractorFormatError, match="do not fit"):
        LearnedExtractor.load(path, BOW)
    cfg.write_text("{not json")
    with pytest.raises(ExtractorFormatError, match="not readable JSON"):
        LearnedExtractor.load(path, BOW)


def test_learned_extractor_fit_is_seeded_and_reads_minari_episodes(demos):
    root, train, _ = demos
    a = LearnedExtractor.fit(train[:2], BOW, epochs=2, seed=3, hidden=16, progress=False)
    b = LearnedExtractor.fit(train[:2], BOW, epochs=2, seed=3, hidden=16, progress=False)
    assert a.losses == b.losses
    assert all(torch.equal(x, y) for x, y in zip(a.net.state_dict().values(), b.net.state_dict().values()))

    raw = load_minari_episodes(dataset_id("pick-place"), root=root)[:2]
    with pytest.raises(ValueError, match="task_states"):
        LearnedExtractor.fit(raw, BOW, epochs=1, seed=0, progress=False)
    d = {"pick-place": vlapro_envs.get_task("pick-place").procedural_states}
    c = LearnedExtractor.fit(raw, BOW, epochs=2, seed=3, hidden=16, task_states=d, progress=False)
    assert c.losses == a.losses  # the same two episodes, decoded from their stages

    for kwargs, message in ((dict(epochs=0, seed=0), "epochs must be an int >= 1, got 0"),
                            (dict(epochs=1, seed=0, lr=float("nan")), "lr must be a finite number > 0"),
                            (dict(epochs=1, seed=0, warmup_frac=1.0), r"warmup_frac must be in \[0, 1\)")):
        with pytest.raises(ValueError, match=message):
            LearnedExtractor.fit(train[:1], BOW, progress=False, **kwargs)
    with pytest.raises(ValueError, match="no episodes"):
        LearnedExtractor.fit([], BOW, epochs=1, seed=0, progress=False)
    with pytest.raises(TypeError, match="embedder must be callable"):
        LearnedExtractor.fit(train[:1], bag_of_words, epochs=1, seed=0, progress=False)


def test_learned_extractor_runs_under_the_memory_wrapper(learned):
    """Closed loop on a held-out seed: the learned query states mostly agree with the oracle's."""
    from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank
    from vlapro_envs.experts import make_expert
    from vlapro_envs.wrappers import ProceduralMemoryWrapper

    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    lora = {"0.lora_A.weight": torch.zeros(1, 3), "0.lora_B.weight": torch.zeros(2, 1)}
    for task in TASKS:
        bank.add(task, vlapro_envs.get_task(task).procedural_states, lora, lora_alpha=1)
    env = ProceduralMemoryWrapper(gym.make("VLAPro/pick-place-v0", max_episode_steps=120), bank, learned,
                                  k=1, chunk_len=5)
    expert = make_expert("pick-place")
    obs, info = env.reset(seed=100)
    agree = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while True:
            m = info["memory"]
            if m["retrieved_this_step"]:
                agree.append(m["query_state"]["action"] == info["procedural_state"]["action"])
            obs, _, term, trunc, info = env.step(expert(obs))
            if term or trunc or info["success"]:
                break
    env.close()
    assert len(agree) >= 5 and np.mean(agree) > 0.8, agree
