"""The rollout engine against raw Meta-World, its backends, the fused forward, and batching's rounding.

    python benchmarks/bench_eval.py [--root artifacts/quick] [--tasks block-push-behind,block-place-behind]
                                    [--episodes 30] [--repeats 3] [--no-ray]

Measured in one run, on this machine:

1. **Evaluation steps/s vs raw Meta-World steps/s, one core.** Per task: the stock Meta-World
   env stepped with random actions (best of interleaved blocks), against one engine job of
   ``--episodes`` episodes run in-process (``LocalBackend(1)``): the base policy, and VLA-Pro
   with the oracle extractor at k=2 (retrieval, annotation, a batched fused forward per chunk).
   Ratio = engine env-steps per second / raw steps per second (the goal is >= 0.8 for the base).
   Jobs and raw blocks alternate ``--repeats`` times and each keeps its best, so other load on
   the machine biases both alike.
2. **Backends.** Wall time of one fixed job list on ``local`` with 1 and 2 workers and on
   ``ray`` (a local instance, 2 CPUs; the records must be identical to the local ones).
3. **Fused forward.** The base policy's forward at batch 1 and 32: plain, factored k=2 (two
   extra matmuls a layer), per-sample k=2 (``activate_batch``) and merged k=2 (the fused weight
   written at activation); best of 300 interleaved trials.
4. **Batching and rounding.** Each episode of the job list run alone (batch 1) against in its
   job's batch: how many outcomes (success, steps) differ.

Needs a trained run (``--root``: the main job's ``vlapro eval --quick --root artifacts/quick``
folder; built with the quick preset if missing). Writes ``docs/results/speed/engine_bench.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402

from vlapro_envs.experiments.results import environment, markdown_table, write_json, write_text  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"


def time_steps(env, actions: np.ndarray) -> float:
    """Seconds per ``env.step`` over ``actions`` (the measure of ``bench_env.py``)."""
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return (time.perf_counter() - t0) / len(actions)


def raw_steps_per_s(task: str, steps: int = 1000, block: int = 250) -> float:
    """Raw Meta-World ``step`` of the task's own Meta-World class (a stock task, or the variant subclass)."""
    from vlapro_envs.env import VLAProTaskEnv

    env = VLAProTaskEnv(task).unwrapped_metaworld  # the Meta-World env itself, set up as bench_env's stock_env
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    env.reset()
    best = min(time_steps(env, actions[i:i + block]) for i in range(0, steps, block))
    env.close()
    return 1.0 / best


def engine_steps_per_s(job) -> tuple[float, list]:
    from vlapro_envs.experiments.engine import run_job

    t0 = time.perf_counter()
    recs = run_job(job)
    wall = time.perf_counter() - t0
    return sum(r.steps for r in recs) / wall, recs


def forward_ratios(run: Path, trials: int = 300) -> dict:
    import torch

    from vlapro_envs.memory.bank import ProceduralMemoryBank
    from vlapro_envs.memory.fusion import attach
    from vlapro_envs.policies.base import load_policy

    torch.set_num_threads(1)
    pol = load_policy(run / "policy").eval()
    merged_pol = copy.deepcopy(pol)  # before anything is attached: a copy would carry the patched layers
    bank = ProceduralMemoryBank.load(run / "bank", module=pol)
    two = {t: w for t, w in zip(bank.tasks[:2], (0.6, 0.4))}
    merged = attach(merged_pol, bank, mode="merged")
    fact = attach(pol, bank)
    out = {}
    for B in (1, 32):
        x, e = torch.randn(B, 39), torch.randn(B, 384)
        best = {"base": np.inf, "factored_k2": np.inf, "per_sample_k2": np.inf, "merged_k2": np.inf}

        def once(name: str, n: int = 20) -> float:
            net = merged_pol if name == "merged_k2" else pol
            if name == "base":
                fact.deactivate()
            elif name == "factored_k2":
                fact.activate(two)
            elif name == "per_sample_k2":
                fact.activate_batch([two] * B)
            else:
                merged.activate(two)
            with torch.no_grad():
                net(x, e)
                t0 = time.perf_counter()
                for _ in range(n):
                    net(x, e)
                dt = (time.perf_counter() - t0) / n
            fact.deactivate()
            merged.deactivate()
            return dt

        for _ in range(trials):
            for name in best:
                best[name] = min(best[name], once(name))
        out[str(B)] = {k: v * 1e6 for k, v in best.items()}
        out[str(B)].update({f"{k}_ratio": v / best["base"] for k, v in best.items() if k != "base"})
    fact.detach()
    merged.detach()
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT / "artifacts" / "quick")
    ap.add_argument("--tasks", default="block-push-behind,block-place-behind")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS / "speed" / "engine_bench")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from vlapro_envs.experiments.engine import Job, LocalBackend, Method, make_backend, run_job, run_jobs

    run = a.root / "seed_0"
    if not (run / "bank" / "bank.json").is_file():
        from vlapro_envs.experiments.pipeline import build

        print(f"no run under {a.root}; building the quick pipeline there", file=sys.stderr)
        build(a.root, train_seeds=[0], quick=True)
    tasks = [t for t in a.tasks.split(",") if t]
    seeds = tuple(range(1000, 1000 + a.episodes))
    rows = []
    for task in tasks:
        jobs = {"base": Job(Method("base"), task, seeds, 0, str(run.resolve())),
                "vlapro[oracle,k=2]": Job(Method("vlapro", extractor="oracle", k=2), task, seeds, 0, str(run.resolve()))}
        run_job(jobs["base"])  # load models and embedder once (the per-process cache)
        best_raw, best = 0.0, {k: 0.0 for k in jobs}
        for _ in range(a.repeats):
            best_raw = max(best_raw, raw_steps_per_s(task))
            for name, job in jobs.items():
                best[name] = max(best[name], engine_steps_per_s(job)[0])
        rows.append({"task": task, "raw_steps_per_s": best_raw,
                     **{f"{k}_steps_per_s": v for k, v in best.items()},
                     **{f"{k}_ratio": v / best_raw for k, v in best.items()}})
    # backends and rounding
    jl = [Job(Method(m, **kw), t, seeds[:10], 0, str(run.resolve()))
          for t in tasks for m, kw in (("base", {}), ("vlapro", {"extractor": "oracle", "k": 2}), ("source_lora", {}))]
    backends = {}
    ref = None
    for name, backend in [("local, 1 worker", LocalBackend(1)), ("local, 2 workers", LocalBackend(2))] + \
            ([] if a.no_ray else [("ray (local, 2 CPUs)", make_backend("ray", workers=2))]):
        t0 = time.perf_counter()
        recs = run_jobs(jl, backend, progress=False)
        backends[name] = {"wall_s": time.perf_counter() - t0,
                          "identical_to_local_1": ref is None or [r.to_dict() for r in recs] == ref}
        if ref is None:
            ref = [r.to_dict() for r in recs]
    diffs = total = 0
    for job in jl:
        together = run_job(job)
        for r in together:
            alone = run_job(Job(job.method, job.task, (r.seed,), job.train_seed, job.run))[0]
            total += 1
            diffs += (alone.success, alone.steps) != (r.success, r.steps)
    fwd = forward_ratios(run)
    result = {"command": "python benchmarks/bench_eval.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "steps": rows, "backends": {"jobs": len(jl), "episodes": sum(len(j.seeds) for j in jl), **backends},
              "rounding": {"episodes": total, "outcome_differs": diffs}, "forward_us": fwd,
              "load_average": os.getloadavg(), "environment": environment()}
    md = ["# Rollout engine benchmark", "", f"`{result['command']}`; load average at the end "
          f"{', '.join(f'{x:.1f}' for x in result['load_average'])} (2 cores).", "",
          "## Evaluation steps/s against raw Meta-World (one core)", "",
          markdown_table(["task", "raw Meta-World steps/s", "base eval steps/s", "ratio", "VLA-Pro k=2 steps/s", "ratio"],
                         [[r["task"], f"{r['raw_steps_per_s']:.0f}", f"{r['base_steps_per_s']:.0f}", f"{r['base_ratio']:.2f}",
                           f"{r['vlapro[oracle,k=2]_steps_per_s']:.0f}", f"{r['vlapro[oracle,k=2]_ratio']:.2f}"] for r in rows]),
          "", f"## Backends ({len(jl)} jobs, {result['backends']['episodes']} episodes)", "",
          markdown_table(["backend", "wall s", "records identical to local, 1 worker"],
                         [[k, f"{v['wall_s']:.1f}", v["identical_to_local_1"]] for k, v in backends.items()]),
          "", "## Fused forward of the base policy (us, best of 300 interleaved trials)", "",
          markdown_table(["batch", "base", "factored k=2", "per-sample k=2", "merged k=2"],
                         [[b, f"{v['base']:.1f}", f"{v['factored_k2']:.1f} ({v['factored_k2_ratio']:.2f}x)",
                           f"{v['per_sample_k2']:.1f} ({v['per_sample_k2_ratio']:.2f}x)",
                           f"{v['merged_k2']:.1f} ({v['merged_k2_ratio']:.2f}x)"] for b, v in fwd.items()]),
          "", "## Batching and rounding", "",
          f"{diffs} of {total} episodes end differently (success or step count) run alone than in their job's batch."]
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(a.out.with_suffix(".json"), result)
    write_text(a.out.with_suffix(".md"), "\n".join(md))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vlapro_envs.experiments.report import save_figure

    fig, ax = plt.subplots(figsize=(6, 3))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["base_ratio"] for r in rows], 0.4, label="base")
    ax.bar(x + 0.2, [r["vlapro[oracle,k=2]_ratio"] for r in rows], 0.4, label="VLA-Pro oracle k=2")
    ax.axhline(0.8, ls="--", color="grey", lw=0.8)
    ax.set_xticks(x, [r["task"] for r in rows])
    ax.set_ylabel("eval steps/s / raw Meta-World steps/s")
    ax.legend(fontsize=7)
    save_figure(fig, a.out.with_suffix(".png"))
    print("\n".join(md))
    return result


if __name__ == "__main__":
    main()
