"""Bimanual family benchmark: expert success per task, step cost against one-arm Meta-World, pixel frames/s.

Measures, in one run on one machine:

* the scripted experts (``vlapro_envs.bimanual.make_expert``) on every bimanual task over seeds
  ``0..N-1`` (an episode succeeds when ``info["success"]`` holds at some step within 500), with
  the per-arm stage traces checked (start at 0, never go back, last stage on success);
* the cost of one env step, replayed from the same random actions in interleaved blocks (best
  block of several repeats): the bimanual Gymnasium view and PettingZoo parallel env against a
  stock single-arm Meta-World ``pick-place-v3`` step and the suite's ``VLAPro/pick-place-v0``;
* frames/s of ``render()`` at 224x224 (the bimanual scene and, for reference, one arm);
* SuperSuit -> SB3 PPO with one policy shared by both arms: the episode return over training.

Writes ``docs/results/bimanual/bimanual.json``, the tables into ``docs/bimanual.md`` (between its
``bench`` markers) and ``docs/results/bimanual/bimanual.png``; every file is written to a temporary name, then
renamed.

Usage: ``python benchmarks/bench_bimanual.py [--seeds 50] [--steps 400] [--repeats 5] [--frames 300] [--ppo-steps 20000]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vlapro_envs.experiments.results import write_json, write_text  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"

import gymnasium as gym  # noqa: E402

import vlapro_envs  # noqa: E402,F401
from vlapro_envs.bimanual import AGENTS, list_bimanual_tasks, make_expert, parallel_env  # noqa: E402
from vlapro_envs.bimanual.catalog import arm_view  # noqa: E402
from vlapro_envs.bimanual.gym_env import BimanualGymEnv  # noqa: E402
from vlapro_envs.env import VLAProTaskEnv  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs"
BEGIN, END = "<!-- bench:begin (written by benchmarks/bench_bimanual.py) -->", "<!-- bench:end -->"
STEP_GOAL, FPS_GOAL, SUCCESS_GOAL = 2.2, 50.0, 0.95


def bench_experts(seeds: list[int]) -> list[dict]:
    rows = []
    tasks = list_bimanual_tasks()
    bar = tqdm(total=len(tasks) * len(seeds), desc="expert episodes", unit="ep")
    for task in tasks:
        env = gym.make(task.env_id)
        expert = make_expert(task.name)
        specs = {side: arm_view(task.name, side) for side in AGENTS}
        wins, steps, bad_traces, failed = 0, [], [], []
        t0 = time.perf_counter()
        for seed in seeds:
            expert.reset()
            obs, info = env.reset(seed=seed)
            last = {side: 0 for side in AGENTS}
            ok_trace, success = True, False
            for t in range(1, 501):
                obs, _, terminated, truncated, info = env.step(expert(obs))
                for side in AGENTS:
                    s = info["arms"][side]["stage"]
                    ok_trace &= s >= last[side]
                    last[side] = s
                if info["success"]:
                    success = True
                    ok_trace &= all(last[side] == specs[side].num_stages - 1 for side in AGENTS)
                    steps.append(t)
                    break
                if terminated or truncated:
                    break
            wins += success
            if not success:
                failed.append(seed)
            if not ok_trace:
                bad_traces.append(seed)
            bar.update(1)
        env.close()
        rows.append({"task": task.name, "split": task.split, "successes": wins, "trials": len(seeds),
                     "rate": wins / len(seeds), "mean_steps": float(np.mean(steps)) if steps else None,
                     "failed_seeds": failed, "trace_violations": bad_traces, "wall_s": time.perf_counter() - t0})
    bar.close()
    return rows


def _stock_pick_place():
    from metaworld.env_dict import ENV_CLS_MAP

    mw = ENV_CLS_MAP["pick-place-v3"]()
    mw._partially_observable = False
    mw.__dict__.pop("sawyer_observation_space", None)
    mw._set_task_called = True
    mw._freeze_rand_vec = False
    mw.max_path_length = 10**9
    mw.reset()
    return mw


def bench_steps(task: str, steps: int, repeats: int, block: int) -> dict:
    rng = np.random.default_rng(0)
    one = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    two = rng.uniform(-1, 1, (steps, 8)).astype(np.float32)
    stock, ours = _stock_pick_place(), VLAProTaskEnv("pick-place")
    bim, par = BimanualGymEnv(task), parallel_env(task, max_cycles=10**9)
    dicts = [{"left": a[:4], "right": a[4:]} for a in two]
    runs = {
        "metaworld_one_arm": (stock, one, lambda e: e.reset()),
        "suite_one_arm": (ours, one, lambda e: e.reset(seed=0)),
        "bimanual_gym": (bim, two, lambda e: e.reset(seed=0)),
        "bimanual_parallel": (par, dicts, lambda e: e.reset(seed=0)),
    }
    import mujoco

    class _Physics:  # MuJoCo alone, as both envs call it per step: 5 substeps, then a forward pass
        def __init__(self, model, data) -> None:
            self.model, self.data = model, data

        def step(self, _action) -> None:
            mujoco.mj_step(self.model, self.data, nstep=5)
            mujoco.mj_forward(self.model, self.data)

        def close(self) -> None:
            pass

    runs["physics_one_arm"] = (_Physics(stock.model, stock.data), one, lambda e: None)
    runs["physics_two_arms"] = (_Physics(bim.core.sim.model, bim.core.sim.data), two, lambda e: None)
    best = {k: np.inf for k in runs}
    for _ in tqdm(range(repeats), desc="step cost", unit="repeat"):
        for env, _, reset in runs.values():
            reset(env)
        for start in range(0, steps, block):
            for name, (env, actions, _) in runs.items():  # interleaved: the same machine load for all
                chunk = actions[start:start + block]
                t0 = time.perf_counter()
                for a in chunk:
                    env.step(a)
                best[name] = min(best[name], (time.perf_counter() - t0) / len(chunk))
    for env, _, _ in runs.values():
        env.close()
    us = {k: v * 1e6 for k, v in best.items()}
    return {"task": task, "us": us,
            "ratio_gym_vs_metaworld": best["bimanual_gym"] / best["metaworld_one_arm"],
            "ratio_parallel_vs_metaworld": best["bimanual_parallel"] / best["metaworld_one_arm"],
            "ratio_gym_vs_suite": best["bimanual_gym"] / best["suite_one_arm"],
            "ratio_physics": best["physics_two_arms"] / best["physics_one_arm"]}


def bench_pixels(task: str, frames: int, block: int = 25) -> dict:
    """Frames/s of both scenes, rendered in interleaved blocks: the mean over all frames and the
    best block (the machine's rate when no other process holds the cores, as for step cost)."""
    from vlapro_envs.rendering import gl_backend

    envs = {"bimanual": BimanualGymEnv(task, render_mode="rgb_array"),
            "one_arm": VLAProTaskEnv("pick-place", render_mode="rgb_array")}
    total = {k: 0.0 for k in envs}
    best = {k: np.inf for k in envs}
    for env in envs.values():
        env.reset(seed=0)
        assert env.render().shape == (224, 224, 3)
    n_blocks = max(1, frames // block)
    for _ in tqdm(range(n_blocks), desc="frames", unit="block"):
        for name, env in envs.items():
            t0 = time.perf_counter()
            for _ in range(block):
                env.render()
            dt = time.perf_counter() - t0
            total[name] += dt
            best[name] = min(best[name], dt / block)
    for env in envs.values():
        env.close()
    n = n_blocks * block
    return {"bimanual_fps": 1 / best["bimanual"], "one_arm_fps": 1 / best["one_arm"],
            "bimanual_fps_mean": n / total["bimanual"], "one_arm_fps_mean": n / total["one_arm"],
            "size": "224x224", "backend": gl_backend(), "cpus": os.cpu_count(),
            "load_avg": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def bench_ppo(task: str, timesteps: int, seed: int = 0) -> dict:
    """SuperSuit -> SB3 PPO, one policy shared by both arms: episode returns during training."""
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecMonitor

    torch.set_num_threads(1)
    max_cycles = 100
    vec = ss.pettingzoo_env_to_vec_env_v1(parallel_env(task, max_cycles=max_cycles))
    vec = VecMonitor(ss.concat_vec_envs_v1(vec, 2, num_cpus=0, base_class="stable_baselines3"))
    set_random_seed(seed)  # SB3's seed= would call VecEnv.seed, which SuperSuit's vector env lacks
    vec.reset()

    class Returns(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.curve: list[tuple[int, float]] = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            buf = self.model.ep_info_buffer
            if buf:
                self.curve.append((self.num_timesteps, float(np.mean([e["r"] for e in buf]))))

    cb = Returns()
    model = PPO("MlpPolicy", vec, n_steps=256, batch_size=256, n_epochs=5, device="cpu", verbose=0)
    t0 = time.perf_counter()
    with tqdm(total=timesteps, desc="PPO (shared policy)", unit="step") as bar:
        class Bar(BaseCallback):
            def _on_step(self) -> bool:
                bar.update(self.training_env.num_envs)
                return True

        model.learn(timesteps, callback=[cb, Bar()])
    wall = time.perf_counter() - t0
    vec.close()
    curve = cb.curve
    return {"task": task, "timesteps": model.num_timesteps, "agents_x_copies": 4, "max_cycles": max_cycles,
            "curve": curve, "first_return": curve[0][1] if curve else None,
            "last_return": curve[-1][1] if curve else None, "wall_s": wall}


def _tables(experts: list[dict], steps: dict, pix: dict, command: str, ppo: dict | None = None) -> str:
    md = [f"Command: `{command}`", "", "### Scripted experts", "",
          "| task | split | success | mean steps to success | failed seeds | stage-trace violations |",
          "|---|---|---|---|---|---|"]
    for r in experts:
        mean = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        md.append(f"| {r['task']} | {r['split']} | {r['successes']}/{r['trials']} ({100 * r['rate']:.0f} %) | {mean} | "
                  f"{r['failed_seeds'] or '-'} | {len(r['trace_violations'])} |")
    worst = min(r["rate"] for r in experts)
    md += ["", f"Lowest task success: {100 * worst:.0f} % (goal >= {100 * SUCCESS_GOAL:.0f} %).", "",
           f"### Step cost (task `{steps['task']}`, best block of interleaved replays)", "",
           "| env | us/step | ratio to one-arm Meta-World |", "|---|---|---|"]
    base = steps["us"]["metaworld_one_arm"]
    names = {"metaworld_one_arm": "Meta-World `pick-place-v3` (one arm, stock)",
             "suite_one_arm": "`VLAPro/pick-place-v0` (one arm, this suite)",
             "bimanual_gym": "`VLAPro/bimanual-*` Gymnasium view (two arms)",
             "bimanual_parallel": "PettingZoo parallel env (two arms)",
             "physics_one_arm": "MuJoCo alone, one-arm scene (5 substeps + forward)",
             "physics_two_arms": "MuJoCo alone, two-arm scene (5 substeps + forward)"}
    for k, label in names.items():
        md.append(f"| {label} | {steps['us'][k]:.0f} | {steps['us'][k] / base:.2f}x |")
    md += ["", f"Goal: a two-arm step at most {STEP_GOAL}x a one-arm Meta-World step; measured "
           f"{steps['ratio_gym_vs_metaworld']:.2f}x (Gymnasium view), {steps['ratio_parallel_vs_metaworld']:.2f}x (parallel). "
           f"The physics alone costs {steps['ratio_physics']:.2f}x one arm's (two arms' dynamics); the whole step is "
           "cheaper than Meta-World's because Meta-World spends most of its step in Python (its shaped reward "
           "and observation code), which this env does not run.",
           "", f"### Pixels ({pix['size']}, `render()`, OpenGL backend {pix['backend']}, {pix['cpus']} CPUs, "
           f"load average {pix['load_avg']:.1f} at the end)", "",
           "| scene | frames/s, best block | frames/s, mean over all blocks |", "|---|---|---|",
           f"| two arms (bimanual) | {pix['bimanual_fps']:.0f} | {pix['bimanual_fps_mean']:.0f} |",
           f"| one arm (`VLAPro/pick-place-v0`) | {pix['one_arm_fps']:.0f} | {pix['one_arm_fps_mean']:.0f} |",
           "", f"Goal: at least {FPS_GOAL:.0f} frames/s at 224 px for the two-arm scene (best block: "
           f"{'met' if pix['bimanual_fps'] >= FPS_GOAL else 'not met'}; the mean drops when other processes share the cores)."]
    if ppo is not None and ppo["curve"]:
        md += ["", f"### SuperSuit -> SB3 PPO, one policy for both arms (`{ppo['task']}`)", "",
               f"{ppo['timesteps']} agent-steps (2 env copies x 2 arms, episodes of {ppo['max_cycles']} steps) in "
               f"{ppo['wall_s']:.0f} s: mean episode return {ppo['first_return']:.2f} after the first rollout, "
               f"{ppo['last_return']:.2f} after the last (the shared reward; 10 per success step). "
               "This shows the pipeline trains; it is not tuned to solve the task."]
    return "\n".join(md)


def _figure(experts: list[dict], steps: dict, path: Path, ppo: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 3.8))
    names = [r["task"].removeprefix("bimanual-") for r in experts]
    a.bar(names, [100 * r["rate"] for r in experts], color=["tab:blue" if r["split"] == "seen" else "tab:orange" for r in experts])
    a.axhline(100 * SUCCESS_GOAL, color="k", ls="--", lw=1)
    a.set_ylabel("expert success (%)")
    a.set_ylim(0, 105)
    a.tick_params(axis="x", rotation=30)
    a.set_title("scripted experts (blue: seen, orange: unseen)")
    keys = ["metaworld_one_arm", "suite_one_arm", "bimanual_gym", "bimanual_parallel"]
    b.bar(["MW one arm", "suite one arm", "bimanual gym", "bimanual PZ"], [steps["us"][k] for k in keys], color="tab:gray")
    b.axhline(STEP_GOAL * steps["us"]["metaworld_one_arm"], color="k", ls="--", lw=1, label=f"{STEP_GOAL}x one arm")
    b.set_ylabel("us per step")
    b.legend()
    b.set_title("step cost")
    if ppo is not None and ppo["curve"]:
        xs, ys = zip(*ppo["curve"])
        c.plot(xs, ys, marker=".")
        c.set_xlabel("agent-steps")
        c.set_ylabel("mean episode return")
        c.set_title(f"PPO, shared policy ({ppo['task'].removeprefix('bimanual-')})")
    else:
        c.axis("off")
    fig.tight_layout()
    from vlapro_envs.experiments.report import save_figure

    save_figure(fig, path, dpi=110)


def _write_doc(tables: str) -> None:
    path = DOCS / "bimanual.md"
    text = path.read_text(encoding="utf-8") if path.exists() else f"# Bimanual family\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text = text.rstrip() + f"\n\n## Measured\n\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    write_text(path, head + BEGIN + "\n" + tables + "\n" + END + tail)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=50, help="expert episodes per task (seeds 0..N-1)")
    p.add_argument("--steps", type=int, default=400, help="steps replayed per repeat")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--block", type=int, default=50, help="steps per timed block")
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--task", default="bimanual-handover", help="task of the step-cost and pixel runs")
    p.add_argument("--ppo-steps", type=int, default=20000, help="PPO agent-steps (0: skip)")
    p.add_argument("--ppo-task", default="bimanual-lift")
    args = p.parse_args(argv)
    command = " ".join(["python", "benchmarks/bench_bimanual.py", *(sys.argv[1:] if argv is None else argv)])
    experts = bench_experts(list(range(args.seeds)))
    steps = bench_steps(args.task, args.steps, args.repeats, args.block)
    pix = bench_pixels(args.task, args.frames)
    ppo = bench_ppo(args.ppo_task, args.ppo_steps) if args.ppo_steps > 0 else None
    tables = _tables(experts, steps, pix, command, ppo)
    print(tables)
    (RESULTS / "bimanual").mkdir(parents=True, exist_ok=True)
    write_json(RESULTS / "bimanual" / "bimanual.json", {"command": command, "experts": experts, "steps": steps, "pixels": pix, "ppo": ppo})
    DOCS.mkdir(parents=True, exist_ok=True)
    _write_doc(tables)
    _figure(experts, steps, RESULTS / "bimanual" / "bimanual.png", ppo)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
