"""Shared by the pipeline and evaluation tests: a model-free text embedder and a tiny pipeline."""

from __future__ import annotations

from vlapro_envs.experiments.embedders import resolve_embedder
from vlapro_envs.policies.base import PolicyConfig
from vlapro_envs.policies.train import LoRATrainConfig, TrainConfig
from vlapro_envs.experiments.pipeline import PipelineConfig


HASH = resolve_embedder("hash")
"""Deterministic 384-dim pseudo-embeddings (one per distinct text), so tests need no model; worker
processes build the same one from its name, ``"hash"``."""


def tiny_pipeline() -> PipelineConfig:
    """Two seen tasks, one pretrain task, two demos each, a few dozen training steps."""
    tc = dict(batch_size=32, progress=False, log_every=5)
    return PipelineConfig(
        seen_tasks=("reach", "push"), pretrain_tasks=("push-back",), episodes_seen=2, episodes_pretrain=2,
        policy=PolicyConfig(hidden=(32, 32), language_dim=8),
        pretrain=TrainConfig(steps=20, **tc),
        base_lora=LoRATrainConfig(r=2, alpha=2, train=TrainConfig(steps=15, lr=3e-3, **tc)),
        task_lora=LoRATrainConfig(r=2, alpha=2, train=TrainConfig(steps=10, lr=3e-3, instruction_dropout=0.5, **tc)),
    )
