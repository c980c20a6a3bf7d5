"""Units of work that are not episodes (training a seed's models, a residual-RL run) on local worker processes.

The rollout engine (:mod:`vlapro_envs.experiments.engine`) runs episodes; a benchmark's other units
of work (train one training seed's models, one residual-RL run) are plain functions of a JSON-able
payload. :func:`map_units` runs ``fn`` over the payloads on ``workers`` spawned processes (in this
process for ``workers=1``), in the payloads' order, with a progress bar. ``fn`` must be importable
by name (a module-level function) so a spawned worker can find it; each unit should cache its own
result on disk (:func:`vlapro_envs.experiments.results.cached_json`) so a rerun resumes.

Example:
    >>> from vlapro_envs.experiments.units import map_units
    >>> map_units(abs, [-1, 2], workers=1, progress=False)
    [1, 2]
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

from vlapro_envs.errors import check_int

__all__ = ["map_units"]


def map_units(fn: Callable[[Any], Any], payloads: Sequence[Any], workers: int = 1, desc: str = "units", *,
              progress: bool = True) -> list[Any]:
    """``[fn(p) for p in payloads]`` on ``workers`` spawned processes (in this process for 1), in order."""
    workers = check_int("workers", workers, low=1)
    payloads = list(payloads)
    if not payloads:
        return []
    from tqdm.auto import tqdm

    if workers <= 1:
        return [fn(p) for p in tqdm(payloads, desc=desc, disable=not progress)]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results: list[Any] = [None] * len(payloads)
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(fn, p): i for i, p in enumerate(payloads)}
        for f in tqdm(as_completed(futs), total=len(futs), desc=desc, disable=not progress):
            results[futs[f]] = f.result()
    return results
