"""Procedural variants of Meta-World tasks: same scene, one procedural field changed.

VLA-Pro's hardest tests (sec. 5.1, appendix B.1) are tasks that look like a seen task but need
a different procedure: ``place_bell_behind`` beside the dominant ``place_*_stand``. Stock
Meta-World has few such pairs, so this module makes them, as Meta-World subclasses:

* **relative targets** (``target_point``): the blue goal marker stays visible (and is what
  ``obs[36:39]`` reports), but success needs the object 12 cm behind / left of / right of it.
  Only the instruction says which; the reward and the success check use the true target.
  Every variant of one base draws the object and the marker from **one shared distribution**
  (:data:`MARKER_RANGES`, the stock object range, and a separation of 15 cm between the object
  and every possible target), so nothing in the observation tells the variants apart: a
  policy has to read the instruction (a marker range per variant would leak the relation).
* **block objects** (``entity_shape``): the puck (a 4 cm upright cylinder) is replaced by a 4 cm
  cube with the same mass and contact parameters, by editing the scene with ``mujoco.MjSpec``.

Each variant is one row of :data:`VARIANTS` (data, not code); :data:`VARIANT_ENVS` holds the
classes, keyed like Meta-World's ``ENV_CLS_MAP``. Directions follow the schema's convention:
``front``/``back`` toward/away from the robot (-y/+y), ``left``/``right`` as the robot sees them
(-x/+x).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from gymnasium.spaces import Box

from vlapro_envs.errors import VLAProError

__all__ = ["Variant", "VARIANTS", "VARIANT_ENVS", "OFFSETS", "TARGET_OFFSET", "MARKER_RANGES", "VariantBuildError"]


class VariantBuildError(VLAProError, RuntimeError):
    """A variant's scene could not be built: its Meta-World asset lacks what the variant edits, or
    no episode start keeps the object far enough from every target; a ``RuntimeError``."""

TARGET_OFFSET = 0.12
"""Metres between the marker and the true target: beyond every success radius (<= 0.07 m), so
putting the object on the marker fails."""

OFFSETS = {
    "center": (0.0, 0.0, 0.0),
    "back": (0.0, TARGET_OFFSET, 0.0),
    "front": (0.0, -TARGET_OFFSET, 0.0),
    "left": (-TARGET_OFFSET, 0.0, 0.0),
    "right": (TARGET_OFFSET, 0.0, 0.0),
}


MARKER_RANGES = {
    # (low, high) of the marker, shared by every variant of the base. Inside the stock goal box
    # in x and z, lowered in y so the "behind" target (marker + 12 cm) stays on the reachable
    # table (hand y <= 1.0).
    "pick-place-v3": ((-0.1, 0.75, 0.05), (0.1, 0.83, 0.3)),
    # a pushed puck meets the back rail past y ~ 0.9 (measured), so push's markers sit lower
    "push-v3": ((-0.1, 0.70, 0.02), (0.1, 0.78, 0.02)),
}
MIN_SEPARATION = 0.15
"""Metres (x-y) between the object's start and the marker plus every offset (Meta-World's own
pick-place/push rule, applied to every possible target, so the start distribution is one)."""


@dataclass(frozen=True)
class Variant:
    """One variant: the Meta-World env it edits, where its target lies, and its object."""

    base: str  # Meta-World env name, e.g. "pick-place-v3"
    target: str = "center"  # a key of OFFSETS
    block: bool = False  # cube instead of the puck

    @property
    def offset(self) -> np.ndarray:
        return np.asarray(OFFSETS[self.target], dtype=np.float64)


VARIANTS: dict[str, Variant] = {
    "pick-place-behind-v3": Variant("pick-place-v3", "back"),
    "pick-place-left-v3": Variant("pick-place-v3", "left"),
    "pick-place-right-v3": Variant("pick-place-v3", "right"),
    "push-behind-v3": Variant("push-v3", "back"),
    "block-place-v3": Variant("pick-place-v3", "center", block=True),
    "block-push-v3": Variant("push-v3", "center", block=True),
    "block-place-behind-v3": Variant("pick-place-v3", "back", block=True),
    "block-place-left-v3": Variant("pick-place-v3", "left", block=True),
    "block-place-right-v3": Variant("pick-place-v3", "right", block=True),
    "block-push-behind-v3": Variant("push-v3", "back", block=True),
}
"""``front`` is defined but unused: stock targets lie beyond the objects' start, so a target in
front of the marker sits on the straight path to it and a marker-seeking policy would pass
through it (measured: 20/20 successes); behind/left/right are off that path (0-2/20)."""


_USED_TARGETS = ("center", "back", "left", "right")


class _MarkerOffset:
    """The visible marker sits ``_offset`` away from the true target ``_target_pos``; object and
    marker come from one distribution shared by every variant of the base task."""

    _offset = np.zeros(3)
    _marker_range: tuple[tuple[float, ...], tuple[float, ...]] = ((0.0,) * 3, (0.0,) * 3)

    def _get_state_rand_vec(self) -> np.ndarray:
        """``[object start, true target]`` for the stock ``reset_model``, drawn from ``np_random``."""
        obj_low, obj_high = self._random_reset_space.low[:3], self._random_reset_space.high[:3]
        offsets = np.array([OFFSETS[t] for t in _USED_TARGETS])[:, :2]
        for _ in range(1000):
            obj = self.np_random.uniform(obj_low, obj_high)
            marker = self.np_random.uniform(*self._marker_range)
            gaps = np.linalg.norm(marker[None, :2] + offsets - obj[None, :2], axis=1)
            if gaps.min() >= MIN_SEPARATION:
                vec = np.concatenate([obj, marker + self._offset])
                self._last_rand_vec = vec
                return vec
        raise VariantBuildError(f"could not draw, in 1000 tries, an object start at least {MIN_SEPARATION} m from every target "
                                f"(marker range {self._marker_range}); widen the object's or the marker's range")

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # Meta-World clips obs[36:39] to goal_space: widen it to hold every marker as well.
        m_low, m_high = (np.asarray(b, dtype=np.float64) for b in self._marker_range)
        low, high = self.goal_space.low, self.goal_space.high
        self.goal_space = Box(np.minimum(low, m_low), np.maximum(high, m_high), dtype=np.float64)
        self.__dict__.pop("sawyer_observation_space", None)

    @property
    def marker(self) -> np.ndarray:
        return self._target_pos - self._offset

    def reset_model(self) -> np.ndarray:
        super().reset_model()  # samples the object and the (true) target as stock does
        self.model.site("goal").pos = self.marker
        return self._get_obs()

    @property
    def _target_site_config(self) -> list[tuple[str, np.ndarray]]:
        return [("goal", self.marker)]

    def _get_pos_goal(self) -> np.ndarray:
        return self.marker


class _BlockObject:
    """Builds the scene with the main object's geom turned into a cube of the puck's size."""

    def _initialize_simulation(self) -> tuple[Any, Any]:
        spec = mujoco.MjSpec.from_file(self.fullpath)
        geoms = [g for g in spec.geoms if g.name == "objGeom"]
        if len(geoms) != 1:
            raise VariantBuildError(f"{self.fullpath} has {len(geoms)} geoms named objGeom; a block variant needs exactly 1")
        geoms[0].type = mujoco.mjtGeom.mjGEOM_BOX
        geoms[0].size = [0.02, 0.02, 0.02]
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)


def _build(name: str, variant: Variant) -> type:
    from metaworld.env_dict import ENV_CLS_MAP

    mixins: list[type] = [_MarkerOffset]  # also for "center": the same start distribution
    if variant.block:
        mixins.append(_BlockObject)
    cls_name = "".join(part.capitalize() for part in name.removesuffix("-v3").split("-")) + "EnvV3"
    attrs = {"_offset": variant.offset, "_marker_range": MARKER_RANGES[variant.base], "__module__": __name__}
    return type(cls_name, (*mixins, ENV_CLS_MAP[variant.base]), attrs)


VARIANT_ENVS: dict[str, type] = {name: _build(name, v) for name, v in VARIANTS.items()}
