"""Malformed bank files and bank calls: every case a typed error naming the file and the problem,
with a short message; saves refuse to replace what is not a bank; one writer at a time."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from robust_helpers import lora, memory_bank, mlp, prototype_bank, version_of
from vlapro_envs.errors import VLAProError
from vlapro_envs.memory import ProceduralMemoryBank, ProceduralState, attach
from vlapro_envs.memory.errors import BankFormatError, FusionError, MemoryBankError, UnknownTaskError
from vlapro_envs.memory.prototypes import PrototypeBank
from vlapro_envs.storage import SaveLockedError, SaveTargetError, path_lock

MAX_MESSAGE = 800


def sha(p) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def edit_meta(bank, fn) -> None:
    meta = json.loads((bank / "bank.json").read_text())
    fn(meta)
    (bank / "bank.json").write_text(json.dumps(meta))


def rehash(bank) -> None:
    """Record the current sha256 of every file, so a test reaches the check after the checksum."""
    def fix(meta):
        for e in meta["entries"]:
            for name in e["sha256"]:
                e["sha256"][name] = sha(bank / e["adapter"] / name)
        meta["embeddings"]["sha256"] = sha(bank / meta["embeddings"]["file"])
        meta["embeddings"]["texts_sha256"] = sha(bank / meta["embeddings"]["texts_file"])
    edit_meta(bank, fix)


def edit_adapter_config(bank, **changes) -> None:
    p = bank / "adapters" / "000" / "adapter_config.json"
    cfg = json.loads(p.read_text())
    cfg.update(changes)
    p.write_text(json.dumps(cfg))
    rehash(bank)


def symlink_out(bank, rel, outside) -> None:
    target = outside / os.path.basename(rel)
    shutil.move(str(bank / rel), target)
    os.symlink(target, bank / rel)


def scale_weights(bank, factor) -> None:
    p = bank / "adapters" / "000" / "adapter_model.safetensors"
    t = load_file(p)
    save_file({k: v * factor for k, v in t.items()}, p, metadata={"format": "pt"})
    rehash(bank)


BAD_BANK_FILES = [
    ("adapter file symlinked out", lambda b, o: symlink_out(b, "adapters/000/adapter_model.safetensors", o), "outside the bank"),
    ("adapter folder symlinked out", lambda b, o: symlink_out(b, "adapters/000", o), "outside the bank"),
    ("embeddings symlinked out", lambda b, o: symlink_out(b, "embeddings.safetensors", o), "outside the bank"),
    ("bank.json symlinked out", lambda b, o: symlink_out(b, "bank.json", o), "outside the bank"),
    ("shapes edited", lambda b, o: edit_meta(b, lambda m: m["entries"][0].update(shapes={"0": [[9, 9], [9, 9]]})), "'shapes' records"),
    ("shapes missing", lambda b, o: edit_meta(b, lambda m: m["entries"][0].pop("shapes")), "shapes"),
    ("lora_alpha 1e308", lambda b, o: edit_adapter_config(b, lora_alpha=1e308), "lora_alpha"),
    ("lora_alpha -1e9", lambda b, o: edit_adapter_config(b, lora_alpha=-1e9), "lora_alpha"),
    ("lora_alpha string", lambda b, o: edit_adapter_config(b, lora_alpha="8"), "lora_alpha"),
    ("alpha_pattern huge", lambda b, o: edit_adapter_config(b, alpha_pattern={"0": 1e300}), "alpha_pattern"),
    ("rank_pattern float", lambda b, o: edit_adapter_config(b, rank_pattern={"0": 2.5}), "rank_pattern"),
    ("bad regex pattern", lambda b, o: edit_adapter_config(b, alpha_pattern={"(": 2.0}), "regular expression"),
    ("huge weights", lambda b, o: scale_weights(b, 1e33), "exceeds 1e30"),
    ("entries not a list", lambda b, o: edit_meta(b, lambda m: m.update(entries={"a": 1})), "'entries' must be a list"),
    ("entry not an object", lambda b, o: edit_meta(b, lambda m: m["entries"].__setitem__(0, "x")), "entries[0]"),
    ("embedding_dim negative", lambda b, o: edit_meta(b, lambda m: m.update(embedding_dim=-1)), "embedding_dim"),
    ("embedding_dim bool", lambda b, o: edit_meta(b, lambda m: m.update(embedding_dim=True)), "embedding_dim"),
    ("embedder_id number", lambda b, o: edit_meta(b, lambda m: m.update(embedder_id=5)), "embedder_id"),
    ("format huge", lambda b, o: edit_meta(b, lambda m: m.update(format="f" * 10**6)), "is not supported"),
    ("bank.json a list", lambda b, o: (b / "bank.json").write_text("[]"), "must be a JSON object"),
    ("bank.json NaN", lambda b, o: (b / "bank.json").write_text('{"format": NaN}'), "not valid JSON"),
    ("bank.json 5 MB junk", lambda b, o: (b / "bank.json").write_text("x" * 5_000_000), "not valid JSON"),
    ("bank.json deep", lambda b, o: (b / "bank.json").write_text("[" * 100_000), "not valid JSON"),
    ("bank.json binary", lambda b, o: (b / "bank.json").write_bytes(b"\xff\xfe\x00"), "not valid JSON"),
    ("adapter path absolute", lambda b, o: edit_meta(b, lambda m: m["entries"][0].update(adapter=str(o))), "must be relative"),
    ("adapter path ..", lambda b, o: edit_meta(b, lambda m: m["entries"][0].update(adapter="../x")), "must be relative"),
    ("adapter path number", lambda b, o: edit_meta(b, lambda m: m["entries"][0].update(adapter=3)), "must be relative"),
    ("weights truncated", lambda b, o: (b / "adapters/000/adapter_model.safetensors").write_bytes(b"\x08\x00"), "sha256"),
    ("states huge value", lambda b, o: edit_meta(b, lambda m: m["entries"][0]["states"][0].update(action="a" * 10**6)), "is not allowed"),
    ("states not a list", lambda b, o: edit_meta(b, lambda m: m["entries"][0].update(states="pick")), "'states' must be a list"),
    ("sha256 not a dict", lambda b, o: edit_meta(b, lambda m: m["entries"][0].update(sha256=[1])), "'sha256' must map"),
    ("bank folder is a file", lambda b, o: (shutil.rmtree(b), b.write_text("x")), "no memory bank directory"),
]


@pytest.mark.parametrize("name, corrupt, needle", BAD_BANK_FILES, ids=[c[0] for c in BAD_BANK_FILES])
def test_bad_bank_files(tmp_path, name, corrupt, needle):
    bank = memory_bank(1).save(tmp_path / "bank")
    outside = tmp_path / "outside"
    outside.mkdir()
    corrupt(bank, outside)
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    with pytest.raises(MemoryBankError) as info:
        ProceduralMemoryBank.load(bank)
    msg = str(info.value)
    assert isinstance(info.value, VLAProError) and len(msg) <= MAX_MESSAGE and needle in msg, msg[:400]
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # load() changed nothing


def test_symlinks_inside_the_bank_are_fine(tmp_path):
    bank = memory_bank(1).save(tmp_path / "bank")
    shutil.move(str(bank / "adapters" / "001"), bank / "adapters" / "real")
    os.symlink("real", bank / "adapters" / "001")
    assert version_of(ProceduralMemoryBank.load(bank)) == 1


BAD_PROTOTYPE_FILES = [
    ("tasks not a list", lambda b: edit_json(b / "prototypes.json", lambda m: m.update(tasks=3)), "'tasks' must be a list"),
    ("tasks a string", lambda b: edit_json(b / "prototypes.json", lambda m: m.update(tasks="t0t1")), "'tasks' must be a list"),
    ("task count mismatch", lambda b: edit_json(b / "prototypes.json", lambda m: m.update(tasks=["a"])), "must match"),
    ("K = 0", lambda b: edit_json(b / "prototypes.json", lambda m: m["config"].update(K=0)), "bad config"),
    ("config a list", lambda b: edit_json(b / "prototypes.json", lambda m: m.update(config=[1])), "bad config"),
    ("sha mismatch", lambda b: edit_json(b / "prototypes.json", lambda m: m.update(sha256={"prototypes.safetensors": "0"})), "sha256"),
    ("format", lambda b: edit_json(b / "prototypes.json", lambda m: m.update(format="x" * 10**6)), "is not supported"),
    ("tensor symlinked out", lambda b: symlink_out(b, "prototypes.safetensors", b.parent / "outside"), "outside the bank"),
]


def edit_json(p, fn) -> None:
    meta = json.loads(p.read_text())
    fn(meta)
    p.write_text(json.dumps(meta))


@pytest.mark.parametrize("name, corrupt, needle", BAD_PROTOTYPE_FILES, ids=[c[0] for c in BAD_PROTOTYPE_FILES])
def test_bad_prototype_files(tmp_path, name, corrupt, needle):
    bank = prototype_bank(1).save(tmp_path / "protos")
    (tmp_path / "outside").mkdir()
    corrupt(bank)
    with pytest.raises(MemoryBankError) as info:
        PrototypeBank.load(bank)
    assert len(str(info.value)) <= MAX_MESSAGE and needle in str(info.value), str(info.value)[:300]


@pytest.mark.parametrize("kind", ["memory", "prototype"])
def test_save_refuses_to_replace_what_is_not_a_bank(tmp_path, kind):
    bank = memory_bank(0) if kind == "memory" else prototype_bank(0)
    f = tmp_path / "notes.txt"
    f.write_text("precious")
    with pytest.raises(SaveTargetError, match="regular file"):
        bank.save(f)
    assert f.read_text() == "precious"
    d = tmp_path / "photos"
    d.mkdir()
    (d / "a.jpg").write_bytes(b"precious")
    with pytest.raises(SaveTargetError, match="holds no"):
        bank.save(d)
    assert (d / "a.jpg").read_bytes() == b"precious"
    real = bank.save(tmp_path / "real")
    link = tmp_path / "link"
    os.symlink(real, link)
    with pytest.raises(SaveTargetError, match="symlink"):
        bank.save(link)
    (tmp_path / "empty").mkdir()
    bank.save(tmp_path / "empty")  # an empty folder is fine
    bank.save(real)  # so is an existing bank of the same kind
    assert isinstance(SaveTargetError("x"), (VLAProError, FileExistsError))


def test_a_second_writer_is_refused(tmp_path):
    path = tmp_path / "bank"
    with path_lock(path, "a memory bank"):
        with pytest.raises(SaveLockedError, match=f"pid {os.getpid()}"):
            memory_bank(0).save(path)
    memory_bank(0).save(path)  # free again
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank"]  # the lock file went with the lock


@pytest.mark.parametrize("alpha", [1e308, -1e308, 1e4, math.inf, math.nan, "1", True, None, [1], torch.tensor([1.0, 2.0])])
def test_bad_fusion_alphas(alpha):
    net = mlp()
    handle = attach(net, memory_bank(1))
    x = torch.randn(3, 8)
    base = net(x)
    with pytest.raises(FusionError) as info:
        handle.activate({"t0": alpha})
    assert len(str(info.value)) <= MAX_MESSAGE
    assert torch.equal(net(x), base)  # nothing half-activated
    handle.activate({"t0": 1e3})  # the largest allowed: finite outputs
    assert torch.isfinite(net(x)).all()


@pytest.mark.parametrize("alphas", [None, 5, "t0", [1, 2], {"x" * 10**6: 1.0}, {("t0",): 1.0}])
def test_bad_fusion_sets(alphas):
    handle = attach(mlp(), memory_bank(1))
    with pytest.raises((MemoryBankError, UnknownTaskError)) as info:  # an unknown task is the suite's one error
        handle.activate(alphas)
    assert len(str(info.value)) <= MAX_MESSAGE


LORA_ALPHAS = [1e308, math.inf, math.nan, None, "8", True, -2e6]


@pytest.mark.parametrize("lora_alpha", LORA_ALPHAS)
def test_bad_lora_alpha_on_add(lora_alpha):
    bank = ProceduralMemoryBank(memory_bank(0)._cache.embedder)
    with pytest.raises(BankFormatError, match="lora_alpha"):
        bank.add("t", [ProceduralState("", "pick", "cuboid", "vertical", "center")], lora(mlp(), 0), lora_alpha=lora_alpha)


@pytest.mark.parametrize("task", [None, "", 5, ("t",)])
def test_bad_task_names_on_add(task):
    bank = memory_bank(0)
    with pytest.raises(MemoryBankError) as info:
        bank.add(task, [ProceduralState("", "pick", "cuboid", "vertical", "center")], lora(mlp(), 0), lora_alpha=4)
    assert len(str(info.value)) <= MAX_MESSAGE


PROTO_QUERIES = [torch.full((4,), math.nan), torch.zeros(5), "x", None, torch.zeros(4, dtype=torch.complex64),
                 torch.ones(4, dtype=torch.bool), __import__("numpy").zeros(4, dtype=complex), torch.zeros(2, 3, 4)]


@pytest.mark.parametrize("query", PROTO_QUERIES, ids=[f"pq{i}" for i in range(len(PROTO_QUERIES))])
def test_bad_prototype_queries(query):
    with pytest.raises(MemoryBankError) as info:
        prototype_bank(2).retrieve(query)
    assert len(str(info.value)) <= MAX_MESSAGE


BAD_K = [True, 0, -1, 10**9, "2", 1.5, math.nan]


@pytest.mark.parametrize("k", BAD_K)
def test_bad_k(k):
    bank = memory_bank(2)
    with pytest.raises(MemoryBankError, match="k"):
        bank.retrieve(ProceduralState("", "pick", "cuboid", "vertical", "center"), k=k)
    with pytest.raises(MemoryBankError, match="k"):
        prototype_bank(2).retrieve(torch.zeros(4), K=k)


@pytest.mark.parametrize("path", [None, 5, "", b"bank", ["bank"]])
def test_bad_paths(path):
    for call in (lambda: memory_bank(0).save(path), lambda: ProceduralMemoryBank.load(path),
                 lambda: prototype_bank(0).save(path), lambda: PrototypeBank.load(path)):
        with pytest.raises(BankFormatError, match="must be a non-empty str or os.PathLike"):
            call()
