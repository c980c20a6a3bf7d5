"""Text embedders named by a string, so a worker process or a Ray node can build the same one.

``"minilm"``: all-MiniLM-L6-v2 (:class:`vlapro_envs.memory.MiniLMEmbedder`), the default;
``"hash"``: a model-free deterministic 384-dim embedding per distinct text (no semantics: for
tests and smoke runs); ``"module:attribute"``: any importable embedder (an object, or a
zero-argument factory). One embedder per name and process.

Example:
    >>> e = resolve_embedder("hash")
    >>> e(["pick up the puck"]).shape
    (1, 384)
"""

from __future__ import annotations

import hashlib
import importlib
from typing import Any

import numpy as np

from vlapro_envs.errors import ConfigError

__all__ = ["resolve_embedder", "HashEmbedder"]

_BUILT: dict[str, Any] = {}


class HashEmbedder:
    """A deterministic pseudo-embedding per distinct text (sha256-seeded normal vector): no model."""

    id = "hash-384/1"
    dim = 384

    def __call__(self, texts: list[str]) -> np.ndarray:
        out = np.empty((len(texts), self.dim))
        for i, t in enumerate(texts):
            seed = int(hashlib.sha256(t.encode()).hexdigest()[:8], 16)
            out[i] = np.random.default_rng(seed).normal(size=self.dim)
        return out

    def __repr__(self) -> str:
        return "HashEmbedder()"


def resolve_embedder(name: str) -> Any:
    """The embedder a name stands for (built once per process)."""
    if not isinstance(name, str) or not name:
        raise ConfigError("embedder", name, "must be 'minilm', 'hash' or 'module:attribute'")
    if name not in _BUILT:
        if name == "minilm":
            from vlapro_envs.memory.embedders import MiniLMEmbedder

            _BUILT[name] = MiniLMEmbedder()
        elif name == "hash":
            _BUILT[name] = HashEmbedder()
        elif name.count(":") == 1:
            module, attr = name.split(":")
            try:
                obj = getattr(importlib.import_module(module), attr)
            except (ImportError, AttributeError) as exc:
                raise ConfigError("embedder", name, f"cannot be imported ({type(exc).__name__}: {exc})") from None
            _BUILT[name] = obj() if isinstance(obj, type) else obj
        else:
            raise ConfigError("embedder", name, "must be 'minilm', 'hash' or 'module:attribute'")
    return _BUILT[name]
