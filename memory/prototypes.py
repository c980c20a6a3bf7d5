"""BehaviorVLA's prototype bank: (key, prototype, task) rows, top-K softmax pooling (BehaviorVLA eq. 6).

Stored as one directory (atomic, see :mod:`vlapro_envs.storage`): ``prototypes.safetensors`` with
``keys`` (n, d_k) and ``prototypes`` (n, d_p), and ``prototypes.json`` with the format version,
the task of each row, the config and the sha256 of the tensor file. No pickle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch

from .errors import BankFormatError, ChecksumError, EmptyBankError, MemoryBankError, RetrievalError, SchemaVersionError
from .retrieval import check_k
from vlapro_envs.errors import short_repr

from vlapro_envs.storage import (
    as_path,
    atomic_directory,
    dumps_json,
    inside,
    path_lock,
    prepare_save,
    read_bytes,
    read_json,
    read_saved,
    sha256_bytes,
    sha256_file,
)

__all__ = ["PrototypeConfig", "PrototypeBank", "RetrievedPrototype", "prototype_pooling"]

PROTOTYPE_FORMAT = "behaviorvla-prototype-bank/1"
_TENSORS = "prototypes.safetensors"
_META = "prototypes.json"


@dataclass(frozen=True)
class PrototypeConfig:
    """Retrieval settings (BehaviorVLA sec. 3.2.2).

    Args:
        K: prototypes pooled; 5 was best in the paper's ablation.
        kappa: softmax temperature over ``<q, k_i>``. The paper gives no value; 1.0 (a plain
            softmax of the inner products) is our default.

    Example:
        >>> PrototypeConfig(kappa=0)
        Traceback (most recent call last):
        ...
        vlapro_envs.memory.errors.RetrievalError: kappa must be a finite number > 0, got 0
    """

    K: int = 5
    kappa: float = 1.0

    def __post_init__(self) -> None:
        check_k(self.K)
        if isinstance(self.kappa, bool) or not isinstance(self.kappa, (int, float)) or not (
            math.isfinite(self.kappa) and self.kappa > 0
        ):
            raise RetrievalError(f"kappa must be a finite number > 0, got {self.kappa!r}")


@dataclass(frozen=True)
class RetrievedPrototype:
    """The pooled prototype ``z_hat_proto`` and the rows it came from (best first)."""

    prototype: torch.Tensor
    indices: torch.Tensor
    weights: torch.Tensor
    scores: torch.Tensor
    tasks: list


def prototype_pooling(query: torch.Tensor, keys: torch.Tensor, prototypes: torch.Tensor, K: int, kappa: float):
    """BehaviorVLA eq. 6: ``z_hat = sum_{i in top-K} softmax_i(<q, k_i> / kappa) z_proto^(i)``.

    ``query`` (d_k,) or (B, d_k). Returns (pooled, indices, weights, scores), top-K best first.

    Example:
        >>> keys = torch.eye(3); protos = torch.tensor([[1.0], [2.0], [3.0]])
        >>> z, idx, w, _ = prototype_pooling(torch.tensor([0.0, 0.0, 5.0]), keys, protos, K=1, kappa=1.0)
        >>> z.tolist(), idx.tolist(), w.tolist()
        ([3.0], [2], [1.0])
    """
    logits = query @ keys.T
    scores, idx = torch.topk(logits, K, dim=-1)
    weights = torch.softmax(scores / kappa, dim=-1)
    pooled = (weights.unsqueeze(-1) * prototypes[idx]).sum(-2)
    return pooled, idx, weights, scores


def _as_matrix(x: Any, name: str, dim: int | None) -> torch.Tensor:
    kind = getattr(getattr(x, "dtype", None), "kind", None)  # numpy
    if isinstance(x, torch.Tensor):
        kind = "c" if x.is_complex() else "b" if x.dtype == torch.bool else "f"
    if kind in ("b", "c", "U", "S", "O"):
        raise MemoryBankError(f"{name} must hold real numbers, got dtype {short_repr(x.dtype)}")
    try:
        t = torch.as_tensor(x, dtype=torch.float32).detach().cpu()
    except (TypeError, ValueError, RuntimeError):
        raise MemoryBankError(f"{name} must be a vector or a (n, d) array, got {type(x).__name__}") from None
    if t.ndim == 1:
        t = t.unsqueeze(0)
    if t.ndim != 2 or t.shape[1] < 1:
        raise MemoryBankError(f"{name} must be a vector or a (n, d) array, got shape {tuple(t.shape)}")
    if dim is not None and t.shape[1] != dim:
        raise MemoryBankError(f"{name} has dimension {t.shape[1]}, the bank's is {dim}")
    if not torch.isfinite(t).all():
        raise MemoryBankError(f"{name} holds NaN or inf")
    return t


class PrototypeBank:
    """Behavior prototypes of demonstrations, retrieved once per episode (BehaviorVLA sec. 3.2.2, eq. 6).

    Example:
        >>> bank = PrototypeBank(PrototypeConfig(K=2))
        >>> bank.add(torch.eye(3), torch.tensor([[1.0], [2.0], [3.0]]), ["a", "b", "c"])
        >>> r = bank.retrieve(torch.tensor([0.0, 1.0, 1.0]))
        >>> r.prototype.tolist(), sorted(r.tasks)
        ([2.5], ['b', 'c'])
    """

    def __init__(self, config: PrototypeConfig | None = None) -> None:
        if config is None:
            config = PrototypeConfig()
        if not isinstance(config, PrototypeConfig):
            raise MemoryBankError(f"config must be a PrototypeConfig, got {short_repr(config)}")
        self.config = config
        self.keys = torch.zeros(0, 0)
        self.prototypes = torch.zeros(0, 0)
        self.tasks: list[str] = []

    def __len__(self) -> int:
        return len(self.tasks)

    def add(self, keys: Any, prototypes: Any, tasks: str | Sequence[str]) -> None:
        """Add one row (vectors and a task name) or n rows ((n, d) arrays and n task names)."""
        first = len(self) == 0
        k = _as_matrix(keys, "keys", None if first else self.keys.shape[1])
        p = _as_matrix(prototypes, "prototypes", None if first else self.prototypes.shape[1])
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        if not (len(k) == len(p) == len(tasks)):
            raise MemoryBankError(f"got {len(k)} keys, {len(p)} prototypes and {len(tasks)} tasks; they must match")
        if not all(isinstance(t, str) and t for t in tasks):
            raise MemoryBankError(f"tasks must be non-empty strings, got {short_repr(tasks)}")
        self.keys = k if first else torch.cat([self.keys, k])
        self.prototypes = p if first else torch.cat([self.prototypes, p])
        self.tasks.extend(tasks)

    def retrieve(self, query: Any, K: int | None = None) -> RetrievedPrototype:
        """Pool the top-K prototypes for ``query`` (d_k,) or (B, d_k) (BehaviorVLA eq. 6).

        ``K`` defaults to ``config.K`` capped at the bank size; an explicit ``K`` larger than the
        bank raises :class:`~vlapro_envs.memory.errors.RetrievalError`. The result is on the query's device.
        """
        if not len(self):
            raise EmptyBankError("the prototype bank is empty; add prototypes before retrieving")
        K = min(self.config.K, len(self)) if K is None else check_k(K, len(self))
        device = query.device if isinstance(query, torch.Tensor) else torch.device("cpu")
        q = _as_matrix(query, "query", self.keys.shape[1])
        pooled, idx, w, s = prototype_pooling(q, self.keys, self.prototypes, K, float(self.config.kappa))
        single = not (isinstance(query, torch.Tensor) and query.ndim == 2) and q.shape[0] == 1
        if single:
            pooled, idx, w, s = pooled[0], idx[0], w[0], s[0]
            tasks = [self.tasks[i] for i in idx.tolist()]
        else:
            tasks = [[self.tasks[i] for i in row] for row in idx.tolist()]
        return RetrievedPrototype(pooled.to(device), idx, w.to(device), s.to(device), tasks)

    def save(self, path: str | Path) -> Path:
        """Write atomically to directory ``path`` (same rules as :meth:`ProceduralMemoryBank.save`:
        locked, refuses a file, a symlink or a folder that is no prototype bank, cleans leftovers)."""
        from safetensors.torch import save as st_save

        path = as_path(path, "save(path)", error=BankFormatError)
        blob = st_save({"keys": self.keys.contiguous(), "prototypes": self.prototypes.contiguous()})
        meta = {
            "format": PROTOTYPE_FORMAT,
            "config": {"K": self.config.K, "kappa": self.config.kappa},
            "tasks": self.tasks,
            "sha256": {_TENSORS: sha256_bytes(blob)},
        }
        with path_lock(path, "a prototype bank"):
            prepare_save(path, prototypes_complete, marker=_META, what="prototype bank")
            with atomic_directory(path) as tmp:
                (tmp / _TENSORS).write_bytes(blob)
                (tmp / _META).write_text(dumps_json(meta))
        return path

    @classmethod
    def load(cls, path: str | Path, config: PrototypeConfig | None = None) -> "PrototypeBank":
        """Load a bank written by :meth:`save`; typed errors name the file and the problem.

        Same read rules as :meth:`ProceduralMemoryBank.load` (regular files only, coordinated with saves).
        """
        return read_saved(path, prototypes_complete, lambda asked, found: cls._read(found, config),  # read-only
                          "prototype bank", error=BankFormatError)

    @classmethod
    def _read(cls, path: Path, config: PrototypeConfig | None) -> "PrototypeBank":
        from safetensors import SafetensorError
        from safetensors.torch import load as st_load

        meta_path = inside(path, _META, path, error=BankFormatError)
        meta = read_json(meta_path, _META, error=BankFormatError)
        if not isinstance(meta, dict) or not {"format", "config", "tasks", "sha256"} <= set(meta):
            raise BankFormatError(f"{meta_path}: must be an object with format, config, tasks, sha256")
        if meta["format"] != PROTOTYPE_FORMAT:
            raise SchemaVersionError(f"{meta_path}: format {short_repr(meta['format'])} is not supported; this code reads {PROTOTYPE_FORMAT!r}")
        if not isinstance(meta["tasks"], list):
            raise BankFormatError(f"{meta_path}: 'tasks' must be a list of task names, got {short_repr(meta['tasks'])}")
        data = read_bytes(inside(path, _TENSORS, meta_path, error=BankFormatError), "prototype tensors", error=BankFormatError)
        want = meta["sha256"].get(_TENSORS) if isinstance(meta["sha256"], dict) else None
        if sha256_bytes(data) != want:
            raise ChecksumError(f"{path / _TENSORS}: sha256 is {sha256_bytes(data)}, {_META} records {short_repr(want)}")
        try:
            t = st_load(data)
            keys, protos = t["keys"], t["prototypes"]
        except (SafetensorError, KeyError, ValueError) as exc:
            raise BankFormatError(f"{path / _TENSORS}: not a safetensors file with keys and prototypes: {exc!r}") from None
        for name, t in (("keys", keys), ("prototypes", protos)):
            if not t.dtype.is_floating_point:
                raise BankFormatError(f"{path / _TENSORS}: tensor {name!r} has dtype {t.dtype}; keys and prototypes "
                                      "are floating-point vectors (float16, bfloat16, float32 or float64)")
        try:
            cfg = config or PrototypeConfig(**meta["config"])
        except (TypeError, MemoryBankError) as exc:
            raise BankFormatError(f"{meta_path}: bad config {short_repr(meta['config'])}: {exc}") from None
        bank = cls(cfg)
        if len(meta["tasks"]):
            try:
                bank.add(keys, protos, meta["tasks"])
            except MemoryBankError as exc:
                raise BankFormatError(f"{path}: {exc}") from None
        return bank

    def __repr__(self) -> str:
        return f"PrototypeBank(n={len(self)}, K={self.config.K}, kappa={self.config.kappa})"


def prototypes_complete(path: Path) -> bool:
    """Whether the folder holds a whole saved prototype bank (its index parses and the tensor file has
    its recorded sha256): what recovery checks before it picks a copy."""
    try:
        meta = read_json(inside(path, _META, path, error=BankFormatError), _META, error=BankFormatError)
        return sha256_file(inside(path, _TENSORS, path, error=BankFormatError)) == meta["sha256"][_TENSORS]
    except (OSError, MemoryBankError, KeyError, TypeError, ValueError):
        return False
