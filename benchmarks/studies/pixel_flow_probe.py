"""Does the frame-reading flow learn the tasks? One training seed, the flow row alone, per frame setting.

A cheap check before the visual-shift table (:mod:`behaviorvla_visual`, hours per seed here): per
setting ``camera:frame size:encoder:shift:stage-2 steps[:options]`` (``--settings``) it trains the
table-3 ``flow`` row with ``flow_obs="pixels"`` (the frame, the robot's own state slots and the
instruction; object and goal only in the frame; ``obs`` ``pixels+state``: the frame and the whole
state, a check that the frame pipeline leaves a working flow working; ``pretrain=N``: the frame
encoder first regresses the object's and the goal's xyz from the training frames for N steps,
``BehaviorVLAConfig.flow_image_pretrain``; ``frozen``: it then stays fixed; ``wander=M``: M episodes per
seen task of ``wandering_frames``, the hand driven away from the objects, join the pretraining) on the 8 seen tasks'
expert demos (30 each, as the pixel table), training seed 0, and runs it on the rollout engine on pick-place (seen) and
block-place-behind (unseen), ``--episodes`` fixed env seeds (1000, ...), episodes of at most 200
steps, clean scenes. ``--state-rows`` adds the state flow on the same demos, on true positions and, for
each pretrained setting, on the object's and the goal's xyz read from the frame by that setting's
kept readout (``BehaviorVLA.read_targets`` through ``PerceivedStateWrapper``): it tells whether the
frames, as the encoder reads them, carry the positions the tasks need. Demos of a (camera, size) are recorded under ``<out>/demos_<camera>_<size>``
where missing; models and cells are cached under ``<out>``. Writes
``<results>/<name>.{json,md}`` (``--name``, default ``pixel_flow_probe``).

    python benchmarks/studies/pixel_flow_probe.py --out artifacts/pixel-readout --results docs/results/pixel_flow
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.experiments.results import cached_json, environment, markdown_table, publish, run_line, write_json

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"

TASKS = ("pick-place", "block-place-behind")
OBJECT, GOAL = (4, 5, 6), (36, 37, 38)
"""The object's and the goal's xyz in the 39-dim Meta-World state (the default ``flow_image_targets``)."""
DEFAULT_SETTINGS = ("corner2:64:light_cnn:0:2000,corner2:64:keypoints:0:2000,corner2:64:keypoints:4:2000,"
                    "corner:64:keypoints:4:2000,corner:128:keypoints:4:2000,corner:64:keypoints:4:8000,"
                    "corner2:64:light_cnn:0:2000:pixels+state")


def parse_frames(spec: str) -> tuple[str, int, str]:
    """``camera:frame_size:encoder``, checked (the frame part of a setting, as ``pixel_readout.py`` reads it)."""
    from vlapro_envs.policies.vision import IMAGE_ENCODERS
    from vlapro_envs.rendering import CAMERAS

    parts = spec.split(":")
    if len(parts) != 3 or parts[0] not in CAMERAS or not parts[1].isdigit() or parts[2] not in IMAGE_ENCODERS:
        raise SystemExit(f"pixel_flow_probe: frames are camera:frame_size:encoder with camera in {list(CAMERAS)} "
                         f"and encoder in {list(IMAGE_ENCODERS)}; got {spec!r}")
    return parts[0], int(parts[1]), parts[2]


def _parse(spec: str) -> dict:
    parts = spec.split(":")
    extra = parts[5:]
    ok = (len(parts) >= 5 and all(p.isdigit() for p in parts[3:5]) and len(set(extra)) == len(extra)
          and all(x in ("pixels", "pixels+state", "frozen") or any(x.startswith(k) and x[len(k):].isdigit()
                                                                   and int(x[len(k):]) > 0 for k in ("pretrain=", "wander="))
                  for x in extra)
          and not {"pixels", "pixels+state"} <= set(extra))
    pretrain = next((int(x[9:]) for x in extra if x.startswith("pretrain=")), 0)
    wander = next((int(x[7:]) for x in extra if x.startswith("wander=")), 0)
    if not ok or ((("frozen" in extra) or wander) and not pretrain):
        raise SystemExit(f"pixel_flow_probe: a setting is camera:frame_size:encoder:shift:steps[:options] with options "
                         f"pixels (default) or pixels+state, pretrain=N (N > 0 steps of encoder pretraining) and "
                         f"frozen (needs pretrain=N), wander=M (M episodes per seen task of wandering_frames added to the pretraining; needs pretrain=N); got {spec!r}")
    camera, size, encoder = parse_frames(":".join(parts[:3]))  # camera, frame size and encoder, checked
    out = {"camera": camera, "frame_size": size, "encoder": encoder, "shift": int(parts[3]), "steps": int(parts[4])}
    if "pixels+state" in extra:  # the frame plus the whole state: a check of the frame pipeline
        out["flow_obs"] = "pixels+state"
    if pretrain:  # the frame encoder first regresses the object and goal xyz (BehaviorVLAConfig.flow_image_pretrain)
        out["pretrain"] = pretrain
        out["frozen"] = "frozen" in extra
        if wander:  # frames where the hand is away from the objects join the pretraining
            out["wander"] = wander
    return out


def _folder(s: dict) -> str:
    if s.get("flow_obs") == "state":
        return f"flow_{s['camera']}_{s['frame_size']}_state_{s['steps']}"
    tail = "" if "flow_obs" not in s else "_with_state"
    if s.get("pretrain"):
        tail += f"_pre{s['pretrain']}" + ("_frozen" if s["frozen"] else "") + (f"_wander{s['wander']}" if s.get("wander")
                                                                                else "")
    return f"flow_{s['camera']}_{s['frame_size']}_{s['encoder']}_{s['shift']}_{s['steps']}{tail}"


def train(s: dict, out: Path, demos: int, fresh: bool) -> dict:
    """Train (or load) the setting's flow row; ``<out>/<folder>/flow/`` and its record ``<folder>.json``."""
    from vlapro_envs.experiments.behavior_units import instruction_encoder, worker_threads
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN, build_behavior, load_training_demos, wandering_frames
    from vlapro_envs.policies.behavior_config import BehaviorVLAConfig

    fp = {**s, "demos": demos, "seed": 0, **({"readout_kept": True} if s.get("pretrain") else {})}
    marker = out / f"{_folder(s)}.json"
    hit = cached_json(marker, fp, fresh)
    if hit is not None:
        return hit
    worker_threads()
    data = load_training_demos(list(BEHAVIOR_SEEN), out / f"demos_{s['camera']}_{s['frame_size']}", demos,
                               pixels=True, frame_size=s["frame_size"], camera=s["camera"], progress=False)
    vision = {} if s.get("flow_obs") == "state" else dict(
        flow_image_encoder=s["encoder"], flow_image_shift=s["shift"], flow_image_pretrain=s.get("pretrain", 0),
        flow_image_frozen=s.get("frozen", False))
    cfg = replace(BehaviorVLAConfig(), use_vbe=False, use_pbd=False, steps=s["steps"], lr=1e-3,
                  flow_obs=s.get("flow_obs", "pixels"), progress=False, **vision)
    t0 = time.perf_counter()
    extra = None
    if s.get("wander"):  # seeds 5000, ... (the default): apart from the demos' and the probe episodes' (1000, ...)
        extra = wandering_frames(list(BEHAVIOR_SEEN), s["wander"], frame_size=s["frame_size"], camera=s["camera"])
    r = build_behavior(data, out / _folder(s), seed=0, embed=instruction_encoder(), configs={"flow": cfg}, progress=False,
                       pretrain_frames=extra)
    m = r["models"]["flow"]
    rec = {"fingerprint": fp, "wall_s": time.perf_counter() - t0, "stage2_last": m.log[-1],
           **({"readout_last": m.readout_log[-1]} if m.readout_log else {})}
    write_json(marker, rec)
    return rec


def _reads(r: dict) -> str:
    if "positions_read_by" in r:
        what = {tuple(OBJECT): "object xyz", tuple(GOAL): "goal xyz"}.get(tuple(r["slots_read"]), "object and goal xyz")
        err = ", ".join(f"{100 * e:.1f}" for e in r["rollout_abs_error_m"])
        return f"state; {what} read from the frame by `{r['positions_read_by']}`'s readout (mean error on the rollouts, cm: {err})"
    return r.get("flow_obs", "pixels")


def _pretraining(r: dict) -> str:
    if not r.get("pretrain"):
        return "none"
    wander = f", + wandering frames ({r['wander']} episodes per task)" if r.get("wander") else ""
    return f"{r['pretrain']:,} steps{', frozen' if r['frozen'] else ''}{wander} (readout loss {r['readout_loss']:.2f})"


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--settings", default=DEFAULT_SETTINGS,
                   help=f"comma list of camera:frame_size:encoder:shift:steps[:options] (default {DEFAULT_SETTINGS})")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task (default 20)")
    p.add_argument("--demos", type=int, default=30)
    p.add_argument("--workers", type=int, default=2, help="rollout workers")
    p.add_argument("--out", type=Path, default=ROOT / "artifacts" / "pixel-readout")
    p.add_argument("--results", type=Path, default=RESULTS / "pixel_flow")
    p.add_argument("--name", default="pixel_flow_probe", help="results file stem (default pixel_flow_probe)")
    p.add_argument("--state-rows", action="store_true",
                   help="also the state flow on the same demos (same camera, frame size and steps), on true positions "
                        "and, for each pretrained setting, on the object and goal positions its frame readout reads "
                        "(PerceivedStateWrapper)")
    p.add_argument("--fresh", action="store_true", help="ignore cached units")
    a = p.parse_args(argv)
    settings = [_parse(x) for x in a.settings.split(",") if x.strip()]
    from vlapro_envs.experiments.engine import Job, Method, make_backend, records_by_job, run_jobs

    t0 = time.perf_counter()
    # (setting trained, the pretrained setting whose readout feeds it or None, the slots it replaces or None: all)
    units: list[tuple[dict, dict | None, tuple[int, ...] | None]] = [(s, None, None) for s in settings]
    if a.state_rows:
        for s in settings:
            st = {k: s[k] for k in ("camera", "frame_size", "steps")} | {"encoder": "-", "shift": 0, "flow_obs": "state"}
            if (st, None, None) not in units:
                units.append((st, None, None))
            if s.get("pretrain"):  # all the readout's slots, then the object's and the goal's alone
                units += [(st, s, None), (st, s, OBJECT), (st, s, GOAL)]
    trained = {_folder(s): train(s, a.out, a.demos, a.fresh) for s, _, _ in units}  # one at a time: one thread each

    def run_of(s: dict) -> str:
        return str((a.out / _folder(s) / "flow").resolve())

    jobs = [Job(Method("behaviorvla", params=(("config", "flow"), ("guidance", 1.0), ("K", 5))), t,
                tuple(range(1000, 1000 + a.episodes)), 0, run_of(s), 200, env_kwargs={"camera_name": s["camera"]},
                options=(() if fed is None else (("positions_from", run_of(fed)),))
                + (() if slots is None else (("positions_slots", slots),)))
            for s, fed, slots in units for t in TASKS]
    recs = run_jobs(jobs, backend=make_backend("local", workers=a.workers), checkpoint_dir=a.out / "cells",
                    fresh=a.fresh)
    by_job = {(j.run, j.option("positions_from"), j.option("positions_slots"), j.task): part
              for j, part in zip(jobs, records_by_job(jobs, recs))}
    rows = []
    for s, fed, slots in units:
        t = trained[_folder(s)]
        key = (run_of(s), None if fed is None else run_of(fed), slots)
        row = {**s, "train_s": t["wall_s"], "final_flow_loss": t["stage2_last"]["flow"],
               **({"readout_loss": t["readout_last"]["readout"]} if "readout_last" in t else {}),
               "successes": {task: sum(r.success for r in by_job[(*key, task)]) for task in TASKS},
               "trials": {task: len(by_job[(*key, task)]) for task in TASKS}}
        if fed is not None:  # the readings' mean absolute error over all rollout steps, per slot, in metres
            recs_fed = [r for task in TASKS for r in by_job[(*key, task)]]
            w = np.array([r.steps + 1 for r in recs_fed], float)  # reads per episode: reset and every step
            err = np.array([r.extra["perceived_mean_abs_error"] for r in recs_fed])
            row |= {"positions_read_by": _folder(fed), "slots_read": list(recs_fed[0].extra["perceived_slots"]),
                    "rollout_abs_error_m": (w @ err / w.sum()).tolist()}
        rows.append(row)
    result: dict[str, Any] = {"tasks": list(TASKS), "episodes": a.episodes, "rows": rows,
                              "wall_s": time.perf_counter() - t0,
                              "run_line": run_line("studies/pixel_flow_probe.py", argv),
                              "environment": environment()}
    md = "\n".join([
        f"# Pixel flow probe ({result['run_line']})", "",
        "The table-3 `flow` row reading frames (`flow_obs=\"pixels\"`), training seed 0, 8 seen tasks x "
        f"{a.demos} demos, lambda = 1; {a.episodes} fixed episodes per task of at most 200 steps, clean scenes.", "",
        markdown_table(["flow reads", "camera", "frame", "encoder", "shift (px)", "encoder pretraining", "stage-2 steps",
                        "final flow loss",
                        "train s", *(f"{t} (successes)" for t in TASKS)],
                       [[_reads(r), r["camera"], r["frame_size"], r["encoder"], r["shift"],
                         _pretraining(r), r["steps"],
                         f"{r['final_flow_loss']:.3f}", f"{r['train_s']:.0f}",
                         *(f"{r['successes'][t]}/{r['trials'][t]}" for t in TASKS)] for r in rows]), ""])
    return publish(a.name, result, md, a.results)


if __name__ == "__main__":
    main()
