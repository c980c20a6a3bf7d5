"""Atomic writes, checksums and strict JSON reading for every artifact the memory package saves.

Nothing here uses pickle: artifacts are JSON and safetensors only, so a bank from a stranger
cannot run code when loaded.

Atomic directory save (:func:`atomic_directory`): the new content is written into a temporary
sibling ``.<name>.tmp-<id>``, every file and the directory are fsynced, then the old directory (if
any) is renamed to ``.<name>.old-<id>``, the temporary one is renamed into place and the old one
removed. An exception or crash while writing leaves the old directory untouched; a crash between
the two renames leaves the complete old copy as ``.<name>.old-<id>``, which
:func:`recover_interrupted_save` puts back.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Iterator

from .errors import BankFormatError

__all__ = [
    "sha256_bytes",
    "sha256_file",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_directory",
    "recover_interrupted_save",
    "read_json",
    "read_bytes",
]


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a fsynced temporary file in the same folder + rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            with open(os.path.join(dirpath, name), "rb") as f:
                os.fsync(f.fileno())
        _fsync_dir(Path(dirpath))


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary directory that replaces ``target`` atomically on success.

    On an exception inside the ``with`` block the temporary directory is removed and ``target``
    is left exactly as it was.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex[:8]
    tmp = target.with_name(f".{target.name}.tmp-{token}")
    tmp.mkdir()
    try:
        yield tmp
        _fsync_tree(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = target.with_name(f".{target.name}.old-{token}")
    if target.exists():
        os.rename(target, old)
    os.rename(tmp, target)
    _fsync_dir(target.parent)
    shutil.rmtree(old, ignore_errors=True)


def recover_interrupted_save(target: str | os.PathLike) -> bool:
    """Put back the old copy left by a save that crashed between its two renames.

    Returns True when ``target`` was missing and a complete ``.<name>.old-*`` sibling (one with a
    ``bank.json``) was renamed back to it. Stale temporary directories are left alone.
    """
    target = Path(target)
    if target.exists() or not target.parent.is_dir():
        return False
    olds = sorted(
        (p for p in target.parent.glob(f".{target.name}.old-*") if (p / "bank.json").is_file()),
        key=lambda p: p.stat().st_mtime,
    )
    if not olds:
        return False
    os.rename(olds[-1], target)
    return True


def read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise BankFormatError(f"{path}: {what} is missing") from None
    except OSError as exc:
        raise BankFormatError(f"{path}: cannot read {what}: {exc}") from None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} is not allowed")


def read_json(path: Path, what: str, data: bytes | None = None) -> Any:
    """Parse ``path`` (or ``data`` read from it) as strict JSON (no NaN/Infinity)."""
    if data is None:
        data = read_bytes(path, what)
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise BankFormatError(f"{path}: {what} is not valid JSON: {exc}") from None


def dumps_json(obj: Any) -> str:
    """Deterministic, strict JSON text (sorted keys are not used: key order is meaningful)."""
    return json.dumps(obj, indent=1, allow_nan=False) + "\n"


def is_finite_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
