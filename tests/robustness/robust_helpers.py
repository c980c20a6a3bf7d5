"""Small banks for the robustness tests (ExactMatchEmbedder: no model download)."""

from __future__ import annotations

import torch
from torch import nn

from vlapro_envs.memory import ExactMatchEmbedder, ProceduralMemoryBank, ProceduralState
from vlapro_envs.memory.prototypes import PrototypeBank, PrototypeConfig

ACTIONS = ("pick", "press", "push", "pull", "turn", "reach")


def mlp(width: int = 8) -> nn.Sequential:
    return nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, 2))


def lora(module: nn.Module, seed: int, r: int = 2) -> dict:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for name, m in module.named_modules():
        if isinstance(m, nn.Linear):
            sd[f"base_model.model.{name}.lora_A.weight"] = torch.randn(r, m.in_features, generator=g) * 0.1
            sd[f"base_model.model.{name}.lora_B.weight"] = torch.randn(m.out_features, r, generator=g) * 0.1
    return sd


def memory_bank(version: int) -> ProceduralMemoryBank:
    """Version v holds v + 1 tasks, ``t0`` .. ``t<v>``: each version is told apart by its tasks."""
    net = mlp()
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    for i in range(version + 1):
        z = ProceduralState("", ACTIONS[i % len(ACTIONS)], "cuboid", "vertical", "center")
        bank.add(f"t{i}", [z], lora(net, seed=i), lora_alpha=4)
    return bank


def prototype_bank(version: int) -> PrototypeBank:
    bank = PrototypeBank(PrototypeConfig(K=1))
    g = torch.Generator().manual_seed(version)
    n = version + 1
    bank.add(torch.randn(n, 4, generator=g), torch.randn(n, 3, generator=g), [f"t{i}" for i in range(n)])
    return bank


class Checkpoint:
    """A model checkpoint (:func:`vlapro_envs.checkpoint.save_checkpoint`) told apart like the banks: version v
    holds tasks ``t0`` .. ``t<v>`` in its JSON and ``v + 1`` in every weight, so a mixed copy is caught."""

    FORMAT = "robust-checkpoint/1"

    def __init__(self, tasks: list) -> None:
        self.tasks = list(tasks)

    def save(self, path):
        from vlapro_envs.checkpoint import save_checkpoint

        return save_checkpoint(path, format=self.FORMAT, meta={"tasks": self.tasks},
                               tensors={"w": torch.full((16, 16), float(len(self.tasks)))})

    @classmethod
    def load(cls, path) -> "Checkpoint":
        from vlapro_envs.checkpoint import load_checkpoint

        meta, tensors = load_checkpoint(path, format=cls.FORMAT)
        assert torch.equal(tensors["w"], torch.full((16, 16), float(len(meta["tasks"])))), "JSON and weights of two saves"
        return cls(meta["tasks"])


def load(kind: str, path):
    if kind == "memory":
        return ProceduralMemoryBank.load(path)
    if kind == "checkpoint":
        return Checkpoint.load(path)
    return PrototypeBank.load(path)


def make(kind: str, version: int):
    if kind == "checkpoint":
        return Checkpoint([f"t{i}" for i in range(version + 1)])
    return memory_bank(version) if kind == "memory" else prototype_bank(version)


def version_of(bank) -> int:
    tasks = bank.tasks
    assert tasks == [f"t{i}" for i in range(len(tasks))]
    return len(tasks) - 1


MAX_MESSAGE = 600
"""The longest error message the robustness tests accept as clear."""


def assert_clear(exc: BaseException, *needles: str, max_message: int = MAX_MESSAGE) -> None:
    """Typed (a project error), short, and naming the problem (every needle in the message)."""
    from vlapro_envs.errors import VLAProError

    assert isinstance(exc, VLAProError), f"{type(exc).__name__}: {exc}"
    msg = str(exc)
    assert 0 < len(msg) <= max_message, len(msg)
    for n in needles:
        assert n in msg, (n, msg)
