"""`vlapro eval`'s settings: one EvalConfig, the quick preset resolved once, training and episode seeds apart."""

from __future__ import annotations

import pytest

from vlapro_envs.experiments.cli import eval_config, main
from vlapro_envs.experiments.eval_config import (
    FULL_TASKS,
    PRESETS,
    QUICK_METHODS,
    QUICK_TASKS,
    EvalConfig,
    EvalError,
    table1_methods,
)
from vlapro_envs.experiments.pipeline import PipelineConfig
from vlapro_envs.tracks import get_track


def _args(*flags):
    """The parsed namespace of `vlapro eval --root r <flags>` (the parser's own, not run)."""
    import argparse

    seen = {}

    def grab(args: argparse.Namespace) -> int:
        seen["args"] = args
        return 0

    import vlapro_envs.experiments.cli as cli

    real, cli._cmd_eval = cli._cmd_eval, grab
    try:
        assert main(["eval", "--root", "r", *flags]) == 0
    finally:
        cli._cmd_eval = real
    return seen["args"]


def test_presets_fill_only_unset_fields():
    full, quick = EvalConfig(), EvalConfig(quick=True)
    assert (full.tasks, full.methods, full.trials) == (FULL_TASKS, table1_methods(), 30)
    assert (quick.tasks, quick.methods, quick.trials) == (QUICK_TASKS, QUICK_METHODS, 10)
    assert quick.build_config == PipelineConfig.quick() and full.build_config == PipelineConfig()
    paper = EvalConfig(track="paper", quick=True)
    assert paper.tasks == get_track("paper").unseen_tasks
    assert paper.build_config == PipelineConfig.for_track("paper", quick=True)
    assert EvalConfig(quick=True, trials=3, ks=(1, 3)).trials == 3
    assert [m.k for m in EvalConfig(quick=True, kinds=("vlapro",), extractors=("oracle",), ks=(1, 3)).methods] == [1, 3]
    assert EvalConfig(name=None, track="paper", quick=True).name == "vlapro_paper_quick_table1"
    assert EvalConfig().name == "vlapro_table1" and PRESETS["quick"].tag == "_quick"


def test_training_and_episode_seeds_have_their_own_names():
    c = EvalConfig(quick=True, train_seeds=(3, 4), eval_seed=50, trials=2)
    assert c.train_seeds == (3, 4) and c.episode_seeds == (50, 51)
    assert c.to_dict()["eval_seeds"] == [50, 51] and "train_seeds" not in c.to_dict()
    assert not hasattr(c, "seeds")
    for bad, match in (({"train_seeds": ()}, "train_seeds"), ({"train_seeds": (0, 0)}, "distinct"),
                       ({"backend": "slurm"}, "backend"), ({"address": "x:1"}, "ray"), ({"workers": 0}, "workers"),
                       ({"quick": "yes"}, "quick"), ({"build_config": {}}, "PipelineConfig")):
        with pytest.raises(EvalError, match=match):
            EvalConfig(**bad)


def test_cli_parses_into_one_config():
    c = eval_config(_args("--quick", "--track", "open"))
    assert c == EvalConfig(quick=True, name=None, command=c.command, out=None)
    assert c.name == "vlapro_open_quick_table1" and c.trials == 10 and c.tasks == QUICK_TASKS
    c = eval_config(_args("--seeds", "1,2", "--eval-seed", "7", "--trials", "2", "--k", "1", "--methods", "base,vlapro",
                          "--rebuild", "--no-plots", "--workers", "3"))
    assert c.track == "paper" and c.tasks == get_track("paper").unseen_tasks
    assert c.train_seeds == (1, 2) and c.episode_seeds == (7, 8) and not c.reuse and not c.plots and c.workers == 3
    assert [m.name for m in c.methods] == ["base", "vlapro[oracle,k=1]", "vlapro[learned,k=1]"]


def test_the_gate_fit_flags_reach_the_config_and_a_bad_fit_is_refused():
    from vlapro_envs.experiments.gate_fit import GateFitConfig

    assert eval_config(_args()).gate_fit == GateFitConfig()  # the defaults: chunk credit on leave-one-task-out bases
    c = eval_config(_args("--gate-credit", "switch", "--gate-chunks", "2", "--gate-continuation", "100",
                          "--no-gate-loto-base"))
    assert c.gate_fit == GateFitConfig(chunks=2, credit="switch", loto_base=False, continuation=100)
    assert c.to_dict()["gate_fit"]["credit"] == "switch"
    with pytest.raises(EvalError, match="GateFitConfig"):
        EvalConfig(gate_fit={"credit": "chunk"})


def test_cli_refuses_a_bad_track_and_a_missing_ceiling(capsys, tmp_path):
    assert main(["eval", "--root", str(tmp_path), "--track", "nope"]) == 2
    assert "EvalConfig.track must be 'open' or one of ['paper']" in capsys.readouterr().err
    assert main(["design", "--ceiling", str(tmp_path / "none.json")]) == 2
    assert "--ceiling must be a results file" in capsys.readouterr().err
    assert main(["design"]) == 0  # no results file by default: the column reads n/a, and the command says how to fill it
    out = capsys.readouterr()
    assert "| n/a |" in out.out and "benchmarks/transfer_ceiling.py" in out.err


def test_job_timeout_is_parsed_once_and_checked(monkeypatch):
    from vlapro_envs.experiments import evaluation
    from vlapro_envs.experiments.eval_config import EvalConfig, EvalError

    assert eval_config(_args("--quick", "--job-timeout", "5")).job_timeout == 5.0
    assert eval_config(_args("--quick")).job_timeout is None  # the engine's own default then
    for bad in (0, -1.0, "5", True):
        with pytest.raises(EvalError, match="job_timeout"):
            EvalConfig(job_timeout=bad)
    with pytest.raises(EvalError, match="backend 'local' only"):
        EvalConfig(job_timeout=5.0, backend="ray")
    seen = {}

    def fake_backend(name, **kw):
        seen.update(kw)
        raise RuntimeError("stop here")

    monkeypatch.setattr(evaluation, "make_backend", fake_backend)
    with pytest.raises(RuntimeError, match="stop here"):
        evaluation.run_eval("unused-root", EvalConfig(quick=True, job_timeout=7.5))
    assert seen["job_timeout"] == 7.5
