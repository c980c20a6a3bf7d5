"""Transfer ceiling of every unseen task: its source task's expert run, unchanged, on it.

    python benchmarks/transfer_ceiling.py [--seeds 50] [--tasks a,b] [--workers 1]

For each unseen task U (``vlapro_envs.list_tasks(split="unseen")``) the expert of its declared
source, ``make_expert(U.source_task)``, acts in U's env over seeds 0..N-1 (at most 500 steps,
success = ``info["success"]`` at any step): its success rate is U's transfer ceiling, what a
policy that only replays the source skill reaches. The same is measured for every seen task of
U's family (``by_source``), to show whether the declared source is the best one.

Writes ``benchmarks/results/transfer_ceiling.json`` (with the seeds used) and
``transfer_ceiling.md``, atomically, and prints both tables. With ``--tasks`` the named unseen
tasks' entries replace theirs in an existing JSON; the others are kept (each records its seeds).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    MAX_STEPS, RESULTS, Job, environment, markdown_table, parse_seeds, pct, run_jobs, seed_spec,
    write_json, write_text,
)


def sources_for(task) -> list[str]:
    """The declared source first, then the other seen tasks of the family, by name."""
    import vlapro_envs

    family = [t.name for t in vlapro_envs.list_tasks(family=task.family, split="seen")]
    return [task.source_task] + sorted(n for n in family if n != task.source_task)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50, help="run seeds 0..N-1 (default 50)")
    ap.add_argument("--seed-list", default=None, help="explicit seeds instead, e.g. 3,7,10-12")
    ap.add_argument("--tasks", default=None, help="comma-separated unseen task names (default: all)")
    ap.add_argument("--declared-only", action="store_true", help="skip the other family sources")
    ap.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ap.add_argument("--out", type=Path, default=RESULTS / "transfer_ceiling", help="output path without suffix")
    ap.add_argument("--no-save", action="store_true", help="print only")
    args = ap.parse_args(argv)

    import vlapro_envs

    unseen = vlapro_envs.list_tasks(split="unseen")
    if args.tasks:
        wanted = {vlapro_envs.get_task(n.strip()).name for n in args.tasks.split(",") if n.strip()}
        bad = sorted(n for n in wanted if vlapro_envs.get_task(n).split != "unseen")
        if bad:
            ap.error(f"not unseen tasks: {bad}")
        unseen = [t for t in unseen if t.name in wanted]
    seeds = parse_seeds(args.seeds, args.seed_list)

    jobs = []
    for t in unseen:
        srcs = [t.source_task] if args.declared_only else sources_for(t)
        jobs += [Job(t.name, s, seeds, args.max_steps) for s in srcs]
    t0 = time.perf_counter()
    results = run_jobs(jobs, workers=args.workers, desc="transfer")
    wall = time.perf_counter() - t0

    per_task: dict[str, dict] = {}
    for t in unseen:
        rows = {r.job.policy_task: r.summary() for r in results if r.job.env_task == t.name}
        by_source = {s: {k: v[k] for k in ("successes", "trials", "success_rate", "mean_steps_to_success",
                                            "stage_trace_violations")}
                     for s, v in rows.items()}
        declared = by_source[t.source_task]
        best = max(by_source, key=lambda s: (by_source[s]["success_rate"], s == t.source_task))
        per_task[t.name] = {
            "family": t.family,
            "source_task": t.source_task,
            "source_in_family": vlapro_envs.get_task(t.source_task).family == t.family,
            "ceiling": declared["success_rate"],
            "successes": declared["successes"],
            "trials": declared["trials"],
            "mean_steps_to_success": declared["mean_steps_to_success"],
            "seeds": seed_spec(seeds),
            "best_source": best,
            "best_ceiling": by_source[best]["success_rate"],
            "declared_is_best": by_source[best]["success_rate"] <= declared["success_rate"],
            "by_source": by_source,
        }

    json_path, md_path = args.out.with_suffix(".json"), args.out.with_suffix(".md")
    merged = dict(per_task)
    if args.tasks and json_path.exists() and not args.no_save:
        old = json.loads(json_path.read_text()).get("tasks", {})
        order = [t.name for t in vlapro_envs.list_tasks(split="unseen")]
        merged = {n: per_task.get(n, old.get(n)) for n in order if n in per_task or n in old}

    print(_ceiling_table(per_task))
    print()
    print(_by_source_table(per_task))
    zero = [n for n, v in per_task.items() if v["ceiling"] == 0]
    not_best = [n for n, v in per_task.items() if not v["declared_is_best"]]
    print(f"\n{len(per_task)} unseen tasks, {len(jobs)} (task, source) pairs x {len(seeds)} seeds,"
          f" wall {wall:.0f} s ({args.workers} worker(s)); declared source at 0 %: {zero or 'none'};"
          f" a better source exists: {not_best or 'none'}")

    if not args.no_save:
        doc = {
            "description": "Transfer ceiling: success of the source task's expert, unchanged, on each unseen "
                           "task (env.reset(seed=s), <= max_steps steps, success = info['success'] at any "
                           "step). by_source: the same for every seen task of the family.",
            "seeds": _seed_desc(merged),
            "max_steps": args.max_steps,
            "environment": environment(),
            "last_run": {"tasks": list(per_task), "seeds": seed_spec(seeds), "wall_s": round(wall, 1),
                         "workers": args.workers, "pairs": len(jobs)},
            "tasks": merged,
        }
        write_json(json_path, doc)
        write_text(md_path, "# Transfer ceilings of the unseen tasks\n\n"
                   f"The declared source task's scripted expert, unchanged, on each unseen task. Seeds: "
                   f"{_seed_desc(merged)}; at most {args.max_steps} steps; success = `info[\"success\"]` at any "
                   "step. Produced by `python benchmarks/transfer_ceiling.py`.\n\n"
                   + _ceiling_table(merged) + "\n\n## Every seen task of the family as the source\n\n"
                   "Success of each candidate source's expert on the unseen task; **bold** is the best, "
                   "`*` marks the declared source.\n\n" + _by_source_table(merged) + "\n")
        print(f"wrote {json_path} and {md_path.name}")
    return 0


def _seed_desc(per_task: dict):
    specs = {json.dumps(v["seeds"]) for v in per_task.values()}
    return json.loads(specs.pop()) if len(specs) == 1 else "per task (see tasks.*.seeds)"


def _ceiling_table(per_task: dict) -> str:
    rows = []
    for name, v in per_task.items():
        src = v["source_task"] + ("" if v["source_in_family"] else " (other family)")
        best = "yes" if v["declared_is_best"] else f"no: {v['best_source']} {v['best_ceiling']:.0%}"
        rows.append((name, v["family"], src, f"{v['successes']}/{v['trials']}", pct(v["successes"], v["trials"]),
                     v["mean_steps_to_success"], best))
    return markdown_table(("unseen task", "family", "declared source", "successes", "ceiling",
                           "mean steps to success", "declared is best"), rows)


def _by_source_table(per_task: dict) -> str:
    rows = []
    for name, v in per_task.items():
        top = max(s["success_rate"] for s in v["by_source"].values())
        cells = []
        for src, s in v["by_source"].items():
            cell = f"{src} {s['success_rate']:.0%}" + ("*" if src == v["source_task"] else "")
            cells.append(f"**{cell}**" if s["success_rate"] == top and top > 0 else cell)
        rows.append((name, ", ".join(cells)))
    return markdown_table(("unseen task", "ceiling by source"), rows)


if __name__ == "__main__":
    sys.exit(main())
