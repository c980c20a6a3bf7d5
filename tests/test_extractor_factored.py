"""The factored learned extractor: one network per field on its own view; it composes, saves and loads."""

import zlib

import numpy as np
import pytest
import torch

from vlapro_envs.experiments.demos import load_demos, record_demos
from vlapro_envs.memory import FunctionEmbedder
from vlapro_envs.policies.learned_extractor import DEFAULT_VIEWS, LearnedExtractor
from vlapro_envs.policies.extractors import ExtractorArgumentError

torch.set_num_threads(1)


def _bow(texts, dim=256):
    out = np.full((len(texts), dim), 1e-3)
    for i, text in enumerate(texts):
        for word in text.lower().replace(".", " ").replace(",", " ").split():
            out[i, zlib.crc32(word.encode()) % dim] += 1.0
    return out


BOW = FunctionEmbedder(_bow, id="bow-256")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("factored-demos")
    for task in ("push", "block-place"):
        record_demos(task, n_episodes=3, root=root, progress=False)
    return [e for t in ("push", "block-place") for e in load_demos(t, root=root)]


def test_each_field_reads_only_its_view(demos):
    ex = LearnedExtractor.fit(demos, BOW, epochs=3, seed=0, hidden=16, progress=False)
    assert ex.config["architecture"] == "factored" and ex.config["views"]["entity_shape"] == ["instruction"]
    obs_dim, emb_dim = ex.config["obs_dim"], ex.config["embedding_dim"]
    cols = ex.net.cols_entity_shape.tolist()
    assert cols == list(range(obs_dim, obs_dim + emb_dim))  # the instruction's embedding only
    # changing the state observation cannot move the entity prediction, only the instruction can
    x = torch.zeros(2, int(ex.net.cols_action.max()) + 1)
    x[1, :obs_dim] = 5.0
    out = ex.net(x)
    assert torch.equal(out["entity_shape"][0], out["entity_shape"][1])
    assert not torch.equal(out["action"][0], out["action"][1])


def test_factored_fits_seen_tasks_and_round_trips(demos, tmp_path):
    ex = LearnedExtractor.fit(demos, BOW, epochs=25, seed=1, progress=False)
    acc = ex.evaluate(demos, chunk_len=4)
    assert acc["all"] > 0.85, acc
    back = LearnedExtractor.load(ex.save(tmp_path / "ext"), BOW)
    assert back.config["architecture"] == "factored"
    ep = demos[0]
    for e in (ex, back):
        e.reset(ep.instruction)
    assert ex(ep.observations[5], {}, []) == back(ep.observations[5], {}, [])
    by = ex.evaluate_by_task(demos, chunk_len=4)
    assert set(by) == {"push", "block-place", "mean"} and by["mean"]["n"] == acc["n"]


def test_shared_architecture_and_bad_arguments(demos, tmp_path):
    ex = LearnedExtractor.fit(demos[:2], BOW, epochs=2, seed=0, hidden=8, architecture="shared", progress=False)
    assert LearnedExtractor.load(ex.save(tmp_path / "s"), BOW).config["architecture"] == "shared"
    with pytest.raises(ExtractorArgumentError, match="architecture must be one of"):
        LearnedExtractor.fit(demos[:1], BOW, epochs=1, seed=0, architecture="joint", progress=False)
    with pytest.raises(ExtractorArgumentError, match=r"views\['action'\] must be a non-empty list"):
        LearnedExtractor.fit(demos[:1], BOW, epochs=1, seed=0, views={**DEFAULT_VIEWS, "action": ("pixels",)}, progress=False)
