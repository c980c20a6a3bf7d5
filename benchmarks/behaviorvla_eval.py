"""BehaviorVLA's evaluation on the suite: table-3 ablation, lambda / K / mask sweeps, prototype map, residual RL.

For each training seed: record (or reuse) expert demonstrations of the 8 seen tasks of the
pick-place / push family (:data:`vlapro_envs.experiments.behavior.BEHAVIOR_SEEN`), train stage 1 (the VBE,
eq. 13-16), build the prototype bank, and train the four rows of the paper's table 3 by eq. 17:
the flow policy alone, +VBE, +PBD, and both (:data:`vlapro_envs.policies.behavior_vla.ABLATIONS`).
``--train-tasks wide`` trains every state model on a bank of 21 tasks instead
(:data:`vlapro_envs.experiments.behavior.BEHAVIOR_SEEN_WIDE`); the evaluation tasks stay. Then:

1. **Ablation** (table 3): success of every configuration on 4 seen tasks (in distribution) and
   the family's 4 unseen tasks, ``--episodes`` fixed env seeds each (1000, 1001, ...), pooled
   over the training seeds, with two-level bootstrap 95 % CIs
   (:func:`vlapro_envs.experiments.stats.bootstrap_ci`). Every rollout cell is one job of the
   project's rollout engine (:mod:`vlapro_envs.experiments.engine`, method kind ``behaviorvla``),
   on local processes or Ray (``--backend``), checkpointed under ``<out>/cells``.
2. **Lambda sweep** (fig. 4): the full model at guidance strengths ``--lambdas``; the lambda
   with the best mean on the *seen* sweep tasks is then evaluated on every task (an extra
   table row, "behaviorvla (lambda=...)"): chosen without looking at unseen tasks.
3. **K sweep** (fig. 5): the full model retrieving ``--ks`` prototypes.
4. **Prototype map** (fig. 7): a 2-D PCA of the bank's ``z_proto``, coloured by task.
   And an open-loop check of the prior (:func:`prior_fit`) along held-out expert demos.
5. **Variants** (:data:`VARIANTS`): the mask sweep p = 0.2 / 0.8 (0.5 is the table's row), the
   detached prior and the paper's mask m in {0, 1}, each a full model trained on the same seed's
   VBE, on every task at lambda = 1; and flow+vbe and the paper-mask model with a share of their
   stage-2 rows reading a prototype retrieved without the episode's own task (``proto_task_out``),
   against their twins. And the normalisation rows (:data:`NORMALIZATION_ROWS`):
   per-task statistics and the earlier retrieved-task rule, on a VBE trained per task. Part
   ``phase_action``: the paper-mask model again with its phase step (eq. 7) fed the scripted expert's
   action at the same state, or no action, instead of its own executed ``a_{t-1}``
   (:data:`PHASE_DIAGNOSTICS`): how much the prior leans on the previous action. Part
   ``prev_action_dropout`` (:data:`PREV_DROPOUT_ROWS`): that model on a VBE trained with ``a_{t-1}`` dropped;
   part ``prev_action_dropout_lambda``: those rows' lambda sweeps, and each row at the lambda chosen on seen tasks.
   Part ``task_memory``: the paper-mask and dropout models on the unseen tasks with a few of each task's own
   demos added to the prototype bank (:data:`MEMORY_DEMOS`), against their training bank.
6. **Residual RL** (:mod:`residual_rl`): SB3 PPO and SAC corrections of the full model's prior on
   two unseen tasks, 3 seeds x 50k env steps, evaluated on the engine against the prior alone; then
   both again with TD3+BC's term toward the prior (``prior_bc``).
7. **Visual shift** (:mod:`behaviorvla_visual`): table 3 with pixel models trained on clean scenes,
   evaluated on clean and ``visual="randomized"`` scenes; once with frame encoders trained from
   scratch (part ``visual``), once with the flow's frame encoder pretrained on positions, wandering
   frames included, and shared by the four rows (part ``visual_pretrained``,
   :data:`behaviorvla_visual.PRETRAINED_ENCODER`), and once more with those wandering frames in
   randomised scenes and the VBE's vision stream started from that encoder (part ``visual_varied``,
   :data:`behaviorvla_visual.VARIED_ENCODER`), and once with the experts' episodes in randomised scenes added to
   that pretraining (part ``visual_expert``, :data:`behaviorvla_visual.EXPERT_ENCODER`); the last again with the
   flow+pbd row's frame context reading frames (part ``visual_frame_context``, the same models and cells otherwise).

Every table row also has its paired difference to the plain flow (rliable, over training seed x task).

CPU settings (documented departures from the paper's GPU recipe, appendix B): stage 1 runs
``--stage1-steps`` steps at learning rate 1e-3 for every group (our vision encoder is a linear
state embedding trained from scratch, not a pretrained CNN that a 1e-5 rate would preserve);
stage 2 ``--stage2-steps`` steps at 1e-3, batch 256. Everything else is the config default.

Every unit (a training seed's models, one evaluation cell, one residual run) is cached as JSON under
``--out`` and reused on a rerun with the same settings (``--fresh`` ignores the cache), so an
interrupted run resumes. Results: ``docs/results/behaviorvla_ablation.{json,md}`` and PNGs
``behaviorvla_{ablation,lambda,k,prototypes}.png``, and ``behaviorvla_residual.{json,md,png}``.

    python benchmarks/behaviorvla_eval.py                 # the full run (see README for its time)
    python benchmarks/behaviorvla_eval.py --quick         # 1 seed, 10 episodes, short training
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from _common import (RESULTS, ROOT, cached_json, digest, environment, markdown_table, pool_map, run_line,
                     write_json, write_png, write_text)

EVAL_SEEN = ("pick-place", "pick-place-behind", "push", "block-place")
VARIANTS = {  # table row -> (model folder, BehaviorVLAConfig fields over the full model's); trained on its VBE
    "behaviorvla (p=0.2)": ("variant-p0.2", {"prior_keep": 0.2}),
    "behaviorvla (p=0.8)": ("variant-p0.8", {"prior_keep": 0.8}),
    "behaviorvla (detached prior)": ("variant-detached", {"detach_prior": True}),
    "behaviorvla (paper mask m in {0,1})": ("variant-paper-mask", {"prior_scale_max": None}),
    "flow+pbd (paper mask m in {0,1})": ("variant-pbd-paper-mask", {"use_vbe": False, "prior_scale_max": None}),
    "flow+vbe (leave-task-out 0.5)": ("variant-vbe-task-out0.5",
                                      {"use_pbd": False, "prior_scale_max": None, "proto_task_out": 0.5}),
    "behaviorvla (paper mask, leave-task-out 0.5)": ("variant-paper-mask-task-out0.5",
                                                     {"prior_scale_max": None, "proto_task_out": 0.5}),
    "flow+vbe (leave-task-out 1.0)": ("variant-vbe-task-out1.0",
                                      {"use_pbd": False, "prior_scale_max": None, "proto_task_out": 1.0}),
}
"""The mask sweep (p = 0.2 / 0.5 / 0.8; 0.5 is the table's row), the detached prior and the paper's
mask, each a full model trained by eq. 17 on the same seed's stage-1 VBE and bank; and three rows whose
readers of ``z_proto`` also train on prototypes retrieved without the episode's own task
(``BehaviorVLAConfig.proto_task_out``, ours), against their twins in :data:`TASK_OUT_TWINS`."""
TASK_OUT_TWINS = {"flow+vbe (leave-task-out 0.5)": "flow+vbe", "flow+vbe (leave-task-out 1.0)": "flow+vbe",
                  "behaviorvla (paper mask, leave-task-out 0.5)": "behaviorvla (paper mask m in {0,1})"}
"""Each leave-task-out row -> the row trained the same way but on leave-one-out prototypes only."""
EARLIER_VARIANTS = {k: VARIANTS[k] for k in list(VARIANTS)[:4]}  # trained together before per-variant caching
PAPER_MASK = "behaviorvla (paper mask m in {0,1})"
NORMALIZATION_ROWS = {  # table row -> (model folder, BehaviorVLAConfig.normalization); on a VBE trained per task
    "behaviorvla (per-task statistics)": ("norm-task", "task"),
    "behaviorvla (retrieved task's statistics, the earlier rule)": ("norm-retrieved", "retrieved"),
}
"""Fix 1's ablation: appendix B.1.1's per-task statistics (looked up by the episode's task, pooled
where it has none) and the earlier build's rule (the top-1 retrieved prototype's task), both full
models on a second stage-1 VBE per seed, ``Stage1Config(normalization="task")``; the table's
``behaviorvla`` row is the pooled one."""
NORMALIZATION_PAPER_MASK_ROWS = {  # the same two rows with the paper's mask m in {0, 1} (prior_scale_max None)
    "behaviorvla (per-task statistics, paper mask)": ("norm-task-paper-mask", "task"),
    "behaviorvla (retrieved task's statistics, paper mask)": ("norm-retrieved-paper-mask", "retrieved"),
}
"""Fix 1's ablation under the paper's recipe (eq. 19's mask, no fix 2): compared with the pooled
:data:`PAPER_MASK` row, the table's best full model."""
PREV_DROPOUT_ROWS = {  # table row -> (model folder, Stage1Config.prev_action_dropout); the paper's mask otherwise
    "behaviorvla (paper mask, a_(t-1) dropout 0.5)": ("aprev-dropout0.5-paper-mask", 0.5),
    "behaviorvla (paper mask, a_(t-1) dropout 0.8)": ("aprev-dropout0.8-paper-mask", 0.8),
}
"""The :data:`PAPER_MASK` model on a stage-1 VBE trained with ``a_{t-1}`` dropped at that rate (ours, not the
paper's: against the copycat shortcut through eq. 7's action input), one VBE per row and training seed."""
PRIOR_BC = 2.5
"""PPO and SAC held to the prior: TD3+BC's alpha toward a zero correction (TD3+BC's published default)."""
PHASE_DIAGNOSTICS = ("expert", "none")  # the phase_action part's rows besides eq. 7's executed a_(t-1)
MEMORY_DEMOS = 5
"""Part ``task_memory``: how many of an unseen task's own held-out demos (:data:`HELDOUT_SEED0`..) join the bank."""
HELDOUT_SEED0 = 500
"""First seed of the held-out demos (:func:`prior_fit`, part ``task_memory``): neither a training demo's seed
(0..) nor an evaluation episode's (:data:`EVAL_SEED0`..)."""
MEMORY_LAMBDAS = (0.5, 1.0)
"""Part ``task_memory``'s guidance strengths: the lambdas chosen on seen tasks for the models it runs."""
VISUAL_PARTS = ("visual", "visual_pretrained", "visual_varied", "visual_expert", "visual_frame_context")
"""The pixel table-3 parts (:mod:`behaviorvla_visual`), from frame encoders trained from scratch to one pretrained on
varied scenes with the experts' episodes."""
EVAL_SEED0 = 1000
EARLIER_BUILD = "docs/results/previous_build/behaviorvla_ablation.json"
"""The earlier build's results (retrieved-task normalisation, the paper's mask; the same sweep tasks
and episode seeds): its lambda sweep is drawn beside this build's."""
_CACHE: dict[str, Any] = {}


def _threads() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")


def _embed() -> Any:
    if "embed" not in _CACHE:
        from vlapro_envs.policies.base import InstructionEncoder

        _CACHE["embed"] = InstructionEncoder()
    return _CACHE["embed"]


# -- jobs (run in worker processes) --------------------------------------------------------------


def _size(args: dict, vision: str = "state") -> tuple[Any, Any]:
    """``(Stage1Config, BehaviorVLAConfig)`` to start from for a job's model size: the small size
    (config defaults, as every state table before the presets) or ``args["preset"]``'s VBE and widths;
    this script's stage-1 steps and rates either way. ``args["image_encoder"]``, where given, is the
    frame encoder of the VBE and of the flow (:data:`vlapro_envs.policies.vision.IMAGE_ENCODERS`) and
    ``args["image_shift"]`` the flow's training shift in pixels; ``args["image_pretrain"]`` (steps) and
    ``args["image_frozen"]`` pretrain the flow's frame encoder on the demo states
    (``BehaviorVLAConfig.flow_image_pretrain``, ``flow_image_frozen``); ``args["image_wander"]``
    and ``args["image_expert"]`` episodes per training task join that pretraining (:func:`_extra_frames`)."""
    from dataclasses import replace

    from vlapro_envs.policies.behavior_vla import BehaviorVLAConfig, behavior_preset
    from vlapro_envs.policies.stage1 import Stage1Config
    from vlapro_envs.policies.vbe import VBEConfig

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


def _extra_frames(args: dict) -> tuple[Any, Any] | None:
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


def _build_record(done: Path, args: dict, demos: Any, s1: Any, cfgs: dict) -> dict:
    """Train stage 1 and ``cfgs`` into ``args["run"]`` (:func:`build_behavior`) and cache the record at ``done``.

    ``args["frame_encoder"]``, where given, is an :func:`encoder_job` folder whose pretrained frame
    encoder the pretraining rows copy (its extra frames are in it already); with
    ``args["vbe_encoder"]`` the pixel VBE's vision stream starts from it too (:func:`_size`)."""
    from vlapro_envs.experiments.behavior import build_behavior

    t0 = time.perf_counter()
    shared = args.get("frame_encoder")
    r = build_behavior(demos, Path(args["run"]), seed=args["seed"], embed=_embed(), stage1=s1, configs=cfgs,
                       progress=False, pretrain_frames=None if shared else _extra_frames(args), frame_encoder=shared,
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
    (:func:`_size`).
    """
    _threads()
    from dataclasses import replace

    from vlapro_envs.policies.behavior_vla import ABLATIONS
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
                                frame_size=args.get("frame_size"), camera=args.get("camera"), progress=False)
    scale = args.get("prior_scale_max")  # fix 2 (docs/behaviorvla.md): the prior strength drawn over [0, max] in training
    s1, base = _size(args, vision)
    cfgs = {n: replace(base, use_vbe=v, use_pbd=p, prior_scale_max=scale if p else None, steps=args["stage2_steps"],
                       lr=1e-3, flow_obs=flow_obs, context_obs=args.get("context_obs", "state"))
            for n, (v, p) in ABLATIONS.items() if n in names}
    return _build_record(done, args, demos, s1, cfgs)


def encoder_job(args: dict) -> dict:
    """The flow's frame encoder pretrained once for one training seed, into ``<run>/frame_encoder/``.

    The job's keys are :func:`train_job`'s (``image_pretrain`` > 0, a frame-reading ``flow_obs``),
    plus ``threads`` (torch threads, default 1). The encoder is the plain flow row's own pretraining
    (:func:`vlapro_envs.experiments.behavior.build_frame_encoder`); train jobs given
    ``frame_encoder=<run>/frame_encoder`` copy it into every row.
    """
    _threads()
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
    s1, base = _size(args, args.get("vision", "state"))
    cfg = replace(base, steps=args["stage2_steps"], lr=1e-3, flow_obs=args["flow_obs"])
    enc = build_frame_encoder(demos, run / "frame_encoder", cfg, seed=args["seed"], embed=_embed(), stage1=s1,
                              pretrain_frames=_extra_frames(args))
    out = {"fingerprint": args, "wall_s": time.perf_counter() - t0, "extra_frames": enc.extra_frames,
           "readout_first": enc.readout_log[0]["readout"], "readout_last": enc.readout_log[-1]["readout"]}
    write_json(done, out)
    return out


def variant_job(args: dict) -> dict:
    """The :data:`VARIANTS` rows for one training seed, on the VBE of its ``behaviorvla`` model.

    Each variant is cached on its own (``<run>/<folder>.variant.json``: the training settings and
    that variant's fields), so adding a variant trains only the new one."""
    _threads()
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
    start = _size(args)[1]
    cfgs = {folder: replace(start, **{**base, **over}) for folder, (over, _, _) in todo.items()}
    t0 = time.perf_counter()
    r = build_behavior(demos, run, seed=args["seed"], embed=_embed(), configs=cfgs, progress=False,
                       stage1_from=run / "behaviorvla")
    for folder, (_, fp, marker) in todo.items():
        write_json(marker, {"fingerprint": fp, "seconds": r["seconds"].get(folder)})
    out = {"seconds": r["seconds"], "wall_s": time.perf_counter() - t0}
    return out


def normalization_job(args: dict) -> dict:
    """The :data:`NORMALIZATION_ROWS` for one training seed: a stage-1 VBE trained on per-task
    statistics, then a full model per row on it (the same settings as the table's ``behaviorvla``
    row but ``normalization``). Cached in ``<run>/normalization.json`` (or ``args["cache"]``, for
    :data:`NORMALIZATION_PAPER_MASK_ROWS`, whose ``prior_scale_max`` is None)."""
    _threads()
    return _own_vbe_job(Path(args["run"]) / args.get("cache", "normalization.json"), args, {"normalization": "task"},
                        {folder: {"prior_scale_max": args["prior_scale_max"], "normalization": mode}
                         for folder, mode in args["rows"].values()})


def _own_vbe_job(done: Path, args: dict, stage1: dict, rows: dict) -> dict:
    """A stage-1 VBE of the job's own (the table's settings with ``stage1``'s Stage1Config fields), then one full
    model per ``rows`` folder (the table's stage-2 settings with that row's BehaviorVLAConfig fields); cached at
    ``done`` under the job's ``args``."""
    from dataclasses import replace

    from vlapro_envs.experiments.behavior import load_training_demos

    c = cached_json(done, args, args["fresh"])
    if c is not None:
        return c
    demos = load_training_demos(args["tasks"], args["demos_root"], args["demos"], progress=False)
    s1, base = _size(args)
    cfgs = {folder: replace(base, use_vbe=True, use_pbd=True, steps=args["stage2_steps"], lr=1e-3, **over)
            for folder, over in rows.items()}
    return _build_record(done, args, demos, replace(s1, **stage1), cfgs)


def prev_dropout_job(args: dict) -> dict:
    """One :data:`PREV_DROPOUT_ROWS` row for one training seed: a stage-1 VBE trained with ``a_{t-1}`` dropout
    ``args["dropout"]``, then the paper-mask full model on it (the :data:`PAPER_MASK` row's settings otherwise).
    Cached in ``<run>/<folder>.json``."""
    _threads()
    return _own_vbe_job(Path(args["run"]) / f"{args['folder']}.json", args, {"prev_action_dropout": args["dropout"]},
                        {args["folder"]: {"prior_scale_max": None}})


def _heldout_demos(out: Path, tasks: Sequence[str], episodes: int) -> Path:
    """``<out>/heldout_demos``, with ``episodes`` expert demos of each task from seed :data:`HELDOUT_SEED0` (recorded
    where missing, and checked to hold that many)."""
    from vlapro_envs.experiments.behavior import load_training_demos

    root = out / "heldout_demos"
    load_training_demos(tasks, root, episodes, seed=HELDOUT_SEED0, progress=False)
    return root


def prior_fit(out: Path, seed: int, tasks: Sequence[str], episodes: int = 5) -> dict:
    """Open-loop check of the PBD prior along held-out expert demos (seeds :data:`HELDOUT_SEED0`..): at every
    phase step (each ``replan`` steps, the online path of eq. 6-10 fed the expert's own states and
    actions) the prior mean's squared error against the expert's next ``H`` actions, next to that of
    the demo's mean action; and how often the top-1 retrieved prototype is the task's own."""
    from vlapro_envs.policies.behavior_vla import OnlinePrior, load_behavior_vla
    from vlapro_envs.experiments.demos import load_demos

    root = _heldout_demos(out, tasks, episodes)
    result: dict[str, dict] = {}
    for name in ("flow+pbd", "behaviorvla"):
        model = load_behavior_vla(out / f"seed_{seed}" / name)
        for t in tasks:
            prior_err, mean_err, own = [], [], []
            for ep in load_demos(t, root=root)[:episodes]:
                obs = np.asarray(ep.observations, np.float32)
                act = np.asarray(ep.actions, np.float32)
                online = OnlinePrior(model, _embed())
                online.begin(obs[:1], [ep.instruction])
                if online.retrieved and online.retrieved[0]:
                    own.append(online.retrieved[0][0] == t)
                for f in range(0, len(act), model.replan):
                    _, prior = online.observe(obs[f:f + 1], None if f == 0 else act[f - 1:f])
                    target = act[f:f + model.config.horizon]
                    prior_err.append(float(((prior.mean[0, :len(target)].numpy() - target) ** 2).mean()))
                    mean_err.append(float(((target - act.mean(0)) ** 2).mean()))
            result.setdefault(name, {})[t] = {
                "prior_mse": float(np.mean(prior_err)), "mean_action_mse": float(np.mean(mean_err)),
                "top1_own_task": None if not own else float(np.mean(own)), "episodes": episodes,
                "demo_seeds": [HELDOUT_SEED0, HELDOUT_SEED0 + episodes - 1]}
    return result


# -- orchestration ---------------------------------------------------------------------------------


def _phase_action_part(a: argparse.Namespace, got: dict, models: Mapping[str, str], tasks: dict,
                       seeds: Sequence[int]) -> dict:
    """Each model (``{row name: folder}``) with its phase step (eq. 7) fed the executed ``a_{t-1}`` (its table
    row), the scripted expert's action at the same state, or none
    (:data:`~vlapro_envs.experiments.behavior.PHASE_ACTIONS`), on every task: per training seed and pooled,
    with the paired difference to the executed action's row."""
    every = tasks["seen"] + tasks["unseen"]
    out: dict[str, Any] = {}
    for name, folder in models.items():
        own = _cell_jobs(a, a.out, seeds, [folder], every, [1.0], [5], a.episodes)
        cells = [{**c, "phase_action": "executed"} for c in own]
        for pa in PHASE_DIAGNOSTICS:
            cells += _cell_jobs(a, a.out, seeds, [folder], every, [1.0], [5], a.episodes,
                                params=(("phase_action", pa),))
        res = _run_cells(a, cells, f"phase-action cells ({folder})")  # the executed rows: the table row's own cells
        got[f"phase_action:{folder}"] = res[len(own):]
        rec: dict[str, Any] = {"folder": folder}
        for split in ("seen", "unseen"):
            pick = [(j, r) for j, r in zip(cells, res) if j["task"] in tasks[split]]
            rows = _rate_table([j for j, _ in pick], [r for _, r in pick], "phase_action", tasks[split], seeds)
            for row in rows.values():
                row["per_seed"] = {str(sd): float(np.mean([np.mean(row[t]["flags"][sd]) for t in tasks[split]]))
                                   for sd in seeds}
            rec[split] = rows
            rec[f"{split}_versus_executed"] = _versus_flow(rows, tasks[split], seeds, baseline="executed")
        out[name] = rec
    return out


def _task_memory_part(a: argparse.Namespace, got: dict, models: Mapping[str, str], tasks: dict,
                      seeds: Sequence[int]) -> dict:
    """Each model (``{row name: folder}``) on the unseen tasks with :data:`MEMORY_DEMOS` of the task's own
    held-out demos added to its prototype bank, or alone in it (an oracle of retrieval; engine params
    ``memory_demos`` and ``memory``, :func:`~vlapro_envs.policies.behavior_vla.with_memory`), at each of
    :data:`MEMORY_LAMBDAS`, beside the same model with its training bank (the table's cells) and the plain flow.
    Paired differences over (training seed, task); and how often eq. 6's top-1 prototype, and how many of the K
    fused, are the task's own."""
    unseen = tasks["unseen"]
    root = _heldout_demos(a.out, unseen, MEMORY_DEMOS).resolve()
    banks = {f"+ {MEMORY_DEMOS} own demos": "add", f"only {MEMORY_DEMOS} own demos": "replace"}  # row -> memory mode
    out: dict[str, Any] = {"demos": MEMORY_DEMOS, "demo_seeds": [HELDOUT_SEED0, HELDOUT_SEED0 + MEMORY_DEMOS - 1],
                           "lambdas": list(MEMORY_LAMBDAS), "models": {}}
    flow = [{**c, "row": "flow"} for c in _cell_jobs(a, a.out, seeds, ["flow"], unseen, [1.0], [5], a.episodes)]
    for name, folder in models.items():
        cells = list(flow)
        for g in MEMORY_LAMBDAS:
            cells += [{**c, "row": f"training bank, lambda={g:g}"}
                      for c in _cell_jobs(a, a.out, seeds, [folder], unseen, [g], [5], a.episodes)]
            for bank, mode in banks.items():
                cells += [{**c, "row": f"{bank}, lambda={g:g}"}
                          for c in _cell_jobs(a, a.out, seeds, [folder], unseen, [g], [5], a.episodes,
                                              params=(("memory_demos", MEMORY_DEMOS),
                                                      *((("memory", mode),) if mode != "add" else ())),  # add: default
                                              options=(("memory_root", str(root)),))]
        res = _run_cells(a, cells, f"task-memory cells ({folder})")
        got[f"task_memory:{folder}"] = res[len(flow):]
        rows = _rate_table(cells, res, "row", unseen, seeds)
        rec: dict[str, Any] = {"folder": folder, "rows": rows, "versus_flow": _versus_flow(rows, unseen, seeds)}
        rec["memory_versus_training_bank"] = {}
        for g in MEMORY_LAMBDAS:
            same = {k: rows[k] for k in (f"training bank, lambda={g:g}", *(f"{b}, lambda={g:g}" for b in banks))}
            rec["memory_versus_training_bank"][f"{g:g}"] = _versus_flow(same, unseen, seeds, baseline=next(iter(same)))
        own = {}
        for c, r in zip(cells, res):
            if "own demos" in c["row"] and r.get("retrieved"):
                o = own.setdefault(c["row"], {"top1": [], "fused": []})
                o["top1"] += [float(x[0] == c["task"]) for x in r["retrieved"]]
                o["fused"] += [float(np.mean([t == c["task"] for t in x])) for x in r["retrieved"]]
        rec["own_prototypes"] = {k: {"top1": float(np.mean(v["top1"])), "fused": float(np.mean(v["fused"]))}
                                 for k, v in own.items()}
        out["models"][name] = rec
    return out


def _cell_jobs(a: argparse.Namespace, out: Path, seeds: Sequence[int], configs: Sequence[str], tasks: Sequence[str],
               guidances: Sequence[float], ks: Sequence[int], episodes: int, env_kwargs: Any = (),
               max_steps: int = 500, subdir: Mapping[str, str] | None = None,
               params: Sequence[tuple[str, Any]] = (), options: Sequence[tuple[str, Any]] = ()) -> list[dict]:
    """One rollout-engine job per cell (model, task, lambda, K) over ``episodes`` fixed env seeds.

    ``env_kwargs``: extra ``gym.make`` arguments of every cell's envs (e.g. ``{"visual": "randomized"}``);
    ``max_steps``: the episode limit (Meta-World's 500); ``subdir``: config -> the folder under
    ``<out>/seed_<s>`` that holds its model (default: ``<out>/seed_<s>/<config>``); ``params``: more method
    parameters of every cell (e.g. ``(("phase_action", "expert"),)``); ``options``: job options of every cell (not
    part of its identity, e.g. ``(("memory_root", ...),)``)."""
    from vlapro_envs.experiments.engine import Job, Method

    env_seeds = tuple(range(EVAL_SEED0, EVAL_SEED0 + episodes))
    cells = []
    for s in seeds:
        for c in configs:
            for t in tasks:
                for g in guidances:
                    for k in ks:
                        job = Job(Method("behaviorvla", params=(("config", c), ("guidance", float(g)), ("K", int(k)),
                                                                *params)),
                                  t, env_seeds, s, str((out / f"seed_{s}" / (subdir or {}).get(c, "") / c).resolve()),
                                  max_steps,
                                  env_kwargs=env_kwargs, options=options)
                        cells.append({"job": job, "task": t, "guidance": g, "K": k, "seed": s, "config": c,
                                      "env_kwargs": dict(job.env_kwargs), **dict(params)})
    return cells


def _run_cells(a: argparse.Namespace, cells: Sequence[dict], desc: str) -> list[dict]:
    """Run cells on the rollout engine (checkpointed under ``<out>/cells``); ``{"successes": [...]}`` per cell."""
    from vlapro_envs.experiments.engine import make_backend, run_jobs

    if not cells:
        return []
    jobs = list(dict.fromkeys(c["job"] for c in cells))  # a sweep cell may be a table cell too (same lambda, K, seeds)
    t0 = time.perf_counter()
    records = run_jobs(jobs, make_backend(a.backend, workers=a.workers, address=a.address),
                       checkpoint_dir=a.out / "cells", fresh=a.fresh, desc=desc)
    wall = (time.perf_counter() - t0) / len(jobs)
    by_job, i = {}, 0
    for j in jobs:
        recs = records[i:i + len(j.seeds)]
        by_job[j] = {"successes": [bool(r.success) for r in recs], "seeds": list(j.seeds), "wall_s": wall}
        if all("retrieved" in r.extra for r in recs):  # eq. 6's fused prototypes' tasks, per episode
            by_job[j]["retrieved"] = [list(r.extra["retrieved"]) for r in recs]
        i += len(j.seeds)
    return [by_job[c["job"]] for c in cells]


def _train_args(a: argparse.Namespace, out: Path, s: int) -> dict:
    return {"run": str(out / f"seed_{s}"), "seed": s, "tasks": list(a.train_tasks), "demos_root": str(a.demos_root),
            "demos": a.demos, "stage1_steps": a.stage1_steps, "stage2_steps": a.stage2_steps, "fresh": a.fresh,
            "prior_scale_max": a.prior_scale_max,
            **({} if a.preset == "small" else {"preset": a.preset})}


def _extra_rows(a: argparse.Namespace, result: dict, rows: dict, tasks: dict, seeds: Sequence[int],
                desc: str) -> list[dict]:
    """Table-3 rows of extra models (``{row name: (model folder, uses the VBE, uses the PBD)}``), every task at
    lambda = 1, K = 5: run their cells and add the rows to ``result["ablation"]``; returns the cells' results."""
    folders = [f for f, _, _ in rows.values()]
    cells = _cell_jobs(a, a.out, seeds, folders, tasks["seen"] + tasks["unseen"], [1.0], [5], a.episodes)
    res = _run_cells(a, cells, desc)
    for name, (folder, vbe, pbd) in rows.items():
        result["ablations"][name] = [vbe, pbd]
        for split in ("seen", "unseen"):
            pick = [(j, r) for j, r in zip(cells, res) if j["task"] in tasks[split] and j["config"] == folder]
            row = _rate_table([j for j, _ in pick], [r for _, r in pick], "config", tasks[split], seeds)
            result["ablation"][split][name] = row[folder]
    return res


def _rate_table(cells: list[dict], results: list[dict], by: str, tasks: Sequence[str], seeds: Sequence[int]) -> dict:
    """{row value: {task: {successes, trials, seeds}, "mean", "ci"}} pooled over training seeds."""
    from vlapro_envs.experiments.stats import bootstrap_ci

    rows: dict[Any, dict] = {}
    for j, r in zip(cells, results):
        row = rows.setdefault(j[by], {})
        cell = row.setdefault(j["task"], {"successes": 0, "trials": 0, "seeds": [], "flags": {}})
        cell["successes"] += sum(r["successes"])
        cell["trials"] += len(r["successes"])
        cell["seeds"].append(j["seed"])
        cell["flags"][j["seed"]] = r["successes"]
    out = {}
    for key, row in rows.items():
        flags = np.array([[row[t]["flags"][s] for t in tasks] for s in seeds], dtype=float)
        m, lo, hi = bootstrap_ci(flags)
        out[key] = {t: {k: row[t][k] for k in ("successes", "trials", "seeds", "flags")} for t in tasks}
        out[key]["mean"] = m
        out[key]["ci95"] = [lo, hi]
    return out


def _sweep_table(cells: list[dict], results: list[dict], by: str, sweep_tasks: Sequence[str], tasks: dict,
                 seeds: Sequence[int]) -> dict:
    """{split: {value of ``by``: rate row}} of a sweep over the sweep tasks of each split."""
    out = {}
    for split in ("seen", "unseen"):
        st = [t for t in sweep_tasks if t in tasks[split]]
        sel = [(j, r) for j, r in zip(cells, results) if j["task"] in st]
        table = _rate_table([j for j, _ in sel], [r for _, r in sel], by, st, seeds)
        out[split] = {str(k): v for k, v in table.items()}
    return out


def _chosen_lambda_row(a: argparse.Namespace, result: dict, got: dict, folder: str, name: str, sweep: dict,
                       tasks: dict, seeds: Sequence[int]) -> None:
    """Pick lambda by the best mean on the *seen* sweep tasks (ties: the smaller) and add the model at that
    lambda on every task as a table row "<name> (lambda=...)": chosen without looking at unseen tasks."""
    seen = sweep["seen"]
    best = float(max(sorted(seen, key=float), key=lambda x: seen[x]["mean"]))
    result.setdefault("lambda_selected_by_model", {})[name] = best
    if folder == "behaviorvla":
        result["lambda_selected"] = best
    sel = _cell_jobs(a, a.out, seeds, [folder], tasks["seen"] + tasks["unseen"], [best], [5], a.episodes)
    res = _run_cells(a, sel, f"{name} at lambda={best:g}")
    got[f"lambda_selected:{folder}"] = res
    row_name = f"{name} (lambda={best:g}, chosen on seen)"
    result["ablations"][row_name] = [True, True]
    for split in ("seen", "unseen"):
        pick = [(j, r) for j, r in zip(sel, res) if j["task"] in tasks[split]]
        row = _rate_table([j for j, _ in pick], [r for _, r in pick], "config", tasks[split], seeds)
        result["ablation"][split][row_name] = row[folder]


def _lambda_choice(a: argparse.Namespace, result: dict, got: dict, folder: str, name: str,
                   sweep_tasks: Sequence[str], tasks: dict, seeds: Sequence[int]) -> dict:
    """A full model's lambda sweep (``--lambdas`` on the sweep tasks), then its row at the lambda chosen on seen
    tasks (:func:`_chosen_lambda_row`); returns the sweep table."""
    pj = _cell_jobs(a, a.out, seeds, [folder], sweep_tasks, [float(x) for x in a.lambdas.split(",")], [5],
                    a.sweep_episodes)
    sweep = _sweep_table(pj, _run_cells(a, pj, f"lambda sweep ({folder})"), "guidance", sweep_tasks, tasks, seeds)
    _chosen_lambda_row(a, result, got, folder, name, sweep, tasks, seeds)
    return sweep


def _versus_flow(rows: dict, tasks: Sequence[str], seeds: Sequence[int], baseline: str = "flow") -> dict:
    """Each row's mean paired difference to ``baseline`` (default the plain flow) over (training seed, task),
    with rliable's stratified-bootstrap 95 % CI (:func:`vlapro_envs.experiments.stats.aggregate`)."""
    from vlapro_envs.experiments.stats import aggregate

    scores = {}
    for name, row in rows.items():
        per = np.zeros((len(seeds), len(tasks)))
        for ti, t in enumerate(tasks):
            flags = row[t]["flags"]
            for si, sd in enumerate(seeds):
                per[si, ti] = float(np.mean(flags[str(sd)] if str(sd) in flags else flags[sd]))
        scores[name] = per
    agg = aggregate(scores, baseline=baseline)
    return {n: {"diff": agg[n]["diff_vs_base"], "diff_ci95": agg[n]["diff_ci95"]} for n in rows if n != baseline}


def _plots(result: dict, out_dir: Path, bank_path: Path | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    abl = result["ablation"]
    names = list(abl["seen"])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2 + 0.2 * -(-len(names) // 2)), sharey=True, layout="constrained")
    w = 0.8 / len(names)
    for ax, split in zip(axes, ("seen", "unseen")):
        tasks = result["tasks"][split]
        for i, n in enumerate(names):
            rates = [abl[split][n][t]["successes"] / abl[split][n][t]["trials"] for t in tasks]
            ax.bar(np.arange(len(tasks)) + i * w, rates, w, color=f"C{i}",
                   label=f"{n} (seen {abl['seen'][n]['mean']:.2f}, unseen {abl['unseen'][n]['mean']:.2f})")
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - w / 2, tasks, rotation=20, ha="right", fontsize=8)
        ax.set_title(f"{split} tasks")
        ax.set_ylim(0, 1.0)
    axes[0].set_ylabel("success rate")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=8)
    files.append(_save(fig, out_dir / "behaviorvla_ablation.png"))
    for name, xlabel in (("lambda", "guidance strength lambda"), ("k", "retrieved prototypes K")):
        sweep = result.get(f"{name}_sweep")
        if not sweep:
            continue
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        curves = [(sweep, "prior strength drawn in training", "-")]
        if name == "lambda" and result.get("lambda_sweep_paper_mask"):
            curves.append((result["lambda_sweep_paper_mask"], "paper mask", "--"))
        if name == "lambda" and result.get("lambda_sweep_earlier_build"):
            curves.append((result["lambda_sweep_earlier_build"], "earlier build", ":"))
        for sw, label, ls in curves:
            for split in ("seen", "unseen"):
                xs = sorted(sw[split], key=float)
                ys = [sw[split][x]["mean"] for x in xs]
                lo = [sw[split][x]["ci95"][0] for x in xs]
                hi = [sw[split][x]["ci95"][1] for x in xs]
                ax.errorbar([float(x) for x in xs], ys, yerr=[np.subtract(ys, lo), np.subtract(hi, ys)], marker="o",
                            capsize=3, ls=ls, label=f"{split}, {label}" if len(curves) > 1 else split)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mean success")
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        files.append(_save(fig, out_dir / f"behaviorvla_{name}.png"))
    if bank_path is not None:
        from vlapro_envs.memory.prototypes import PrototypeBank

        bank = PrototypeBank.load(bank_path)
        z = bank.prototypes.numpy()
        zc = z - z.mean(0)
        _, _, vt = np.linalg.svd(zc, full_matrices=False)
        xy = zc @ vt[:2].T
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for t in sorted(set(bank.tasks)):
            m = np.array([x == t for x in bank.tasks])
            ax.scatter(xy[m, 0], xy[m, 1], s=12, label=t)
        ax.set_title("behavior prototypes z_proto (PCA, seed 0)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        files.append(_save(fig, out_dir / "behaviorvla_prototypes.png"))
    return files


def _save(fig: Any, path: Path) -> str:
    return write_png(fig, path, dpi=110)


def _pct(c: dict) -> str:
    return f"{c['successes']}/{c['trials']}"


def format_markdown(result: dict) -> str:
    lines = [f"# BehaviorVLA on the suite ({result['run_line']})", ""]
    if result.get("size"):
        z = result["size"]
        lines += [f"Model size: preset `{z['preset']}` (VBE L = {z['vbe_layers']}, D = {z['d_model']}); "
                  f"{z['stage1_steps']} stage-1 and {z['stage2_steps']} stage-2 steps.", ""]
    if result.get("train_tasks"):
        lines += [f"Training tasks ({len(result['train_tasks'])}): {', '.join(result['train_tasks'])}.", ""]
    for split in ("seen", "unseen"):
        tasks = result["tasks"][split]
        rows = []
        for name, row in result["ablation"][split].items():
            vbe, pbd = result["ablations"][name]
            vs = result.get("versus_flow", {}).get(split, {}).get(name)
            diff = "" if vs is None else f"{vs['diff']:+.2f} [{vs['diff_ci95'][0]:+.2f}, {vs['diff_ci95'][1]:+.2f}]"
            rows.append([name, "x" if vbe else "", "x" if pbd else "", *(_pct(row[t]) for t in tasks),
                         f"{row['mean']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]", diff])
        lines += [f"## Table 3 ablation, {split} tasks", "",
                  "Successes / trials pooled over the training seeds; guidance lambda = 1 (the config default) "
                  "where the PBD is on unless the row names another; K = 5.", "",
                  markdown_table(["config", "VBE", "PBD", *tasks, "mean [95% CI]", "minus flow [95% CI]"], rows),
                  "", "Minus flow: the mean paired difference over (training seed, task), rliable's stratified "
                  "bootstrap 95 % CI.", ""]
    for key, pooled, title in (("versus_per_task_statistics", "behaviorvla", ""),
                               ("versus_per_task_statistics_paper_mask", PAPER_MASK, " (the paper's mask m in {0, 1})")):
        if not result.get(key):
            continue
        vs = result[key]
        rows = [[name, *(f"{vs[sp][name]['diff']:+.2f} [{vs[sp][name]['diff_ci95'][0]:+.2f}, "
                         f"{vs[sp][name]['diff_ci95'][1]:+.2f}]" for sp in ("seen", "unseen"))]
                for name in vs["seen"]]
        lines += [f"## Normalisation of the VBE's inputs, against the paper's per-task statistics{title}", "",
                  f"`{pooled}` normalises with pooled statistics (its VBE trained so); the per-task and retrieved rows "
                  "share a VBE trained on per-task statistics and differ only at inference. Mean paired difference "
                  "over (training seed, task) [95 % CI].", "",
                  markdown_table(["row", "seen minus per-task", "unseen minus per-task"], rows), ""]
    owner = {"lambda_sweep_paper_mask": PAPER_MASK, "lambda_sweep_earlier_build": f"the earlier build, from {EARLIER_BUILD}"}
    sweeps = [(label, result.get(key), owner.get(key, "full model"))
              for key, label in (("lambda_sweep", "lambda"), ("lambda_sweep_paper_mask", "lambda"),
                                 ("lambda_sweep_earlier_build", "lambda"), ("k_sweep", "K"))]
    sweeps += [("lambda", sw, row) for row, sw in result.get("lambda_sweep_prev_action_dropout", {}).items()]
    for label, sweep, model in sweeps:
        if not sweep:
            continue
        rows = []
        for split in ("seen", "unseen"):
            for x in sorted(sweep[split], key=float):
                c = sweep[split][x]
                rows.append([split, x, f"{c['mean']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"])
        lines += [f"## Sweep over {label} ({model})", "", markdown_table(["split", label, "mean [95% CI]"], rows), ""]
    if result.get("versus_paper_mask"):
        vs = result["versus_paper_mask"]
        rows = [[name, *(f"{vs[sp][name]['diff']:+.2f} [{vs[sp][name]['diff_ci95'][0]:+.2f}, "
                         f"{vs[sp][name]['diff_ci95'][1]:+.2f}]" for sp in ("seen", "unseen"))]
                for name in vs["seen"]]
        lines += [f"## The VBE trained with a_(t-1) dropped, against `{PAPER_MASK}`", "",
                  "The same full model (the paper's mask) on a stage-1 VBE trained with each step's previous action "
                  "zeroed at the row's rate (ours; `Stage1Config.prev_action_dropout`). Mean paired difference over "
                  "(training seed, task) [95 % CI].", "",
                  markdown_table(["row", "seen minus paper mask", "unseen minus paper mask"], rows), ""]
    if result.get("versus_task_out_twin"):
        vs = result["versus_task_out_twin"]
        rows = [[name, TASK_OUT_TWINS[name], *(f"{vs[sp][name]['diff']:+.2f} [{vs[sp][name]['diff_ci95'][0]:+.2f}, "
                                               f"{vs[sp][name]['diff_ci95'][1]:+.2f}]" for sp in ("seen", "unseen"))]
                for name in vs["seen"]]
        lines += ["## The readers of z_proto trained on other tasks' prototypes too", "",
                  "Each row is its twin trained on the same VBE and bank, except that a share of its stage-2 rows (the "
                  "row's number, `BehaviorVLAConfig.proto_task_out`, ours) read "
                  "the prototype retrieved with the episode's own task left out of the bank, as an unseen task's "
                  "always is. Mean paired difference "
                  "over (training seed, task) [95 % CI].", "",
                  markdown_table(["row", "twin", "seen minus twin", "unseen minus twin"], rows), ""]
    if result.get("phase_action"):
        seeds = result["seeds"]
        rows = []
        for model, pa in result["phase_action"].items():
            for split in ("seen", "unseen"):
                for name, row in pa[split].items():
                    vs = pa[f"{split}_versus_executed"].get(name)
                    diff = ("" if vs is None else
                            f"{vs['diff']:+.2f} [{vs['diff_ci95'][0]:+.2f}, {vs['diff_ci95'][1]:+.2f}]")
                    rows.append([model, split, name, *(f"{row['per_seed'][str(sd)]:.2f}" for sd in seeds),
                                 f"{row['mean']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]", diff])
        lines += ["## Which a_(t-1) the phase step reads", "",
                  "Eq. 7 updates the phase state from (O_t, a_(t-1)): `executed` is the paper's (the policy's own "
                  "last action, the table row); `expert` feeds the scripted expert's action at the same state, "
                  "`none` feeds no action (zeros in the VBE's normalised units, as at an episode's first step). "
                  "Mean success per training seed, pooled mean [95 % CI], and the mean paired difference to "
                  "`executed` over (training seed, task) [95 % CI].", "",
                  markdown_table(["model", "split", "a_(t-1)", *(f"seed {sd}" for sd in seeds), "mean [95% CI]",
                                  "minus executed [95% CI]"], rows), ""]
    if result.get("task_memory"):
        tm = result["task_memory"]
        rows = []
        for model, rec in tm["models"].items():
            for name, row in rec["rows"].items():
                vs = rec["versus_flow"].get(name)
                g = name.rsplit("lambda=", 1)[-1] if "lambda=" in name else None
                pair = rec["memory_versus_training_bank"].get(g, {}).get(name)
                own = rec["own_prototypes"].get(name)
                rows.append([model, name, f"{row['mean']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]",
                             "" if vs is None else f"{vs['diff']:+.2f} [{vs['diff_ci95'][0]:+.2f}, {vs['diff_ci95'][1]:+.2f}]",
                             "" if pair is None else
                             f"{pair['diff']:+.2f} [{pair['diff_ci95'][0]:+.2f}, {pair['diff_ci95'][1]:+.2f}]",
                             "" if own is None else f"{own['top1']:.2f} / {own['fused']:.2f}"])
        lines += ["## Unseen tasks with their own demos in the bank", "",
                  f"The bank (eq. 6) holds the training tasks' demos; here {tm['demos']} expert demos of the evaluated "
                  f"unseen task itself (seeds {tm['demo_seeds'][0]}-{tm['demo_seeds'][1]}, neither training nor "
                  "evaluation seeds) are added to it (`+`), or replace it (`only`: retrieval can fuse nothing "
                  "else, an oracle of retrieval), encoded by the frozen VBE; nothing is retrained "
                  "(`with_memory`, engine params `memory_demos`, `memory`). Unseen tasks, pooled mean [95 % CI]; mean paired "
                  "differences over (training seed, task) [95 % CI]; the share of episodes whose top-1 prototype is "
                  "the task's own / the share of the K fused prototypes that are.", "",
                  markdown_table(["model", "row", "unseen mean [95% CI]", "minus flow [95% CI]",
                                  "minus training bank, same lambda [95% CI]", "own prototypes: top-1 / fused"],
                                 rows), ""]
    if result.get("prior_fit"):
        rows = []
        for name, per in result["prior_fit"].items():
            for t, c in per.items():
                own = "-" if c["top1_own_task"] is None else f"{c['top1_own_task']:.2f}"
                rows.append([name, t, f"{c['prior_mse']:.3f}", f"{c['mean_action_mse']:.3f}",
                             f"{c['mean_action_mse'] / max(c['prior_mse'], 1e-9):.1f}x", own])
        lines += ["## The prior along held-out expert demos (open loop, training seed 0)", "",
                  markdown_table(["config", "task", "prior mean MSE", "demo mean-action MSE", "ratio",
                                  "top-1 prototype from the task itself"], rows), ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="1 seed, 10 episodes, short training, no sweeps, variants or residual RL")
    p.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    p.add_argument("--episodes", type=int, default=30, help="episodes per cell (default 30, the paper's table count)")
    p.add_argument("--sweep-episodes", type=int, default=30, help="episodes per sweep cell (default 30)")
    p.add_argument("--demos", type=int, default=30, help="demonstrations per seen task (default 30)")
    p.add_argument("--train-tasks", default="relational",
                   help="the training tasks: a bank of vlapro_envs.experiments.behavior.BEHAVIOR_BANKS (relational, the "
                        "default 8; wide, 21) or a comma list that holds the 4 seen evaluation tasks and none of the "
                        "unseen ones; the pixel models (visual parts) train on the default 8 and are skipped otherwise")
    p.add_argument("--preset", default="small", choices=["small", "paper"],
                   help="model size (policies.behavior_vla.BEHAVIOR_PRESETS): small (L=2, D=64, default) or paper "
                        "(L=8, D=256): the table-3 rows, the sweeps and the paper-mask variants, not the other "
                        "variants, the normalisation rows, the a_(t-1) dropout row, residual RL or the pixel models")
    p.add_argument("--stage1-steps", type=int, default=600)
    p.add_argument("--stage2-steps", type=int, default=2000)
    p.add_argument("--prior-scale-max", type=lambda v: None if v.lower() == "none" else float(v), default=4.0,
                   help="the PBD rows' BehaviorVLAConfig.prior_scale_max: training draws the prior strength in [0, max] "
                        "(default 4.0, the largest lambda swept); 'none' is the paper's mask m in {0, 1}")
    p.add_argument("--lambdas", default="0,0.5,1,2,4")
    p.add_argument("--ks", default="1,3,5,10")
    p.add_argument("--workers", type=int, default=2, help="local worker processes / local Ray CPUs")
    p.add_argument("--backend", default="local", choices=["local", "ray"], help="rollout engine backend")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local instance)")
    p.add_argument("--out", type=Path, default=ROOT / "artifacts" / "behaviorvla")
    p.add_argument("--demos-root", type=Path, default=None)
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--fresh", action="store_true", help="ignore cached units")
    p.add_argument("--skip", default="",
                   help=f"comma list of parts to skip: lambda,k,variants,prev_action_dropout,prev_action_dropout_lambda,"
                        f"phase_action,task_memory,normalization,normalization_paper_mask,"
                        f"residual,residual_bc,{','.join(VISUAL_PARTS)},prior_fit")
    p.add_argument("--variants", default=None,
                   help=f"comma list of the variant rows' model folders to train and run (default all: "
                        f"{','.join(f for f, _ in VARIANTS.values())})")
    a = p.parse_args(argv)
    from vlapro_envs.experiments.behavior import (BEHAVIOR_SEEN, BEHAVIOR_UNSEEN, BehaviorBuildError,
                                                  load_training_demos, training_tasks)

    try:
        a.train_tasks = training_tasks(a.train_tasks, must_include=EVAL_SEEN)
    except BehaviorBuildError as e:
        p.error(f"--train-tasks: {e}")
    small_only = ("normalization", "normalization_paper_mask", "prev_action_dropout", "prev_action_dropout_lambda",
                  "residual", "residual_bc", *VISUAL_PARTS)
    if a.quick:
        a.seeds, a.episodes, a.sweep_episodes, a.stage1_steps, a.stage2_steps = "0", 10, 10, 150, 600
        a.skip = ",".join(("lambda", "k", "variants", "phase_action", "task_memory", "prev_action_dropout_lambda",
                           *small_only,
                           "prior_fit"))
    variants = VARIANTS
    if a.variants is not None:
        want = [f for f in a.variants.split(",") if f]
        folders = {f: n for n, (f, _) in VARIANTS.items()}
        unknown = [f for f in want if f not in folders]
        if unknown or not want:
            p.error(f"--variants: unknown folder(s) {unknown or a.variants!r}; choose from {', '.join(folders)}")
        variants = {folders[f]: VARIANTS[folders[f]] for f in want}
    if a.preset != "small":  # the normalisation rows, residual priors and pixel models are trained at the small size
        a.skip += "," + ",".join(small_only)
        variants = {k: v for k, v in variants.items() if v[1].get("prior_scale_max", 0) is None}  # the paper's mask
    if a.train_tasks != BEHAVIOR_SEEN:  # the pixel models train on the default bank (behaviorvla_visual.py)
        a.skip += "," + ",".join(VISUAL_PARTS)
    a.demos_root = a.demos_root or a.out / "demos"
    skip = set(filter(None, a.skip.split(",")))
    seeds = [int(s) for s in a.seeds.split(",")]
    from vlapro_envs.policies.behavior_vla import ABLATIONS

    t_start = time.perf_counter()
    load_training_demos(a.train_tasks, a.demos_root, a.demos)  # record once, in this process
    train = pool_map(train_job, [_train_args(a, a.out, s) for s in seeds], a.workers, "train (seeds)")
    tasks = {"seen": list(EVAL_SEEN), "unseen": list(BEHAVIOR_UNSEEN)}
    result: dict[str, Any] = {"tasks": tasks, "ablations": {k: list(v) for k, v in ABLATIONS.items()},
                              "seeds": seeds, "episodes": a.episodes, "train_tasks": list(a.train_tasks),
                              "train": train}
    from vlapro_envs.policies.behavior_vla import BEHAVIOR_PRESETS

    vbe = BEHAVIOR_PRESETS[a.preset].stage1.vbe
    result["size"] = {"preset": a.preset, "vbe_layers": vbe.n_layers, "d_model": vbe.d_model,
                      "stage1_steps": a.stage1_steps, "stage2_steps": a.stage2_steps}
    jobs = {"ablation": _cell_jobs(a, a.out, seeds, list(ABLATIONS), tasks["seen"] + tasks["unseen"], [1.0], [5],
                                   a.episodes)}
    sweep_tasks = [tasks["seen"][0], tasks["seen"][2], tasks["unseen"][0], tasks["unseen"][3]]
    if "lambda" not in skip:
        jobs["lambda"] = _cell_jobs(a, a.out, seeds, ["behaviorvla"], sweep_tasks,
                                    [float(x) for x in a.lambdas.split(",")], [5], a.sweep_episodes)
    if "k" not in skip:
        jobs["k"] = _cell_jobs(a, a.out, seeds, ["behaviorvla"], sweep_tasks, [1.0],
                               [int(x) for x in a.ks.split(",")], a.sweep_episodes)
    flat = [j for js in jobs.values() for j in js]
    res = _run_cells(a, flat, "rollout cells")
    it = iter(res)
    got = {name: [next(it) for _ in js] for name, js in jobs.items()}
    result["ablation"] = {
        split: _rate_table([j for j in jobs["ablation"] if j["task"] in tasks[split]],
                           [r for j, r in zip(jobs["ablation"], got["ablation"]) if j["task"] in tasks[split]],
                           "config", tasks[split], seeds)
        for split in ("seen", "unseen")
    }
    for name, by in (("lambda", "guidance"), ("k", "K")):
        if name not in jobs:
            continue
        result[f"{name}_sweep"] = _sweep_table(jobs[name], got[name], by, sweep_tasks, tasks, seeds)
    if "lambda" in jobs and (ROOT / EARLIER_BUILD).is_file() and a.train_tasks == BEHAVIOR_SEEN:
        import json

        earlier = json.loads((ROOT / EARLIER_BUILD).read_text())["lambda_sweep"]
        same = all(set(earlier[sp]) == set(result["lambda_sweep"][sp])
                   and all(t in sweep_tasks for c in earlier[sp].values() for t in c if t not in ("mean", "ci95"))
                   for sp in ("seen", "unseen"))
        if same:  # the same lambdas on the same sweep tasks
            result["lambda_sweep_earlier_build"] = earlier
    if "lambda" in jobs:
        _chosen_lambda_row(a, result, got, "behaviorvla", "behaviorvla", result["lambda_sweep"], tasks, seeds)
    if "variants" not in skip:
        vargs = [{**_train_args(a, a.out, s), "variants": variants, "train": digest(_train_args(a, a.out, s)),
                  "earlier": EARLIER_VARIANTS} for s in seeds]
        result["variants_train"] = pool_map(variant_job, vargs, a.workers, "train (variants)")
        got["variants"] = _extra_rows(a, result, {n: (f, over.get("use_vbe", True), over.get("use_pbd", True))
                                                  for n, (f, over) in variants.items()}, tasks, seeds, "variant cells")
        for name, (folder, over) in variants.items():
            result.setdefault("variants", {})[name] = {"folder": folder, "config": over}
        twins = {n: t for n, t in TASK_OUT_TWINS.items() if n in variants and t in result["ablation"]["seen"]}
        if twins:  # the readers of z_proto trained on other tasks' prototypes too, each against its twin
            result["versus_task_out_twin"] = {
                split: {n: _versus_flow({n: result["ablation"][split][n], t: result["ablation"][split][t]},
                                        tasks[split], seeds, baseline=t)[n] for n, t in twins.items()}
                for split in ("seen", "unseen")}
    if "variants" not in skip and "lambda" not in skip and PAPER_MASK in variants:  # its lambda chosen on seen too
        result["lambda_sweep_paper_mask"] = _lambda_choice(a, result, got, VARIANTS[PAPER_MASK][0], PAPER_MASK,
                                                           sweep_tasks, tasks, seeds)
    if "prev_action_dropout" not in skip:  # the paper-mask model on a VBE trained with a_(t-1) dropped
        dargs = [{**_train_args(a, a.out, s), "prior_scale_max": None, "folder": folder, "dropout": p_drop}
                 for folder, p_drop in PREV_DROPOUT_ROWS.values() for s in seeds]  # one pool: no core idles between rows
        result["prev_action_dropout_train"] = pool_map(prev_dropout_job, dargs, a.workers, "train (a_(t-1) dropout)")
        result["prev_action_dropout_rows"] = {n: {"folder": f, "dropout": d} for n, (f, d) in PREV_DROPOUT_ROWS.items()}
        got["prev_action_dropout"] = _extra_rows(a, result, {n: (f, True, True) for n, (f, _) in PREV_DROPOUT_ROWS.items()},
                                                 tasks, seeds, "a_(t-1) dropout cells")
        if "prev_action_dropout_lambda" not in skip:  # each row's lambda swept, then chosen on seen tasks only
            result["lambda_sweep_prev_action_dropout"] = {
                name: _lambda_choice(a, result, got, folder, name, sweep_tasks, tasks, seeds)
                for name, (folder, _) in PREV_DROPOUT_ROWS.items()}
        if PAPER_MASK in result["ablation"]["seen"]:
            result["versus_paper_mask"] = {
                split: {k: v for k, v in _versus_flow(result["ablation"][split], tasks[split], seeds,
                                                      baseline=PAPER_MASK).items() if k in PREV_DROPOUT_ROWS}
                for split in ("seen", "unseen")}
    if "phase_action" not in skip:  # which a_(t-1) the phase step reads: the paper-mask models
        models = {PAPER_MASK: VARIANTS[PAPER_MASK][0]} if "variants" not in skip and PAPER_MASK in variants else {}
        if "prev_action_dropout" not in skip:
            models.update({n: f for n, (f, _) in PREV_DROPOUT_ROWS.items()})
        if models:
            result["phase_action"] = _phase_action_part(a, got, models, tasks, seeds)
    if "task_memory" not in skip:  # the unseen tasks' own demos in the bank: does the retrieved prototype limit them?
        models = {PAPER_MASK: VARIANTS[PAPER_MASK][0]} if "variants" not in skip and PAPER_MASK in variants else {}
        if "prev_action_dropout" not in skip:
            top = max(d for _, d in PREV_DROPOUT_ROWS.values())  # the highest rate, the best dropout row on seen
            models.update({n: f for n, (f, d) in PREV_DROPOUT_ROWS.items() if d == top})
        if models:
            result["task_memory"] = _task_memory_part(a, got, models, tasks, seeds)
    if "normalization" not in skip:  # fix 1's ablation: per-task statistics and the earlier retrieved-task rule
        nargs = [{**_train_args(a, a.out, s), "rows": NORMALIZATION_ROWS} for s in seeds]
        result["normalization_train"] = pool_map(normalization_job, nargs, a.workers, "train (normalisation rows)")
        got["normalization"] = _extra_rows(a, result, {n: (f, True, True) for n, (f, _) in NORMALIZATION_ROWS.items()},
                                           tasks, seeds, "normalisation cells")
        for name, (folder, mode) in NORMALIZATION_ROWS.items():
            result.setdefault("normalization_rows", {})[name] = {"folder": folder, "normalization": mode}
    if "normalization_paper_mask" not in skip:  # fix 1's ablation again, under the paper's mask
        nargs = [{**_train_args(a, a.out, s), "prior_scale_max": None, "rows": NORMALIZATION_PAPER_MASK_ROWS,
                  "cache": "normalization-paper-mask.json"} for s in seeds]
        result["normalization_paper_mask_train"] = pool_map(normalization_job, nargs, a.workers,
                                                            "train (normalisation rows, paper mask)")
        got["normalization_paper_mask"] = _extra_rows(
            a, result, {n: (f, True, True) for n, (f, _) in NORMALIZATION_PAPER_MASK_ROWS.items()}, tasks, seeds,
            "normalisation cells (paper mask)")
        for name, (folder, mode) in NORMALIZATION_PAPER_MASK_ROWS.items():
            result.setdefault("normalization_paper_mask_rows", {})[name] = {"folder": folder, "normalization": mode}
    result["versus_flow"] = {split: _versus_flow(result["ablation"][split], tasks[split], seeds)
                             for split in ("seen", "unseen")}
    for key, trained, rows_of, pooled in (  # fix 1: pooled and the earlier rule, each against the per-task rule
            ("versus_per_task_statistics", "normalization_rows", NORMALIZATION_ROWS, "behaviorvla"),
            ("versus_per_task_statistics_paper_mask", "normalization_paper_mask_rows", NORMALIZATION_PAPER_MASK_ROWS,
             PAPER_MASK)):
        if trained not in result:
            continue
        per_task = list(rows_of)[0]
        rows = [n for n in (pooled, list(rows_of)[1]) if n in result["ablation"]["seen"]]
        result[key] = {
            split: {k: v for k, v in _versus_flow(result["ablation"][split], tasks[split], seeds, baseline=per_task).items()
                    if k in rows} for split in ("seen", "unseen")}
    if "residual" not in skip:  # residual PPO / SAC on the full model's prior (benchmarks/residual_rl.py)
        import residual_rl

        rargs = ["--priors", str(a.out), "--seeds", a.seeds, "--workers", str(a.workers), "--out",
                 str(a.out / "residual"), "--results", str(a.results)] + (["--fresh"] if a.fresh else [])
        result["residual"] = {"results": "behaviorvla_residual.{json,md,png}",
                              "summary": residual_rl.main(rargs)["summary"]}
    if "residual_bc" not in skip:  # PPO and SAC again on the same prior, held to it by TD3+BC's term (prior_bc)
        import residual_rl

        rargs = ["--priors", str(a.out), "--algos", "PPO,SAC", "--prior-bc", str(PRIOR_BC), "--name",
                 "behaviorvla_residual_bc", "--seeds", a.seeds, "--workers", str(a.workers), "--out",
                 str(a.out / "residual"), "--results", str(a.results)] + (["--fresh"] if a.fresh else [])
        result["residual_bc"] = {"results": "behaviorvla_residual_bc.{json,md,png}",
                                 "summary": residual_rl.main(rargs)["summary"]}
    import behaviorvla_visual as visual

    for part, folder, extra, name in (("visual", "visual", (), "behaviorvla_visual"),
                                      ("visual_pretrained", "visual-pretrained", visual.PRETRAINED_ENCODER,
                                       visual.PRETRAINED_NAME),
                                      ("visual_varied", "visual-varied", visual.VARIED_ENCODER, visual.VARIED_NAME),
                                      ("visual_expert", "visual-expert", visual.EXPERT_ENCODER, visual.EXPERT_NAME),
                                      ("visual_frame_context", "visual-expert", visual.FRAME_CONTEXT,
                                       visual.FRAME_CONTEXT_NAME)):
        if part in skip:  # table 3 with pixel models, clean and randomised scenes (benchmarks/behaviorvla_visual.py)
            continue
        vres = visual.main(["--out", str(a.out / folder), "--seeds", a.seeds, "--workers", str(a.workers),
                            "--episodes", str(a.episodes), "--results", str(a.results), *extra]
                           + (["--fresh"] if a.fresh else []))
        result[part] = {"results": f"{name}.{{json,md,png}}", "vbe_vs_twin": vres["vbe_vs_twin"],
                        "shift": vres["shift"]}
    if "prior_fit" not in skip:
        result["prior_fit"] = prior_fit(a.out, seeds[0], sweep_tasks)
    wall = time.perf_counter() - t_start
    result["wall_s"] = wall
    # every unit's own time, whether it ran now or was loaded from the cache of an earlier invocation
    units = ([r["wall_s"] for r in train + result.get("normalization_train", [])
              + result.get("normalization_paper_mask_train", []) + result.get("prev_action_dropout_train", [])]
             + [r["wall_s"] for rs in got.values() for r in rs])
    result["unit_seconds"] = float(sum(units))
    result["run_line"] = (f"{run_line('behaviorvla_eval.py', argv)}"
                          f"; {len(seeds)} training seeds x {a.episodes} episodes; {sum(units):.0f} s of training "
                          f"and rollout units on {a.workers} worker processes (this invocation: {wall:.0f} s wall, "
                          f"cached units reused)")
    result["environment"] = environment()
    a.results.mkdir(parents=True, exist_ok=True)
    prefix = "behaviorvla_quick" if a.quick else "behaviorvla"
    bank = a.out / f"seed_{seeds[0]}" / "behaviorvla" / "prototypes"
    write_json(a.results / f"{prefix}_ablation.json", result)
    md = format_markdown(result)
    write_text(a.results / f"{prefix}_ablation.md", md)
    if not a.quick:
        _plots(result, a.results, bank if bank.is_dir() else None)
    print(md)
    return result


if __name__ == "__main__":
    main()
