"""Shared fixtures of the memory tests: small modules, random LoRA state dicts, exact-match banks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from vlapro_envs.memory import ExactMatchEmbedder, FunctionEmbedder, ProceduralMemoryBank, ProceduralState
from vlapro_envs.memory.embedders import schema_texts
from vlapro_envs.schema import SCHEMA

torch.set_num_threads(1)


def mlp(width: int = 16, depth: int = 3) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(depth):
        layers.append(nn.Linear(width, width))
        if i < depth - 1:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def random_lora(module: nn.Module, r: int = 4, seed: int = 0, names=None, scale: float = 0.2) -> dict:
    """A peft-keyed LoRA state dict with non-zero A and B for every (or the named) nn.Linear."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for name, m in module.named_modules():
        if isinstance(m, nn.Linear) and (names is None or name in names):
            sd[f"base_model.model.{name}.lora_A.weight"] = torch.randn(r, m.in_features, generator=g) * scale
            sd[f"base_model.model.{name}.lora_B.weight"] = torch.randn(m.out_features, r, generator=g) * scale
    return sd


def state(action="pick", shape="cuboid", orient="vertical", point="center", subtask="") -> ProceduralState:
    return ProceduralState(subtask, action, shape, orient, point)


def random_states(rng: np.random.Generator, n: int) -> list[ProceduralState]:
    pick = lambda f: SCHEMA[f][rng.integers(len(SCHEMA[f]))]  # noqa: E731
    return [state(pick("action"), pick("entity_shape"), pick("ee_orientation"), pick("target_point")) for _ in range(n)]


def random_embedder(dim: int = 24, seed: int = 0) -> FunctionEmbedder:
    """A user-style embedder: a fixed random vector per text (no ties between distinct texts)."""
    rng = np.random.default_rng(seed)
    table = {t: rng.normal(size=dim) for t in schema_texts()}
    return FunctionEmbedder(lambda texts: [table[t] for t in texts], id=f"random-{dim}-{seed}")


@pytest.fixture
def small_bank() -> ProceduralMemoryBank:
    net = mlp()
    bank = ProceduralMemoryBank(ExactMatchEmbedder())
    bank.add("pick-puck", [state("pick", "upright_cylindrical"), state("place", "cuboid", point="top")],
             random_lora(net, seed=1), lora_alpha=8)
    bank.add("press-button", [state("press", "button", orient="horizontal", point="front")],
             random_lora(net, seed=2), lora_alpha=8)
    bank.add("push-block", [state("push", "cuboid", orient="horizontal", point="back")],
             random_lora(net, seed=3), lora_alpha=8)
    return bank
