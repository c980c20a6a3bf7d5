"""A state observation whose object and goal positions are read from the frame: a state policy on perception."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .errors import SpaceMismatchError, WrapperArgumentError

if TYPE_CHECKING:  # torch and the policies load only when a wrapper is built
    from vlapro_envs.policies.behavior_vla import BehaviorVLA

__all__ = ["PerceivedStateWrapper"]

META_WORLD_STATE = 39
"""Size of the Meta-World state: slots 0-17 now, 18-35 the same at the previous frame, 36-38 the goal."""


class PerceivedStateWrapper(gym.ObservationWrapper[np.ndarray, Any, Any], gym.utils.RecordConstructorArgs):
    """The env's state with the slots a frame readout reads replaced by its readings.

    Wraps an env with ``obs_mode="state+pixels"`` (a Dict of ``"state"`` and ``"pixels"``) rendered
    at the readout's frame size, and returns the ``"state"`` Box alone. The slots
    ``model.config.flow_image_targets`` (default the object's and the goal's xyz, 4-6 and 36-38)
    hold ``model.read_targets(frame)`` (:meth:`~vlapro_envs.policies.behavior_vla.BehaviorVLA.read_targets`)
    instead of the simulator's values. In the 39-dim Meta-World state, a read slot ``s < 18`` has a
    previous-frame copy ``s + 18``, which holds the previous step's reading (at ``reset`` the
    current one, as Meta-World's own reset does). The other slots are the env's.

    So a policy trained on true states acts on what the frames convey: the readout's error reaches
    it, and nothing else changes. ``slots`` picks a subset of the readout's slots to replace (the
    others keep the simulator's values), to tell which reading hurts. ``info["perceived_state"]``
    holds the slots, this step's readings and true values, and the mean absolute error of the
    readings over the episode so far (state units; metres for positions).
    """

    @property
    def spec(self) -> None:
        """``None``: the model is a live object a spec cannot hold (as for :class:`PhasePriorWrapper`)."""
        return None

    def __init__(self, env: gym.Env, model: BehaviorVLA, slots: Sequence[int] | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, slots=None if slots is None else tuple(slots))
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or not {"state", "pixels"} <= set(space.spaces):
            raise SpaceMismatchError(f"PerceivedStateWrapper needs a Dict observation with 'state' and 'pixels' "
                                     f"(make the env with obs_mode='state+pixels'), got {space}")
        if not getattr(model, "has_frame_readout", False):
            raise WrapperArgumentError(f"PerceivedStateWrapper needs a model with a frame readout (BehaviorVLA trained with "
                                       f"flow_image_pretrain > 0), got {type(model).__name__}")
        state = space["state"]
        want = model.image_shape
        got = tuple(space["pixels"].shape[:2])
        if want is not None and got != tuple(want):
            raise SpaceMismatchError(f"PerceivedStateWrapper: the env renders {got[0]}x{got[1]} frames, the model's readout "
                                     f"reads {want[0]}x{want[1]} (make the env with height={want[0]}, width={want[1]})")
        targets = [int(i) for i in model.config.flow_image_targets]
        if slots is not None and (not len(slots) or not set(slots) <= set(targets) or len(set(slots)) != len(slots)):
            raise WrapperArgumentError(f"PerceivedStateWrapper: slots must be distinct slots the readout reads, {targets}; "
                                       f"got {slots!r}")
        self.slots = targets if slots is None else [int(i) for i in slots]
        self._cols = [targets.index(i) for i in self.slots]  # the readout's outputs for these slots
        if max(self.slots) >= state.shape[0]:
            raise SpaceMismatchError(f"PerceivedStateWrapper: the readout writes state slots {self.slots}, the env's state has "
                                     f"{state.shape[0]}")
        # in the Meta-World state, slot s < 18 has its previous-frame copy at s + 18
        self._now = [k for k, s in enumerate(self.slots) if s < 18] if state.shape[0] == META_WORLD_STATE else []
        self.previous = [self.slots[k] + 18 for k in self._now]
        self.model = model
        self.observation_space = state
        self.last_reading: np.ndarray | None = None
        self._prev: np.ndarray | None = None
        self._true: np.ndarray | None = None
        self._abs_error = np.zeros(len(self.slots))
        self._reads = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        self._prev, self._abs_error, self._reads = None, np.zeros(len(self.slots)), 0
        obs, info = super().reset(seed=seed, options=options)
        return obs, self._info(info)

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, self._info(info)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        return {**info, "perceived_state": {"slots": list(self.slots), "read": self.last_reading.copy(),
                                            "true": self._true.copy(), "mean_abs_error": self._abs_error / self._reads}}

    def observation(self, observation: Any) -> np.ndarray:
        state = np.array(observation["state"], copy=True)
        reading = self.model.read_targets(np.asarray(observation["pixels"])[None])[0][self._cols].astype(state.dtype)
        self._true = state[self.slots].copy()
        self._abs_error += np.abs(reading - self._true)
        self._reads += 1
        state[self.slots] = reading
        if self.previous:
            prev = reading if self._prev is None else self._prev
            state[self.previous] = prev[self._now]
        self._prev, self.last_reading = reading, reading
        return state
