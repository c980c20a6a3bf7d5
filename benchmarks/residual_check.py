"""A short sanity check of residual RL under BehaviorVLA's prior: the old PPO setup against the residual helper.

One trained BehaviorVLA (``--model``, e.g. the ``pooled+range`` model of
``benchmarks/behaviorvla_lambda_check.py``) gives the prior; every run is under
``PhasePriorWrapper(residual=True, flat=True)`` on ``--task``, same seed, same step budget:

* ``ppo (old)``: SB3 ``PPO("MlpPolicy")`` with the earlier evaluation's settings (``n_steps=512``,
  ``batch_size=64``, initial std ``exp(-1)``, random output layer);
* ``ppo (residual)`` / ``sac (residual)``: :func:`vlapro_envs.policies.residual.make_residual_model`
  (zero-initialised correction, std ``exp(-2)``) with ``CriticWarmup(--warmup)``.

Success of deterministic actions on ``--eval-episodes`` fixed seeds at step 0 (for the residual
models exactly the prior's own success) and every ``--eval-every`` steps. One seed and a few
thousand steps: a check that the prior is not washed out, not the residual-RL curves (3 seeds x
50k steps on the evaluation engine). Output: ``docs/residual_check.{json,md}``.

    python benchmarks/residual_check.py --model artifacts/bvla_check2/stage1_pooled/pooled+range
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from _common import ROOT, environment, markdown_table, write_json, write_text

DOCS = ROOT / "docs"


def main(argv: list[str] | None = None) -> int:
    import sys

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--task", default="block-push-behind")
    p.add_argument("--steps", type=int, default=8192)
    p.add_argument("--eval-every", type=int, default=4096)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--warmup", type=int, default=1024)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default="ppo (old),ppo (residual),sac (residual)")
    p.add_argument("--residual-lr", type=float, default=None, help="learning rate of the residual models "
                   "(default: make_residual_model's)")
    p.add_argument("--log-std-init", type=float, default=None, help="residual models' initial log-std (default: "
                   "the helper's)")
    p.add_argument("--target-kl", type=float, default=None, help="residual PPO's target_kl (default: the helper's)")
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    import vlapro_envs  # noqa: F401
    from vlapro_envs.catalog import get_task
    from vlapro_envs.policies.base import InstructionEncoder
    from vlapro_envs.policies.behavior_vla import load_behavior_vla
    from vlapro_envs.policies.residual import CriticWarmup, make_residual_model
    from vlapro_envs.wrappers import PhasePriorWrapper

    torch.set_num_threads(1)
    model, embed = load_behavior_vla(a.model), InstructionEncoder()
    env_id = get_task(a.task).env_id

    def make():
        return PhasePriorWrapper(gym.make(env_id, max_episode_steps=a.max_steps), model, embed, residual=True,
                                 flat=True)

    eval_env = make()

    def success(agent) -> float:
        wins = 0
        for s in range(a.eval_episodes):
            obs, _ = eval_env.reset(seed=1000 + s)
            for _ in range(a.max_steps):
                obs, _, term, trunc, info = eval_env.step(agent.predict(obs, deterministic=True)[0])
                if info.get("success"):
                    wins += 1
                    break
                if term or trunc:
                    break
        return wins / a.eval_episodes

    class Every(BaseCallback):
        def __init__(self, curve):
            super().__init__()
            self.curve = curve

        def _on_step(self) -> bool:
            if self.num_timesteps % a.eval_every == 0:
                self.curve.append((int(self.num_timesteps), success(self.model)))
            return True

    curves, t0 = {}, time.perf_counter()
    for v in a.variants.split(","):
        env = make()
        env.reset(seed=a.seed)
        if v == "ppo (old)":
            agent = PPO("MlpPolicy", env, seed=a.seed, n_steps=512, batch_size=64, device="cpu",
                        policy_kwargs={"log_std_init": -1.0})
            callbacks = []
        else:
            algo = v.split()[0].upper()
            kw = dict(n_steps=512, batch_size=64) if algo == "PPO" else {}
            if a.log_std_init is not None:
                kw["log_std_init"] = a.log_std_init
            if a.residual_lr is not None:
                kw["learning_rate"] = a.residual_lr
            if algo == "PPO" and a.target_kl is not None:
                kw["target_kl"] = a.target_kl
            agent = make_residual_model(env, algo, seed=a.seed, **kw)
            callbacks = [CriticWarmup(a.warmup)]
        curve = [(0, success(agent))]
        agent.learn(a.steps, callback=[*callbacks, Every(curve)])
        curves[v] = curve
        print(v, curve, flush=True)
    args = sys.argv[1:] if argv is None else list(argv)
    cmd = "python benchmarks/residual_check.py" + "".join(f" {x!r}" if " " in str(x) else f" {x}" for x in args)
    result = {"command": cmd, "task": a.task, "steps": a.steps, "seed": a.seed, "warmup": a.warmup,
              "residual_lr": a.residual_lr, "target_kl": a.target_kl, "log_std_init": a.log_std_init,
              "eval_episodes": a.eval_episodes, "max_steps": a.max_steps, "curves": curves,
              "wall_s": time.perf_counter() - t0, "environment": environment()}
    DOCS.mkdir(exist_ok=True)
    write_json(DOCS / "residual_check.json", result)
    steps = sorted({s for c in curves.values() for s, _ in c})
    rows = [[v, *(f"{dict(c).get(s, float('nan')):.1f}" for s in steps)] for v, c in curves.items()]
    md = [f"# Residual RL under the BehaviorVLA prior, sanity check (`{cmd}`)", "",
          f"Success of deterministic actions on {a.task}, {a.eval_episodes} episodes of at most {a.max_steps} steps, "
          f"one seed; at step 0 the residual models execute exactly the prior. {result['wall_s']:.0f} s.", "",
          markdown_table(["variant", *(f"step {s}" for s in steps)], rows), ""]
    write_text(DOCS / "residual_check.md", "\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
