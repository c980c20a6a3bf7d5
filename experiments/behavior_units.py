"""BehaviorVLA's training units for benchmark worker processes: one training seed's models, cached as JSON.

Each function here takes one JSON-able payload (``args``: the training settings, which are also the
unit's cache fingerprint), trains into ``args["run"]`` with
:func:`vlapro_envs.experiments.behavior.build_behavior` (stage 1, eq. 13-16; stage 2, eq. 17) and
returns a small record (wall time, last log lines) that it also caches beside the models, so a
rerun with the same settings returns at once (``args["fresh"]`` retrains). They run on
:func:`vlapro_envs.experiments.units.map_units`, one payload per process:

* :func:`train_job`: stage 1 and the table-3 rows (:data:`vlapro_envs.policies.behavior_config.ABLATIONS`);
* :func:`perceive_job`: recorded demos replayed through a perception backbone (the perceived-state rows' data);
* :func:`encoder_job`: the flow's frame encoder pretrained once, shared by the pixel rows;
* :func:`variant_job`: extra full models on a seed's stage-1 VBE (``args["variants"]``);
* :func:`normalization_job`, :func:`prev_dropout_job`: a stage-1 VBE of their own, then full models on it.

CPU settings (documented departures from the paper's GPU recipe, appendix B): stage 1 runs
``args["stage1_steps"]`` steps at learning rate 1e-3, stage 2 ``args["stage2_steps"]`` at 1e-3
(:func:`model_size`). Used by ``benchmarks/behaviorvla_eval.py`` and ``benchmarks/behaviorvla_visual.py``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from vlapro_envs.experiments.results import cached_json, write_json

__all__ = [
    "worker_threads",
    "instruction_encoder",
    "model_size",
    "extra_frames",
    "build_record",
    "train_job",
    "perceive_job",
    "encoder_job",
    "variant_job",
    "normalization_job",
    "own_vbe_job",
    "prev_dropout_job",
]

_CACHE: dict[str, Any] = {}


def worker_threads() -> None:
    """One torch thread per worker process (the units run side by side) and EGL rendering unless set."""
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")


def instruction_encoder() -> Any:
    """The process's one :class:`~vlapro_envs.policies.base.InstructionEncoder` (built on first use)."""
    if "embed" not in _CACHE:
        from vlapro_envs.policies.base import InstructionEncoder

        _CACHE["embed"] = InstructionEncoder()
    return _CACHE["embed"]


def model_size(args: dict, vision: str = "state") -> tuple[Any, Any]:
    """``(Stage1Config, BehaviorVLAConfig)`` to start from for a job's model size: the small size
    (config defaults, as every state table before the presets) or ``args["preset"]``'s VBE and widths;
    the benchmarks' stage-1 steps and rates (1e-3) either way. ``args["image_encoder"]``, where given, is the
    frame encoder of the VBE and of the flow (:data:`vlapro_envs.policies.vision.IMAGE_ENCODERS`) and
    ``args["image_shift"]`` the flow's training shift in pixels; ``args["image_pretrain"]`` (steps) and
    ``args["image_frozen"]`` pretrain the flow's frame encoder on the demo states
    (``BehaviorVLAConfig.flow_image_pretrain``, ``flow_image_frozen``); ``args["image_wander"]``
    and ``args["image_expert"]`` episodes per training task join that pretraining (:func:`extra_frames`)."""
    from dataclasses import replace

    from vlapro_envs.policies.behavior_config import BehaviorVLAConfig, behavior_preset
    from vlapro_envs.policies.stage1 import Stage1Config

    if args.get("preset") is None:
        s1, base = Stage1Config(), BehaviorVLAConfig()
    else:
        s1, base = behavior_preset(args["preset"])
    vbe = {"vision": vision}
    if "image_encoder" in args:  # absent from every fingerprint before the option: those builds stay as they were
        vbe["image_encoder"] = args["image_encoder"]
        base = replace(base, flow_image_encoder=args["image_encoder"], flow_image_shift=args.get("image_shift", 0))
    if args.get("image_pretrain"):  # the flow's frame encoder pretrained on the demo states, optionally frozen
        base = replace(base, flow_obs=args.get("flow_obs", "pixels"), flow_image_pretrain=args["image_pretrain"],
                       flow_image_frozen=args.get("image_frozen", False))  # a frame-reading flow: the check needs it
    vision_lr = Stage1Config.vision_lr if args.get("vbe_encoder") else 1e-3  # a pretrained start: the paper's 1e-5
    return replace(s1, steps=args["stage1_steps"], lr=1e-3, vision_lr=vision_lr, vbe=replace(s1.vbe, **vbe)), base


def extra_frames(args: dict) -> tuple[Any, Any] | None:
    """The frame encoder's extra pretraining frames (None without them): ``args["image_wander"]`` episodes per
    training task of ``wandering_frames`` (the hand away from the objects) and ``args["image_expert"]`` of
    ``expert_frames`` (the scripted expert at work, every 2nd step), in scenes of look
    ``args["image_wander_visual"]`` (``gym.make(visual=...)``; clean where absent)."""
    if not (args.get("image_wander") or args.get("image_expert")):
        return None
    from vlapro_envs.experiments.behavior import expert_frames, wandering_frames

    kw = {"frame_size": args["frame_size"], "camera": args.get("camera"), "visual": args.get("image_wander_visual")}
    parts = ([wandering_frames(args["tasks"], args["image_wander"], **kw)] if args.get("image_wander") else []) + (
        [expert_frames(args["tasks"], args["image_expert"], every=2, **kw)] if args.get("image_expert") else [])
    return np.concatenate([f for f, _ in parts]), np.concatenate([st for _, st in parts])


def build_record(done: Path, args: dict, demos: Any, s1: Any, cfgs: dict) -> dict:
    """Train stage 1 and ``cfgs`` into ``args["run"]`` (:func:`~vlapro_envs.experiments.behavior.build_behavior`) and cache the record at ``done``.

    ``args["frame_encoder"]``, where given, is an :func:`encoder_job` folder whose pretrained frame
    encoder the pretraining rows copy (its extra frames are in it already); with
    ``args["vbe_encoder"]`` the pixel VBE's vision stream starts from it too (:func:`model_size`)."""
    from vlapro_envs.experiments.behavior import build_behavior

    t0 = time.perf_counter()
    shared = args.get("frame_encoder")
    r = build_behavior(demos, Path(args["run"]), seed=args["seed"], embed=instruction_encoder(), stage1=s1, configs=cfgs,
                       progress=False, pretrain_frames=None if shared else extra_frames(args), frame_encoder=shared,
                       vbe_encoder=bool(args.get("vbe_encoder")))
    out = {"fingerprint": args, "seconds": r["seconds"], "wall_s": time.perf_counter() - t0,
           "stage1_last": None if r["stage1"] is None else r["stage1"].log[-1],
           "stage2_last": {n: m.log[-1] for n, m in r["models"].items()}}
    write_json(done, out)
    return out


def train_job(args: dict) -> dict:
    """Stage 1 + the table-3 rows for one training seed; writes ``<run>/<config>/``.

    Optional keys (absent from the state table's fingerprints): ``configs`` (the rows to train,
    default all four; a job without a VBE row trains no stage 1), ``vision`` (the VBE's stream),
    ``flow_obs`` (what the flow reads), ``frame_size`` (the demos' frame side) and ``camera`` (their
    camera) for the pixel models, ``context_obs`` (what the frame context reads,
    ``BehaviorVLAConfig.context_obs``), ``preset`` (the model size), ``image_encoder`` and ``image_shift``
    (:func:`model_size`), ``perception`` (the backbone the demos under ``demos_root`` were perceived with, by
    :func:`perceive_job`: they are then refused unless perceived with nothing privileged; the normalisation
    statistics come from them, as all training does).
    """
    worker_threads()
    from dataclasses import replace

    from vlapro_envs.policies.behavior_config import ABLATIONS
    from vlapro_envs.experiments.behavior import load_training_demos

    run = Path(args["run"])
    names = args.get("configs", list(ABLATIONS))
    done = run / ("build.json" if "configs" not in args else f"build-{'_'.join(names).replace('+', '-')}.json")
    c = cached_json(done, args, args["fresh"])
    if c is not None:
        return c
    vision, flow_obs = args.get("vision", "state"), args.get("flow_obs", "state")
    pixels = vision == "pixels" or flow_obs != "state"
    demos = load_training_demos(args["tasks"], args["demos_root"], args["demos"], pixels=pixels,
                                frame_size=args.get("frame_size"), camera=args.get("camera"),
                                perceived=bool(args.get("perception")), progress=False)
    scale = args.get("prior_scale_max")  # fix 2 (docs/behaviorvla.md): the prior strength drawn over [0, max] in training
    s1, base = model_size(args, vision)
    cfgs = {n: replace(base, use_vbe=v, use_pbd=p, prior_scale_max=scale if p else None, steps=args["stage2_steps"],
                       lr=1e-3, flow_obs=flow_obs, context_obs=args.get("context_obs", "state"))
            for n, (v, p) in ABLATIONS.items() if n in names}
    return build_record(done, args, demos, s1, cfgs)


def perceive_job(args: dict) -> list[dict]:
    """``args["tasks"]``' demos under ``args["source"]`` replayed through the backbone ``args["perception"]`` into
    ``args["out"]`` with nothing privileged (:func:`vlapro_envs.experiments.demo_perceive.perceive_demos`,
    ``privileged="zero"``, frames of the visual conditions ``args["visual"]`` cycled over the episodes). The
    datasets are their own cache (a rerun keeps the ones perceived the same way), and the records (with the backbone's
    median error on the demos' frames, measured when they were perceived) are cached beside their root as
    ``<out>.<digest>.json``; one record per task."""
    worker_threads()
    from vlapro_envs.experiments.demo_perceive import perceive_demos
    from vlapro_envs.experiments.results import digest

    out_root = Path(args["out"])  # beside the datasets' root, not in it: the backbone's errors of the first run
    done = out_root.with_name(f"{out_root.name}.{digest(args)}.json")
    rows = perceive_demos(args["tasks"], args["source"], args["out"], perception=args["perception"],
                          visual=args["visual"], privileged="zero", progress=False)
    c = cached_json(done, args)
    if c is not None and all(r.skipped_existing for r in rows):
        return c["rows"]
    out = [{"task": r.task, "episodes": r.episodes, "env_steps": r.env_steps, "median_error_cm": r.median_error_cm,
            "wall_s": r.wall_s} for r in rows]
    write_json(done, {"fingerprint": args, "rows": out})
    return out


def encoder_job(args: dict) -> dict:
    """The flow's frame encoder pretrained once for one training seed, into ``<run>/frame_encoder/``.

    The job's keys are :func:`train_job`'s (``image_pretrain`` > 0, a frame-reading ``flow_obs``),
    plus ``threads`` (torch threads, default 1). The encoder is the plain flow row's own pretraining
    (:func:`vlapro_envs.experiments.behavior.build_frame_encoder`); train jobs given
    ``frame_encoder=<run>/frame_encoder`` copy it into every row.
    """
    worker_threads()
    import torch
    from dataclasses import replace

    from vlapro_envs.experiments.behavior import build_frame_encoder, load_training_demos

    torch.set_num_threads(int(args.get("threads", 1)))
    run = Path(args["run"])
    done = run / "frame_encoder.json"
    c = cached_json(done, args, args["fresh"])
    if c is not None and (run / "frame_encoder").is_dir():
        return c
    t0 = time.perf_counter()
    demos = load_training_demos(args["tasks"], args["demos_root"], args["demos"], pixels=True,
                                frame_size=args.get("frame_size"), camera=args.get("camera"), progress=False)
    s1, base = model_size(args, args.get("vision", "state"))
    cfg = replace(base, steps=args["stage2_steps"], lr=1e-3, flow_obs=args["flow_obs"])
    enc = build_frame_encoder(demos, run / "frame_encoder", cfg, seed=args["seed"], embed=instruction_encoder(), stage1=s1,
                              pretrain_frames=extra_frames(args))
    out = {"fingerprint": args, "wall_s": time.perf_counter() - t0, "extra_frames": enc.extra_frames,
           "readout_first": enc.readout_log[0]["readout"], "readout_last": enc.readout_log[-1]["readout"]}
    write_json(done, out)
    return out


def variant_job(args: dict) -> dict:
    """The ``args["variants"]`` rows for one training seed, on the VBE of its ``behaviorvla`` model.

    Each variant is cached on its own (``<run>/<folder>.variant.json``: the training settings and
    that variant's fields), so adding a variant trains only the new one."""
    worker_threads()
    from dataclasses import replace

    from vlapro_envs.experiments.behavior import build_behavior, load_training_demos

    run = Path(args["run"])
    common = {k: v for k, v in args.items() if k not in ("variants", "earlier")}
    earlier = cached_json(run / "variants.json", {**common, "variants": args.get("earlier", {})}, args["fresh"])
    todo, out = {}, {"seconds": {}, "wall_s": 0.0}
    for name, (folder, over) in args["variants"].items():
        fp = {**common, "variant": {"name": name, "folder": folder, "config": over}}
        marker = run / f"{folder}.variant.json"
        if earlier is not None and name in earlier["fingerprint"]["variants"] and not marker.is_file():
            write_json(marker, {"fingerprint": fp, "trained_with": "variants.json"})  # trained by an earlier run
        if cached_json(marker, fp, args["fresh"]) is None:
            todo[folder] = (over, fp, marker)
    if not todo:
        return out
    demos = load_training_demos(args["tasks"], args["demos_root"], args["demos"], progress=False)
    base = {"use_vbe": True, "use_pbd": True, "steps": args["stage2_steps"], "lr": 1e-3,
            "prior_scale_max": args["prior_scale_max"]}
    start = model_size(args)[1]
    cfgs = {folder: replace(start, **{**base, **over}) for folder, (over, _, _) in todo.items()}
    t0 = time.perf_counter()
    r = build_behavior(demos, run, seed=args["seed"], embed=instruction_encoder(), configs=cfgs, progress=False,
                       stage1_from=run / "behaviorvla")
    for folder, (_, fp, marker) in todo.items():
        write_json(marker, {"fingerprint": fp, "seconds": r["seconds"].get(folder)})
    out = {"seconds": r["seconds"], "wall_s": time.perf_counter() - t0}
    return out


def normalization_job(args: dict) -> dict:
    """The rows ``args["rows"]`` for one training seed: a stage-1 VBE trained on per-task
    statistics, then a full model per row on it (the same settings as the table's ``behaviorvla``
    row but ``normalization``). Cached in ``<run>/normalization.json`` (or ``args["cache"]``, for
    the paper-mask rows, whose ``prior_scale_max`` is None)."""
    worker_threads()
    return own_vbe_job(Path(args["run"]) / args.get("cache", "normalization.json"), args, {"normalization": "task"},
                       {folder: {"prior_scale_max": args["prior_scale_max"], "normalization": mode}
                        for folder, mode in args["rows"].values()})


def own_vbe_job(done: Path, args: dict, stage1: dict, rows: dict) -> dict:
    """A stage-1 VBE of the job's own (the table's settings with ``stage1``'s Stage1Config fields), then one full
    model per ``rows`` folder (the table's stage-2 settings with that row's BehaviorVLAConfig fields); cached at
    ``done`` under the job's ``args``."""
    from dataclasses import replace

    from vlapro_envs.experiments.behavior import load_training_demos

    c = cached_json(done, args, args["fresh"])
    if c is not None:
        return c
    demos = load_training_demos(args["tasks"], args["demos_root"], args["demos"], progress=False)
    s1, base = model_size(args)
    cfgs = {folder: replace(base, use_vbe=True, use_pbd=True, steps=args["stage2_steps"], lr=1e-3, **over)
            for folder, over in rows.items()}
    return build_record(done, args, demos, replace(s1, **stage1), cfgs)


def prev_dropout_job(args: dict) -> dict:
    """One ``a_{t-1}``-dropout row for one training seed: a stage-1 VBE trained with ``a_{t-1}`` dropout
    ``args["dropout"]``, then the paper-mask full model on it (the paper-mask row's settings otherwise).
    Cached in ``<run>/<folder>.json``."""
    worker_threads()
    return own_vbe_job(Path(args["run"]) / f"{args['folder']}.json", args, {"prev_action_dropout": args["dropout"]},
                       {args["folder"]: {"prior_scale_max": None}})
