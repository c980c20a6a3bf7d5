"""A state observation whose object and goal positions are read from the frame: a state policy on perception."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .errors import SpaceMismatchError, WrapperArgumentError

if TYPE_CHECKING:  # torch and the policies load only when a wrapper is built
    from vlapro_envs.policies.behavior_vla import BehaviorVLA
    from vlapro_envs.policies.perception import Perception

__all__ = ["PerceivedStateWrapper", "BACKBONE_SLOTS", "PRIVILEGED_SLOTS", "PRIVILEGED"]

META_WORLD_STATE = 39
"""Size of the Meta-World state: slots 0-17 now, 18-35 the same at the previous frame, 36-38 the goal."""
BACKBONE_SLOTS = {"obj": (4, 5, 6), "goal": (36, 37, 38), "hand": (0, 1, 2), "grip": (3,)}
"""The Meta-World state slots each of the perception backbone's targets fills."""
PRIVILEGED_SLOTS = (*range(7, 18), *range(25, 36))
"""Meta-World state slots that neither a backbone reads nor proprioception holds: the object's quaternion and
the second object (pose), now (7-17) and at the previous frame (25-35)."""
PRIVILEGED = ("keep", "zero")
"""What :class:`PerceivedStateWrapper` does with :data:`PRIVILEGED_SLOTS`: keep the simulator's values (a policy
trained on true states needs them; the row is then privileged in those slots), or zero them (a policy that
observes perception, proprioception and the instruction only: trained on demos perceived the same way)."""
READ_BY_DEFAULT = ("obj", "goal")
"""What a backbone replaces by default: the object and the goal (hand and gripper are proprioception)."""


class _BackboneReader:
    """Reads the backbone's targets from the env's own RGB-D sensor (``render_rgbd``) at the backbone's camera."""

    def __init__(self, env: gym.Env, model: Perception) -> None:
        geometry = model.config.geometry
        base = env.unwrapped
        if not hasattr(base, "render_rgbd"):
            raise WrapperArgumentError(f"PerceivedStateWrapper with a perception backbone needs a suite env with "
                                       f"render_rgbd() (a VLAPro/... env), got {type(base).__name__}")
        cam = getattr(base, "_camera_name", None)
        if cam is not None and model.info.get("camera_name", cam) != cam:
            raise SpaceMismatchError(f"PerceivedStateWrapper: the env renders from camera {cam!r}, the backbone was trained "
                                     f"on {model.info['camera_name']!r} (make the env with camera_name=...)")
        self.model, self.geometry, self.base = model, geometry, base
        have = [t for t in model.config.targets if t in BACKBONE_SLOTS]
        self.targets = [t for t in READ_BY_DEFAULT if t in have]
        self.available = [s for t in have for s in BACKBONE_SLOTS[t]]
        self.default = [s for t in self.targets for s in BACKBONE_SLOTS[t]]

    def __call__(self, observation: Any) -> np.ndarray:
        from vlapro_envs.policies.frame_shards import depth_to_mm
        from vlapro_envs.rendering import crop_frame

        rgb, depth = self.base.render_rgbd(self.geometry.size, self.geometry.size)
        crop = self.geometry.crop
        pred = self.model.predict(crop_frame(rgb, crop)[None], crop_frame(depth_to_mm(depth), crop)[None])
        out = np.zeros(max(self.available) + 1)
        for t, slots in BACKBONE_SLOTS.items():
            if t in pred:
                out[list(slots)] = pred[t][0]
        return out


class _FlowReader:
    """Reads a :class:`BehaviorVLA` frame readout's slots from the observation's ``"pixels"``."""

    def __init__(self, env: gym.Env, model: BehaviorVLA) -> None:
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or "pixels" not in space.spaces:
            raise SpaceMismatchError(f"PerceivedStateWrapper with a BehaviorVLA readout needs a Dict observation with "
                                     f"'state' and 'pixels' (make the env with obs_mode='state+pixels'), got {space}")
        if not getattr(model, "has_frame_readout", False):
            raise WrapperArgumentError(f"PerceivedStateWrapper needs a perception backbone or a model with a frame readout "
                                       f"(BehaviorVLA trained with flow_image_pretrain > 0), got {type(model).__name__}")
        want = model.image_shape
        got = tuple(space["pixels"].shape[:2])
        if want is not None and got != tuple(want):
            raise SpaceMismatchError(f"PerceivedStateWrapper: the env renders {got[0]}x{got[1]} frames, the model's readout "
                                     f"reads {want[0]}x{want[1]} (make the env with height={want[0]}, width={want[1]})")
        self.model = model
        self.available = [int(i) for i in model.config.flow_image_targets]
        self.default = list(self.available)

    def __call__(self, observation: Any) -> np.ndarray:
        reading = self.model.read_targets(np.asarray(observation["pixels"])[None])[0]
        out = np.zeros(max(self.available) + 1)
        out[self.available] = reading
        return out


class PerceivedStateWrapper(gym.ObservationWrapper[np.ndarray, Any, Any], gym.utils.RecordConstructorArgs):
    """The env's state with the slots a perception model reads replaced by its readings.

    ``model`` is the perception backbone (:class:`~vlapro_envs.policies.perception.Perception`;
    ``None``: the one shipped in the package, :func:`~vlapro_envs.policies.perception.default_perception`),
    which reads the object's and the goal's xyz (slots 4-6 and 36-38) from the env's RGB-D sensor
    (:meth:`~vlapro_envs.env.VLAProEnv.render_rgbd`, the observation's camera with the episode's
    visual randomisation, at the backbone's resolution and crop); the env may have any ``obs_mode``
    whose observation holds the state (``"state"``, or a Dict with ``"state"``). Or ``model`` is a
    :class:`~vlapro_envs.policies.behavior_vla.BehaviorVLA` with a frame readout, which reads its
    ``flow_image_targets`` from ``obs["pixels"]`` (``obs_mode="state+pixels"`` at its frame size).
    The wrapper returns the ``"state"`` Box alone.

    In the 39-dim Meta-World state, a read slot ``s < 18`` has a previous-frame copy ``s + 18``,
    which holds the previous step's reading (at ``reset`` the current one, as Meta-World's own
    reset does). The other slots are the env's: with the backbone, the hand and gripper
    (proprioception) and the object's quaternion and the second object (slots 7-17), which stay
    the simulator's. So a policy trained on true states acts on what the frames convey: the
    readout's error reaches it, and nothing else changes. ``slots`` picks a subset of the readable
    slots to replace (the others keep the simulator's values), to tell which reading hurts.
    ``privileged`` (:data:`PRIVILEGED`): ``"keep"`` (default) leaves the simulator's values in
    :data:`PRIVILEGED_SLOTS`; ``"zero"`` sets them to 0, so the observation holds the backbone's
    readings, proprioception and nothing else the simulator knows: the pixel rows, whose policies
    are trained on demos perceived the same way
    (:func:`vlapro_envs.experiments.demo_perceive.perceive_demos`).
    ``info["perceived_state"]`` holds the slots, this step's readings and true values, and the
    mean absolute error of the readings over the episode so far (state units; metres for positions).
    """

    @property
    def spec(self) -> None:
        """``None``: the model is a live object a spec cannot hold (as for :class:`PhasePriorWrapper`)."""
        return None

    def __init__(self, env: gym.Env, model: Perception | BehaviorVLA | None = None, slots: Sequence[int] | None = None,
                 privileged: str = "keep") -> None:
        gym.utils.RecordConstructorArgs.__init__(self, slots=None if slots is None else tuple(slots), privileged=privileged)
        super().__init__(env)
        if privileged not in PRIVILEGED:
            raise WrapperArgumentError(f"PerceivedStateWrapper: privileged must be one of {list(PRIVILEGED)}, got {privileged!r}")
        space = env.observation_space
        state = space["state"] if isinstance(space, spaces.Dict) and "state" in space.spaces else space
        if not isinstance(state, spaces.Box) or len(state.shape) != 1:
            raise SpaceMismatchError(f"PerceivedStateWrapper needs an observation that holds the state: a 1-d Box, or a "
                                     f"Dict with 'state' (obs_mode='state' or 'state+pixels'), got {space}")
        if model is None:
            from vlapro_envs.policies.perception import default_perception

            model = default_perception()
        from vlapro_envs.policies.perception import Perception

        self._reader = _BackboneReader(env, model) if isinstance(model, Perception) else _FlowReader(env, model)
        targets = self._reader.available
        if slots is not None and (not len(slots) or not set(slots) <= set(targets) or len(set(slots)) != len(slots)):
            raise WrapperArgumentError(f"PerceivedStateWrapper: slots must be distinct slots the readout reads, {targets}; "
                                       f"got {slots!r}")
        self.slots = list(self._reader.default) if slots is None else [int(i) for i in slots]
        if max(self.slots) >= state.shape[0]:
            raise SpaceMismatchError(f"PerceivedStateWrapper: the readout writes state slots {self.slots}, the env's state has "
                                     f"{state.shape[0]}")
        # in the Meta-World state, slot s < 18 has its previous-frame copy at s + 18
        self._now = [k for k, s in enumerate(self.slots) if s < 18] if state.shape[0] == META_WORLD_STATE else []
        self.previous = [self.slots[k] + 18 for k in self._now]
        if privileged == "zero" and state.shape[0] != META_WORLD_STATE:
            raise SpaceMismatchError(f"PerceivedStateWrapper: privileged='zero' knows the {META_WORLD_STATE}-dim Meta-World "
                                     f"state's slots, the env's state has {state.shape[0]}")
        self.privileged = privileged
        self._hidden = list(PRIVILEGED_SLOTS) if privileged == "zero" else []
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
        return {**info, "perceived_state": {"slots": list(self.slots), "privileged": self.privileged,
                                            "read": self.last_reading.copy(),
                                            "true": self._true.copy(), "mean_abs_error": self._abs_error / self._reads}}

    def observation(self, observation: Any) -> np.ndarray:
        state = np.array(observation["state"] if isinstance(observation, dict) else observation, copy=True)
        reading = self._reader(observation)[self.slots].astype(state.dtype)
        self._true = state[self.slots].copy()
        self._abs_error += np.abs(reading - self._true)
        self._reads += 1
        state[self.slots] = reading
        if self.previous:
            prev = reading if self._prev is None else self._prev
            state[self.previous] = prev[self._now]
        self._prev, self.last_reading = reading, reading
        if self._hidden:
            state[self._hidden] = 0
        return state
