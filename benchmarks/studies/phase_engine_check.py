"""Does the int8 phase step change what a trained BehaviorVLA does? Paired rollouts, fused vs native-int8.

For each trained full model (``<root>/seed_<s>/behaviorvla``, as built by
``benchmarks/behaviorvla_eval.py``), each task of that script's table 3 (4 seen, 4 unseen) and
each env seed, the same episode is run twice through :class:`vlapro_envs.policies.behavior_policy.BehaviorVLAPolicy`
(lambda 1, K 5): once with the exact eager ``phase_engine="fused"`` and once with
``"native-int8"`` (:mod:`vlapro_envs.policies.phase_kernel`). Reports success per engine, the fraction of
episodes whose outcome agrees, and the wall time per episode. Writes
``docs/results/phase_engine_check/phase_engine_check.{json,md}`` atomically.

    python benchmarks/studies/phase_engine_check.py                      # seed 0, 30 episodes per task
    python benchmarks/studies/phase_engine_check.py --seeds 0,1,2 --episodes 10
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from vlapro_envs.experiments.behavior_cells import BEHAVIOR_EVAL_SEEN as EVAL_SEEN
from vlapro_envs.experiments.behavior_cells import EVAL_SEED0
from vlapro_envs.experiments.behavior_units import instruction_encoder
from vlapro_envs.experiments.results import environment, markdown_table, publish

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"

ENGINES = ("fused", "native-int8")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path("artifacts/behaviorvla"),
                    help="behaviorvla_eval.py's output folder (default artifacts/behaviorvla)")
    ap.add_argument("--seeds", default="0", help="training seeds, comma-separated (default 0)")
    ap.add_argument("--episodes", type=int, default=30)
    a = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy
    from vlapro_envs.policies.behavior_vla import load_behavior_vla
    from vlapro_envs.experiments.behavior import BEHAVIOR_UNSEEN, rollout_success

    torch.set_num_threads(1)
    seeds = [int(s) for s in a.seeds.split(",")]
    tasks = {"seen": list(EVAL_SEEN), "unseen": list(BEHAVIOR_UNSEEN)}
    ep_seeds = list(range(EVAL_SEED0, EVAL_SEED0 + a.episodes))
    rows, cells = [], []
    bar = tqdm(total=len(seeds) * sum(map(len, tasks.values())) * len(ENGINES), desc="paired cells")
    for s in seeds:
        path = a.root / f"seed_{s}" / "behaviorvla"
        if not path.is_dir():
            raise SystemExit(f"no trained model at {path}: run benchmarks/behaviorvla_eval.py first, or pass --root")
        model = load_behavior_vla(path)
        for split, ts in tasks.items():
            for task in ts:
                got, wall = {}, {}
                for engine in ENGINES:
                    pol = BehaviorVLAPolicy(model, instruction_encoder(), guidance=1.0, K=5, phase_engine=engine)
                    t0 = time.perf_counter()
                    got[engine] = [bool(f) for f in rollout_success(pol, task, ep_seeds, n_envs=10)]
                    wall[engine] = (time.perf_counter() - t0) / len(ep_seeds)
                    bar.update()
                agree = sum(x == y for x, y in zip(*got.values())) / len(ep_seeds)
                cells.append({"seed": s, "split": split, "task": task, "episode_seeds": ep_seeds,
                              "successes": got, "agreement": agree, "s_per_episode": wall})
    bar.close()
    for split in tasks:
        cs = [c for c in cells if c["split"] == split]
        n = sum(len(c["episode_seeds"]) for c in cs)
        rows.append([split, *(f"{sum(sum(c['successes'][e]) for c in cs) / n:.3f}" for e in ENGINES),
                     f"{sum(c['agreement'] * len(c['episode_seeds']) for c in cs) / n:.3f}", n,
                     *(f"{sum(c['s_per_episode'][e] for c in cs) / len(cs):.2f}" for e in ENGINES)])
    table = markdown_table(["split", "success fused", "success native-int8", "same outcome", "episodes",
                            "s / episode fused", "s / episode native-int8"], rows)
    per_task = markdown_table(["seed", "task", "fused", "native-int8", "same outcome"],
                              [[c["seed"], c["task"], sum(c["successes"]["fused"]),
                                sum(c["successes"]["native-int8"]), f"{c['agreement']:.2f}"] for c in cells])
    md = (f"# Phase engine check: fused (exact) vs native-int8 on trained BehaviorVLA models\n\n"
          f"`python benchmarks/studies/phase_engine_check.py --seeds {a.seeds} --episodes {a.episodes}`; full model "
          f"(lambda 1, K 5), env seeds {ep_seeds[0]}..{ep_seeds[-1]}, the same episodes under both engines.\n\n"
          f"{table}\n\nPer task (successes out of {a.episodes}):\n\n{per_task}\n")
    out = {"root": str(a.root), "seeds": seeds, "episodes": a.episodes, "engines": list(ENGINES), "cells": cells,
           "environment": environment()}
    return publish("phase_engine_check", out, md, RESULTS / "phase_engine_check")


if __name__ == "__main__":
    main()
