"""Atomic writes, checksums and strict JSON reading for every artifact the project saves (the one writer).

Nothing here uses pickle: artifacts are JSON and safetensors only, so a bank from a stranger
cannot run code when loaded.

Atomic directory save (:func:`atomic_directory`): the new content is written into a temporary
sibling ``.<name>.tmp-<id>``, every file and the directory are fsynced, then the old directory (if
any) is renamed to ``.<name>.old-<id>``, the temporary one is renamed into place and the old one
removed. An exception or crash while writing leaves the old directory untouched.

Recovery after a crash (SIGKILL, power loss) at any point, one routine for every bank
(:func:`locate_saved`, :func:`prepare_save`):

* the copy to read is ``<name>`` itself when it exists; else, only when a save was killed
  between its two renames (the pair ``.<name>.old-<id>`` and ``.<name>.tmp-<id>`` of one save,
  same ``<id>``), the complete one of the pair, the new copy first. Completeness is checked
  (every file the bank's index names is present with its recorded sha256) before a copy is
  picked, never guessed from names or modification times;
* a lone ``.<name>.old-<id>`` (a save killed while removing the old copy) is never put back: a
  bank its user deleted stays deleted;
* :meth:`load` never changes the disk; the next save first puts the complete copy back in place
  (one rename), then removes every leftover ``.tmp-``/``.old-`` folder and stale lock;
* a save holds ``.<name>.lock`` (``fcntl.flock``; a second writer gets :class:`SaveLockedError`),
  refuses to replace a regular file, a symlink or a folder that is not a bank of its kind.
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
from typing import Any, BinaryIO, Callable, Iterator

from vlapro_envs.errors import VLAProError, short_repr

from .errors import ArtifactFormatError

__all__ = [
    "sha256_bytes",
    "sha256_file",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_with",
    "atomic_directory",
    "locate_saved",
    "open_saved",
    "prepare_save",
    "recover_interrupted_save",
    "leftovers",
    "as_path",
    "path_lock",
    "SaveLockedError",
    "SaveTargetError",
    "inside",
    "read_json",
    "read_bytes",
]


class SaveLockedError(VLAProError, BlockingIOError):
    """Another process holds the lock of the folder being written (two writers on one path)."""


class SaveTargetError(VLAProError, FileExistsError):
    """A save would replace something that is not a saved artifact of its kind (a file, a symlink, a folder)."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    """fsync a directory, so a rename inside it survives a power cut (a no-op where directories have no fd)."""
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


_fsync_dir = fsync_dir


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a fsynced temporary file in the same folder + rename."""
    atomic_write_with(path, lambda f: f.write(data))


def atomic_write_with(path: str | os.PathLike, write: Callable[[BinaryIO], Any]) -> None:
    """:func:`atomic_write_bytes` for content produced by ``write(f)`` on the open binary file
    (e.g. ``lambda f: np.savez(f, **arrays)``), so a large payload is never held twice in memory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            write(f)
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


def as_path(path: Any, what: str = "path", *, error: type[ArtifactFormatError] = ArtifactFormatError) -> Path:
    """``path`` as a :class:`~pathlib.Path` if it is a ``str`` or ``os.PathLike``; else ``error``."""
    if isinstance(path, (str, os.PathLike)) and str(path):
        return Path(path)
    raise error(f"{what} must be a non-empty str or os.PathLike, got {short_repr(path)}")


def leftovers(target: str | os.PathLike) -> list[Path]:
    """The ``.<name>.tmp-*`` and ``.<name>.old-*`` siblings of ``target`` (killed or unfinished saves)."""
    target = Path(target)
    if not target.parent.is_dir():
        return []
    return sorted(p for kind in ("tmp", "old") for p in target.parent.glob(f".{target.name}.{kind}-*"))


def _interrupted_copies(target: Path) -> list[Path]:
    """Copies of a save killed between its renames: for each ``old-<id>`` with a ``tmp-<id>`` of the
    same id, the new copy then the old one; newest save first."""
    pairs = []
    for old in target.parent.glob(f".{target.name}.old-*"):
        token = old.name.rsplit(".old-", 1)[1]
        tmp = target.with_name(f".{target.name}.tmp-{token}")
        if tmp.is_dir() and not tmp.is_symlink() and old.is_dir() and not old.is_symlink():
            pairs.append((tmp.stat().st_mtime, tmp, old))
    pairs.sort(key=lambda p: p[0], reverse=True)
    return [p for _, tmp, old in pairs for p in (tmp, old)]


def open_saved(path: Any, is_complete: Callable[[Path], bool], what: str, *,
               error: type[ArtifactFormatError] = ArtifactFormatError) -> tuple[Path, Path]:
    """``(asked, found)``: the folder a bank's ``load(path)`` reads, located read-only, or a typed error.

    ``what`` names the artifact in the message ("memory bank", "prototype bank"). Leftovers of
    earlier saves are never resurrected: they are only named.
    """
    asked = as_path(path, "load(path)", error=error)
    found = locate_saved(asked, is_complete)  # read-only: the next save() repairs the disk
    if found is None or not found.is_dir():
        stale = [p.name for p in leftovers(asked)]
        raise error(
            f"{asked}: no {what} directory here"
            + (f" (leftovers of earlier saves are never resurrected: {short_repr(stale)})" if stale else "")
        )
    return asked, found


def locate_saved(target: str | os.PathLike, is_complete: Callable[[Path], bool]) -> Path | None:
    """The folder that holds the artifact saved at ``target``, read-only (the disk is not changed).

    ``target`` itself when it exists; else the complete copy (``is_complete``) of a save killed
    between its two renames, the new copy before the old; ``None`` when there is neither (a lone
    ``.old-`` copy of a deleted bank is not one).
    """
    target = Path(target)
    if target.exists():
        return target
    if target.is_symlink() or not target.parent.is_dir():
        return None
    for copy in _interrupted_copies(target):
        if _safe_complete(is_complete, copy):
            return copy
    return None


def _safe_complete(is_complete: Callable[[Path], bool], path: Path) -> bool:
    try:
        return bool(is_complete(path))
    except Exception:  # a half-deleted copy may fail in any way: it is simply not complete
        return False


def recover_interrupted_save(target: str | os.PathLike, is_complete: Callable[[Path], bool]) -> bool:
    """Put the complete copy of a save killed between its renames back at ``target`` (one rename).

    Returns True when it did. Never resurrects a lone ``.old-`` copy (see :func:`locate_saved`).
    Called by the next save, never by a load.
    """
    target = Path(target)
    if target.exists() or target.is_symlink():
        return False
    copy = locate_saved(target, is_complete)
    if copy is None:
        return False
    os.rename(copy, target)
    _fsync_dir(target.parent)
    return True


def _check_target(target: Path, marker: str, what: str) -> None:
    if target.is_symlink():
        raise SaveTargetError(f"{target}: is a symlink; save {what} to a real folder path (the link is not followed)")
    if target.exists() and not target.is_dir():
        raise SaveTargetError(f"{target}: is a regular file, not a {what} folder; refusing to replace it")
    if target.is_dir() and not (target / marker).is_file() and any(target.iterdir()):
        raise SaveTargetError(
            f"{target}: is a folder that holds no {what} (no {marker}); refusing to replace it. "
            f"Save to a new or empty folder, or onto an existing {what}"
        )


def prepare_save(target: str | os.PathLike, is_complete: Callable[[Path], bool], *, marker: str, what: str) -> None:
    """Before a save to ``target`` (under its :func:`path_lock`): check the target, finish a
    killed save's swap, then remove every leftover copy and temp folder.

    Refuses (:class:`SaveTargetError`) a regular file, a symlink, or a non-empty folder without
    ``marker`` (``bank.json``...). Safe to kill at any point: leftovers are removed only once the
    complete copy is back in place.
    """
    target = Path(target)
    _check_target(target, marker, what)
    recover_interrupted_save(target, is_complete)
    for p in leftovers(target):
        shutil.rmtree(p, ignore_errors=True)


@contextlib.contextmanager
def path_lock(target: str | os.PathLike, what: str = "this folder") -> Iterator[Path]:
    """Hold ``.<name>.lock`` beside ``target`` (exclusive, non-blocking ``flock``) while writing it.

    A second writer gets :class:`SaveLockedError` at once. The lock of a killed process is freed
    by the kernel; its file is reused and removed by the next holder. Where ``fcntl`` is missing
    (Windows) no lock is taken.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = target.with_name(f".{target.name}.lock")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield lock
        return
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            try:
                holder = lock.read_text().strip() or "?"
            except OSError:
                holder = "?"
            raise SaveLockedError(
                f"{target}: another process (pid {holder[:20]}) is writing {what} now "
                f"(lock {lock.name}); wait for it to finish, or write to another path"
            ) from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino  # not unlinked by the previous holder
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield lock
    finally:
        try:
            os.unlink(lock)
        finally:
            os.close(fd)


def inside(root: Path, rel: Any, where: Any, *, error: type[ArtifactFormatError] = ArtifactFormatError) -> Path:
    """``root / rel`` for a relative path that stays inside ``root`` once symlinks are resolved.

    Raises ``error`` for an absolute path, ``..``, or a symlink that leaves ``root``.
    """
    if not isinstance(rel, str) or not rel or Path(rel).is_absolute() or ".." in Path(rel).parts:
        raise error(f"{where}: path {short_repr(rel)} must be relative and inside the bank directory")
    path = root / rel
    real_root = root.resolve()
    real = path.resolve()
    if real != real_root and real_root not in real.parents:
        raise error(f"{where}: {rel} leads outside the bank directory (a symlink to {real}); refused")
    return path


def read_bytes(path: Path, what: str, *, error: type[ArtifactFormatError] = ArtifactFormatError) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: {what} is missing") from None
    except OSError as exc:
        raise error(f"{path}: cannot read {what}: {exc}") from None


def _reject_constant(name: str) -> Any:
    raise ArtifactFormatError(f"non-finite number {name} is not allowed")


def read_json(path: Path, what: str, data: bytes | None = None, *,
              error: type[ArtifactFormatError] = ArtifactFormatError) -> Any:
    """Parse ``path`` (or ``data`` read from it) as strict JSON (no NaN/Infinity)."""
    if data is None:
        data = read_bytes(path, what, error=error)
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise error(f"{path}: {what} is not valid JSON: {short_repr(str(exc), 200)}") from None
    except RecursionError:
        raise error(f"{path}: {what} is not valid JSON for this format: it nests too deeply") from None


def dumps_json(obj: Any) -> str:
    """Deterministic, strict JSON text (sorted keys are not used: key order is meaningful)."""
    return json.dumps(obj, indent=1, allow_nan=False) + "\n"


def is_finite_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
