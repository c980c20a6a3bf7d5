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
* a save holds ``.<name>.lock`` (``fcntl.flock``; a second writer gets :class:`SaveLockedError`
  at once, or after a bounded wait where the caller asks for one: checkpoints wait), refuses to
  replace a regular file, a symlink or a folder that is not a bank of its kind.

Reads (:func:`read_saved`) are coordinated with saves without blocking them: a read that fails
while a concurrent save swapped the folder under it (the folder at the path is another one than
the read started on, or the copy it read is gone) locates the artifact again and reads once more
(a few times at most), so a load during a save gets the old copy or the new one, never a false
checksum error; a failure on a folder nobody changed is reported at once. Every file is opened
with ``O_NONBLOCK`` and refused unless ``fstat`` says it is a regular file (a FIFO or a device
named ``bank.json`` cannot block a load); symlinks are followed under the rules of :func:`inside`.

Names: the temporary, old and lock siblings of ``<name>`` use ``<name>`` itself when it fits
the file system's 255-byte limit with the suffix, else a prefix of it and 16 hex digits of its
sha256 (:func:`sibling`), so any name that is legal can be saved and recovery finds its copies.
A path holding a NUL character is refused with a typed error (:func:`as_path`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import shutil
import stat
import time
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
    "prepare_save",
    "recover_interrupted_save",
    "leftovers",
    "sibling",
    "read_saved",
    "as_path",
    "check_path",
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
    """The sha256 of a regular file (a FIFO or device is refused with :class:`ArtifactFormatError`, never read)."""
    with _open_regular(Path(path), "file") as f:
        h = hashlib.sha256()
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_KIND = {stat.S_IFDIR: "a directory", stat.S_IFIFO: "a FIFO (named pipe)", stat.S_IFCHR: "a character device",
         stat.S_IFBLK: "a block device", stat.S_IFSOCK: "a socket"}


def _open_regular(path: Path, what: str, error: type[ArtifactFormatError] = ArtifactFormatError) -> BinaryIO:
    """``path`` opened for reading once ``fstat`` says it is a regular file (``O_NONBLOCK``: a FIFO
    cannot block the open); anything else is ``error``. Missing: ``FileNotFoundError``."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise error(f"{path}: {what} is {_KIND.get(stat.S_IFMT(mode), 'not a regular file')}, not a regular "
                        "file; refused without reading (it could block or never end)")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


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




def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a fsynced temporary file in the same folder + rename."""
    atomic_write_with(path, lambda f: f.write(data))


def atomic_write_with(path: str | os.PathLike, write: Callable[[BinaryIO], Any]) -> None:
    """:func:`atomic_write_bytes` for content produced by ``write(f)`` on the open binary file
    (e.g. ``lambda f: np.savez(f, **arrays)``), so a large payload is never held twice in memory."""
    path = check_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = sibling(path, "tmp", _token())
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            with open(os.path.join(dirpath, name), "rb") as f:
                os.fsync(f.fileno())
        fsync_dir(Path(dirpath))


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary directory that replaces ``target`` atomically on success.

    On an exception inside the ``with`` block the temporary directory is removed and ``target``
    is left exactly as it was.
    """
    target = check_path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    token = _token()
    tmp = sibling(target, "tmp", token)
    tmp.mkdir()
    try:
        yield tmp
        _fsync_tree(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = sibling(target, "old", token)
    if target.exists():
        os.rename(target, old)
    os.rename(tmp, target)
    fsync_dir(target.parent)
    shutil.rmtree(old, ignore_errors=True)


def as_path(path: Any, what: str = "path", *, error: type[ArtifactFormatError] = ArtifactFormatError) -> Path:
    """``path`` as a :class:`~pathlib.Path` if it is a non-empty ``str`` or ``os.PathLike`` without
    a NUL character; else ``error``."""
    if isinstance(path, (str, os.PathLike)) and str(path):
        return check_path(path, what, error=error)
    raise error(f"{what} must be a non-empty str or os.PathLike, got {short_repr(path)}")


def check_path(path: Any, what: str = "path", *, error: type[ArtifactFormatError] = ArtifactFormatError) -> Path:
    """``Path(path)``, refusing a NUL character (which no file system allows) with ``error``."""
    raw = os.fspath(path)
    if ("\0" if isinstance(raw, str) else b"\0") in raw:
        raise error(f"{what} {short_repr(raw)} holds a NUL character (\\x00), which no file system allows in a path")
    return Path(raw if isinstance(raw, str) else os.fsdecode(raw))


NAME_MAX = 255
"""Bytes of one file name on the usual file systems (ext4, XFS, btrfs, tmpfs, APFS, NTFS)."""
_SUFFIX_MAX = len(".") + len(".old-") + 8  # the leading dot and the longest suffix, ".old-<8 hex>"


def _token() -> str:
    return uuid.uuid4().hex[:8]


def _stem(name: str) -> str:
    """The name part of ``name``'s siblings: ``name`` when the siblings' names fit :data:`NAME_MAX`,
    else a prefix of it, ``~`` and 16 hex digits of its sha256 (one name, one stem)."""
    raw = os.fsencode(name)
    if len(raw) + _SUFFIX_MAX <= NAME_MAX:
        return name
    keep = NAME_MAX - _SUFFIX_MAX - 17
    return f"{os.fsdecode(raw[:keep])}~{hashlib.sha256(raw).hexdigest()[:16]}"


def sibling(target: str | os.PathLike, kind: str, token: str = "") -> Path:
    """The ``tmp``/``old`` copy (of save ``token``) or the ``lock`` file beside ``target``:
    ``.<name>.tmp-<token>``, ``.<name>.old-<token>``, ``.<name>.lock`` (``<name>`` bounded, see :func:`_stem`)."""
    target = Path(target)
    stem = _stem(target.name)
    return target.with_name(f".{stem}.lock" if kind == "lock" else f".{stem}.{kind}-{token}")


def _siblings(target: Path, kind: str) -> dict[str, Path]:
    """``{token: path}`` of ``target``'s ``kind`` copies (exact names: ``[``, ``*`` in a name are no
    pattern, and ``.b.tmp-1.tmp-<id>``, a copy of ``b.tmp-1``, is not ``b``'s: a token holds no dot)."""
    if not target.parent.is_dir():
        return {}
    pattern = re.compile(rf"\.{re.escape(_stem(target.name))}\.{kind}-([^.]+)")  # tokens hold no dot
    out = {}
    with os.scandir(target.parent) as entries:
        for entry in entries:
            m = pattern.fullmatch(entry.name)
            if m:
                out[m[1]] = target.parent / entry.name
    return out


def leftovers(target: str | os.PathLike) -> list[Path]:
    """The ``.<name>.tmp-*`` and ``.<name>.old-*`` siblings of ``target`` (killed or unfinished saves)."""
    target = Path(target)
    return sorted(p for kind in ("tmp", "old") for p in _siblings(target, kind).values())


def _interrupted_copies(target: Path) -> list[Path]:
    """Copies of a save killed between its renames: for each ``old-<id>`` with a ``tmp-<id>`` of the
    same id, the new copy then the old one; newest save first."""
    pairs = []
    tmps = _siblings(target, "tmp")
    for token, old in _siblings(target, "old").items():
        tmp = tmps.get(token)
        if tmp is not None and tmp.is_dir() and not tmp.is_symlink() and old.is_dir() and not old.is_symlink():
            try:
                pairs.append((tmp.stat().st_mtime, tmp, old))
            except OSError:  # removed by a concurrent save since it was listed
                continue
    pairs.sort(key=lambda p: p[0], reverse=True)
    return [p for _, tmp, old in pairs for p in (tmp, old)]


def _nothing_here(asked: Path, what: str) -> str:
    stale = [p.name for p in leftovers(asked)]
    return (f"{asked}: no {what} directory here"
            + (f" (leftovers of earlier saves are never resurrected: {short_repr(stale)})" if stale else ""))


READ_ATTEMPTS = 5
"""Reads of one load at least before it gives up: a read is repeated only when a concurrent save swapped the folder under it."""
SWAP_WAIT = 2.0
"""Seconds a load keeps retrying reads that concurrent saves keep swapping (after :data:`READ_ATTEMPTS`
reads, with a pause between them): a saver descheduled between its two renames holds the window open."""


def _identity(path: Path) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_ctime_ns


def read_saved(path: Any, is_complete: Callable[[Path], bool], read: Callable[[Path, Path], Any], what: str, *,
               error: type[ArtifactFormatError] = ArtifactFormatError,
               missing: Callable[[str], Exception] | None = None) -> Any:
    """``read(asked, found)`` on the folder :func:`locate_saved` locates, coordinated with concurrent saves.

    A read that fails (a project error or an ``OSError``) while the folder was swapped by a save
    (the path now names another folder, or the copy read is gone) is repeated on the copy located
    anew, after a pause, for at least :data:`READ_ATTEMPTS` reads and until :data:`SWAP_WAIT`
    seconds have passed; a failure on a folder that nobody changed is raised at once. Nothing found: ``missing(message)`` (default ``error``), after a short wait while a save
    holds the lock (between its two renames the path is briefly empty). Never changes the disk.
    """
    asked = as_path(path, "load(path)", error=error)
    lock = sibling(asked, "lock")
    attempt = 0
    deadline = time.monotonic() + SWAP_WAIT
    while True:
        attempt += 1
        last = attempt >= READ_ATTEMPTS
        found = locate_saved(asked, is_complete)
        if found is None or not found.is_dir():
            if not last and lock.exists():  # a save is under way (or was killed): look again shortly
                time.sleep(0.01 * attempt)
                continue
            raise (missing or error)(_nothing_here(asked, what))
        before = _identity(found)
        try:
            return read(asked, found)
        except (VLAProError, OSError):
            # before is None: the folder went between the look and the read (a save's first rename)
            swapped = before is None or _identity(found) != before or (found != asked and _identity(asked) is not None)
            if not swapped or (last and time.monotonic() >= deadline):
                raise
            # the saver may be descheduled between its renames: without a pause every retry lands in that window
            time.sleep(0.001 * min(attempt, 10))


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
    fsync_dir(target.parent)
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
def path_lock(target: str | os.PathLike, what: str = "this folder", *, timeout: float = 0.0) -> Iterator[Path]:
    """Hold ``.<name>.lock`` beside ``target`` (exclusive ``flock``) while writing it.

    A second writer waits up to ``timeout`` seconds (default 0: not at all) for the first to
    finish, then gets :class:`SaveLockedError`. The lock of a killed process is freed by the
    kernel; its file is reused and removed by the next holder. A lock path that is a symlink, a
    FIFO or anything but a regular file is refused (:class:`SaveTargetError`), never followed or
    waited on. Where ``fcntl`` is missing (Windows) no lock is taken.
    """
    target = check_path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = sibling(target, "lock")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield lock
        return
    deadline = time.monotonic() + max(0.0, float(timeout))
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    pause = 0.001
    while True:
        try:
            fd = os.open(lock, flags, 0o644)
        except OSError as exc:
            raise SaveTargetError(f"{lock}: the lock of {target} cannot be opened as a regular file ({exc.strerror}); "
                                  "remove it if it is no lock of ours") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise SaveTargetError(f"{lock}: the lock of {target} is not a regular file; remove it")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            if time.monotonic() < deadline:  # poll, from 1 ms up to 50 ms between tries
                time.sleep(min(pause, max(0.0, deadline - time.monotonic())))
                pause = min(0.05, pause * 2)
                continue
            try:
                with _open_regular(lock, "lock") as f:
                    holder = f.read(64).decode("ascii", "replace").strip() or "?"
            except (OSError, VLAProError):
                holder = "?"
            waited = f" (waited {timeout:g} s)" if timeout > 0 else ""
            raise SaveLockedError(
                f"{target}: another process (pid {holder[:20]}) is writing {what} now{waited} "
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
    if not isinstance(rel, str) or not rel or "\0" in rel or Path(rel).is_absolute() or ".." in Path(rel).parts:
        raise error(f"{where}: path {short_repr(rel)} must be relative and inside the bank directory")
    path = root / rel
    real_root = root.resolve()
    real = path.resolve()
    if real != real_root and real_root not in real.parents:
        raise error(f"{where}: {rel} leads outside the bank directory (a symlink to {real}); refused")
    return path


def read_bytes(path: Path, what: str, *, error: type[ArtifactFormatError] = ArtifactFormatError) -> bytes:
    """The bytes of ``path`` if it is a regular file (symlinks followed); ``error`` naming the file otherwise."""
    try:
        with _open_regular(Path(path), what, error) as f:
            return f.read()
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
