"""Torch policies and the data they train on; importing the package loads numpy only.

:mod:`vlapro_envs.policies.data`: fixed-length training windows (action chunks) read from Minari
demonstration datasets (``minari`` and ``torch`` load on first use). :mod:`vlapro_envs.policies.base`: the
base policy (state + instruction embedding -> action chunk), its checkpoints and runner;
:mod:`vlapro_envs.policies.train`: VLA-Pro Algorithm 1's training loops (backbone, base LoRA, task LoRAs);
:mod:`vlapro_envs.policies.extractors`: the procedural state extractors of VLA-Pro eq. 3 (oracle, VLM, learned);
:mod:`vlapro_envs.policies.vbe`: BehaviorVLA's Visuomotor Behavior Encoder (eq. 2-5) and online phase state (eq. 7);
:mod:`vlapro_envs.policies.behavior_data` / :mod:`vlapro_envs.policies.stage1`: its training sequences and stage-1 losses
(eq. 13-16); :mod:`vlapro_envs.policies.pbd`: the phase-conditioned prior (eq. 8-10, 20); :mod:`vlapro_envs.policies.flow`:
the guided flow-matching policy (eq. 11-12, 18-19); :mod:`vlapro_envs.policies.behavior_vla`: the assembled
model, stage 2 (eq. 17), the online prior and the run-time policy; :mod:`vlapro_envs.policies.residual`:
SB3 PPO/SAC whose residual correction of a prior starts at zero (for ``PhasePriorWrapper(residual=True)``).
Their names are exported lazily (PEP 562), so ``import vlapro_envs.policies`` does not import torch.
"""

if __name__ != "vlapro_envs.policies":  # e.g. `import policies` from the repository root
    raise ImportError(f"this folder is the package vlapro_envs.policies; `import vlapro_envs.policies` instead of `import {__name__}`")

from .data import DemoWindows, load_minari_episodes, make_windows

_LAZY = {
    "PolicyConfig": "base",
    "PolicyConfigError": "base",
    "BasePolicy": "base",
    "InstructionEncoder": "base",
    "PolicyRunner": "base",
    "save_policy": "base",
    "load_policy": "base",
    "TrainConfig": "train",
    "LoRATrainConfig": "train",
    "TrainResult": "train",
    "TrainingError": "train",
    "pretrain_backbone": "train",
    "train_base_lora": "train",
    "train_task_lora": "train",
    "merge_adapter": "train",
    "residual_memory": "train",
    "ProceduralStateExtractor": "extractors",
    "OracleExtractor": "extractors",
    "VLMExtractor": "extractors",
    "LearnedExtractor": "extractors",
    "ExtractionError": "extractors",
    "ExtractorFormatError": "extractors",
    "VBE": "vbe",
    "VBEConfig": "vbe",
    "VBEConfigError": "vbe",
    "VBEOutput": "vbe",
    "PhaseState": "vbe",
    "NormStats": "behavior_data",
    "BehaviorSequences": "behavior_data",
    "BehaviorDataError": "behavior_data",
    "Stage1Config": "stage1",
    "Stage1ConfigError": "stage1",
    "train_stage1": "stage1",
    "save_stage1": "stage1",
    "load_stage1": "stage1",
    "PBDConfig": "pbd",
    "PBDConfigError": "pbd",
    "PhaseBehaviorDecoder": "pbd",
    "GaussianPrior": "pbd",
    "prior_nll": "pbd",
    "FlowConfig": "flow",
    "FlowConfigError": "flow",
    "FlowPolicy": "flow",
    "FrameShapeError": "flow",
    "BehaviorVLAConfig": "behavior_vla",
    "BehaviorVLAConfigError": "behavior_vla",
    "BehaviorVLA": "behavior_vla",
    "OnlinePrior": "behavior_vla",
    "BehaviorVLAPolicy": "behavior_vla",
    "build_prototype_bank": "behavior_vla",
    "train_stage2": "behavior_vla",
    "save_behavior_vla": "behavior_vla",
    "load_behavior_vla": "behavior_vla",
    "PretrainedFrameEncoder": "behavior_vla",
    "pretrain_shared_frame_encoder": "behavior_vla",
    "save_frame_encoder": "behavior_vla",
    "load_frame_encoder": "behavior_vla",
    "BEHAVIOR_PRESETS": "behavior_vla",
    "behavior_preset": "behavior_vla",
    "make_residual_model": "residual",
    "residual_policy_kwargs": "residual",
    "CriticWarmup": "residual",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = ["DemoWindows", "load_minari_episodes", "make_windows", *_LAZY]
