"""Residual RL on BehaviorVLA's prior: SB3 PPO and SAC curves against the prior alone, evaluated on the engine.

Each run is one (task, algorithm, seed): the env is ``PhasePriorWrapper(residual=True, flat=True)``
around the suite env, so it executes ``clip(lambda * mu_t + a)`` with the prior of the BehaviorVLA
model trained with the same seed (``<priors>/seed_<s>/<--prior-config>``, default ``behaviorvla``, from
``benchmarks/behaviorvla_eval.py``). The correction ``a`` is
:func:`vlapro_envs.policies.residual.make_residual_model` (output layer zero-initialised, initial
std ``exp(--log-std-init)``) trained with :class:`~vlapro_envs.policies.residual.CriticWarmup`
(``--warmup`` env steps in which only the critic learns) on the suite's shaped reward, episodes
of ``--max-steps`` steps.

Every ``--eval-every`` env steps (and at step 0) the correction is saved
(:func:`~vlapro_envs.policies.residual.save_correction`: safetensors + JSON) and evaluated on the
rollout engine, method kind ``residual`` (deterministic corrections, ``--eval-episodes`` fixed env
seeds 1000.., episodes of ``--max-steps`` steps ending at success). The prior alone is the same
engine job without a correction. At step 0 a residual model executes exactly the prior, so its
first point equals the prior's line.

Outputs (``--results``): ``behaviorvla_residual.{json,md,png}``: per task and algorithm the mean
success over seeds at every evaluation step with the two-level bootstrap 95 % CI, the paired
difference of the last point to the prior alone, and whether the mean curve ever falls below the
prior. Runs are cached under ``--out/runs`` (a run interrupted mid-training restarts; its
evaluation cells are checkpointed by the engine under ``--out/cells``).

    python benchmarks/residual_rl.py                      # 2 tasks x PPO, SAC x 3 seeds x 50k steps
    python benchmarks/residual_rl.py --steps 4000 --eval-every 2000 --seeds 0 --eval-episodes 10
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.experiments.results import (cached_json, digest, environment, markdown_table, run_line, write_json,
                                             write_png, write_text)
from vlapro_envs.experiments.units import map_units

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"

EVAL_SEED0 = 1000
PRIOR = "prior alone"


@dataclass(frozen=True)
class Recipe:
    """The residual models' SB3 settings (beyond :func:`make_residual_model`'s zero-initialised correction)."""

    bound: float | None = 0.2
    """The largest correction (:class:`BoundedCorrection`): the agent's [-1, 1] reaches the env as 0.2 * a."""
    log_std_init: float = -1.0
    """Initial std exp(-1) = 0.37 in the agent's [-1, 1], 0.07 in the env's units under the 0.2 bound."""
    penalty: float | None = None
    """L2 cost on the agent's correction subtracted from the reward (:class:`CorrectionPenalty`); None: none."""
    warmup: int = 5000
    """Env steps of critic warm-up (:class:`CriticWarmup`): the critic learns the prior's returns first."""
    ppo: dict = field(default_factory=lambda: {"n_steps": 1024, "batch_size": 64, "n_epochs": 5,
                                               "learning_rate": 1e-4, "clip_range": 0.1, "target_kl": 0.01,
                                               "ent_coef": 0.0})
    actor_lr_scale: float = 0.1
    """SAC: the actor learns at 0.1 x the critic's rate (3e-5 against 3e-4)."""
    sac: dict = field(default_factory=lambda: {"learning_rate": 3e-4, "batch_size": 256, "buffer_size": 100_000,
                                               "train_freq": 2, "gradient_steps": 1})
    """SAC: one gradient step every 2 env steps (SB3's default is every step), for the CPU budget."""
    prior_bc: float | None = None
    """TD3+BC's alpha toward a zero correction, PPO and SAC (``make_residual_model(prior_bc=...)``); None: the plain algorithm."""

    def fingerprint(self) -> dict:
        """The settings as a dict; ``prior_bc`` only when set (runs made before it existed keep their cache)."""
        d = asdict(self)
        if d["prior_bc"] is None:
            del d["prior_bc"]
        return d


def _eval_job(task: str, seed: int, prior: str, episodes: int, max_steps: int, guidance: float,
              correction: Path | None) -> Any:
    from vlapro_envs.experiments.engine import Job, Method

    options = ()
    if correction is not None:  # the weights' digest is part of the job: a retrained correction is a new cell
        sha = json.loads((correction / "config.json").read_text())["weights"]["sha256"]
        options = (("correction", str(correction)), ("correction_sha256", sha))
    return Job(Method("residual", params=(("guidance", float(guidance)),)), task,
               tuple(range(EVAL_SEED0, EVAL_SEED0 + episodes)), seed, prior, max_steps, options=options)


def train_run(args: dict) -> dict:
    """One residual run (worker process): train, and evaluate on the engine every ``eval_every`` steps."""
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback

    from vlapro_envs.catalog import get_task
    from vlapro_envs.experiments.engine import LocalBackend, run_jobs
    from vlapro_envs.policies.base import InstructionEncoder
    from vlapro_envs.policies.behavior_vla import load_behavior_vla
    from vlapro_envs.policies.residual import CriticWarmup, make_residual_model, save_correction
    from vlapro_envs.wrappers import PhasePriorWrapper

    run = Path(args["dir"])
    done = run / "result.json"
    d = cached_json(done, args["fingerprint"], args["fresh"])
    if d is not None:
        return d
    fp, recipe = args["fingerprint"], args["fingerprint"]["recipe"]
    env = PhasePriorWrapper(gym.make(get_task(fp["task"]).env_id, max_episode_steps=fp["max_steps"]),
                            load_behavior_vla(fp["prior"]), InstructionEncoder(), guidance=fp["guidance"],
                            residual=True, flat=True)
    env.reset(seed=fp["seed"])
    kw = dict(recipe["ppo"] if fp["algo"] == "PPO" else recipe["sac"])
    model = make_residual_model(env, fp["algo"], seed=fp["seed"], log_std_init=recipe["log_std_init"],
                                bound=recipe["bound"], penalty=recipe["penalty"], **kw,
                                prior_bc=recipe.get("prior_bc"),
                                **({"actor_lr_scale": recipe["actor_lr_scale"]} if fp["algo"] == "SAC" else {}))
    backend = LocalBackend(1)
    curve: list[dict] = []

    def evaluate() -> None:
        n = int(model.num_timesteps)
        path = save_correction(model, run / f"step_{n:07d}")
        job = _eval_job(fp["task"], fp["seed"], fp["prior"], fp["eval_episodes"], fp["max_steps"], fp["guidance"], path)
        recs = run_jobs([job], backend, checkpoint_dir=args["cells"], progress=False)
        curve.append({"step": n, "successes": [bool(r.success) for r in recs]})
        write_json(run / "curve.json", {"fingerprint": fp, "curve": curve})

    class Every(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % fp["eval_every"] == 0:
                evaluate()
            return True

    t0 = time.perf_counter()
    evaluate()
    model.learn(fp["steps"], callback=[CriticWarmup(recipe["warmup"]), Every()])
    out = {"fingerprint": fp, "curve": curve, "wall_s": time.perf_counter() - t0}
    write_json(done, out)
    env.close()
    return out


def _collect(jobs: Sequence[dict]) -> list[dict | None]:
    """``--report-only``: each job's finished run, or its curve so far (``complete: False``), or None."""
    out: list[dict | None] = []
    for j in jobs:
        run = Path(j["dir"])
        got = None
        for name, complete in (("result.json", True), ("curve.json", False)):
            d = cached_json(run / name, j["fingerprint"])
            if d is not None:
                got = {**d, "complete": complete}
                break
        out.append(got)
    return out


def summarize(runs: Sequence[dict], prior_flags: dict, tasks: Sequence[str], algos: Sequence[str],
              seeds: Sequence[int]) -> dict:
    """Per task: the prior's line and each algorithm's curve (mean, 95 % CI over seeds x episodes) and verdicts."""
    from vlapro_envs.experiments.stats import bootstrap_ci

    out: dict[str, Any] = {}
    for t in tasks:
        base = np.array([prior_flags[(t, s)] for s in seeds], float)  # (seeds, episodes)
        m, lo, hi = bootstrap_ci(base)
        row: dict[str, Any] = {PRIOR: {"mean": m, "ci95": [lo, hi], "per_seed": base.mean(1).tolist()}}
        for algo in algos:
            mine = {r["fingerprint"]["seed"]: r["curve"] for r in runs
                    if r["fingerprint"]["task"] == t and r["fingerprint"]["algo"] == algo}
            if any(k not in mine for k in seeds):
                continue  # not every seed has started (--report-only): no row
            steps = sorted({p["step"] for c in mine.values() for p in c})
            steps = [s for s in steps if all(any(p["step"] == s for p in mine[k]) for k in seeds)]
            pts = []
            for st in steps:
                flags = np.array([next(p["successes"] for p in mine[k] if p["step"] == st) for k in seeds], float)
                m, lo, hi = bootstrap_ci(flags)
                pts.append({"step": st, "mean": m, "ci95": [lo, hi], "per_seed": flags.mean(1).tolist()})
            last = np.array([next(p["successes"] for p in mine[k] if p["step"] == steps[-1]) for k in seeds], float)
            d, dlo, dhi = bootstrap_ci(last - base)  # paired: same env seeds, same prior model per seed
            row[algo] = {"curve": pts, "last_step": steps[-1], "last_minus_prior": d, "last_minus_prior_ci95": [dlo, dhi],
                         "min_mean_minus_prior": min(p["mean"] for p in pts) - row[PRIOR]["mean"],
                         "goal_met": bool(d >= 0.10 and min(p["mean"] for p in pts) >= row[PRIOR]["mean"] - 1e-9)}
        out[t] = row
    return out


def format_markdown(result: dict) -> str:
    s = result["summary"]
    lines = [f"# Residual RL on BehaviorVLA's prior ({result['run_line']})", "",
             f"Success of deterministic actions, {result['eval_episodes']} episodes of at most {result['max_steps']} "
             f"steps per seed and point, {len(result['seeds'])} seeds (each with the prior trained with its seed); "
             f"lambda = {result['guidance']:g}; prior: the `{result.get('prior_config', 'behaviorvla')}` model"
             f"{'' if result['recipe'].get('prior_bc') is None else ', %s with prior_bc = %g' % ('/'.join(result['algos']), result['recipe']['prior_bc'])}. Mean over seeds [two-level bootstrap 95 % CI]. The goal: the last "
             "point at least 0.10 above the prior alone, and the mean curve never below it.", ""]
    rows = []
    for t, row in s.items():
        p = row[PRIOR]
        for algo in [x for x in result["algos"] if x in row]:
            r = row[algo]
            rows.append([t, algo, f"{p['mean']:.2f}", r["last_step"], f"{r['curve'][-1]['mean']:.2f}",
                         f"{r['last_minus_prior']:+.2f} [{r['last_minus_prior_ci95'][0]:+.2f}, "
                         f"{r['last_minus_prior_ci95'][1]:+.2f}]", f"{r['min_mean_minus_prior']:+.2f}",
                         "yes" if r["goal_met"] else "no"])
    lines += [markdown_table(["task", "algorithm", "prior alone", "last step", "success there",
                              "last minus prior [95% CI]", "lowest mean minus prior", "goal met"], rows), ""]
    for t, row in s.items():
        lines += [f"## {t}", ""]
        have = [x for x in result["algos"] if x in row]
        if not have:
            continue
        steps = sorted({p["step"] for x in have for p in row[x]["curve"]})
        crow = [[PRIOR, *(f"{row[PRIOR]['mean']:.2f}" for _ in steps)]]
        for algo in have:
            got = {p["step"]: p["mean"] for p in row[algo]["curve"]}
            crow.append([algo, *(f"{got[x]:.2f}" if x in got else "-" for x in steps)])
        lines += [markdown_table(["curve", *(str(x) for x in steps)], crow), ""]
    if result.get("incomplete_runs"):
        lines += ["Not finished when this table was written (their points so far are in the curves): " + ", ".join(
            f"{r['task']} {r['algo']} seed {r['seed']}" for r in result["incomplete_runs"]), ""]
    lines += ["Recipe: " + ", ".join(f"{k}={v}" for k, v in result["recipe"].items()), ""]
    return "\n".join(lines)


def plot(result: dict, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result["summary"]
    fig, axes = plt.subplots(1, len(s), figsize=(5.5 * len(s), 3.8), squeeze=False)
    for ax, (t, row) in zip(axes[0], s.items()):
        p = row[PRIOR]
        ax.axhline(p["mean"], color="k", ls="--", label=f"{PRIOR} ({p['mean']:.2f})")
        ax.axhspan(p["ci95"][0], p["ci95"][1], color="k", alpha=0.08)
        for algo in [x for x in result["algos"] if x in row]:
            c = row[algo]["curve"]
            steps = [q["step"] for q in c]
            ax.plot(steps, [q["mean"] for q in c], marker="o", label=f"residual {algo}")
            ax.fill_between(steps, [q["ci95"][0] for q in c], [q["ci95"][1] for q in c], alpha=0.2)
        ax.set_title(t)
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return write_png(fig, path, dpi=110)


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--priors", type=Path, default=ROOT / "artifacts" / "behaviorvla",
                   help="benchmarks/behaviorvla_eval.py's --out: the prior of seed s is <priors>/seed_<s>/<--prior-config>")
    p.add_argument("--prior-config", default="behaviorvla",
                   help="the prior's model folder in each seed's build (default behaviorvla; e.g. variant-paper-mask)")
    p.add_argument("--name", default="behaviorvla_residual", help="results file stem (default behaviorvla_residual)")
    p.add_argument("--prior-bc", type=lambda v: None if v.lower() == "none" else float(v), default=None,
                   help="TD3+BC's alpha toward a zero correction, for PPO and SAC (default none: the plain algorithms)")
    p.add_argument("--tasks", default="block-place-behind,block-push-behind")
    p.add_argument("--algos", default="PPO,SAC")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument("--max-steps", type=int, default=200, help="episode length in training and evaluation")
    p.add_argument("--guidance", type=float, default=1.0, help="lambda, the prior's weight")
    p.add_argument("--log-std-init", type=float, default=Recipe.log_std_init)
    p.add_argument("--warmup", type=int, default=Recipe.warmup)
    p.add_argument("--bound", type=lambda v: None if v.lower() == "none" else float(v), default=Recipe.bound,
                   help="largest correction (BoundedCorrection); 'none' leaves it free in [-1, 1]")
    p.add_argument("--penalty", type=lambda v: None if v.lower() == "none" else float(v), default=Recipe.penalty,
                   help="L2 cost on the correction in the reward (CorrectionPenalty); 'none' for no cost")
    p.add_argument("--ppo-learning-rate", type=float, default=Recipe().ppo["learning_rate"],
                   help="PPO's learning rate (default 1e-4)")
    p.add_argument("--actor-lr-scale", type=float, default=Recipe.actor_lr_scale, help="SAC actor lr / critic lr")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "artifacts" / "residual")
    p.add_argument("--results", type=Path, default=RESULTS / "residual_rl")
    p.add_argument("--fresh", action="store_true", help="ignore cached runs")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: write the tables from the runs finished so far (and the curves of unfinished ones)")
    a = p.parse_args(argv)
    from vlapro_envs.experiments.engine import make_backend, records_by_job, run_jobs
    from vlapro_envs.storage import sha256_file

    tasks, algos = a.tasks.split(","), [x.upper() for x in a.algos.split(",")]
    seeds = [int(s) for s in a.seeds.split(",")]
    ppo = {**Recipe().ppo, "learning_rate": a.ppo_learning_rate}
    recipe = Recipe(bound=a.bound, penalty=a.penalty, log_std_init=a.log_std_init, warmup=a.warmup, ppo=ppo,
                    actor_lr_scale=a.actor_lr_scale, prior_bc=a.prior_bc).fingerprint()
    priors = {s: a.priors / f"seed_{s}" / a.prior_config for s in seeds}
    for s, pr in priors.items():
        if not (pr / "behavior_vla.json").is_file():
            sys.exit(f"no BehaviorVLA model at {pr}: train it with benchmarks/behaviorvla_eval.py --out {a.priors}")
    t0 = time.perf_counter()
    prior_jobs = {(t, s): _eval_job(t, s, str(priors[s].resolve()), a.eval_episodes, a.max_steps, a.guidance, None)
                  for t in tasks for s in seeds}
    recs = run_jobs(list(prior_jobs.values()), make_backend("local", workers=a.workers), checkpoint_dir=a.out / "cells",
                    fresh=a.fresh, desc="prior alone")
    prior_flags = {k: [bool(r.success) for r in part]
                   for k, part in zip(prior_jobs, records_by_job(list(prior_jobs.values()), recs))}
    jobs = []
    for t in tasks:
        for algo in algos:
            for s in seeds:
                fp = {"task": t, "algo": algo, "seed": s, "prior": str(priors[s].resolve()), "steps": a.steps,
                      "eval_every": a.eval_every, "eval_episodes": a.eval_episodes, "max_steps": a.max_steps,
                      "guidance": a.guidance, "recipe": recipe,
                      "prior_digest": sha256_file(priors[s] / "model.safetensors")}
                jobs.append({"dir": str(a.out / "runs" / f"{t}.{algo}.seed{s}.{digest(fp, 12)}"), "fingerprint": fp,
                             "cells": str(a.out / "cells"), "fresh": a.fresh})
    runs = _collect(jobs) if a.report_only else map_units(train_run, jobs, a.workers, "residual runs")
    missing = [j["fingerprint"] for j, r in zip(jobs, runs) if r is None or not r.get("complete", True)]
    runs = [r for r in runs if r is not None]
    result = {"tasks": tasks, "algos": algos, "seeds": seeds, "steps": a.steps, "eval_every": a.eval_every,
              "eval_episodes": a.eval_episodes, "max_steps": a.max_steps, "guidance": a.guidance, "recipe": recipe,
              "summary": summarize(runs, prior_flags, tasks, algos, seeds),
              "incomplete_runs": [{k: f[k] for k in ("task", "algo", "seed")} for f in missing],
              "run_seconds": [r["wall_s"] for r in runs if "wall_s" in r], "wall_s": time.perf_counter() - t0,
              "run_line": run_line("residual_rl.py", argv),
              "environment": environment()}
    a.results.mkdir(parents=True, exist_ok=True)
    result["prior_config"] = a.prior_config
    write_json(a.results / f"{a.name}.json", result)
    md = format_markdown(result)
    write_text(a.results / f"{a.name}.md", md)
    plot(result, a.results / f"{a.name}.png")
    print(md)
    return result


if __name__ == "__main__":
    main()
