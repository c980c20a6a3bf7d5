"""Can a frame encoder trained from scratch read the task's positions from the frames? A readout probe.

A pixel policy can only act on what its encoder reads. This trains an image encoder
(:func:`vlapro_envs.policies.vision.make_image_encoder`) to regress the object's and the goal's
xyz (state slots 4-6 and 36-38, standardised) from single frames of the expert demos the pixel
BehaviorVLA models train on (8 seen tasks x ``--demos`` each, every third frame), with Adam at
1e-3, batch 128, one CPU thread, and reports the held-out error per coordinate (every tenth
demo is held out, so held-out frames come from unseen episodes): 1.0 is what predicting the
training mean gives, 0 is exact.

One row per setting ``camera:frame size:encoder`` (``--settings``); the demos of a (camera, frame
size) are recorded under ``<out>/demos_<camera>_<size>`` where missing (about 4 min for 240 demos
at 64 px). Writes ``<results>/<name>.{json,md,png}`` (``--name``, default ``pixel_readout``); the
held-out error every 500 steps is in the JSON and, past 1,500 steps, in the figure.

    python benchmarks/studies/pixel_readout.py --out artifacts/pixel-readout --results docs/results/pixel_readout
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.experiments.results import (cached_json, environment, markdown_table, run_line, write_json, write_png,
                                             write_text)
from vlapro_envs.experiments.units import map_units

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"

TARGETS = ("object x", "object y", "object z", "goal x", "goal y", "goal z")
SLOTS = (4, 5, 6, 36, 37, 38)
DEFAULT_SETTINGS = "corner2:64:light_cnn,corner2:64:keypoints,corner:64:keypoints,corner:128:keypoints"


def _parse(spec: str) -> tuple[str, int, str]:
    from vlapro_envs.policies.vision import IMAGE_ENCODERS
    from vlapro_envs.rendering import CAMERAS

    parts = spec.split(":")
    if len(parts) != 3 or parts[0] not in CAMERAS or not parts[1].isdigit() or parts[2] not in IMAGE_ENCODERS:
        raise SystemExit(f"pixel_readout: a setting is camera:frame_size:encoder with camera in {list(CAMERAS)} "
                         f"and encoder in {list(IMAGE_ENCODERS)}; got {spec!r}")
    return parts[0], int(parts[1]), parts[2]


def readout_job(args: dict) -> dict:
    """Train one encoder on one setting's frames; the held-out error per target (cached under ``args["cache"]``)."""
    import torch

    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN, load_training_demos
    from vlapro_envs.policies.vision import fit_readout, make_image_encoder

    cache = Path(args["cache"])
    fp = {k: v for k, v in args.items() if k != "cache"}
    hit = cached_json(cache, fp, args["fresh"])
    if hit is not None:
        return hit
    torch.set_num_threads(1)
    eps = load_training_demos(list(BEHAVIOR_SEEN), args["demos_root"], args["demos"], pixels=True,
                              frame_size=args["frame_size"], camera=args["camera"], progress=False)
    xs, ys, ep_of = [], [], []
    for i, ep in enumerate(eps):
        px, st = ep.observations["pixels"][::3], ep.observations["state"][::3]
        xs.append(px)
        ys.append(st[:, list(SLOTS)])
        ep_of.append(np.full(len(px), i))
    x = torch.from_numpy(np.concatenate(xs)).permute(0, 3, 1, 2).contiguous()
    y = torch.from_numpy(np.concatenate(ys)).float()
    held = torch.from_numpy(np.concatenate(ep_of) % 10 == 0)
    mean, std = y[~held].mean(0), y[~held].std(0).clamp_min(1e-6)
    y = (y - mean) / std
    train, test = torch.nonzero(~held).squeeze(1), torch.nonzero(held).squeeze(1)
    torch.manual_seed(args["seed"])
    enc = make_image_encoder(args["encoder"], 3, len(SLOTS), 16)
    curve = []
    t0 = time.perf_counter()

    def held_out(step: int) -> None:
        with torch.no_grad():
            err = torch.cat([(enc(x[test[i:i + 512]]) - y[test[i:i + 512]]).pow(2) for i in range(0, len(test), 512)])
        curve.append({"step": step, "held_out": [float(v) for v in err.mean(0)]})

    fit_readout(enc, lambda i: (x[train[i]], y[train[i]]), len(train), args["steps"], seed=args["seed"], every=500,
                callback=held_out)
    out = {"fingerprint": fp, "held_out": curve[-1]["held_out"], "curve": curve, "frames": len(x),
           "held_out_frames": len(test), "wall_s": time.perf_counter() - t0}
    write_json(cache, out)
    return out


def format_markdown(result: dict) -> str:
    rows = [[f"{r['camera']}, {r['frame_size']} px, {r['encoder']}", *(f"{v:.2f}" for v in r["held_out"]),
             f"{r['wall_s']:.0f}"] for r in result["rows"]]
    lines = [
        f"# Pixel readout probe ({result['run_line']})", "",
        f"Held-out mean squared error of standardised positions read from single frames (1.00: the training "
        f"mean; 0: exact), after {result['steps']} Adam steps (batch 128) on {result['frames']} frames of "
        f"{result['demos']} demos x 8 seen tasks; every tenth demo held out. Seed {result['seed']}.", "",
        markdown_table(["camera, frame, encoder", *TARGETS, "s"], rows), ""]
    for r in result["rows"]:
        if len(r["curve"]) > 4:  # a long run: how the error fell
            curve = [[c["step"], *(f"{v:.2f}" for v in c["held_out"])] for c in r["curve"] if c["step"] % 1000 == 0]
            lines += [f"Held-out error during training ({r['camera']}, {r['frame_size']} px, {r['encoder']}):", "",
                      markdown_table(["step", *TARGETS], curve), ""]
    return "\n".join(lines)


def _plot(result: dict, path: Path, curves: bool = False) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if curves else 1, figsize=(14 if curves else 9, 3.8), squeeze=False)
    ax = axes[0, 0]
    w = 0.8 / len(result["rows"])
    for i, r in enumerate(result["rows"]):
        ax.bar(np.arange(len(TARGETS)) + (i - (len(result["rows"]) - 1) / 2) * w, r["held_out"], w,
               label=f"{r['camera']}, {r['frame_size']} px, {r['encoder']}")
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xticks(np.arange(len(TARGETS)), TARGETS)
    ax.set_ylabel("held-out MSE (standardised)")
    ax.set_title(f"What a frame encoder trained from scratch reads ({result['steps']} steps)")
    ax.legend(fontsize=8)
    if curves:
        ax = axes[0, 1]
        for r in result["rows"]:
            steps = [c["step"] for c in r["curve"]]
            for j, t in enumerate(TARGETS):
                ax.plot(steps, [c["held_out"][j] for c in r["curve"]], label=f"{t} ({r['camera']}, {r['frame_size']} px)")
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.set_xlabel("Adam steps")
        ax.set_ylabel("held-out MSE (standardised)")
        ax.set_title("held-out error during training")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return write_png(fig, path)


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--settings", default=DEFAULT_SETTINGS,
                   help=f"comma list of camera:frame_size:encoder (default {DEFAULT_SETTINGS})")
    p.add_argument("--demos", type=int, default=30, help="demos per seen task (default 30, as the pixel models)")
    p.add_argument("--steps", type=int, default=1500, help="Adam steps (default 1500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "artifacts" / "pixel-readout")
    p.add_argument("--results", type=Path, default=RESULTS / "pixel_readout")
    p.add_argument("--name", default="pixel_readout", help="results file stem (default pixel_readout)")
    p.add_argument("--fresh", action="store_true", help="ignore cached units")
    a = p.parse_args(argv)
    settings = [_parse(s) for s in a.settings.split(",") if s.strip()]
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN, load_training_demos

    t0 = time.perf_counter()
    for cam, size in dict.fromkeys((c, s) for c, s, _ in settings):  # record once per (camera, size), here
        load_training_demos(list(BEHAVIOR_SEEN), a.out / f"demos_{cam}_{size}", a.demos, pixels=True, frame_size=size,
                            camera=cam)
    jobs = [{"camera": c, "frame_size": s, "encoder": e, "demos": a.demos, "steps": a.steps, "seed": a.seed,
             "demos_root": str(a.out / f"demos_{c}_{s}"), "fresh": a.fresh,
             "cache": str(a.out / f"readout_{c}_{s}_{e}_{a.steps}_{a.seed}.json")} for c, s, e in settings]
    got = map_units(readout_job, jobs, a.workers, "readout probes")
    result: dict[str, Any] = {
        "targets": list(TARGETS), "steps": a.steps, "demos": a.demos, "seed": a.seed, "frames": got[0]["frames"],
        "rows": [{"camera": j["camera"], "frame_size": j["frame_size"], "encoder": j["encoder"],
                  "held_out": g["held_out"], "curve": g["curve"], "wall_s": g["wall_s"]} for j, g in zip(jobs, got)],
        "wall_s": time.perf_counter() - t0,
        "run_line": run_line("studies/pixel_readout.py", argv),
        "environment": environment(),
    }
    a.results.mkdir(parents=True, exist_ok=True)
    write_json(a.results / f"{a.name}.json", result)
    write_text(a.results / f"{a.name}.md", format_markdown(result))
    _plot(result, a.results / f"{a.name}.png", curves=a.steps > 1500)
    print(format_markdown(result))
    return result


if __name__ == "__main__":
    main()
