"""The one rollout engine: typed jobs, batched episodes, same records on any backend, re-runs, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlapro_envs.errors import ConfigError, VLAProError
from vlapro_envs.experiments.engine import (
    FAULT_ENV,
    EngineError,
    Job,
    LocalBackend,
    Method,
    RayBackend,
    make_backend,
    run_job,
    run_jobs,
)
from vlapro_envs.memory.embedders import ExactMatchEmbedder

from pipeline_support import tiny_pipeline

SEEDS = (3, 4, 5)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from vlapro_envs.experiments.pipeline import build

    root = tmp_path_factory.mktemp("engine")
    from vlapro_envs.experiments.embedders import resolve_embedder

    build(root, train_seeds=[0], config=tiny_pipeline(), embedder=ExactMatchEmbedder(), instruction_embedder=resolve_embedder("hash"),
          progress=False)
    return str(root / "seed_0")


def _jobs(run: str) -> list[Job]:
    opts = (("embedder", "hash"),)
    return [
        Job(Method("expert"), "reach", SEEDS, max_steps=60),
        Job(Method("source_expert"), "push-wall", SEEDS, max_steps=40),
        Job(Method("base"), "push-wall", SEEDS, 0, run, max_steps=24, options=opts),
        Job(Method("vlapro", extractor="oracle", k=2), "push-wall", SEEDS, 0, run, max_steps=24, options=opts),
        Job(Method("source_lora"), "reach-wall", SEEDS, 0, run, max_steps=24, options=opts),
        Job(Method("reconditioned"), "reach-wall", SEEDS, 0, run, max_steps=24, options=opts),
    ]


def _dicts(records):
    return [r.to_dict() for r in records]


def test_methods_are_typed_values():
    assert Method("vlapro", extractor="learned", k=3).name == "vlapro[learned,k=3]"
    assert Method.from_dict(Method("vlapro", extractor="oracle", k=1).to_dict()) == Method("vlapro", extractor="oracle", k=1)
    with pytest.raises(ConfigError, match="Method.kind must be one of"):
        Method("vlapro_oracle_k2")
    with pytest.raises(ConfigError, match="Method.k must be an int in"):
        Method("vlapro", extractor="oracle", k=0)
    with pytest.raises(ConfigError, match="applies to kind 'vlapro' only"):
        Method("base", k=2)
    with pytest.raises(EngineError):
        Job(Method("base"), "reach", seeds=())
    with pytest.raises(VLAProError, match="Job.seeds"):
        Job(Method("base"), "reach", seeds=(1, -2))
    job = Job(Method("expert"), "reach", (0, 1))
    assert Job.from_dict(json.loads(json.dumps(job.to_dict()))) == job
    with pytest.raises(EngineError, match="same job twice"):
        run_jobs([job, job], LocalBackend(1), progress=False)
    with pytest.raises(ConfigError, match="backend must be one of"):
        make_backend("slurm")


def test_local_backend_settings_are_checked():
    with pytest.raises(ConfigError, match="job_timeout must be"):
        LocalBackend(2, job_timeout=0)
    with pytest.raises(ConfigError, match="in_process applies to workers=1 only"):
        LocalBackend(2, in_process=True)
    assert LocalBackend(1).in_process and not LocalBackend(1, in_process=False).in_process
    assert LocalBackend(2).job_timeout == 3600.0  # generous by default
    assert make_backend("local", workers=2, job_timeout=None).job_timeout is None


def test_episodes_step_together_and_end_at_first_success():
    recs = run_job(Job(Method("expert"), "reach", (0, 1, 2), max_steps=200))
    assert [r.seed for r in recs] == [0, 1, 2]
    for r in recs:
        assert r.success and r.first_success == r.steps < 200  # stopped at the first success
    # the same seed alone gives the same episode
    alone = run_job(Job(Method("expert"), "reach", (1,), max_steps=200))
    assert alone[0].to_dict() == recs[1].to_dict()


def test_policy_rows_run_batched_with_retrieval_logs(run_dir):
    jobs = _jobs(run_dir)
    recs = run_jobs(jobs, LocalBackend(1), progress=False)
    assert len(recs) == len(jobs) * len(SEEDS)
    vl = [r for r in recs if r.method == "vlapro[oracle,k=2]"]
    # 24 steps at H=8: boundaries at 0, 8, 16 -> 3 logged queries per episode, source 'push' ranked
    for r in vl:
        qs = r.extra["queries"]
        assert len(qs) == 3 and all(len(q[1]) == 2 for q in qs)
        assert all(q[3] is not None and q[3] >= 1 for q in qs)
    assert any(q[3] == 1 for r in vl for q in r.extra["queries"])  # the oracle finds push for push-wall


def test_batched_forward_matches_one_episode_at_a_time(run_dir):
    """Each episode's fused adapter in a batch (activate_batch) equals running that episode alone."""
    opts = (("embedder", "hash"),)
    m = Method("vlapro", extractor="oracle", k=2)
    together = run_job(Job(m, "push-wall", SEEDS, 0, run_dir, max_steps=24, options=opts))
    alone = [run_job(Job(m, "push-wall", (s,), 0, run_dir, max_steps=24, options=opts))[0] for s in SEEDS]
    for a, b in zip(together, alone):
        assert a.extra == b.extra and a.success == b.success and a.steps == b.steps
        assert abs(a.reward - b.reward) < 1e-3 * max(1.0, abs(b.reward))


def test_activate_batch_runs_distinct_queries_as_each_sample_alone(run_dir, monkeypatch):
    """Episodes that retrieve different memories share one forward (activate_batch, eq. 6 per sample);
    each row equals that sample run alone through the plain fused path (activate)."""
    import torch

    from vlapro_envs.experiments.methods import build_policy_method

    opts = (("embedder", "hash"),)
    m = Method("vlapro", extractor="oracle", k=2)
    cache: dict = {}
    controller, make_push = build_policy_method(Job(m, "push-wall", SEEDS, 0, run_dir, max_steps=24, options=opts), cache)
    _, make_reach = build_policy_method(Job(m, "reach-wall", SEEDS, 0, run_dir, max_steps=24, options=opts), cache)
    # one batch, three episodes: push-wall, reach-wall, push-wall: the oracle reads two different procedural states
    envs = [make_push(0), make_reach(1), make_push(2)]
    first = [env.reset(seed=s) for env, s in zip(envs, SEEDS)]
    obs = np.stack([o for o, _ in first])
    infos = [info for _, info in first]
    weights = [dict(zip(i["memory"]["tasks"], i["memory"]["weights"])) for i in infos]
    assert weights[0] != weights[1] and all(weights), weights  # distinct, non-empty fused sets
    ctx = controller.ctx
    calls = []
    real = ctx.handle.activate_batch
    monkeypatch.setattr(ctx.handle, "activate_batch", lambda alphas: (calls.append(alphas), real(alphas))[1])
    controller.reset(obs, infos)
    controller.act(obs, infos, np.ones(3, dtype=bool))
    assert len(calls) == 1 and [dict(a) for a in calls[0]] == weights  # the batched path ran, once, with these sets
    assert ctx.handle.active_batch is None and ctx.handle.active == {}  # and was switched off after the forward
    emb = ctx.encoder([i["instruction"] for i in infos])
    x = torch.as_tensor(obs, dtype=torch.float32)
    with torch.no_grad():
        base = ctx.policy(x, emb).numpy()
        alone = []
        for i, w in enumerate(weights):
            with ctx.handle.fused(w):
                alone.append(ctx.policy(x[i : i + 1], emb[i : i + 1])[0].numpy())
    alone = np.stack(alone)
    np.testing.assert_allclose(controller.chunks, alone, rtol=1e-5, atol=1e-6)
    assert np.abs(alone - base).max() > 1e-4  # the memories do change the chunk: the comparison can fail
    for env in envs:
        env.close()


def test_same_records_whatever_the_workers(run_dir):
    jobs = _jobs(run_dir)
    one = run_jobs(jobs, LocalBackend(1), progress=False)
    two = run_jobs(jobs, LocalBackend(2), progress=False)
    assert _dicts(one) == _dicts(two)


def test_a_killed_worker_has_its_job_rerun(run_dir, tmp_path, monkeypatch):
    jobs = _jobs(run_dir)[:3]
    marker = tmp_path / "killed"
    monkeypatch.setenv(FAULT_ENV, f"{marker}:{jobs[2].key}:5")
    got = run_jobs(jobs, LocalBackend(2), progress=False)
    assert marker.read_text() == jobs[2].key  # the worker did die mid-job
    monkeypatch.delenv(FAULT_ENV)
    assert _dicts(got) == _dicts(run_jobs(jobs, LocalBackend(1), progress=False))


def test_checkpoints_resume_and_notice_changes(run_dir, tmp_path):
    jobs = _jobs(run_dir)[:3]
    st: dict = {}
    first = run_jobs(jobs, LocalBackend(1), checkpoint_dir=tmp_path, progress=False, stats=st)
    assert st["run"] == 3 and len(list(tmp_path.glob("*.json"))) == 3
    again = run_jobs(jobs, LocalBackend(1), checkpoint_dir=tmp_path, progress=False, stats=st)
    assert st["resumed"] == 3 and st["run"] == 0 and _dicts(again) == _dicts(first)
    # a corrupt checkpoint re-runs that job only; fresh re-runs all
    victim = tmp_path / f"{jobs[0].key}.json"
    victim.write_text("{not json")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        run_jobs(jobs, LocalBackend(1), checkpoint_dir=tmp_path, progress=False, stats=st)
    assert st["run"] == 1
    run_jobs(jobs, LocalBackend(1), checkpoint_dir=tmp_path, fresh=True, progress=False, stats=st)
    assert st["run"] == 3


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """A real local Ray instance (2 CPUs), started by the backend and shut down after the module."""
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    yield ray, tmp_path_factory.mktemp("ray") / "killed"
    ray.shutdown()


def test_ray_gives_the_local_records_bit_for_bit_and_reruns_a_killed_task(run_dir, ray_cluster, tmp_path):
    import os

    ray, marker = ray_cluster
    jobs = _jobs(run_dir)
    os.environ[FAULT_ENV] = f"{marker}:{jobs[3].key}:9"  # before ray.init: the raylet inherits it
    backend = RayBackend(num_cpus=2)
    st: dict = {}
    on_ray = run_jobs(jobs, backend, checkpoint_dir=tmp_path / "ckpt", progress=False, stats=st)
    assert marker.read_text() == jobs[3].key  # a Ray worker was killed mid-job, and the task re-ran
    os.environ.pop(FAULT_ENV)
    local = run_jobs(jobs, LocalBackend(1), progress=False)
    assert _dicts(on_ray) == _dicts(local)
    # checkpoints written on Ray resume on the local backend
    resumed = run_jobs(jobs, LocalBackend(1), checkpoint_dir=tmp_path / "ckpt", progress=False, stats=st)
    assert st["resumed"] == len(jobs) and _dicts(resumed) == _dicts(local)
    assert np.isfinite([r.reward for r in on_ray]).all()


def test_a_gated_row_loads_its_frozen_gate_and_falls_back_to_the_base(run_dir):
    """Method(gate=name) reads <run>/gates/<name>.json; a gate that closes everything runs the base."""
    import shutil
    from pathlib import Path

    from vlapro_envs.policies.gate import RetrievalGate

    gates = Path(run_dir) / "gates"
    gates.mkdir(exist_ok=True)
    try:
        RetrievalGate(min_score=2.0).save(gates / "closed.json")  # no eq. 4 score reaches 2: every chunk gated
        opts = (("embedder", "hash"),)
        gated = run_job(Job(Method("vlapro", extractor="oracle", k=2, gate="closed"), "push-wall", SEEDS, 0, run_dir,
                            max_steps=24, options=opts))
        base = run_job(Job(Method("base"), "push-wall", SEEDS, 0, run_dir, max_steps=24, options=opts))
        assert all(q[4] for r in gated for q in r.extra["queries"])  # every boundary says gated
        assert [(r.success, r.steps) for r in gated] == [(r.success, r.steps) for r in base]
    finally:
        shutil.rmtree(gates)


def test_a_left_out_memory_is_never_retrieved_and_the_gate_features_are_logged(run_dir):
    """Option exclude=T: the bank less T's memory (as an unseen task finds it); gate_features: what a gate reads."""
    opts = (("embedder", "hash"), ("exclude", "push"), ("gate_features", True), ("source", "push"))
    recs = run_job(Job(Method("vlapro", extractor="oracle", k=1), "push", SEEDS, 0, run_dir, max_steps=24, options=opts))
    queries = [q for r in recs for q in r.extra["queries"]]
    assert queries and all(q[1] == ["reach"] for q in queries)  # only the other memory is left to retrieve
    assert all(q[3] is None for q in queries)  # the source (the task itself) is not in the bank it searched
    for q in queries:
        f = q[5]
        assert set(f) == {"score", "margin", "action_agreement"} and f["margin"] == f["score"]  # one memory: s2 = 0
        assert q[4] is False  # the always-open gate opens every chunk


def test_fit_gates_saves_a_frozen_gate_from_seen_tasks_that_a_gated_row_then_reads(run_dir, tmp_path):
    import shutil
    from pathlib import Path

    from vlapro_envs.experiments.engine import gate_path
    from vlapro_envs.experiments.gating import episode_gate_name, fit_gates
    from vlapro_envs.policies.gate import GateError, RetrievalGate

    name = episode_gate_name("oracle", 1)  # the former fit (an ablation); the gated rows' is tests/test_gate_learns.py
    try:
        rep = fit_gates([(0, run_dir)], ["reach", "push"], extractors=["oracle"], k=1, trials=2, max_steps=24,
                        embedder="hash", backend=LocalBackend(1), checkpoint_dir=tmp_path / "ck")
        gate = RetrievalGate.load(gate_path(run_dir, name))
        assert gate.fitted_on == ("push", "reach") and rep["gates"]["0"][name] == gate.to_dict()
        assert gate.report["samples"] == 2 * 2 * 3  # 2 tasks x 2 episodes x 3 chunk boundaries
        assert set(rep["success"]["0"]) == {"base", "vlapro[oracle,k=1]"}
        # writing the gate leaves the other jobs' checkpoints valid: a re-fit resumes every rollout
        st: dict = {}
        from vlapro_envs.experiments.gating import gate_jobs

        jobs = gate_jobs([(0, run_dir)], ["reach", "push"], extractors=["oracle"], k=1, seeds=(2000, 2001),
                         max_steps=24, embedder="hash")
        run_jobs(jobs, LocalBackend(1), checkpoint_dir=tmp_path / "ck", progress=False, stats=st)
        assert st["resumed"] == len(jobs)
        gated = run_job(Job(Method("vlapro", extractor="oracle", k=1, gate=name), "push-wall", SEEDS, 0, run_dir,
                            max_steps=24, options=(("embedder", "hash"),)))
        from vlapro_envs.policies.gate import GateFeatures

        for q in (q for r in gated for q in r.extra["queries"]):  # each boundary: gated iff the frozen gate closes
            assert q[4] == (not gate.opens(GateFeatures(**q[5])))
        with pytest.raises(GateError, match="not seen tasks"):
            from vlapro_envs.policies.gate import GateFeatures, GateSample, fit_gate

            fit_gate([GateSample("push-wall", GateFeatures(1.0, 0.5, True), 1.0)], seen_tasks=["reach", "push"])
    finally:
        shutil.rmtree(Path(run_dir) / "gates", ignore_errors=True)


def test_env_pools_are_bounded_by_count_and_cost(monkeypatch):
    """Pools of the most recent keys are kept; fewer when they would hold more than POOL_COST_KEPT."""
    from vlapro_envs.experiments import engine_episodes as engine

    assert engine._env_cost({"obs_mode": "state+pixels"}) == engine.PIXEL_ENV_COST > engine._env_cost({}) == 1
    monkeypatch.setattr(engine, "POOL_COST_KEPT", 5)
    cache: dict = {}
    a = [engine.pooled_env(cache, "VLAPro/reach-v0", i, max_steps=10) for i in range(3)]
    assert engine.pooled_env(cache, "VLAPro/reach-v0", 1, max_steps=10) is a[1]  # reused
    b = [engine.pooled_env(cache, "VLAPro/reach-v0", i, max_steps=20) for i in range(2)]
    assert len(cache[("env-pool-order",)]) == 2  # 3 + 2 envs: within the cost
    engine.pooled_env(cache, "VLAPro/reach-v0", 2, max_steps=20)  # a sixth env: the oldest pool goes
    assert cache[("env-pool-order",)] == [("env-pool", "VLAPro/reach-v0", 20, ())]
    assert engine.pooled_env(cache, "VLAPro/reach-v0", 0, max_steps=20) is b[0]
    assert engine.pooled_env(cache, "VLAPro/reach-v0", 0, max_steps=10) is not a[0]  # closed, made again


def test_an_env_that_renders_its_rgbd_sensor_costs_as_a_pixel_env(monkeypatch):
    """A job under a perception backbone renders each env's RGB-D sensor (render_rgbd): its pool counts the env
    as rendering, when the caller says so (sensor=True) and once the env holds the sensor's GL context."""
    from vlapro_envs.experiments import engine_episodes as engine

    assert engine._env_cost({}, sensor=True) == engine.PIXEL_ENV_COST
    assert engine._env_cost({"obs_mode": "state+pixels"}, sensor=True) == 2 * engine.PIXEL_ENV_COST - 1
    monkeypatch.setattr(engine, "POOL_COST_KEPT", 2 * engine.PIXEL_ENV_COST)
    cache: dict = {}
    a = [engine.pooled_env(cache, "VLAPro/reach-v0", i, max_steps=10) for i in range(2)]
    assert [env.unwrapped.open_renderers for env in a] == [0, 0]
    for env in a:  # what PerceivedStateWrapper does at each step
        env.reset(seed=0)
        env.unwrapped.render_rgbd(128, 128)
    assert [env.unwrapped.open_renderers for env in a] == [1, 1]
    engine.pooled_env(cache, "VLAPro/reach-v0", 0, max_steps=20)  # 2 sensor envs and a state env: over the cost
    assert cache[("env-pool-order",)] == [("env-pool", "VLAPro/reach-v0", 20, ())]
    assert a[0].unwrapped.open_renderers == 0  # closed
    cache = {}  # declared before any render: the sensor pool's envs count from the start
    [engine.pooled_env(cache, "VLAPro/reach-v0", i, max_steps=10) for i in range(2)]
    b = [engine.pooled_env(cache, "VLAPro/reach-v0", i, max_steps=20, sensor=True) for i in range(2)]
    assert cache[("env-pool-order",)] == [("env-pool", "VLAPro/reach-v0", 20, ())]  # 2 + 4 + 4 > 8: the state pool went
    assert not hasattr(b[0].unwrapped, "sensor") and b[0].unwrapped.open_renderers == 0  # not an env setting
    for env in b:
        env.close()
