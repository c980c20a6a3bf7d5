"""Loading recorded demonstrations back exactly, as :class:`DemoEpisode` s, through the project's one Minari reader.

The dataset is opened and iterated by :mod:`vlapro_envs.datasets` (the reader the training
windows use too); this module checks it is a ``vlapro-demos`` dataset and decodes the
procedural-state codes with the schema table stored in its own metadata.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from vlapro_envs.bimanual.catalog import resolve_task as get_task  # single-arm and VLAPro/bimanual-* ids
from vlapro_envs.datasets import iter_episodes, open_minari, read_metadata
from vlapro_envs.experiments.demo_errors import DatasetNotFoundError, DemosError
from vlapro_envs.experiments.minari_format import FORMAT_VERSION, dataset_id, dataset_path, decode_states, resolve_root

__all__ = ["DemoEpisode", "open_dataset", "iter_demos", "load_demos"]


@dataclass
class DemoEpisode:
    """One recorded episode, as recorded. ``T`` actions; observations and annotation have ``T + 1``.

    ``observations[t]`` is what the expert saw before ``actions[t]``; ``stages[t]`` and
    ``procedural_states[t]`` are ``info["stage"]`` / ``info["procedural_state"]`` returned
    with ``observations[t]`` (``t = 0``: from ``reset``).
    """

    id: int
    task: str
    seed: int
    instruction: str
    instruction_index: int
    success: bool
    steps_to_success: int
    observations: Any  # (T+1, 39) float64, or {"state": ..., "pixels": (T+1, H, W, 3) uint8}
    actions: np.ndarray  # (T, 4) float32
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    stages: np.ndarray  # (T+1,) int16
    successes: np.ndarray  # (T+1,) bool, info["success"]
    procedural_state_codes: dict[str, np.ndarray] = field(repr=False)  # field -> (T+1,) int16
    procedural_states: list[dict[str, str]] = field(repr=False)  # T+1 dicts of the 5 fields

    def __len__(self) -> int:
        return len(self.actions)

    def __repr__(self) -> str:
        return (
            f"DemoEpisode(id={self.id}, task={self.task!r}, seed={self.seed}, steps={len(self)}, "
            f"success={self.success}, stages={sorted(set(self.stages.tolist()))}, instruction={self.instruction!r})"
        )


def open_dataset(task: str, root: str | os.PathLike | None = None) -> Any:
    """The task's dataset as a :class:`minari.MinariDataset` (:class:`DatasetNotFoundError`, a
    ``FileNotFoundError``, if absent)."""
    path = dataset_path(task, root) / "data"
    if not (path / "metadata.json").is_file():
        raise DatasetNotFoundError(
            f"no dataset {dataset_id(task)!r} under {resolve_root(root)}; record it with "
            f"`vlapro demos --tasks {get_task(task).name}` or vlapro_envs.experiments.demos.record_demos"
        )
    return open_minari(path)


def iter_demos(task: str, root: str | os.PathLike | None = None) -> Iterator[DemoEpisode]:
    """Episodes of the task's dataset one at a time (for pixel datasets that do not fit in memory)."""
    ds = open_dataset(task, root)
    vl = read_metadata(ds).get("vlapro")
    if not isinstance(vl, dict) or vl.get("format") != FORMAT_VERSION:
        raise DemosError(
            f"{ds.storage.data_path} is not a {FORMAT_VERSION} dataset (metadata 'vlapro.format' is "
            f"{None if not isinstance(vl, dict) else vl.get('format')!r}); record it with "
            f"vlapro_envs.experiments.demos.record_demos"
        )
    for ep, meta in iter_episodes(ds):
        ps = ep.infos["procedural_state"]
        codes = {f: np.asarray(ps[f]) for f in vl["schema"]["fields"]}
        yield DemoEpisode(
            id=int(ep.id),
            task=vl["task"],
            seed=int(meta["seed"]),
            instruction=str(meta["instruction"]),
            instruction_index=int(meta["instruction_index"]),
            success=bool(meta["success"]),
            steps_to_success=int(meta["steps_to_success"]),
            observations=ep.observations,
            actions=ep.actions,
            rewards=ep.rewards,
            terminations=ep.terminations,
            truncations=ep.truncations,
            stages=np.asarray(ep.infos["stage"]),
            successes=np.asarray(ep.infos["success"]),
            procedural_state_codes=codes,
            procedural_states=decode_states(codes, vl),
        )


def load_demos(task: str, root: str | os.PathLike | None = None) -> list[DemoEpisode]:
    """Every episode of ``task``'s dataset, in seed order, exactly as recorded.

    Procedural states are decoded with the schema table stored in the dataset's own metadata,
    so a dataset stays readable after the schema gains values.
    """
    return list(iter_demos(task, root))
