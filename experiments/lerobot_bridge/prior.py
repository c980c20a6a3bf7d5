"""BehaviorVLA's phase prior as an input of a LeRobot policy: ``observation.state`` with the prior appended.

:class:`~vlapro_envs.wrappers.PhasePriorWrapper` serves BehaviorVLA's online prior (sec. 3.2.2 and
3.3.1, eq. 6-10) to any policy *through its observation*: the episode's prototype is retrieved
once at reset, the phase state steps every ``replan`` env steps, and each step carries
``z_phase``, ``prior_mean`` and ``prior_scale`` (the current step's entry of the prior chunk).
A LeRobot policy (ACT, Diffusion) reads a fixed set of features, so here the prior rides in the
one vector they all read, LeRobot's ``observation.state``, as the wrapper's ``flat=True`` does for
SB3's ``MlpPolicy``::

    observation.state = [agent_pos (4) | z_phase (D) | prior_mean (A) | prior_scale (A)]

The same layout on both sides, so a policy trained on an export evaluates under the wrapper:

* ``vlapro demos --format lerobot --phase-prior MODEL`` (:func:`episode_prior`): each recorded
  episode is replayed (``reset(seed)`` and the recorded actions, the state checked against the
  recording at every step) in a state env under ``PhasePriorWrapper``, so the exported prior is the
  wrapper's own, step for step, not a second implementation of its schedule;
* ``Method("lerobot", params=(("phase_prior", MODEL),))``: each engine env is wrapped in
  ``PhasePriorWrapper`` below :class:`~.observations.LeRobotObservation`, which appends the prior
  to ``agent_pos`` (:func:`with_prior`).

What the prior observes: a BehaviorVLA trained on the suite's state demos reads the 39-dim
simulator state (object and goal positions) for its retrieval and phase steps, a privileged channel
for a camera policy; the export's ``meta/vlapro.json`` and the engine's records say so
(:func:`prior_observes`). A model whose prior reads pixels is refused here (the export replays
state envs).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError

from .observations import AGENT_POS_DIM

__all__ = ["PRIOR_PARTS", "PRIOR_CACHE_KEY", "PhasePriorError", "prior_dim", "prior_names", "with_prior",
           "load_prior_model", "prior_meta", "prior_observes", "episode_prior"]

PRIOR_PARTS = ("z_phase", "prior_mean", "prior_scale")
"""The wrapper's entries appended to ``agent_pos``, in this order (``PhasePriorWrapper``'s ``flat`` order)."""
PRIOR_CACHE_KEY = "lerobot-phase-prior"
"""``cache[(PRIOR_CACHE_KEY, model_path)]`` holds ``(model, embed)`` once loaded (the engine's cache)."""


class PhasePriorError(ConfigError):
    """A phase prior that cannot be served to a LeRobot policy (no PBD, a pixel prior, a state width that
    does not match, a replay that left the recording)."""


def prior_dim(model: Any) -> int:
    """Floats the prior adds to ``observation.state``: ``D + 2 A`` (phase state, prior mean and scale)."""
    return int(model.d) + 2 * int(model.action_dim)


def prior_names(model: Any) -> list[str]:
    """The names of ``observation.state``'s entries with the prior: ``x, y, z, gripper, z_phase.0, ...``."""
    d, a = int(model.d), int(model.action_dim)
    return (["x", "y", "z", "gripper"] + [f"z_phase.{i}" for i in range(d)]
            + [f"prior_mean.{i}" for i in range(a)] + [f"prior_scale.{i}" for i in range(a)])


def with_prior(agent_pos: np.ndarray, obs: Mapping[str, Any]) -> np.ndarray:
    """``agent_pos`` with a ``PhasePriorWrapper`` observation's prior entries appended (float64)."""
    return np.concatenate([np.asarray(agent_pos, dtype=np.float64)]
                          + [np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in PRIOR_PARTS])


def load_prior_model(path: str | Path) -> Any:
    """A BehaviorVLA checkpoint folder (:func:`~vlapro_envs.policies.behavior_vla.save_behavior_vla`) whose
    prior a LeRobot policy can read: it has the PBD and its prior reads the state, not frames."""
    from vlapro_envs.policies.behavior_vla import load_behavior_vla

    path = Path(path)
    if not (path / "behavior_vla.json").is_file():
        raise PhasePriorError("phase_prior", str(path), "must be a BehaviorVLA checkpoint folder (behavior_vla.json + "
                              "model.safetensors, written by save_behavior_vla)")
    return check_prior_model(load_behavior_vla(path), str(path))


def check_prior_model(model: Any, name: str = "model") -> Any:
    """``model`` if its prior can be served here (a PBD; a state prior), else :class:`PhasePriorError`."""
    if not getattr(model.config, "use_pbd", False) or getattr(model, "pbd", None) is None:
        raise PhasePriorError("phase_prior", name, f"has no PBD (ablation {model.config.name!r}): no action prior to serve; "
                              "train one with BehaviorVLAConfig(use_pbd=True)")
    if model.prior_reads_pixels:
        raise PhasePriorError("phase_prior", name, "reads pixels for its prior (a pixel VBE or context_obs='frame'); "
                              "the LeRobot bridge serves state priors (the export replays state envs)")
    return model


def prior_observes(model: Any) -> str:
    """One line on what the prior reads (every prior served here reads the env's state)."""
    return (f"BehaviorVLA phase prior (PBD, D={int(model.d)}) from the env's {int(model.obs_dim)}-dim state: "
            "privileged for a camera policy when that state is the simulator's (object and goal positions)")


def prior_meta(model: Any, path: str | Path | None) -> dict[str, Any]:
    """What an export records of its prior: the folder's name and weights digest, the layout, what it observes."""
    digest = None
    if path is not None and (Path(path) / "model.safetensors").is_file():
        digest = hashlib.sha256((Path(path) / "model.safetensors").read_bytes()).hexdigest()
    return {"model": None if path is None else Path(path).name, "sha256": digest, "dim": prior_dim(model),
            "parts": {"agent_pos": AGENT_POS_DIM, "z_phase": int(model.d), "prior_mean": int(model.action_dim),
                      "prior_scale": int(model.action_dim)},
            "replan": int(model.replan), "observes": prior_observes(model)}


def episode_prior(model: Any, episode: Any, embed: Callable[[Sequence[str]], Any] | None = None,
                  env_kwargs: Mapping[str, Any] | None = None) -> np.ndarray:
    """The prior entries ``(T, D + 2A)`` that ``PhasePriorWrapper`` gives at observations ``0 .. T-1`` of a
    recorded episode (:class:`~vlapro_envs.experiments.demo_load.DemoEpisode`): the episode replayed in a
    state env under the wrapper, ``reset(seed)`` then the recorded actions. The replayed state must equal the
    recording at every step (else :class:`PhasePriorError`: the demos were recorded by another version)."""
    import gymnasium as gym

    from vlapro_envs.catalog import get_task
    from vlapro_envs.wrappers import PhasePriorWrapper

    from ..demo_record import MAX_EPISODE_STEPS

    check_prior_model(model)
    recorded = episode.observations["state"] if isinstance(episode.observations, Mapping) else episode.observations
    recorded = np.asarray(recorded)
    kw = {"max_episode_steps": MAX_EPISODE_STEPS, **dict(env_kwargs or {})}
    env = PhasePriorWrapper(gym.make(get_task(episode.task).env_id, **kw), model, embed)
    try:
        obs, info = env.reset(seed=int(episode.seed))
        if info.get("instruction") != episode.instruction:
            raise PhasePriorError("episode", f"{episode.task!r} seed {episode.seed}",
                                  f"replays with instruction {info.get('instruction')!r}, recorded with "
                                  f"{episode.instruction!r}; record the demos again with this version of the suite")
        rows = []
        for t in range(len(episode.actions) + 1):
            if not np.array_equal(np.asarray(obs["observation"]), recorded[t]):
                diff = float(np.abs(np.asarray(obs["observation"]) - recorded[t]).max())
                raise PhasePriorError("episode", f"{episode.task!r} seed {episode.seed}",
                                      f"leaves the recording at step {t} (max |diff| {diff:.3g}); record the demos "
                                      "again with this version of the suite")
            if t == len(episode.actions):
                break
            rows.append(np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in PRIOR_PARTS]))
            obs, *_ = env.step(np.asarray(episode.actions[t]))
    finally:
        env.close()
    return np.stack(rows) if rows else np.zeros((0, prior_dim(model)), dtype=np.float32)
