"""A LeRobot ``PreTrainedPolicy`` (ACT, Diffusion, SmolVLA...) as a method of the rollout engine.

``Method("lerobot", params=...)`` on a :class:`~vlapro_envs.experiments.engine.Job` whose ``run``
is a folder saved by LeRobot (``policy.save_pretrained`` / ``lerobot-train``'s
``checkpoints/<step>/pretrained_model``) runs that policy on the job's episodes:

* **the observation the policy was trained on**: ``obs_type`` (default ``auto``) follows the
  policy's ``config.input_features`` (:func:`~.observations.policy_observation`): frames +
  ``agent_pos`` for a policy trained on ``vlapro demos --format lerobot --pixels`` (its default
  ``--state agent_pos``), the frame size and cameras of its image features; a given ``obs_type``
  that does not feed those features is refused before any env is made;
* **batched**: one ``select_action`` per step for every episode of the job, in LeRobot's
  observation conventions (:func:`policy_batch`, the same tensors ``lerobot-eval`` makes), with
  its saved pre- and post-processors (normalisation, tokenisation) when the folder has them;
  rows of finished episodes are passed too and ignored, so a policy's action queue (ACT's
  ``n_action_steps``, Diffusion's) keeps one row per episode;
* **reset per episode**: ``policy.reset()`` at every job start, which empties the queue
  (``lerobot-eval`` does the same at each rollout);
* **under procedural memory** (``params`` ``memory=True``): each env is wrapped in
  :class:`~vlapro_envs.wrappers.ProceduralMemoryWrapper` (the bank ``<run>/bank``, e.g. of
  :func:`~.memory.train_policy_bank`; oracle states; ``chunk_len`` = the policy's
  ``n_action_steps``), and each chunk is predicted under the episode's own fused LoRA on the
  policy's ``nn.Linear`` layers (peft adapters). LeRobot's transformers run sequence-first
  (ACT's encoder sees ``(tokens, batch, dim)``), which a per-row weighting of a layer's input
  cannot follow, so the rows of a chunk are grouped by their fused set and each group runs one
  ``predict_action_chunk`` under ``FusedLoRAHandle.activate`` (exact eq. 6 in every layer,
  whatever its layout; rows that retrieved the same memories share a forward); the controller
  then pops the chunk's first ``n_action_steps`` actions itself. That needs a policy that
  predicts a chunk from the current observation (ACT; not Diffusion's observation history,
  ``n_obs_steps > 1``, nor ACT's temporal ensembling): others are refused with the reason.

Params (JSON scalars): ``obs_type`` (``auto``), ``size`` (frame side; default the policy's),
``camera`` (``corner2``: the env camera of a single ``observation.image``), ``memory`` (False),
``k`` (2), ``device`` (``cpu``), ``phase_prior`` (a BehaviorVLA checkpoint folder: each env is wrapped in
:class:`~vlapro_envs.wrappers.PhasePriorWrapper` and its prior appended to ``observation.state``, the
layout of an export with ``--phase-prior``, :mod:`.prior`; a policy whose ``observation.state`` width is not
``4 + D + 2A`` is refused, as is one trained with a prior and run without it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError

from .observations import (AGENT_POS_DIM, OBS_TYPES, LeRobotObservation, PolicyFeaturesError, PolicyObservation,
                           policy_observation)

__all__ = ["LeRobotController", "policy_batch", "load_pretrained", "build_lerobot_method", "POLICY_CACHE_KEY",
           "resolve_observation", "check_chunk_policy", "select_rows"]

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


def select_rows(batch: Mapping[str, Any], rows: Sequence[int], n: int) -> dict[str, Any]:
    """Rows ``rows`` of a LeRobot batch of ``n``: tensors and lists of length ``n`` are indexed, the rest kept."""
    import torch

    out: dict[str, Any] = {}
    idx = None
    for key, v in batch.items():
        if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == n:
            if idx is None:
                idx = torch.as_tensor(list(rows), dtype=torch.long, device=v.device)
            out[key] = v.index_select(0, idx.to(v.device))
        elif isinstance(v, (list, tuple)) and len(v) == n:
            out[key] = [v[i] for i in rows]
        else:
            out[key] = v
    return out


def check_chunk_policy(policy: Any) -> int:
    """``n_action_steps`` of a policy that can run under procedural memory (module docstring), else a ConfigError."""
    cfg = getattr(policy, "config", None)
    why = None
    if not callable(getattr(policy, "predict_action_chunk", None)):
        why = "has no predict_action_chunk(batch)"
    elif int(getattr(cfg, "n_obs_steps", 1) or 1) > 1:
        why = f"reads a history of n_obs_steps={cfg.n_obs_steps} observations (Diffusion), which its own queues hold"
    elif getattr(cfg, "temporal_ensemble_coeff", None) is not None:
        why = "ensembles overlapping chunks (temporal_ensemble_coeff), which its own state holds"
    if why is not None:
        raise ConfigError("Method('lerobot') memory=True policy", type(policy).__name__,
                          f"must predict a chunk from the current observation (ACT with n_action_steps); this one {why}")
    return int(getattr(cfg, "n_action_steps", 1) or 1)


class LeRobotController:
    """The engine's :class:`~vlapro_envs.experiments.engine.Controller` for a LeRobot policy (module docstring).

    With a ``handle`` (a :class:`~vlapro_envs.memory.FusedLoRAHandle` attached to the policy's
    model), every ``chunk_len`` steps the chunk is predicted per group of rows that share a fused
    set, each group under ``handle.activate``; without one, ``policy.select_action`` runs the batch.
    """

    def __init__(self, policy: Any, *, preprocessor: Callable | None = None, postprocessor: Callable | None = None,
                 handle: Any = None, chunk_len: int | None = None, device: Any = "cpu") -> None:
        if not (callable(getattr(policy, "select_action", None)) and callable(getattr(policy, "reset", None))):
            raise ConfigError("policy", policy, "must have LeRobot's select_action(batch) and reset() (a PreTrainedPolicy)")
        self.policy, self.pre, self.post = policy, preprocessor, postprocessor
        self.handle, self.device = handle, device
        self.chunk_len = check_chunk_policy(policy) if handle is not None else chunk_len
        if handle is not None and chunk_len is not None and int(chunk_len) != self.chunk_len:
            raise ConfigError("chunk_len", chunk_len, f"must be the policy's n_action_steps ({self.chunk_len}) under memory")
        self.t = 0
        self.forwards = 0  # chunk forwards under memory (one per fused-set group per chunk)
        self.notes: dict[str, Any] = {}  # added to every episode's record (e.g. what a phase prior observes)

    def reset(self, obs: Any, infos: Sequence[Mapping[str, Any]]) -> None:
        self.policy.reset()  # empties the action queue: a new batch of episodes
        if hasattr(self.policy, "eval"):
            self.policy.eval()
        self.instructions = [str(info.get("instruction", "")) for info in infos]
        self.n = len(infos)
        self.retrievals: list[list[Any]] = [[] for _ in infos]
        self.queue: list[Any] = []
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

    def _chunk(self, batch: Mapping[str, Any], infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> list[Any]:
        """The next ``chunk_len`` actions of every row, each fused-set group of active rows under its own LoRA."""
        import torch

        groups: dict[tuple, list[int]] = {}
        for i, w in enumerate(self._weights(infos, active)):
            if active[i]:
                groups.setdefault(tuple(sorted(w.items())), []).append(i)
        chunk = None
        for key, rows in groups.items():
            sub = select_rows(batch, rows, self.n)
            try:
                if key:
                    self.handle.activate(dict(key))
                with torch.inference_mode():
                    part = self.policy.predict_action_chunk(sub)[:, : self.chunk_len]
            finally:
                self.handle.deactivate()
            self.forwards += 1
            if chunk is None:
                chunk = part.new_zeros((self.n,) + tuple(part.shape[1:]))
            chunk[torch.as_tensor(rows, device=part.device)] = part
        return list(chunk.transpose(0, 1))  # (chunk_len, n, action_dim), popped step by step

    def act(self, obs: Any, infos: Sequence[Mapping[str, Any]], active: np.ndarray) -> np.ndarray:
        import torch

        batch = policy_batch(obs, self.instructions, self.device)
        if self.pre is not None:
            batch = self.pre(batch)
        if self.handle is not None:
            if self.t % self.chunk_len == 0 or not self.queue:
                self.queue = self._chunk(batch, infos, np.asarray(active, dtype=bool))
            action = self.queue.pop(0)
        else:
            with torch.inference_mode():
                action = self.policy.select_action(batch)
        if self.post is not None:
            action = self.post(action)
        self.t += 1
        a = action.detach().to("cpu").numpy().astype(np.float64).reshape(self.n, -1)
        return np.clip(a, -1.0, 1.0)

    def extra(self, i: int, info: Mapping[str, Any]) -> dict[str, Any]:
        out = {"retrievals": self.retrievals[i]} if self.handle is not None else {}
        return {**self.notes, **out}


def resolve_observation(policy: Any, obs_type: str = "auto", size: int | None = None) -> PolicyObservation:
    """The observation to feed ``policy``: from its ``config.input_features`` (``auto``), or ``obs_type``
    checked against them; ``size`` overrides the frame side (the policy's by default)."""
    if obs_type != "auto" and obs_type not in OBS_TYPES:
        raise ConfigError("Method('lerobot') obs_type", obs_type, f"must be 'auto' or one of {list(OBS_TYPES)}")
    feats = getattr(getattr(policy, "config", None), "input_features", None)
    if not feats:  # a policy that does not say what it reads: take obs_type as given
        if obs_type == "auto":
            raise ConfigError("Method('lerobot') obs_type", obs_type,
                              "cannot be 'auto' for a policy without config.input_features; name one of " + str(list(OBS_TYPES)))
        return PolicyObservation(obs_type, (), size, size)
    want = policy_observation(feats)
    if obs_type not in ("auto", want.obs_type):
        raise PolicyFeaturesError("Method('lerobot') obs_type", obs_type,
                                  f"does not feed this policy, whose input_features {sorted(feats)} need {want.obs_type!r} "
                                  "(leave obs_type out: 'auto')")
    if size is not None and want.height is not None:
        want = PolicyObservation(want.obs_type, want.cameras, int(size), int(size))
    return want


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


def _state_width(policy: Any) -> int | None:
    feats = getattr(getattr(policy, "config", None), "input_features", None) or {}
    f = feats.get("observation.state")
    if f is None:
        return None
    shape = f.get("shape") if isinstance(f, Mapping) else getattr(f, "shape", f)
    return int(tuple(shape)[-1])


def _phase_prior(path: Any, policy: Any, view: PolicyObservation, cache: dict) -> tuple[Any, Any]:
    """``(model, embed)`` of param ``phase_prior`` (``(None, None)`` without), checked against the policy's
    ``observation.state`` width; loaded once per engine cache (``cache[(PRIOR_CACHE_KEY, path)]``)."""
    from .prior import PRIOR_CACHE_KEY, PhasePriorError, load_prior_model, prior_dim

    width = _state_width(policy)
    if path is None:
        if width is not None and width != AGENT_POS_DIM and view.obs_type != "pixels":
            raise PhasePriorError("Method('lerobot') phase_prior", None,
                                  f"is needed: this policy reads a {width}-float observation.state, not agent_pos's "
                                  f"{AGENT_POS_DIM}; pass the BehaviorVLA folder its dataset was exported with (--phase-prior)")
        return None, None
    key = (PRIOR_CACHE_KEY, str(path))
    if key not in cache:
        from vlapro_envs.policies.base import InstructionEncoder

        cache[key] = (load_prior_model(path), InstructionEncoder())
    model, embed = cache[key]
    if view.obs_type == "pixels":
        raise PhasePriorError("Method('lerobot') phase_prior", str(path), "needs a policy that reads observation.state "
                              "(pixels_agent_pos or environment_state_agent_pos); this one reads frames alone")
    want = AGENT_POS_DIM + prior_dim(model)
    if width is not None and width != want:
        raise PhasePriorError("Method('lerobot') phase_prior", str(path),
                              f"gives observation.state {want} floats (agent_pos {AGENT_POS_DIM} + prior {prior_dim(model)}); "
                              f"this policy reads {width}: train it on an export made with this --phase-prior")
    return model, embed


def build_lerobot_method(job: Any, cache: dict) -> tuple[LeRobotController, Callable[[int], Any]]:
    """The engine builder of ``Method("lerobot")`` (see the module docstring)."""
    from vlapro_envs import get_task
    from vlapro_envs.experiments.engine import pooled_env

    m = job.method
    if job.run is None:
        raise ConfigError("Job.run", None, "must be the folder of a LeRobot pretrained policy for Method('lerobot')")
    device = m.param("device", "cpu")
    key = (POLICY_CACHE_KEY, str(job.run))
    if key not in cache:
        cache[key] = load_pretrained(job.run, device)
    policy, pre, post = cache[key]
    size = m.param("size", None)
    view = resolve_observation(policy, m.param("obs_type", "auto"), None if size is None else int(size))
    prior_model, prior_embed = _phase_prior(m.param("phase_prior", None), policy, view, cache)
    if view.obs_type == "environment_state_agent_pos":
        kw: dict[str, Any] = {"obs_mode": "state"}
    else:
        side = view.height or 96
        camera = view.cameras[0] if view.cameras else m.param("camera", "corner2")
        kw = {"obs_mode": "state+pixels", "width": view.width or side, "height": side, "camera_name": camera}
    kw.update(dict(job.env_kwargs))
    env_id = get_task(job.task).env_id
    handle = chunk_len = None
    bank = None
    if m.param("memory", False):
        from vlapro_envs.memory import ProceduralMemoryBank, attach

        chunk_len = check_chunk_policy(policy)
        bkey = ("lerobot-bank", str(job.run))
        if bkey not in cache:
            bank = cache[bkey] = ProceduralMemoryBank.load(Path(job.run) / "bank")
            cache[bkey + ("handle",)] = attach(getattr(policy, "model", policy), bank)
        bank, handle = cache[bkey], cache[bkey + ("handle",)]

    def make(i: int) -> Any:
        env = pooled_env(cache, env_id, i, max_steps=job.max_steps, **kw)
        if prior_model is not None:
            from vlapro_envs.wrappers import PhasePriorWrapper

            env = PhasePriorWrapper(env, prior_model, prior_embed)
        env = LeRobotObservation(env, view.obs_type, view.cameras or None)
        if bank is not None:
            from vlapro_envs.policies.oracle_extractor import OracleExtractor
            from vlapro_envs.wrappers import ProceduralMemoryWrapper

            env = ProceduralMemoryWrapper(env, bank, OracleExtractor(), None, k=min(int(m.param("k", 2)), len(bank)),
                                          chunk_len=chunk_len)
        return env

    make.pooled = True
    controller = LeRobotController(policy, preprocessor=pre, postprocessor=post, handle=handle, chunk_len=chunk_len,
                                   device=device)
    if prior_model is not None:  # what the records say of the prior, hashed once per engine cache
        from .prior import PRIOR_CACHE_KEY, prior_meta

        mkey = (PRIOR_CACHE_KEY, str(m.param("phase_prior")), "meta")
        if mkey not in cache:
            cache[mkey] = prior_meta(prior_model, m.param("phase_prior"))
        controller.notes["phase_prior"] = cache[mkey]
    return controller, make
