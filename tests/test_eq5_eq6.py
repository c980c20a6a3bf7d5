"""VLA-Pro eq. 5's weight rows (each summing to 1; the literal table as an ablation), eq. 6's temperature
(config, engine method, ablation row) and fig. 7b's similarity-vs-gain output (issue 38, item 5)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vlapro_envs.errors import ConfigError
from vlapro_envs.schema import SCHEMA, ProceduralState, eq5_weights

# Appendix A.2's table, typed out here from the paper as the independent reference (not the code's
# constants): the default row emphasises action consistency, w_a = 0.35 and w_o = w_e = w_p = 0.15;
# pick raises w_o, place w_p and push w_e to 0.35 (the other fields keep the default row's values).
A2_DEFAULT = {"action": 0.35, "entity_shape": 0.15, "ee_orientation": 0.15, "target_point": 0.15}
A2_EMPHASIS = {"pick": "entity_shape", "place": "target_point", "push": "ee_orientation"}
FIELDS4 = ("action", "entity_shape", "ee_orientation", "target_point")


def paper_row(action: str) -> tuple[float, ...]:
    row = dict(A2_DEFAULT)
    if action in A2_EMPHASIS:
        row[A2_EMPHASIS[action]] = 0.35
    return tuple(row[f] for f in FIELDS4)


def _tiny_lora() -> dict:
    """A one-layer LoRA state dict: banks here are scored, never fused."""
    import torch

    return {"0.lora_A.weight": torch.zeros(1, 2), "0.lora_B.weight": torch.zeros(2, 1)}


def z(action="press", shape="cuboid", orient="vertical", point="center") -> ProceduralState:
    return ProceduralState("", action, shape, orient, point)


# ------------------------------------------------------------------ eq. 5: the weight rows
def test_every_default_row_sums_to_one_and_is_the_paper_row_over_its_sum():
    from vlapro_envs.memory import RetrievalConfig

    cfg = RetrievalConfig()
    assert cfg.weight_rows == "normalized"
    for a in SCHEMA["action"]:
        want = paper_row(a)
        got = cfg.weights_for(a)
        assert math.isclose(math.fsum(got), 1.0, abs_tol=1e-12), a
        np.testing.assert_allclose(got, np.array(want) / sum(want), rtol=0, atol=1e-12)
    # the default row, by hand: 0.35 / 0.8 and 0.15 / 0.8
    assert cfg.weights_for("press") == pytest.approx((0.4375, 0.1875, 0.1875, 0.1875), abs=1e-12)
    # the emphasised rows sum to 1 as printed: normalising leaves them as they are
    for a in A2_EMPHASIS:
        assert cfg.weights_for(a) == pytest.approx(paper_row(a), abs=1e-12)


def test_the_literal_ablation_reproduces_the_paper_table():
    from vlapro_envs.memory import RetrievalConfig

    lit = RetrievalConfig(weight_rows="literal")
    for a in SCHEMA["action"]:
        assert lit.weights_for(a) == pytest.approx(paper_row(a), abs=1e-12), a
    assert math.isclose(sum(lit.weights_for("press")), 0.8)
    assert eq5_weights("press", "literal") == pytest.approx(paper_row("press"))


def test_the_rows_change_the_scale_never_the_ranking():
    """With exact-match fields, eq. 5 is the sum of the matching fields' weights: the default row's
    scores are the literal ones times 1/0.8; the top-k of any query is the same under both."""
    from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, RetrievalConfig

    tiny = _tiny_lora()
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    bank.add("a", [z("press", point="front")], tiny, lora_alpha=1)  # matches a, o, e
    bank.add("b", [z("pull", point="center")], tiny, lora_alpha=1)  # matches o, e, p
    q = z("press", point="center")
    norm = bank.retrieve(q, k=2)
    lit = bank.retrieve(q, k=2, config=RetrievalConfig(weight_rows="literal"))
    assert [m.task for m in norm] == [m.task for m in lit] == ["a", "b"]
    assert [m.score for m in lit] == pytest.approx([0.35 + 0.15 + 0.15, 0.15 * 3])
    assert [m.score for m in norm] == pytest.approx([0.65 / 0.8, 0.45 / 0.8])
    # eq. 6 is sharper on the normalised scale (the gap grows by 1/0.8)
    assert norm[0].weight == pytest.approx(1 / (1 + math.exp(-0.2 / 0.8)))
    assert lit[0].weight == pytest.approx(1 / (1 + math.exp(-0.2)))


def test_the_track_rule_scores_with_the_same_rows():
    from vlapro_envs.tracks import exact_similarity

    assert exact_similarity(z("press"), z("press")) == pytest.approx(1.0)  # the default row now sums to 1
    assert exact_similarity(z("place", point="back"), z("place", shape="upright_cylindrical", point="back")) == 0.85


@pytest.mark.parametrize("bad", ["sum1", "", None, True, 1])
def test_a_bad_weight_rule_is_a_typed_config_error_naming_the_allowed(bad):
    from vlapro_envs.memory import RetrievalConfig, RetrievalConfigError, RetrievalError

    with pytest.raises(ConfigError) as info:
        RetrievalConfig(weight_rows=bad)
    assert isinstance(info.value, RetrievalConfigError) and isinstance(info.value, RetrievalError)
    assert info.value.field == "RetrievalConfig.weight_rows"
    assert "must be one of 'normalized', 'literal'" in str(info.value)
    with pytest.raises(ConfigError, match="must be one of"):
        eq5_weights("pick", bad)


# ------------------------------------------------------------------ saved configs keep their rows
# A bank.json's retrieval_config as the build before this change wrote it (normalize_weights false).
OLD_SAVED = {"k": 2, "temperature": 1.0, "min_score": None, "default_weights": [0.35, 0.15, 0.15, 0.15],
             "action_weights": {"pick": [0.35, 0.35, 0.15, 0.15], "place": [0.35, 0.15, 0.15, 0.35],
                                "push": [0.35, 0.15, 0.35, 0.15]},
             "index_min_states": 4096, "normalize_weights": False, "ties": "fuse"}


def test_configs_saved_before_the_change_load_with_their_literal_rows():
    from vlapro_envs.memory import RetrievalConfig, RetrievalError

    old = RetrievalConfig.from_dict(OLD_SAVED)
    assert old.weight_rows == "literal" and old.weights_for("press") == pytest.approx(paper_row("press"))
    older = {k: v for k, v in OLD_SAVED.items() if k not in ("normalize_weights", "ties")}  # before either key
    assert RetrievalConfig.from_dict(older).weight_rows == "literal"
    assert RetrievalConfig.from_dict({**OLD_SAVED, "normalize_weights": True}).weight_rows == "normalized"
    with pytest.raises(RetrievalError, match="normalize_weights"):
        RetrievalConfig.from_dict({**OLD_SAVED, "normalize_weights": "no"})
    for cfg in (RetrievalConfig(), RetrievalConfig(weight_rows="literal"), old):
        d = json.loads(json.dumps(cfg.to_dict()))
        assert d["weight_rows"] == cfg.weight_rows and "normalize_weights" not in d
        assert RetrievalConfig.from_dict(d) == cfg


def test_a_saved_bank_keeps_the_weights_it_was_saved_with(tmp_path):
    from vlapro_envs.memory import BankFormatError, ExactMatchEmbedder, ProceduralMemoryBank, RetrievalConfig

    tiny = _tiny_lora()
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    bank.add("a", [z("press")], tiny, lora_alpha=1)
    bank.save(tmp_path / "new")
    assert ProceduralMemoryBank.load(tmp_path / "new").retrieve(z("press"), k=1)[0].score == pytest.approx(1.0)
    # the same bank as the previous build saved it: its retrieval_config has no weight_rows
    bank.save(tmp_path / "old")
    meta_path = tmp_path / "old" / "bank.json"
    meta = json.loads(meta_path.read_text())
    meta["retrieval_config"] = OLD_SAVED
    meta_path.write_text(json.dumps(meta))
    old = ProceduralMemoryBank.load(tmp_path / "old")
    assert old.config.weight_rows == "literal"
    assert old.retrieve(z("press"), k=1)[0].score == pytest.approx(0.8)  # the literal default row, as evaluated then
    old.save(tmp_path / "resaved")  # saved again, it still says literal
    assert ProceduralMemoryBank.load(tmp_path / "resaved").config == old.config
    meta["retrieval_config"] = {**OLD_SAVED, "weight_rows": "rows"}
    meta.pop("normalize_weights", None)
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(BankFormatError, match="weight_rows must be one of"):
        ProceduralMemoryBank.load(tmp_path / "old")
    assert RetrievalConfig.from_dict(json.loads((tmp_path / "new" / "bank.json").read_text())["retrieval_config"]
                                     ).weight_rows == "normalized"


# ------------------------------------------------------------------ eq. 6: the temperature
def _softmax_by_hand(scores, t):
    e = [math.exp(s / t) for s in scores]
    return [x / sum(e) for x in e]


@pytest.mark.parametrize("t", [1.0, 0.1, 0.05, 0.01])
def test_temperature_weights_are_the_hand_computed_softmax(t):
    from vlapro_envs.memory.retrieval import fusion_weights

    scores = [0.951, 0.916, 0.904]
    np.testing.assert_allclose(fusion_weights(np.array(scores), t), _softmax_by_hand(scores, t), rtol=1e-12)


def test_temperature_reaches_retrieval_and_sharpens():
    from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, RetrievalConfig

    tiny = _tiny_lora()
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    bank.add("a", [z("pick")], tiny, lora_alpha=1)  # the pick row, every field matches: 1.0
    bank.add("b", [z("pick", point="front")], tiny, lora_alpha=1)  # a, o, e: 0.85
    bank.add("c", [z("pick", shape="handle")], tiny, lora_alpha=1)  # a, e, p: 0.65
    q = z("pick")
    for t in (1.0, 0.05):
        got = bank.retrieve(q, k=3, config=RetrievalConfig(k=3, temperature=t))
        assert [m.weight for m in got] == pytest.approx(_softmax_by_hand([m.score for m in got], t), rel=1e-12)
    plain = bank.retrieve(q, k=3, config=RetrievalConfig(k=3))
    sharp = bank.retrieve(q, k=3, config=RetrievalConfig(k=3, temperature=0.05))
    assert [m.task for m in plain] == [m.task for m in sharp]  # the temperature never changes what is retrieved
    assert sharp[-1].weight < plain[-1].weight


@pytest.mark.parametrize("bad", [0, 0.0, -0.1, float("nan"), float("inf"), "0.1", True])
def test_a_temperature_at_or_below_zero_is_refused_with_a_typed_error(bad):
    from vlapro_envs.memory import RetrievalConfig, RetrievalConfigError
    from vlapro_envs.memory.retrieval import fusion_weights

    with pytest.raises(RetrievalConfigError, match="temperature must be a finite number > 0"):
        RetrievalConfig(temperature=bad)
    with pytest.raises(ConfigError, match="temperature must be a finite number > 0"):
        fusion_weights(np.array([0.5, 0.4]), bad)


def test_the_temperature_method_and_its_ablation_row():
    from vlapro_envs.experiments.engine import Method
    from vlapro_envs.experiments.eval_config import (
        ABLATION_TEMPERATURE,
        QUICK_METHODS,
        EvalConfig,
        EvalError,
        table1_methods,
    )

    m = Method("vlapro", extractor="oracle", k=2, params=(("temperature", ABLATION_TEMPERATURE),))
    assert m.name == "vlapro[oracle,k=2,temperature=0.05]" and m.param("temperature") == 0.05
    assert Method.from_dict(json.loads(json.dumps(m.to_dict()))) == m
    assert table1_methods(("temperature",), extractors=("oracle", "zero_shot")) == (
        m, Method("vlapro", extractor="zero_shot", k=2, params=(("temperature", 0.05),)))
    assert m in EvalConfig().methods and m not in QUICK_METHODS  # the full table's ablation row, not the quick one's
    with pytest.raises(EvalError, match="k must be >= 2 for the temperature row"):
        table1_methods(("temperature",), k=1)
    for bad in (0, -1.0, float("nan"), "hot"):
        with pytest.raises(ConfigError, match=r"Method.params\['temperature'\] must be a finite number > 0"):
            Method("vlapro", extractor="oracle", k=2, params=(("temperature", bad),))
    with pytest.raises(ConfigError, match="applies to kind 'vlapro' only"):
        Method("source_lora", params=(("temperature", 0.1),))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from pipeline_support import tiny_pipeline

    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.experiments.pipeline import build
    from vlapro_envs.memory.embedders import ExactMatchEmbedder

    root = tmp_path_factory.mktemp("eq6")
    build(root, train_seeds=[0], config=tiny_pipeline(), embedder=ExactMatchEmbedder(),
          instruction_embedder=resolve_embedder("hash"), progress=False)
    return str(root / "seed_0")


def test_the_temperature_row_runs_on_the_engine_and_fuses_at_its_temperature(run_dir):
    from vlapro_envs.experiments.engine import Job, Method, run_job

    opts = (("embedder", "hash"),)
    logs = {}
    for t in (None, 0.05):
        params = () if t is None else (("temperature", t),)
        recs = run_job(Job(Method("vlapro", extractor="oracle", k=2, params=params), "push-wall", (3, 4), 0, run_dir,
                           max_steps=24, options=opts))
        logs[t] = [r.extra["queries"] for r in recs]
    for t, per_episode in logs.items():
        for q in (q for qs in per_episode for q in qs):
            assert len(q) == 7 and len(q[6]) == len(q[1]) == 2  # the retrieved tasks' eq. 4 scores are logged
            assert q[2] == pytest.approx(_softmax_by_hand(q[6], 1.0 if t is None else t), abs=1e-5)
    # the first boundary of each episode (the same reset, so the same query): the same memories, sharper weights
    first = [(p[0], s[0]) for p, s in zip(logs[None], logs[0.05])]
    assert all(p[:2] == s[:2] and p[6] == s[6] for p, s in first)
    assert all(p[6][0] > p[6][1] and s[2][0] > p[2][0] > 0.5 for p, s in first)


# ------------------------------------------------------------------ fig. 7b
def _records():
    from vlapro_envs.experiments.engine import EpisodeRecord

    recs = []
    succ = {"base": {"t1": [0, 0], "t2": [1, 0], "t3": [1, 1]},
            "vlapro[oracle,k=2]": {"t1": [1, 1], "t2": [1, 0], "t3": [0, 1]}}
    # per task, two boundaries a episode: (tasks, weights, scores)
    logs = {"t1": [(["a", "b"], [0.6, 0.4], [0.95, 0.90]), (["a"], [1.0], [0.99])],
            "t2": [(["b", "c"], [0.5, 0.5], [0.90, 0.90]), (["c", "a"], [0.7, 0.3], [0.92, 0.80])],
            "t3": [(["c", "b"], [0.5, 0.5], [0.80, 0.80]), (["a", "b"], [0.5, 0.5], [0.60, 0.60])]}
    for m, per in succ.items():
        for t, flags in per.items():
            for seed, ok in enumerate(flags):
                extra = {}
                if m != "base":
                    qs = [[["pick", "cuboid", "vertical", "center"], tasks, w, 1, False, None, s] for tasks, w, s in logs[t]]
                    qs.append([["pick", "cuboid", "vertical", "center"], ["a", "b"], [0.5, 0.5], 1, True, None, [0.1, 0.1]])  # gated
                    qs.append([["pick", "cuboid", "vertical", "center"], ["a"], [1.0], 1, False, None])  # an old 6-entry log
                    extra = {"queries": qs}
                recs.append(EpisodeRecord(m, t, 0, seed, bool(ok), 10, 0.0, None, extra))
    return recs


def test_fig_7b_numbers_and_png_from_a_small_synthetic_result(tmp_path):
    from vlapro_envs.experiments.evaluation import format_markdown, similarity_gain, similarity_gain_markdown
    from vlapro_envs.experiments.report import summarize_records, write_report

    methods, tasks = ["base", "vlapro[oracle,k=2]"], ["t1", "t2", "t3"]
    records = _records()
    s = summarize_records(records, methods, tasks, baseline="base", reps=50)
    sg = similarity_gain(records, s)
    # by hand: eq. 6-weighted score per boundary, mean over the 2 episodes x 2 boundaries (gated and old logs out)
    want_sim = {"t1": (0.6 * 0.95 + 0.4 * 0.90 + 0.99) / 2, "t2": (0.90 + 0.7 * 0.92 + 0.3 * 0.80) / 2,
                "t3": (0.80 + 0.60) / 2}
    want_gain = {"t1": 1.0 - 0.0, "t2": 0.5 - 0.5, "t3": 0.5 - 1.0}
    assert [p["task"] for p in sg["points"]] == tasks
    for p in sg["points"]:
        assert p["method"] == "vlapro[oracle,k=2]" and p["boundaries"] == 4
        assert p["similarity"] == pytest.approx(want_sim[p["task"]]) and p["gain"] == pytest.approx(want_gain[p["task"]])
    r = np.corrcoef([want_sim[t] for t in tasks], [want_gain[t] for t in tasks])[0, 1]
    assert sg["rows"]["vlapro[oracle,k=2]"] == {"tasks": 3, "pearson_r": pytest.approx(r)}
    s["similarity_gain"] = sg
    md = similarity_gain_markdown(sg)
    assert "| vlapro[oracle,k=2] | t1 | 0.960 | 4 | +1.00 |" in md and f"| vlapro[oracle,k=2] | 3 | {r:+.2f} |" in md
    written = write_report(s, tmp_path, "tab", markdown=md, plots=True)
    assert "tab_similarity_gain.png" in written
    png = (tmp_path / "tab_similarity_gain.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    saved = json.loads((tmp_path / "tab.json").read_text())["summary"]["similarity_gain"]
    assert saved["points"][0]["similarity"] == pytest.approx(want_sim["t1"])
    assert (tmp_path / "tab.md").read_text().count("| vlapro[oracle,k=2] | t") == 3
    # the table-1 Markdown carries the section when the summary has it, and only then
    result = {"summary": s, "config": {"trials": 2, "eval_seeds": [0, 1], "tasks": tasks, "max_steps": 10},
              "training_seeds": [0]}
    assert "Similarity vs. gain (VLA-Pro fig. 7b)" in format_markdown(result)
    del s["similarity_gain"]
    assert "fig. 7b" not in format_markdown(result)
    assert "tab_similarity_gain.png" not in write_report(s, tmp_path / "no", "tab", markdown="", plots=True)


def test_fig_7b_needs_a_base_and_logged_scores():
    from vlapro_envs.experiments.evaluation import similarity_gain
    from vlapro_envs.experiments.report import summarize_records

    records = _records()
    s = summarize_records(records, ["vlapro[oracle,k=2]"], ["t1", "t2", "t3"], baseline=None, reps=50)
    assert similarity_gain(records, s) == {"points": [], "rows": {}}
    for r in records:
        for q in r.extra.get("queries", []):
            del q[6:]
    s = summarize_records(records, ["base", "vlapro[oracle,k=2]"], ["t1", "t2", "t3"], baseline="base", reps=50)
    assert similarity_gain(records, s)["points"] == []


def test_a_table_of_the_base_alone_is_written_without_a_gain_figure(tmp_path):
    """`vlapro eval --methods base` (a table of one row): every file but the gain heatmap, which has no row to draw."""
    from vlapro_envs.experiments.report import summarize_records, write_report

    s = summarize_records(_records(), ["base"], ["t1", "t2", "t3"], baseline="base", reps=50)
    written = write_report(s, tmp_path, "tab", plots=True)
    assert written == ["tab.json", "tab.md", "tab_aggregate.png", "tab_profiles.png"]
    assert all((tmp_path / f).stat().st_size > 0 for f in written)
