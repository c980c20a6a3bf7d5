"""Checkpoints and bank loads against concurrency, strange files and strange names.

* two processes saving one checkpoint at once: both succeed (the second waits for the lock), no
  bare ``OSError``, no ``.tmp``/``.old`` folder or lock file left; past ``lock_timeout`` a typed
  :class:`SaveLockedError`;
* loads during a loop of saves (bounded in time): every load gets a complete copy, none a false alarm;
* a FIFO, a directory or a device where a file is read (``bank.json``, a checkpoint's JSON, an
  adapter file, the lock): a typed error at once, never a hang;
* loaded tensors of the wrong type (bool or int8 adapters, embeddings, prototypes, checkpoint
  weights): a typed error naming the file and the tensor;
* names: the longest legal name saves and loads, names with glob characters or that look like
  another name's temporary folder are kept apart, a NUL in a path is a typed error.

(Kills at injected points of a checkpoint save are in ``test_robust_kill.py``.)
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import threading
import time
from collections import Counter

import pytest
import torch
from safetensors.torch import load_file, save_file

from concurrent_loads import measure
from robust_helpers import Checkpoint, load, make, memory_bank, prototype_bank, version_of
from vlapro_envs.checkpoint import CheckpointError, check_tensors, load_checkpoint, save_checkpoint
from vlapro_envs.errors import ArtifactFormatError, VLAProError
from vlapro_envs.memory import LoRAAdapter, ProceduralMemoryBank
from vlapro_envs.memory.errors import BankFormatError
from vlapro_envs.memory.prototypes import PrototypeBank
from vlapro_envs.storage import SaveLockedError, SaveTargetError, atomic_write_text, leftovers, path_lock

CTX = mp.get_context("fork")
FMT = Checkpoint.FORMAT


def within(seconds: float, call):
    """``call()``'s outcome (its return value or the exception it raised), failing if it takes longer than ``seconds``."""
    box = {}

    def run():
        try:
            box["value"] = call()
        except BaseException as exc:  # the outcome under test
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"still blocked after {seconds} s"
    return box.get("error", box.get("value"))


def sha(p) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


# ------------------------------------------------------------------ concurrent savers and loads


def _saver(path: str, who: int, n: int, q, start) -> None:
    out = Counter()
    start.wait(30)
    for _ in range(n):
        try:
            make("checkpoint", who).save(path)
            out["ok"] += 1
        except Exception as exc:  # counted: none should happen
            out[f"{type(exc).__name__}: {exc}"[:120]] += 1
    q.put(dict(out))


def test_two_processes_saving_one_checkpoint_both_succeed_and_leave_nothing(tmp_path):
    path = tmp_path / "ckpt"
    q, start = CTX.Queue(), CTX.Barrier(2)
    procs = [CTX.Process(target=_saver, args=(str(path), who, 50, q, start)) for who in (1, 2)]
    for p in procs:
        p.start()
    outcomes = [q.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(60)
    assert outcomes == [{"ok": 50}, {"ok": 50}], outcomes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no .tmp-/.old- folder, no lock file
    assert version_of(load("checkpoint", path)) in (1, 2)


def test_a_held_checkpoint_lock_is_waited_for_then_refused_with_a_typed_error(tmp_path):
    path = tmp_path / "ckpt"
    ckpt = make("checkpoint", 0)
    with path_lock(path, "a checkpoint"):
        with pytest.raises(SaveLockedError, match=f"pid {os.getpid()}"):
            save_checkpoint(path, format=FMT, meta={}, tensors={}, lock_timeout=0)
        t0 = time.monotonic()
        with pytest.raises(SaveLockedError, match=r"waited 0.3 s"):
            save_checkpoint(path, format=FMT, meta={}, tensors={}, lock_timeout=0.3)
        assert time.monotonic() - t0 >= 0.3
    lock = path_lock(path, "a checkpoint")
    lock.__enter__()
    threading.Timer(0.2, lambda: lock.__exit__(None, None, None)).start()
    ckpt.save(path)  # waits for the holder (default timeout), then saves
    assert version_of(load("checkpoint", path)) == 0
    assert isinstance(SaveLockedError("x"), (VLAProError, BlockingIOError))


@pytest.mark.parametrize("kind", ["memory", "checkpoint"])
def test_loads_during_a_loop_of_saves_never_raise_a_false_alarm(tmp_path, kind):
    result = measure(kind, 2.5, str(tmp_path))
    assert result["saves"] >= 5 and result["loads"] >= 20, result
    assert result["errors"] == {}, result


# ------------------------------------------------------------------ not regular files


@pytest.mark.parametrize("kind", ["memory", "prototype", "checkpoint"])
def test_a_fifo_named_like_the_index_is_refused_at_once(tmp_path, kind):
    path = make(kind, 0).save(tmp_path / "a")
    index = {"memory": "bank.json", "prototype": "prototypes.json", "checkpoint": "config.json"}[kind]
    (path / index).unlink()
    os.mkfifo(path / index)
    err = within(10, lambda: load(kind, path))
    assert isinstance(err, VLAProError) and isinstance(err, ValueError), repr(err)
    assert "FIFO" in str(err) and index in str(err), str(err)


def test_a_fifo_or_a_folder_in_place_of_a_data_file_is_refused(tmp_path):
    bank = memory_bank(1).save(tmp_path / "bank")
    adapter = bank / "adapters" / "000" / "adapter_model.safetensors"
    adapter.unlink()
    os.mkfifo(adapter)
    err = within(10, lambda: ProceduralMemoryBank.load(bank))
    assert isinstance(err, BankFormatError) and "FIFO" in str(err) and "adapter_model.safetensors" in str(err), repr(err)
    ck = make("checkpoint", 0).save(tmp_path / "ck")
    (ck / "model.safetensors").unlink()
    (ck / "model.safetensors").mkdir()
    err = within(10, lambda: load("checkpoint", ck))
    assert isinstance(err, CheckpointError) and "a directory, not a regular file" in str(err), repr(err)


def test_a_fifo_in_a_killed_saves_copy_does_not_block_the_next_save(tmp_path):
    """Recovery hashes the files of interrupted copies: a FIFO there is skipped, not read."""
    path = tmp_path / "ck"
    make("checkpoint", 0).save(path)
    old, tmp = tmp_path / ".ck.old-0123abcd", tmp_path / ".ck.tmp-0123abcd"
    path.rename(old)
    tmp.mkdir()
    os.mkfifo(tmp / "model.safetensors")
    (tmp / "config.json").write_text((old / "config.json").read_text())
    assert version_of(within(10, lambda: load("checkpoint", path))) == 0  # the old copy: the new one is no file
    assert within(20, lambda: make("checkpoint", 1).save(path)) == path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


@pytest.mark.parametrize("make_lock", [os.mkfifo, lambda p: os.symlink("/dev/null", p)], ids=["fifo", "symlink"])
def test_a_lock_path_that_is_no_regular_file_is_refused(tmp_path, make_lock):
    make_lock(tmp_path / ".ck.lock")
    err = within(10, lambda: make("checkpoint", 0).save(tmp_path / "ck"))
    assert isinstance(err, SaveTargetError) and ".ck.lock" in str(err), repr(err)


# ------------------------------------------------------------------ tensor types


def _retype_adapter(bank, dtype) -> None:
    p = bank / "adapters" / "000" / "adapter_model.safetensors"
    save_file({k: v.to(dtype) for k, v in load_file(p).items()}, p, metadata={"format": "pt"})
    meta = json.loads((bank / "bank.json").read_text())
    meta["entries"][0]["sha256"]["adapter_model.safetensors"] = sha(p)  # the attacker updates the checksum
    (bank / "bank.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("dtype", [torch.bool, torch.int8, torch.int64, torch.complex64])
def test_an_adapter_of_non_floating_tensors_is_refused_naming_file_and_tensor(tmp_path, dtype):
    bank = memory_bank(1).save(tmp_path / "bank")
    _retype_adapter(bank, dtype)
    with pytest.raises(BankFormatError, match=r"adapter_model\.safetensors: tensor 'base_model\.model\.\d\.lora_[AB]\.weight' "
                                              rf"has dtype {dtype}"):
        ProceduralMemoryBank.load(bank)
    with pytest.raises(BankFormatError, match="LoRA weights are floating point"):
        LoRAAdapter.from_state_dict({"0.lora_A.weight": torch.ones(2, 3, dtype=dtype),
                                     "0.lora_B.weight": torch.ones(4, 2)}, lora_alpha=4)


def test_a_float16_adapter_still_loads(tmp_path):
    bank = memory_bank(1).save(tmp_path / "bank")
    _retype_adapter(bank, torch.float16)
    assert version_of(ProceduralMemoryBank.load(bank)) == 1


def test_int8_embeddings_are_refused(tmp_path):
    bank = memory_bank(1).save(tmp_path / "bank")
    p = bank / "embeddings.safetensors"
    t = load_file(p)
    save_file({"embeddings": (t["embeddings"] * 100).to(torch.int8)}, p, metadata={"embedder_id": "x"})
    meta = json.loads((bank / "bank.json").read_text())
    meta["embeddings"]["sha256"] = sha(p)
    (bank / "bank.json").write_text(json.dumps(meta))
    with pytest.raises(BankFormatError, match=r"embeddings\.safetensors: tensor 'embeddings' has dtype int8"):
        ProceduralMemoryBank.load(bank)


def test_integer_prototypes_are_refused(tmp_path):
    bank = prototype_bank(1).save(tmp_path / "protos")
    p = bank / "prototypes.safetensors"
    t = load_file(p)
    save_file({"keys": t["keys"].to(torch.int8), "prototypes": t["prototypes"]}, p)
    meta = json.loads((bank / "prototypes.json").read_text())
    meta["sha256"]["prototypes.safetensors"] = sha(p)
    (bank / "prototypes.json").write_text(json.dumps(meta))
    with pytest.raises(BankFormatError, match=r"prototypes\.safetensors: tensor 'keys' has dtype torch\.int8"):
        PrototypeBank.load(bank)


def test_checkpoint_tensors_are_type_checked(tmp_path):
    path = save_checkpoint(tmp_path / "ck", format=FMT, meta={}, tensors={"w": torch.ones(3, dtype=torch.bool)})
    with pytest.raises(CheckpointError, match=r"model\.safetensors: tensor 'w' has dtype torch\.bool"):
        load_checkpoint(path, format=FMT)
    net = torch.nn.Linear(3, 2)
    net.register_buffer("index", torch.arange(3))
    good = net.state_dict()
    check_tensors(good, good, file="f")
    check_tensors({**good, "weight": good["weight"].double(), "index": good["index"].int()}, good, file="f")  # casts
    for name, bad in [("weight", good["weight"].to(torch.int8)), ("index", good["index"].float()),
                      ("index", torch.ones(3, dtype=torch.bool))]:
        with pytest.raises(CheckpointError, match=rf"f: tensor '{name}' has dtype {bad.dtype}"):
            check_tensors({**good, name: bad}, good, file="f")


def test_a_policy_checkpoint_with_int8_weights_is_refused(tmp_path):
    from vlapro_envs.policies.base import BasePolicy, PolicyConfig, PolicyConfigError, load_policy, save_policy

    path = save_policy(BasePolicy(PolicyConfig(hidden=(8,), horizon=2)), tmp_path / "policy")
    w = path / "model.safetensors"
    t = load_file(w)
    name = next(k for k, v in t.items() if v.is_floating_point())
    save_file({**t, name: t[name].to(torch.int8)}, w, metadata={"format": "pt"})
    meta = json.loads((path / "config.json").read_text())
    meta["weights"]["sha256"] = sha(w)
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyConfigError, match=rf"tensor '{name}' has dtype torch\.int8; the model's is torch\.float32"):
        load_policy(path)


# ------------------------------------------------------------------ names


@pytest.mark.parametrize("kind", ["memory", "prototype", "checkpoint"])
def test_the_longest_legal_name_saves_and_loads(tmp_path, kind):
    path = tmp_path / ("é" * 127)  # 254 bytes, multi-byte characters: the cut falls inside none of them
    make(kind, 0).save(path)
    make(kind, 1).save(path)
    assert version_of(load(kind, path)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    f = tmp_path / ("x" * 255)
    atomic_write_text(f, "ok")
    assert f.read_text() == "ok"


def test_names_with_pattern_characters_or_a_temp_look_are_kept_apart(tmp_path):
    a = make("checkpoint", 0).save(tmp_path / "a[1]*")
    lookalike = make("checkpoint", 1).save(tmp_path / "b.tmp-1")
    keep = tmp_path / ".b.tmp-1.tmp-0123abcd"  # an unfinished save of "b.tmp-1", not of "b"
    keep.mkdir()
    assert leftovers(tmp_path / "b") == [] and leftovers(lookalike) == [keep]
    make("checkpoint", 2).save(tmp_path / "b")
    assert keep.is_dir() and version_of(load("checkpoint", lookalike)) == 1
    make("checkpoint", 3).save(a)
    assert version_of(load("checkpoint", a)) == 3


@pytest.mark.parametrize("call", [
    lambda p: make("memory", 0).save(p), lambda p: ProceduralMemoryBank.load(p),
    lambda p: make("prototype", 0).save(p), lambda p: PrototypeBank.load(p),
    lambda p: make("checkpoint", 0).save(p), lambda p: load_checkpoint(p, format=FMT),
    lambda p: atomic_write_text(p, "x"),
], ids=["bank-save", "bank-load", "proto-save", "proto-load", "ckpt-save", "ckpt-load", "write"])
def test_a_nul_in_a_path_is_a_typed_error(tmp_path, call):
    with pytest.raises(ArtifactFormatError, match="NUL character"):
        call(str(tmp_path / "a\0b"))
    assert list(tmp_path.iterdir()) == []
