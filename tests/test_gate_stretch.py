"""The gate's credit over a memory stretch (memories on for m chunks from the credited one, then the base):
the stretch continuation reproduces the trunk when it runs to the end, m=1 is the credit as it was,
a memory that helps only over several chunks gets credit from a stretch and none from one chunk,
and a bad stretch is refused by name."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import vlapro_envs

from gate_support import drive_credit_job as _drive
from pipeline_support import tiny_pipeline

TASK, STEPS = "push", 40  # 5 chunks of 8 on the tiny pipeline


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.experiments.pipeline import build
    from vlapro_envs.memory.embedders import ExactMatchEmbedder

    root = tmp_path_factory.mktemp("gate_stretch")
    build(root, train_seeds=[0], config=tiny_pipeline(), embedder=ExactMatchEmbedder(),
          instruction_embedder=resolve_embedder("hash"), progress=False)
    return root / "seed_0"


def _job(run, *, task=TASK, extractor="oracle", seeds=(2000,), steps=STEPS, stretch=1, chunks=5, exclude=TASK):
    from vlapro_envs.experiments.engine import Job
    from vlapro_envs.experiments.gate_fit import STRETCH_END, credit_method

    opts = (("embedder", "hash"), ("exclude", exclude), ("source", exclude), ("credit_chunks", chunks), ("credit_seed", 0))
    if stretch != 1:
        opts += (("credit_stretch", STRETCH_END if stretch is None else stretch),)
    return Job(credit_method(extractor, 2), task, tuple(seeds), 0, str(run), steps, options=opts)


# -- (a) a stretch to the episode's end is the trunk itself ---------------------------------------------------


class _Counting:
    """An extractor whose answer depends on its episode state: the oracle's state, except at its 2nd and 3rd
    calls of the episode, where it answers the reach memory's own state (the count is rebound at reset and
    at every call, the extractors' convention). A continuation that moved the trunk's count, or lost its
    own, retrieves other memories first."""

    def __init__(self):
        from vlapro_envs.policies.oracle_extractor import OracleExtractor

        self.oracle, self.calls = OracleExtractor(), 0

    def reset(self, instruction):
        self.calls = 0

    def __call__(self, obs, info, history):
        from vlapro_envs.schema import ProceduralState

        self.calls += 1
        if self.calls in (2, 3):
            return ProceduralState("reach the goal", "reach", "other", "vertical", "center")
        return self.oracle(obs, info, history)


def _cache(run, extractor):
    """A worker cache whose run context (hash embedder, the run's own base) holds ``extractor`` as the oracle row's."""
    from vlapro_envs.experiments.methods import RunContext

    ctx = RunContext(str(run), "hash")
    ctx.extractors["oracle"] = extractor
    return {("run", str(run), "hash", None): ctx}


@pytest.mark.parametrize("extractor", ["oracle", "zero_shot", "counting"])
def test_a_stretch_to_the_end_reruns_the_trunk_exactly(tiny_run, extractor):
    """From every credited chunk, memories to the end (wrapper state and extractor copied) give the trunk's own
    rest of the episode: the same steps, the same summed reward bit for bit, the same success; and branching
    leaves the trunk as it was (the m=1 trunk, which copies no memory state, is the same episode)."""
    name, exclude = ("oracle", None) if extractor == "counting" else (extractor, TASK)  # both memories: weights vary
    make_cache = (lambda: _cache(tiny_run, _Counting())) if extractor == "counting" else dict
    job = _job(tiny_run, extractor=name, stretch=None, exclude=exclude)
    ctrl, rewards, success = _drive(job, make_cache())
    entries = {e["chunk"]: e for e in ctrl.credit[0]}
    n = len(rewards[0])
    assert set(entries) == {c for c in range(5) if 8 * c < n} and len(entries) >= 2
    for c, e in entries.items():
        start = 8 * c
        assert e["stretch"] is None and e["step"] == start
        assert e["memory"]["steps"] == n - start
        assert e["memory"]["reward"] == sum(rewards[0][start:])  # exact: every later chunk planned as the trunk did
        assert e["memory"]["success"] == success[0]
    # the stretch ran the extractor on copies: the trunk is the same episode as without stretches
    _, rewards1, success1 = _drive(_job(tiny_run, extractor=name, exclude=exclude), make_cache())
    assert rewards1 == rewards and success1 == success
    # and a stretch that is not the trunk: memories for 2 chunks, then the base, differs from it somewhere
    ctrl2, _, _ = _drive(_job(tiny_run, extractor=name, stretch=2, exclude=exclude), make_cache())
    e2 = {e["chunk"]: e for e in ctrl2.credit[0]}
    assert e2[0]["stretch"] == 2 and e2[0]["memory"]["reward"] != entries[0]["memory"]["reward"]


def test_the_memory_wrapper_state_round_trips(tiny_run):
    """episode_state / restore_episode_state carry H_<t, the step count, the chunk and its retrieval; a copy of the
    extractor moves on without moving the original."""
    import gymnasium as gym

    from vlapro_envs.experiments.gate_fit import copy_extractor
    from vlapro_envs.experiments.methods import RunContext
    from vlapro_envs.policies.zero_shot_extractor import ZeroShotExtractor
    from vlapro_envs.wrappers.memory import ProceduralMemoryWrapper
    from vlapro_envs.envstate import restore_episode, snapshot_episode
    from gymnasium.error import ResetNeeded

    ctx = RunContext(str(tiny_run), "hash")
    pristine = ZeroShotExtractor(ctx.embedder)
    make = lambda: gym.make("VLAPro/push-v0", max_episode_steps=40, terminate_on_success=True)  # noqa: E731
    import copy

    a = ProceduralMemoryWrapper(make(), ctx.bank, copy.copy(pristine), None, k=2, chunk_len=8)
    b = ProceduralMemoryWrapper(make(), ctx.bank, copy.copy(pristine), None, k=2, chunk_len=8)
    with pytest.raises(ResetNeeded):
        b.episode_state()
    a.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(16):
        a.step(rng.uniform(-1, 1, 4))
    state = a.episode_state()
    assert state["steps"] == 16 and state["chunk"] == 2 and len(state["history"]) >= 1
    restore_episode(b.env, snapshot_episode(a.env))
    b.restore_episode_state(state, copy_extractor(a.extractor, pristine))
    assert b.extractor is not a.extractor and b.extractor.embedder is pristine.embedder  # models shared, state copied
    assert b.extractor.view is not a.extractor.view and b.extractor.frames is not a.extractor.frames
    for act in rng.uniform(-1, 1, (24, 4)):
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4] and ra[4]["memory"] == rb[4]["memory"]
        if ra[2] or ra[3]:
            break
    assert a.history == b.history and a.extractor.stage == b.extractor.stage


# -- (b) m = 1 is the credit as it was ----------------------------------------------------------------------------


def test_stretch_one_keeps_the_earlier_signature_jobs_and_entries(tiny_run, tmp_path):
    """Saved gates and checkpoints of the fit before stretches stay valid: no new key in the signature, no new
    job option; and its entries are the one-chunk definition, recomputed here from the trunk's snapshots."""
    from vlapro_envs.envstate import restore_episode, snapshot_episode
    from vlapro_envs.experiments.engine_episodes import pooled_env
    from vlapro_envs.experiments.gate_fit import GateFitConfig, credit_jobs, fit_signature
    from vlapro_envs.experiments.methods import PolicyController

    # the signature a gate saved before stretches carries (the quick paper-track fit's report["fit"])
    earlier = {"chunks": 4, "continuation": None, "credit": "chunk", "embedder": "minilm", "episode_seed": 2000,
               "extractor": "oracle", "k": 2, "loto_base": True, "max_steps": 500, "method": "chunk-credit/1",
               "min_gap": 0.001, "seed": 0, "trials": 10}
    sig = dict(extractor="oracle", k=2, trials=10, seed=2000, max_steps=500, embedder="minilm")
    assert fit_signature(GateFitConfig(), **sig) == fit_signature(GateFitConfig(stretch=1), **sig) == earlier
    assert fit_signature(GateFitConfig(stretch=4), **sig) == {**earlier, "stretch": 4}
    assert fit_signature(GateFitConfig(stretch=None), **sig)["stretch"] is None
    kw = dict(extractors=["oracle"], k=2, seeds=(2000,), max_steps=24, embedder="hash")
    runs = [(0, tiny_run)]
    old = credit_jobs(runs, ["push"], config=GateFitConfig(loto_base=False), **kw)
    assert [j.key for j in old] == [j.key for j in credit_jobs(runs, ["push"], config=GateFitConfig(stretch=1, loto_base=False), **kw)]
    assert all("credit_stretch" not in dict(j.options) for j in old)
    four = credit_jobs(runs, ["push"], config=GateFitConfig(stretch=4, loto_base=False), **kw)
    assert dict(four[1].options)["credit_stretch"] == 4 and four[1].key != old[1].key and four[0].key == old[0].key
    assert dict(credit_jobs(runs, ["push"], config=GateFitConfig(stretch=None, loto_base=False), **kw)[1].options)[
        "credit_stretch"] == "end"

    # the entries: at each credited chunk, the trunk's chunk then the base, against the base throughout
    snaps = {}

    def keep(ctrl, envs, t, obs, active):
        if active[0]:
            snaps[t // ctrl.H] = (snapshot_episode(envs[0].env), ctrl.actions[0].copy(), obs[0].copy())

    job = _job(tiny_run)
    ctrl, rewards, _ = _drive(job, {}, keep)
    entries = ctrl.credit[0]
    assert len(entries) >= 2 and all("stretch" not in e for e in entries)
    env_id = vlapro_envs.get_task(TASK).env_id
    for e in entries:
        snap, chunk, x0 = snaps[e["chunk"]]
        cache = {}
        envs = [pooled_env(cache, env_id, r, max_steps=job.max_steps) for r in (0, 1)]
        for env in envs:
            restore_episode(env, snap)
        base = PolicyController(ctrl.ctx, job)
        base.kind, base.log = "base", False
        x = np.stack([x0, x0])
        info = [{"instruction": ctrl.instructions[0]}] * 2
        base.reset(x, info)
        out = [{"steps": 0, "reward": 0.0, "success": False} for _ in envs]
        live = np.ones(2, dtype=bool)
        while live.any():
            u = base.t
            a = base.act(x, info, live).copy()
            if u < base.H:
                a[0] = chunk[u]  # the memory continuation's one chunk: the trunk's own
            for r in np.flatnonzero(live):
                o, rew, term, trunc, inf = envs[r].step(a[r])
                x[r] = o
                out[r]["steps"] += 1
                out[r]["reward"] += float(rew)
                out[r]["success"] = out[r]["success"] or bool(inf.get("success"))
                if term or trunc or out[r]["steps"] >= e["limit"]:
                    live[r] = False
        for r, key in ((0, "memory"), (1, "base")):
            assert {k: e[key][k] for k in out[r]} == out[r], (e["chunk"], key)


# -- (c) a memory that helps only over several chunks -------------------------------------------------------------


class _Switch:
    """A stand-in fused-adapter handle: records, per sample of the next forward, whether a memory is fused."""

    def __init__(self):
        self.on: list[bool] | bool = False

    def activate(self, weights):
        self.on = bool(weights)

    def activate_batch(self, weights):
        self.on = [bool(w) for w in weights]

    def deactivate(self):
        self.on = False


class _ReachByMemory:
    """A policy whose memories drive the hand at full speed toward the goal (obs 36:39) and whose base holds still.

    Reach's goal is about 0.24 m away and success is within 0.05 m: full speed needs four chunks of 8
    steps in a row (step ~26), and one chunk of memory followed by the base stops short, by construction."""

    def __init__(self, config, switch):
        self.config, self.switch = config, switch

    def __call__(self, x, emb):
        n, H, A = x.shape[0], self.config.horizon, self.config.action_dim
        on = self.switch.on if isinstance(self.switch.on, list) else [self.switch.on] * n
        d = x[:, 36:39] - x[:, 0:3]
        step = d / d.norm(dim=1, keepdim=True)
        out = torch.zeros(n, H, A)
        for i in range(n):
            if on[i]:
                out[i, :, :3] = step[i]
        return out


def test_a_memory_that_needs_several_chunks_gets_credit_only_from_a_stretch(tiny_run):
    from vlapro_envs.experiments.gate_fit import chunk_credit
    from vlapro_envs.experiments.methods import RunContext

    def credits(stretch):
        ctx = RunContext(str(tiny_run), "hash")
        ctx.handle = _Switch()
        ctx.policy = _ReachByMemory(ctx.policy.config, ctx.handle)
        cache = {("run", str(tiny_run), "hash", None): ctx}
        job = _job(tiny_run, task="reach", exclude="reach", steps=80, chunks=10, seeds=(2000, 2001), stretch=stretch)
        ctrl, rewards, success = _drive(job, cache)
        assert all(success) and all(len(r) < 40 for r in rewards)  # the trunk (memories always on) reaches
        return [{e["chunk"]: chunk_credit(e, trunk_success=True) for e in per} for per in ctrl.credit]

    one, four = credits(1), credits(4)
    for m1, m4 in zip(one, four):
        assert set(m1) == set(m4) and {0, 1} <= set(m1)
        assert m1[0] == m1[1] == 0.0  # one chunk of memory, then the base: short of the goal, as the base alone
        assert m4[0] == m4[1] == 1.0  # four chunks in a row: reached
        assert sum(m4.values()) > sum(m1.values())


# -- (d) a bad stretch ------------------------------------------------------------------------------------------------


def test_a_bad_stretch_is_refused_by_name():
    from vlapro_envs.errors import ConfigError
    from vlapro_envs.experiments.cliargs import FlagValueError, pos_int_or_end as _stretch
    from vlapro_envs.experiments.gate_fit import GateFitConfig, GateFitError

    for bad in (0, -1, 1.5, 2.0, "4", True):
        with pytest.raises(GateFitError, match=r"GateFitConfig.stretch must be an int >= 1 .* or None") as err:
            GateFitConfig(stretch=bad)
        assert isinstance(err.value, ConfigError) and err.value.field == "GateFitConfig.stretch"
    assert GateFitConfig(stretch=None).stretch is None and GateFitConfig(stretch=np.int64(3)).stretch == 3
    c = GateFitConfig(stretch=4)
    assert GateFitConfig.from_dict(c.to_dict()) == c and GateFitConfig.from_dict(GateFitConfig().to_dict()) == GateFitConfig()
    assert _stretch("end") is None and _stretch("4") == 4
    for bad in ("0", "x", "1.5"):
        with pytest.raises(FlagValueError, match="neither an int >= 1"):
            _stretch(bad)


def test_the_stretch_flag_reaches_the_config():
    from vlapro_envs.experiments.cli import main
    from vlapro_envs.experiments.gate_fit import GateFitConfig

    import vlapro_envs.experiments.cli as cli

    seen = {}
    real, cli._cmd_eval = cli._cmd_eval, lambda args: seen.setdefault("args", args) and 0
    try:
        for flags, want in (((), 1), (("--gate-stretch", "6"), 6), (("--gate-stretch", "end"), None)):
            seen.clear()
            main(["eval", "--root", "r", *flags])
            assert cli.eval_config(seen["args"]).gate_fit == GateFitConfig(stretch=want)
    finally:
        cli._cmd_eval = real
