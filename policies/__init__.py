"""Torch policies and the data they train on; importing the package loads numpy only.

:mod:`vlapro_envs.policies.data`: fixed-length training windows (action chunks) read from Minari
demonstration datasets (``minari`` and ``torch`` load on first use). :mod:`vlapro_envs.policies.base`: the
base policy (state + instruction embedding -> action chunk), its checkpoints and runner;
:mod:`vlapro_envs.policies.train`: VLA-Pro Algorithm 1's training loops (backbone, base LoRA, task LoRAs).
The procedural state extractors of VLA-Pro eq. 3: :mod:`~vlapro_envs.policies.extractors` (the shared
interface and history rule), :mod:`~vlapro_envs.policies.oracle_extractor`, :mod:`~vlapro_envs.policies.vlm_extractor`
and :mod:`~vlapro_envs.policies.learned_extractor`.
BehaviorVLA: :mod:`~vlapro_envs.policies.vbe`, the Visuomotor Behavior Encoder (eq. 2-5) and online phase state (eq. 7);
:mod:`~vlapro_envs.policies.behavior_data` / :mod:`~vlapro_envs.policies.stage1`: its training sequences and stage-1 losses
(eq. 13-16); :mod:`~vlapro_envs.policies.pbd`: the phase-conditioned prior (eq. 8-10, 20); :mod:`~vlapro_envs.policies.flow`:
the guided flow-matching policy (eq. 11-12, 18-19); :mod:`~vlapro_envs.policies.behavior_config`: the stage-2
configuration and the named sizes; :mod:`~vlapro_envs.policies.behavior_vla`: the assembled model (eq. 1), its
prototype bank and checkpoints; :mod:`~vlapro_envs.policies.stage2`: stage 2 (eq. 17);
:mod:`~vlapro_envs.policies.frame_encoder`: the flow's frame-encoder pretraining (ours);
:mod:`~vlapro_envs.policies.online_prior`: retrieval and the phase prior at run time (eq. 6-10);
:mod:`~vlapro_envs.policies.behavior_policy`: the batched run-time policy; :mod:`~vlapro_envs.policies.behavior_frames`:
camera frames to tensors. :mod:`vlapro_envs.policies.residual`: SB3 PPO/SAC whose residual correction of a
prior starts at zero (for ``PhasePriorWrapper(residual=True)``). :mod:`vlapro_envs.policies.errors`: the
errors for a bad argument or call order. Configuration dataclasses are read by one rule,
:func:`vlapro_envs.config.from_dict`, and raise :class:`vlapro_envs.errors.ConfigError`.
Their names are exported lazily (PEP 562), so ``import vlapro_envs.policies`` does not import torch.
"""

from vlapro_envs.errors import check_import_name

check_import_name(__name__, "policies")  # `import policies` from the repository root is refused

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
    "ExtractionError": "extractors",
    "ExtractorFormatError": "extractors",
    "ExtractorArgumentError": "extractors",
    "ExtractorStateError": "extractors",
    "append_dedup": "extractors",
    "dedup_states": "extractors",
    "OracleExtractor": "oracle_extractor",
    "VLMExtractor": "vlm_extractor",
    "build_prompt": "vlm_extractor",
    "LearnedExtractor": "learned_extractor",
    "PolicyInputError": "errors",
    "PolicyStateError": "errors",
    "UnsupportedModelError": "errors",
    "VBE": "vbe",
    "VBEConfig": "vbe",
    "VBEOutput": "vbe",
    "PhaseState": "vbe",
    "NormStats": "behavior_data",
    "BehaviorSequences": "behavior_data",
    "BehaviorDataError": "behavior_data",
    "Stage1Config": "stage1",
    "train_stage1": "stage1",
    "save_stage1": "stage1",
    "load_stage1": "stage1",
    "PBDConfig": "pbd",
    "PhaseBehaviorDecoder": "pbd",
    "GaussianPrior": "pbd",
    "prior_nll": "pbd",
    "FlowConfig": "flow",
    "FlowPolicy": "flow",
    "FrameShapeError": "flow",
    "BehaviorVLAConfig": "behavior_config",
    "BehaviorPreset": "behavior_config",
    "BEHAVIOR_PRESETS": "behavior_config",
    "behavior_preset": "behavior_config",
    "ABLATIONS": "behavior_config",
    "VBE_NORMALIZATIONS": "behavior_config",
    "FLOW_OBS": "behavior_config",
    "CONTEXT_OBS": "behavior_config",
    "PROPRIO_DIMS": "behavior_config",
    "BehaviorVLA": "behavior_vla",
    "FrameContext": "behavior_vla",
    "build_prototype_bank": "behavior_vla",
    "with_memory": "behavior_vla",
    "save_behavior_vla": "behavior_vla",
    "load_behavior_vla": "behavior_vla",
    "leave_task_out_prototypes": "stage2",
    "stage2_features": "stage2",
    "stage2_loss": "stage2",
    "train_stage2": "stage2",
    "pretrain_shared_frame_encoder": "stage2",
    "pretrain_frame_encoder": "frame_encoder",
    "PretrainedFrameEncoder": "frame_encoder",
    "save_frame_encoder": "frame_encoder",
    "load_frame_encoder": "frame_encoder",
    "OnlinePrior": "online_prior",
    "BehaviorVLAPolicy": "behavior_policy",
    "frames_to_tensor": "behavior_frames",
    "frame_batch": "behavior_frames",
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
