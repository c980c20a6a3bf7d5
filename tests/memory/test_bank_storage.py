"""The bank on disk: round trip, atomic save, and typed errors for every kind of bad file."""

import json
import shutil

import pytest
import torch

from conftest import mlp, random_lora, state
from vlapro_envs.memory import (
    AdapterShapeError,
    BankFormatError,
    ChecksumError,
    DuplicateTaskError,
    EmbeddingError,
    ExactMatchEmbedder,
    LoRAAdapter,
    ProceduralMemoryBank,
    RetrievalConfig,
    SchemaVersionError,
    attach,
)


@pytest.fixture
def saved(small_bank, tmp_path):
    path = small_bank.save(tmp_path / "bank")
    return small_bank, path


def edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_round_trip(saved):
    bank, path = saved
    assert sorted(p.name for p in path.iterdir()) == ["adapters", "bank.json", "embedding_texts.json", "embeddings.safetensors"]
    assert sorted(p.name for p in (path / "adapters" / "000").iterdir()) == ["adapter_config.json", "adapter_model.safetensors"]
    meta = json.loads((path / "bank.json").read_text())
    assert meta["schema_version"] and meta["embedder_id"] == bank.embedder_id
    assert set(meta["entries"][0]) >= {"task", "states", "adapter", "sha256"}
    loaded = ProceduralMemoryBank.load(path, module=mlp())
    assert loaded.tasks == bank.tasks and loaded.states("pick-puck") == bank.states("pick-puck")
    q = state("press", "button")
    assert [(r.task, r.score, r.weight) for r in loaded.retrieve(q, k=3)] == [
        (r.task, r.score, r.weight) for r in bank.retrieve(q, k=3)
    ]
    for t in bank.tasks:
        for name, layer in bank.adapter(t).layers.items():
            other = loaded.adapter(t).layers[name]
            assert torch.equal(layer.A, other.A) and torch.equal(layer.B, other.B) and layer.scaling == other.scaling
    attach(mlp(), loaded)  # adapters fit the module
    assert ProceduralMemoryBank.load(path, embedder=ExactMatchEmbedder()).tasks == bank.tasks


def test_add_after_load_and_overwrite(saved, tmp_path):
    bank, path = saved
    loaded = ProceduralMemoryBank.load(path)
    loaded.add("pull-lever", [state("pull", "lever")], random_lora(mlp(), seed=9), lora_alpha=8)
    loaded.save(path)
    assert ProceduralMemoryBank.load(path).tasks[-1] == "pull-lever"
    assert [p.name for p in tmp_path.iterdir()] == ["bank"]  # no temporary or backup left


def test_crash_mid_save_leaves_old_bank_loadable(saved, monkeypatch, tmp_path):
    bank, path = saved
    bank.add("pull-lever", [state("pull", "lever")], random_lora(mlp(), seed=9), lora_alpha=8)
    calls = {"n": 0}
    real_write = LoRAAdapter.write

    def failing_write(self, p):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full (simulated)")
        return real_write(self, p)

    monkeypatch.setattr(LoRAAdapter, "write", failing_write)
    with pytest.raises(OSError, match="simulated"):
        bank.save(path)
    assert ProceduralMemoryBank.load(path).tasks == ["pick-puck", "press-button", "push-block"]
    assert [p.name for p in tmp_path.iterdir()] == ["bank"]


def test_crash_between_renames_is_recovered(saved):
    bank, path = saved
    backup = path.with_name(".bank.old-deadbeef")
    shutil.copytree(path, path.with_name(".bank.tmp-deadbeef"))  # the new copy, complete
    path.rename(backup)  # what a crash after the first rename leaves: the pair of one save
    listing = sorted(p.name for p in path.parent.iterdir())
    assert ProceduralMemoryBank.load(path).tasks == bank.tasks
    assert sorted(p.name for p in path.parent.iterdir()) == listing  # load() changed nothing


def test_lone_old_copy_of_a_deleted_bank_is_not_resurrected(saved):
    _, path = saved
    path.rename(path.with_name(".bank.old-deadbeef"))  # a killed clean-up, then the user deleted the bank
    with pytest.raises(BankFormatError, match="never resurrected"):
        ProceduralMemoryBank.load(path)


# ----------------------------------------------------------------- malformed banks
def test_missing_bank_json(saved):
    _, path = saved
    (path / "bank.json").unlink()
    with pytest.raises(BankFormatError, match="bank.json is missing"):
        ProceduralMemoryBank.load(path)
    with pytest.raises(BankFormatError, match="no memory bank directory"):
        ProceduralMemoryBank.load(path.with_name("nowhere"))


def test_bad_json(saved):
    _, path = saved
    (path / "bank.json").write_text("{\"format\": ")
    with pytest.raises(BankFormatError, match="bank.json is not valid JSON"):
        ProceduralMemoryBank.load(path)


@pytest.mark.parametrize(
    "edit, error, needle",
    [
        (lambda m: m.update(schema_version="vlapro-metaworld/0"), SchemaVersionError, "schema 'vlapro-metaworld/0'"),
        (lambda m: m.update(format="vlapro-memory-bank/9"), SchemaVersionError, "format 'vlapro-memory-bank/9'"),
        (lambda m: m.pop("entries"), BankFormatError, "missing keys ['entries']"),
        (lambda m: m["entries"][0]["states"][0].update(action="grab"), BankFormatError, "entries[0] (task 'pick-puck'): action='grab'"),
        (lambda m: m["entries"][1].update(task="pick-puck"), DuplicateTaskError, "'pick-puck' is already in the bank"),
        (lambda m: m["entries"][0].update(adapter="../elsewhere"), BankFormatError, "must be relative and inside"),
        (lambda m: m["entries"][0]["sha256"].update({"adapter_model.safetensors": "0" * 64}), ChecksumError, "adapter_model.safetensors: sha256 is"),
        (lambda m: m["retrieval_config"].update(k=-1), BankFormatError, "retrieval_config: k must be"),
    ],
)
def test_bad_bank_json_fields(saved, edit, error, needle):
    _, path = saved
    edit_json(path / "bank.json", edit)
    with pytest.raises(error) as info:
        ProceduralMemoryBank.load(path)
    assert needle in str(info.value)


def test_truncated_safetensors_fails_its_checksum(saved):
    _, path = saved
    f = path / "adapters" / "001" / "adapter_model.safetensors"
    f.write_bytes(f.read_bytes()[:40])
    with pytest.raises(ChecksumError, match=r"adapters/001/adapter_model.safetensors: sha256"):
        ProceduralMemoryBank.load(path)


def test_corrupt_safetensors_with_matching_checksum(saved):
    import hashlib

    _, path = saved
    f = path / "adapters" / "000" / "adapter_model.safetensors"
    f.write_bytes(b"\xff" * 64)
    edit_json(path / "bank.json", lambda m: m["entries"][0]["sha256"].update(
        {"adapter_model.safetensors": hashlib.sha256(b"\xff" * 64).hexdigest()}))
    with pytest.raises(BankFormatError, match="not a readable safetensors file"):
        ProceduralMemoryBank.load(path)


def test_corrupt_embedding_cache(saved):
    _, path = saved
    f = path / "embeddings.safetensors"
    f.write_bytes(f.read_bytes()[:-8])
    with pytest.raises(ChecksumError, match="embeddings.safetensors: sha256"):
        ProceduralMemoryBank.load(path)


def test_adapter_for_another_architecture_on_load(saved):
    _, path = saved
    with pytest.raises(AdapterShapeError, match=r"adapters/000 \(task 'pick-puck'\): layer '0' is Linear\(32, 32\)"):
        ProceduralMemoryBank.load(path, module=mlp(32))


def test_unsupported_peft_option(saved):
    _, path = saved
    cfg = path / "adapters" / "000" / "adapter_config.json"
    edit_json(cfg, lambda c: c.update(use_dora=True))
    edit_json(path / "bank.json", lambda m: m["entries"][0]["sha256"].update(
        {"adapter_config.json": __import__("hashlib").sha256(cfg.read_bytes()).hexdigest()}))
    with pytest.raises(BankFormatError, match="'use_dora' is not supported"):
        ProceduralMemoryBank.load(path)


def test_embedder_mismatch(saved):
    from conftest import random_embedder

    _, path = saved
    with pytest.raises(EmbeddingError, match="embedded with 'exact-match/"):
        ProceduralMemoryBank.load(path, embedder=random_embedder())


def test_duplicate_task_and_bad_arguments(small_bank):
    from vlapro_envs.memory import MemoryBankError

    lora = random_lora(mlp())
    with pytest.raises(DuplicateTaskError, match="'push-block' is already in the bank"):
        small_bank.add("push-block", [state()], lora, lora_alpha=1)
    with pytest.raises(AdapterShapeError, match="layer '0' maps 8 -> 8 features"):
        small_bank.add("narrow", [state()], random_lora(mlp(8)), lora_alpha=1)
    with pytest.raises(MemoryBankError, match="task must be a non-empty string, got 3"):
        small_bank.add(3, [state()], lora, lora_alpha=1)
    with pytest.raises(MemoryBankError, match="config must be a RetrievalConfig"):
        ProceduralMemoryBank(ExactMatchEmbedder(), config={"k": 1})
    with pytest.raises(BankFormatError, match="key 'weird' is not a LoRA A/B weight"):
        small_bank.add("x", [state()], {"weird": torch.ones(1)}, lora_alpha=1)
    with pytest.raises(BankFormatError, match="holds NaN or inf"):
        small_bank.add("x", [state()], {k: v * float("nan") for k, v in lora.items()}, lora_alpha=1)
    assert isinstance(small_bank.config, RetrievalConfig)


def test_no_pickle_in_package():
    import pathlib

    import vlapro_envs.memory

    src = " ".join(p.read_text() for p in pathlib.Path(vlapro_envs.memory.__file__).parent.glob("*.py"))
    assert "torch.load" not in src and "import pickle" not in src


def test_saved_dir_copy_is_independent(saved, tmp_path):
    bank, path = saved
    shutil.copytree(path, tmp_path / "copy")
    assert ProceduralMemoryBank.load(tmp_path / "copy").tasks == bank.tasks
