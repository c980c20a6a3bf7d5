"""BehaviorVLA from perceived state, nothing privileged (issue 37, items 4-5): the state table's models on a backbone.

A *state* BehaviorVLA model (state VBE, whose retrieval query reads the first state; state flow) trained on demos
replayed through a perception backbone (`perceive_demos`, ``privileged="zero"``) and evaluated with job options
``perception`` / ``privileged="zero"`` (`perceived_options`) reads only what `PerceivedStateWrapper` gives: the
backbone's object and goal read from the RGB-D frame, proprioception, zeros elsewhere. The probe, in the style of
`test_no_privileged.py`: the same frame (the sensor patched to return one fixed frame) and the same proprioception,
the object moved and turned in the simulator alone, give the same retrieval (bank rows, weights, fused prototype)
and the same first actions on the engine's own env; without the wrapper, or with ``privileged="keep"``, the probe
sees the difference (it can fail).

A tiny untrained backbone (`perception_support.tiny_backbone`), two demos of two tasks, a few training steps.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from perception_support import ENV, tiny_backbone  # noqa: E402
from pipeline_support import HASH  # noqa: E402
from vlapro_envs.experiments.behavior import (BehaviorBuildError, build_behavior, build_behavior_method,  # noqa: E402
                                              demos_observation, load_training_demos)
from vlapro_envs.experiments.behavior_cells import cell_jobs, perceived_options, run_cells  # noqa: E402
from vlapro_envs.experiments.demo_perceive import perceive_demos  # noqa: E402
from vlapro_envs.experiments.engine import Job, LocalBackend, Method, run_job  # noqa: E402
from vlapro_envs.policies.base import InstructionEncoder  # noqa: E402
from vlapro_envs.policies.behavior_config import BehaviorVLAConfig  # noqa: E402
from vlapro_envs.policies.online_prior import OnlinePrior  # noqa: E402
from vlapro_envs.policies.perception import save_perception  # noqa: E402
from vlapro_envs.policies.stage1 import Stage1Config  # noqa: E402
from vlapro_envs.policies.vbe import VBEConfig  # noqa: E402
from vlapro_envs.wrappers import PerceivedStateWrapper  # noqa: E402
from vlapro_envs.wrappers.perceived_state import PRIVILEGED_SLOTS  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
EMBED = InstructionEncoder(HASH)
TASKS = ("pick-place", "push")
SEED = 3  # the probe's episode seed


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """State demos, the same demos perceived by a tiny backbone, and a state VBE model + flow trained on the latter."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("bvla-perceived")
    load_training_demos(TASKS, root / "demos", 2, progress=False)  # the simulator's state
    backbone = tiny_backbone(seed=4)
    save_perception(backbone, root / "backbone")
    perceive_demos(TASKS, root / "demos", root / "perceived", perception=root / "backbone", progress=False)
    demos = load_training_demos(TASKS, root / "perceived", 2, perceived=True, progress=False)
    s1 = Stage1Config(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2), steps=4, batch_size=4, head_hidden=16,
                      head_out=8, query_hidden=16)
    tiny = dict(steps=4, batch_size=32, flow_hidden=32, flow_layers=1, pbd_hidden=16, K=2, euler_steps=2)
    cfgs = {"behaviorvla": BehaviorVLAConfig(use_vbe=True, use_pbd=True, **tiny),
            "flow": BehaviorVLAConfig(use_vbe=False, use_pbd=False, **tiny)}
    build_behavior(demos, root / "run" / "seed_0", seed=0, embed=EMBED, stage1=s1, configs=cfgs, progress=False)
    return root, backbone, demos


def _job(root, config="behaviorvla", options=None, max_steps=8):
    opts = perceived_options(root / "backbone") if options is None else options
    return Job(Method("behaviorvla", params=(("config", config),)), "pick-place", (SEED,), 0,
               str(root / "run" / "seed_0" / config), max_steps, options=(("embedder", "hash"), *opts))


def _fixed_frame(env, monkeypatch, size=64):
    """The env's sensor patched to return its reset frame of episode :data:`SEED` from now on."""
    env.reset(seed=SEED)
    frame = env.unwrapped.render_rgbd(size, size)
    monkeypatch.setattr(env.unwrapped, "render_rgbd", lambda *a, **k: frame)


def _move_object(env):
    """Move the object 8 cm and turn it about z in the simulator alone; the raw Meta-World observation after it."""
    mw = env.unwrapped.unwrapped_metaworld
    qpos = mw.data.qpos.copy()
    qpos[9:12] += np.array([0.08, -0.05, 0.0])  # the object's free joint: moved
    qpos[12:16] = np.array([np.cos(0.4), 0.0, 0.0, np.sin(0.4)])  # and turned
    mw.set_state(qpos, mw.data.qvel.copy())
    mujoco.mj_forward(mw.model, mw.data)
    return np.asarray(mw._get_obs(), np.float32)


def _pair(env, wrapped):
    """The observations before and after :func:`_move_object`, as the policy gets them, and the reset's info."""
    a, info = env.reset(seed=SEED)
    before = np.asarray(env.unwrapped.unwrapped_metaworld._get_obs(), np.float32)
    raw = _move_object(env)
    b = env.observation(raw) if wrapped else raw
    assert np.linalg.norm(raw[4:7] - before[4:7]) > 0.05 and np.abs(raw[7:11] - before[7:11]).max() > 0.1
    np.testing.assert_array_equal(raw[:4], before[:4])  # the same proprioception
    return np.asarray(a, np.float32), np.asarray(b, np.float32), info


def _act(ctrl, obs, info):
    """What the controller does from one first observation: retrieval (rows' tasks, weights, fused prototype) and
    the first ``replan`` actions (the flow's noise seeded by the episode seed)."""
    ctrl.reset(obs[None], [info])
    online = ctrl.policy.online
    out = {"retrieved": online.retrieved,
           **{k: None if getattr(online, k) is None else getattr(online, k).numpy().copy() for k in ("weights", "z_proto")}}
    out["actions"] = np.stack([ctrl.act(obs[None], [info], np.ones(1, bool)) for _ in range(ctrl.policy.model.replan)])
    return out


def _same(a, b):
    return a["retrieved"] == b["retrieved"] and all(np.array_equal(a[k], b[k]) for k in ("weights", "z_proto", "actions"))


def test_the_demos_are_perceived_and_a_perceived_build_refuses_others(built):
    root, _, demos = built
    block = demos_observation(TASKS, root / "perceived", perceived=True)
    assert block["kind"] == "perceived" and block["privileged"] == "zero"
    assert all(not np.asarray(e.observations)[:, list(PRIVILEGED_SLOTS)].any() for e in demos)
    with pytest.raises(BehaviorBuildError, match="not a perceived state"):
        load_training_demos(TASKS, root / "demos", 2, perceived=True, progress=False)
    with pytest.raises(BehaviorBuildError, match="holds no demos"):  # refused, never recorded as state demos there
        load_training_demos(["reach"], root / "perceived", 2, perceived=True, progress=False)
    assert not (root / "perceived" / "vlapro" / "reach").exists()
    with pytest.raises(BehaviorBuildError, match="not frames"):
        load_training_demos(TASKS, root / "perceived", 2, perceived=True, pixels=True, progress=False)


def test_the_job_env_is_the_zeroing_wrapper_and_the_model_reads_only_it(built, monkeypatch):
    root, _, _ = built
    ctrl, make = build_behavior_method(_job(root), {})
    env = make(0)
    assert isinstance(env, PerceivedStateWrapper) and env.privileged == "zero" and make(0) is env
    # the model's state-reading parts (a state VBE, its query, the flow) read the observation: the wrapper's
    assert set(ctrl.policy.model.privileged_inputs) == {"vbe", "retrieval", "flow"}
    seen = []
    real = OnlinePrior.begin

    def spy(self, obs0, *args, **kwargs):
        seen.append(np.array(obs0, copy=True))
        return real(self, obs0, *args, **kwargs)

    monkeypatch.setattr(OnlinePrior, "begin", spy)
    (rec,) = run_job(_job(root))
    assert len(rec.extra["perceived_mean_abs_error"]) == 6 and rec.extra["perceived_slots"] == [4, 5, 6, 36, 37, 38]
    ref = PerceivedStateWrapper(gym.make(ENV), tiny_backbone(seed=4), privileged="zero")
    perceived, _ = ref.reset(seed=SEED)
    true, _ = gym.make(ENV).reset(seed=SEED)
    ref.close()
    np.testing.assert_array_equal(seen[0][0], perceived)  # eq. 6's query state is the perceived first state
    assert np.abs(seen[0][0][4:7] - true[4:7]).max() > 1e-3 and not seen[0][0][list(PRIVILEGED_SLOTS)].any()


def test_retrieval_and_actions_ignore_the_object_moved_in_the_simulator_alone(built, monkeypatch):
    root, _, _ = built
    ctrl, make = build_behavior_method(_job(root), {})
    env = make(0)
    _fixed_frame(env, monkeypatch)
    a, b, info = _pair(env, wrapped=True)
    np.testing.assert_array_equal(a, b)  # every slot
    got = _act(ctrl, a, info)
    assert got["retrieved"] and got["retrieved"][0] and _same(got, _act(ctrl, b, info))
    flow, _ = build_behavior_method(_job(root, "flow"), {})  # the VBE-free twin: its actions too
    assert _same(_act(flow, a, info), _act(flow, b, info))


def test_the_probe_sees_the_object_without_the_wrapper_or_with_its_quaternion_kept(built, monkeypatch):
    root, backbone, _ = built
    ctrl, make = build_behavior_method(_job(root), {})
    base = make(0).env  # the pooled suite env under the wrapper
    a, b, info = _pair(base, wrapped=False)  # the simulator's state: the object moved and turned
    got_a, got_b = _act(ctrl, a, info), _act(ctrl, b, info)
    assert not np.array_equal(got_a["weights"], got_b["weights"]) and not np.array_equal(got_a["actions"],
                                                                                         got_b["actions"])
    keep = PerceivedStateWrapper(base, backbone, privileged="keep")
    _fixed_frame(keep, monkeypatch)
    a, b, info = _pair(keep, wrapped=True)
    np.testing.assert_array_equal(a[[4, 5, 6, 36, 37, 38]], b[[4, 5, 6, 36, 37, 38]])  # the frame is the same
    assert np.abs(a[7:11] - b[7:11]).max() > 0.1  # the kept quaternion shows the turn
    got_a, got_b = _act(ctrl, a, info), _act(ctrl, b, info)
    assert not np.array_equal(got_a["weights"], got_b["weights"]) and not np.array_equal(got_a["actions"],
                                                                                         got_b["actions"])


def test_perceived_cells_are_their_own_jobs_and_report_the_readings(built, tmp_path):
    root, _, _ = built
    (plain,) = cell_jobs(root / "run", [0], ["flow"], ["pick-place"], [1.0], [5], 1, max_steps=5)
    (seen,) = cell_jobs(root / "run", [0], ["flow"], ["pick-place"], [1.0], [5], 1, max_steps=5,
                        options=(("embedder", "hash"), *perceived_options(root / "backbone")))
    assert seen["job"].option("privileged") == "zero" and seen["job"].option("perception") == str(root / "backbone")
    assert seen["job"].key != plain["job"].key  # checkpointed apart from the simulator-state cell
    assert perceived_options("default") == (("perception", "default"), ("privileged", "zero"))
    (res,) = run_cells([seen], LocalBackend(1), tmp_path / "cells")
    assert res["perceived"]["slots"] == [4, 5, 6, 36, 37, 38] and len(res["perceived"]["mean_abs_error"]) == 6
    with pytest.raises(BehaviorBuildError, match="needs option perception"):
        build_behavior_method(_job(root, options=(("privileged", "zero"),)), {})


def test_one_seed_differences_get_the_paired_episode_bootstrap():
    from vlapro_envs.experiments.behavior_cells import ONE_SEED_CI, versus

    rows = {"flow": {"a": {"flags": {0: [1, 0, 0, 0]}}, "b": {"flags": {0: [0, 0, 1, 0]}}},
            "flow+vbe": {"a": {"flags": {0: [1, 1, 1, 0]}}, "b": {"flags": {0: [0, 0, 1, 1]}}}}
    (d,) = versus(rows, ["a", "b"], [0]).values()
    assert d["ci"] == ONE_SEED_CI and d["diff"] == pytest.approx(0.375)
    assert d["diff_ci95"][0] < 0.375 < d["diff_ci95"][1]  # not the point interval rliable gives one run
    three = {n: {t: {"flags": {s: r[t]["flags"][0] for s in (0, 1, 2)}} for t in r} for n, r in rows.items()}
    assert "ci" not in versus(three, ["a", "b"], [0, 1, 2])["flow+vbe"]  # several seeds: rliable's, as before
