"""One on-disk checkpoint for every model type: a JSON file + a safetensors file in one directory, written atomically.

:func:`save_checkpoint` writes ``<meta_file>`` (the caller's JSON-ready metadata, with the
``format`` tag and the weights' sha256 added) and ``<weights_file>`` (safetensors: no pickle,
so a checkpoint from a stranger cannot run code) into a temporary sibling directory, then
renames it into place (:func:`vlapro_envs.storage.atomic_directory`): a crash leaves the
old checkpoint or the new one, never half of one. :func:`load_checkpoint` reads both back,
checking that the files exist, the JSON parses, the ``format`` tag matches and the weights'
bytes hash to the recorded sha256, and raises the caller's own typed error naming the file and
what is wrong. The base policy, the BehaviorVLA stage-1 encoder and model, and the learned
extractor all store themselves this way, each with its own file names and format tag.

Example:
    >>> import tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> _ = save_checkpoint(f"{d}/ckpt", format="demo/1", meta={"hidden": 4}, tensors={"w": torch.ones(2)})
    >>> meta, tensors = load_checkpoint(f"{d}/ckpt", format="demo/1")
    >>> meta["hidden"], tensors["w"].tolist()
    (4, [1.0, 1.0])
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Mapping

from vlapro_envs.errors import VLAProError, short_repr

from .storage import atomic_directory, dumps_json, sha256_bytes

__all__ = ["CheckpointError", "CheckpointNotFoundError", "save_checkpoint", "load_checkpoint"]


class CheckpointError(VLAProError, ValueError):
    """A checkpoint directory that is malformed, of another format, or corrupt."""


class CheckpointNotFoundError(VLAProError, FileNotFoundError):
    """A checkpoint directory (or one of its two files) that is not there."""


def save_checkpoint(
    path: str | Path,
    *,
    format: str,
    meta: Mapping[str, Any],
    tensors: Mapping[str, Any],
    meta_file: str = "config.json",
    weights_file: str = "model.safetensors",
    also: Callable[[Path], None] | None = None,
) -> Path:
    """Write ``meta`` (+ ``format``, the weights' sha256) and ``tensors`` to directory ``path`` atomically.

    ``tensors`` are torch tensors (moved to the CPU, made contiguous). ``also(tmp_dir)`` may write
    further files into the same atomic directory (e.g. a nested checkpoint).
    """
    from safetensors.torch import save

    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata={"format": "pt"})
    doc = {"format": format, **dict(meta), "weights": {"file": weights_file, "sha256": sha256_bytes(data)}}
    path = Path(path)
    with atomic_directory(path) as tmp:
        (tmp / weights_file).write_bytes(data)
        (tmp / meta_file).write_text(dumps_json(doc), encoding="utf-8")
        if also is not None:
            also(tmp)
    return path


def load_checkpoint(
    path: str | Path,
    *,
    format: str | tuple[str, ...],
    meta_file: str = "config.json",
    weights_file: str = "model.safetensors",
    error: Callable[[str], Exception] = CheckpointError,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(meta, tensors)`` of a :func:`save_checkpoint` directory; ``error`` for anything wrong in it.

    A missing directory or file raises :class:`CheckpointNotFoundError` (a ``FileNotFoundError``).
    ``error`` is the caller's typed error (any callable taking the message).

    ``format`` may list several accepted tags (older versions a reader still understands). A
    checkpoint written before the sha256 was recorded loads without that check.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(path)
    formats = (format,) if isinstance(format, str) else tuple(format)
    meta_f, w_f = path / meta_file, path / weights_file
    for f in (meta_f, w_f):
        if not f.is_file():
            raise CheckpointNotFoundError(f"checkpoint {path} lacks {f.name} (expected {meta_file} and {weights_file})")
    try:
        meta = json.loads(meta_f.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise error(f"{meta_f}: not readable JSON ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") not in formats:
        got = meta.get("format") if isinstance(meta, dict) else meta
        raise error(f"{meta_f}: format is {short_repr(got)}, expected {' or '.join(repr(f) for f in formats)}")
    data = w_f.read_bytes()
    want = (meta.get("weights") or {}).get("sha256") if isinstance(meta.get("weights"), dict) else None
    if want is not None and sha256_bytes(data) != want:
        raise error(f"{w_f}: sha256 differs from the one recorded in {meta_file} (corrupt or edited)")
    try:
        tensors = load(data)
    except (SafetensorError, ValueError, OSError) as exc:
        raise error(f"{w_f}: not a readable safetensors file ({short_repr(exc)})") from None
    return meta, tensors
