"""Step cost of the annotated suite env against raw Meta-World, and pixel frames/s, side by side.

    python benchmarks/bench_env.py [--steps 2000] [--tasks pick-place,reach,...] [--repeats 3]

For each task the same action sequence is replayed on (a) the stock Meta-World env and (b) our
``VLAProTaskEnv`` (unwrapped, i.e. the cost we add: validation, clipping, annotation) and
(c) ``gym.make``'s full stack (adds Gymnasium's own TimeLimit/OrderEnforcing/checker wrappers),
in short blocks of ``--block`` steps, interleaved (a, b, c, a, b, c, ...) ``--repeats`` times on
one thread; each gets its best block. Interleaving short blocks and keeping the best makes the
ratio robust to other load on the machine. Pixel frames/s at
224x224 compares Meta-World's ``render()`` (Gymnasium's MujocoRenderer) with ours.
Writes docs/results/speed/env_bench.{json,md,png}.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import gymnasium as gym  # noqa: E402
import vlapro_envs  # noqa: E402

from vlapro_envs.env import VLAProTaskEnv  # noqa: E402
from vlapro_envs.experiments.results import write_json, write_png, write_text  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "speed"
DEFAULT_TASKS = "reach,pick-place,drawer-open,button-press,door-open,assembly"


def stock_env(task: str, **kwargs):
    from metaworld.env_dict import ENV_CLS_MAP

    mw = ENV_CLS_MAP[vlapro_envs.get_task(task).metaworld_env](**kwargs)
    mw._partially_observable = False
    mw.__dict__.pop("sawyer_observation_space", None)
    mw._set_task_called = True
    mw._freeze_rand_vec = False
    mw.reset()
    return mw


def time_steps(env, actions: np.ndarray) -> float:
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return (time.perf_counter() - t0) / len(actions)


def bench_steps(tasks, steps, repeats, block):
    rows = []
    rng = np.random.default_rng(0)
    for task in tqdm(tasks, desc="step cost", unit="task"):
        actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
        raw = stock_env(task)
        raw.max_path_length = 10**9
        ours = VLAProTaskEnv(task)
        made = gym.make(vlapro_envs.get_task(task).env_id, max_episode_steps=10**9)
        best = {"raw": np.inf, "ours": np.inf, "gym_make": np.inf}
        envs = {"raw": raw, "ours": ours, "gym_make": made}
        for _ in range(repeats):
            raw.reset(), ours.reset(seed=0), made.reset(seed=0)
            for start in range(0, steps, block):
                chunk = actions[start : start + block]
                for name, env in envs.items():
                    best[name] = min(best[name], time_steps(env, chunk))
        rows.append({
            "task": task,
            "raw_us": best["raw"] * 1e6,
            "ours_us": best["ours"] * 1e6,
            "gym_make_us": best["gym_make"] * 1e6,
            "ratio_ours": best["ours"] / best["raw"],
            "ratio_gym_make": best["gym_make"] / best["raw"],
        })
        raw.close(), ours.close(), made.close()
    return rows


def bench_pixels(frames: int):
    stock = stock_env("pick-place", render_mode="rgb_array", camera_name="corner2", width=224, height=224)
    ours = VLAProTaskEnv("pick-place", render_mode="rgb_array", width=224, height=224)
    ours.reset(seed=0)
    out = {}
    for name, render in (("stock", stock.render), ("ours", ours.render)):
        render()
        t0 = time.perf_counter()
        for _ in range(frames):
            render()
        out[name] = frames / (time.perf_counter() - t0)
    stock.close(), ours.close()
    return {"stock_fps": out["stock"], "ours_fps": out["ours"], "speedup": out["ours"] / out["stock"],
            "size": "224x224", "mujoco_gl": os.environ.get("MUJOCO_GL")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=400, help="steps per episode replayed")
    p.add_argument("--repeats", type=int, default=5, help="episodes replayed per env")
    p.add_argument("--block", type=int, default=50, help="steps per timed block")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--tasks", default=DEFAULT_TASKS)
    args = p.parse_args(argv)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    rows = bench_steps(args.tasks.split(","), args.steps, args.repeats, args.block)
    pix = bench_pixels(args.frames)
    mean_ratio = float(np.mean([r["ratio_ours"] for r in rows]))
    md = ["| task | raw Meta-World (us/step) | VLAProTaskEnv (us/step) | ratio | gym.make stack (us/step) | ratio |",
          "|---|---|---|---|---|---|"]
    md += [f"| {r['task']} | {r['raw_us']:.0f} | {r['ours_us']:.0f} | {r['ratio_ours']:.3f} | "
           f"{r['gym_make_us']:.0f} | {r['ratio_gym_make']:.3f} |" for r in rows]
    md += [f"| **mean** | | | **{mean_ratio:.3f}** | | "
           f"**{np.mean([r['ratio_gym_make'] for r in rows]):.3f}** |", "",
           f"Pixels at {pix['size']} (MUJOCO_GL={pix['mujoco_gl']}): stock render {pix['stock_fps']:.1f} frames/s, "
           f"ours {pix['ours_fps']:.1f} frames/s ({pix['speedup']:.1f}x)."]
    text = "\n".join(md)
    print(text)
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"command": " ".join(["python", "benchmarks/bench_env.py", *(argv or sys.argv[1:])]),
               "steps": args.steps, "repeats": args.repeats, "block": args.block, "rows": rows, "mean_ratio": mean_ratio, "pixels": pix}
    write_json(RESULTS / "env_bench.json", payload)
    write_text(RESULTS / "env_bench.md", text)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2))
    x = np.arange(len(rows))
    for i, (key, label) in enumerate((("raw_us", "raw Meta-World"), ("ours_us", "VLAProTaskEnv"), ("gym_make_us", "gym.make stack"))):
        ax.bar(x + (i - 1) * 0.27, [r[key] for r in rows], 0.27, label=label)
    ax.set_xticks(x, [r["task"] for r in rows], rotation=20, fontsize=8)
    ax.set_ylabel("us per step (1 core)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_png(fig, RESULTS / "env_bench.png", dpi=110)
    return 0


if __name__ == "__main__":
    sys.exit(main())
