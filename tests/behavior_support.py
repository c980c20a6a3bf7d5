"""Shared by the BehaviorVLA tests: one episode of a BehaviorVLA model stepped by hand, outside the engine.

The engine's ``behaviorvla`` rows (:mod:`vlapro_envs.experiments.behavior`) must give what this
plain loop gives for the same model, task and seed: the tests compare the two.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["hand_rollout", "hash_encoder", "tiny_prior_models"]


def hash_encoder(dim: int = 16) -> Any:
    """An InstructionEncoder of deterministic ``dim``-float pseudo-embeddings (sha256-seeded), so no text model loads."""
    import hashlib

    from vlapro_envs.memory.embedders import FunctionEmbedder
    from vlapro_envs.policies.base import InstructionEncoder

    def vec(text: str) -> np.ndarray:
        return np.random.default_rng(int(hashlib.sha256(text.encode()).hexdigest()[:8], 16)).normal(size=dim)

    return InstructionEncoder(FunctionEmbedder(lambda texts: [vec(t) for t in texts], id=f"test-hash-{dim}"))


def tiny_prior_models(episodes: Any, embed: Any, dim: int) -> tuple[Any, Any]:
    """``(model, no_pbd)``: a tiny BehaviorVLA with VBE + PBD trained a few steps on ``episodes`` (its phase prior
    is real, if untrained), and the same without the PBD (``use_pbd=False``, untrained), for the prior's tests."""
    from vlapro_envs.memory.prototypes import PrototypeConfig
    from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
    from vlapro_envs.policies.behavior_data import BehaviorSequences
    from vlapro_envs.policies.behavior_vla import BehaviorVLA, build_prototype_bank
    from vlapro_envs.policies.stage1 import Stage1Config, train_stage1
    from vlapro_envs.policies.stage2 import train_stage2
    from vlapro_envs.policies.vbe import VBEConfig

    data = BehaviorSequences(episodes, frame_skip=4)
    s1 = train_stage1(data, embed, Stage1Config(vbe=VBEConfig(d_model=16, n_layers=1, n_heads=2), steps=5,
                                                batch_size=4, instruction_dim=dim, progress=False))
    bank = build_prototype_bank(s1, data, embed, PrototypeConfig(K=3, kappa=0.1))
    kw = dict(obs_dim=data.obs_dim, action_dim=data.action_dim, instruction_dim=dim, pooled=data.pooled,
              stage1=s1, bank=bank)
    model = BehaviorVLA(BehaviorVLAConfig(use_vbe=True, use_pbd=True, K=3, steps=5, batch_size=32, flow_hidden=32,
                                          pbd_hidden=32, progress=False), **kw)
    train_stage2(model, data, embed)
    no_pbd = BehaviorVLA(BehaviorVLAConfig(use_vbe=True, use_pbd=False, K=3, steps=1, flow_hidden=8,
                                           progress=False), **kw)
    return model, no_pbd


def hand_rollout(model: Any, encoder: Any, task: str, seed: int, max_steps: int, **env_kwargs: Any) -> dict[str, Any]:
    """``{"success", "steps", "reward", "actions"}`` of ``model`` on ``task`` from ``reset(seed=seed)``.

    ``env_kwargs`` go to ``gym.make`` (e.g. ``obs_mode="state+pixels", height=32, width=32`` for a
    model that reads frames). The flow noise is seeded by the env seed, as the engine does.
    """
    from vlapro_envs.catalog import get_task
    from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy

    pixels = env_kwargs.get("obs_mode") == "state+pixels"
    env = gym.make(get_task(task).env_id, max_episode_steps=max_steps, terminate_on_success=True, **env_kwargs)
    obs, info = env.reset(seed=seed)
    policy = BehaviorVLAPolicy(model, encoder)

    def split(o: Any) -> tuple[np.ndarray, Any]:
        return (np.asarray(o["state"])[None], np.asarray(o["pixels"])[None]) if pixels else (np.asarray(o)[None], None)

    state, frame = split(obs)
    policy.reset(state, [str(info["instruction"])], seeds=[seed], tasks=[info.get("task")], pixels=frame)
    out: dict[str, Any] = {"success": False, "steps": 0, "reward": 0.0, "actions": []}
    try:
        for _ in range(max_steps):
            a = policy.act(state, frame) if pixels else policy.act(state)
            obs, r, term, trunc, info = env.step(a[0])
            out["actions"].append(np.array(a[0], copy=True))
            out["steps"] += 1
            out["reward"] += float(r)
            out["success"] = out["success"] or bool(info.get("success"))
            state, frame = split(obs)
            if term or trunc:
                break
    finally:
        env.close()
    out["actions"] = np.stack(out["actions"])
    return out


def record_pixel_episode(task: str, seed: int, *, steps: int, size: int, **visual: Any) -> dict[str, Any]:
    """One scripted-expert episode of ``task`` with state and ``size`` x ``size`` frames, as a training demo dict."""
    from vlapro_envs.experts import make_expert

    env = gym.make(f"VLAPro/{task}-v0", obs_mode="state+pixels", height=size, width=size, max_episode_steps=steps,
                   **visual)
    expert = make_expert(task)
    obs, info = env.reset(seed=seed)
    states, frames, acts = [obs["state"]], [obs["pixels"]], []
    for _ in range(steps):
        a = expert(obs)
        obs, _, term, trunc, _ = env.step(a)
        states.append(obs["state"])
        frames.append(obs["pixels"])
        acts.append(a)
        if term or trunc:
            break
    env.close()
    return {"observations": {"state": np.stack(states), "pixels": np.stack(frames)}, "actions": np.stack(acts),
            "task": task, "instruction": info["instruction"]}
