"""Transfer ceiling of every unseen task: its source task's expert run, unchanged, on it.

    python benchmarks/transfer_ceiling.py [--seeds 50] [--tasks a,b] [--workers 1]

For each unseen task U (``vlapro_envs.list_tasks(split="unseen")``) the expert of its declared
source, ``make_expert(U.source_task)``, acts in U's env over seeds 0..N-1 (at most 500 steps,
success = ``info["success"]`` at any step): its success rate is U's transfer ceiling, what a
policy that only replays the source skill reaches. The same is measured for every seen task of
U's family (``by_source``), to show whether the declared source is the best one.

Writes ``docs/results/transfer_ceiling/transfer_ceiling.json`` (with the seeds used) and
``transfer_ceiling.md``, atomically, and prints both tables. With ``--tasks`` the named unseen
tasks' entries replace theirs in an existing JSON; the others are kept (each records its seeds).

    python benchmarks/transfer_ceiling.py --track paper [--seeds 30]

A track's unseen tasks instead (:mod:`vlapro_envs.tracks`): for each, the expert of its declared
source, of the two next memories by eq. 4 score at its defining stage (the runners-up a
retrieval error would pick) and of the seen tasks holding the base's habit; written to
``docs/results/transfer_ceiling/transfer_ceiling_<track>.{json,md,png}`` with each source's eq. 4 score.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from vlapro_envs.experiments.expert_runs import MAX_STEPS, expert_job, run_expert_jobs
from vlapro_envs.experiments.results import (environment, markdown_table, parse_seeds, pct, seed_spec, write_json,
                                             write_png, write_text)

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def sources_for(task) -> list[str]:
    """The declared source first, then the other seen tasks of the family, by name."""
    import vlapro_envs

    family = [t.name for t in vlapro_envs.list_tasks(family=task.family, split="seen")]
    return [task.source_task] + sorted(n for n in family if n != task.source_task)





def track_sources(track, task: str) -> tuple[list[str], dict]:
    """Declared source, the two best other memories (eq. 4, exact-match fields), the habit holders."""
    import vlapro_envs
    from vlapro_envs.tracks import pair_check

    tasks = {t.name: t for t in vlapro_envs.list_tasks()}
    p = track.pair(task)
    c = pair_check(tasks[task], p.stage, [tasks[m] for m in track.memories], [tasks[s] for s in track.seen],
                   source=p.source)
    runners = [n for n in c.scores if n != p.source][:2]
    srcs = list(dict.fromkeys([p.source, *runners, *c.habit_holders]))
    role = {s: ("declared" if s == p.source else "habit" if s in c.habit_holders else "runner-up") for s in srcs}
    return srcs, {"check": c, "role": role}


def run_track(args) -> int:
    import vlapro_envs  # noqa: F401  (registers the ids)
    from vlapro_envs.tracks import get_track

    track = get_track(args.track)
    seeds = parse_seeds(args.seeds, args.seed_list)
    plan = {t: track_sources(track, t) for t in track.unseen_tasks}
    jobs = [expert_job(t, s, seeds, args.max_steps) for t, (srcs, _) in plan.items() for s in srcs]
    t0 = time.perf_counter()
    results = run_expert_jobs(jobs, workers=args.workers, desc=f"transfer ({track.name} track)")
    wall = time.perf_counter() - t0
    per_task = {}
    for t, (srcs, info) in plan.items():
        c, role = info["check"], info["role"]
        rows = {r["policy_task"]: r for r in results if r["env_task"] == t}
        per_task[t] = {
            "source": track.source_of(t), "stage": c.stage, "query": c.query.to_dict(), "margin": c.margin,
            "habit": list(c.habit) if c.habit else None,
            "ceiling": rows[track.source_of(t)]["success_rate"],
            "by_source": {s: {"role": role[s], "eq4_score": c.scores[s], "success_rate": rows[s]["success_rate"],
                              "successes": rows[s]["successes"], "trials": rows[s]["trials"]} for s in srcs},
        }
    mean = sum(v["ceiling"] for v in per_task.values()) / len(per_task)
    habit = [max((b["success_rate"] for b in v["by_source"].values() if b["role"] == "habit"), default=None)
             for v in per_task.values()]
    table = _track_table(per_task)
    print(table)
    print(f"\n{len(per_task)} unseen tasks, {len(jobs)} pairs x {len(seeds)} seeds, wall {wall:.0f} s; "
          f"mean declared-source ceiling {mean:.2f}")
    if args.no_save:
        return 0
    out = RESULTS / "transfer_ceiling" / f"transfer_ceiling_{track.name}"
    doc = {"description": f"Transfer ceilings of the {track.name} track's unseen tasks: each source's scripted "
                          "expert, unchanged, on the unseen task (success = info['success'] at any step).",
           "track": track.to_dict(), "seeds": seed_spec(seeds), "max_steps": args.max_steps,
           "environment": environment(), "wall_s": round(wall, 1), "mean_ceiling": mean,
           "mean_best_habit_expert": (sum(h for h in habit if h is not None) / max(1, sum(h is not None for h in habit))),
           "tasks": per_task}
    write_json(out.with_suffix(".json"), doc)
    write_text(out.with_suffix(".md"),
               f"# Transfer ceilings, {track.name} track\n\nFor each unseen task of the `{track.name}` track "
               "(`vlapro_envs/data/tracks.json`), the scripted expert of each candidate source, unchanged, on the "
               f"unseen task: seeds {seed_spec(seeds)}, at most {args.max_steps} steps. *declared*: the track's "
               "source (the unique eq. 4 top-1 at the defining stage); *runner-up*: the next memories by eq. 4 "
               "score (exact-match fields); *habit*: seen tasks holding the base's dominant habit for the "
               f"stage's action. Mean declared-source ceiling: **{mean:.2f}**. Produced by "
               f"`python benchmarks/transfer_ceiling.py --track {track.name} --seeds {len(seeds)}`.\n\n"
               + table + "\n\n![ceilings](" + out.with_suffix(".png").name + ")\n")
    _track_plot(per_task, out.with_suffix(".png"), track.name)
    print(f"wrote {out.with_suffix('.json')}, .md and .png")
    return 0


def _track_table(per_task: dict) -> str:
    rows = []
    for t, v in per_task.items():
        cells = [f"{s} ({b['role']}, s={b['eq4_score']:.2f}) {b['success_rate']:.0%}" for s, b in v["by_source"].items()]
        rows.append((t, v["stage"], v["source"], f"{v['margin']:.2f}", " / ".join(v["habit"] or []),
                     f"{v['ceiling']:.0%}", "; ".join(cells[1:])))
    return markdown_table(("unseen task", "defining stage", "declared source", "eq. 4 margin", "seen habit",
                           "ceiling", "other sources"), rows)


def _track_plot(per_task: dict, path: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(per_task)
    roles = ("declared", "runner-up", "habit")
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(tasks)), 3.6))
    width = 0.27
    for i, role in enumerate(roles):
        vals = [max((b["success_rate"] for b in per_task[t]["by_source"].values() if b["role"] == role), default=0.0)
                for t in tasks]
        ax.bar([j + (i - 1) * width for j in range(len(tasks))], vals, width, label=f"best {role} source")
    ax.set_xticks(range(len(tasks)), tasks, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("source expert success")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"Transfer ceilings, {name} track")
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_png(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50, help="run seeds 0..N-1 (default 50)")
    ap.add_argument("--seed-list", default=None, help="explicit seeds instead, e.g. 3,7,10-12")
    ap.add_argument("--tasks", default=None, help="comma-separated unseen task names (default: all)")
    ap.add_argument("--declared-only", action="store_true", help="skip the other family sources")
    ap.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ap.add_argument("--out", type=Path, default=RESULTS / "transfer_ceiling" / "transfer_ceiling", help="output path without suffix")
    ap.add_argument("--no-save", action="store_true", help="print only")
    ap.add_argument("--track", default=None, help="a track of data/tracks.json (e.g. paper): its unseen tasks, to docs/")
    args = ap.parse_args(argv)
    if args.track:
        return run_track(args)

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
        jobs += [expert_job(t.name, s, seeds, args.max_steps) for s in srcs]
    t0 = time.perf_counter()
    results = run_expert_jobs(jobs, workers=args.workers, desc="transfer")
    wall = time.perf_counter() - t0

    per_task: dict[str, dict] = {}
    for t in unseen:
        rows = {r["policy_task"]: r for r in results if r["env_task"] == t.name}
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
