"""A gate that can learn (issue 38): the fitted extractors of the gate fit are left out of the task they credit.

The credit rollouts on a seen task ``T`` run ``T`` as an unseen task (vlapro_envs.experiments.gate_fit); a
fitted extractor (``learned``, ``learned_tokens``) is therefore re-fitted by the run's own recipe without
``T``'s demos (vlapro_envs.experiments.loto.train_loto_extractor) and the credit job of ``T`` reads that one.
"""

from __future__ import annotations

import pytest
import torch

from test_gate_learns import tiny_run  # noqa: F401 - the tiny pipeline's run, a module fixture

FITTED = ("learned", "learned_tokens")
FILES = ("extractor.json", "model.safetensors")


@pytest.fixture(scope="module")
def fitted_run(tiny_run):  # noqa: F811 - the imported fixture
    """The tiny run with both fitted extractors of its own, fitted as run_eval fits them (one torch thread)."""
    from vlapro_envs.experiments.extractor_fit import prepare_learned_extractors

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        prepare_learned_extractors(tiny_run, [(0, tiny_run / "seed_0")], epochs=2, embedder="hash", extractors=FITTED)
    finally:
        torch.set_num_threads(threads)
    return tiny_run


def _spy_fits(monkeypatch):
    """Record the tasks of the episodes each extractor fit is given: ``[(row, [task, ...]), ...]``."""
    from vlapro_envs.policies.learned_extractor import LearnedExtractor
    from vlapro_envs.policies.token_extractor import TokenExtractor

    calls = []
    for row, cls in (("learned", LearnedExtractor), ("learned_tokens", TokenExtractor)):
        orig = cls.fit

        def fit(_cls, episodes, *args, _row=row, _orig=orig, **kwargs):
            episodes = list(episodes)
            calls.append((_row, [e.task for e in episodes]))
            return _orig(episodes, *args, **kwargs)

        monkeypatch.setattr(cls, "fit", classmethod(fit))
    return calls


def _tensors(ext):
    return {k: v.clone() for k, v in ext.net.state_dict().items()}


def test_a_loto_extractor_is_fitted_on_the_other_seen_tasks_only(fitted_run, monkeypatch, one_torch_thread):
    """What each leave-one-task-out extractor was fitted from: the demos of the run's other seen tasks, never T's;
    its record and its own meta say so; it differs from the run's; a second call reuses the saved files."""
    from vlapro_envs.experiments.loto import build_loto_extractors, loto_extractor_path
    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.experiments.methods import load_learned_extractor

    run, data = fitted_run / "seed_0", fitted_run / "datasets"
    calls = _spy_fits(monkeypatch)
    built = build_loto_extractors(run, ["push", "reach"], FITTED, datasets=data, embedder="hash")
    assert sorted((row, tuple(sorted(set(tasks)))) for row, tasks in calls) == sorted(
        (row, (other,)) for row in FITTED for other in ("reach", "push"))  # 4 fits, each on the one other task
    assert all(len(tasks) == 2 for _, tasks in calls)  # both demos of it (tiny_pipeline: 2 episodes a task)
    emb = resolve_embedder("hash")
    for t, other in (("push", "reach"), ("reach", "push")):
        for row in FITTED:
            rec = built[t][row]
            assert not rec["reused"] and rec["held_out"] == t and rec["tasks"] == [other]
            assert rec["episodes"] == {other: 2} and rec["embedder"] == emb.id
            path = loto_extractor_path(run, t, row)
            assert all((path / f).is_file() for f in FILES)
            ext = load_learned_extractor(row, path.parent, emb)
            own = load_learned_extractor(row, run, emb)
            episodes = [e.config["fit"]["episodes"] if row == "learned" else e.meta["episodes"] for e in (ext, own)]
            assert episodes == [2, 4]  # what each was fitted from, by its own account: one task's demos, two tasks'
            assert any(not torch.equal(v, _tensors(own)[k]) for k, v in _tensors(ext).items())
            if row == "learned":  # the run's recipe: its epochs and seed
                assert {k: ext.config["fit"][k] for k in ("epochs", "seed")} == {"epochs": 2, "seed": 0}
            else:
                assert ext.config == own.config
    # a second call reuses every saved extractor: no fit, same bytes
    before = {(t, row, f): (loto_extractor_path(run, t, row) / f).read_bytes()
              for t in ("push", "reach") for row in FITTED for f in FILES}
    calls.clear()
    again = build_loto_extractors(run, ["push", "reach"], FITTED, datasets=data, embedder="hash")
    assert not calls and all(again[t][row]["reused"] for t in ("push", "reach") for row in FITTED)
    assert again["push"]["learned"]["tasks"] == ["reach"]
    assert before == {k: (loto_extractor_path(run, k[0], k[1]) / k[2]).read_bytes() for k in before}
    # an incomplete one (its weights gone) is fitted again, to the same bytes
    (loto_extractor_path(run, "push", "learned") / "model.safetensors").unlink()
    third = build_loto_extractors(run, ["push"], ["learned"], datasets=data, embedder="hash")
    assert not third["push"]["learned"]["reused"] and [row for row, _ in calls] == ["learned"]
    assert (loto_extractor_path(run, "push", "learned") / "model.safetensors").read_bytes() == before[
        ("push", "learned", "model.safetensors")]


def test_nothing_held_out_reproduces_the_runs_extractor_bit_for_bit(fitted_run, tmp_path, one_torch_thread):
    import shutil

    from vlapro_envs.experiments.loto import GateFitError, train_loto_extractor
    from vlapro_envs.experiments.methods import LEARNED_EXTRACTORS

    run = fitted_run / "seed_0"
    for row in FITTED:
        _, rec = train_loto_extractor(run, None, row, datasets=fitted_run / "datasets", embedder="hash", out=tmp_path / row)
        assert rec["tasks"] == ["reach", "push"] and not rec["reused"]
        for f in FILES:
            assert (tmp_path / row / f).read_bytes() == (run / LEARNED_EXTRACTORS[row] / f).read_bytes(), (row, f)
    with pytest.raises(GateFitError, match="not among the seen tasks"):
        train_loto_extractor(run, "pick-place", "learned", datasets=fitted_run / "datasets", embedder="hash")
    with pytest.raises(GateFitError, match="fitted extractor row"):
        train_loto_extractor(run, "push", "oracle", datasets=fitted_run / "datasets", embedder="hash")
    with pytest.raises(GateFitError, match="run's own learned extractor's"):  # another recipe than the run's is refused
        train_loto_extractor(run, "push", "learned", datasets=fitted_run / "datasets", embedder="hash", epochs=3)
    bare = tmp_path / "bare"  # a build whose run holds no fitted extractor yet
    (bare / "seed_0").mkdir(parents=True)
    shutil.copy(fitted_run / "summary.json", bare / "summary.json")
    with pytest.raises(GateFitError, match="holds no learned extractor"):  # and no recipe given
        train_loto_extractor(bare / "seed_0", "push", "learned", datasets=fitted_run / "datasets", embedder="hash")
    _, rec = train_loto_extractor(bare / "seed_0", "push", "learned", datasets=fitted_run / "datasets", embedder="hash",
                                  seed=0, epochs=2)  # the recipe prepare_learned_extractors would fit it by
    assert rec["recipe"] == {"epochs": 2, "seed": 0} and rec["tasks"] == ["reach"]


def test_a_learned_rows_credit_job_reads_its_tasks_loto_extractor_and_the_oracles_is_unchanged(fitted_run):
    """The learned row's job names the task's leave-one-task-out extractor and its controller runs it; the
    oracle row's job and every signature but the fitted extractors' are the ones computed before."""
    from vlapro_envs.experiments.engine import Job
    from vlapro_envs.experiments.engine_checkpoints import tree_digest
    from vlapro_envs.experiments.gate_fit import (GATE_FIT, GateFitConfig, GateFitError, build_credit_method,
                                                  build_loto_bases, build_loto_extractors, credit_jobs, credit_method,
                                                  fit_signature, loto_extractor_path, loto_folder)
    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.experiments.methods import load_learned_extractor

    run, data = (fitted_run / "seed_0").resolve(), fitted_run / "datasets"
    build_loto_bases(run, ["push", "reach"], datasets=data, embedder="hash")
    build_loto_extractors(run, ["push"], ["learned"], datasets=data, embedder="hash")
    kw = dict(k=2, seeds=(2000,), max_steps=24, embedder="hash")
    jobs = {j.method.name: j for j in credit_jobs([(0, run)], ["push"], extractors=["oracle", "learned"],
                                                  config=GateFitConfig(), **kw)}
    # the oracle's job, built as credit_jobs built it before fitted extractors were left out
    policy = loto_folder(run, "push") / "policy"
    common = (("embedder", "hash"), ("policy", "gates/loto/push/policy"), ("policy_digest", tree_digest(policy)[:16]))
    credit = (("exclude", "push"), ("source", "push"), ("credit_chunks", 4), ("credit_seed", 0))
    old = Job(credit_method("oracle", 2), "push", (2000,), 0, str(run), 24, options=common + credit)
    assert jobs[credit_method("oracle", 2).name].key == old.key
    learned = jobs[credit_method("learned", 2).name]
    path = loto_extractor_path(run, "push", "learned")
    assert dict(learned.options) == dict(common + credit, extractor_folder="gates/loto/push",
                                         extractor_digest=tree_digest(path)[:16])
    # its controller runs the leave-one-task-out extractor, not the run's
    _, make = build_credit_method(learned, {})
    env = make(0)
    emb = resolve_embedder("hash")
    want, own = _tensors(load_learned_extractor("learned", path.parent, emb)), _tensors(load_learned_extractor("learned", run, emb))
    got = _tensors(env.extractor)
    assert all(torch.equal(v, want[k]) for k, v in got.items()) and any(not torch.equal(v, own[k]) for k, v in got.items())
    env.close()
    # an oracle job with an extractor folder, a job whose folder holds nothing, a task without its extractor: refused
    with pytest.raises(GateFitError, match="is for a fitted extractor"):
        build_credit_method(Job(credit_method("oracle", 2), "push", (2000,), 0, str(run), 24,
                                options=old.options + (("extractor_folder", "gates/loto/push"),)), {})
    with pytest.raises(GateFitError, match="holds no learned extractor"):
        build_credit_method(Job(learned.method, "push", (2000,), 0, str(run), 24,
                                options=common + credit + (("extractor_folder", "gates/loto/nowhere"),)), {})
    import shutil

    shutil.rmtree(loto_extractor_path(run, "reach", "learned"), ignore_errors=True)
    with pytest.raises(GateFitError, match="has no leave-one-task-out extractor"):
        credit_jobs([(0, run)], ["reach"], extractors=["learned"], config=GateFitConfig(), **kw)
    # without leave-one-task-out bases the learned job is the former one (the run's own extractor)
    former = credit_jobs([(0, run)], ["push"], extractors=["learned"], config=GateFitConfig(loto_base=False), **kw)[1]
    assert "extractor_folder" not in dict(former.options)
    # signatures: the oracle's as saved before; the zero-shot's add its code's digest; the fitted extractors'
    # changed, only on LOTO bases
    from vlapro_envs.experiments.methods import extractor_code_digest

    sig = dict(k=2, trials=10, seed=2000, max_steps=500, embedder="minilm")
    earlier = {"chunks": 4, "continuation": None, "credit": "chunk", "embedder": "minilm", "episode_seed": 2000,
               "k": 2, "loto_base": True, "max_steps": 500, "method": GATE_FIT, "min_gap": 0.001, "seed": 0, "trials": 10}
    assert fit_signature(GateFitConfig(), extractor="oracle", **sig) == {**earlier, "extractor": "oracle"}
    for e in ("zero_shot", "zero_shot_proprio"):
        assert fit_signature(GateFitConfig(), extractor=e, **sig) == {**earlier, "extractor": e,
                                                                      "extractor_code": extractor_code_digest(e)}
    for e in FITTED:
        assert fit_signature(GateFitConfig(), extractor=e, **sig) == {**earlier, "extractor": e, "loto_extractor": True}
        assert fit_signature(GateFitConfig(loto_base=False), extractor=e, **sig) == {**earlier, "extractor": e,
                                                                                      "loto_base": False}


def test_the_learned_gate_fit_builds_the_loto_extractors_before_its_rollouts(fitted_run):
    """fit_credit_gates end to end for a learned row: the extractors without each task, reported; its gate's signature."""
    from vlapro_envs.experiments.engine import LocalBackend, gate_path
    from vlapro_envs.experiments.gate_fit import fit_credit_gates
    from vlapro_envs.experiments.gating import gate_name
    from vlapro_envs.policies.gate import RetrievalGate

    run = fitted_run / "seed_0"
    rep = fit_credit_gates([(0, run)], ["push", "reach"], extractors=["learned"], k=2, datasets=fitted_run / "datasets",
                           trials=1, max_steps=16, embedder="hash", backend=LocalBackend(1))
    ext = {t: rep["loto"]["0"][t]["extractors"]["learned"] for t in ("push", "reach")}
    assert ext["push"]["tasks"] == ["reach"] and ext["reach"]["tasks"] == ["push"]
    assert rep["wall_s"]["loto_extractors"] >= 0
    gate = RetrievalGate.load(gate_path(run, gate_name("learned", 2)))
    assert gate.report["fit"]["loto_extractor"] is True and gate.report["fit"]["extractor"] == "learned"


def test_the_loto_modules_examples_hold():
    import doctest

    from vlapro_envs.experiments import extractor_fit, loto

    for module in (loto, extractor_fit):
        result = doctest.testmod(module)
        assert result.failed == 0 and result.attempted >= 1, module.__name__
