"""The project's one Minari reader: find a dataset, open it, read its metadata and its episodes.

Both readers of demonstration datasets go through here: the training windows
(:func:`vlapro_envs.policies.data.load_minari_episodes`, any Minari dataset) and the suite's
expert demonstrations (:func:`vlapro_envs.experiments.demos.load_demos`, the
``vlapro/<task>/expert-v0`` datasets). ``minari`` is imported only inside the functions that
open a dataset, so a base install without it still imports the suite.

A dataset is named by a ``minari.MinariDataset``, a dataset id (``"vlapro/pick-place/expert-v0"``,
looked up under ``root`` or Minari's default folder, :func:`default_root`) or a folder: the
dataset's own folder or its ``data/`` folder (the one holding ``metadata.json``).

Example:
    >>> import tempfile
    >>> from vlapro_envs.datasets import DatasetNotFoundError, open_minari
    >>> try:
    ...     open_minari("vlapro/reach/expert-v0", root=tempfile.mkdtemp())
    ... except DatasetNotFoundError as e:  # also a FileNotFoundError
    ...     print(isinstance(e, FileNotFoundError))
    True
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator

from vlapro_envs.errors import VLAProError, short_repr

__all__ = [
    "DatasetNotFoundError",
    "DatasetSourceError",
    "default_root",
    "open_minari",
    "read_metadata",
    "iter_episodes",
]


class DatasetNotFoundError(VLAProError, FileNotFoundError):
    """No Minari dataset where one was named (no ``metadata.json`` in any place looked in)."""


class DatasetSourceError(VLAProError, TypeError):
    """A dataset was named by something that is neither a ``MinariDataset``, an id nor a path."""


def default_root() -> Path:
    """Minari's own datasets folder: ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def open_minari(source: Any, root: str | os.PathLike | None = None) -> Any:
    """``source`` as a ``minari.MinariDataset`` (see the module docstring for what it may be).

    Looks in ``source``, ``source/data`` and, when ``root`` is given or ``source`` is no existing
    path, ``<root or default_root()>/<source>/data``; :class:`DatasetNotFoundError` when none
    holds a ``metadata.json``.
    """
    from minari import MinariDataset

    if isinstance(source, MinariDataset):
        return source
    if not isinstance(source, (str, os.PathLike)):
        raise DatasetSourceError(
            f"expected a MinariDataset, a dataset id or a path, got {type(source).__name__} {short_repr(source)}"
        )
    path = Path(source).expanduser()
    candidates = [path, path / "data"]
    if root is not None or not path.exists():
        base = Path(root).expanduser() if root is not None else default_root()
        candidates += [base / str(source) / "data"]
    for c in candidates:
        if (c / "metadata.json").is_file():
            return MinariDataset(c)
    raise DatasetNotFoundError(
        f"no Minari dataset at {source!r} (looked in {[str(c) for c in candidates]}); give a dataset id "
        f"with root=, a dataset folder, or a MinariDataset"
    )


def read_metadata(source: Any) -> dict[str, Any]:
    """The dataset's ``metadata.json`` as JSON (no space or spec decoding): of a ``MinariDataset``
    or of a ``data/`` folder path. A missing file raises ``FileNotFoundError``, bad JSON ``ValueError``."""
    data_path = Path(source.storage.data_path) if hasattr(source, "storage") else Path(source)
    return json.loads((data_path / "metadata.json").read_text(encoding="utf-8"))


def iter_episodes(ds: Any) -> Iterator[tuple[Any, dict[str, Any]]]:
    """``(episode, episode_metadata)`` for each episode of the ``MinariDataset`` ``ds``, in order.

    ``episode`` is Minari's ``EpisodeData`` (``id``, ``observations``, ``actions``, ``rewards``,
    ``terminations``, ``truncations``, ``infos``); ``episode_metadata`` the dict Minari stores
    beside it (``seed`` and whatever the recorder added).
    """
    metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
    yield from zip(ds.iterate_episodes(), metas)
