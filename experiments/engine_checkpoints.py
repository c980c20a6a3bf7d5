"""The engine's checkpoint records: one JSON file per finished job, reused when its fingerprint matches.

A record is written atomically (:mod:`vlapro_envs.storage`) as ``{"fingerprint", "wall_s",
"records"}`` under the run's ``checkpoint_dir``; the fingerprint is the job plus a digest of its
``run`` folder's files (and of its gate), so a record is reused only for the very same work,
whichever backend wrote it.

What is read back is checked before it is used: a file that is not JSON (or not a regular file)
is re-run with a warning; a record whose fingerprint matches but whose content is not what the
engine writes (a field missing, unknown or of the wrong type, such as ``"success": "false"``,
episodes that are not the job's) is a :class:`CheckpointRecordError` naming the file and the
field, raised before any job runs. A ``checkpoint_dir`` that is a file, or cannot be made, is a
:class:`CheckpointRootError`, also before any job runs.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

from vlapro_envs.experiments.engine_jobs import EngineError, EpisodeRecord, Job, records_from_json, records_to_json

__all__ = [
    "CHECKPOINT_FORMAT",
    "GATES_DIR",
    "gate_path",
    "CheckpointRecordError",
    "CheckpointRootError",
    "Checkpoints",
]

CHECKPOINT_FORMAT = "vlapro-engine-checkpoint/1"


class CheckpointRecordError(EngineError, TypeError):
    """A checkpoint record whose fingerprint matches holds a field the engine never writes (names file and field)."""


class CheckpointRootError(EngineError, NotADirectoryError):
    """``checkpoint_dir`` is not a folder the engine can write into (a file, or a path that cannot be made)."""


GATES_DIR = "gates"
"""Where a run folder keeps its fitted retrieval gates (``<run>/gates/<name>.json``)."""


def gate_path(run: str | Path, name: str) -> Path:
    """The file of gate ``name`` beside a run's models."""
    return Path(run) / GATES_DIR / f"{name}.json"


def tree_digest(path: Path, skip: tuple[str, ...] = ()) -> str | None:
    """sha256 over a folder's files (relative path + content hash), hidden names and top-level
    folders ``skip`` left out; None if absent."""
    if not path.exists():
        return None
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(q for q in path.rglob("*") if q.is_file())
    for p in files:
        rel = p.relative_to(path) if p != path else Path(p.name)
        if any(part.startswith(".") for part in rel.parts) or (p != path and rel.parts[0] in skip):
            continue
        d = hashlib.sha256()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                d.update(block)
        h.update(f"{rel.as_posix()}\0{d.hexdigest()}\n".encode())
    return h.hexdigest()



_RECORD_FIELDS = ("method", "task", "train_seed", "seed", "success", "steps", "reward", "first_success", "extra")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_records(path: Path, data: Any, job: Job) -> list[EpisodeRecord]:
    """The records of a checkpoint file whose fingerprint matched ``job``, every field checked (no coercion)."""
    from vlapro_envs.storage import is_finite_number

    def bad(field: str, value: Any, allowed: str) -> CheckpointRecordError:
        from vlapro_envs.errors import short_repr

        return CheckpointRecordError(
            f"{path}: field {field} is {short_repr(value, 80)}; it must be {allowed}. The engine never writes this: "
            f"delete the file to re-run that job, or run with fresh=True")

    if not is_finite_number(data.get("wall_s")) or data["wall_s"] < 0:
        raise bad("wall_s", data.get("wall_s"), "a number of seconds >= 0")
    recs = data.get("records")
    if not isinstance(recs, list) or len(recs) != len(job.seeds):
        raise bad("records", recs, f"a list of {len(job.seeds)} episode records (one per seed of the job)")
    for i, d in enumerate(recs):
        where = f"records[{i}]"
        if not isinstance(d, dict) or set(d) != set(_RECORD_FIELDS):
            got = sorted(d) if isinstance(d, dict) else d
            raise bad(where, got, f"an object with exactly the fields {', '.join(_RECORD_FIELDS)}")
        expect = {"method": job.method.name, "task": job.task, "train_seed": job.train_seed, "seed": job.seeds[i]}
        for name, want in expect.items():
            if type(d[name]) is not type(want) or d[name] != want:
                raise bad(f"{where}.{name}", d[name], f"{want!r} (this job's)")
        if not isinstance(d["success"], bool):
            raise bad(f"{where}.success", d["success"], "true or false (a JSON boolean)")
        if not _is_int(d["steps"]) or not 0 <= d["steps"] <= job.max_steps:
            raise bad(f"{where}.steps", d["steps"], f"an int in [0, {job.max_steps}] (the job's max_steps)")
        if not is_finite_number(d["reward"]):
            raise bad(f"{where}.reward", d["reward"], "a finite number")
        fs = d["first_success"]
        if fs is not None and (not _is_int(fs) or not 1 <= fs <= d["steps"]):
            raise bad(f"{where}.first_success", fs, f"null or an int in [1, {d['steps']}] (the episode's steps)")
        if (fs is not None) != d["success"]:
            raise bad(f"{where}.first_success", fs, f"{'an int' if d['success'] else 'null'}, as success is "
                      f"{str(d['success']).lower()}")
        if not isinstance(d["extra"], dict):
            raise bad(f"{where}.extra", d["extra"], "an object (the method's log)")
    return records_from_json(recs)


class Checkpoints:
    """One JSON file per finished job under ``folder``; a job's fingerprint decides reuse."""

    def __init__(self, folder: str | os.PathLike | None, fresh: bool) -> None:
        self.folder = None if folder is None else _root(folder)
        self.fresh = fresh
        self._digests: dict[str, str | None] = {}
        self.resumed = 0
        self.stale = 0


    def fingerprint(self, job: Job) -> dict[str, Any]:
        fp = {"format": CHECKPOINT_FORMAT, "job": job.to_dict()}
        if job.run is not None:
            if job.run not in self._digests:  # gates are fitted after some jobs ran: each gated job digests its own
                self._digests[job.run] = tree_digest(Path(job.run), skip=(GATES_DIR,))
            fp["run_digest"] = self._digests[job.run]
            if job.method.gate is not None:
                fp["gate_digest"] = tree_digest(gate_path(job.run, job.method.gate))
            fp["job"] = {**fp["job"], "run": None}  # the folder's content decides, not where it lies
        return fp

    def load(self, job: Job) -> list[EpisodeRecord] | None:
        """The job's records if its checkpoint matches (checked field by field), else None (run it)."""
        from vlapro_envs.errors import ArtifactFormatError
        from vlapro_envs.storage import read_json

        if self.folder is None or self.fresh:
            return None
        p = self.folder / f"{job.key}.json"
        if not p.is_file():
            return None
        try:
            d = read_json(p, "engine checkpoint")
        except ArtifactFormatError as exc:
            warnings.warn(f"engine: checkpoint {p.name} is unreadable ({short(exc)}); re-running it",
                          RuntimeWarning, stacklevel=3)
            return None
        if not isinstance(d, dict):
            warnings.warn(f"engine: checkpoint {p.name} is unreadable (not a JSON object); re-running it",
                          RuntimeWarning, stacklevel=3)
            return None
        if d.get("fingerprint") != json.loads(json.dumps(self.fingerprint(job))):
            self.stale += 1
            return None
        if set(d) != {"fingerprint", "wall_s", "records"}:
            raise CheckpointRecordError(f"{p}: the record's fields are {sorted(d)}; an engine checkpoint holds exactly "
                                        f"fingerprint, wall_s, records. Delete the file to re-run that job, or run "
                                        f"with fresh=True")
        recs = check_records(p, d, job)
        self.resumed += 1
        return recs

    def save(self, job: Job, records: Sequence[EpisodeRecord], wall_s: float) -> None:
        if self.folder is None:
            return
        from vlapro_envs.storage import atomic_write_text, dumps_json

        atomic_write_text(self.folder / f"{job.key}.json", dumps_json(
            {"fingerprint": self.fingerprint(job), "wall_s": wall_s, "records": records_to_json(records)}))


def short(exc: BaseException) -> str:
    text = str(exc)
    return type(exc).__name__ + (f": {text[:160]}" if text else "")


def _root(folder: str | os.PathLike) -> Path:
    """``folder`` made (with its parents) and checked writable now, before any job runs."""
    try:
        path = Path(folder)
        if path.exists() and not path.is_dir():
            raise CheckpointRootError(f"checkpoint_dir {str(path)!r} is not a folder (it is a file); pass a folder "
                                      f"path, or remove the file")
        path.mkdir(parents=True, exist_ok=True)
    except CheckpointRootError:
        raise
    except (OSError, ValueError, TypeError) as exc:
        raise CheckpointRootError(f"checkpoint_dir {folder!r} cannot be used as a folder: {short(exc)}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise CheckpointRootError(f"checkpoint_dir {str(path)!r} is not writable by this user; pass a folder you "
                                  f"can write into")
    return path
