"""A short sanity check of two BehaviorVLA fixes: the lambda sweep on seen tasks, before and after.

Before (``old``): the stage-1 VBE trained on per-task statistics and, at inference, fed with the
statistics of the top-1 retrieved prototype's task (``normalization="retrieved"``), the prior
mask ``m`` in {0, 1} (eq. 19). After: ``pooled`` (one set of statistics, nothing depends on
retrieval), ``pooled+range`` (and the prior scale drawn in [0, 4] in training,
``prior_scale_max=4``), ``task+range`` (appendix B.1.1's per-task statistics looked up by the
episode's own task, the same scale range). Every variant is trained on the same demonstrations
of the 8 seen tasks with the same seed, then run at each ``--lambdas`` strength on
``--tasks`` (seen tasks), ``--episodes`` fixed env seeds each.

This is one training seed and few episodes: a check that the monotone collapse of success with
lambda is gone, not a result table (the evaluation engine runs those). Output:
``docs/results/behaviorvla_lambda_check/behaviorvla_lambda_check.{json,md,png}``.

    python benchmarks/studies/behaviorvla_lambda_check.py            # about 30-40 min on 2 busy cores
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from vlapro_envs.experiments.results import environment, markdown_table, write_json, write_text

ROOT = Path(__file__).resolve().parents[2]

DOCS = ROOT / "docs" / "results" / "behaviorvla_lambda_check"
VARIANTS = {  # name -> (stage-1 normalization, BehaviorVLAConfig overrides)
    "old": ("task", dict(normalization="retrieved")),
    "pooled": ("pooled", dict(normalization="pooled")),
    "pooled+range": ("pooled", dict(normalization="pooled", prior_scale_max=4.0)),
    "task+range": ("task", dict(normalization="task", prior_scale_max=4.0)),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", type=int, default=20)
    p.add_argument("--stage1-steps", type=int, default=400)
    p.add_argument("--stage2-steps", type=int, default=1500)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--tasks", default="pick-place,push")
    p.add_argument("--lambdas", default="0,1,2,4")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "artifacts" / "bvla_check")
    p.add_argument("--reuse", action="store_true", help="load the variants already trained under --out")
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)  # one core: on a shared machine more threads only wait for each other
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN, build_behavior, load_training_demos
    from vlapro_envs.policies.base import InstructionEncoder
    from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
    from vlapro_envs.policies.behavior_vla import load_behavior_vla
    from vlapro_envs.policies.stage1 import Stage1Config

    variants = a.variants.split(",")
    tasks, lambdas = a.tasks.split(","), [float(x) for x in a.lambdas.split(",")]
    embed = InstructionEncoder()
    t0 = time.perf_counter()
    demos = load_training_demos(BEHAVIOR_SEEN, a.out / "demos", a.demos)
    models = {}
    reused: set[str] = set()
    if a.reuse:
        for v in variants:
            path = a.out / f"stage1_{VARIANTS[v][0]}" / v
            if (path / "behavior_vla.json").is_file():
                models[v] = load_behavior_vla(path)
                reused.add(v)
    for norm in ("task", "pooled"):
        cfgs = {v: BehaviorVLAConfig(steps=a.stage2_steps, lr=1e-3, **kw) for v, (n, kw) in VARIANTS.items()
                if n == norm and v in variants and v not in models}
        if cfgs:
            s1 = Stage1Config(steps=a.stage1_steps, lr=1e-3, vision_lr=1e-3, normalization=norm)
            models.update(build_behavior(demos, a.out / f"stage1_{norm}", seed=a.seed, embed=embed, stage1=s1,
                                         configs=cfgs)["models"])
    train_s = time.perf_counter() - t0
    # every cell is one job of the rollout engine (method kind "behaviorvla": the episodes of a cell
    # step together, each env's task and instruction from its info, the flow noise seeded by the env seed)
    from vlapro_envs.experiments.engine import Job, LocalBackend, Method, run_jobs

    seeds = tuple(range(1000, 1000 + a.episodes))
    paths = {v: a.out / f"stage1_{VARIANTS[v][0]}" / v for v in variants}
    cells = [(v, lam, t) for v in variants for lam in lambdas for t in tasks]
    jobs = [Job(Method("behaviorvla", params=(("variant", v), ("guidance", float(lam)))), t, seeds, a.seed,
                str(paths[v].resolve())) for v, lam, t in cells]
    records = run_jobs(jobs, LocalBackend(1), desc="lambda check")
    rates: dict[str, dict[str, dict[str, float]]] = {}
    for (v, lam, t), job in zip(cells, jobs):
        flags = [r.success for r in records if r.method == job.method.name and r.task == t]
        rates.setdefault(v, {}).setdefault(str(lam), {})[t] = float(np.mean(flags))
        print(f"{v:13s} lambda={lam:<4} {t:12s} {np.mean(flags):.2f}", flush=True)
    import sys

    args = sys.argv[1:] if argv is None else list(argv)
    cmd = "python benchmarks/studies/behaviorvla_lambda_check.py" + "".join(f" {x}" for x in args)
    result = {"command": cmd, "variants": {v: VARIANTS[v] for v in variants}, "tasks": tasks, "lambdas": lambdas,
              "episodes": a.episodes, "seed": a.seed, "demos": a.demos, "stage1_steps": a.stage1_steps,
              "stage2_steps": a.stage2_steps, "rates": rates, "train_s": train_s, "reused": sorted(reused),
              "wall_s": time.perf_counter() - t0, "environment": environment()}
    DOCS.mkdir(parents=True, exist_ok=True)
    write_json(DOCS / "behaviorvla_lambda_check.json", result)
    rows = [[v, *(f"{np.mean(list(rates[v][str(l)].values())):.2f}" for l in lambdas)] for v in variants]
    md = [f"# BehaviorVLA lambda check (`{cmd}`)", "",
          f"Mean success on {', '.join(tasks)} (seen), {a.episodes} episodes each, one training seed "
          f"({a.demos} demos per seen task, stage 1 {a.stage1_steps} steps, stage 2 {a.stage2_steps} steps); "
          f"{result['wall_s']:.0f} s ({train_s:.0f} s training"
          + (f", {', '.join(sorted(reused))} loaded from an earlier run" if reused else "") + ").", "",
          markdown_table(["variant", *(f"lambda={l:g}" for l in lambdas)], rows), ""]
    write_text(DOCS / "behaviorvla_lambda_check.md", "\n".join(md))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vlapro_envs.experiments.report import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for v in variants:
        ax.plot(lambdas, [np.mean(list(rates[v][str(l)].values())) for l in lambdas], marker="o", label=v)
    ax.set_xlabel("guidance strength lambda")
    ax.set_ylabel(f"mean success ({', '.join(tasks)})")
    ax.set_ylim(0, 1)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, DOCS / "behaviorvla_lambda_check.png", dpi=110)  # the one figure writer (atomic)
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
