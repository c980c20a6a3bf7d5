"""Success of every task's scripted expert (``vlapro_envs.experts.make_expert``) over seeds.

    python benchmarks/bench_experts.py [--seeds 50] [--tasks a,b] [--workers 1]

Each episode: ``env.reset(seed=s)`` for s in 0..N-1, at most 500 steps, success if
``info["success"]`` holds at any step (the episode stops there). Also checks the stage trace
invariant (stage starts at 0, moves by at most +1 per step, is the last stage at success).

For the tasks with an expert of their own (``vlapro_envs.experts.IMPROVED``) it also runs
Meta-World's scripted policy on the same seeds, as the before/after baseline (``--no-baseline``
skips it).

Writes ``docs/results/experts/experts.json`` (per task: expert kind, successes, trials, seeds,
mean steps to success, failed seeds, stage-trace violations, Meta-World's policy's score) and
``experts.md``, atomically. With ``--tasks``
the named tasks' entries replace theirs in an existing JSON and the others are kept (each entry
records its own seeds). Prints the table; exits 1 if any task is under 95 %.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from vlapro_envs.experiments.expert_runs import MAX_STEPS, expert_job, run_expert_jobs
from vlapro_envs.experiments.results import (environment, markdown_table, parse_seeds, pct, seed_spec, write_json,
                                             write_text)

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
PASS_RATE = 0.95


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50, help="run seeds 0..N-1 (default 50)")
    ap.add_argument("--seed-list", default=None, help="explicit seeds instead, e.g. 3,7,10-12")
    ap.add_argument("--tasks", default=None, help="comma-separated task names (default: all)")
    ap.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ap.add_argument("--out", type=Path, default=RESULTS / "experts" / "experts", help="output path without suffix")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip running Meta-World's own policy on the tasks that have an expert of their own")
    ap.add_argument("--no-save", action="store_true", help="print only")
    args = ap.parse_args(argv)

    import vlapro_envs
    from vlapro_envs.experts import IMPROVED

    names = [t.name for t in vlapro_envs.list_tasks()]
    if args.tasks:
        wanted = [n.strip() for n in args.tasks.split(",") if n.strip()]
        names = [vlapro_envs.get_task(n).name for n in wanted]
    seeds = parse_seeds(args.seeds, args.seed_list)

    t0 = time.perf_counter()
    jobs = [expert_job(n, n, seeds, args.max_steps) for n in names]
    if not args.no_baseline:
        jobs += [expert_job(n, n, seeds, args.max_steps, metaworld=True) for n in names if n in IMPROVED]
    results = list(zip(jobs, run_expert_jobs(jobs, workers=args.workers, desc="experts")))
    wall = time.perf_counter() - t0

    per_task: dict[str, dict] = {}
    for job, s in results:
        if job.method.param("policy") == "metaworld":
            continue
        per_task[job.task] = {"expert": _kind(job.task)}
        per_task[job.task].update({k: s[k] for k in (
            "successes", "trials", "success_rate", "seeds", "mean_steps_to_success", "failed_seeds",
            "stage_trace_violations", "wall_s")})
    for job, s in results:
        if job.method.param("policy") == "metaworld":
            per_task[job.task]["metaworld_policy"] = {k: s[k] for k in (
                "successes", "trials", "success_rate", "mean_steps_to_success", "failed_seeds")}

    json_path, md_path = args.out.with_suffix(".json"), args.out.with_suffix(".md")
    merged = dict(per_task)
    if args.tasks and json_path.exists() and not args.no_save:
        old = json.loads(json_path.read_text()).get("tasks", {})
        merged = {n: (per_task[n] if n in per_task else old[n]) for n in
                  [t.name for t in vlapro_envs.list_tasks()] if n in per_task or n in old}

    table = _table(per_task)
    print(table)
    below = [n for n, v in per_task.items() if v["success_rate"] < PASS_RATE]
    bad_trace = [n for n, v in per_task.items() if v["stage_trace_violations"]]
    tot_s = sum(v["successes"] for v in per_task.values())
    tot_n = sum(v["trials"] for v in per_task.values())
    print(f"\n{len(per_task)} tasks, {tot_s}/{tot_n} episodes successful, wall {wall:.0f} s"
          f" ({args.workers} worker(s)); under {PASS_RATE:.0%}: {below or 'none'};"
          f" stage-trace violations: {bad_trace or 'none'}")

    if not args.no_save:
        doc = {
            "description": "Scripted expert success per task: env.reset(seed=s), <= max_steps steps, "
                           "success = info['success'] at any step.",
            "seeds": _seed_desc(merged),
            "max_steps": args.max_steps,
            "pass_rate": PASS_RATE,
            "environment": environment(),
            "last_run": {"tasks": list(per_task), "seeds": seed_spec(seeds), "wall_s": round(wall, 1),
                         "workers": args.workers},
            "tasks": merged,
        }
        write_json(json_path, doc)
        m_below = [n for n, v in merged.items() if v["success_rate"] < PASS_RATE]
        write_text(md_path, "# Scripted expert success\n\n"
                   f"Seeds: {_seed_desc(merged)}; at most {args.max_steps} steps; success = "
                   "`info[\"success\"]` at any step. Produced by `python benchmarks/bench_experts.py`. "
                   "*expert*: `own` = a policy of `vlapro_envs/experts.py` (the tasks where Meta-World's "
                   "policy, whose score is the last column, is under 95 %), `Meta-World` = its scripted "
                   "policy, `RelativeTargetExpert` = the base task's expert aimed at the variant's true "
                   "target.\n\n"
                   + _table(merged) + f"\n\nUnder {PASS_RATE:.0%}: {', '.join(m_below) or 'none'}.\n")
        print(f"wrote {json_path.relative_to(Path.cwd()) if json_path.is_relative_to(Path.cwd()) else json_path}"
              f" and {md_path.name}")
    return 1 if below else 0


def _kind(task: str) -> str:
    """``own`` (a policy of experts.py), ``Meta-World`` (its scripted policy) or the class name."""
    from vlapro_envs.experts import IMPROVED, MetaWorldExpert, make_expert

    if task in IMPROVED:
        return "own"
    cls = type(make_expert(task))
    return "Meta-World" if cls is MetaWorldExpert else cls.__name__


def _seed_desc(per_task: dict) -> str | list:
    specs = {json.dumps(v["seeds"]) for v in per_task.values()}
    return json.loads(specs.pop()) if len(specs) == 1 else "per task (see tasks.*.seeds)"


def _table(per_task: dict) -> str:
    rows = []
    for name, v in per_task.items():
        flag = "" if v["success_rate"] >= PASS_RATE else " ✗"
        trace = "ok" if not v["stage_trace_violations"] else f"{len(v['stage_trace_violations'])} bad"
        mw = v.get("metaworld_policy")
        before = f"{mw['successes']}/{mw['trials']}" if mw else ""
        rows.append((name, v.get("expert", ""), f"{v['successes']}/{v['trials']}",
                     pct(v["successes"], v["trials"]) + flag, v["mean_steps_to_success"], trace, before))
    return markdown_table(("task", "expert", "successes", "rate", "mean steps to success", "stage trace",
                           "Meta-World's policy"), rows)


if __name__ == "__main__":
    sys.exit(main())
