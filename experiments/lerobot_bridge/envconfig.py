"""The ``vlapro`` env type of ``lerobot-eval`` and ``lerobot-train``: defined only when LeRobot imports.

Registered the way LeRobot registers its own env types, an ``EnvConfig`` subclass under
``@EnvConfig.register_subclass("vlapro")``. LeRobot finds it through its plugin flag::

    lerobot-eval --env.discover_packages_path=vlapro_envs.experiments.lerobot_bridge \\
        --env.type=vlapro --env.task=press/unseen --policy.path=... --eval.n_episodes=10

``--env.task`` names tasks, families, family splits, tracks and task sets, comma-separated
(:mod:`.names`); each part is a LeRobot task group, each task a task id of it, so
``eval_info.json`` has per-task (``per_task``: ``task_group``, ``task_id`` = the task's name),
per-family (``per_group``) and overall success. Without LeRobot this module defines nothing
(``VLAProEnvConfig is None``), so the package imports everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .observations import OBS_TYPES, LeRobotObservation, observation_features
from .names import resolve_task_groups

__all__ = ["VLAProEnvConfig", "make_lerobot_env", "gym_kwargs_of"]

try:
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.envs.configs import EnvConfig
except ImportError:  # LeRobot is not installed: the bridge's plain parts still work
    EnvConfig = None


def gym_kwargs_of(obs_type: str, camera_name: str, height: int, width: int, episode_length: int,
                  visual: str | None) -> dict[str, Any]:
    """``gym.make`` keyword arguments of a suite env for this LeRobot observation type."""
    kw: dict[str, Any] = {
        "obs_mode": "state" if obs_type == "environment_state_agent_pos" else "state+pixels",
        "camera_name": camera_name, "width": width, "height": height,
        "render_mode": "rgb_array",  # lerobot-eval's videos call render() (a frame of the same camera)
        "terminate_on_success": True,  # LeRobot's Meta-World convention: the episode ends at success
        "max_episode_steps": episode_length,
    }
    if visual:
        kw["visual"] = visual
    return kw


def make_lerobot_env(task: str, obs_type: str, cameras: tuple[str, ...], gym_kwargs: dict[str, Any]) -> Any:
    """One suite task env in LeRobot's conventions (what each sub-env of the vector env is)."""
    import gymnasium as gym

    from vlapro_envs import get_task

    env = gym.make(get_task(task).env_id, disable_env_checker=True, **gym_kwargs)
    return LeRobotObservation(env, obs_type, cameras or None)


def _make_fn(task: str, obs_type: str, cameras: tuple[str, ...], kw: dict[str, Any]) -> Any:
    def make() -> Any:
        import vlapro_envs  # noqa: F401  (a forkserver worker registers the ids)

        return make_lerobot_env(task, obs_type, cameras, kw)

    return make


if EnvConfig is not None:

    @EnvConfig.register_subclass("vlapro")
    @dataclass
    class VLAProEnvConfig(EnvConfig):
        """``--env.type=vlapro``: VLAPro tasks, families and tracks for LeRobot's tools.

        Fields (each a ``--env.<field>`` flag): ``task`` (see :mod:`.names`), ``obs_type`` (one
        of :data:`.observations.OBS_TYPES`), ``cameras`` (comma-separated; the first renders with
        the env), ``observation_height`` / ``observation_width``, ``episode_length`` (500, as
        Meta-World), ``visual`` (the suite's visual randomisation level, or none).
        """

        task: str | None = "pick-place"
        fps: int = 80
        episode_length: int = 500
        obs_type: str = "pixels_agent_pos"
        cameras: str = "corner2"
        observation_height: int = 480
        observation_width: int = 480
        visual: str | None = None
        features: dict[str, PolicyFeature] = field(default_factory=dict)
        features_map: dict[str, str] = field(default_factory=dict)

        def __post_init__(self) -> None:
            from vlapro_envs.env import check_env_kwargs
            from vlapro_envs.errors import ConfigError, check_choice, check_int

            check_choice("--env.obs_type", self.obs_type, OBS_TYPES)
            check_int("--env.episode_length", self.episode_length, low=1)
            for cam in self.camera_list:
                check_env_kwargs(camera_name=cam, width=self.observation_width, height=self.observation_height)
            if self.obs_type != "environment_state_agent_pos" and not self.camera_list:
                raise ConfigError("--env.cameras", self.cameras, "must name at least one camera")
            resolve_task_groups(self.task)  # a clear error at parse time, not at the first reset
            feats, fmap = observation_features(self.obs_type, self.camera_list, self.observation_height,
                                               self.observation_width)
            self.features = {k: PolicyFeature(type=FeatureType[t], shape=s) for k, (t, s) in feats.items()}
            self.features_map = fmap

        @property
        def camera_list(self) -> tuple[str, ...]:
            return tuple(c.strip() for c in (self.cameras or "").split(",") if c.strip())

        @property
        def gym_kwargs(self) -> dict:
            cam = self.camera_list[0] if self.camera_list else "corner2"
            return gym_kwargs_of(self.obs_type, cam, self.observation_height, self.observation_width,
                                 self.episode_length, self.visual)

        def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[Any, Any]]:
            """``{group: {task name: vector env of n_envs}}``, as LeRobot's multi-task benchmarks return."""
            import gymnasium as gym
            from lerobot.envs.utils import _LazyAsyncVectorEnv, freeze_after_episode_end

            cams = self.camera_list if self.obs_type != "environment_state_agent_pos" else ()
            out: dict[str, dict[Any, Any]] = {}
            for group, tasks in resolve_task_groups(self.task).items():
                out[group] = {}
                for name in tasks:
                    fns = [_make_fn(name, self.obs_type, cams, self.gym_kwargs) for _ in range(n_envs)]
                    if use_async_envs and n_envs > 1:
                        out[group][name] = _LazyAsyncVectorEnv(fns)
                    else:
                        out[group][name] = gym.vector.SyncVectorEnv([freeze_after_episode_end(f) for f in fns])
            return out

else:
    VLAProEnvConfig = None
