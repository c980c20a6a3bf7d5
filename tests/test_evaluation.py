"""`vlapro eval` (vlapro_envs.experiments.evaluation): table 1 from a tiny run on the engine, rliable stats, MRR."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from vlapro_envs.errors import ConfigError

from vlapro_envs.experiments.engine import EpisodeRecord, Method
from vlapro_envs.experiments.evaluation import (
    EvalConfig,
    EvalError,
    format_markdown,
    run_eval,
    table1_methods,
)
from vlapro_envs.experiments.stats import (aggregate, bootstrap_ci, mean_reciprocal_rank, probability_of_improvement,
                                           reciprocal_rank)
from vlapro_envs.memory.embedders import ExactMatchEmbedder

from pipeline_support import tiny_pipeline as _tiny

TASKS = ("reach-wall", "push-wall")
METHODS = table1_methods(ks=(1, 2))


def _config(**kw) -> EvalConfig:
    base = dict(tasks=TASKS, methods=METHODS, trials=3, max_steps=24, learned_epochs=2, bootstrap=200, gate_trials=2)
    return EvalConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    res = run_eval(root, _config(train_seeds=(0,), build_config=_tiny(), embedder=ExactMatchEmbedder(),
                                 instruction_embedder="hash", workers=1, progress=False, command="test"))
    return root, res


def test_table_and_json_structure(result):
    root, res = result
    s = res["summary"]
    names = [m.name for m in METHODS]
    assert s["methods"] == names and s["baseline"] == "base"
    for m in names:
        a = s["aggregates"][m]
        assert a["tasks"] == 2 and a["runs"] == 1
        # one training seed: rliable's stratified bootstrap resamples runs, so the interval is the point itself
        # (the multi-run intervals are checked in test_aggregate_cis_over_training_seeds_are_rliables)
        assert a["mean_ci95"] == [a["mean"], a["mean"]] and a["iqm_ci95"] == [a["iqm"], a["iqm"]]
        assert a["mean"] == pytest.approx(np.mean(s["scores"][m]))
        for t in TASKS:
            c = s["cells"][m][t]
            assert c["trials"] == 3 and 0 <= c["successes"] <= 3
            assert [p["eval_seeds"] for p in c["per_seed"]] == [[1000, 1001, 1002]]
            assert [p["train_seed"] for p in c["per_seed"]] == ([None] if m == "source_expert" else [0])
        if m != "base":
            assert 0 <= a["p_improve"] <= 1
    assert set(s["retrieval"]) == {m for m in names if m.startswith("vlapro[")}
    for m, v in s["retrieval"].items():
        for t in TASKS:
            c = v["tasks"][t]
            assert 0 < c["mrr"] <= 1 and c["boundaries"] == 3 * 3  # 3 episodes x 3 chunks of 8 in 24 steps
    # the oracle reads the unseen task's true state: push-wall's push stages retrieve push's memory
    assert s["retrieval"]["vlapro[oracle,k=1]"]["tasks"]["push-wall"]["mrr"] > 0.5
    for t in TASKS:  # the learned extractor scored on the unseen tasks' own expert demos
        assert 0 <= s["extraction"][t]["all"] <= 1 and s["extraction"][t]["n"] > 0
    saved = json.loads((root / "eval" / "vlapro_table1.json").read_text())
    assert saved["summary"]["cells"]["base"]["reach-wall"]["successes"] == s["cells"]["base"]["reach-wall"]["successes"]
    assert len(saved["records"]) == 3 * 2 * len(METHODS)
    assert not any("queries" in r["extra"] for r in saved["records"])  # outcomes on disk; the logs in the checkpoints
    assert any("queries" in r["extra"] for r in res["records"])
    vr = s["vs_reconditioned"]  # fusion against re-conditioning, paired over (seed, task)
    assert set(vr) == {m.name for m in METHODS if m.kind == "vlapro"}
    for m, v in vr.items():
        mean_diff = np.mean(np.asarray(s["scores"][m]) - np.asarray(s["scores"]["reconditioned"]))
        assert v["diff_vs_base"] == pytest.approx(mean_diff) and v["diff_ci95"][0] <= mean_diff <= v["diff_ci95"][1]
    md = (root / "eval" / "vlapro_table1.md").read_text()
    assert "| vlapro[oracle,k=2] |" in md and "IQM" in md and "P(> base)" in md
    for name in ("aggregate", "gain", "profiles"):
        assert (root / "eval" / f"vlapro_table1_{name}.png").stat().st_size > 1000
    assert format_markdown(res).count("\n| ") >= 2 * len(METHODS)
    assert res["built_seeds"] == [0]
    assert "/tmp/" not in (root / "eval" / "vlapro_table1.md").read_text()


def test_gated_and_dropout_rows_read_their_own_gate_and_build(result):
    """Gates are fitted on the seen tasks (own memory left out) before the unseen rows; the dropout row has its build."""
    from vlapro_envs.experiments.engine import gate_path
    from vlapro_envs.policies.gate import RetrievalGate

    root, res = result
    names = [m.name for m in METHODS]
    assert "vlapro[oracle,k=2,gate=loto-oracle-k2]" in names and "vlapro[learned,k=2,gate=loto-learned-k2]" in names
    assert "vlapro[oracle,k=2,build=dropout]" in names
    for g in ("loto-oracle-k2", "loto-learned-k2"):
        gate = RetrievalGate.load(gate_path(root / "seed_0", g))
        assert gate.fitted_on == ("push", "reach")  # the seen tasks with a memory, never an unseen one
        assert gate.report["fit"]["method"] == "chunk-credit/1" and gate.report["fit"]["loto_base"]  # vlapro_envs.experiments.gate_fit
        assert res["gates"][g]["gates"]["0"] == gate.to_dict() and res["gates"][g]["seeds"] == [2000, 2001]
    # gated boundaries follow the frozen gate
    gate = RetrievalGate.load(gate_path(root / "seed_0", "loto-oracle-k2"))
    from vlapro_envs.policies.gate import GateFeatures

    qs = [q for r in res["records"] if r["method"] == "vlapro[oracle,k=2,gate=loto-oracle-k2]" for q in r["extra"]["queries"]]
    assert qs and all(q[4] == (not gate.opens(GateFeatures(**q[5]))) for q in qs)
    abl = json.loads((root / "dropout" / "summary.json").read_text())
    assert abl["config"]["base_lora"]["train"]["instruction_dropout"] == 0.3
    assert abl["config"]["task_lora"]["train"]["instruction_dropout"] == 0.5
    assert not (root / "dropout" / "datasets").exists()  # the same demonstrations, not a second recording
    assert "Retrieval gates, fitted on seen tasks only" in format_markdown(res)


def test_rerun_resumes_from_checkpoints_with_the_same_numbers(result):
    root, res = result
    again = run_eval(root, _config(train_seeds=(0,), instruction_embedder="hash", workers=1, progress=False))
    assert again["engine"]["resumed"] == again["engine"]["jobs"] and again["engine"]["run"] == 0
    assert again["summary"] == res["summary"] and again["records"] == res["records"]


def test_a_table_run_in_parts_by_task_merges_into_the_whole_tables_numbers(result, tmp_path):
    """`vlapro merge`: table 1 run task by task (each part resuming the whole run's checkpoints) merges
    into what the whole command wrote: aggregates, cells, scores, profiles, retrieval, fig. 7b, the rows
    against re-conditioning, the extractor's accuracy. Parts that are not one table split by task are refused."""
    from vlapro_envs.experiments.cli import main
    from vlapro_envs.experiments.merge import MergeError, merge_results, merge_tables

    root, res = result
    whole = json.loads((root / "eval" / "vlapro_table1.json").read_text())
    paths = []
    for t in TASKS:
        out = tmp_path / t
        run_eval(root, _config(tasks=(t,), train_seeds=(0,), instruction_embedder="hash", workers=1, progress=False,
                               out=out, command=f"vlapro eval --tasks {t} --out {out}"
                               + (" --workers 2 --no-progress" if t == TASKS[1] else "")))  # how a part ran: not compared
        paths.append(out / "vlapro_table1.json")
    merged = merge_tables(paths, out=tmp_path / "merged", command="vlapro merge ...")
    on_disk = json.loads((tmp_path / "merged" / "vlapro_table1.json").read_text())
    assert set(on_disk["summary"]) == set(whole["summary"])
    for key, value in whole["summary"].items():  # every number of the whole run's summary, bit for bit
        assert on_disk["summary"][key] == value, key
    assert {n: g["gates"] for n, g in merged["gates"].items()} == {n: g["gates"] for n, g in whole["gates"].items()}
    assert on_disk["records"] == whole["records"]
    assert on_disk["config"] == whole["config"] and len(on_disk["merged_from"]) == 2
    assert "Merged by task from 2 parts" in (tmp_path / "merged" / "vlapro_table1.md").read_text()
    back = merge_results([json.loads(p.read_text()) for p in reversed(paths)])  # the order given is the table's
    assert back["summary"]["tasks"] == list(reversed(TASKS))
    assert all(back["summary"]["cells"][m][t] == whole["summary"]["cells"][m][t] for m in whole["summary"]["methods"]
               for t in TASKS)
    assert main(["merge", *map(str, paths), "--out", str(tmp_path / "cli"), "--no-plots"]) == 0
    assert json.loads((tmp_path / "cli" / "vlapro_table1.json").read_text())["summary"] == on_disk["summary"]
    parts = [json.loads(p.read_text()) for p in paths]
    with pytest.raises(MergeError, match="disjoint"):
        merge_results([parts[0], parts[0]])
    other = {**parts[1], "config": {**parts[1]["config"], "trials": 5}}
    with pytest.raises(MergeError, match="every setting but their tasks"):
        merge_results([parts[0], other])
    with pytest.raises(MergeError, match="but for --tasks, --out and how they ran"):
        merge_results([parts[0], {**parts[1], "command": parts[1]["command"] + " --trials 5"}])
    with pytest.raises(MergeError, match="table-1 JSON"):
        merge_results([parts[0], {"description": "something else", "records": []}])
    assert main(["merge", str(paths[0]), str(tmp_path / "missing.json"), "--out", str(tmp_path / "x")]) == 2


def test_a_fresh_run_on_two_workers_fits_the_learned_extractor_beside_the_build_to_the_same_bytes(result, tmp_path):
    """workers=2: the demos and task LoRAs on forked workers, the learned extractor fitted in a forked
    process while the backbone and base LoRA train (extractor_fit.fit_beside): the same files as the
    fixture's run on one worker."""
    root, _ = result
    learned = [m for m in METHODS if m.name == "vlapro[learned,k=1]"]
    res = run_eval(tmp_path, _config(tasks=TASKS[:1], methods=[METHODS[0], *learned], train_seeds=(0,), build_config=_tiny(),
                                     embedder=ExactMatchEmbedder(), instruction_embedder="hash", workers=2, progress=False))
    assert res["learned_extractor"]["0"]["reused"] is False
    for f in ("model.safetensors", "extractor.json"):
        assert (tmp_path / "seed_0" / "learned_extractor" / f).read_bytes() == (root / "seed_0" / "learned_extractor" / f).read_bytes()
    assert (tmp_path / "seed_0" / "bank" / "bank.json").read_bytes() == (root / "seed_0" / "bank" / "bank.json").read_bytes()


def _records(successes):
    """Episode records from ``{(method, train_seed, task): [flags]}``, eval seeds 1000, 1001, ..."""
    return [EpisodeRecord(m, t, s, 1000 + i, bool(f), 8, 0.0, None, {})
            for (m, s, t), flags in successes.items() for i, f in enumerate(flags)]


def test_aggregate_cis_over_training_seeds_are_rliables():
    """Three training seeds with different success rates: the summary's CIs are rliable's stratified bootstrap of
    the (runs, tasks) matrix computed here by hand, and they strictly contain the point."""
    import rliable.library as rly
    import rliable.metrics as metrics

    from vlapro_envs.experiments.report import summarize_records

    rng = np.random.default_rng(3)
    rates = {"base": (0.2, 0.5, 0.3), "vlapro[oracle,k=2]": (0.5, 0.9, 0.6)}
    flags = {(m, s, t): list(rng.random(10) < rates[m][s] + 0.1 * ti)
             for m in rates for s in (0, 1, 2) for ti, t in enumerate(TASKS)}
    summary = summarize_records(_records(flags), list(rates), list(TASKS), baseline="base", reps=500)
    scores = {m: np.array([[np.mean(flags[m, s, t]) for t in TASKS] for s in (0, 1, 2)]) for m in rates}  # (runs, tasks)
    np.random.seed(0)  # rliable draws from numpy's global generator too; aggregate seeds both with 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        _, cis = rly.get_interval_estimates(scores, lambda x: np.array([metrics.aggregate_mean(x), metrics.aggregate_iqm(x)]),
                                            reps=500, random_state=np.random.RandomState(0))
    for m in rates:
        assert len({tuple(r) for r in scores[m]}) == 3  # the runs differ: the interval cannot collapse
        assert summary["scores"][m] == scores[m].tolist()
        a = summary["aggregates"][m]
        assert a["runs"] == 3 and a["mean"] == pytest.approx(scores[m].mean())
        assert a["mean_ci95"] == pytest.approx(cis[m][:, 0].tolist()) and a["iqm_ci95"] == pytest.approx(cis[m][:, 1].tolist())
        assert a["mean_ci95"][0] < a["mean"] < a["mean_ci95"][1]
        assert a["iqm_ci95"][0] < a["iqm"] < a["iqm_ci95"][1]
        for t in TASKS:  # per task: two-level bootstrap over training seeds, then episodes
            c = summary["cells"][m][t]
            assert c["successes"] == sum(sum(flags[m, s, t]) for s in (0, 1, 2)) and c["trials"] == 30
            assert c["ci95"][0] < c["mean"] < c["ci95"][1]


def test_aggregates_follow_rliable():
    rng = np.random.default_rng(0)
    scores = {"base": rng.uniform(0, 0.4, (3, 5)), "better": rng.uniform(0.6, 1.0, (3, 5))}
    a = aggregate(scores, reps=300)
    assert a["better"]["mean"] == pytest.approx(scores["better"].mean())
    assert a["better"]["p_improve"] == pytest.approx(1.0) and a["better"]["diff_vs_base"] > 0.3
    assert a["base"]["iqm_ci95"][0] <= a["base"]["iqm"] <= a["base"]["iqm_ci95"][1]
    assert aggregate(scores, reps=300) == a  # a fixed generator: the same numbers every time
    lo, hi = a["better"]["diff_ci95"]
    assert 0.3 < lo <= a["better"]["diff_vs_base"] <= hi
    # a method equal to the base plus noise of either sign: its difference CI straddles zero
    noisy = {"base": scores["base"], "same": np.clip(scores["base"] + rng.normal(0, 0.05, (3, 5)), 0, 1)}
    lo, hi = aggregate(noisy, reps=300)["same"]["diff_ci95"]
    assert lo < 0 < hi


def test_probability_of_improvement_is_rliables_and_so_are_the_aggregates_built_on_it():
    """The vectorised statistic equals rliable's per-task Mann-Whitney loop, on success-rate matrices with ties,
    identical columns and unequal run counts, and inside the bootstrap (the aggregate's interval)."""
    import rliable.library as rly
    import rliable.metrics as metrics

    from vlapro_envs.experiments.stats import _global_seed

    rng = np.random.default_rng(4)
    for runs_x, runs_y, tasks in ((1, 1, 10), (3, 3, 10), (5, 2, 4), (3, 1, 6)):
        for _ in range(20):
            x = rng.integers(0, 11, (runs_x, tasks)) / 10  # 10-episode success rates: many ties
            y = rng.integers(0, 11, (runs_y, tasks)) / 10
            y[:, 0] = x[0, 0] if runs_x == 1 else y[:, 0]
            if runs_x == runs_y:
                y[:, 1] = x[:, 1]  # an identical column
            assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y), abs=1e-12)
    x, y = rng.integers(0, 11, (3, 10)) / 10, rng.integers(0, 11, (3, 10)) / 10
    with _global_seed(1):  # arch's bootstrap also draws from numpy's global generator
        ours = rly.get_interval_estimates({"m": (x, y)}, probability_of_improvement, reps=200,
                                          random_state=np.random.RandomState(1))
    with _global_seed(1):
        theirs = rly.get_interval_estimates({"m": (x, y)}, metrics.probability_of_improvement, reps=200,
                                            random_state=np.random.RandomState(1))
    assert np.ptp(np.ravel(ours[1]["m"])) > 0  # an interval, not a point
    np.testing.assert_allclose(np.ravel(ours[1]["m"]), np.ravel(theirs[1]["m"]), atol=1e-12)
    with pytest.raises(ConfigError, match="same tasks"):
        probability_of_improvement(np.zeros((2, 3)), np.zeros((2, 4)))


def test_bootstrap_ci():
    m, lo, hi = bootstrap_ci(np.ones((3, 2, 10)))
    assert (m, lo, hi) == (1.0, 1.0, 1.0)
    x = np.zeros((2, 1, 40))
    x[0, 0, :20] = 1
    x[1, 0, :30] = 1
    m, lo, hi = bootstrap_ci(x, draws=4000)
    assert m == pytest.approx(50 / 80)
    assert lo < m < hi and 0.3 < lo and hi < 0.85
    _, lo1, hi1 = bootstrap_ci(x.reshape(1, 1, 80), draws=4000)
    assert hi - lo > hi1 - lo1  # seed resampling widens the interval
    assert bootstrap_ci(x, seed=3) == bootstrap_ci(x, seed=3)
    with pytest.raises(ValueError, match="shape"):
        bootstrap_ci(np.zeros((2, 0, 3)))


def test_mrr_on_a_known_ranking():
    assert reciprocal_rank(["a", "b", "c"], "a") == 1.0
    assert reciprocal_rank(["a", "b", "c"], "c") == pytest.approx(1 / 3)
    assert reciprocal_rank(["a", "b"], "z") == 0.0
    assert mean_reciprocal_rank([["a", "b"], ["b", "a"], ["c", "b", "a"]], "a") == pytest.approx((1 + 0.5 + 1 / 3) / 3)
    assert np.isnan(mean_reciprocal_rank([], "a"))


def test_bad_config_is_rejected():
    with pytest.raises(EvalError, match="methods"):
        EvalConfig(methods=("base", "vlapro_oracle_k9"))
    with pytest.raises(EvalError, match="must be among"):
        table1_methods(("base", "nope"))
    with pytest.raises(EvalError, match="seen task"):
        EvalConfig(tasks=("push",))
    with pytest.raises(EvalError, match="trials"):
        EvalConfig(trials=0)
    with pytest.raises(EvalError, match="repeat"):
        EvalConfig(methods=(Method("base"), Method("base")))
    with pytest.raises(EvalError, match="track"):
        EvalConfig(track="nope")
    with pytest.raises(EvalError, match="not an unseen task of track 'paper'"):
        EvalConfig(track="paper", tasks=("door-close",))


def test_tracks_give_their_own_sources():
    from vlapro_envs.experiments.evaluation import table1_jobs
    from vlapro_envs.tracks import get_track

    cfg = EvalConfig(track="paper", tasks=("pick-place-wall", "window-close"), methods=table1_methods(ks=(2,)), trials=2)
    track = get_track("paper")
    assert cfg.sources == {t: track.source_of(t) for t in cfg.tasks}
    jobs = table1_jobs(cfg, [(0, "run")], ablation_runs=[(0, "dropout-run")])
    assert {j.option("source") for j in jobs if j.task == "pick-place-wall"} == {track.source_of("pick-place-wall")}
    assert len(jobs) == 2 * (len(cfg.methods) - 1) + 2  # source_expert once per task
    assert {j.run.rsplit("/", 1)[-1] for j in jobs if j.method.param("build") == "dropout"} == {"dropout-run"}
    with pytest.raises(EvalError, match="ablation_runs"):
        table1_jobs(cfg, [(0, "run")])


def test_zero_shot_checkpoints_are_tied_to_the_extractors_code(tmp_path, monkeypatch):
    """A zero-shot row trains nothing, so its job carries a digest of the extractor's source: a checkpoint
    written before the code changed is re-run, not reused; the oracle's jobs (and checkpoints) are as before."""
    import hashlib
    from pathlib import Path

    from vlapro_envs.experiments import evaluation, methods
    from vlapro_envs.experiments.engine_checkpoints import Checkpoints
    from vlapro_envs.experiments.engine_jobs import EpisodeRecord
    from vlapro_envs.policies import zero_shot_extractor

    text = Path(zero_shot_extractor.__file__).read_text(encoding="utf-8")
    source = methods.code_digest(text)
    assert methods.extractor_code_digest("zero_shot") == methods.extractor_code_digest("zero_shot_proprio") == source
    assert len(source) == 16 and source != hashlib.sha256(text.encode()).hexdigest()[:16]
    assert methods.extractor_code_digest("oracle") is None and methods.extractor_code_digest("learned") is None
    cfg = EvalConfig(track="paper", tasks=("sweep",), methods=(Method("vlapro", "oracle", 1), Method("vlapro", "zero_shot", 1)),
                     trials=2)
    run = tmp_path / "run"
    run.mkdir()
    (run / "weights.bin").write_bytes(b"1")
    oracle, zero = evaluation.table1_jobs(cfg, [(0, str(run))])
    assert oracle.option("extractor_code") is None and zero.option("extractor_code") == source
    ck = Checkpoints(tmp_path / "ck", fresh=False)
    for j in (oracle, zero):
        ck.save(j, [EpisodeRecord(j.method.name, j.task, j.train_seed, s, False, 500, 0.0) for s in j.seeds], 1.0)
    monkeypatch.setattr(methods, "extractor_code_digest",
                        lambda e: None if e not in methods.ZERO_SHOT_EXTRACTORS else "0" * 16)  # the code changed
    oracle2, zero2 = evaluation.table1_jobs(cfg, [(0, str(run))])
    assert oracle2.key == oracle.key and ck.load(oracle2) is not None
    assert zero2.key != zero.key and ck.load(zero2) is None


def test_the_extractors_code_digest_ignores_comments_and_docstrings_not_code():
    """Editing the zero-shot extractor's comments, docstrings or blank lines keeps its checkpoints; a changed
    rule (a constant, a name, a statement) re-runs them."""
    from pathlib import Path

    from vlapro_envs.experiments.methods import code_digest
    from vlapro_envs.policies import zero_shot_extractor

    text = Path(zero_shot_extractor.__file__).read_text(encoding="utf-8")
    base = code_digest(text)
    rule = 'LEAVES_SURFACE = re.compile(r"\\bhole\\b")'
    assert text.count(rule) == 1 and '"""' in text
    reworded = text.replace('"""', '"""Reworded. ', 1).replace(rule, rule + "  # a new comment", 1) + "\n\n# the end\n"
    assert code_digest(reworded) == base
    doc = 'def f(x):\n    """Doc."""\n    return x  # x\n'
    assert code_digest(doc) == code_digest("def f(x):\n\n    return x\n") != code_digest("def f(x):\n    return -x\n")
    assert code_digest("def f():\n    \"\"\"Only a docstring.\"\"\"\n") == code_digest("def f():\n    pass\n")
    assert code_digest(text.replace(rule, rule.replace("hole", "holes?"), 1)) != base      # a rule changed
    assert code_digest(text + "\nEXTRA = 1\n") != base                                     # a statement added
    assert code_digest(text.replace("_relation_words", "_relation_terms")) != base          # a name changed


def test_cli_flags_are_typed(capsys):
    from vlapro_envs.experiments.cli import main

    with pytest.raises(SystemExit):
        main(["eval", "--root", "x", "--k", "1,two"])
    assert "argument --k: 'two' is not an int" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--root", "x", "--backend", "slurm"])
    assert "invalid choice: 'slurm'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["rollout", "--task", "reach", "--seed", "-1"])
    assert "argument --seed: -1 is not an int >= 0" in capsys.readouterr().err


def test_records_round_trip():
    r = EpisodeRecord("base", "reach", 0, 3, True, 10, 1.5, 10, {"queries": []})
    assert EpisodeRecord.from_dict(json.loads(json.dumps(r.to_dict()))) == r
