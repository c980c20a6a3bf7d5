"""Demonstration datasets (vlapro_envs.experiments.demos) and training windows (vlapro_envs.policies.data)."""

import json
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import vlapro_envs
from vlapro_envs.schema import FIELDS, SCHEMA, SCHEMA_VERSION, SCORED_FIELDS
from vlapro_envs.policies import DemoWindows, load_minari_episodes
from vlapro_envs.experiments import demo_record, demo_staging, demos
from vlapro_envs.experiments.demos import (
    DatasetExistsError,
    DemosArgumentError,
    ExpertFailureError,
    StagingMismatchError,
    load_demos,
    record_demos,
    record_split,
)
from vlapro_envs.experts import make_expert

TASK = "pick-place"  # several stages, about 50 steps an episode


def _replay(task, seed, max_steps=500, post=demos.POST_SUCCESS_STEPS, obs_mode="state", **env_kw):
    """A fresh rollout of the expert from reset(seed): what the dataset must hold."""
    env = gym.make(vlapro_envs.get_task(task).env_id, max_episode_steps=max_steps, obs_mode=obs_mode, **env_kw)
    expert = make_expert(task)
    obs, info = env.reset(seed=seed)
    out = {"obs": [obs], "infos": [info], "actions": [], "rewards": [], "term": [], "trunc": []}
    first = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for t in range(1, max_steps + 1):
            a = expert(obs)
            obs, r, term, trunc, info = env.step(a)
            for k, v in (("obs", obs), ("infos", info), ("actions", a), ("rewards", r), ("term", term), ("trunc", trunc)):
                out[k].append(v)
            if first is None and info["success"]:
                first = t
            if term or trunc or (first is not None and t >= first + post):
                break
    env.close()
    out["first_success"] = first
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    summary = record_demos(TASK, n_episodes=3, root=root, progress=False)
    return root, summary


def test_round_trip_equals_fresh_replay(recorded):
    root, summary = recorded
    assert summary.episodes == 3 and summary.seeds == [0, 1, 2] and summary.resumed_episodes == 0
    episodes = load_demos(TASK, root=root)
    assert [e.seed for e in episodes] == [0, 1, 2]
    for ep in episodes:
        ref = _replay(TASK, ep.seed)
        assert ep.success and ep.steps_to_success == ref["first_success"]
        assert len(ep) == len(ref["actions"]) == ref["first_success"] + demos.POST_SUCCESS_STEPS
        np.testing.assert_array_equal(ep.observations, np.stack(ref["obs"]))
        assert ep.observations.dtype == np.float64
        np.testing.assert_array_equal(ep.actions, np.stack(ref["actions"]))
        np.testing.assert_array_equal(ep.rewards, np.asarray(ref["rewards"]))
        np.testing.assert_array_equal(ep.stages, [i["stage"] for i in ref["infos"]])
        np.testing.assert_array_equal(ep.successes, [i["success"] for i in ref["infos"]])
        assert ep.procedural_states == [i["procedural_state"] for i in ref["infos"]]
        assert ep.instruction == ref["infos"][0]["instruction"]
        assert ep.task == TASK
        # the env never terminates; the recorder's cut after success is the only truncation
        assert not ep.terminations.any()
        assert ep.truncations[-1] and not ep.truncations[:-1].any()
    assert len({tuple(e.stages) for e in episodes}) >= 1 and max(episodes[0].stages) > 0


def test_minari_reads_it_natively(recorded, monkeypatch):
    import minari

    root, _ = recorded
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert "vlapro/pick-place/expert-v0" in minari.list_local_datasets()
    ds = minari.load_dataset("vlapro/pick-place/expert-v0")
    assert ds.total_episodes == 3
    ep = ds[1]
    mine = load_demos(TASK, root=root)[1]
    np.testing.assert_array_equal(ep.observations, mine.observations)
    assert set(ep.infos) == {"stage", "success", "procedural_state"}
    assert set(ep.infos["procedural_state"]) == set(FIELDS)
    env = ds.recover_environment()
    assert env.spec.id == "VLAPro/pick-place-v0" and env.spec.max_episode_steps == 500
    env.close()


def test_metadata_holds_schema_instructions_and_seeds(recorded):
    root, _ = recorded
    meta = json.loads((demos.dataset_path(TASK, root) / "data" / "metadata.json").read_text())
    vl = meta["vlapro"]
    assert meta["dataset_id"] == "vlapro/pick-place/expert-v0"
    assert vl["schema"]["version"] == SCHEMA_VERSION
    assert vl["schema"]["fields"] == list(FIELDS)
    assert vl["schema"]["values"] == {f: list(SCHEMA[f]) for f in SCORED_FIELDS}
    task = vlapro_envs.get_task(TASK)
    assert vl["instructions"] == list(task.instructions)
    assert vl["procedural_states"] == [z.to_dict() for z in task.procedural_states]
    assert vl["seeds"] == [0, 1, 2] and vl["skipped_seeds"] == [] and vl["n_successes"] == 3
    for ep in load_demos(TASK, root=root):
        assert vl["instructions"][ep.instruction_index] == ep.instruction
        assert ep.procedural_state_codes["action"].dtype == np.int16


def test_resume_after_interruption_equals_uninterrupted(tmp_path, monkeypatch, recorded):
    calls = {"n": 0}
    real = demo_record._run_episode

    def flaky(*args, **kwargs):
        if calls["n"] == 2:
            raise RuntimeError("injected interruption")
        calls["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(demo_record, "_run_episode", flaky)
    with pytest.raises(RuntimeError, match="injected"):
        record_demos(TASK, n_episodes=3, root=tmp_path, progress=False)
    assert not demos.dataset_path(TASK, tmp_path).exists()
    staged = sorted(p.name for p in demo_staging.staging_path(TASK, tmp_path).glob("seed_*.npz"))
    assert staged == ["seed_000000000.npz", "seed_000000001.npz"]
    monkeypatch.setattr(demo_record, "_run_episode", real)

    summary = record_demos(TASK, n_episodes=3, root=tmp_path, progress=False)
    assert summary.resumed_episodes == 2 and summary.seeds == [0, 1, 2]
    assert not demo_staging.staging_path(TASK, tmp_path).exists()
    a, b = load_demos(TASK, root=tmp_path), load_demos(TASK, root=recorded[0])
    for x, y in zip(a, b, strict=True):
        for name in ("observations", "actions", "rewards", "terminations", "truncations", "stages", "successes"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
        assert (x.seed, x.instruction, x.procedural_states) == (y.seed, y.instruction, y.procedural_states)


def test_torn_staging_file_is_rerun(tmp_path, monkeypatch, recorded):
    calls = {"n": 0}
    real = demo_record._run_episode

    def counting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(demo_record, "_run_episode", counting)
    with pytest.raises(KeyboardInterrupt):
        record_demos(TASK, n_episodes=3, root=tmp_path, progress=False)
    monkeypatch.setattr(demo_record, "_run_episode", real)
    staging = demo_staging.staging_path(TASK, tmp_path)
    (staging / "seed_000000001.npz").write_bytes(b"not a zip file")  # e.g. a power cut mid-write
    s = record_demos(TASK, n_episodes=3, root=tmp_path, progress=False)
    assert s.resumed_episodes == 1
    for x, y in zip(load_demos(TASK, root=tmp_path), load_demos(TASK, root=recorded[0]), strict=True):
        np.testing.assert_array_equal(x.observations, y.observations)


def test_staging_with_other_parameters_is_refused(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(demo_record, "_run_episode", boom)
    with pytest.raises(KeyboardInterrupt):
        record_demos("reach", n_episodes=1, root=tmp_path, progress=False)
    monkeypatch.undo()
    with pytest.raises(StagingMismatchError, match="overwrite"):
        record_demos("reach", n_episodes=1, root=tmp_path, seed=5, progress=False)
    s = record_demos("reach", n_episodes=1, root=tmp_path, seed=5, overwrite=True, progress=False)
    assert s.seeds == [5]


def test_refuses_to_overwrite(tmp_path):
    record_demos("reach", n_episodes=1, root=tmp_path, progress=False)
    with pytest.raises(DatasetExistsError, match=r"vlapro/reach/expert-v0.*overwrite=True.*--overwrite"):
        record_demos("reach", n_episodes=1, root=tmp_path, progress=False)
    s = record_demos("reach", n_episodes=2, root=tmp_path, overwrite=True, progress=False)
    assert s.episodes == 2 and len(load_demos("reach", root=tmp_path)) == 2
    assert not [p for p in demos.dataset_path("reach", tmp_path).parent.iterdir() if p.name.startswith(".")]
    # a split run keeps datasets recorded with the same parameters (its resume path), refuses others
    out = record_split("seen", 2, tmp_path, tasks=["reach"], progress=False)
    assert out[0].skipped_existing and out[0].episodes == 2
    with pytest.raises(DatasetExistsError, match="reach"):
        record_split("seen", 3, tmp_path, tasks=["push", "reach"], progress=False)
    assert not demos.dataset_path("push", tmp_path).exists()  # refused before recording anything


def _steps_to_success(task, seeds):
    return [_replay(task, s, post=0)["first_success"] for s in seeds]


def test_failures_skipped_or_kept(tmp_path):
    steps = _steps_to_success("reach", range(8))
    limit = sorted(steps)[len(steps) // 2]  # some seeds succeed within `limit` steps, some do not
    ok = [s for s, n in enumerate(steps) if n <= limit]
    bad = [s for s, n in enumerate(steps) if n > limit]
    assert ok and bad
    n = 3
    want = ok[:n]
    failed = [s for s in bad if s < want[-1]]
    s1 = record_demos("reach", n, tmp_path / "a", max_episode_steps=limit, progress=False)
    assert s1.seeds == want and s1.failed_seeds == failed
    meta = json.loads((s1.path / "data" / "metadata.json").read_text())["vlapro"]
    assert meta["skipped_seeds"] == failed and meta["failed_seeds"] == failed
    assert all(e.success for e in load_demos("reach", root=tmp_path / "a"))

    s2 = record_demos("reach", n, tmp_path / "b", max_episode_steps=limit, keep_failures=True, progress=False)
    assert s2.seeds == sorted(want + failed) and s2.successes == n
    eps = load_demos("reach", root=tmp_path / "b")
    assert [e.seed for e in eps if not e.success] == failed
    for e in eps:
        if not e.success:
            assert len(e) == limit and e.truncations[-1] and e.steps_to_success == -1
    meta = json.loads((s2.path / "data" / "metadata.json").read_text())["vlapro"]
    assert meta["skipped_seeds"] == [] and meta["failed_seeds"] == failed
    # the successful episodes are the same with and without keep_failures
    good = [e for e in eps if e.success]
    for x, y in zip(good, load_demos("reach", root=tmp_path / "a"), strict=True):
        np.testing.assert_array_equal(x.observations, y.observations)


def test_expert_that_keeps_failing_raises(tmp_path):
    with pytest.raises(ExpertFailureError, match=r"'reach'.*0/2.*3 seeds"):
        record_demos("reach", 2, tmp_path, max_episode_steps=1, max_attempts=3, progress=False)
    assert not demos.dataset_path("reach", tmp_path).exists()


def test_bad_input(tmp_path):
    with pytest.raises(KeyError, match="unknown task"):
        record_demos("no-such-task", 1, tmp_path, progress=False)
    with pytest.raises(ValueError, match="n_episodes must be >= 1, got 0"):
        record_demos("reach", 0, tmp_path, progress=False)
    with pytest.raises(TypeError, match="n_episodes"):
        record_demos("reach", 2.5, tmp_path, progress=False)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        record_demos("reach", 1, tmp_path, seed=-1, progress=False)
    with pytest.raises(ValueError, match="split must be one of"):
        record_split("train", 1, tmp_path, progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="file"):
        record_demos("reach", 1, tmp_path / "file", progress=False)
    with pytest.raises(FileNotFoundError, match="vlapro demos --tasks reach"):
        load_demos("reach", root=tmp_path)
    with pytest.raises(KeyError):
        load_demos("no-such-task", root=tmp_path)


def test_pixels_round_trip_lossless(tmp_path):
    s = record_demos("reach", 1, tmp_path, pixels=True, progress=False)
    ep = load_demos("reach", root=tmp_path)[0]
    assert set(ep.observations) == {"state", "pixels"}
    ref = _replay("reach", s.seeds[0], obs_mode="state+pixels")
    np.testing.assert_array_equal(ep.observations["pixels"], np.stack([o["pixels"] for o in ref["obs"]]))
    np.testing.assert_array_equal(ep.observations["state"], np.stack([o["state"] for o in ref["obs"]]))
    assert ep.observations["pixels"].shape[1:] == (224, 224, 3)
    w = DemoWindows(demos.dataset_path("reach", tmp_path), horizon=4, history=2)
    item = w[0]
    assert item["obs"]["pixels"].shape == (2, 224, 224, 3) and item["obs"]["state"].shape == (2, 39)


def test_pixels_at_a_chosen_frame_size(tmp_path):
    s = record_demos("reach", 1, tmp_path, pixels=True, frame_size=32, progress=False)
    ep = load_demos("reach", root=tmp_path)[0]
    ref = _replay("reach", s.seeds[0], obs_mode="state+pixels", height=32, width=32)
    assert ep.observations["pixels"].shape[1:] == (32, 32, 3)  # rendered at that size, not resized
    np.testing.assert_array_equal(ep.observations["pixels"], np.stack([o["pixels"] for o in ref["obs"]]))
    again = record_split(tasks=["reach"], n_episodes=1, root=tmp_path, pixels=True, frame_size=32, progress=False)
    assert again[0].skipped_existing  # same parameters: complete
    with pytest.raises(DatasetExistsError):  # another frame size is another recording
        record_split(tasks=["reach"], n_episodes=1, root=tmp_path, pixels=True, frame_size=48, progress=False)
    with pytest.raises(DemosArgumentError, match="pass pixels=True"):
        record_demos("reach", 1, tmp_path / "x", frame_size=32, progress=False)
    with pytest.raises(DemosArgumentError, match="frame_size"):
        record_demos("reach", 1, tmp_path / "x", pixels=True, frame_size=4, progress=False)


def test_pixels_from_a_chosen_camera(tmp_path):
    from vlapro_envs.experiments.behavior import BehaviorBuildError, load_training_demos

    s = record_demos("reach", 1, tmp_path, pixels=True, frame_size=32, camera="corner", progress=False)
    ep = load_demos("reach", root=tmp_path)[0]
    ref = _replay("reach", s.seeds[0], obs_mode="state+pixels", height=32, width=32, camera_name="corner")
    np.testing.assert_array_equal(ep.observations["pixels"], np.stack([o["pixels"] for o in ref["obs"]]))
    default = _replay("reach", s.seeds[0], obs_mode="state+pixels", height=32, width=32)
    assert not np.array_equal(ep.observations["pixels"][0], default["obs"][0]["pixels"])
    meta = json.loads((demos.dataset_path("reach", tmp_path) / "data" / "metadata.json").read_text())
    assert meta["vlapro"]["recording"]["camera"] == "corner"
    assert record_split(tasks=["reach"], n_episodes=1, root=tmp_path, pixels=True, frame_size=32, camera="corner",
                        progress=False)[0].skipped_existing
    with pytest.raises(DatasetExistsError):  # another camera is another recording
        record_split(tasks=["reach"], n_episodes=1, root=tmp_path, pixels=True, frame_size=32, progress=False)
    assert len(load_training_demos(["reach"], tmp_path, 1, pixels=True, frame_size=32, camera="corner",
                                   progress=False)) == 1
    with pytest.raises(BehaviorBuildError, match="camera 'corner', 'corner2' was asked"):
        load_training_demos(["reach"], tmp_path, 1, pixels=True, frame_size=32, progress=False)
    with pytest.raises(DemosArgumentError, match="pass pixels=True"):
        record_demos("reach", 1, tmp_path / "x", camera="corner", progress=False)
    with pytest.raises(DemosArgumentError, match="camera must be one of"):
        record_demos("reach", 1, tmp_path / "x", pixels=True, camera="front", progress=False)


def test_a_split_on_two_workers_records_the_serial_datasets(tmp_path):
    one = record_split(tasks=["reach", "push"], n_episodes=1, root=tmp_path / "one", progress=False)
    two = record_split(tasks=["reach", "push"], n_episodes=1, root=tmp_path / "two", progress=False, workers=2)
    assert [s.task for s in two] == ["reach", "push"] and [s.seeds for s in two] == [s.seeds for s in one]
    for t in ("reach", "push"):
        a, b = demos.load_demos(t, tmp_path / "one"), demos.load_demos(t, tmp_path / "two")
        assert [e.seed for e in a] == [e.seed for e in b]
        assert all(np.array_equal(x.actions, y.actions) and np.array_equal(x.observations, y.observations)
                   for x, y in zip(a, b))
    with pytest.raises(DemosArgumentError, match="workers must be >= 1"):
        record_split(tasks=["reach"], n_episodes=1, root=tmp_path / "x", workers=0)


def test_cli(tmp_path, capsys):
    from vlapro_envs.experiments.cli import main

    assert main(["demos", "--tasks", "reach", "--episodes", "1", "--root", str(tmp_path)]) == 0
    assert "vlapro/reach/expert-v0" in capsys.readouterr().out
    assert main(["demos", "--tasks", "reach", "--episodes", "2", "--root", str(tmp_path)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["demos", "--tasks", "reach", "--episodes", "2", "--root", str(tmp_path), "--overwrite"]) == 0
    with pytest.raises(SystemExit) as exit_:  # refused while parsing, before anything is recorded
        main(["demos", "--tasks", "nope", "--root", str(tmp_path)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "'nope' is not a task" in err and "`vlapro tasks`" in err
    assert main(["demos", "--tasks", "reach", "--root", str(tmp_path / "f"), "--frame-size", "32"]) == 2
    assert "pass pixels=True" in capsys.readouterr().err


# -- training windows ---------------------------------------------------------------------


def _episode(n, task="t", instruction="do it", obs_dim=3, offset=0.0):
    return {
        "observations": offset + np.arange((n + 1) * obs_dim, dtype=np.float64).reshape(n + 1, obs_dim),
        "actions": offset + np.arange(n * 2, dtype=np.float32).reshape(n, 2),
        "stages": np.minimum(np.arange(n + 1) // 2, 3),
        "task": task,
        "instruction": instruction,
    }


def test_windows_shapes_masks_padding():
    eps = [_episode(5, "b", "go"), _episode(3, "a", "reach it", offset=100.0)]
    w = DemoWindows(eps, horizon=4, history=3)
    assert len(w) == 8 and w.obs_shape == (3,) and w.action_dim == 2 and w.tasks == ("a", "b")
    arr = w.arrays()
    assert arr["obs"].shape == (8, 3, 3) and arr["actions"].shape == (8, 4, 2)
    assert arr["action_mask"].shape == (8, 4) and arr["obs_mask"].shape == (8, 3)
    a0 = eps[0]["actions"]
    # window t=3 of episode 0 (5 actions): a[3], a[4], then the last action repeated, masked out
    np.testing.assert_array_equal(arr["actions"][3], a0[[3, 4, 4, 4]])
    assert arr["action_mask"][3].tolist() == [True, True, False, False]
    # window t=0: history before the start repeats obs[0], masked out
    o0 = eps[0]["observations"]
    np.testing.assert_array_equal(arr["obs"][0], o0[[0, 0, 0]])
    assert arr["obs_mask"][0].tolist() == [False, False, True]
    np.testing.assert_array_equal(arr["obs"][4], o0[[2, 3, 4]])
    # episode 1 starts at window 5: nothing of episode 0 leaks in
    np.testing.assert_array_equal(arr["obs"][5], eps[1]["observations"][[0, 0, 0]])
    np.testing.assert_array_equal(arr["actions"][7], eps[1]["actions"][[2, 2, 2, 2]])
    assert arr["action_mask"][7].tolist() == [True, False, False, False]
    assert arr["stage"].tolist() == [0, 0, 1, 1, 2, 0, 0, 1]
    assert arr["task_id"].tolist() == [1] * 5 + [0] * 3
    assert arr["instruction"].tolist() == ["go"] * 5 + ["reach it"] * 3
    assert arr["episode"].tolist() == [0] * 5 + [1] * 3 and arr["t"].tolist() == [0, 1, 2, 3, 4, 0, 1, 2]
    item = w[-1]
    np.testing.assert_array_equal(item["actions"], arr["actions"][7])
    assert item["instruction"] == "reach it" and int(item["task_id"]) == 0


def test_windows_from_dataset_and_torch(recorded):
    import torch

    root, _ = recorded
    path = demos.dataset_path(TASK, root)
    eps = load_demos(TASK, root=root)
    w = DemoWindows(path, horizon=8, tasks=["reach", TASK])
    assert len(w) == sum(len(e) for e in eps) and w.tasks == ("reach", TASK)
    arr = w.arrays()
    assert arr["obs"].shape == (len(w), 1, 39) and (arr["task_id"] == 1).all()
    np.testing.assert_array_equal(arr["obs"][: len(eps[0]), 0], eps[0].observations[:-1])
    np.testing.assert_array_equal(arr["stage"][: len(eps[0])], eps[0].stages[:-1])
    # loaded suite episodes and raw Minari episodes give the same windows
    w2 = DemoWindows(eps, horizon=8, tasks=["reach", TASK])
    for k in ("obs", "actions", "action_mask", "stage", "instruction"):
        np.testing.assert_array_equal(arr[k], w2.arrays()[k])
    raw = load_minari_episodes("vlapro/pick-place/expert-v0", root=root)
    assert [e["seed"] for e in raw] == [0, 1, 2] and raw[0]["instruction"] == eps[0].instruction
    ds = w.torch_dataset()
    assert isinstance(ds, torch.utils.data.Dataset) and len(ds) == len(w)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=5)))
    assert batch["obs"].shape == (5, 1, 39) and batch["obs"].dtype == torch.float32
    assert batch["actions"].shape == (5, 8, 4) and batch["action_mask"].dtype == torch.bool
    assert batch["stage"].shape == (5,) and len(batch["instruction"]) == 5
    with pytest.raises(ValueError, match="tasks vocabulary lacks"):
        DemoWindows(eps, horizon=2, tasks=["reach"])


def test_windows_bad_input():
    with pytest.raises(ValueError, match="horizon must be an int >= 1, got 0"):
        DemoWindows([_episode(3)], horizon=0)
    with pytest.raises(ValueError, match="history"):
        DemoWindows([_episode(3)], horizon=2, history=0)
    with pytest.raises(ValueError, match="no episodes"):
        DemoWindows([], horizon=2)
    bad = _episode(3)
    bad["observations"] = bad["observations"][:2]
    with pytest.raises(ValueError, match="2 observations for 3 actions"):
        DemoWindows([bad], horizon=2)
    with pytest.raises(IndexError):
        DemoWindows([_episode(3)], horizon=2)[3]
    with pytest.raises(FileNotFoundError, match="no Minari dataset"):
        DemoWindows("/nonexistent/dataset", horizon=2)


def test_import_policies_is_light():
    code = (
        "import sys, vlapro_envs.policies; from vlapro_envs.policies import DemoWindows; "
        "print(sorted(m for m in ('torch', 'minari', 'mujoco', 'stable_baselines3') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_relative_root_is_resolved(tmp_path, monkeypatch):
    # Minari joined a relative data path onto itself (".../data/rel/.../data/main_data.hdf5")
    monkeypatch.chdir(tmp_path)
    record_demos(TASK, n_episodes=1, root="rel/demos", progress=False)
    assert len(load_demos(TASK, root="rel/demos")) == 1
    assert demos.dataset_path(TASK, "rel/demos").is_absolute()


def test_one_minari_reader_for_windows_and_demos(recorded):
    """policies.data and experiments.demos read a dataset through vlapro_envs.datasets, with the same result."""
    from vlapro_envs import datasets

    root, _ = recorded
    eps = load_demos(TASK, root=root)
    raw = load_minari_episodes(demos.dataset_path(TASK, root))
    assert len(raw) == len(eps) == 3
    for r, e in zip(raw, eps, strict=True):
        np.testing.assert_array_equal(r["observations"], e.observations)
        np.testing.assert_array_equal(r["actions"], e.actions)
        np.testing.assert_array_equal(r["stages"], e.stages)
        assert (r["task"], r["seed"], r["instruction"], r["success"]) == (e.task, e.seed, e.instruction, e.success)
    ds = datasets.open_minari(demos.dataset_id(TASK), root=root)
    assert datasets.read_metadata(ds)["vlapro"]["seeds"] == [0, 1, 2]
    assert [int(m["seed"]) for _, m in datasets.iter_episodes(ds)] == [0, 1, 2]
    # one not-found error for both readers (and still a FileNotFoundError)
    with pytest.raises(datasets.DatasetNotFoundError, match="no Minari dataset"):
        load_minari_episodes("vlapro/reach/expert-v0", root=root)
    with pytest.raises(datasets.DatasetNotFoundError, match="record it with"):
        load_demos("reach", root=root)
    with pytest.raises(TypeError, match="expected a MinariDataset"):
        load_minari_episodes(5)


def test_errors_are_project_errors_and_builtins():
    from vlapro_envs.errors import VLAProError
    from vlapro_envs.policies import data

    for cls, base in ((demos.DatasetExistsError, FileExistsError), (demos.ExpertFailureError, RuntimeError),
                      (demos.StagingMismatchError, ValueError), (demos.RecorderBusyError, BlockingIOError),
                      (demos.DatasetNotFoundError, FileNotFoundError), (demos.DemosArgumentError, TypeError),
                      (demos.DemosArgumentError, ValueError), (demos.DemosRootError, NotADirectoryError),
                      (data.DemoWindowsError, ValueError), (data.WindowsArgumentError, TypeError),
                      (data.WindowsArgumentError, ValueError), (data.WindowIndexError, IndexError)):
        assert issubclass(cls, VLAProError) and issubclass(cls, base), cls
    w = DemoWindows([_episode(3)], horizon=2)
    with pytest.raises(data.WindowIndexError, match=r"allowed: -3 \.\. 2"):
        w[3]
    with pytest.raises(data.WindowsArgumentError, match="must be an int"):
        w["0"]
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        data.nope


def test_suite_reader_imports_without_minari():
    code = "import sys, vlapro_envs.datasets; print('minari' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
