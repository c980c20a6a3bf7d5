"""What each axis of the visual randomisation does to a frozen frame encoder's position readout.

A pixel model's pretrained frame encoder (``BehaviorVLAConfig.flow_image_pretrain``), or a shared one
(:class:`~vlapro_envs.policies.frame_encoder.PretrainedFrameEncoder`), keeps a linear readout of the object's and the goal's xyz (:meth:`BehaviorVLA.read_targets`). This
replays the scripted expert on ``--tasks`` from ``--episodes`` fixed env seeds (``--first-seed``, default 1000,
...; :func:`vlapro_envs.experiments.behavior.expert_frames`), renders
every ``--every``-th step's frame under each scene below (the same seed gives the same physics in
every scene, so the true positions are the clean run's), and reports the readout's mean absolute
error in cm for the object and the goal:

* ``clean``; ``randomized`` (the suite's medium level, every axis together);
* each axis alone at the medium level's strength: ``textures``, ``colors``, ``lighting``
  (intensities and light poses), ``camera`` (pose jitter: a few cm and degrees), ``distractors``;
* ``randomized, fixed camera``: every axis but the camera (RoboTwin 2.0's *Hard* setting has
  clutter, textures, lighting and table height, not a moved camera).

    python benchmarks/studies/readout_shift.py --model artifacts/behaviorvla-visual-wander/seed_0/flow

Writes ``<results>/<name>.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.experiments.results import environment, markdown_table, publish, run_line, write_png

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"

def _scenes() -> dict[str, Any]:
    """Scene name -> ``gym.make(visual=...)``: each axis alone at the medium level's strength."""
    from vlapro_envs.visual import LEVELS

    medium, clean = LEVELS["medium"], {"level": "clean"}
    return {
        "clean": None,
        "randomized": "randomized",
        "textures": {**clean, "textures": medium.textures},
        "colors": {**clean, "colors": medium.colors},
        "lighting": {**clean, "lighting": medium.lighting, "light_shift": medium.light_shift},
        "camera": {**clean, "camera_shift": medium.camera_shift, "camera_tilt": medium.camera_tilt},
        "distractors": {**clean, "distractors": medium.distractors},
        "randomized, fixed camera": {"level": "medium", "camera_shift": 0.0, "camera_tilt": 0.0},
    }


SCENES = _scenes()


def _reader(p: argparse.ArgumentParser, path: Path) -> tuple[Any, tuple[int, ...], int]:
    """``(reader with read_targets, target slots, frame side)`` of a saved model or frame-encoder folder."""
    from vlapro_envs.policies.behavior_vla import load_behavior_vla
    from vlapro_envs.policies.frame_encoder import load_frame_encoder

    if (path / "frame_encoder.json").is_file():
        enc = load_frame_encoder(path)
        return enc, tuple(enc.recipe["flow_image_targets"]), enc.image_shape[0]
    m = load_behavior_vla(path)
    if not m.has_frame_readout:
        p.error(f"--model {path} keeps no frame readout (train it with flow_image_pretrain > 0)")
    return m, tuple(m.config.flow_image_targets), m.flow.image_shape[0]


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", type=Path, action="append", required=True,
                   help="a saved BehaviorVLA with a frame readout, or a shared frame encoder's folder "
                        "(save_frame_encoder); repeat for several training seeds")
    p.add_argument("--tasks", default="pick-place,block-place-behind")
    p.add_argument("--episodes", type=int, default=10, help="expert episodes per task (default 10)")
    p.add_argument("--first-seed", type=int, default=1000,
                   help="their first env seed (default 1000, the benchmarks' episodes; e.g. 5000 or 6000 for the "
                        "looks of the pretraining's own wandering or expert episodes)")
    p.add_argument("--every", type=int, default=5, help="keep every n-th step's frame (default 5)")
    p.add_argument("--hand", default="expert", choices=["expert", "wander"],
                   help="whose episodes: the scripted expert's (default) or wandering_frames' (the hand driven away "
                        "from the objects, all frames kept; with --first-seed 5000 the pretraining's own)")
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--camera", default="corner")
    p.add_argument("--pretrained-on", default="clean scenes only",
                   help="what the encoders were pretrained on, for the table's caption (default: clean scenes only)")
    p.add_argument("--name", default="readout_shift")
    p.add_argument("--results", type=Path, default=RESULTS / "readout_shift")
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from vlapro_envs.experiments.behavior import expert_frames, wandering_frames

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    models, targets, size = zip(*[_reader(p, m) for m in a.model])
    if len(set(targets)) > 1 or len(set(size)) > 1:
        p.error(f"the --model readouts read other slots or frame sizes: {sorted(set(targets))}, {sorted(set(size))}")
    targets, size = list(targets[0]), size[0]
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    if a.episodes < 1 or a.first_seed < 0:
        p.error(f"--episodes must be >= 1 and --first-seed >= 0, got {a.episodes} and {a.first_seed}")
    seeds = list(range(a.first_seed, a.first_seed + a.episodes))
    groups = {"object": [i for i, s in enumerate(targets) if s < 18], "goal": [i for i, s in enumerate(targets) if s >= 18]}
    table: dict[str, dict[str, dict[str, float]]] = {}
    for scene, visual in SCENES.items():
        table[scene] = {}
        for task in tasks:
            if a.hand == "expert":
                frames, states = expert_frames([task], a.episodes, frame_size=size, camera=a.camera, seed=seeds[0],
                                               every=a.every, max_steps=a.max_steps, visual=visual)
            else:
                frames, states = wandering_frames([task], a.episodes, frame_size=size, camera=a.camera,
                                                  seed=seeds[0], visual=visual)
            true = states[:, targets]
            errs = [np.abs(np.asarray(m.read_targets(frames)) - true) * 100 for m in models]  # cm
            e = np.mean(errs, axis=0)
            table[scene][task] = {g: float(e[:, idx].mean()) for g, idx in groups.items()}
            table[scene][task]["frames"] = int(len(frames))
    result = {"models": [str(m) for m in a.model], "tasks": tasks, "episodes": a.episodes, "first_seed": a.first_seed,
              "hand": a.hand, "every": a.every,
              "camera": a.camera, "scenes": {k: v for k, v in SCENES.items()}, "table": table,
              "pretrained_on": a.pretrained_on, "wall_s": time.perf_counter() - t0, "environment": environment(),
              "run_line": run_line("studies/readout_shift.py", argv)}
    episodes, kept = (("scripted-expert", f"every {a.every}th frame") if a.hand == "expert"
                      else ("wandering", "every frame"))
    lines = [f"# A frozen frame readout under each axis of the visual randomisation ({result['run_line']})", "",
             f"Mean absolute error of the readout, cm, over {a.episodes} {episodes} episodes per task ({kept}"
             f", seeds {seeds[0]}-{seeds[-1]}), averaged over {len(models)} training seed(s); "
             f"the encoders were pretrained on {a.pretrained_on}.", ""]
    rows = [[scene, *(f"{table[scene][t][g]:.1f}" for t in tasks for g in groups)] for scene in SCENES]
    lines.append(markdown_table(["scene", *(f"{t}: {g}" for t in tasks for g in groups)], rows))
    publish(a.name, result, "\n".join(lines) + "\n", a.results)
    plot(result, a.results / f"{a.name}.png")
    return result


def plot(result: dict, path: Path) -> None:
    """The table of a result as bars: readout error per scene, one bar per (task, target)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = result["table"]
    names = list(table)
    cols = [(t, g) for t in result["tasks"] for g in ("object", "goal")]
    fig, ax = plt.subplots(figsize=(10, 4))
    w = 0.8 / len(cols)
    for i, (t, g) in enumerate(cols):
        x = np.arange(len(names)) + (i - (len(cols) - 1) / 2) * w
        ax.bar(x, [table[n][t][g] for n in names], w, label=f"{t}: {g}")
    ax.set_xticks(np.arange(len(names)), names, rotation=20, ha="right")
    ax.set_ylabel("readout error, cm")
    ax.legend(fontsize=8)
    ax.set_title(f"Frozen frame readout (pretrained on {result.get('pretrained_on', 'clean scenes only')}) "
                 "under each randomisation axis", fontsize=10)
    fig.tight_layout()
    write_png(fig, path)


if __name__ == "__main__":
    main()
