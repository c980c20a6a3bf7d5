"""Procedural memory (VLA-Pro) and behavior prototypes (BehaviorVLA): schema, embedders, retrieval, fused LoRA.

``import memory`` stays light: torch and numpy only; peft and sentence-transformers are imported
when first needed.
"""

from .bank import ProceduralMemoryBank
from .embedders import Embedder, EmbeddingCache, ExactMatchEmbedder, FunctionEmbedder, MiniLMEmbedder, field_text
from .errors import (
    AdapterShapeError,
    BankFormatError,
    ChecksumError,
    DuplicateTaskError,
    EmbeddingError,
    EmptyBankError,
    FusionError,
    MemoryBankError,
    RetrievalError,
    SchemaVersionError,
    UnknownTaskError,
)
from .fusion import FusedLoRAHandle, attach, reference_merged_weights
from .lora import LoRAAdapter, make_lora, save_adapter
from .prototypes import PrototypeBank, PrototypeConfig, RetrievedPrototype
from .retrieval import RetrievalConfig, RetrievedMemory
from .schema import SCHEMA, SCHEMA_VERSION, ProceduralState, ProceduralStateError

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
    "EmptyBankError",
    "FusionError",
]
