"""Demonstration recording speed and dataset size: ``vlapro_envs.experiments.demos`` vs a bare expert rollout.

For each (task, observation mode) it runs, side by side in one process and on the same seeds:

* ``rollout``: the scripted expert in the env, nothing stored (same stopping rule: 10 steps
  after the first success);
* ``record``: :func:`vlapro_envs.experiments.demos.record_demos` into a temporary root (staging files,
  Minari HDF5 build, atomic rename), then :func:`vlapro_envs.experiments.demos.load_demos` of it.

and reports episodes/s and env steps/s of both, the recording overhead (record / rollout
time), the load speed, and the dataset's size on disk per episode and per step. Modes:
``state`` (39 floats), ``pixels`` (224x224 frames, lossless) and ``pixels+jpeg`` (Minari's
JPEG option). Prints a Markdown table and writes ``docs/results/speed/demos_bench.{json,md}``
(each to a temp file, then renamed).

    python benchmarks/bench_demos.py                  # about a minute on 2 cores
    python benchmarks/bench_demos.py --episodes 20 --pixel-episodes 5
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "speed"

from vlapro_envs.experiments.results import write_json, write_text  # noqa: E402

os.environ.setdefault("MUJOCO_GL", "egl")

MODES = {"state": {"pixels": False, "jpeg": False},
         "pixels": {"pixels": True, "jpeg": False},
         "pixels+jpeg": {"pixels": True, "jpeg": True}}


def _rollout(task: str, seeds: list[int], pixels: bool) -> tuple[float, int]:
    """Bare expert rollouts (no storage): wall seconds and env steps."""
    import gymnasium as gym

    import vlapro_envs
    from vlapro_envs.experiments.demos import POST_SUCCESS_STEPS
    from vlapro_envs.experts import make_expert

    kwargs = {"obs_mode": "state+pixels"} if pixels else {}
    t0 = time.perf_counter()
    env = gym.make(vlapro_envs.get_task(task).env_id, **kwargs)
    expert = make_expert(task)
    steps = 0
    for seed in seeds:
        expert.reset()
        obs, info = env.reset(seed=seed)
        first = None
        for t in range(1, 501):
            obs, _, term, trunc, info = env.step(expert(obs))
            if first is None and info["success"]:
                first = t
            if term or trunc or (first is not None and t >= first + POST_SUCCESS_STEPS):
                break
        steps += t
    env.close()
    return time.perf_counter() - t0, steps


def _measure(task: str, mode: str, n: int) -> dict[str, Any]:
    from vlapro_envs.experiments.demos import load_demos, record_demos

    opts = MODES[mode]
    with tempfile.TemporaryDirectory(prefix="bench_demos_") as root:
        t0 = time.perf_counter()
        s = record_demos(task, n, root, progress=False, **opts)
        rec_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        eps = load_demos(task, root=root)
        load_s = time.perf_counter() - t0
        assert len(eps) == s.episodes
    roll_s, roll_steps = _rollout(task, s.seeds, opts["pixels"])
    assert roll_steps == sum(len(e) for e in eps), "rollout and recording disagree on episode lengths"
    return {
        "task": task, "mode": mode, "episodes": s.episodes, "env_steps": s.env_steps,
        "record_s": round(rec_s, 3), "rollout_s": round(roll_s, 3), "load_s": round(load_s, 3),
        "record_eps_per_s": round(s.episodes / rec_s, 2), "record_steps_per_s": round(s.env_steps / rec_s, 1),
        "rollout_steps_per_s": round(roll_steps / roll_s, 1),
        "overhead": round(rec_s / roll_s, 3),
        "load_eps_per_s": round(s.episodes / load_s, 1),
        "bytes_per_episode": round(s.size_bytes / s.episodes),
        "bytes_per_step": round(s.size_bytes / s.env_steps),
    }


def _table(rows: list[dict[str, Any]]) -> str:
    head = ["task", "obs", "episodes", "record ep/s", "record steps/s", "bare rollout steps/s",
            "record / rollout time", "load ep/s", "disk / episode", "disk / step"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for r in rows:
        kb = r["bytes_per_episode"] / 1e3
        size = f"{kb / 1e3:.1f} MB" if kb >= 1000 else f"{kb:.0f} kB"
        lines.append(
            f"| {r['task']} | {r['mode']} | {r['episodes']} | {r['record_eps_per_s']:.2f} | "
            f"{r['record_steps_per_s']:.0f} | {r['rollout_steps_per_s']:.0f} | {r['overhead']:.2f} | "
            f"{r['load_eps_per_s']:.1f} | {size} | {r['bytes_per_step'] / 1e3:.2f} kB |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="reach,pick-place,door-open", help="tasks for the state mode")
    ap.add_argument("--pixel-tasks", default="reach,pick-place", help="tasks for the pixel modes")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per task, state mode")
    ap.add_argument("--pixel-episodes", type=int, default=3, help="episodes per task, pixel modes")
    ap.add_argument("--out", default=str(RESULTS / "demos_bench"), help="output path without suffix")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    from tqdm import tqdm

    jobs = [(t, "state", args.episodes) for t in args.tasks.split(",") if t]
    jobs += [(t, m, args.pixel_episodes) for m in ("pixels", "pixels+jpeg") for t in args.pixel_tasks.split(",") if t]
    _measure(jobs[0][0], "state", 1)  # warm-up: imports, first env build
    rows = []
    for task, mode, n in tqdm(jobs, desc="bench demos", unit="job", file=sys.stderr):
        rows.append(_measure(task, mode, n))
    table = _table(rows)
    import minari
    import mujoco

    env = {"python": platform.python_version(), "mujoco": mujoco.__version__, "minari": minari.__version__,
           "platform": platform.platform(), "MUJOCO_GL": os.environ.get("MUJOCO_GL"), "cpus": os.cpu_count()}
    notes = (
        "Recording = rollout + per-episode staging file + Minari HDF5 build + rename; "
        "'record / rollout time' is measured side by side on the same seeds in one process. "
        "Disk sizes are the final Minari dataset (HDF5, uncompressed: Minari writes chunked datasets "
        "without a filter); 'pixels' stores the frames losslessly, 'pixels+jpeg' with Minari's JPEG option."
    )
    out = Path(args.out)
    write_json(out.with_suffix(".json"), {"rows": rows, "environment": env, "notes": notes})
    write_text(out.with_suffix(".md"), f"# Demonstration recording\n\n{table}\n\n{notes}\n\nEnvironment: {env}\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
