"""A LeRobot ``PreTrainedPolicy`` (ACT, Diffusion, SmolVLA...) as a method of the rollout engine.

``Method("lerobot", params=...)`` on a :class:`~vlapro_envs.experiments.engine.Job` whose ``run``
is a folder saved by LeRobot (``policy.save_pretrained`` / ``lerobot-train``'s
``checkpoints/<step>/pretrained_model``) runs that policy on the job's episodes:

* **batched**: one ``select_action`` per step for every episode of the job, in LeRobot's
  observation conventions (:func:`policy_batch`, the same tensors ``lerobot-eval`` makes), with
  its saved pre- and post-processors (normalisation, tokenisation) when the folder has them;
  rows of finished episodes are passed too and ignored, so a policy's action queue (ACT's
  ``n_action_steps``, Diffusion's) keeps one row per episode;
* **reset per episode**: ``policy.reset()`` at every job start, which empties the queue
  (``lerobot-eval`` does the same at each rollout);
* **under procedural memory** (``params`` ``memory=True``): each env is wrapped in
  :class:`~vlapro_envs.wrappers.ProceduralMemoryWrapper` (the bank ``<run>/bank``, oracle
  states, ``chunk_len`` = the policy's ``n_action_steps``), and each chunk's forward runs under
  the episode's own fused LoRA (``FusedLoRAHandle.activate_batch`` on the policy's ``nn.Linear``
  layers, peft adapters of :func:`vlapro_envs.memory.make_lora`).

Params (JSON scalars): ``obs_type`` (default ``pixels_agent_pos``), ``size`` (frame side, 96),
``camera`` (``corner2``), ``memory`` (False), ``k`` (2), ``device`` (``cpu``).
The PhasePriorWrapper (BehaviorVLA) needs BehaviorVLA's own decoder and is not applied to a
LeRobot policy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError

from .observations import OBS_TYPES, LeRobotObservation

__all__ = ["LeRobotController", "policy_batch", "load_pretrained", "build_lerobot_method", "POLICY_CACHE_KEY"]

POLICY_CACHE_KEY = "lerobot-policy"
"""``cache[(POLICY_CACHE_KEY, run)]`` holds ``(policy, preprocessor, postprocessor)`` once loaded."""


def policy_batch(obs: Mapping[str, Any], instructions: Sequence[str], device: Any = "cpu") -> dict[str, Any]:
    """A stacked LeRobot-convention observation as the tensors a LeRobot policy reads.

    ``pixels`` ``(B, H, W, 3)`` uint8 -> ``observation.image`` ``(B, 3, H, W)`` float32 in [0, 1];
    ``agent_pos`` -> ``observation.state``; ``environment_state`` ->
    ``observation.environment_state`` (float32); ``task`` = the instructions (what
    ``lerobot.envs.utils.preprocess_observation`` and ``lerobot-eval`` give a policy).
    """
    import torch

    out: dict[str, Any] = {}
    if "pixels" in obs:
        px = obs["pixels"]
        frames = {"observation.image": px} if not isinstance(px, Mapping) else {f"observation.images.{k}": v for k, v in px.items()}
        for key, img in frames.items():
            t = torch.from_numpy(np.ascontiguousarray(img))
            out[key] = t.permute(0, 3, 1, 2).contiguous().to(device=device, dtype=torch.float32) / 255.0
    if "agent_pos" in obs:
        out["observation.state"] = torch.as_tensor(np.asarray(obs["agent_pos"]), dtype=torch.float32, device=device)
    if "environment_state" in obs:
        out["observation.environment_state"] = torch.as_tensor(np.asarray(obs["environment_state"]), dtype=torch.float32,
                                                               device=device)
    out["task"] = [str(s) for s in instructions]
    return out


class LeRobotController:
    """The engine's :class:`~vlapro_envs.experiments.engine.Controller` for a LeRobot policy (module docstring)."""

    def __init__(self, policy: Any, *, preprocessor: Callable | None = None, postprocessor: Callable | None = None,
                 handle: Any = None, chunk_len: int | None = None, device: Any = "cpu") -> None:
        if not (callable(getattr(policy, "select_action", None)) and callable(getattr(policy, "reset", None))):
            raise ConfigError("policy", policy, "must have LeRobot's select_action(batch) and reset() (a PreTrainedPolicy)")
        self.policy, self.pre, self.post = policy, preprocessor, postprocessor
        self.handle, self.chunk_len, self.device = handle, chunk_len, device
        self.t = 0

    def reset(self, obs: Any, infos: Sequence[Mapping[str, Any]]) -> None:
        self.policy.reset()  # empties the action queue: a new batch of episodes
        if hasattr(self.policy, "eval"):
            self.policy.eval()
        self.instructions = [str(info.get("instruction", "")) for info in infos]
        self.n = len(infos)
        self.retrievals: list[list[Any]] = [[] for _ in infos]
        self.t = 0

    def _weights(self, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> list[dict[str, float]]:
        out = []
        for i, info in enumerate(infos):
            mem = info.get("memory") or {}
            w = {} if not active[i] or mem.get("gated") else {t: float(a) for t, a in zip(mem.get("tasks", ()), mem.get("weights", ()))}
            if active[i]:
                self.retrievals[i].append([self.t, sorted(w)])
            out.append(w)
        return out

    def act(self, obs: Any, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        import torch

        batch = policy_batch(obs, self.instructions, self.device)
        if self.pre is not None:
            batch = self.pre(batch)
        boundary = self.handle is not None and self.chunk_len and self.t % self.chunk_len == 0
        try:
            if boundary:
                weights = self._weights(infos, active)
                if any(weights):
                    self.handle.activate_batch(weights)
            with torch.inference_mode():
                action = self.policy.select_action(batch)
        finally:
            if boundary:
                self.handle.deactivate()
        if self.post is not None:
            action = self.post(action)
        self.t += 1
        a = action.detach().to("cpu").numpy().astype(np.float64).reshape(self.n, -1)
        return np.clip(a, -1.0, 1.0)

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]:
        return {"retrievals": self.retrievals[i]} if self.handle is not None else {}


def load_pretrained(run: str | Path, device: str = "cpu") -> tuple[Any, Any, Any]:
    """``(policy, preprocessor, postprocessor)`` of a LeRobot folder (``config.json`` names the type)."""
    import json

    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    run = Path(run)
    kind = json.loads((run / "config.json").read_text())["type"]
    policy = get_policy_class(kind).from_pretrained(str(run))
    policy.to(device)
    pre = post = None
    if (run / "policy_preprocessor.json").is_file():
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(run),
                                             preprocessor_overrides={"device_processor": {"device": device}})
    return policy, pre, post


def build_lerobot_method(job: Any, cache: dict) -> tuple[LeRobotController, Callable[[int], Any]]:
    """The engine builder of ``Method("lerobot")`` (see the module docstring)."""
    from vlapro_envs import get_task
    from vlapro_envs.experiments.engine import pooled_env

    m = job.method
    obs_type = m.param("obs_type", "pixels_agent_pos")
    if obs_type not in OBS_TYPES:
        raise ConfigError("Method('lerobot') obs_type", obs_type, f"must be one of {list(OBS_TYPES)}")
    if job.run is None:
        raise ConfigError("Job.run", None, "must be the folder of a LeRobot pretrained policy for Method('lerobot')")
    device = m.param("device", "cpu")
    key = (POLICY_CACHE_KEY, str(job.run))
    if key not in cache:
        cache[key] = load_pretrained(job.run, device)
    policy, pre, post = cache[key]
    size, camera = int(m.param("size", 96)), m.param("camera", "corner2")
    kw: dict[str, Any] = ({"obs_mode": "state"} if obs_type == "environment_state_agent_pos"
                          else {"obs_mode": "state+pixels", "width": size, "height": size, "camera_name": camera})
    kw.update(dict(job.env_kwargs))
    env_id = get_task(job.task).env_id
    handle = chunk_len = None
    bank = None
    if m.param("memory", False):
        from vlapro_envs.memory import ProceduralMemoryBank, attach

        bkey = ("lerobot-bank", str(job.run))
        if bkey not in cache:
            bank = cache[bkey] = ProceduralMemoryBank.load(Path(job.run) / "bank")
            cache[bkey + ("handle",)] = attach(getattr(policy, "model", policy), bank)
        bank, handle = cache[bkey], cache[bkey + ("handle",)]
        chunk_len = int(getattr(getattr(policy, "config", None), "n_action_steps", 1) or 1)

    def make(i: int) -> Any:
        env = LeRobotObservation(pooled_env(cache, env_id, i, max_steps=job.max_steps, **kw), obs_type)
        if bank is not None:
            from vlapro_envs.policies.oracle_extractor import OracleExtractor
            from vlapro_envs.wrappers import ProceduralMemoryWrapper

            env = ProceduralMemoryWrapper(env, bank, OracleExtractor(), None, k=min(int(m.param("k", 2)), len(bank)),
                                          chunk_len=chunk_len)
        return env

    make.pooled = True
    return LeRobotController(policy, preprocessor=pre, postprocessor=post, handle=handle, chunk_len=chunk_len,
                             device=device), make
