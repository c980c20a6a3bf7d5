"""One on-disk checkpoint for every model type: a JSON file + a safetensors file in one directory, crash-safe.

:func:`save_checkpoint` writes ``<weights_file>`` (safetensors: no pickle, so a checkpoint from a
stranger cannot run code), the caller's extra files (``also``) and, last, ``<meta_file>`` (the
caller's JSON-ready metadata, with the ``format`` tag and the weights' file name and sha256 added)
into a temporary sibling directory, then renames it into place
(:func:`vlapro_envs.storage.atomic_directory`). It is the banks' save (:mod:`vlapro_envs.storage`):

* **kills**: a SIGKILL at any point, between the two renames included, leaves the old checkpoint
  or the new one. :func:`load_checkpoint` finds the complete copy of a save killed between its
  renames (complete: the JSON parses and names a weights file whose sha256 it records), read-only;
  the next save puts it back in place and removes every ``.tmp-``/``.old-`` leftover and stale lock.
* **concurrent savers** hold ``.<name>.lock``: a second process saving the same checkpoint *waits*
  for the first (``lock_timeout``, :data:`LOCK_TIMEOUT` seconds by default) and then saves, so two
  trainers that checkpoint to one path both succeed and the last save wins, as with ``torch.save``;
  past the timeout it gets :class:`~vlapro_envs.storage.SaveLockedError`. (Banks refuse at once:
  a bank is built once, a checkpoint is rewritten every few steps.)
* **targets**: a regular file, a symlink or a non-empty folder that holds no ``<meta_file>`` is
  refused (:class:`~vlapro_envs.storage.SaveTargetError`), never replaced.
* **loads during a save** get the old or the new copy (:func:`vlapro_envs.storage.read_saved`):
  never the JSON of one save with the weights of another, never a false checksum error.

:func:`load_checkpoint` checks that the files exist and are regular files (a FIFO is refused, not
waited on), the JSON parses, the ``format`` tag matches and the weights' bytes hash to the
recorded sha256, and raises the caller's own typed error naming the file and what is wrong.
Loaded tensors are type-checked: a bool or complex tensor is refused (no model here holds one);
:func:`check_tensors` checks each tensor against the model's own (a floating parameter takes a
floating tensor only, an integer buffer an integer one), naming the file and the tensor, before
``load_state_dict`` would cast it silently. The base policy, the BehaviorVLA stage-1 encoder and
model, the learned extractor, the frame encoder and the residual correction all store themselves
this way, each with its own file names and format tag.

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

from vlapro_envs.errors import ArtifactFormatError, VLAProError, check_number, short_repr

from .storage import (
    as_path,
    atomic_directory,
    dumps_json,
    path_lock,
    prepare_save,
    read_bytes,
    read_json,
    read_saved,
    sha256_bytes,
    sha256_file,
)

__all__ = [
    "CheckpointError",
    "CheckpointNotFoundError",
    "LOCK_TIMEOUT",
    "save_checkpoint",
    "load_checkpoint",
    "check_tensors",
    "checkpoint_is_complete",
]

LOCK_TIMEOUT = 60.0
"""Seconds a save waits for another process saving the same checkpoint before :class:`SaveLockedError`."""


class CheckpointError(ArtifactFormatError):
    """A checkpoint directory that is malformed, of another format, or corrupt."""


class CheckpointNotFoundError(VLAProError, FileNotFoundError):
    """A checkpoint directory (or one of its two files) that is not there."""


def checkpoint_is_complete(folder: Path, meta_file: str = "config.json", weights_file: str = "model.safetensors") -> bool:
    """Whether ``folder`` holds a whole checkpoint: ``meta_file`` parses and names ``weights_file``
    with the sha256 that file has (what recovery checks before it picks a copy)."""
    try:
        doc = read_json(folder / meta_file, meta_file, error=CheckpointError)
        weights = doc["weights"]
        return weights["file"] == weights_file and sha256_file(folder / weights_file) == weights["sha256"]
    except (OSError, VLAProError, KeyError, TypeError, ValueError):
        return False


def save_checkpoint(
    path: str | Path,
    *,
    format: str,
    meta: Mapping[str, Any],
    tensors: Mapping[str, Any],
    meta_file: str = "config.json",
    weights_file: str = "model.safetensors",
    also: Callable[[Path], None] | None = None,
    lock_timeout: float = LOCK_TIMEOUT,
) -> Path:
    """Write ``meta`` (+ ``format``, the weights' file and sha256) and ``tensors`` to directory ``path``.

    ``tensors`` are torch tensors (moved to the CPU, made contiguous). ``also(tmp_dir)`` may write
    further files into the same atomic directory (e.g. a nested checkpoint); ``meta_file`` is
    written after it, so a copy whose JSON is complete is complete. Another process saving to
    ``path`` is waited for up to ``lock_timeout`` seconds (module docstring).
    """
    from safetensors.torch import save

    lock_timeout = check_number("save_checkpoint(lock_timeout)", lock_timeout, low=0)
    path = as_path(path, "save_checkpoint(path)", error=CheckpointError)
    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata={"format": "pt"})
    doc = {"format": format, **dict(meta), "weights": {"file": weights_file, "sha256": sha256_bytes(data)}}
    text = dumps_json(doc)
    with path_lock(path, "a checkpoint", timeout=lock_timeout):
        prepare_save(path, lambda f: checkpoint_is_complete(f, meta_file, weights_file), marker=meta_file,
                     what="checkpoint")
        with atomic_directory(path) as tmp:
            (tmp / weights_file).write_bytes(data)
            if also is not None:
                also(tmp)
            (tmp / meta_file).write_text(text, encoding="utf-8")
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
    ``error`` is the caller's typed error (any callable taking the message). The copy of a save
    killed between its renames is read when the directory itself is gone; a load during another
    process's save reads the old copy or the new one (:func:`vlapro_envs.storage.read_saved`).

    ``format`` may list several accepted tags (older versions a reader still understands). A
    checkpoint written before the sha256 was recorded loads without that check.
    """
    formats = (format,) if isinstance(format, str) else tuple(format)
    path = as_path(path, "load_checkpoint(path)", error=CheckpointError)

    def read(asked: Path, folder: Path) -> tuple[dict[str, Any], dict[str, Any]]:
        return _read(folder, formats, meta_file, weights_file, error)

    def missing(msg: str) -> CheckpointNotFoundError:
        return CheckpointNotFoundError(f"checkpoint {path} lacks {meta_file} and {weights_file}: {msg}")

    return read_saved(path, lambda f: checkpoint_is_complete(f, meta_file, weights_file), read, "checkpoint",
                      error=error, missing=missing)


def _read(folder: Path, formats: tuple[str, ...], meta_file: str, weights_file: str,
          error: Callable[[str], Exception]) -> tuple[dict[str, Any], dict[str, Any]]:
    from safetensors import SafetensorError
    from safetensors.torch import load

    meta_f, w_f = folder / meta_file, folder / weights_file
    for f in (meta_f, w_f):
        if not (f.exists() or f.is_symlink()):
            raise CheckpointNotFoundError(f"checkpoint {folder} lacks {f.name} (expected {meta_file} and {weights_file})")
    try:
        meta = json.loads(read_bytes(meta_f, meta_file, error=error).decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        if isinstance(exc, VLAProError):
            raise
        raise error(f"{meta_f}: not readable JSON ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") not in formats:
        got = meta.get("format") if isinstance(meta, dict) else meta
        raise error(f"{meta_f}: format is {short_repr(got)}, expected {' or '.join(repr(f) for f in formats)}")
    data = read_bytes(w_f, weights_file, error=error)
    want = (meta.get("weights") or {}).get("sha256") if isinstance(meta.get("weights"), dict) else None
    if want is not None and sha256_bytes(data) != want:
        raise error(f"{w_f}: sha256 differs from the one recorded in {meta_file} (corrupt or edited)")
    try:
        tensors = load(data)
    except (SafetensorError, ValueError, OSError) as exc:
        raise error(f"{w_f}: not a readable safetensors file ({short_repr(exc)})") from None
    for name, t in tensors.items():
        if t.dtype.is_complex or t.dtype == _torch().bool:
            raise error(f"{w_f}: tensor {short_repr(name)} has dtype {t.dtype}; a checkpoint's tensors are real "
                        "numbers (floating point, or integers for index buffers)")
    return meta, tensors


def _torch():
    import torch

    return torch


def check_tensors(tensors: Mapping[str, Any], like: Mapping[str, Any], *, file: Any,
                  error: Callable[[str], Exception] = CheckpointError) -> None:
    """Refuse (``error`` naming ``file`` and the tensor) a loaded tensor whose dtype the model's own
    ``like[name]`` cannot take as it is meant: a floating parameter or buffer takes a floating tensor
    only (float16/bfloat16/float64 are cast to its dtype, as ``load_state_dict`` does: a change of
    precision, not of meaning); any other takes the same kind (integer for integer, bool for bool).
    Names missing on either side are left to ``load_state_dict(strict=True)``.

    Example:
        >>> import torch
        >>> check_tensors({"w": torch.ones(2, dtype=torch.int8)}, {"w": torch.zeros(2)}, file="m.safetensors")
        Traceback (most recent call last):
        ...
        vlapro_envs.checkpoint.CheckpointError: m.safetensors: tensor 'w' has dtype torch.int8; the model's is torch.float32 (floating point only)
    """
    for name, want in like.items():
        got = tensors.get(name)
        if got is None or not hasattr(got, "dtype") or not hasattr(want, "dtype"):
            continue
        if want.dtype.is_floating_point:
            ok = got.dtype.is_floating_point
        else:
            ok = (not got.dtype.is_floating_point and not got.dtype.is_complex
                  and (got.dtype == want.dtype or (got.dtype != _torch().bool and want.dtype != _torch().bool)))
        if not ok:
            kind = "floating point only" if want.dtype.is_floating_point else "the same kind only"
            raise error(f"{file}: tensor {short_repr(name)} has dtype {got.dtype}; the model's is {want.dtype} ({kind})")
