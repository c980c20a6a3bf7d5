"""One helper the policy modules share: build a module's parameters under a seed without touching the global RNG."""

from __future__ import annotations

from typing import Callable

import torch

__all__ = ["seeded_build"]


def seeded_build(build: Callable[[], None], seed: int | None) -> None:
    """Run ``build()`` (which creates parameters) under a forked CPU RNG seeded with ``seed``.

    ``seed=None`` builds from the global RNG as usual. With a seed the initial weights depend on
    it alone, and the caller's RNG stream is left exactly where it was.

    Example:
        >>> _ = torch.manual_seed(0); before = torch.rand(1)
        >>> _ = torch.manual_seed(0)
        >>> out = []
        >>> seeded_build(lambda: out.append(torch.nn.Linear(2, 2)), seed=7)
        >>> bool(torch.rand(1) == before)  # the caller's stream did not move
        True
        >>> a, b = [], []
        >>> seeded_build(lambda: a.append(torch.nn.Linear(2, 2)), 7); seeded_build(lambda: b.append(torch.nn.Linear(2, 2)), 7)
        >>> torch.equal(a[0].weight, b[0].weight)
        True
    """
    if seed is None:
        build()
        return
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        build()
