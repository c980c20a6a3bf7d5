"""SIGKILL during a bank or checkpoint save, at injected points, one or several times in a row: afterwards a
complete bank (the old or the new) always loads, load() changes nothing on disk, nothing saved is
lost, and the next save cleans every leftover.

Each save runs in a forked child that kills itself (SIGKILL: no ``finally``, no clean-up) at one of:

* ``write``: while the new copy's files are being written (the temp folder is incomplete);
* ``prepare``: while leftovers of earlier saves are being removed, before anything new exists;
* ``swap``: between the save's two renames (the bank's folder is gone; old and new copies lie beside it);
* ``clean``: inside the removal of the old copy, after the new one is in place (a half-deleted old copy).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pathlib
import random
import signal

import pytest

from robust_helpers import load, make, version_of
from vlapro_envs.storage import leftovers

POINTS = ("write", "prepare", "swap", "clean")
CTX = mp.get_context("fork")


def _child(kind: str, path: str, version: int, point: str) -> None:  # runs in the forked child
    parent = os.path.dirname(path)
    before = set(os.listdir(parent))
    state = {"swapped": False, "unlinks": 0, "writes": 0}
    real_rename, real_unlink, real_write = os.rename, os.unlink, pathlib.Path.write_bytes

    def die() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    def new_tmp(src) -> bool:  # this save's own temp folder (not a leftover being put back)
        name = os.path.basename(str(src))
        return ".tmp-" in name and name not in before

    def rename(src, dst, *a, **k):
        final = new_tmp(src) and str(dst) == path
        if point == "swap" and final:
            die()
        real_rename(src, dst, *a, **k)
        if final:
            state["swapped"] = True

    def unlink(p, *a, **k):
        if (point == "clean" and state["swapped"]) or (point == "prepare" and not state["swapped"]):
            state["unlinks"] += 1
            if state["unlinks"] == (2 if point == "clean" else 1):
                die()
        real_unlink(p, *a, **k)

    def write_bytes(self, data):
        if point == "write":
            state["writes"] += 1
            if state["writes"] == (2 if kind == "memory" else 1):
                die()
        return real_write(self, data)

    os.rename, os.unlink, pathlib.Path.write_bytes = rename, unlink, write_bytes
    try:
        make(kind, version).save(path)
    except BaseException:
        os._exit(3)
    os._exit(0)


def killed_save(kind: str, path, version: int, point: str) -> bool:
    """Save ``version`` in a child killed at ``point``; True if it was killed, False if it finished."""
    p = CTX.Process(target=_child, args=(kind, str(path), version, point))
    p.start()
    p.join(120)
    assert p.exitcode in (0, -signal.SIGKILL), f"child exit code {p.exitcode}"
    return p.exitcode == -signal.SIGKILL


def snapshot(folder) -> list:
    out = []
    for root, dirs, files in os.walk(folder):
        for name in sorted(dirs + files):
            full = os.path.join(root, name)
            st = os.lstat(full)
            out.append((os.path.relpath(full, folder), st.st_size, st.st_mtime_ns))
    return sorted(out)


def run_sequence(kind: str, tmp_path, points) -> None:
    path = tmp_path / "bank"
    make(kind, 0).save(path)
    current, version = 0, 0
    for point in points:
        version += 1
        killed = killed_save(kind, path, version, point)
        assert killed or point == "prepare"  # "prepare" only kills when there are leftovers to remove
        before = snapshot(tmp_path)
        loaded = version_of(load(kind, path))  # a complete bank loads, whatever was killed
        assert snapshot(tmp_path) == before, "load() changed the disk"
        if not killed or point in ("swap", "clean"):
            expected = version  # the new copy was complete (and is preferred after a swap kill)
        else:
            expected = current  # killed before the new copy was complete: the old one, intact
        assert loaded == expected, (points, point, killed, loaded, expected, sorted(p.name for p in tmp_path.iterdir()))
        current = loaded
    version += 1
    make(kind, version).save(path)  # an uninterrupted save cleans every leftover
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank"], sorted(p.name for p in tmp_path.iterdir())
    assert leftovers(path) == []
    assert version_of(load(kind, path)) == version


SEQUENCES = [
    ("clean", "swap"),  # the reported case: a half-deleted old copy, then a kill between the renames
    ("swap", "swap"),
    ("swap", "clean"),
    ("swap", "write"),
    ("swap", "prepare"),
    ("write", "swap"),
    ("clean", "clean"),
    ("prepare", "swap"),
    ("write", "write", "swap", "clean", "swap", "prepare", "clean"),
]


@pytest.mark.parametrize("kind", ["memory", "prototype", "checkpoint"])
@pytest.mark.parametrize("points", SEQUENCES, ids=["-".join(s) for s in SEQUENCES])
def test_kills_in_a_row_always_leave_a_complete_bank(tmp_path, kind, points):
    run_sequence(kind, tmp_path, points)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_kill_sequences(tmp_path, seed):
    rng = random.Random(seed)
    run_sequence("memory", tmp_path, [rng.choice(POINTS) for _ in range(8)])


def test_thirty_killed_saves_leave_no_garbage_after_the_next_save(tmp_path):
    path = tmp_path / "bank"
    make("memory", 0).save(path)
    for i in range(30):
        assert killed_save("memory", path, 1 + i % 3, "write")
    assert len(leftovers(path)) >= 1  # each killed save left its temp folder...
    make("memory", 5).save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank"]  # ...and the next save removed them all


def test_a_deleted_bank_stays_deleted(tmp_path):
    import shutil

    from vlapro_envs.memory.errors import BankFormatError

    path = tmp_path / "bank"
    make("memory", 0).save(path)
    assert killed_save("memory", path, 1, "clean")  # leaves a half-deleted old copy
    shutil.rmtree(path)  # the user deletes the bank
    with pytest.raises(BankFormatError, match="never resurrected"):
        load("memory", path)
    make("memory", 2).save(path)
    assert version_of(load("memory", path)) == 2 and leftovers(path) == []


@pytest.mark.parametrize("kind", ["memory", "checkpoint"])
def test_a_kill_between_renames_of_a_longest_name_is_recovered(tmp_path, kind):
    """A 255-byte name (the file system's limit) gets bounded temp/old names that recovery still finds."""
    path = tmp_path / ("n" * 255)
    make(kind, 0).save(path)
    assert killed_save(kind, path, 1, "swap")
    assert not path.exists() and len(leftovers(path)) == 2  # the old and the new copy, beside the name
    assert all(len(p.name.encode()) <= 255 for p in leftovers(path))
    assert version_of(load(kind, path)) == 1
    make(kind, 2).save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name] and version_of(load(kind, path)) == 2
