"""A suite env in LeRobot's conventions: observation keys, task description, success, features.

LeRobot's evaluation (``lerobot-eval``) and its datasets read an env through a few names, the
ones its own Meta-World env (``lerobot.envs.metaworld``) uses:

* the observation is a dict: ``pixels`` (an ``(H, W, 3)`` uint8 frame, which LeRobot feeds to a
  policy as ``observation.image``; with several cameras a dict ``{camera: frame}``, fed as
  ``observation.images.<camera>``), ``agent_pos`` (the hand's xyz and the gripper opening,
  ``obs[:4]`` of Meta-World's state: ``observation.state``) and, with
  ``obs_type="environment_state_agent_pos"``, ``environment_state`` (the 39-dim state,
  ``observation.environment_state``) instead of frames;
* ``task_description`` (the episode's instruction: LeRobot gives it to language-conditioned
  policies such as SmolVLA and pi0) and ``task`` (the task's name) are attributes, read with
  ``env.call``;
* ``info["is_success"]`` at every step: the current step's ``success``, as LeRobot's Meta-World env
  sets it, whatever the env's ``success_mode`` (``lerobot-eval`` itself counts an episode in which
  any step succeeded); with ``terminate_on_success`` the episode ends at the first success, and
  Gymnasium's vector env puts that step's info under ``final_info``, where ``lerobot-eval`` reads
  success from.

:class:`LeRobotObservation` makes that view of any suite env (task, family split, visual
randomisation) and keeps the suite's own info (``stage``, ``procedural_state``...).
:func:`observation_features` gives the same observation as LeRobot's feature spec
(``features`` / ``features_map`` of an ``EnvConfig``), as plain data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vlapro_envs.errors import ConfigError, check_choice

__all__ = ["OBS_TYPES", "AGENT_POS_DIM", "LeRobotObservation", "observation_features", "agent_pos",
           "PolicyObservation", "policy_observation", "PolicyFeaturesError"]

OBS_TYPES = ("pixels", "pixels_agent_pos", "environment_state_agent_pos")
"""LeRobot's ``obs_type`` values this bridge serves (the first two are its Meta-World env's)."""
AGENT_POS_DIM = 4
"""``agent_pos``: hand x, y, z and gripper opening (LeRobot's Meta-World ``OBS_DIM``)."""
_STATE_DIM = 39


def agent_pos(state: np.ndarray) -> np.ndarray:
    """``agent_pos`` of a Meta-World state (or a batch of them): its first 4 values, as float64."""
    return np.asarray(state, dtype=np.float64)[..., :AGENT_POS_DIM].copy()


def _pixels_key(cameras: tuple[str, ...]) -> list[str]:
    return ["pixels"] if len(cameras) == 1 else [f"pixels/{c}" for c in cameras]


def observation_features(obs_type: str, cameras: tuple[str, ...] | list[str], height: int, width: int,
                         action_dim: int = 4, prior_dim: int = 0) -> tuple[dict[str, tuple[str, tuple[int, ...]]], dict[str, str]]:
    """LeRobot's ``(features, features_map)`` of this observation, as plain data.

    ``features``: env key -> ``(feature type name, shape)`` with LeRobot's ``FeatureType`` names
    (``ACTION``, ``STATE``, ``VISUAL``, ``ENV``; frames channel-last, as the env returns them);
    ``features_map``: env key -> policy key (``observation.image``, ``observation.images.<cam>``,
    ``observation.state``, ``observation.environment_state``, ``action``). ``prior_dim``: floats of a phase
    prior appended to ``agent_pos`` (:mod:`.prior`; 0: none).

    Example:
        >>> f, m = observation_features("pixels_agent_pos", ("corner2",), 96, 96)
        >>> f["pixels"], m["pixels"], m["agent_pos"]
        (('VISUAL', (96, 96, 3)), 'observation.image', 'observation.state')
    """
    check_choice("obs_type", obs_type, OBS_TYPES)
    cameras = tuple(cameras)
    if not cameras and obs_type != "environment_state_agent_pos":
        raise ConfigError("cameras", cameras, "must name at least one camera for a pixel obs_type")
    features: dict[str, tuple[str, tuple[int, ...]]] = {"action": ("ACTION", (action_dim,))}
    fmap: dict[str, str] = {"action": "action"}
    if obs_type != "environment_state_agent_pos":
        for key in _pixels_key(cameras):
            features[key] = ("VISUAL", (height, width, 3))
            fmap[key] = "observation.image" if key == "pixels" else f"observation.images.{key.split('/', 1)[1]}"
    else:
        features["environment_state"] = ("ENV", (_STATE_DIM,))
        fmap["environment_state"] = "observation.environment_state"
    if prior_dim and obs_type == "pixels":
        raise ConfigError("obs_type", obs_type, "has no agent_pos to carry a phase prior; use pixels_agent_pos")
    if obs_type != "pixels":
        features["agent_pos"] = ("STATE", (AGENT_POS_DIM + int(prior_dim),))
        fmap["agent_pos"] = "observation.state"
    return features, fmap


class PolicyFeaturesError(ConfigError):
    """A policy whose input features no observation type of the engine gives (the message says which would)."""


@dataclass(frozen=True)
class PolicyObservation:
    """What a trained policy reads, as this bridge's observation: ``obs_type``, cameras and frame size.

    ``cameras`` is ``()`` for one ``observation.image`` (the env's own camera) and the camera
    names of ``observation.images.<camera>`` otherwise; ``height``/``width`` are ``None`` without frames.
    """

    obs_type: str
    cameras: tuple[str, ...] = ()
    height: int | None = None
    width: int | None = None


def _shape(feature: Any) -> tuple[int, ...]:
    shape = feature.get("shape") if isinstance(feature, Mapping) else getattr(feature, "shape", feature)
    return tuple(int(n) for n in shape)


def policy_observation(input_features: Mapping[str, Any]) -> PolicyObservation:
    """The observation type that feeds a policy with these ``input_features`` (its config's, LeRobot keys).

    ``observation.image`` / ``observation.images.<cam>`` (``(3, H, W)``) and ``observation.state``
    give ``pixels_agent_pos``; frames alone ``pixels``; ``observation.environment_state`` (with or
    without ``observation.state``) ``environment_state_agent_pos``. Frames together with
    ``observation.environment_state`` are refused (:class:`PolicyFeaturesError`): such a policy
    needs the simulator's full state at inference, which a camera-based policy has no business
    reading; train it on an export with ``--state agent_pos`` (LeRobot's Meta-World convention).

    Example:
        >>> policy_observation({"observation.image": (3, 64, 64), "observation.state": (4,)})
        PolicyObservation(obs_type='pixels_agent_pos', cameras=(), height=64, width=64)
    """
    keys = [k for k in input_features if k.startswith("observation.")]
    single = "observation.image" in input_features
    multi = [k for k in keys if k.startswith("observation.images.")]
    known = {"observation.image", "observation.state", "observation.environment_state", *multi}
    unknown = sorted(set(keys) - known)
    if unknown:
        raise PolicyFeaturesError("policy input_features", sorted(input_features),
                                  f"hold {unknown}, which no obs_type gives (it gives observation.image(s), "
                                  "observation.state, observation.environment_state)")
    if single and multi:
        raise PolicyFeaturesError("policy input_features", sorted(input_features),
                                  "hold both observation.image and observation.images.<camera>; name one camera scheme")
    has_env = "observation.environment_state" in input_features
    frames = ["observation.image"] if single else multi
    if frames and has_env:
        raise PolicyFeaturesError(
            "policy input_features", sorted(input_features),
            "read frames and observation.environment_state (the full simulator state); no obs_type gives both, "
            "since nothing privileged is read at inference: export the dataset with --state agent_pos "
            "(frames + agent_pos, LeRobot's Meta-World setup) and train again, or drop the frames (--state full, no --pixels)")
    if has_env:
        return PolicyObservation("environment_state_agent_pos")
    if not frames:
        raise PolicyFeaturesError("policy input_features", sorted(input_features),
                                  "must read frames (observation.image) or observation.environment_state")
    sizes = {_shape(input_features[k]) for k in frames}
    if len(sizes) != 1 or len(next(iter(sizes))) != 3 or next(iter(sizes))[0] != 3:
        raise PolicyFeaturesError("policy image features", sorted(map(str, sizes)), "must be one (3, H, W) shape for every camera")
    _, h, w = sizes.pop()
    cams = tuple(k[len("observation.images."):] for k in multi)
    return PolicyObservation("pixels_agent_pos" if "observation.state" in input_features else "pixels", cams, h, w)


class LeRobotObservation(gym.Wrapper):
    """A suite env seen as LeRobot sees its own Meta-World env (see the module docstring).

    Args:
        env: a suite env made with ``obs_mode="state+pixels"`` (pixel obs types) or ``"state"``
            (``environment_state_agent_pos``); a family env works too (``task`` follows the
            drawn task). Under a :class:`~vlapro_envs.wrappers.PhasePriorWrapper` (not ``flat``), the
            prior's entries are appended to ``agent_pos`` (:func:`.prior.with_prior`; not with ``pixels``).
        obs_type: one of :data:`OBS_TYPES`.
        cameras: the cameras of the frames; the first must be the env's own ``camera_name``,
            the others are rendered here from the same simulation state.

    Example:
        >>> import gymnasium as gym, vlapro_envs
        >>> env = LeRobotObservation(gym.make("VLAPro/reach-v0", obs_mode="state+pixels", width=32, height=32))
        >>> obs, info = env.reset(seed=0, options={"lerobot_new_rollout": True})
        >>> sorted(obs), obs["pixels"].shape, obs["agent_pos"].shape, info["is_success"]
        (['agent_pos', 'pixels'], (32, 32, 3), (4,), False)
        >>> env.get_wrapper_attr("task"), env.get_wrapper_attr("task_description") == info["instruction"]
        ('reach', True)
        >>> env.close()
    """

    def __init__(self, env: gym.Env, obs_type: str = "pixels_agent_pos", cameras: tuple[str, ...] | None = None) -> None:
        super().__init__(env)
        self.obs_type = check_choice("obs_type", obs_type, OBS_TYPES)
        from .prior import PRIOR_PARTS, with_prior

        self._with_prior = with_prior  # bound once: the prior's entries are appended at every step
        inner = env.observation_space
        self.prior_dim = 0
        if isinstance(inner, spaces.Dict) and all(k in inner.spaces for k in PRIOR_PARTS):  # a PhasePriorWrapper below
            self.prior_dim = sum(int(np.prod(inner.spaces[k].shape)) for k in PRIOR_PARTS)
            if obs_type == "pixels":
                raise ConfigError("obs_type", obs_type, "has no agent_pos to carry the phase prior of the env below; "
                                  "use pixels_agent_pos")
        wants_pixels = obs_type != "environment_state_agent_pos"
        if wants_pixels and not (isinstance(inner, spaces.Dict) and "pixels" in inner.spaces):
            raise ConfigError("env", env, f"must be made with obs_mode='state+pixels' for obs_type={obs_type!r}")
        state_box = inner.spaces.get("observation") if self.prior_dim and not wants_pixels else inner
        if not wants_pixels and not isinstance(state_box, spaces.Box):
            raise ConfigError("env", env, "must be made with obs_mode='state' for obs_type='environment_state_agent_pos'")
        base = env.unwrapped
        own = getattr(base, "_ctor", {}).get("camera_name") or getattr(base, "_kwargs", {}).get("camera_name", "corner2")
        self.cameras = tuple(cameras) if cameras else ((own,) if wants_pixels else ())
        if wants_pixels and self.cameras[0] != own:
            raise ConfigError("cameras", self.cameras, f"must start with the env's own camera_name {own!r}")
        self._extra: dict[str, Any] = {}  # camera -> FastRenderer, made at the first frame
        space: dict[str, spaces.Space] = {}
        if wants_pixels:
            frame = inner.spaces["pixels"]
            keys = _pixels_key(self.cameras)
            if keys == ["pixels"]:
                space["pixels"] = frame
            else:
                space["pixels"] = spaces.Dict({c: frame for c in self.cameras})
            self._size = frame.shape[:2]
        else:
            space["environment_state"] = spaces.Box(-np.inf, np.inf, (_STATE_DIM,), np.float64)
        if obs_type != "pixels":
            space["agent_pos"] = spaces.Box(-np.inf if self.prior_dim else -1000.0, np.inf if self.prior_dim else 1000.0,
                                            (AGENT_POS_DIM + self.prior_dim,), np.float64)
        self.observation_space = spaces.Dict(space)
        self._task = ""
        self._instruction = ""

    # -- what lerobot-eval reads with env.call ----------------------------------------------
    @property
    def task(self) -> str:
        """The current episode's task name."""
        return self._task

    @property
    def task_description(self) -> str:
        """The current episode's instruction (LeRobot's language input)."""
        return self._instruction

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)  # the suite's rule takes lerobot_new_rollout
        return self._observation(obs), self._info(info)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float64).reshape(-1))
        return self._observation(obs), reward, terminated, truncated, self._info(info)

    def close(self) -> None:
        for r in self._extra.values():
            r.close()
        self._extra.clear()
        super().close()

    # -- helpers ----------------------------------------------------------------------------
    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        self._task = str(info.get("task", self._task))
        self._instruction = str(info.get("instruction", self._instruction))
        info["is_success"] = bool(info.get("success", False))
        return info

    def _frame(self, camera: str) -> np.ndarray:
        from vlapro_envs.rendering import FastRenderer

        mw = self._metaworld()
        key = (camera, id(mw.model))  # a family env switches models with its task
        if key not in self._extra:
            self._extra[key] = FastRenderer(mw.model, width=self._size[1], height=self._size[0], camera_name=camera)
        return self._extra[key].render(mw.data)

    def _metaworld(self) -> Any:
        base = self.env.unwrapped
        cur = getattr(base, "_current", base)  # a family env's current task env
        return cur.unwrapped_metaworld

    def _observation(self, obs: Any) -> dict[str, Any]:
        if self.obs_type == "environment_state_agent_pos":
            state = np.asarray(obs["observation"] if self.prior_dim else obs, dtype=np.float64)
            return {"environment_state": state.copy(), "agent_pos": self._agent_pos(state, obs)}
        state, frame = obs["state"], obs["pixels"]
        if len(self.cameras) == 1:
            out: dict[str, Any] = {"pixels": frame}
        else:
            out = {"pixels": {self.cameras[0]: frame, **{c: self._frame(c) for c in self.cameras[1:]}}}
        if self.obs_type == "pixels_agent_pos":
            out["agent_pos"] = self._agent_pos(state, obs)
        return out

    def _agent_pos(self, state: np.ndarray, obs: Any) -> np.ndarray:
        if not self.prior_dim:
            return agent_pos(state)
        return self._with_prior(agent_pos(state), obs)
