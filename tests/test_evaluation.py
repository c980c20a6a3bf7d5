"""`vlapro eval` (vlapro_envs.experiments.evaluation): table structure from a tiny run, CIs, MRR, fixed seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlapro_envs.memory.embedders import ExactMatchEmbedder
from vlapro_envs.experiments.evaluation import (
    METHODS,
    EvalConfig,
    EvalError,
    bootstrap_ci,
    evaluate_runs,
    format_markdown,
    mean_reciprocal_rank,
    reciprocal_rank,
    run_eval,
    summarize,
)

from pipeline_support import HASH, tiny_pipeline as _tiny

TASKS = ("reach-wall", "push-wall")


def _config(**kw) -> EvalConfig:
    base = dict(tasks=TASKS, methods=METHODS, trials=3, max_steps=24, workers=2, learned_epochs=2, bootstrap=200)
    return EvalConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    res = run_eval(root, seeds=[0], config=_config(), build_config=_tiny(), embedder=ExactMatchEmbedder(),
                   instruction_embedder=HASH, progress=False, command="test")
    return root, res


def test_table_and_json_structure(result):
    root, res = result
    s = res["summary"]
    assert list(s["methods"]) == list(METHODS)
    for m, row in s["methods"].items():
        assert set(row["tasks"]) == set(TASKS)
        for t, c in row["tasks"].items():
            assert c["trials"] == 3 and 0 <= c["successes"] <= 3
            assert c["ci95"][0] <= c["mean"] <= c["ci95"][1]
            assert [p["eval_seeds"] for p in c["per_seed"]] == [[1000, 1001, 1002]]
            assert [p["train_seed"] for p in c["per_seed"]] == ([None] if m == "source_expert" else [0])
    assert set(s["mrr"]) == {"oracle", "learned"}
    for ext in ("oracle", "learned"):
        for t in TASKS:
            v = s["mrr"][ext]["tasks"][t]
            assert 0 < v["mrr"] <= 1 and v["boundaries"] >= 3 * 3 * 3  # 3 k's x 3 episodes x >= 3 chunks
    # the oracle reads the unseen task's true state: push-wall's push stages retrieve push's memory
    assert s["mrr"]["oracle"]["tasks"]["push-wall"]["mrr"] > 0.5
    assert {(r["task"], r["extractor"]) for r in s["similarity_gain"]} == {(t, e) for t in TASKS for e in ("oracle", "learned")}
    for t in TASKS:  # the learned extractor scored on the unseen tasks' own expert demos
        assert 0 <= s["extraction"][t]["all"] <= 1 and s["extraction"][t]["n"] > 0
    saved = json.loads((root / "eval" / "vlapro_table1.json").read_text())
    assert saved["summary"]["methods"]["base"]["tasks"]["reach-wall"]["successes"] == s["methods"]["base"]["tasks"]["reach-wall"]["successes"]
    md = (root / "eval" / "vlapro_table1.md").read_text()
    assert "| vlapro_oracle_k2 |" in md and "| mean |" not in md.split("\n")[0]
    for name in ("bars", "k_heatmap", "mrr", "similarity_gain"):
        assert (root / "eval" / f"vlapro_{name}.png").stat().st_size > 1000
    assert format_markdown(res).count("\n| ") >= len(METHODS)
    assert res["reused_seeds"] == [] and res["built_seeds"] == [0]


def test_fixed_seeds_give_the_same_result_twice(result):
    root, res = result
    cfg = _config(methods=("base", "vlapro_oracle_k2", "source_lora", "reconditioned"), tasks=("push-wall",))
    a = summarize(evaluate_runs(root, [(0, root / "seed_0")], cfg, instruction_embedder=HASH, progress=False), cfg)
    b = summarize(evaluate_runs(root, [(0, root / "seed_0")], cfg, instruction_embedder=HASH, progress=False), cfg)
    flags = lambda s: {m: [p["success_flags"] for p in r["tasks"]["push-wall"]["per_seed"]] for m, r in s["methods"].items()}  # noqa: E731
    steps = lambda s: {m: [(p["mean_steps"], p["mean_return"]) for p in r["tasks"]["push-wall"]["per_seed"]] for m, r in s["methods"].items()}  # noqa: E731
    assert flags(a) == flags(b) and steps(a) == steps(b)
    assert a["mrr"] == b["mrr"]
    # and equal to the first run's cells (same models, seeds; workers may interleave differently)
    assert flags(a)["base"] == [p["success_flags"] for p in res["summary"]["methods"]["base"]["tasks"]["push-wall"]["per_seed"]]


def test_bootstrap_ci():
    m, lo, hi = bootstrap_ci(np.ones((3, 2, 10)))
    assert (m, lo, hi) == (1.0, 1.0, 1.0)
    x = np.zeros((2, 1, 40))
    x[0, 0, :20] = 1
    x[1, 0, :30] = 1
    m, lo, hi = bootstrap_ci(x, draws=4000)
    assert m == pytest.approx(50 / 80)
    assert lo < m < hi and 0.3 < lo and hi < 0.85
    # seed resampling widens the interval relative to pooling both seeds' episodes as one seed
    _, lo1, hi1 = bootstrap_ci(x.reshape(1, 1, 80), draws=4000)
    assert hi - lo > hi1 - lo1
    assert bootstrap_ci(x, seed=3) == bootstrap_ci(x, seed=3)
    with pytest.raises(EvalError, match="shape"):
        bootstrap_ci(np.zeros((2, 0, 3)))


def test_mrr_on_a_known_ranking():
    assert reciprocal_rank(["a", "b", "c"], "a") == 1.0
    assert reciprocal_rank(["a", "b", "c"], "c") == pytest.approx(1 / 3)
    assert reciprocal_rank(["a", "b"], "z") == 0.0
    assert mean_reciprocal_rank([["a", "b"], ["b", "a"], ["c", "b", "a"]], "a") == pytest.approx((1 + 0.5 + 1 / 3) / 3)
    assert np.isnan(mean_reciprocal_rank([], "a"))


def test_bad_config_is_rejected():
    with pytest.raises(EvalError, match="unknown methods"):
        EvalConfig(methods=("base", "vlapro_oracle_k9"))
    with pytest.raises(EvalError, match="seen task"):
        EvalConfig(tasks=("push",))
    with pytest.raises(EvalError, match="trials"):
        EvalConfig(trials=0)


# -- resumable evaluation: checkpoints under <out>/checkpoint -------------------------------------

CKPT_CFG = dict(tasks=TASKS, methods=("base", "vlapro_oracle_k2", "vlapro_learned_k1", "source_expert"), trials=2)


def _count_runs(monkeypatch):
    """Record the (task, methods) of every batch of rollouts actually run."""
    from vlapro_envs.experiments import evaluation

    calls, real = [], evaluation._run_jobs

    def counting(make_env, jobs, *a, **kw):
        calls.append((jobs[0].task, jobs[0].train_seed, tuple(dict.fromkeys(j.method for j in jobs))))
        return real(make_env, jobs, *a, **kw)

    monkeypatch.setattr(evaluation, "_run_jobs", counting)
    return calls


def _rerun(root, out, **kw):
    return run_eval(root, seeds=[0], config=_config(**{**CKPT_CFG, **kw.pop("cfg", {})}), build_config=_tiny(),
                    embedder=ExactMatchEmbedder(), instruction_embedder=HASH, out=out, plots=False, progress=False, **kw)


def _same_outputs(a, b):
    """Everything but wall times and the checkpoint bookkeeping; the Markdown but its wall-time line."""
    assert a["summary"] == b["summary"] and a["config"] == b["config"]
    strip = lambda r: [ln for ln in format_markdown(r).splitlines() if not ln.startswith("Wall time")]  # noqa: E731
    assert strip(a) == strip(b)


# 3 groups (oracle k1: base; oracle k2; learned k1) x 2 tasks for training seed 0, + the expert on 2 tasks
N_UNITS = 8


@pytest.fixture(scope="module")
def checkpointed(result, tmp_path_factory):
    root, _ = result
    out = tmp_path_factory.mktemp("ckpt_eval")
    mp = pytest.MonkeyPatch()
    try:
        calls = _count_runs(mp)
        res = _rerun(root, out)
    finally:
        mp.undo()
    return root, out, res, calls


def _copy(out, tmp_path):
    import shutil

    dst = tmp_path / "out"
    shutil.copytree(out / "checkpoint", dst / "checkpoint")
    return dst


def test_checkpoints_are_written_per_unit(checkpointed):
    root, out, res, calls = checkpointed
    files = sorted(p.name for p in (out / "checkpoint").iterdir())
    assert len(calls) == N_UNITS and len(files) == N_UNITS
    assert "seed_0.push-wall.oracle_k2.json" in files and "source_expert.reach-wall.json" in files
    assert not [f for f in files if f.startswith(".")]  # no temp files left
    d = json.loads((out / "checkpoint" / "seed_0.push-wall.learned_k1.json").read_text())
    fp = d["fingerprint"]
    assert fp["unit"]["methods"] == ["vlapro_learned_k1"] and fp["config"]["eval_seeds"] == [1000, 1001]
    assert fp["run"]["train_seed"] == 0 and fp["run"]["folder"] == str((root / "seed_0").resolve())
    assert all(len(fp["run"][k]) == 64 for k in ("policy", "bank", "learned_extractor"))
    assert fp["embedders"] == {"instruction": "test-hash", "extractor": "test-hash"}
    assert [(e["method"], e["seed"]) for e in d["episodes"]] == [("vlapro_learned_k1", 1000), ("vlapro_learned_k1", 1001)]
    assert res["checkpoint"]["units"] == N_UNITS and res["checkpoint"]["resumed"] == 0


def test_rerun_resumes_every_unit(checkpointed, tmp_path, monkeypatch, capsys):
    root, out, first, _ = checkpointed
    calls = _count_runs(monkeypatch)
    res = _rerun(root, _copy(out, tmp_path))
    assert calls == []
    assert res["checkpoint"]["resumed"] == N_UNITS and res["checkpoint"]["run"] == 0
    assert f"{N_UNITS} of {N_UNITS} units resumed" in capsys.readouterr().err
    _same_outputs(res, first)
    # the unit time is what the units took when they ran, not the (near-zero) resumed run's
    assert first["checkpoint"]["unit_seconds"] > 0
    assert res["checkpoint"]["unit_seconds"] == pytest.approx(first["checkpoint"]["unit_seconds"])
    assert (f"({N_UNITS} of {N_UNITS} units resumed from checkpoints; "
            f"{first['checkpoint']['unit_seconds']:.0f} s of unit time") in format_markdown(res)
    assert "resumed from checkpoints" not in format_markdown(first)
    saved = json.loads((tmp_path / "out" / "vlapro_table1.json").read_text())
    assert saved["summary"] == json.loads(json.dumps(first["summary"]))


def test_missing_and_corrupt_checkpoints_rerun_only_those(checkpointed, tmp_path, monkeypatch):
    root, out, first, _ = checkpointed
    dst = _copy(out, tmp_path)
    (dst / "checkpoint" / "seed_0.reach-wall.oracle_k1.json").unlink()
    p = dst / "checkpoint" / "source_expert.push-wall.json"
    p.write_text(p.read_text()[:100])  # truncated JSON
    calls = _count_runs(monkeypatch)
    with pytest.warns(RuntimeWarning, match="source_expert.push-wall.json is unreadable"):
        res = _rerun(root, dst)
    assert sorted(calls) == [("push-wall", None, ("source_expert",)), ("reach-wall", 0, ("base",))]
    assert res["checkpoint"]["resumed"] == N_UNITS - 2 and res["checkpoint"]["unreadable"] == ["source_expert.push-wall"]
    _same_outputs(res, first)
    json.loads(p.read_text())  # rewritten whole


def test_changed_config_reruns_everything(checkpointed, tmp_path, monkeypatch, capsys):
    root, out, _, _ = checkpointed
    calls = _count_runs(monkeypatch)
    res = _rerun(root, _copy(out, tmp_path), cfg={"trials": 1})
    assert len(calls) == N_UNITS and res["checkpoint"]["resumed"] == 0
    assert len(res["checkpoint"]["fingerprint_changed"]) == N_UNITS
    assert "different config.trials, config.eval_seeds" in capsys.readouterr().err
    assert res["summary"]["methods"]["base"]["tasks"]["push-wall"]["trials"] == 1


def test_fresh_reruns_everything(checkpointed, tmp_path, monkeypatch):
    root, out, first, _ = checkpointed
    calls = _count_runs(monkeypatch)
    res = _rerun(root, _copy(out, tmp_path), fresh=True)
    assert len(calls) == N_UNITS and res["checkpoint"]["resumed"] == 0 and res["checkpoint"]["fresh"]
    _same_outputs(res, first)
