"""Visual randomisation, measured: experts under it, frames/s at 224 px against clean, and a frame grid.

    python benchmarks/bench_visual.py [--seeds 50] [--tasks a,b] [--level randomized]
                                      [--render-every 50] [--skip-experts] [--skip-fps]

* **Experts**: every task's scripted expert (``vlapro_envs.experts.make_expert``) runs each seed
  twice, on the clean env and on the randomised one (``render_mode="rgb_array"``, a frame rendered
  at reset and every ``--render-every`` steps, so the randomised scene is really drawn); at most
  500 steps, success if ``info["success"]`` holds at any step. Besides both success rates it
  records whether the two runs of each seed took the same number of steps to the same outcome
  (they must: the option edits only what is drawn).
* **Frames/s**: ``obs_mode="pixels"`` at 224x224, clean and randomised envs stepped in interleaved
  blocks on one thread; each keeps its best block (robust to other load on a shared machine), and
  the ratio is measured in the same run. The 1-minute load average is recorded beside it.
* **Grid**: clean and randomised first frames of a few tasks, ``docs/results/visual/visual_grid.png``.

Writes ``docs/results/visual/visual.json`` and ``docs/visual.md`` (atomically, after every task, so an
interrupted run leaves its partial results), and the PNG. Exits 1 if a task's expert is under
95 % randomised or a seed's two runs differ.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = DOCS / "results"
GRID_TASKS = ("pick-place", "drawer-open", "door-open", "shelf-place", "assembly", "sweep-into")
PASS_RATE = 0.95
MAX_STEPS = 500


def _write(path: Path, text: str | bytes) -> None:
    from vlapro_envs.storage import atomic_write_bytes

    atomic_write_bytes(path, text.encode() if isinstance(text, str) else text)


def episode(env, expert, seed: int, render_every: int | None) -> tuple[bool, int]:
    """(success, steps run): stops at the first success or at ``MAX_STEPS``."""
    if callable(getattr(expert, "reset", None)):
        expert.reset()
    obs, _ = env.reset(seed=seed)
    if render_every:
        env.render()
    for t in range(1, MAX_STEPS + 1):
        obs, _, terminated, truncated, info = env.step(expert(obs))
        if render_every and t % render_every == 0:
            env.render()
        if info["success"]:
            return True, t
        if terminated or truncated:
            break
    return False, t


def bench_experts(tasks, seeds, level, render_every, out, on_task) -> None:
    import gymnasium as gym
    from tqdm import tqdm

    from vlapro_envs.experts import make_expert

    with tqdm(total=len(tasks) * len(seeds), desc="experts clean+randomised", unit="seed", file=sys.stderr) as bar:
        for task in tasks:
            t0 = time.perf_counter()
            clean = gym.make(f"VLAPro/{task}-v0", max_episode_steps=MAX_STEPS)
            rand = gym.make(f"VLAPro/{task}-v0", max_episode_steps=MAX_STEPS, render_mode="rgb_array", visual=level)
            rows = []
            for seed in seeds:
                a = episode(clean, make_expert(task), seed, None)
                b = episode(rand, make_expert(task), seed, render_every)
                rows.append((seed, a, b))
                bar.update(1)
            clean.close(), rand.close()
            out["tasks"][task] = {
                "trials": len(rows),
                "clean_successes": sum(a[0] for _, a, _ in rows),
                "randomized_successes": sum(b[0] for _, _, b in rows),
                "same_outcome_and_steps": sum(a == b for _, a, b in rows),
                "differing_seeds": [s for s, a, b in rows if a != b],
                "failed_seeds_randomized": [s for s, _, b in rows if not b[0]],
                "wall_s": round(time.perf_counter() - t0, 1),
            }
            on_task()


def bench_fps(level: str, steps: int, block: int) -> dict:
    import gymnasium as gym

    envs = {name: gym.make("VLAPro/pick-place-v0", obs_mode="pixels", width=224, height=224, visual=vis).unwrapped
            for name, vis in (("clean", None), ("randomized", level))}
    for env in envs.values():
        env.reset(seed=0)
        env.step(np.zeros(4))  # GL context made
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 4))
    best = {name: 0.0 for name in envs}
    for start in range(0, steps, block):
        for name, env in envs.items():
            t0 = time.perf_counter()
            for a in actions[start:start + block]:
                env.step(a)
            best[name] = max(best[name], len(actions[start:start + block]) / (time.perf_counter() - t0))
    for env in envs.values():
        env.close()
    return {"clean_fps": round(best["clean"], 1), "randomized_fps": round(best["randomized"], 1),
            "ratio": round(best["randomized"] / best["clean"], 3), "steps": steps, "block": block,
            "loadavg_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
            "mujoco_gl": os.environ.get("MUJOCO_GL") or "unset (renderer's default: egl headless)"}


def grid(level: str, path: Path) -> None:
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [("clean", None, 0), (f"{level}, seed 0", level, 0), (f"{level}, seed 1", level, 1),
            (f"{level}, seed 2", level, 2), ("high, seed 3", "high", 3)]
    fig, axes = plt.subplots(len(GRID_TASKS), len(cols), figsize=(2.2 * len(cols), 2.2 * len(GRID_TASKS)))
    for i, task in enumerate(GRID_TASKS):
        for j, (label, vis, seed) in enumerate(cols):
            env = gym.make(f"VLAPro/{task}-v0", obs_mode="pixels", width=224, height=224, visual=vis)
            frame, _ = env.reset(seed=seed)
            env.close()
            ax = axes[i, j]
            ax.imshow(frame)
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(label, fontsize=9)
            if j == 0:
                ax.set_ylabel(task, fontsize=9)
    fig.suptitle("vlapro_envs.visual: clean vs randomised first frames (corner2, 224 px)", fontsize=10)
    fig.tight_layout()
    from vlapro_envs.experiments.report import save_figure

    save_figure(fig, path, dpi=80)


def markdown(out: dict) -> str:
    lines = ["# Visual randomisation: experts, frames/s, look", "",
             f"Produced by `{out['command']}`. Option: `visual={out['level']!r}` "
             f"({out['config']}). Grid: [visual_grid.png](results/visual/visual_grid.png).", ""]
    fps = out.get("fps")
    if fps:
        lines += ["## Frames/s at 224x224 (`obs_mode=\"pixels\"`, env step + frame, one thread)", "",
                  "| clean | randomised | ratio | load average (1 min) | CPUs |", "|---|---|---|---|---|",
                  f"| {fps['clean_fps']} | {fps['randomized_fps']} | {fps['ratio']} | {fps['loadavg_1min']} | {fps['cpus']} |", ""]
    tasks = out["tasks"]
    if tasks:
        trials = sum(t["trials"] for t in tasks.values())
        same = sum(t["same_outcome_and_steps"] for t in tasks.values())
        low = [k for k, t in tasks.items() if t["randomized_successes"] < PASS_RATE * t["trials"]]
        lines += ["## Scripted experts, clean vs randomised (same seeds)", "",
                  f"{len(tasks)} tasks, {trials} seeds in all ({'complete' if out.get('complete') else 'partial: run in progress or interrupted'}). "
                  f"Same outcome in the same number of steps on both: {same}/{trials}. "
                  f"Tasks under {PASS_RATE:.0%} randomised: {', '.join(low) if low else 'none'}.", "",
                  "| task | clean | randomised | same outcome and steps | failed seeds (randomised) |", "|---|---|---|---|---|"]
        for name, t in sorted(tasks.items()):
            n = t["trials"]
            lines.append(f"| {name} | {t['clean_successes']}/{n} | {t['randomized_successes']}/{n} | "
                         f"{t['same_outcome_and_steps']}/{n} | {t['failed_seeds_randomized'] or ''} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--tasks", default=None, help="comma-separated task names (default: every task)")
    p.add_argument("--level", default="randomized")
    p.add_argument("--render-every", type=int, default=50)
    p.add_argument("--fps-steps", type=int, default=400)
    p.add_argument("--skip-experts", action="store_true")
    p.add_argument("--skip-fps", action="store_true")
    p.add_argument("--skip-grid", action="store_true")
    args = p.parse_args(argv)
    warnings.filterwarnings("ignore")
    import vlapro_envs
    from vlapro_envs.visual import describe

    tasks = args.tasks.split(",") if args.tasks else [t.name for t in vlapro_envs.list_tasks()]
    out = {"command": "python benchmarks/bench_visual.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "level": args.level, "config": describe(args.level), "seeds": f"0..{args.seeds - 1}", "tasks": {}}
    json_path, md_path = RESULTS / "visual" / "visual.json", DOCS / "visual.md"

    def save() -> None:
        _write(json_path, json.dumps(out, indent=1))
        _write(md_path, markdown(out))

    if not args.skip_grid:
        grid(args.level, RESULTS / "visual" / "visual_grid.png")
    if not args.skip_fps:
        out["fps"] = bench_fps(args.level, args.fps_steps, block=25)
        print(json.dumps(out["fps"]))
        save()
    if not args.skip_experts:
        bench_experts(tasks, list(range(args.seeds)), args.level, args.render_every, out, save)
    out["complete"] = True
    save()
    print(markdown(out))
    bad = [k for k, t in out["tasks"].items()
           if t["randomized_successes"] < PASS_RATE * t["trials"] or t["differing_seeds"]]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
