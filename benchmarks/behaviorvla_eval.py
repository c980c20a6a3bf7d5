"""BehaviorVLA's evaluation on the suite: table-3 ablation, lambda and K sweeps, prototype map, PPO curves.

For each training seed: record (or reuse) expert demonstrations of the 8 seen tasks of the
pick-place / push family (:data:`vlapro_envs.experiments.behavior.BEHAVIOR_SEEN`), train stage 1 (the VBE,
eq. 13-16), build the prototype bank, and train the four rows of the paper's table 3 by eq. 17:
the flow policy alone, +VBE, +PBD, and both (:data:`vlapro_envs.policies.behavior_vla.ABLATIONS`). Then:

1. **Ablation** (table 3): success of every configuration on 4 seen tasks (in distribution) and
   the family's 4 unseen tasks, ``--episodes`` fixed env seeds each (1000, 1001, ...), pooled
   over the training seeds, with two-level bootstrap 95 % CIs
   (:func:`vlapro_envs.experiments.stats.bootstrap_ci`). Every rollout cell is one job of the
   project's rollout engine (:mod:`vlapro_envs.experiments.engine`, method kind ``behaviorvla``),
   on local processes or Ray (``--backend``), checkpointed under ``<out>/cells``.
2. **Lambda sweep** (fig. 4): the full model at guidance strengths ``--lambdas``; the lambda
   with the best mean on the *seen* sweep tasks is then evaluated on every task (an extra
   table row, "behaviorvla (lambda=...)"): chosen without looking at unseen tasks.
3. **K sweep** (fig. 5): the full model retrieving ``--ks`` prototypes.
4. **Prototype map** (fig. 7): a 2-D PCA of the bank's ``z_proto``, coloured by task.
   And an open-loop check of the prior (:func:`prior_fit`) along held-out expert demos.
5. **PPO curves**: SB3 PPO from scratch on two unseen tasks, on the plain env and under
   :class:`vlapro_envs.wrappers.PhasePriorWrapper` in residual mode (``clip(lambda mu_t + a)``), same seeds,
   step budget and hyperparameters (SB3 defaults but ``n_steps=512``, ``batch_size=64`` and an
   initial policy std of 0.37, ``--ppo-log-std-init``: with SB3's default std 1 the
   exploration noise swamps the prior's actions); episodes of ``--ppo-max-steps``; success
   (deterministic actions, 10 fixed seeds) every ``--ppo-eval-every`` steps.

CPU settings (documented departures from the paper's GPU recipe, appendix B): stage 1 runs
``--stage1-steps`` steps at learning rate 1e-3 for every group (our vision encoder is a linear
state embedding trained from scratch, not a pretrained CNN that a 1e-5 rate would preserve);
stage 2 ``--stage2-steps`` steps at 1e-3, batch 256. Everything else is the config default.

Every unit (a training seed's models, one evaluation cell, one PPO run) is cached as JSON under
``--out`` and reused on a rerun with the same settings (``--fresh`` ignores the cache), so an
interrupted run resumes. Results: ``docs/results/behaviorvla_ablation.{json,md}`` and PNGs
``behaviorvla_{ablation,lambda,k,prototypes,ppo}.png``.

    python benchmarks/behaviorvla_eval.py                 # the full run (see README for its time)
    python benchmarks/behaviorvla_eval.py --quick         # 1 seed, 10 episodes, short training
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from _common import RESULTS, ROOT, environment, markdown_table, write_json, write_png, write_text

EVAL_SEEN = ("pick-place", "pick-place-behind", "push", "block-place")
EVAL_SEED0 = 1000
_CACHE: dict[str, Any] = {}


def _threads() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")


def _embed() -> Any:
    if "embed" not in _CACHE:
        from vlapro_envs.policies.base import InstructionEncoder

        _CACHE["embed"] = InstructionEncoder()
    return _CACHE["embed"]


def _key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def _cached(path: Path, fingerprint: dict, fresh: bool) -> dict | None:
    if fresh or not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except ValueError:
        return None
    return d if d.get("fingerprint") == fingerprint else None


# -- jobs (run in worker processes) --------------------------------------------------------------


def train_job(args: dict) -> dict:
    """Stage 1 + the four table-3 rows for one training seed; writes ``<run>/<config>/``."""
    _threads()
    from vlapro_envs.policies.behavior_vla import ABLATIONS, BehaviorVLAConfig
    from vlapro_envs.policies.stage1 import Stage1Config
    from vlapro_envs.experiments.behavior import build_behavior, load_training_demos

    run = Path(args["run"])
    done = run / "build.json"
    c = _cached(done, args, args["fresh"])
    if c is not None:
        return c
    demos = load_training_demos(args["tasks"], args["demos_root"], args["demos"], progress=False)
    s1 = Stage1Config(steps=args["stage1_steps"], lr=1e-3, vision_lr=1e-3)
    scale = args.get("prior_scale_max")  # fix 2 (docs/behaviorvla.md): the prior strength drawn over [0, max] in training
    cfgs = {n: BehaviorVLAConfig(use_vbe=v, use_pbd=p, steps=args["stage2_steps"], lr=1e-3,
                                 prior_scale_max=scale if p else None)
            for n, (v, p) in ABLATIONS.items()}
    t0 = time.perf_counter()
    r = build_behavior(demos, run, seed=args["seed"], embed=_embed(), stage1=s1, configs=cfgs, progress=False)
    out = {"fingerprint": args, "seconds": r["seconds"], "wall_s": time.perf_counter() - t0,
           "stage1_last": r["stage1"].log[-1], "stage2_last": {n: m.log[-1] for n, m in r["models"].items()}}
    write_json(done, out)
    return out


def ppo_job(args: dict) -> dict:
    """SB3 PPO on one unseen task, plain or under the residual phase prior; success every few steps."""
    _threads()
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from vlapro_envs.catalog import get_task

    path = Path(args["cell"])
    c = _cached(path, args["fingerprint"], args["fresh"])
    if c is not None:
        return c
    spec = get_task(args["task"])
    model = None
    if args["prior"]:
        from vlapro_envs.policies.behavior_vla import load_behavior_vla

        model = load_behavior_vla(args["model"])

    def make(max_steps: int) -> Any:
        env = gym.make(spec.env_id, max_episode_steps=max_steps)
        if model is not None:
            from vlapro_envs.wrappers import PhasePriorWrapper

            env = PhasePriorWrapper(env, model, _embed(), guidance=args["guidance"], residual=True, flat=True)
        return env

    eval_env = make(args["max_steps"])

    def success_rate(agent: Any) -> float:
        wins = 0
        for s in range(args["eval_episodes"]):
            obs, _ = eval_env.reset(seed=EVAL_SEED0 + s)
            for _ in range(args["max_steps"]):
                a, _ = agent.predict(obs, deterministic=True)
                obs, _, term, trunc, info = eval_env.step(a)
                if info.get("success"):
                    wins += 1
                    break
                if term or trunc:
                    break
        return wins / args["eval_episodes"]

    curve: list[tuple[int, float]] = []

    class Every(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args["eval_every"] == 0:
                curve.append((int(self.num_timesteps), success_rate(self.model)))
            return True

    env = make(args["max_steps"])
    env.reset(seed=args["seed"])
    agent = PPO("MlpPolicy", env, seed=args["seed"], n_steps=512, batch_size=64, verbose=0, device="cpu",
                policy_kwargs={"log_std_init": args["log_std_init"]})
    t0 = time.perf_counter()
    curve.append((0, success_rate(agent)))
    agent.learn(total_timesteps=args["steps"], callback=Every())
    out = {"fingerprint": args["fingerprint"], "curve": curve, "wall_s": time.perf_counter() - t0}
    write_json(path, out)
    env.close()
    eval_env.close()
    return out


def prior_fit(out: Path, seed: int, tasks: Sequence[str], episodes: int = 5, demo_seed: int = 500) -> dict:
    """Open-loop check of the PBD prior along held-out expert demos (seeds ``demo_seed``..): at every
    phase step (each ``replan`` steps, the online path of eq. 6-10 fed the expert's own states and
    actions) the prior mean's squared error against the expert's next ``H`` actions, next to that of
    the demo's mean action; and how often the top-1 retrieved prototype is the task's own."""
    from vlapro_envs.policies.behavior_vla import OnlinePrior, load_behavior_vla
    from vlapro_envs.experiments.demos import dataset_path, load_demos, record_demos

    root = out / "heldout_demos"
    for t in tasks:
        if not (dataset_path(t, root) / "data" / "metadata.json").is_file():
            record_demos(t, n_episodes=episodes, root=root, seed=demo_seed, progress=False)
    result: dict[str, dict] = {}
    for name in ("flow+pbd", "behaviorvla"):
        model = load_behavior_vla(out / f"seed_{seed}" / name)
        for t in tasks:
            prior_err, mean_err, own = [], [], []
            for ep in load_demos(t, root=root)[:episodes]:
                obs = np.asarray(ep.observations, np.float32)
                act = np.asarray(ep.actions, np.float32)
                online = OnlinePrior(model, _embed())
                online.begin(obs[:1], [ep.instruction])
                if online.retrieved and online.retrieved[0]:
                    own.append(online.retrieved[0][0] == t)
                for f in range(0, len(act), model.replan):
                    _, prior = online.observe(obs[f:f + 1], None if f == 0 else act[f - 1:f])
                    target = act[f:f + model.config.horizon]
                    prior_err.append(float(((prior.mean[0, :len(target)].numpy() - target) ** 2).mean()))
                    mean_err.append(float(((target - act.mean(0)) ** 2).mean()))
            result.setdefault(name, {})[t] = {
                "prior_mse": float(np.mean(prior_err)), "mean_action_mse": float(np.mean(mean_err)),
                "top1_own_task": None if not own else float(np.mean(own)), "episodes": episodes,
                "demo_seeds": [demo_seed, demo_seed + episodes - 1]}
    return result


# -- orchestration ---------------------------------------------------------------------------------


def _pool_map(fn, jobs: Sequence[dict], workers: int, desc: str) -> list[dict]:
    from tqdm.auto import tqdm

    if not jobs:
        return []
    results: list[dict | None] = [None] * len(jobs)
    if workers <= 1:
        for i, j in enumerate(tqdm(jobs, desc=desc)):
            results[i] = fn(j)
        return results  # type: ignore[return-value]
    import multiprocessing as mp

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(fn, j): i for i, j in enumerate(jobs)}
        for f in tqdm(as_completed(futs), total=len(futs), desc=desc):
            results[futs[f]] = f.result()
    return results  # type: ignore[return-value]


def _cell_jobs(a: argparse.Namespace, out: Path, seeds: Sequence[int], configs: Sequence[str], tasks: Sequence[str],
               guidances: Sequence[float], ks: Sequence[int], episodes: int) -> list[dict]:
    """One rollout-engine job per cell (model, task, lambda, K) over ``episodes`` fixed env seeds."""
    from vlapro_envs.experiments.engine import Job, Method

    env_seeds = tuple(range(EVAL_SEED0, EVAL_SEED0 + episodes))
    cells = []
    for s in seeds:
        for c in configs:
            for t in tasks:
                for g in guidances:
                    for k in ks:
                        job = Job(Method("behaviorvla", params=(("config", c), ("guidance", float(g)), ("K", int(k)))),
                                  t, env_seeds, s, str((out / f"seed_{s}" / c).resolve()))
                        cells.append({"job": job, "task": t, "guidance": g, "K": k, "seed": s, "config": c})
    return cells


def _run_cells(a: argparse.Namespace, cells: Sequence[dict], desc: str) -> list[dict]:
    """Run cells on the rollout engine (checkpointed under ``<out>/cells``); ``{"successes": [...]}`` per cell."""
    from vlapro_envs.experiments.engine import make_backend, run_jobs

    if not cells:
        return []
    jobs = [c["job"] for c in cells]
    t0 = time.perf_counter()
    records = run_jobs(jobs, make_backend(a.backend, workers=a.workers, address=a.address),
                       checkpoint_dir=a.out / "cells", fresh=a.fresh, desc=desc)
    wall = (time.perf_counter() - t0) / len(jobs)
    out, i = [], 0
    for j in jobs:
        out.append({"successes": [bool(r.success) for r in records[i:i + len(j.seeds)]], "seeds": list(j.seeds),
                    "wall_s": wall})
        i += len(j.seeds)
    return out


def _train_args(a: argparse.Namespace, out: Path, s: int) -> dict:
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN

    return {"run": str(out / f"seed_{s}"), "seed": s, "tasks": list(BEHAVIOR_SEEN), "demos_root": str(a.demos_root),
            "demos": a.demos, "stage1_steps": a.stage1_steps, "stage2_steps": a.stage2_steps, "fresh": a.fresh,
            "prior_scale_max": a.prior_scale_max}


def _rate_table(cells: list[dict], results: list[dict], by: str, tasks: Sequence[str], seeds: Sequence[int]) -> dict:
    """{row value: {task: {successes, trials, seeds}, "mean", "ci"}} pooled over training seeds."""
    from vlapro_envs.experiments.stats import bootstrap_ci

    rows: dict[Any, dict] = {}
    for j, r in zip(cells, results):
        row = rows.setdefault(j[by], {})
        cell = row.setdefault(j["task"], {"successes": 0, "trials": 0, "seeds": [], "flags": {}})
        cell["successes"] += sum(r["successes"])
        cell["trials"] += len(r["successes"])
        cell["seeds"].append(j["seed"])
        cell["flags"][j["seed"]] = r["successes"]
    out = {}
    for key, row in rows.items():
        flags = np.array([[row[t]["flags"][s] for t in tasks] for s in seeds], dtype=float)
        m, lo, hi = bootstrap_ci(flags)
        out[key] = {t: {k: row[t][k] for k in ("successes", "trials", "seeds")} for t in tasks}
        out[key]["mean"] = m
        out[key]["ci95"] = [lo, hi]
    return out


def _plots(result: dict, out_dir: Path, bank_path: Path | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    abl = result["ablation"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for ax, split in zip(axes, ("seen", "unseen")):
        tasks = result["tasks"][split]
        names = list(abl[split])
        w = 0.8 / len(names)
        for i, n in enumerate(names):
            rates = [abl[split][n][t]["successes"] / abl[split][n][t]["trials"] for t in tasks]
            ax.bar(np.arange(len(tasks)) + i * w, rates, w, label=f"{n} ({abl[split][n]['mean']:.2f})")
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - w / 2, tasks, rotation=20, ha="right", fontsize=8)
        ax.set_title(f"{split} tasks")
        ax.set_ylim(0, 1.3)
        ax.set_yticks(np.linspace(0, 1, 6))
        ax.legend(fontsize=7, loc="upper center", ncol=3)
    axes[0].set_ylabel("success rate")
    fig.tight_layout()
    files.append(_save(fig, out_dir / "behaviorvla_ablation.png"))
    for name, xlabel in (("lambda", "guidance strength lambda"), ("k", "retrieved prototypes K")):
        sweep = result.get(f"{name}_sweep")
        if not sweep:
            continue
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for split in ("seen", "unseen"):
            xs = sorted(sweep[split], key=float)
            ys = [sweep[split][x]["mean"] for x in xs]
            lo = [sweep[split][x]["ci95"][0] for x in xs]
            hi = [sweep[split][x]["ci95"][1] for x in xs]
            ax.errorbar([float(x) for x in xs], ys, yerr=[np.subtract(ys, lo), np.subtract(hi, ys)], marker="o",
                        capsize=3, label=split)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mean success")
        ax.legend()
        fig.tight_layout()
        files.append(_save(fig, out_dir / f"behaviorvla_{name}.png"))
    if bank_path is not None:
        from vlapro_envs.memory.prototypes import PrototypeBank

        bank = PrototypeBank.load(bank_path)
        z = bank.prototypes.numpy()
        zc = z - z.mean(0)
        _, _, vt = np.linalg.svd(zc, full_matrices=False)
        xy = zc @ vt[:2].T
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for t in sorted(set(bank.tasks)):
            m = np.array([x == t for x in bank.tasks])
            ax.scatter(xy[m, 0], xy[m, 1], s=12, label=t)
        ax.set_title("behavior prototypes z_proto (PCA, seed 0)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        files.append(_save(fig, out_dir / "behaviorvla_prototypes.png"))
    ppo = result.get("ppo")
    if ppo:
        fig, axes = plt.subplots(1, len(ppo), figsize=(5 * len(ppo), 3.5), squeeze=False)
        for ax, (task, variants) in zip(axes[0], ppo.items()):
            for v, d in variants.items():
                steps = np.array(d["steps"])
                mean = np.array(d["mean"])
                ax.plot(steps, mean, marker="o", label=v)
                ax.fill_between(steps, d["min"], d["max"], alpha=0.2)
            ax.set_title(f"PPO on {task}")
            ax.set_xlabel("env steps")
            ax.set_ylabel("success rate")
            ax.set_ylim(0, 1)
            ax.legend()
        fig.tight_layout()
        files.append(_save(fig, out_dir / "behaviorvla_ppo.png"))
    return files


def _save(fig: Any, path: Path) -> str:
    return write_png(fig, path, dpi=110)


def _pct(c: dict) -> str:
    return f"{c['successes']}/{c['trials']}"


def format_markdown(result: dict) -> str:
    lines = [f"# BehaviorVLA on the suite ({result['run_line']})", ""]
    for split in ("seen", "unseen"):
        tasks = result["tasks"][split]
        rows = []
        for name, row in result["ablation"][split].items():
            vbe, pbd = result["ablations"][name]
            rows.append([name, "x" if vbe else "", "x" if pbd else "", *(_pct(row[t]) for t in tasks),
                         f"{row['mean']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]"])
        lines += [f"## Table 3 ablation, {split} tasks", "",
                  "Successes / trials pooled over the training seeds; guidance lambda = 1 (the config default) "
                  "where the PBD is on unless the row names another; K = 5.", "",
                  markdown_table(["config", "VBE", "PBD", *tasks, "mean [95% CI]"], rows), ""]
    for name, label in (("lambda_sweep", "lambda"), ("k_sweep", "K")):
        sweep = result.get(name)
        if not sweep:
            continue
        rows = []
        for split in ("seen", "unseen"):
            for x in sorted(sweep[split], key=float):
                c = sweep[split][x]
                rows.append([split, x, f"{c['mean']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"])
        lines += [f"## Sweep over {label} (full model)", "", markdown_table(["split", label, "mean [95% CI]"], rows), ""]
    if result.get("prior_fit"):
        rows = []
        for name, per in result["prior_fit"].items():
            for t, c in per.items():
                own = "-" if c["top1_own_task"] is None else f"{c['top1_own_task']:.2f}"
                rows.append([name, t, f"{c['prior_mse']:.3f}", f"{c['mean_action_mse']:.3f}",
                             f"{c['mean_action_mse'] / max(c['prior_mse'], 1e-9):.1f}x", own])
        lines += ["## The prior along held-out expert demos (open loop, training seed 0)", "",
                  markdown_table(["config", "task", "prior mean MSE", "demo mean-action MSE", "ratio",
                                  "top-1 prototype from the task itself"], rows), ""]
    if result.get("ppo"):
        rows = []
        for task, variants in result["ppo"].items():
            for v, d in variants.items():
                rows.append([task, v, " ".join(f"{s}:{m:.2f}" for s, m in zip(d["steps"], d["mean"]))])
        lines += ["## PPO success (mean over seeds) at env steps", "", markdown_table(["task", "variant", "curve"], rows), ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="1 seed, 10 episodes, short training, no sweeps/PPO")
    p.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    p.add_argument("--episodes", type=int, default=30, help="episodes per cell (default 30, the paper's table count)")
    p.add_argument("--sweep-episodes", type=int, default=20, help="episodes per sweep cell (default 20)")
    p.add_argument("--demos", type=int, default=30, help="demonstrations per seen task (default 30)")
    p.add_argument("--stage1-steps", type=int, default=600)
    p.add_argument("--stage2-steps", type=int, default=2000)
    p.add_argument("--prior-scale-max", type=lambda v: None if v.lower() == "none" else float(v), default=4.0,
                   help="the PBD rows' BehaviorVLAConfig.prior_scale_max: training draws the prior strength in [0, max] "
                        "(default 4.0, the largest lambda swept); 'none' is the paper's mask m in {0, 1}")
    p.add_argument("--lambdas", default="0,0.5,1,2,4")
    p.add_argument("--ks", default="1,3,5,10")
    p.add_argument("--ppo-tasks", default="block-place-behind,block-push-behind")
    p.add_argument("--ppo-steps", type=int, default=20000)
    p.add_argument("--ppo-eval-every", type=int, default=4096)
    p.add_argument("--ppo-seeds", default="0,1,2")
    p.add_argument("--ppo-max-steps", type=int, default=200)
    p.add_argument("--ppo-log-std-init", type=float, default=-1.0,
                   help="initial log std of both PPO variants' Gaussian policy (default -1.0: std 0.37)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes / local Ray CPUs")
    p.add_argument("--backend", default="local", choices=["local", "ray"], help="rollout engine backend")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local instance)")
    p.add_argument("--out", type=Path, default=ROOT / "artifacts" / "behaviorvla")
    p.add_argument("--demos-root", type=Path, default=None)
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--fresh", action="store_true", help="ignore cached units")
    p.add_argument("--skip", default="", help="comma list of parts to skip: lambda,k,ppo,prior_fit")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.episodes, a.sweep_episodes, a.stage1_steps, a.stage2_steps = "0", 10, 10, 150, 600
        a.skip = "lambda,k,ppo,prior_fit"
    a.demos_root = a.demos_root or a.out / "demos"
    skip = set(filter(None, a.skip.split(",")))
    seeds = [int(s) for s in a.seeds.split(",")]
    from vlapro_envs.policies.behavior_vla import ABLATIONS
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN, BEHAVIOR_UNSEEN, load_training_demos

    t_start = time.perf_counter()
    load_training_demos(BEHAVIOR_SEEN, a.demos_root, a.demos)  # record once, in this process
    train = _pool_map(train_job, [_train_args(a, a.out, s) for s in seeds], a.workers, "train (seeds)")
    tasks = {"seen": list(EVAL_SEEN), "unseen": list(BEHAVIOR_UNSEEN)}
    result: dict[str, Any] = {"tasks": tasks, "ablations": {k: list(v) for k, v in ABLATIONS.items()},
                              "seeds": seeds, "episodes": a.episodes, "train": train}
    jobs = {"ablation": _cell_jobs(a, a.out, seeds, list(ABLATIONS), tasks["seen"] + tasks["unseen"], [1.0], [5],
                                   a.episodes)}
    sweep_tasks = [tasks["seen"][0], tasks["seen"][2], tasks["unseen"][0], tasks["unseen"][3]]
    if "lambda" not in skip:
        jobs["lambda"] = _cell_jobs(a, a.out, seeds, ["behaviorvla"], sweep_tasks,
                                    [float(x) for x in a.lambdas.split(",")], [5], a.sweep_episodes)
    if "k" not in skip:
        jobs["k"] = _cell_jobs(a, a.out, seeds, ["behaviorvla"], sweep_tasks, [1.0],
                               [int(x) for x in a.ks.split(",")], a.sweep_episodes)
    flat = [j for js in jobs.values() for j in js]
    res = _run_cells(a, flat, "rollout cells")
    it = iter(res)
    got = {name: [next(it) for _ in js] for name, js in jobs.items()}
    result["ablation"] = {
        split: _rate_table([j for j in jobs["ablation"] if j["task"] in tasks[split]],
                           [r for j, r in zip(jobs["ablation"], got["ablation"]) if j["task"] in tasks[split]],
                           "config", tasks[split], seeds)
        for split in ("seen", "unseen")
    }
    for name, by in (("lambda", "guidance"), ("k", "K")):
        if name not in jobs:
            continue
        result[f"{name}_sweep"] = {}
        for split in ("seen", "unseen"):
            st = [t for t in sweep_tasks if t in tasks[split]]
            sel = [(j, r) for j, r in zip(jobs[name], got[name]) if j["task"] in st]
            table = _rate_table([j for j, _ in sel], [r for _, r in sel], by, st, seeds)
            result[f"{name}_sweep"][split] = {str(k): v for k, v in table.items()}
    if "lambda" in jobs:
        seen_sweep = result["lambda_sweep"]["seen"]
        best = max(sorted(seen_sweep, key=float), key=lambda x: seen_sweep[x]["mean"])  # ties: the smaller lambda
        result["lambda_selected"] = float(best)
        sel = _cell_jobs(a, a.out, seeds, ["behaviorvla"], tasks["seen"] + tasks["unseen"], [float(best)], [5],
                         a.episodes)
        sel_res = _run_cells(a, sel, f"full model at lambda={best}")
        got["lambda_selected"] = sel_res
        name = f"behaviorvla (lambda={float(best):g})"
        result["ablations"][name] = [True, True]
        for split in ("seen", "unseen"):
            pick = [(j, r) for j, r in zip(sel, sel_res) if j["task"] in tasks[split]]
            row = _rate_table([j for j, _ in pick], [r for _, r in pick], "config", tasks[split], seeds)
            result["ablation"][split][name] = row["behaviorvla"]
    if "ppo" not in skip:
        ppo_jobs = []
        for t in a.ppo_tasks.split(","):
            for prior in (False, True):
                for s in [int(x) for x in a.ppo_seeds.split(",")]:
                    model = str(a.out / f"seed_{seeds[0]}" / "behaviorvla")
                    fp = {"task": t, "prior": prior, "seed": s, "steps": a.ppo_steps, "every": a.ppo_eval_every,
                          "max_steps": a.ppo_max_steps, "model": model if prior else None,
                          "log_std_init": a.ppo_log_std_init,
                          "train": _key(_train_args(a, a.out, seeds[0])) if prior else None}
                    ppo_jobs.append({"cell": str(a.out / "ppo" / f"{_key(fp)}.json"), "fingerprint": fp, "task": t,
                                     "prior": prior, "seed": s, "steps": a.ppo_steps, "eval_every": a.ppo_eval_every,
                                     "eval_episodes": 10, "max_steps": a.ppo_max_steps, "model": model,
                                     "log_std_init": a.ppo_log_std_init,
                                     "guidance": 1.0, "fresh": a.fresh})
        ppo_res = _pool_map(ppo_job, ppo_jobs, a.workers, "PPO runs")
        result["_ppo_raw"] = ppo_res
        result["ppo"] = {}
        for j, r in zip(ppo_jobs, ppo_res):
            v = "residual prior" if j["prior"] else "plain PPO"
            d = result["ppo"].setdefault(j["task"], {}).setdefault(v, {"runs": {}})
            d["runs"][j["seed"]] = r["curve"]
        for task, variants in result["ppo"].items():
            for v, d in variants.items():
                curves = list(d["runs"].values())
                n = min(len(c) for c in curves)
                d["steps"] = [c[0] for c in curves[0][:n]]
                vals = np.array([[c[i][1] for i in range(n)] for c in curves])
                d["mean"], d["min"], d["max"] = vals.mean(0).tolist(), vals.min(0).tolist(), vals.max(0).tolist()
    if "prior_fit" not in skip:
        result["prior_fit"] = prior_fit(a.out, seeds[0], sweep_tasks)
    wall = time.perf_counter() - t_start
    result["wall_s"] = wall
    # every unit's own time, whether it ran now or was loaded from the cache of an earlier invocation
    units = [r["wall_s"] for r in train] + [r["wall_s"] for rs in got.values() for r in rs]
    units += [r["wall_s"] for r in result.get("_ppo_raw", [])]
    result.pop("_ppo_raw", None)
    result["unit_seconds"] = float(sum(units))
    result["run_line"] = (f"`python benchmarks/behaviorvla_eval.py {' '.join(argv if argv is not None else sys.argv[1:])}`"
                          f"; {len(seeds)} training seeds x {a.episodes} episodes; {sum(units):.0f} s of training "
                          f"and rollout units on {a.workers} worker processes (this invocation: {wall:.0f} s wall, "
                          f"cached units reused)")
    result["environment"] = environment()
    a.results.mkdir(parents=True, exist_ok=True)
    prefix = "behaviorvla_quick" if a.quick else "behaviorvla"
    bank = a.out / f"seed_{seeds[0]}" / "behaviorvla" / "prototypes"
    write_json(a.results / f"{prefix}_ablation.json", result)
    md = format_markdown(result)
    write_text(a.results / f"{prefix}_ablation.md", md)
    if not a.quick:
        _plots(result, a.results, bank if bank.is_dir() else None)
    print(md)
    return result


if __name__ == "__main__":
    main()
