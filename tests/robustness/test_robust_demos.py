"""Demo staging under faults: a truncated or copied staged file never blocks a resume (it is
dropped and recorded again), staged files are fsynced, two recorders on one dataset get a clear
error, and leftovers of killed runs are cleaned."""

from __future__ import annotations

import os

import numpy as np
import pytest

from vlapro_envs.errors import VLAProError
from vlapro_envs.experiments import demo_record, demo_staging, demos
from vlapro_envs.experiments.demos import RecorderBusyError, load_demos, record_demos

TASK = "reach"


def interrupted(tmp_path, monkeypatch, n_before: int = 2):
    """Record until ``n_before`` episodes are staged, then stop as a Ctrl-C would."""
    real = demo_record._run_episode
    calls = {"n": 0}

    def counting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > n_before:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(demo_record, "_run_episode", counting)
    with pytest.raises(KeyboardInterrupt):
        record_demos(TASK, n_episodes=3, root=tmp_path, progress=False)
    monkeypatch.setattr(demo_record, "_run_episode", real)
    return demo_staging.staging_path(TASK, tmp_path)


def staged_actions(path) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        return z["actions"].copy()


@pytest.mark.parametrize("overwrite", [False, True])
def test_truncated_staged_file_is_dropped_and_recorded_again(tmp_path, monkeypatch, overwrite):
    staging = interrupted(tmp_path, monkeypatch)
    f = staging / "seed_000000001.npz"
    want = staged_actions(f)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])  # a power cut mid-write, before fsync existed
    with pytest.warns(RuntimeWarning, match=r"seed_000000001.npz is unusable .*recorded again"):
        s = record_demos(TASK, n_episodes=3, root=tmp_path, progress=False, overwrite=overwrite)
    assert s.resumed_episodes == 1 and s.seeds == [0, 1, 2]
    eps = load_demos(TASK, root=tmp_path)
    np.testing.assert_array_equal(eps[1].actions, want)  # the same episode, recorded again
    assert not staging.exists()


def test_copied_staged_file_is_not_a_duplicate_episode(tmp_path, monkeypatch):
    staging = interrupted(tmp_path, monkeypatch)
    (staging / "seed_000000001.npz").write_bytes((staging / "seed_000000000.npz").read_bytes())
    with pytest.warns(RuntimeWarning, match="holds seed 0, not 1"):
        s = record_demos(TASK, n_episodes=3, root=tmp_path, progress=False)
    eps = load_demos(TASK, root=tmp_path)
    assert [e.seed for e in eps] == [0, 1, 2] and s.resumed_episodes == 1
    assert not np.array_equal(eps[0].observations[0], eps[1].observations[0])  # seed 1 is its own episode


@pytest.mark.parametrize("damage", [b"", b"PK\x03\x04garbage", b"\x93NUMPY"])
def test_other_damaged_staged_files(tmp_path, monkeypatch, damage):
    staging = interrupted(tmp_path, monkeypatch, n_before=1)
    (staging / "seed_000000000.npz").write_bytes(damage)
    with pytest.warns(RuntimeWarning, match="unusable"):
        s = record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    assert s.seeds == [0] and s.resumed_episodes == 0


def test_unreadable_staging_config_starts_again(tmp_path, monkeypatch):
    staging = interrupted(tmp_path, monkeypatch, n_before=1)
    (staging / "config.json").write_text('{"task": "rea')
    with pytest.warns(RuntimeWarning, match="config.json is unreadable"):
        s = record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    assert s.seeds == [0] and s.resumed_episodes == 0


def test_staged_files_are_fsynced(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")) or real(fd))
    record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    assert any("seed_000000000.npz" in p for p in synced)  # the temp file, before its rename
    assert any(p.endswith(".staging") for p in synced)  # and the folder holding the new name


def test_leftovers_of_killed_runs_are_cleaned(tmp_path, monkeypatch):
    staging = interrupted(tmp_path, monkeypatch, n_before=1)
    parent = staging.parent
    for name in (".expert-v0.building-abc123", ".expert-v0.old-999"):
        (parent / name / "data").mkdir(parents=True)
        (parent / name / "data" / "main_data.hdf5").write_bytes(b"half")
    (staging / ".seed_000000001.npz.x1y2.tmp").write_bytes(b"half")
    record_demos(TASK, n_episodes=2, root=tmp_path, progress=False)
    assert sorted(p.name for p in parent.iterdir() if p.name.startswith(".")) == []


def test_two_recorders_on_one_dataset(tmp_path):
    from vlapro_envs.storage import path_lock

    final = demos.dataset_path(TASK, tmp_path)
    with path_lock(final, "another recorder"):  # what a second process holding the dataset looks like
        with pytest.raises(RecorderBusyError) as info:
            record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    msg = str(info.value)
    assert isinstance(info.value, (VLAProError, BlockingIOError)) and "two recorders" in msg and len(msg) < 500
    assert record_demos(TASK, n_episodes=1, root=tmp_path, progress=False).seeds == [0]
    assert not list(final.parent.glob(".*.lock"))


@pytest.mark.parametrize("kwargs, needle", [({"n_episodes": 0}, "n_episodes"), ({"n_episodes": "3"}, "n_episodes"),
                                            ({"seed": -1}, "seed"), ({"seed": True}, "seed"),
                                            ({"max_attempts": 0}, "max_attempts"), ({"task": None}, "unknown task"),
                                            ({"task": "x" * 10**6}, "unknown task"),
                                            ({"root": 5}, "root"), ({"root": ""}, "root")])
def test_bad_record_arguments(tmp_path, kwargs, needle):
    kw = {"task": TASK, "n_episodes": 1, "root": tmp_path, "progress": False, **kwargs}
    with pytest.raises(VLAProError) as info:
        record_demos(**kw)
    assert needle in str(info.value) and len(str(info.value)) < 500


def test_root_that_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(demos.DemosRootError, match="is a file"):
        record_demos(TASK, n_episodes=1, root=f, progress=False)
    with pytest.raises(demos.DatasetNotFoundError, match="record it with"):
        load_demos(TASK, root=tmp_path)


def test_split_resume_after_a_truncated_staged_file(tmp_path, monkeypatch):
    """``record_split`` (what ``vlapro demos`` runs) resumes too; it raised zipfile.BadZipFile on every rerun."""
    staging = interrupted(tmp_path, monkeypatch)
    f = staging / "seed_000000000.npz"
    f.write_bytes(f.read_bytes()[:100])
    with pytest.warns(RuntimeWarning, match="unusable"):
        (s,) = demos.record_split("seen", 3, tmp_path, tasks=[TASK], progress=False)
    assert s.seeds == [0, 1, 2] and s.resumed_episodes == 1


def test_staged_write_that_fails_leaves_no_file(tmp_path, monkeypatch):
    """A staged file is written by the one atomic writer: a write that fails midway leaves neither
    the file nor its temporary, and the next run records that seed."""
    real = np.savez

    def half(f, **arrays):
        f.write(b"PK\x03\x04half")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", half)
    with pytest.raises(OSError, match="disk full"):
        record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    staging = demo_staging.staging_path(TASK, tmp_path)
    assert sorted(p.name for p in staging.iterdir()) == ["config.json"]
    monkeypatch.setattr(np, "savez", real)
    s = record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    assert s.seeds == [0] and s.resumed_episodes == 0


def test_dataset_build_leftovers_of_the_writer_are_cleaned(tmp_path, monkeypatch):
    """The dataset is built by vlapro_envs.storage.atomic_directory: its ``.tmp-``/``.old-`` folders
    left by a killed build go at the next run, and a failed build leaves no dataset."""
    from vlapro_envs.experiments import minari_format

    real = minari_format._episode_buffer

    def broken(*args, **kwargs):
        raise RuntimeError("injected build failure")

    monkeypatch.setattr(minari_format, "_episode_buffer", broken)
    with pytest.raises(RuntimeError, match="injected build failure"):
        record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    final = demos.dataset_path(TASK, tmp_path)
    assert not final.exists() and not [p for p in final.parent.iterdir() if ".tmp-" in p.name]
    monkeypatch.setattr(minari_format, "_episode_buffer", real)
    (final.parent / ".expert-v0.tmp-deadbeef" / "data").mkdir(parents=True)
    s = record_demos(TASK, n_episodes=1, root=tmp_path, progress=False)
    assert s.resumed_episodes == 1
    assert sorted(p.name for p in final.parent.iterdir() if p.name.startswith(".")) == []
