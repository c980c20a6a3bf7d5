"""Scripted-expert demonstrations as Minari datasets: record (resumably) and load them back exactly.

The public entry point (the ``vlapro demos`` command line and the experiments import from here);
the work is done, one idea a module, by :mod:`.demo_record` (the recorder), :mod:`.demo_staging`
(crash-safe staging), :mod:`.minari_format` (ids, paths, the episode coding and the dataset
build), :mod:`.demo_load` (loading, through the project's one Minari reader
:mod:`vlapro_envs.datasets`) and :mod:`.demo_errors`.

One Minari dataset per task, id ``vlapro/<task>/expert-v0`` (:func:`dataset_id`), stored under
``root`` in Minari's own layout (``<root>/vlapro/<task>/expert-v0/data/``), so
``minari.load_dataset("vlapro/pick-place/expert-v0")`` reads it when ``MINARI_DATASETS_PATH``
is ``root``. ``root=None`` means Minari's own default: ``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``. The storage format is Minari's HDF5 (``minari[hdf5]``, i.e. ``h5py``).

What one episode holds (Minari's layout: ``T`` actions, ``T + 1`` observations and infos, the
first from ``reset``):

* ``observations`` (the 39-dim state, or ``{"state", "pixels"}`` with ``pixels=True``),
  ``actions`` (the expert's float32 actions), ``rewards``, ``terminations``, ``truncations``;
* ``infos["stage"]`` (int16, the tracker's stage index), ``infos["success"]`` (bool), and
  ``infos["procedural_state"]``: one int16 code per field. The four scored fields are coded by
  :func:`vlapro_envs.schema.encode_field` (the index in :data:`vlapro_envs.schema.SCHEMA`); ``subtask``
  (free text) is an index into the dataset metadata's ``subtasks`` list;
* episode metadata: Minari's ``seed`` (``env.reset(seed=seed)`` replays it), ``instruction``
  (the drawn paraphrase, as text) and ``instruction_index`` (its index in the metadata's
  ``instructions``, the task's paraphrase list), ``success``, ``steps_to_success`` (1-based
  step of the first success, ``-1`` for none), and Minari's reward statistics.

Dataset metadata carries, under ``"vlapro"``, the task, the schema (``SCHEMA_VERSION``, the
field order ``FIELDS`` and every field's allowed values) the codes were written with, the
instructions and subtasks lists, ``D_i``, the recording parameters, and the seeds: ``seeds``
(recorded, in episode order), ``failed_seeds`` and ``skipped_seeds`` (failures not kept).

Rules of recording (the paper's default: 50 successful demonstrations per seen task):

* seeds ``seed, seed + 1, ...`` are drawn until ``n_episodes`` successes; a failed seed is
  skipped (and listed in ``skipped_seeds``), or, with ``keep_failures=True``, kept as an
  episode with ``success=False``: the successful episodes are then the same as without it.
  At most ``max_attempts`` seeds are tried (default ``2 * n_episodes + 10``), then
  :class:`ExpertFailureError`;
* an episode stops :data:`POST_SUCCESS_STEPS` (10) steps after its first success, its last
  step marked ``truncated=True`` (the recorder cut it; the env never terminates by itself), or
  at the time limit (500 steps, the ``TimeLimit``'s own truncation);
* every finished episode is first written to a staging folder next to the dataset
  (``.expert-v0.staging/``, one ``.npz`` file per seed, written atomically by
  :mod:`vlapro_envs.storage`, no pickle); the dataset is then built from those files in a
  folder of its own and renamed into place (:func:`vlapro_envs.storage.atomic_directory`). After
  an interruption the same call continues from the staged seeds, so the result equals an
  uninterrupted run; staging made with other parameters is refused (:class:`StagingMismatchError`);
* staged files are fsynced and checked when read back (a readable zip whose every member passes
  its CRC, whose ``meta`` names the seed of its file name): a truncated, corrupt or copied file is
  dropped, with a warning, and its seed recorded again, so one bad file never blocks a resume;
* one recorder per dataset at a time: a second one on the same root and task gets
  :class:`RecorderBusyError` at once (a ``.<name>.lock`` beside the dataset, freed by the kernel
  when a recorder is killed); leftovers of killed runs (``.<name>.tmp-*``, ``.<name>.old-*``,
  ``.<name>.building-*`` of older versions, temporary staged files) are removed by the next run;
* an existing dataset is never replaced unless ``overwrite=True`` (:class:`DatasetExistsError`).

Example:
    >>> import tempfile
    >>> from vlapro_envs.experiments.demos import record_demos, load_demos
    >>> root = tempfile.mkdtemp()
    >>> summary = record_demos("reach", n_episodes=2, root=root, progress=False)
    >>> eps = load_demos("reach", root=root)
    >>> len(eps), eps[0].seed, eps[0].success, eps[0].procedural_states[0]["action"]
    (2, 0, True, 'reach')
"""

from __future__ import annotations

from vlapro_envs.datasets import default_root
from vlapro_envs.experiments.demo_errors import (
    DatasetExistsError,
    DatasetNotFoundError,
    DemosArgumentError,
    DemosError,
    DemosRootError,
    ExpertFailureError,
    RecorderBusyError,
    StagingMismatchError,
)
from vlapro_envs.experiments.demo_load import DemoEpisode, iter_demos, load_demos, open_dataset
from vlapro_envs.experiments.demo_record import (
    DEFAULT_FRAME_SIZE,
    MAX_EPISODE_STEPS,
    MIN_FRAME_SIZE,
    POST_SUCCESS_STEPS,
    RecordSummary,
    record_demos,
    record_split,
)
from vlapro_envs.experiments.minari_format import (
    DATASET_NAME,
    FORMAT_VERSION,
    NAMESPACE,
    dataset_id,
    dataset_path,
    recording_camera,
)

__all__ = [
    "NAMESPACE",
    "DATASET_NAME",
    "POST_SUCCESS_STEPS",
    "MAX_EPISODE_STEPS",
    "DEFAULT_FRAME_SIZE",
    "MIN_FRAME_SIZE",
    "FORMAT_VERSION",
    "DemoEpisode",
    "RecordSummary",
    "DemosError",
    "DatasetExistsError",
    "ExpertFailureError",
    "StagingMismatchError",
    "RecorderBusyError",
    "DatasetNotFoundError",
    "DemosArgumentError",
    "DemosRootError",
    "dataset_id",
    "dataset_path",
    "default_root",
    "recording_camera",
    "record_demos",
    "record_split",
    "open_dataset",
    "iter_demos",
    "load_demos",
]
