"""BehaviorVLA on the suite's envs: demos -> build -> batched rollouts (tiny models, real MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from behavior_support import hand_rollout
from pipeline_support import HASH
from vlapro_envs.policies.base import InstructionEncoder
from vlapro_envs.policies.behavior_config import ABLATIONS, BehaviorVLAConfig
from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy
from vlapro_envs.policies.behavior_vla import load_behavior_vla
from vlapro_envs.policies.stage1 import Stage1Config
from vlapro_envs.policies.vbe import VBEConfig
from vlapro_envs.errors import VLAProError
from vlapro_envs.experiments.behavior import (BEHAVIOR_BANKS, BEHAVIOR_SEEN, BEHAVIOR_SEEN_WIDE, BEHAVIOR_UNSEEN,
                                              BehaviorBuildError, build_behavior, load_training_demos, rollout_success,
                                              training_tasks)
from vlapro_envs.experiments.engine import Job, Method, run_job

EMBED = InstructionEncoder(HASH)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("bvla")
    demos = load_training_demos(["reach", "push"], root / "demos", 2, progress=False)
    s1 = Stage1Config(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2), steps=4, batch_size=4, head_hidden=16,
                      head_out=8, query_hidden=16)
    cfgs = {n: BehaviorVLAConfig(use_vbe=v, use_pbd=p, steps=4, batch_size=32, flow_hidden=32, flow_layers=1,
                                 pbd_hidden=16, context_dim=16, context_hidden=16, K=2, euler_steps=2)
            for n, (v, p) in ABLATIONS.items()}
    out = build_behavior(demos, root / "run", seed=3, embed=EMBED, stage1=s1, configs=cfgs, progress=False)
    return root, demos, out


def test_training_banks_resolve_and_keep_the_unseen_tasks_out():
    from vlapro_envs.catalog import list_families

    assert training_tasks("relational") == BEHAVIOR_SEEN and training_tasks("wide") == BEHAVIOR_SEEN_WIDE
    assert len(BEHAVIOR_SEEN_WIDE) == len(set(BEHAVIOR_SEEN_WIDE)) == 21
    fam = list_families()  # the wide bank: the 8, then every seen / pretraining task of three families
    extra = {t for f in ("pick_place", "push", "reach") for split in ("seen", "pretrain") for t in fam[f].get(split, [])}
    assert set(BEHAVIOR_SEEN_WIDE) == set(BEHAVIOR_SEEN) | extra
    for bank in BEHAVIOR_BANKS.values():
        assert not set(bank) & set(BEHAVIOR_UNSEEN)
    assert training_tasks(" push, reach ") == ("push", "reach") == training_tasks(["push", "reach"])
    assert training_tasks(["wide"]) == BEHAVIOR_SEEN_WIDE  # the CLI's --tasks wide
    assert training_tasks(["push", "block-place-left"], allow_unseen=True) == ("push", "block-place-left")
    with pytest.raises(BehaviorBuildError, match="unknown task 'pushh'.*give a bank: relational, wide"):
        training_tasks("push,pushh")
    with pytest.raises(BehaviorBuildError, match="name push more than once"):
        training_tasks("push,reach,push")
    with pytest.raises(BehaviorBuildError, match="block-place-left are the unseen tasks"):
        training_tasks(["push", "block-place-left"])
    with pytest.raises(BehaviorBuildError, match="give a bank"):
        training_tasks(" , ")
    with pytest.raises(BehaviorBuildError, match="lack pick-place, which the evaluation reads"):
        training_tasks("push", must_include=["push", "pick-place"])


def test_demos_are_recorded_once_and_counted(built, tmp_path):
    root, demos, _ = built
    assert len(demos) == 4 and {d.task for d in demos} == {"reach", "push"}
    with pytest.raises(BehaviorBuildError, match="holds 2 episodes, 3 were asked"):
        load_training_demos(["reach"], root / "demos", 3, progress=False)


def test_build_trains_and_saves_every_ablation(built):
    root, _, out = built
    assert set(out["models"]) == set(ABLATIONS)
    assert len(out["bank"]) == 4
    for name, model in out["models"].items():
        assert model.config.seed == 3
        back = load_behavior_vla(root / "run" / name)
        assert back.config == model.config


def test_rollouts_are_seeded_per_episode_whatever_the_batch(built):
    root, _, _ = built
    run = root / "run" / "behaviorvla"
    seeds = (0, 1, 2)
    job = lambda s: Job(Method("behaviorvla"), "reach", s, 3, str(run), 12, options=(("embedder", "hash"),))  # noqa: E731
    together = run_job(job(seeds))
    alone = [run_job(job((s,)))[0] for s in seeds]
    assert [r.seed for r in together] == list(seeds)
    for a, b in zip(together, alone):
        assert (a.success, a.steps) == (b.success, b.steps)
        assert abs(a.reward - b.reward) < 1e-3 * max(1.0, abs(b.reward))  # batched matmuls may round differently
    assert rollout_success(run, "reach", [0, 1], max_steps=12, embedder="hash") == [r.success for r in together[:2]]


def test_rollout_arguments_are_checked(built):
    root, _, _ = built
    with pytest.raises(VLAProError, match="seeds"):
        rollout_success(root / "run" / "flow", "reach", [], embedder="hash")
    with pytest.raises(VLAProError, match="max_steps"):
        rollout_success(root / "run" / "flow", "reach", [0], max_steps=True, embedder="hash")


def test_cli_trains_saves_and_evaluates(tmp_path, capsys):
    from vlapro_envs.experiments.cli import main

    args = ["behavior", "--root", str(tmp_path), "--tasks", "reach", "--demos", "2", "--stage1-steps", "2",
            "--stage2-steps", "2"]
    assert main(args + ["--configs", "flow+pbd,behaviorvla", "--eval-episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "| behaviorvla |" in out and "| flow+pbd |" in out
    assert load_behavior_vla(tmp_path / "seed_0" / "behaviorvla").config.use_vbe
    assert main(args + ["--configs", "nope"]) == 2
    assert "--configs must be among" in capsys.readouterr().err
    bad = ["behavior", "--root", str(tmp_path), "--tasks", "widee"]
    assert main(bad) == 2 and "give a bank: relational, wide" in capsys.readouterr().err


@pytest.fixture(scope="module")
def pixel_model(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("bvla_px")
    demos = load_training_demos(["reach"], root / "demos", 2, pixels=True, progress=False)
    s1 = Stage1Config(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2, vision="pixels", cnn_width=4), steps=2,
                      batch_size=2, head_hidden=16, head_out=8, query_hidden=16)
    cfg = BehaviorVLAConfig(steps=2, batch_size=32, flow_hidden=32, flow_layers=1, pbd_hidden=16, K=2, euler_steps=2)
    out = build_behavior(demos, root / "run", seed=0, embed=EMBED, stage1=s1, configs={"behaviorvla": cfg},
                         progress=False)
    return root, out["models"]["behaviorvla"]


def test_pixel_vbe_runs_on_state_pixel_envs(pixel_model):
    root, model = pixel_model
    assert model.stage1.image_shape == (224, 224)
    load_training_demos(["push"], root / "state_demos", 1, progress=False)  # recorded without frames
    with pytest.raises(BehaviorBuildError, match="has no frames"):
        load_training_demos(["push"], root / "state_demos", 1, pixels=True, progress=False)
    run = root / "run" / "behaviorvla"
    flags = rollout_success(run, "reach", [0], max_steps=6, embedder="hash")
    (rec,) = run_job(Job(Method("behaviorvla"), "reach", (0,), 0, str(run.resolve()), 6, options=(("embedder", "hash"),)))
    # the engine's episode is the model stepped by hand on a 224x224 state+pixels env from the same seed
    hand = hand_rollout(model, EMBED, "reach", 0, 6, obs_mode="state+pixels", height=224, width=224)
    assert flags == [rec.success] == [hand["success"]]
    assert rec.steps == hand["steps"] and rec.reward == pytest.approx(hand["reward"], rel=1e-6)
    # and it reads the frame: the same seed in a randomised scene (same state, other pixels) acts otherwise
    shifted = hand_rollout(model, EMBED, "reach", 0, 6, obs_mode="state+pixels", height=224, width=224,
                           visual="randomized")
    assert np.abs(shifted["actions"] - hand["actions"]).max() > 1e-6
    back = load_behavior_vla(root / "run" / "behaviorvla")
    assert back.stage1.image_shape == (224, 224)
    with pytest.raises(BehaviorBuildError, match="holds 224x224 frames, 32x32 were asked"):
        load_training_demos(["reach"], root / "demos", 2, pixels=True, frame_size=32, progress=False)


def test_phase_prior_wrapper_reads_frames_for_a_pixel_vbe(pixel_model):
    import gymnasium as gym

    from vlapro_envs.wrappers import PhasePriorWrapper

    _, model = pixel_model
    with pytest.raises(ValueError, match="reads pixels"):
        PhasePriorWrapper(gym.make("VLAPro/reach-v0"), model, EMBED)
    env = PhasePriorWrapper(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", max_episode_steps=10), model, EMBED,
                            residual=True)
    inner = list(env.env.observation_space.spaces)
    assert sorted(inner) == ["pixels", "state"]
    assert list(env.observation_space.spaces) == [*inner, "z_phase", "prior_mean", "prior_scale"]
    obs, info = env.reset(seed=0)
    z0 = obs["z_phase"].copy()
    for _ in range(4):
        obs, *_ = env.step(np.zeros(4, np.float32))
    assert not np.allclose(obs["z_phase"], z0)  # the phase stepped from the new frame
    flat = PhasePriorWrapper(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", max_episode_steps=10), model,
                             EMBED, flat=True)
    o, _ = flat.reset(seed=0)
    assert o.shape == (39 + 16 + 4 + 4,)
    np.testing.assert_allclose(o[39:55], z0, atol=1e-6)
    env.close()
    flat.close()


def test_pixel_prior_runs_under_seeded_visual_randomisation(pixel_model):
    """Nothing assumes clean scenes: the suite's randomised visuals change the phase state the VBE reads and the
    retrieval (a pixel VBE's query reads the first frame, not the state), not the normalisation (pooled), and
    the same seed gives the same episode."""
    import gymnasium as gym

    from vlapro_envs.wrappers import PhasePriorWrapper

    _, model = pixel_model

    def run(**visual):
        env = gym.make("VLAPro/reach-v0", obs_mode="state+pixels", max_episode_steps=10, **visual)
        env = PhasePriorWrapper(env, model, EMBED)  # the same actions in both scenes
        obs, info = env.reset(seed=4)
        out = [(obs, info["phase_prior"])]
        for _ in range(5):
            obs, _, _, _, info = env.step(np.zeros(4, np.float32))
            out.append((obs, info["phase_prior"]))
        env.close()
        return out

    clean, shifted, again = run(), run(visual="randomized"), run(visual="randomized")
    for (a, ia), (b, ib), (c, _) in zip(clean, shifted, again):
        np.testing.assert_array_equal(b["z_phase"], c["z_phase"])  # same seed, same randomised episode
        np.testing.assert_array_equal(a["state"], b["state"])
        assert ia["tasks"] == ib["tasks"]  # both bank rows are reach demos
        assert ia["weights"] != ib["weights"]  # retrieval reads the first frame (issue 37: no state in the query)
        assert ia["normalized_by"] == ib["normalized_by"] == "pooled"
        assert not np.array_equal(a["pixels"], b["pixels"])
    assert not np.allclose(clean[-1][0]["z_phase"], shifted[-1][0]["z_phase"])  # the VBE reads the frames
    small = PhasePriorWrapper(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", height=64, width=64), model,
                              EMBED)
    with pytest.raises(ValueError, match="trained on"):
        small.reset(seed=0)


# ------------------------------------------------------------------------------- residual corrections on the engine
def _residual_rl(model, algo, max_steps=20, bound=None):
    import gymnasium as gym

    from vlapro_envs.catalog import get_task
    from vlapro_envs.policies.residual import make_residual_model
    from vlapro_envs.wrappers import PhasePriorWrapper

    env = PhasePriorWrapper(gym.make(get_task("reach").env_id, max_episode_steps=max_steps), model, EMBED,
                            residual=True, flat=True)
    kw = {"n_steps": 32, "batch_size": 32, "n_epochs": 1} if algo == "PPO" else {"batch_size": 16, "buffer_size": 200}
    return env, make_residual_model(env, algo, seed=0, policy_kwargs={"net_arch": [16, 16]}, bound=bound, **kw)


def _residual_job(run, correction=None, seeds=(0, 1)):
    opts = (("embedder", "hash"),) + ((("correction", str(correction)),) if correction is not None else ())
    return Job(Method("residual", params=(("guidance", 1.0),)), "reach", seeds, 3, str(run), 15, options=opts)


@pytest.mark.parametrize("algo,bound", [("PPO", None), ("SAC", None), ("SAC", 0.25)])
def test_a_saved_correction_acts_as_the_trained_model(built, tmp_path, algo, bound):
    from vlapro_envs.policies.residual import ResidualCorrection, save_correction

    root, _, out = built
    env, rl = _residual_rl(out["models"]["behaviorvla"], algo, bound=bound)
    rl.learn(64)
    path = save_correction(rl, tmp_path / "c")
    assert not any(p.suffix == ".pkl" or p.suffix == ".zip" for p in path.iterdir())
    back = ResidualCorrection.load(path)
    assert back.algo == algo and back.num_timesteps == rl.num_timesteps and back.meta["bound"] == bound
    obs = np.stack([env.reset(seed=s)[0] for s in range(3)])
    want = np.stack([rl.predict(o, deterministic=True)[0] for o in obs]) * (1.0 if bound is None else bound)
    if bound is not None:  # the env receives bound * a: no executed action moves by more than the bound
        assert np.abs(back.predict(obs)).max() <= bound + 1e-6
    assert np.abs(want).sum() > 0  # trained: the correction is no longer zero
    np.testing.assert_allclose(back.predict(obs), want, atol=1e-6)


def test_the_residual_engine_job_at_step_zero_is_the_prior_alone(built, tmp_path):
    from vlapro_envs.policies.residual import save_correction

    root, _, out = built
    run = root / "run" / "behaviorvla"
    _, rl = _residual_rl(out["models"]["behaviorvla"], "SAC")
    zero = save_correction(rl, tmp_path / "zero")  # zero-initialised: no correction yet
    prior = run_job(_residual_job(run))
    at_zero = run_job(_residual_job(run, zero))
    assert [(r.steps, r.reward) for r in prior] == [(r.steps, r.reward) for r in at_zero]
    assert [(r.steps, r.reward) for r in run_job(_residual_job(run))] == [(r.steps, r.reward) for r in prior]
    rl.learn(64)
    moved = run_job(_residual_job(run, save_correction(rl, tmp_path / "moved")))
    assert [r.reward for r in moved] != [r.reward for r in prior]


def test_residual_corrections_refuse_bad_input(built, tmp_path):
    from vlapro_envs.checkpoint import CheckpointNotFoundError
    from vlapro_envs.policies.residual import ResidualCorrection, ResidualError, save_correction

    root, _, out = built
    env, rl = _residual_rl(out["models"]["behaviorvla"], "PPO")
    c = ResidualCorrection.load(save_correction(rl, tmp_path / "c"))
    with pytest.raises(ResidualError, match=r"shaped \(batch, \d+\), got \(3,\)"):
        c.predict(np.zeros(3, np.float32))
    with pytest.raises(CheckpointNotFoundError):
        ResidualCorrection.load(tmp_path / "nowhere")
    with pytest.raises(ResidualError, match="save_correction takes an SB3 PPO or SAC model"):
        save_correction(object(), tmp_path / "x")
    from vlapro_envs.policies.residual import make_residual_model

    odd = make_residual_model(env, "PPO", n_steps=32, batch_size=32, policy_kwargs={"activation_fn": torch.nn.ReLU})
    with pytest.raises(ResidualError, match="plain JSON values"):
        save_correction(odd, tmp_path / "y")
    assert not (tmp_path / "y").exists()
    from vlapro_envs.policies.residual import BoundedCorrection

    for bad in (0, -0.1, float("inf"), True):
        with pytest.raises(ResidualError, match="bound must be a finite number > 0"):
            BoundedCorrection(env, bad)
    with pytest.raises(BehaviorBuildError, match="run=<the prior's model folder>"):
        run_job(Job(Method("residual"), "reach", (0,), 3, None, 5))


def test_a_build_without_a_vbe_row_trains_no_stage1_and_the_same_flow(built, tmp_path):
    _, demos, out = built
    cfgs = {n: out["models"][n].config for n in ("flow", "flow+pbd")}
    alone = build_behavior(demos, tmp_path / "run", seed=3, embed=EMBED, configs=cfgs, progress=False)
    assert alone["stage1"] is None and alone["bank"] is None
    for n in cfgs:  # seeded by its config: the same weights as when trained after a stage 1
        for (k, a), (_, b) in zip(out["models"][n].state_dict().items(), alone["models"][n].state_dict().items()):
            assert torch.equal(a, b), (n, k)


def test_more_configurations_reuse_a_builds_vbe_and_bank(built):
    root, demos, out = built
    src = root / "run" / "behaviorvla"
    cfg = BehaviorVLAConfig(steps=4, batch_size=32, flow_hidden=32, flow_layers=1, pbd_hidden=16, context_dim=16,
                            context_hidden=16, K=2, euler_steps=2, prior_keep=0.8, detach_prior=True)
    more = build_behavior(demos, root / "run", seed=3, embed=EMBED, configs={"variant": cfg}, progress=False,
                          stage1_from=src)
    back = load_behavior_vla(root / "run" / "variant")
    orig = load_behavior_vla(src)
    assert back.config.prior_keep == 0.8 and back.config.detach_prior
    for (k, a), (_, b) in zip(orig.stage1.model.state_dict().items(), back.stage1.model.state_dict().items()):
        assert torch.equal(a, b), k
    assert torch.equal(orig.bank.prototypes, back.bank.prototypes) and orig.bank.tasks == back.bank.tasks
    assert set(more["models"]) == {"variant"}
    with pytest.raises(BehaviorBuildError, match="without a VBE"):
        build_behavior(demos, root / "run", seed=3, embed=EMBED, configs={"x": cfg}, progress=False,
                       stage1_from=root / "run" / "flow")


def test_phase_step_reads_the_executed_action(built):
    # eq. 7: every `replan` steps the policy's phase state advances on (O_t, a_{t-1}) with a_{t-1} the action it
    # executed; an OnlinePrior stepped by hand on the same observations and executed actions ends in the same state
    import gymnasium as gym

    from vlapro_envs.policies.online_prior import OnlinePrior

    root, _, _ = built
    model = load_behavior_vla(root / "run" / "behaviorvla")
    policy = BehaviorVLAPolicy(model, EMBED)
    env = gym.make("VLAPro/reach-v0", max_episode_steps=12)
    obs, info = env.reset(seed=0)
    instr = [info["instruction"]]
    policy.reset(obs[None], instr, seeds=[0])
    seen, steps = [], 3 * model.replan
    for t in range(steps):
        a = policy.act(obs[None])
        seen.append((obs[None], a))
        obs, *_ = env.step(a[0])
    env.close()

    def replay(feed):  # an OnlinePrior stepped by hand every `replan` steps, fed feed(t) as a_{t-1}
        ref = OnlinePrior(model, EMBED)
        ref.begin(seen[0][0], instr)
        for t in range(0, steps, model.replan):
            ref.observe(seen[t][0], None if t == 0 else feed(t))
        return ref._state.h + ref._state.inputs

    mine = policy.online._state.h + policy.online._state.inputs
    assert policy.online._state.t == steps // model.replan
    assert all(torch.equal(x, y) for x, y in zip(replay(lambda t: seen[t - 1][1]), mine))  # the executed action
    assert not all(torch.equal(x, y) for x, y in zip(replay(lambda t: np.zeros_like(seen[t - 1][1])), mine))


def test_phase_action_param_is_refused(built):
    root, _, _ = built
    with pytest.raises(BehaviorBuildError, match="phase_action is no longer taken"):
        run_job(Job(Method("behaviorvla", params=(("phase_action", "expert"),)), "reach", (0,), 3,
                    str(root / "run" / "behaviorvla"), 4, options=(("embedder", "hash"),)))
    assert not hasattr(BehaviorVLAPolicy, "previous_action")

def test_with_memory_adds_rows_built_as_the_training_rows(built):
    from vlapro_envs.policies.behavior_vla import with_memory

    root, demos, _ = built
    model = load_behavior_vla(root / "run" / "behaviorvla")
    n = len(model.bank)
    bigger = with_memory(model, demos[:1], EMBED)
    assert len(model.bank) == n and len(bigger.bank) == n + 1  # the model itself keeps its bank
    assert bigger.bank.tasks[-1] == demos[0].task and bigger.flow is model.flow  # weights shared
    # demos[0] is also the bank's first training row: the added row is built exactly as that one was
    torch.testing.assert_close(bigger.bank.prototypes[-1], model.bank.prototypes[0])
    torch.testing.assert_close(bigger.bank.keys[-1], model.bank.keys[0])
    only = with_memory(model, demos[:2], EMBED, replace=True)  # the bank holds these two rows and nothing else
    assert only.bank.tasks == [d.task for d in demos[:2]] and len(model.bank) == n
    torch.testing.assert_close(only.bank.prototypes, model.bank.prototypes[:2])
    with pytest.raises(TypeError, match="replace must be a bool"):
        with_memory(model, demos[:1], EMBED, replace="yes")
    with pytest.raises(Exception, match="needs a model with a VBE"):
        with_memory(load_behavior_vla(root / "run" / "flow+pbd"), demos[:1], EMBED)
    with pytest.raises(ValueError, match="at least one"):
        with_memory(model, [], EMBED)


def test_memory_demos_join_the_bank_on_the_engine(built):
    from vlapro_envs.experiments.behavior import build_behavior_method

    root, _, _ = built
    run = str(root / "run" / "behaviorvla")
    opts = (("embedder", "hash"), ("memory_root", str(root / "demos")))
    job = lambda n, run=run, opts=opts, more=(): Job(Method("behaviorvla", params=(("memory_demos", n), *more)),  # noqa: E731
                                                     "reach", (0, 1), 3, run, 6, options=opts)
    n = len(load_behavior_vla(run).bank)
    ctrl, _ = build_behavior_method(job(2), {})
    assert len(ctrl.policy.model.bank) == n + 2 and ctrl.policy.model.bank.tasks[-2:] == ["reach", "reach"]
    recs = run_job(job(2))
    assert all(len(r.extra["retrieved"]) == 2 for r in recs)  # K = 2 fused prototypes' tasks, logged per episode
    ctrl, _ = build_behavior_method(job(1, more=(("memory", "replace"),)), {})
    assert ctrl.policy.model.bank.tasks == ["reach"]  # alone: retrieval can only fuse the task's own demo
    assert all(r.extra["retrieved"] == ["reach"] for r in run_job(job(1, more=(("memory", "replace"),))))
    with pytest.raises(BehaviorBuildError, match="memory must be one of"):
        run_job(job(1, more=(("memory", "swap"),)))
    with pytest.raises(BehaviorBuildError, match="needs param memory_demos >= 1"):
        run_job(job(0, more=(("memory", "replace"),)))
    assert run_job(job(0))[0].extra["retrieved"] == run_job(Job(Method("behaviorvla"), "reach", (0, 1), 3, run, 6,
                                                                  options=opts))[0].extra["retrieved"]
    with pytest.raises(BehaviorBuildError, match="holds 2 episodes"):
        run_job(job(3))
    with pytest.raises(BehaviorBuildError, match="int >= 0"):
        run_job(job(-1))
    with pytest.raises(BehaviorBuildError, match="needs option memory_root"):
        run_job(job(1, opts=(("embedder", "hash"),)))
    with pytest.raises(BehaviorBuildError, match="no prototype bank"):
        run_job(job(1, run=str(root / "run" / "flow+pbd")))
