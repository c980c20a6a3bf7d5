"""The errors of the demonstration datasets (recording, staging, loading), under one :class:`DemosError`.

Each also derives from the builtin its callers catch (``FileExistsError``, ``ValueError``...), so
``except ValueError`` keeps working; :class:`DatasetNotFoundError` is also the project's Minari
reader's :class:`vlapro_envs.datasets.DatasetNotFoundError`.
"""

from __future__ import annotations

from vlapro_envs import datasets
from vlapro_envs.errors import VLAProError

__all__ = [
    "DemosError",
    "DatasetExistsError",
    "ExpertFailureError",
    "StagingMismatchError",
    "RecorderBusyError",
    "DatasetNotFoundError",
    "DemosArgumentError",
    "DemosRootError",
]


class DemosError(VLAProError):
    """Base of the demonstration datasets' errors."""


class DatasetExistsError(DemosError, FileExistsError):
    """The dataset already exists and ``overwrite`` was not given."""


class ExpertFailureError(DemosError, RuntimeError):
    """The expert failed too often to reach the requested number of successes."""


class StagingMismatchError(DemosError, ValueError):
    """Staged episodes of an interrupted run were recorded with other parameters."""


class RecorderBusyError(DemosError, BlockingIOError):
    """Another process is recording the same dataset (same root and task) right now."""


class DatasetNotFoundError(DemosError, datasets.DatasetNotFoundError):
    """No recorded dataset of the task under the root (a ``FileNotFoundError``)."""


class DemosArgumentError(DemosError, TypeError, ValueError):
    """A bad argument to the recorder or loader (a ``TypeError`` and a ``ValueError``)."""


class DemosRootError(DemosError, NotADirectoryError):
    """The datasets root is a file, not a folder."""
