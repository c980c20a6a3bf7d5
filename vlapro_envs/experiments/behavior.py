"""BehaviorVLA on the suite: demonstrations -> stage 1 (VBE) -> prototype bank -> stage 2 -> rollouts.

The top floor for BehaviorVLA (it imports ``policies``, ``memory`` and the suite), as
:mod:`vlapro_envs.experiments.pipeline` is for VLA-Pro. :func:`build_behavior` trains one stage-1 VBE per
training seed and, on it, every requested ablation of the paper's table 3
(:data:`vlapro_envs.policies.behavior_vla.ABLATIONS`); :func:`rollout_success` runs a
:class:`vlapro_envs.policies.behavior_vla.BehaviorVLAPolicy` on ``B`` envs of one task at once (one batched
policy call per step), one success flag per seed, stopping each episode at its first success.

The default task set (:data:`BEHAVIOR_SEEN`) is the pick-place / push family with its
marker-relative variants (the same 8 seen tasks as VLA-Pro's quick pipeline), so both methods
are measured on the same demonstrations; :data:`BEHAVIOR_UNSEEN` are the family's 4 biased
unseen tasks.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from vlapro_envs.errors import VLAProError

__all__ = [
    "BEHAVIOR_SEEN",
    "BEHAVIOR_UNSEEN",
    "BehaviorBuildError",
    "load_training_demos",
    "build_behavior",
    "rollout_success",
]

BEHAVIOR_SEEN = ("pick-place", "pick-place-behind", "pick-place-left", "pick-place-right",
                 "block-place", "push", "push-behind", "block-push")
BEHAVIOR_UNSEEN = ("block-place-behind", "block-place-left", "block-place-right", "block-push-behind")


class BehaviorBuildError(VLAProError, ValueError):
    """A BehaviorVLA build or rollout argument that cannot be used (the message says what is allowed)."""


def load_training_demos(tasks: Sequence[str], root: str | Path, episodes: int, *, seed: int = 0,
                        pixels: bool = False, progress: bool = True) -> list[Any]:
    """The tasks' expert demonstrations under ``root`` (recorded first where missing), ``episodes`` each.

    ``pixels``: record missing datasets with frames (224x224) and refuse state-only ones.
    """
    from ..catalog import get_task
    from .demos import dataset_path, load_demos, record_demos

    out = []
    for t in tasks:
        name = get_task(t).name
        if not (dataset_path(name, root) / "data" / "metadata.json").is_file():
            record_demos(name, n_episodes=episodes, root=root, seed=seed, pixels=pixels, progress=progress)
        eps = load_demos(name, root=root)
        if pixels and not isinstance(eps[0].observations, Mapping):
            raise BehaviorBuildError(f"{dataset_path(name, root)} has no frames; a pixel VBE needs demos recorded with "
                                     f"pixels (`vlapro demos --tasks {name} --pixels --overwrite`)")
        if len(eps) < episodes:
            raise BehaviorBuildError(f"{dataset_path(name, root)} holds {len(eps)} episodes, {episodes} were asked "
                                     f"for; record more with `vlapro demos --tasks {name} --episodes {episodes} "
                                     f"--overwrite`")
        out.extend(eps[:episodes])
    return out


def build_behavior(demos: Sequence[Any], out: str | Path, *, seed: int, embed: Any,
                   stage1: Any = None, configs: Mapping[str, Any] | None = None,
                   progress: bool = True) -> dict[str, Any]:
    """Train stage 1 and every configuration in ``configs`` (name -> BehaviorVLAConfig) for one seed.

    Writes ``<out>/<name>/`` checkpoints (:func:`vlapro_envs.policies.behavior_vla.save_behavior_vla`) and
    returns ``{"models": {name: BehaviorVLA}, "stage1": Stage1Result, "bank": PrototypeBank,
    "seconds": {...}}``. ``configs`` default: the four rows of table 3 at the config defaults.
    """
    from vlapro_envs.memory.prototypes import PrototypeConfig
    from vlapro_envs.policies.behavior_data import BehaviorSequences
    from vlapro_envs.policies.behavior_vla import (ABLATIONS, BehaviorVLA, BehaviorVLAConfig, build_prototype_bank,
                                       save_behavior_vla, train_stage2)
    from vlapro_envs.policies.stage1 import Stage1Config, train_stage1

    s1cfg = replace(stage1 or Stage1Config(), seed=seed, progress=progress)
    if configs is None:
        configs = {name: BehaviorVLAConfig(use_vbe=v, use_pbd=p) for name, (v, p) in ABLATIONS.items()}
    data = BehaviorSequences(demos, frame_skip=s1cfg.frame_skip, pixels=s1cfg.vbe.vision == "pixels")
    out = Path(out)
    secs: dict[str, float] = {}
    t0 = time.perf_counter()
    s1 = train_stage1(data, embed, s1cfg)
    secs["stage1"] = time.perf_counter() - t0
    bank = None
    models = {}
    for name, cfg in configs.items():
        cfg = replace(cfg, seed=seed, progress=progress)
        if cfg.use_vbe and bank is None:
            bank = build_prototype_bank(s1, data, embed, PrototypeConfig(K=cfg.K, kappa=cfg.kappa))
        t0 = time.perf_counter()
        model = BehaviorVLA(cfg, obs_dim=data.obs_dim, action_dim=data.action_dim,
                            instruction_dim=s1cfg.instruction_dim, pooled=data.pooled,
                            stage1=s1 if cfg.use_vbe else None, bank=bank if cfg.use_vbe else None)
        train_stage2(model, data, embed)
        secs[name] = time.perf_counter() - t0
        save_behavior_vla(model, out / name)
        models[name] = model
    return {"models": models, "stage1": s1, "bank": bank, "data": data, "seconds": secs}


def rollout_success(policy: Any, task: str, seeds: Sequence[int], *, n_envs: int = 10, max_steps: int = 500,
                    bar: Any = None) -> list[bool]:
    """Run ``policy`` (a :class:`vlapro_envs.policies.behavior_vla.BehaviorVLAPolicy`) on ``task`` from
    ``reset(seed=s)`` for each seed, ``n_envs`` episodes at a time; one success flag per seed.

    The instruction is each env's own paraphrase (``info["instruction"]``); the flow noise of an
    episode is seeded by its env seed, so a seed gives the same episode in any batch. A model
    whose VBE reads pixels runs on ``obs_mode="state+pixels"`` envs at its training frame size.
    """
    import gymnasium as gym

    from ..catalog import get_task

    spec = get_task(task)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise BehaviorBuildError("seeds is empty; give at least one episode seed")
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise BehaviorBuildError(f"n_envs must be an int >= 1, got {n_envs!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise BehaviorBuildError(f"max_steps must be an int >= 1, got {max_steps!r}")
    online = getattr(policy, "online", None)
    shape = None
    if online is not None and online.needs_pixels:
        shape = policy.model.stage1.image_shape or (224, 224)
    kw = {} if shape is None else {"obs_mode": "state+pixels", "height": int(shape[0]), "width": int(shape[1])}
    envs = [gym.make(spec.env_id, max_episode_steps=max_steps, **kw) for _ in range(min(n_envs, len(seeds)))]

    def split(o: Any) -> tuple[np.ndarray, Any]:
        return (o["state"], o["pixels"]) if shape is not None else (o, None)

    results: list[bool] = []
    try:
        for start in range(0, len(seeds), len(envs)):
            batch = seeds[start:start + len(envs)]
            active = envs[:len(batch)]
            obs, frames, instr = [], [], []
            for env, s in zip(active, batch):
                o, info = env.reset(seed=s)
                st, px = split(o)
                obs.append(st)
                frames.append(px)
                instr.append(info["instruction"])
            obs = np.stack(obs)
            px = np.stack(frames) if shape is not None else None
            policy.reset(obs, instr, seeds=batch)
            done = np.zeros(len(batch), bool)
            success = np.zeros(len(batch), bool)
            for _ in range(max_steps):
                actions = policy.act(obs) if px is None else policy.act(obs, px)
                for i, env in enumerate(active):
                    if done[i]:
                        continue
                    o, _, term, trunc, info = env.step(actions[i])
                    obs[i], frame = split(o)
                    if px is not None:
                        px[i] = frame
                    if info["success"]:
                        success[i] = done[i] = True
                    elif term or trunc:
                        done[i] = True
                    if done[i] and bar is not None:
                        bar.update(1)
                if done.all():
                    break
            results.extend(bool(x) for x in success)
    finally:
        for env in envs:
            env.close()
    return results
