"""Procedural memory (VLA-Pro) and behavior prototypes (BehaviorVLA): schema, embedders, retrieval, fused LoRA.

This folder installs as ``vlapro_envs.memory``. ``import vlapro_envs.memory`` is light: only the
procedural-state schema is imported eagerly, re-exported from the core (:mod:`vlapro_envs.schema`,
which the env suite reads too); the bank, fusion and embedders, and with them torch, peft and
sentence-transformers, are imported on first attribute access (PEP 562). ``UnknownTaskError`` is
the project's one (:class:`vlapro_envs.errors.UnknownTaskError`, also ``vlapro_envs.catalog.UnknownTaskError``).
"""

from vlapro_envs.errors import check_import_name

check_import_name(__name__, "memory")  # `import memory` from the repository root is refused

from vlapro_envs.schema import SCHEMA, SCHEMA_VERSION, ProceduralState, ProceduralStateError

_LAZY = {
    "ProceduralMemoryBank": "bank",
    "Embedder": "embedders",
    "EmbeddingCache": "embedders",
    "ExactMatchEmbedder": "embedders",
    "FunctionEmbedder": "embedders",
    "MiniLMEmbedder": "embedders",
    "field_text": "embedders",
    "AdapterShapeError": "errors",
    "BankFormatError": "errors",
    "ChecksumError": "errors",
    "DuplicateTaskError": "errors",
    "EmbeddingError": "errors",
    "EmptyBankError": "errors",
    "FusionError": "errors",
    "MemoryBankError": "errors",
    "RetrievalError": "errors",
    "RetrievalConfigError": "errors",
    "SchemaVersionError": "errors",
    "UnknownTaskError": "errors",
    "FusedLoRAHandle": "fusion",
    "attach": "fusion",
    "reference_merged_weights": "fusion",
    "LoRAAdapter": "lora",
    "make_lora": "lora",
    "save_adapter": "lora",
    "PrototypeBank": "prototypes",
    "PrototypeConfig": "prototypes",
    "RetrievedPrototype": "prototypes",
    "RetrievalConfig": "retrieval",
    "RetrievedMemory": "retrieval",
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


__all__ = [
    "ProceduralState",
    "ProceduralStateError",
    "SCHEMA",
    "SCHEMA_VERSION",
    "ProceduralMemoryBank",
    "RetrievalConfig",
    "RetrievedMemory",
    "attach",
    "FusedLoRAHandle",
    "reference_merged_weights",
    "LoRAAdapter",
    "make_lora",
    "save_adapter",
    "PrototypeBank",
    "PrototypeConfig",
    "RetrievedPrototype",
    "Embedder",
    "EmbeddingCache",
    "ExactMatchEmbedder",
    "FunctionEmbedder",
    "MiniLMEmbedder",
    "field_text",
    "MemoryBankError",
    "BankFormatError",
    "ChecksumError",
    "SchemaVersionError",
    "AdapterShapeError",
    "DuplicateTaskError",
    "UnknownTaskError",
    "EmbeddingError",
    "RetrievalError",
    "RetrievalConfigError",
    "EmptyBankError",
    "FusionError",
]
