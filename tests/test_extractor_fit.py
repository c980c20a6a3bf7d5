"""The learned extractor fitted beside a fresh build (vlapro_envs.experiments.extractor_fit.fit_beside)."""

from __future__ import annotations

import json

import pytest
import torch

from vlapro_envs.experiments.demos import record_split
from vlapro_envs.experiments.extractor_fit import fit_beside
from vlapro_envs.experiments.units import FORK


@pytest.mark.skipif(FORK != "fork", reason="the background fit forks (Linux)")
def test_a_fit_in_a_forked_process_before_the_build_saves_the_serial_fit(tmp_path):
    data = tmp_path / "demos"
    record_split(tasks=["push", "pick-place"], n_episodes=1, root=data, progress=False)
    serial_root, beside_root = tmp_path / "serial", tmp_path / "beside"
    serial_root.mkdir()  # the serial fit, after a build: its seen tasks and demos from the build's summary
    (serial_root / "summary.json").write_text(json.dumps({"config": {"seen_tasks": ["push", "pick-place"]},
                                                          "stages": {"demos": {"datasets": str(data)}}}))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as run_eval fits
    try:
        with fit_beside(False, serial_root, [(3, serial_root / "seed_3")], epochs=2, embedder="hash") as fit:
            serial = fit()
    finally:
        torch.set_num_threads(threads)
    with fit_beside(True, beside_root, [(3, beside_root / "seed_3")], epochs=2, embedder="hash",
                    seen_tasks=["push", "pick-place"], datasets=data) as fit:
        assert not (beside_root / "summary.json").exists()  # nothing built: the fit reads only the demos
        beside = fit()
    assert serial[3]["reused"] is False and beside[3]["reused"] is False
    for f in ("model.safetensors", "extractor.json"):
        assert (beside_root / "seed_3" / "learned_extractor" / f).read_bytes() == \
            (serial_root / "seed_3" / "learned_extractor" / f).read_bytes(), f


def test_a_failed_fit_in_the_background_raises_in_the_caller(tmp_path):
    with pytest.raises(Exception, match="holds no demonstrations"):
        with fit_beside(FORK == "fork", tmp_path, [(0, tmp_path / "seed_0")], epochs=1, embedder="hash",
                        seen_tasks=["push"], datasets=tmp_path / "nothing") as fit:
            fit()


@pytest.mark.skipif(FORK != "fork", reason="the background fit forks (Linux)")
def test_a_fit_past_its_time_is_stopped_with_a_clear_error(tmp_path, monkeypatch):
    import time

    from vlapro_envs.experiments import extractor_fit
    from vlapro_envs.experiments.eval_config import EvalError

    monkeypatch.setattr(extractor_fit, "prepare_learned_extractors", lambda *a, **k: time.sleep(60))  # inherited by the fork
    t0 = time.monotonic()
    with pytest.raises(EvalError, match="did not finish in its time"):
        with fit_beside(True, tmp_path, [], epochs=1, timeout=1.0) as fit:
            fit()
    assert time.monotonic() - t0 < 10
