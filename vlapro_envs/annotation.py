"""Ground-truth stage tracking: which stage of ``D_i`` the episode is in, from sim state only.

Each stage of a task's procedural state sequence ``D_i`` (VLA-Pro sec. 3.1) carries a
completion test, a conjunction of :mod:`~vlapro_envs.predicates`. The tracker starts at stage 0
on reset; whenever the current stage's test holds it moves to the next. Meta-World's success check puts it on the last stage. The index never
goes back within an episode: it records the furthest stage the *world* has reached, whatever
acts on it. An episode starts on stage 0 and moves at most one stage per env step, so the trace
of stage indices visits ``D_i`` in order; only success may jump straight to the last stage.
"""

from __future__ import annotations

from typing import Callable, Sequence

from vlapro_envs.errors import CatalogError
from vlapro_envs.schema import ProceduralState

from .predicates import SimView

__all__ = ["StageTracker"]


class StageTracker:
    """Tracks the stage index of one episode. ``tests[m]`` completes stage ``m``."""

    def __init__(
        self,
        states: Sequence[ProceduralState],
        tests: Sequence[Sequence[Callable[[SimView], bool]]],
    ) -> None:
        if len(states) != len(tests) or not states:
            raise CatalogError(f"a task needs at least one stage and one test list per stage; got {len(states)} stages and {len(tests)} test lists")
        self.states = tuple(states)
        self._tests = tuple(tuple(t) for t in tests)
        self._dicts = tuple(s.to_dict() for s in self.states)
        self.last = len(self.states) - 1
        self.stage = 0

    def reset(self, view: SimView) -> int:
        self.stage = 0
        return self.stage

    def update(self, view: SimView) -> int:
        if view.info.get("success"):
            self.stage = self.last
            return self.stage
        if self.stage < self.last:
            for test in self._tests[self.stage]:
                if not test(view):
                    return self.stage
            self.stage += 1
        return self.stage

    @property
    def state(self) -> ProceduralState:
        return self.states[self.stage]

    def state_dict(self) -> dict[str, str]:
        """The current stage's procedural state as a fresh dict (safe for callers to mutate)."""
        return dict(self._dicts[self.stage])
