"""BehaviorVLA prototype bank: eq. 6 pooling, storage, typed errors."""

import json

import pytest
import torch

from vlapro_envs.memory import BankFormatError, ChecksumError, EmptyBankError, MemoryBankError, PrototypeBank, RetrievalError, SchemaVersionError
from vlapro_envs.memory.prototypes import PrototypeConfig


def filled(n=8, dk=6, dp=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    bank = PrototypeBank()
    bank.add(torch.randn(n, dk, generator=g), torch.randn(n, dp, generator=g), [f"task{i % 3}" for i in range(n)])
    return bank


def test_equation_6_by_hand():
    bank = filled()
    q = torch.randn(6)
    r = bank.retrieve(q)
    logits = bank.keys @ q
    top = torch.argsort(logits, descending=True)[:5]
    w = torch.softmax(logits[top] / bank.config.kappa, 0)
    assert r.indices.tolist() == top.tolist() and torch.allclose(r.weights, w)
    assert torch.allclose(r.prototype, (w[:, None] * bank.prototypes[top]).sum(0))
    assert r.tasks == [bank.tasks[i] for i in top.tolist()] and bank.config.K == 5


def test_kappa_and_batch():
    bank = filled()
    bank.config = PrototypeConfig(K=3, kappa=1e-4)
    q = torch.randn(2, 6)
    r = bank.retrieve(q)
    assert r.prototype.shape == (2, 4) and r.indices.shape == (2, 3)
    assert torch.allclose(r.prototype[0], bank.prototypes[r.indices[0, 0]], atol=1e-4)  # kappa -> 0: argmax


def test_round_trip(tmp_path):
    bank = filled()
    bank.save(tmp_path / "protos")
    other = PrototypeBank.load(tmp_path / "protos")
    q = torch.randn(6)
    assert torch.equal(other.retrieve(q).prototype, bank.retrieve(q).prototype) and other.tasks == bank.tasks


def test_typed_errors(tmp_path):
    bank = filled()
    with pytest.raises(EmptyBankError):
        PrototypeBank().retrieve(torch.zeros(3))
    with pytest.raises(RetrievalError, match="K=9 is larger|k=9 is larger"):
        bank.retrieve(torch.zeros(6), K=9)
    with pytest.raises(MemoryBankError, match="query has dimension 5, the bank's is 6"):
        bank.retrieve(torch.zeros(5))
    with pytest.raises(MemoryBankError, match="keys holds NaN"):
        bank.add(torch.full((1, 6), float("nan")), torch.zeros(1, 4), ["x"])
    with pytest.raises(MemoryBankError, match="must match"):
        bank.add(torch.zeros(2, 6), torch.zeros(1, 4), ["x"])
    with pytest.raises(RetrievalError, match="kappa must be a finite number > 0, got -1"):
        PrototypeConfig(kappa=-1)
    path = bank.save(tmp_path / "p")
    (path / "prototypes.safetensors").write_bytes(b"junk")
    with pytest.raises(ChecksumError, match="prototypes.safetensors: sha256"):
        PrototypeBank.load(path)
    meta = json.loads((path / "prototypes.json").read_text())
    meta["format"] = "behaviorvla-prototype-bank/7"
    (path / "prototypes.json").write_text(json.dumps(meta))
    with pytest.raises(SchemaVersionError):
        PrototypeBank.load(path)
    (path / "prototypes.json").unlink()
    with pytest.raises(BankFormatError, match="prototypes.json is missing"):
        PrototypeBank.load(path)
