"""The pixel rows (issue 37, item 4): demos replayed through the backbone, policies trained on them, nothing privileged.

`perceive_demos` replays each recorded episode behind `PerceivedStateWrapper(privileged="zero")`; a build on those
demos records what it observed, and the evaluation runs its jobs behind the same wrapper. The probe of hidden state:
the same frame and proprioception, the object moved and turned in the simulator alone, give the same observation,
so the same action and the same retrieval, whatever the policy; with ``privileged="keep"`` the probe sees the turn.
"""

from __future__ import annotations

import json

import gymnasium as gym
import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from perception_support import ENV, tiny_backbone  # noqa: E402
from pipeline_support import HASH, tiny_pipeline  # noqa: E402
from vlapro_envs.experiments.demo_errors import DatasetExistsError, DemosArgumentError  # noqa: E402
from vlapro_envs.experiments.demo_perceive import ReplayMismatchError, perceive_demos  # noqa: E402
from vlapro_envs.experiments.demos import load_demos, record_demos  # noqa: E402
from vlapro_envs.policies.frame_shards import depth_to_mm  # noqa: E402
from vlapro_envs.policies.perception import save_perception  # noqa: E402
from vlapro_envs.rendering import crop_frame  # noqa: E402
from vlapro_envs.wrappers import PerceivedStateWrapper  # noqa: E402
from vlapro_envs.wrappers.perceived_state import PRIVILEGED_SLOTS  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
READ = [4, 5, 6, 36, 37, 38]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    record_demos("pick-place", 2, root, progress=False)
    model = tiny_backbone(seed=1)
    save_perception(model, root.parent / "backbone")
    return root, model, root.parent / "backbone"


def test_perceived_demos_are_the_recording_with_the_backbone_reading_the_frames(recorded, tmp_path):
    root, model, folder = recorded
    (row,) = perceive_demos(["pick-place"], root, tmp_path, perception=folder, visual=None, progress=False)
    assert not row.skipped_existing and row.episodes == 2 and set(row.median_error_cm) == {"obj", "goal"}
    src, got = load_demos("pick-place", root), load_demos("pick-place", tmp_path)
    for a, b in zip(src, got):
        assert (a.seed, a.instruction) == (b.seed, b.instruction)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.stages, b.stages)
        assert a.procedural_states == b.procedural_states
        np.testing.assert_array_equal(a.observations[:, :4], b.observations[:, :4])  # proprioception is the recording's
        np.testing.assert_array_equal(a.observations[:, 18:22], b.observations[:, 18:22])
        assert not b.observations[:, list(PRIVILEGED_SLOTS)].any()  # quaternion and second object zeroed
        assert np.abs(a.observations[:, READ] - b.observations[:, READ]).max() > 1e-3  # an untrained backbone's reading
    # the independent reference: the backbone's own reading of the env's sensor after reset(seed)
    env = gym.make(ENV)
    env.reset(seed=src[0].seed)
    rgb, depth = env.unwrapped.render_rgbd(64, 64)
    env.close()
    crop = model.config.geometry.crop
    pred = model.predict(crop_frame(rgb, crop)[None], crop_frame(depth_to_mm(depth), crop)[None])
    np.testing.assert_allclose(got[0].observations[0, 4:7], pred["obj"][0], atol=1e-6)
    np.testing.assert_allclose(got[0].observations[0, 36:39], pred["goal"][0], atol=1e-6)
    meta = json.loads((tmp_path / "vlapro/pick-place/expert-v0/data/metadata.json").read_text())
    obs = meta["vlapro"]["recording"]["observation"]
    assert obs["kind"] == "perceived" and obs["privileged"] == "zero" and obs["visual"] == [None]
    assert len(obs["perception_sha256"]) == 64


def test_a_rerun_keeps_the_dataset_and_other_settings_are_refused_unless_overwrite(recorded, tmp_path):
    root, _, folder = recorded
    perceive_demos(["pick-place"], root, tmp_path, perception=folder, visual=None, progress=False)
    (again,) = perceive_demos(["pick-place"], root, tmp_path, perception=folder, visual=None, progress=False)
    assert again.skipped_existing
    with pytest.raises(DatasetExistsError, match="overwrite"):
        perceive_demos(["pick-place"], root, tmp_path, perception=folder, visual="randomized", progress=False)
    clean = load_demos("pick-place", tmp_path)
    perceive_demos(["pick-place"], root, tmp_path, perception=folder, visual="randomized", overwrite=True, progress=False)
    shifted = load_demos("pick-place", tmp_path)
    assert np.abs(clean[0].observations[:, READ] - shifted[0].observations[:, READ]).max() > 1e-3  # other frames
    np.testing.assert_array_equal(clean[0].observations[:, :4], shifted[0].observations[:, :4])  # same physics


def test_a_recording_that_does_not_replay_is_refused(recorded, tmp_path, monkeypatch):
    root, _, folder = recorded
    from vlapro_envs.experiments import demo_load

    real = demo_load.load_demos

    def tampered(task, where=None):
        eps = real(task, where)
        eps[0].actions = eps[0].actions.copy()
        eps[0].actions[3] = -eps[0].actions[3]
        return eps

    monkeypatch.setattr(demo_load, "load_demos", tampered)
    with pytest.raises(ReplayMismatchError, match="step 4"):
        perceive_demos(["pick-place"], root, tmp_path, perception=folder, visual=None, progress=False)
    assert not (tmp_path / "vlapro/pick-place/expert-v0").exists()  # nothing half-written


def test_bad_arguments_are_refused(recorded, tmp_path):
    root, _, folder = recorded
    for kwargs, match in (({"privileged": "maybe"}, "privileged"), ({"visual": "sparkly"}, "visual"),
                          ({"visual": []}, "visual"), ({"perception": 3}, "perception")):
        with pytest.raises(DemosArgumentError, match=match):
            perceive_demos(["pick-place"], root, tmp_path, progress=False, **kwargs)
    with pytest.raises(DemosArgumentError, match="differ"):
        perceive_demos(["pick-place"], root, root, perception=folder, progress=False)
    with pytest.raises(DemosArgumentError, match="tasks"):
        perceive_demos("pick-place", root, tmp_path, perception=folder, progress=False)


def _probe(privileged: str) -> tuple[np.ndarray, np.ndarray]:
    """Two observations: the same frame and proprioception, the object moved and turned in the simulator alone."""
    env = PerceivedStateWrapper(gym.make(ENV), tiny_backbone(), privileged=privileged)
    env.reset(seed=2)
    frame = env.unwrapped.render_rgbd(64, 64)
    env.unwrapped.render_rgbd = lambda *a, **k: frame
    a, _ = env.reset(seed=2)
    mw = env.unwrapped.unwrapped_metaworld
    qpos = mw.data.qpos.copy()
    qpos[9:12] += np.array([0.08, -0.05, 0.0])  # the object's free joint: moved
    qpos[12:16] = np.array([np.cos(0.4), 0.0, 0.0, np.sin(0.4)])  # and turned about z
    mw.set_state(qpos, mw.data.qvel.copy())
    mujoco.mj_forward(mw.model, mw.data)
    b = env.observation(mw._get_obs())
    env.close()
    return a, b


def test_a_pixel_observation_holds_nothing_of_the_hidden_simulator_state():
    a, b = _probe("zero")
    np.testing.assert_array_equal(a, b)  # every slot: so any policy's action and retrieval are the same
    a, b = _probe("keep")
    assert np.abs(a[7:11] - b[7:11]).max() > 0.1  # the probe can fail: a kept quaternion shows the turn
    np.testing.assert_array_equal(a[READ], b[READ])


def test_a_build_on_perceived_demos_records_them_and_acts_the_same_on_the_probe(tmp_path):
    """The pixel row's policy, trained on perceived demos, gives the same action on the probe's two observations."""
    from vlapro_envs.experiments.pipeline import PipelineError, build, load_run, record_build_demos

    cfg = tiny_pipeline()
    model = tiny_backbone(seed=2)
    save_perception(model, tmp_path / "backbone")
    record_build_demos(cfg, tmp_path / "demos", progress=False)
    seen, pre, _ = cfg.resolved()
    perceive_demos([*pre, *seen], tmp_path / "demos", tmp_path / "perceived", perception=tmp_path / "backbone",
                   progress=False)
    r = build(tmp_path / "run", config=cfg, datasets=tmp_path / "perceived", embedder=HASH, instruction_embedder=HASH,
              progress=False)
    assert r.summary["observation"]["kind"] == "perceived" and r.summary["observation"]["privileged"] == "zero"
    runner, bank = load_run(tmp_path / "run" / "seed_0", instruction_embedder=HASH, embedder=HASH)
    a, b = _probe("zero")
    plans = [runner.plan(o, "pick the puck and place it at the goal") for o in (a, b)]
    np.testing.assert_array_equal(*plans)
    assert sorted(bank.tasks) == sorted(seen)
    # mixing perceived and state demos in one build is refused
    perceive_demos(["reach"], tmp_path / "demos", tmp_path / "mixed", perception=tmp_path / "backbone", progress=False)
    with pytest.raises(PipelineError, match="mix observations"):
        build(tmp_path / "run2", config=cfg, datasets=tmp_path / "mixed", embedder=HASH, instruction_embedder=HASH,
              progress=False)


def test_the_evaluation_runs_pixel_rows_behind_the_zeroing_wrapper_and_refuses_state_runs(tmp_path):
    from vlapro_envs.experiments.eval_config import EvalConfig, EvalError
    from vlapro_envs.experiments.evaluation import _check_observation, table1_jobs
    from vlapro_envs.experiments.methods import perceived_state_wrap

    save_perception(tiny_backbone(seed=3), tmp_path / "p")
    c = EvalConfig(quick=True, perception=str(tmp_path / "p"), train_on="perceived", trials=2)
    assert c.name == "vlapro_table1_pixel" and "nothing privileged" in c.to_dict()["observations"]
    jobs = [j for j in table1_jobs(c, [(0, tmp_path)]) if j.method.kind != "source_expert"]
    assert jobs and all(j.option("privileged") == "zero" for j in jobs)
    env = perceived_state_wrap(jobs[0], {})(gym.make(ENV))
    obs, _ = env.reset(seed=0)
    assert env.privileged == "zero" and not obs[list(PRIVILEGED_SLOTS)].any()
    env.close()
    state = EvalConfig(quick=True, perception=str(tmp_path / "p"), trials=2)
    assert all(j.option("privileged") is None for j in table1_jobs(state, [(0, tmp_path)]))
    (tmp_path / "summary.json").write_text(json.dumps({"stages": {}}))  # a build on the simulator's state
    with pytest.raises(EvalError, match="trained on state"):
        _check_observation(tmp_path, c)
    _check_observation(tmp_path, state)
    with pytest.raises(EvalError, match="perception"):
        EvalConfig(quick=True, train_on="perceived")
    with pytest.raises(EvalError, match="train_on"):
        EvalConfig(quick=True, perception="default", train_on="pixels")


def test_the_cli_perceives_demos_and_refuses_an_unknown_privileged_choice(recorded, tmp_path, capsys):
    from vlapro_envs.experiments.cli import main

    root, _, folder = recorded
    argv = ["perception", "demos", "--from", str(root), "--to", str(tmp_path), "--tasks", "pick-place",
            "--perception", str(folder), "--visuals", "clean", "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "pick-place: 2 episodes" in out and "obj median" in out
    got = load_demos("pick-place", tmp_path)
    assert len(got) == 2 and not got[0].observations[:, list(PRIVILEGED_SLOTS)].any()
    assert main(argv) == 0 and "kept (already perceived)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(argv + ["--privileged", "some"])
