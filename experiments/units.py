"""Units of work that are not episodes (training a seed's models, a residual-RL run) on local worker processes.

The rollout engine (:mod:`vlapro_envs.experiments.engine`) runs episodes; a benchmark's other units
of work (train one training seed's models, one residual-RL run) are plain functions of a JSON-able
payload. :func:`map_units` runs ``fn`` over the payloads on ``workers`` spawned processes (in this
process for ``workers=1``), in the payloads' order, with a progress bar. ``fn`` must be importable
by name (a module-level function) so a spawned worker can find it; each unit should cache its own
result on disk (:func:`vlapro_envs.experiments.results.cached_json`) so a rerun resumes.

``start_method="fork"`` (where the platform has it; :data:`FORK`) starts the workers without
importing anything again: a spawned worker imports torch and the suite afresh, about 8 s a
process here (17 s where Python writes no bytecode), which a short unit does not repay. A forked
worker must not use the parent's thread pools: units that run torch set one thread first, as
PyTorch's DataLoader workers do.

Example:
    >>> from vlapro_envs.experiments.units import map_units
    >>> map_units(abs, [-1, 2], workers=1, progress=False)
    [1, 2]
"""

from __future__ import annotations

import sys
from typing import Any, Callable, Sequence

from vlapro_envs.errors import check_choice, check_int

__all__ = ["FORK", "map_units"]

FORK = "fork" if sys.platform == "linux" else "spawn"
"""``"fork"`` on Linux, else ``"spawn"`` (macOS's fork is unsafe with system frameworks loaded)."""


def map_units(fn: Callable[[Any], Any], payloads: Sequence[Any], workers: int = 1, desc: str = "units", *,
              progress: bool = True, start_method: str = "spawn") -> list[Any]:
    """``[fn(p) for p in payloads]`` on ``workers`` processes (in this process for 1), in order; they are
    started by ``start_method`` (``"spawn"``, ``"forkserver"`` or ``"fork"``)."""
    workers = check_int("workers", workers, low=1)
    check_choice("start_method", start_method, ("spawn", "forkserver", "fork"))
    payloads = list(payloads)
    if not payloads:
        return []
    from tqdm.auto import tqdm

    if workers <= 1:
        return [fn(p) for p in tqdm(payloads, desc=desc, disable=not progress)]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results: list[Any] = [None] * len(payloads)
    with ProcessPoolExecutor(workers, mp_context=mp.get_context(start_method)) as ex:
        futs = {ex.submit(fn, p): i for i, p in enumerate(payloads)}
        for f in tqdm(as_completed(futs), total=len(futs), desc=desc, disable=not progress):
            results[futs[f]] = f.result()
    return results
