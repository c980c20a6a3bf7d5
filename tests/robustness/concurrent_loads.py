"""Loads during concurrent saves: how many loads get neither the old nor the new copy.

One process saves the same artifact over and over (versions alternate), another loads it in a loop
and counts each outcome: a complete copy (the old or the new), or an error (a false alarm: nothing
on disk is corrupt). Run from the repository root::

    python tests/robustness/concurrent_loads.py --kind memory --seconds 20
    python tests/robustness/concurrent_loads.py --kind checkpoint --seconds 20

Prints one JSON line: loads, saves, errors by type and the false-alarm rate.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from collections import Counter

__all__ = ["measure"]

KINDS = ("memory", "prototype", "checkpoint")


def _make(kind: str, version: int):
    if kind == "checkpoint":
        import torch

        from vlapro_envs.checkpoint import save_checkpoint

        def save(path):
            return save_checkpoint(path, format="probe/1", meta={"version": version},
                                   tensors={"w": torch.full((64, 64), float(version))})
        return save
    from robust_helpers import make  # beside this script (its folder is first on the import path)

    return make(kind, version).save


def _load(kind: str, path) -> int:
    if kind == "checkpoint":
        from vlapro_envs.checkpoint import load_checkpoint

        meta, tensors = load_checkpoint(path, format="probe/1")
        assert float(tensors["w"][0, 0]) == meta["version"], "weights of one save with the JSON of another"
        return int(meta["version"])
    from robust_helpers import load, version_of

    return version_of(load(kind, path))


def _saver(kind: str, path: str, stop, counter) -> None:
    savers = [_make(kind, v) for v in (1, 2)]
    i = 0
    while not stop.is_set():
        savers[i % 2](path)
        i += 1
    counter.value = i


def measure(kind: str, seconds: float, folder: str) -> dict:
    """Save and load ``kind`` at once for ``seconds``; the counts of each load outcome."""
    path = os.path.join(folder, "artifact")
    _make(kind, 1)(path)
    ctx = mp.get_context("fork")
    stop, counter = ctx.Event(), ctx.Value("i", 0)
    p = ctx.Process(target=_saver, args=(kind, path, stop, counter))
    p.start()
    outcomes: Counter = Counter()
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            try:
                outcomes[f"version {_load(kind, path)}"] += 1
            except Exception as exc:  # every failure is counted: none should happen
                outcomes[f"{type(exc).__name__}: {str(exc)[:80]}"] += 1
    finally:
        stop.set()
        p.join(60)
    loads = sum(outcomes.values())
    errors = {k: v for k, v in outcomes.items() if not k.startswith("version ")}
    return {"kind": kind, "seconds": seconds, "loads": loads, "saves": counter.value,
            "errors": errors, "false_alarm_rate": sum(errors.values()) / max(1, loads)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", choices=KINDS, default="memory")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        print(json.dumps(measure(args.kind, args.seconds, d)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
