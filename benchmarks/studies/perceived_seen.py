"""Does the base policy keep its success on the *seen* tasks when the object and goal come from the frames? (issue 37)

    python benchmarks/studies/perceived_seen.py --root artifacts/quick --seeds 0,1,2 --trials 10 \
        [--conditions "true state,perceived clean,pixel clean"] [--workers 2] [--dir docs/results/perceived_state/seen]

Table 1 runs on unseen tasks only; issue 37's goal (the state base on perceived state keeps at least
85 % of its true-state success) names the seen tasks too. This runs the base policy (backbone +
base LoRA, the task's own instruction) of each training seed's quick paper-track run on the track's
twelve seen tasks, one engine job per (condition, task, training seed) over the same episode seeds,
under :data:`CONDITIONS`:

- ``true state``: the runs trained on the simulator's state, acting on it (privileged: the object and
  goal are the simulator's; the reference);
- ``perceived clean`` / ``perceived randomized``: the same runs acting on the shipped backbone's
  reading of each RGB-D frame (object and goal; the object's quaternion and the second object stay
  the simulator's, privileged), clean or under ``visual="randomized"``;
- ``pixel clean`` / ``pixel randomized``: the runs trained on demos the backbone perceived
  (``vlapro eval --train-on perceived``), acting on its readings with nothing privileged.

The runs are the table-1 commands' (build them first: ``vlapro eval --quick --track paper --root
artifacts/quick --seeds 0,1,2 ...`` for the state runs, the same with ``--perception default
--train-on perceived`` for the pixel runs); the jobs are checkpointed with table 1's
(``<root>/eval/checkpoint``), so an interrupted run resumes. Writes ``perceived_seen.{json,md}`` and the
aggregate, gain and profile PNGs into ``--dir``: rliable's aggregates per condition (each a row, the
difference to ``true state`` with its CI), the per-task cells, and each condition's ratio to the true
state's success (the goal's number).
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
import time
from pathlib import Path

from vlapro_envs.experiments.cliargs import int_list, nonneg_int, pos_int
from vlapro_envs.experiments.engine import Job, Method, make_backend, run_jobs
from vlapro_envs.experiments.eval_config import EvalConfig
from vlapro_envs.experiments.report import format_markdown, summarize_records, write_report
from vlapro_envs.tracks import list_tracks

CONDITIONS = {
    "true state": {"runs": "state", "perception": None, "visual": None},
    "perceived clean": {"runs": "state", "perception": "default", "visual": None},
    "perceived randomized": {"runs": "state", "perception": "default", "visual": "randomized"},
    "pixel clean": {"runs": "perceived", "perception": "default", "visual": None},
    "pixel randomized": {"runs": "perceived", "perception": "default", "visual": "randomized"},
}
"""Condition -> which runs (``state``: trained on the simulator's state; ``perceived``: on perceived demos),
the job's ``perception`` option and the envs' ``visual=``."""


def _config(cond: dict, seeds: tuple[int, ...]) -> EvalConfig:
    return EvalConfig(quick=True, track="paper", train_seeds=seeds, perception=cond["perception"], visual=cond["visual"],
                      train_on="perceived" if cond["runs"] == "perceived" else "state")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="artifacts/quick", help="the table-1 root holding seed_<s>/ and perceived/seed_<s>/")
    ap.add_argument("--seeds", type=int_list, default=(0, 1, 2), help="training seeds (comma-separated)")
    ap.add_argument("--trials", type=pos_int, default=10, help="episodes per (condition, task, training seed)")
    ap.add_argument("--eval-seed", type=nonneg_int, default=1000, help="first episode seed (table 1's)")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help=f"comma-separated, of {list(CONDITIONS)}")
    ap.add_argument("--workers", type=pos_int, default=2)
    ap.add_argument("--dir", default="docs/results/perceived_state/seen")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    seeds = args.seeds
    conditions = [c.strip() for c in args.conditions.split(",")]
    unknown = [c for c in conditions if c not in CONDITIONS]
    if unknown or "true state" not in conditions:
        raise SystemExit(f"--conditions: {unknown or 'true state missing'}; allowed: {list(CONDITIONS)} "
                         "('true state' is the reference and must be one of them)")
    root = Path(args.root)
    tasks = list(list_tracks()["paper"].seen)
    episode_seeds = tuple(range(args.eval_seed, args.eval_seed + args.trials))
    jobs, observed = {}, {}
    for name in conditions:
        cond = CONDITIONS[name]
        config = _config(cond, seeds)
        observed[name] = config.observations + ("" if cond["visual"] is None else f"; visual={cond['visual']!r}")
        folder = root / config.perceived_runs if cond["runs"] == "perceived" else root
        jobs[name] = []
        for s in seeds:
            run = folder / f"seed_{s}"
            if not (run / "policy").is_dir():
                flags = " --perception default --train-on perceived" if cond["runs"] == "perceived" else ""
                raise SystemExit(f"{run}: no trained run; build it with `vlapro eval --quick --track paper --root {root} "
                                 f"--seeds {','.join(map(str, seeds))} --methods base --trials 1{flags}` (or the table-1 command)")
            jobs[name] += [Job(Method("base"), t, episode_seeds, s, str(run.resolve()), config.max_steps,
                               env_kwargs=config.job_env_kwargs,
                               options=(("embedder", config.instruction_embedder),) + config.job_perception)
                           for t in tasks]
    t0 = time.perf_counter()
    backend = make_backend("local", workers=args.workers)
    records, stats = [], {"jobs": 0, "resumed": 0, "run": 0}
    for name in conditions:  # one engine call per condition: its records are relabelled with the condition's name
        st: dict = {}
        got = run_jobs(jobs[name], backend, checkpoint_dir=root / "eval" / "checkpoint", progress=not args.no_progress,
                       desc=f"seen tasks, {name}", stats=st)
        records += [dataclasses.replace(r, method=name) for r in got]
        for k in stats:
            stats[k] += int(st.get(k, 0))
    summary = summarize_records(records, conditions, tasks, baseline="true state", reps=2000,
                                labels={n: observed[n] for n in conditions})
    mean = {n: summary["aggregates"][n]["mean"] for n in conditions}
    ratio = {n: (mean[n] / mean["true state"] if mean["true state"] else None) for n in conditions if n != "true state"}
    command = "python benchmarks/studies/perceived_seen.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    result = {"question": "Does the base policy keep its success on the paper track's seen tasks when the object and goal "
                          "are read from each RGB-D frame by the shipped backbone (issue 37's 85 % goal, seen half)?",
              "command": command, "tasks": tasks, "training_seeds": list(seeds), "eval_seeds": list(episode_seeds),
              "observations": observed, "ratio_to_true_state": ratio, "engine": stats,
              "wall_s": time.perf_counter() - t0, "records": [r.to_dict() for r in records]}
    lines = ["| condition | what it observes | success | ratio to true state (goal >= 0.85) |", "|---|---|---|---|"]
    for n in conditions:
        lines.append(f"| {n} | {observed[n]} | {mean[n]:.2f} | {'reference' if n == 'true state' else f'{ratio[n]:.2f}'} |")
    md = (f"Command: `{command}`\n\nThe base policy of each training seed ({list(seeds)}) on the paper track's "
          f"{len(tasks)} seen tasks, {args.trials} episodes per task, condition and training seed (seeds "
          f"{episode_seeds[0]}..{episode_seeds[-1]}); {stats.get('jobs')} jobs, {stats.get('resumed', 0)} resumed; "
          f"{result['wall_s']:.0f} s on {args.workers} workers.\n\n" + "\n".join(lines) + "\n\n"
          + format_markdown(summary))
    written = write_report(summary, args.dir, "perceived_seen", title="The base on seen tasks: true, perceived and pixel "
                           "observations", extra=result, markdown=md)
    print(md)
    print(f"written to {args.dir}: {', '.join(written)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
