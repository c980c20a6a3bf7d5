"""Open-loop action error of a frame-reading flow against the state flow, on training and on new episodes.

Along scripted-expert episodes (the expert acts; the policies only answer), each policy's action
at every step is compared with the expert's: the mean squared error over steps and action
dimensions, for episodes whose seeds the models were trained on (``--train-seeds``; the demos
record seeds 0, 1, ... in order) and for new ones (``--new-seeds``). A model that does much
worse on new episodes than on its training ones has memorised them. ``zero`` is the error of
always answering 0. Writes ``<results>/pixel_openloop.{json,md}``.

    python benchmarks/studies/pixel_openloop.py --pixel-model artifacts/pixel-readout/flow_corner_64_keypoints_4_8000/flow \\
        --state-model artifacts/behaviorvla-fixed/seed_0/flow --camera corner --results docs/results/pixel_flow
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.experiments.results import environment, markdown_table, publish, run_line

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"


def _errors(models: dict, task: str, seeds: Sequence[int], camera: str, size: int, max_steps: int) -> dict:
    import gymnasium as gym

    import vlapro_envs  # noqa: F401  (registers the envs)
    from vlapro_envs.experts import make_expert
    from vlapro_envs.policies.base import InstructionEncoder
    from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy

    embed = InstructionEncoder()
    err: dict[str, list[float]] = {k: [] for k in (*models, "zero")}
    for seed in seeds:
        env = gym.make(f"VLAPro/{task}-v0", obs_mode="state+pixels", height=size, width=size, camera_name=camera,
                       max_episode_steps=max_steps)
        expert = make_expert(task)
        obs, info = env.reset(seed=seed)
        pols = {k: BehaviorVLAPolicy(m, embed) for k, m in models.items()}
        for p in pols.values():
            p.reset(obs["state"][None], [info["instruction"]], seeds=[0])
        for _ in range(max_steps):
            a = expert(obs)
            for k, p in pols.items():
                b = p.act(obs["state"][None], obs["pixels"][None]) if models[k].needs_pixels else p.act(obs["state"][None])
                err[k].append(float(np.mean((np.asarray(b)[0] - a) ** 2)))
            err["zero"].append(float(np.mean(np.asarray(a) ** 2)))
            obs, _, term, trunc, info = env.step(a)
            if term or trunc or info.get("success"):
                break
        env.close()
    return {k: float(np.mean(v)) for k, v in err.items()} | {"steps": len(err["zero"])}


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pixel-model", type=Path, required=True, help="a saved frame-reading BehaviorVLA model folder")
    p.add_argument("--state-model", type=Path, required=True, help="a saved state BehaviorVLA model folder")
    p.add_argument("--camera", default="corner2", help="the pixel model's training camera (default corner2)")
    p.add_argument("--tasks", default="pick-place,push", help="seen tasks (default pick-place,push)")
    p.add_argument("--train-seeds", default="0,1,2", help="episode seeds of training demos (default 0,1,2)")
    p.add_argument("--new-seeds", default="1000,1001,1002", help="new episode seeds (default 1000,1001,1002)")
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--results", type=Path, default=RESULTS / "pixel_flow")
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from vlapro_envs.policies.behavior_vla import load_behavior_vla

    torch.set_num_threads(1)
    models = {"pixels": load_behavior_vla(a.pixel_model), "state": load_behavior_vla(a.state_model)}
    if not models["pixels"].needs_pixels or models["state"].needs_pixels:
        raise SystemExit("pixel_openloop: --pixel-model must read frames and --state-model must not")
    size = int(models["pixels"].image_shape[0])
    t0 = time.perf_counter()
    rows = []
    for task in [t.strip() for t in a.tasks.split(",") if t.strip()]:
        for split, spec in (("training", a.train_seeds), ("new", a.new_seeds)):
            seeds = [int(s) for s in spec.split(",")]
            rows.append({"task": task, "episodes": split, "seeds": seeds,
                         **_errors(models, task, seeds, a.camera, size, a.max_steps)})
    result: dict[str, Any] = {
        "pixel_model": a.pixel_model.name if a.pixel_model.name != "flow" else a.pixel_model.parent.name,
        "camera": a.camera, "frame_size": size, "rows": rows, "wall_s": time.perf_counter() - t0,
        "run_line": run_line("studies/pixel_openloop.py", argv),
        "environment": environment()}
    md = "\n".join([
        f"# Open-loop action error ({result['run_line']})", "",
        f"Mean squared error of each policy's action against the scripted expert's, along the expert's own "
        f"episodes (at most {a.max_steps} steps; {a.camera} camera, {size} px frames for the pixel model).", "",
        markdown_table(["task", "episodes", "seeds", "steps", "pixel flow", "state flow", "pixel / state", "zero action"],
                       [[r["task"], r["episodes"], ",".join(map(str, r["seeds"])), r["steps"], f"{r['pixels']:.4f}",
                         f"{r['state']:.4f}", f"{r['pixels'] / r['state']:.1f}x", f"{r['zero']:.3f}"] for r in rows]),
        ""])
    return publish("pixel_openloop", result, md, a.results)


if __name__ == "__main__":
    main()
