"""Crash-safe staging of recorded episodes: one checked ``.npz`` per seed, so an interrupted recording resumes.

The staging folder lies next to the dataset (``.expert-v0.staging/``, :func:`staging_path`) and
holds ``config.json`` (the recording parameters) and one ``seed_<s>.npz`` per finished episode.
Every file is written by the project's one atomic writer (:mod:`vlapro_envs.storage`: a
temporary file, fsync, rename, directory fsync), without pickle. A staged file is checked when
read back (a readable zip whose every member passes its CRC, whose ``meta`` names the seed of
its file name): a truncated, corrupt or copied file is dropped with a warning and its seed
recorded again, so one bad file never blocks a resume. Staging made with other parameters is
refused (:class:`~vlapro_envs.experiments.demo_errors.StagingMismatchError`).
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from vlapro_envs.errors import short_repr
from vlapro_envs.experiments.demo_errors import DemosError, StagingMismatchError
from vlapro_envs.experiments.minari_format import dataset_id
from vlapro_envs.storage import atomic_write_text, atomic_write_with

__all__ = ["Staging", "staging_path"]


def staging_path(task: str, root: str | os.PathLike) -> Path:
    """``<root>/vlapro/<task>/.expert-v0.staging``: the staging folder of ``task``'s dataset."""
    final = Path(root) / dataset_id(task)
    return final.parent / f".{final.name}.staging"


class Staging:
    """``<dataset>.staging/``: ``config.json`` and one ``seed_<s>.npz`` per finished episode.

    ``config``: the recording parameters (a JSON object) every staged file was made with.
    """

    def __init__(self, path: Path, config: dict[str, Any]) -> None:
        self.path = path
        self.config = config

    def open(self) -> None:
        """Start or resume: remove temporary files of a killed write, check or write ``config.json``."""
        cfg_file = self.path / "config.json"
        if self.path.is_dir():
            for pattern in (".*.tmp-*", ".*.tmp"):  # the writer's temporary files, and older ones
                for tmp in self.path.glob(pattern):
                    tmp.unlink(missing_ok=True)
        if cfg_file.is_file():
            try:
                found = json.loads(cfg_file.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                found = None
            if found is None:  # unreadable: nothing staged can be trusted; start again
                warnings.warn(f"{cfg_file} is unreadable; discarding the staged episodes and recording again",
                              RuntimeWarning, stacklevel=3)
                shutil.rmtree(self.path)
                self.open()
                return
            if found != self.config:
                raise StagingMismatchError(
                    f"{self.path} holds episodes of an interrupted run recorded with other parameters "
                    f"({short_repr(found, 400)}) than now ({self.config}); rerun with those parameters "
                    f"to resume, or pass overwrite=True (--overwrite) to discard them"
                )
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_text(cfg_file, json.dumps(self.config, indent=1) + "\n")

    def file(self, seed: int) -> Path:
        return self.path / f"seed_{seed:09d}.npz"

    def load_meta(self, seed: int) -> dict[str, Any] | None:
        """The staged episode's meta, or None when absent; a bad file is removed (then rerun).

        Bad: not a complete zip (truncated), a member failing its CRC, no readable ``meta``, a
        ``meta`` whose seed differs from the file name's (a copied file), or missing arrays.
        """
        path = self.file(seed)
        if not path.is_file():
            return None
        why = self._check(path, seed)
        if why is None:
            with np.load(path, allow_pickle=False) as z:
                return json.loads(str(z["meta"][()]))
        warnings.warn(f"staged episode {path.name} is unusable ({why}); it is removed and seed {seed} recorded again",
                      RuntimeWarning, stacklevel=2)
        path.unlink(missing_ok=True)
        return None

    @staticmethod
    def _check(path: Path, seed: int) -> str | None:
        """Why the staged file cannot be used, or None when it is whole and belongs to ``seed``."""
        try:
            with zipfile.ZipFile(path) as zf:
                bad = zf.testzip()  # reads every member and checks its CRC
                if bad is not None:
                    return f"member {bad} fails its CRC"
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"][()]))
                if not isinstance(meta, dict):
                    return "its meta is not an object"
                if meta.get("seed") != seed:
                    return f"it holds seed {short_repr(meta.get('seed'))}, not {seed} (a copied or renamed file)"
                if not {"steps", "success"} <= set(meta):
                    return "its meta lacks steps/success"
                if meta.get("has_arrays") and not {"actions", "stage", "rewards"} <= set(z.files):
                    return "arrays are missing"
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile, TypeError) as exc:
            return f"{type(exc).__name__}: {short_repr(str(exc), 120)}"
        return None

    def load_arrays(self, seed: int) -> dict[str, np.ndarray]:
        """The staged episode's arrays (a file that became unreadable is removed, then :class:`DemosError`)."""
        try:
            with np.load(self.file(seed), allow_pickle=False) as z:
                return {k: z[k] for k in z.files if k != "meta"}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            self.file(seed).unlink(missing_ok=True)
            raise DemosError(
                f"staged episode {self.file(seed).name} became unreadable while the dataset was built "
                f"({type(exc).__name__}); it was removed: rerun the same call to record it again"
            ) from None

    def save(self, episode: dict[str, Any], keep_arrays: bool) -> dict[str, Any]:
        """Stage one finished episode (its arrays only when ``keep_arrays``); returns its meta."""
        meta = dict(episode["meta"], has_arrays=keep_arrays)
        arrays = episode["arrays"] if keep_arrays else {}
        payload = {"meta": np.array(json.dumps(meta)), **arrays}
        atomic_write_with(self.file(meta["seed"]), lambda f: np.savez(f, **payload))
        return meta
