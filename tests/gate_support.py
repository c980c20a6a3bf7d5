"""What the gate-credit tests share: the engine's loop over a ``gate_credit`` job, step by step."""

from __future__ import annotations

import numpy as np


def drive_credit_job(job, cache, on_boundary=None):
    """The engine's loop (engine_episodes.run_job) over ``job``'s credit controller, keeping each trunk episode's
    per-step rewards and success: ``(controller, rewards, success)``. ``on_boundary(ctrl, envs, t, obs, active)``
    is called after the controller planned the chunk starting at step ``t``."""
    from vlapro_envs.experiments.gate_fit import build_credit_method

    ctrl, make = build_credit_method(job, cache)
    envs = [make(i) for i in range(len(job.seeds))]
    first = [e.reset(seed=s) for e, s in zip(envs, job.seeds)]
    obs = np.stack([o for o, _ in first])
    infos = [i for _, i in first]
    ctrl.reset(obs, infos)
    active = np.ones(len(envs), dtype=bool)
    rewards = [[] for _ in envs]
    success = [False for _ in envs]
    while active.any():
        t = ctrl.t
        actions = ctrl.act(obs, infos, active)
        if on_boundary is not None and t % ctrl.H == 0:
            on_boundary(ctrl, envs, t, obs.copy(), active.copy())
        for i in np.flatnonzero(active):
            o, r, term, trunc, info = envs[i].step(actions[i])
            obs[i], infos[i] = o, info
            rewards[i].append(float(r))
            success[i] = success[i] or bool(info.get("success"))
            if term or trunc or len(rewards[i]) >= job.max_steps:
                active[i] = False
    return ctrl, rewards, success
