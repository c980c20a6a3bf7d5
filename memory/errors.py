"""Typed errors of :mod:`vlapro_envs.memory`: each is a :class:`MemoryBankError` (a ``ValueError``), but one.

The exception is :class:`UnknownTaskError`, a task name the bank or the fused handle does not hold:
it is the project's one unknown-task error (:class:`vlapro_envs.errors.UnknownTaskError`, a
``KeyError`` and a ``ValueError``), re-exported here, so ``except UnknownTaskError`` catches an
unknown task wherever it was looked up. Each message names the thing that is wrong (file, key,
task, value) and, where there is a short list, what would have been accepted.
"""

from __future__ import annotations

from vlapro_envs.errors import ArtifactFormatError, ConfigError, UnknownTaskError, VLAProError

__all__ = [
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


class MemoryBankError(VLAProError, ValueError):
    """Base class of the errors raised by :mod:`vlapro_envs.memory` (other than the schema's and :class:`UnknownTaskError`)."""


class BankFormatError(MemoryBankError, ArtifactFormatError):
    """A bank directory, ``bank.json``, an adapter or a safetensors file is missing or malformed."""


class ChecksumError(BankFormatError):
    """A file's sha256 differs from the one recorded in ``bank.json`` (corrupt or edited)."""


class SchemaVersionError(BankFormatError):
    """A saved bank was written under another procedural-state schema or file-format version."""


class AdapterShapeError(MemoryBankError):
    """An adapter does not fit the module: unknown layer, not an ``nn.Linear``, or wrong shape."""


class DuplicateTaskError(MemoryBankError):
    """A task name is added to a bank twice."""


class EmbeddingError(MemoryBankError):
    """An embedder returned something unusable (wrong shape, NaN/inf, zero vector) or mismatches."""


class RetrievalError(MemoryBankError):
    """A retrieval request that cannot be answered (``k`` out of range, bad query vector)."""


class RetrievalConfigError(RetrievalError, ConfigError):
    """A :class:`~vlapro_envs.memory.RetrievalConfig` field (or eq. 6 temperature) with a value that cannot be used.

    A :class:`RetrievalError` and the project's :class:`~vlapro_envs.errors.ConfigError`
    (``field``, ``value``, what is allowed), so both ``except`` clauses catch it.
    """


class EmptyBankError(RetrievalError):
    """Retrieval from a bank that holds no memories."""


class FusionError(MemoryBankError):
    """Bad fusion request: non-finite ``alpha``, module already attached, handle detached."""
