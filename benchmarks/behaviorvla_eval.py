"""BehaviorVLA's evaluation on the suite: table-3 ablation, lambda / K / mask sweeps, prototype map, residual RL.

For each training seed: record (or reuse) expert demonstrations of the 8 seen tasks of the
pick-place / push family (:data:`vlapro_envs.experiments.behavior.BEHAVIOR_SEEN`), train stage 1 (the VBE,
eq. 13-16), build the prototype bank, and train the four rows of the paper's table 3 by eq. 17:
the flow policy alone, +VBE, +PBD, and both (:data:`vlapro_envs.policies.behavior_config.ABLATIONS`).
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
   per-task statistics and the earlier retrieved-task rule, on a VBE trained per task. (The former
   part ``phase_action``, the phase step fed another action than the executed one, was removed with
   its diagnostic API; its committed results stay in ``docs/results/behaviorvla_ablation/``.) Part
   ``prev_action_dropout`` (:data:`PREV_DROPOUT_ROWS`): that model on a VBE trained with ``a_{t-1}`` dropped;
   part ``prev_action_dropout_lambda``: those rows' lambda sweeps, and each row at the lambda chosen on seen tasks.
   Part ``task_memory``: the paper-mask and dropout models on the unseen tasks with a few of each task's own
   demos added to the prototype bank (:data:`MEMORY_DEMOS`), against their training bank.
6. **Residual RL** (``benchmarks/residual_rl.py``, run as its own process): SB3 PPO and SAC corrections of the full model's prior on
   two unseen tasks, 3 seeds x 50k env steps, evaluated on the engine against the prior alone; then
   both again with TD3+BC's term toward the prior (``prior_bc``).
7. **Visual shift** (``benchmarks/behaviorvla_visual.py``, run as its own process): table 3 with pixel models trained on clean scenes,
   evaluated on clean and ``visual="randomized"`` scenes; once with frame encoders trained from
   scratch (part ``visual``), once with the flow's frame encoder pretrained on positions, wandering
   frames included, and shared by the four rows (part ``visual_pretrained``,
   its ``--preset pretrained``), and once more with those wandering frames in
   randomised scenes and the VBE's vision stream started from that encoder (part ``visual_varied``,
   ``--preset varied``), and once with the experts' episodes in randomised scenes added to
   that pretraining (part ``visual_expert``, ``--preset expert``); the last again with the
   flow+pbd row's frame context reading frames (part ``visual_frame_context``, the same models and cells otherwise).

Every table row also has its paired difference to the plain flow (rliable, over training seed x task).

CPU settings (documented departures from the paper's GPU recipe, appendix B): stage 1 runs
``--stage1-steps`` steps at learning rate 1e-3 for every group (our vision encoder is a linear
state embedding trained from scratch, not a pretrained CNN that a 1e-5 rate would preserve);
stage 2 ``--stage2-steps`` steps at 1e-3, batch 256. Everything else is the config default.

Every unit (a training seed's models, one evaluation cell, one residual run) is cached as JSON under
``--out`` and reused on a rerun with the same settings (``--fresh`` ignores the cache), so an
interrupted run resumes. Results: ``docs/results/behaviorvla_ablation/behaviorvla_ablation.{json,md}`` and PNGs
``behaviorvla_{ablation,lambda,k,prototypes}.png``, and ``behaviorvla_residual.{json,md,png}``.

    python benchmarks/behaviorvla_eval.py                 # the full run (see README for its time)
    python benchmarks/behaviorvla_eval.py --quick         # 1 seed, 10 episodes, short training
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vlapro_envs.experiments.behavior_cells import (BEHAVIOR_EVAL_SEEN, cell_jobs, rate_table, run_cells,
                                                    sweep_table, versus)
from vlapro_envs.experiments.behavior_report import ablation_markdown, ablation_plots
from vlapro_envs.experiments.behavior_units import (instruction_encoder, normalization_job, prev_dropout_job,
                                                    train_job, variant_job)
from vlapro_envs.experiments.engine import make_backend
from vlapro_envs.experiments.results import digest, environment, run_line, write_json, write_text
from vlapro_envs.experiments.units import map_units

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = ROOT / "docs" / "results"
EVAL_SEEN = BEHAVIOR_EVAL_SEEN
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
MEMORY_DEMOS = 5
"""Part ``task_memory``: how many of an unseen task's own held-out demos (:data:`HELDOUT_SEED0`..) join the bank."""
HELDOUT_SEED0 = 500
"""First seed of the held-out demos (:func:`prior_fit`, part ``task_memory``): neither a training demo's seed
(0..) nor an evaluation episode's (:data:`EVAL_SEED0`..)."""
MEMORY_LAMBDAS = (0.5, 1.0)
"""Part ``task_memory``'s guidance strengths: the lambdas chosen on seen tasks for the models it runs."""
VISUAL_RUNS = {  # part -> (folder under --out, behaviorvla_visual.py --preset, results file stem)
    "visual": ("visual", None, "behaviorvla_visual"),
    "visual_pretrained": ("visual-pretrained", "pretrained", "behaviorvla_visual_wander"),
    "visual_varied": ("visual-varied", "varied", "behaviorvla_visual_varied"),
    "visual_expert": ("visual-expert", "expert", "behaviorvla_visual_expert"),
    "visual_frame_context": ("visual-expert", "frame_context", "behaviorvla_visual_frame_context"),
}
VISUAL_PARTS = tuple(VISUAL_RUNS)
"""The pixel table-3 parts (:mod:`behaviorvla_visual`), from frame encoders trained from scratch to one pretrained on
varied scenes with the experts' episodes."""
EARLIER_BUILD = "docs/results/previous_build/behaviorvla_ablation.json"
"""The earlier build's results (retrieved-task normalisation, the paper's mask; the same sweep tasks
and episode seeds): its lambda sweep is drawn beside this build's."""


# -- the held-out demos and the open-loop check of the prior ---------------------------------------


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
    from vlapro_envs.policies.online_prior import OnlinePrior
    from vlapro_envs.policies.behavior_vla import load_behavior_vla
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
                online = OnlinePrior(model, instruction_encoder())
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
    flow = [{**c, "row": "flow"} for c in cell_jobs(a.out, seeds, ["flow"], unseen, [1.0], [5], a.episodes)]
    for name, folder in models.items():
        cells = list(flow)
        for g in MEMORY_LAMBDAS:
            cells += [{**c, "row": f"training bank, lambda={g:g}"}
                      for c in cell_jobs(a.out, seeds, [folder], unseen, [g], [5], a.episodes)]
            for bank, mode in banks.items():
                cells += [{**c, "row": f"{bank}, lambda={g:g}"}
                          for c in cell_jobs(a.out, seeds, [folder], unseen, [g], [5], a.episodes,
                                              params=(("memory_demos", MEMORY_DEMOS),
                                                      *((("memory", mode),) if mode != "add" else ())),  # add: default
                                              options=(("memory_root", str(root)),))]
        res = _run_cells(a, cells, f"task-memory cells ({folder})")
        got[f"task_memory:{folder}"] = res[len(flow):]
        rows = rate_table(cells, res, "row", unseen, seeds)
        rec: dict[str, Any] = {"folder": folder, "rows": rows, "versus_flow": versus(rows, unseen, seeds)}
        rec["memory_versus_training_bank"] = {}
        for g in MEMORY_LAMBDAS:
            same = {k: rows[k] for k in (f"training bank, lambda={g:g}", *(f"{b}, lambda={g:g}" for b in banks))}
            rec["memory_versus_training_bank"][f"{g:g}"] = versus(same, unseen, seeds, baseline=next(iter(same)))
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


def _run_cells(a: argparse.Namespace, cells: Sequence[dict], desc: str) -> list[dict]:
    """Run cells on the rollout engine (``--backend``, checkpointed under ``<out>/cells``)."""
    return run_cells(cells, make_backend(a.backend, workers=a.workers, address=a.address), a.out / "cells",
                     fresh=a.fresh, desc=desc)


def _run_script(script: str, args: Sequence[str], result_file: Path) -> dict:
    """Run the benchmark ``benchmarks/<script> <args>`` as its own process (a script is run, never imported) and
    return the result it wrote to ``result_file``."""
    subprocess.run([sys.executable, str(HERE / script), *args], check=True)
    return json.loads(Path(result_file).read_text())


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
    cells = cell_jobs(a.out, seeds, folders, tasks["seen"] + tasks["unseen"], [1.0], [5], a.episodes)
    res = _run_cells(a, cells, desc)
    for name, (folder, vbe, pbd) in rows.items():
        result["ablations"][name] = [vbe, pbd]
        for split in ("seen", "unseen"):
            pick = [(j, r) for j, r in zip(cells, res) if j["task"] in tasks[split] and j["config"] == folder]
            row = rate_table([j for j, _ in pick], [r for _, r in pick], "config", tasks[split], seeds)
            result["ablation"][split][name] = row[folder]
    return res


def _chosen_lambda_row(a: argparse.Namespace, result: dict, got: dict, folder: str, name: str, sweep: dict,
                       tasks: dict, seeds: Sequence[int]) -> None:
    """Pick lambda by the best mean on the *seen* sweep tasks (ties: the smaller) and add the model at that
    lambda on every task as a table row "<name> (lambda=...)": chosen without looking at unseen tasks."""
    seen = sweep["seen"]
    best = float(max(sorted(seen, key=float), key=lambda x: seen[x]["mean"]))
    result.setdefault("lambda_selected_by_model", {})[name] = best
    if folder == "behaviorvla":
        result["lambda_selected"] = best
    sel = cell_jobs(a.out, seeds, [folder], tasks["seen"] + tasks["unseen"], [best], [5], a.episodes)
    res = _run_cells(a, sel, f"{name} at lambda={best:g}")
    got[f"lambda_selected:{folder}"] = res
    row_name = f"{name} (lambda={best:g}, chosen on seen)"
    result["ablations"][row_name] = [True, True]
    for split in ("seen", "unseen"):
        pick = [(j, r) for j, r in zip(sel, res) if j["task"] in tasks[split]]
        row = rate_table([j for j, _ in pick], [r for _, r in pick], "config", tasks[split], seeds)
        result["ablation"][split][row_name] = row[folder]


def _lambda_choice(a: argparse.Namespace, result: dict, got: dict, folder: str, name: str,
                   sweep_tasks: Sequence[str], tasks: dict, seeds: Sequence[int]) -> dict:
    """A full model's lambda sweep (``--lambdas`` on the sweep tasks), then its row at the lambda chosen on seen
    tasks (:func:`_chosen_lambda_row`); returns the sweep table."""
    pj = cell_jobs(a.out, seeds, [folder], sweep_tasks, [float(x) for x in a.lambdas.split(",")], [5],
                    a.sweep_episodes)
    sweep = sweep_table(pj, _run_cells(a, pj, f"lambda sweep ({folder})"), "guidance", sweep_tasks, tasks, seeds)
    _chosen_lambda_row(a, result, got, folder, name, sweep, tasks, seeds)
    return sweep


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
                   help="model size (policies.behavior_config.BEHAVIOR_PRESETS): small (L=2, D=64, default) or paper "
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
    p.add_argument("--results", type=Path, default=RESULTS / "behaviorvla_ablation")
    p.add_argument("--fresh", action="store_true", help="ignore cached units")
    p.add_argument("--skip", default="",
                   help=f"comma list of parts to skip: lambda,k,variants,prev_action_dropout,prev_action_dropout_lambda,"
                        f"task_memory,normalization,normalization_paper_mask,"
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
        a.skip = ",".join(("lambda", "k", "variants", "task_memory", "prev_action_dropout_lambda",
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
    from vlapro_envs.policies.behavior_config import ABLATIONS

    t_start = time.perf_counter()
    load_training_demos(a.train_tasks, a.demos_root, a.demos)  # record once, in this process
    train = map_units(train_job, [_train_args(a, a.out, s) for s in seeds], a.workers, "train (seeds)")
    tasks = {"seen": list(EVAL_SEEN), "unseen": list(BEHAVIOR_UNSEEN)}
    result: dict[str, Any] = {"tasks": tasks, "ablations": {k: list(v) for k, v in ABLATIONS.items()},
                              "seeds": seeds, "episodes": a.episodes, "train_tasks": list(a.train_tasks),
                              "train": train}
    from vlapro_envs.policies.behavior_config import BEHAVIOR_PRESETS

    vbe = BEHAVIOR_PRESETS[a.preset].stage1.vbe
    result["size"] = {"preset": a.preset, "vbe_layers": vbe.n_layers, "d_model": vbe.d_model,
                      "stage1_steps": a.stage1_steps, "stage2_steps": a.stage2_steps}
    jobs = {"ablation": cell_jobs(a.out, seeds, list(ABLATIONS), tasks["seen"] + tasks["unseen"], [1.0], [5],
                                   a.episodes)}
    sweep_tasks = [tasks["seen"][0], tasks["seen"][2], tasks["unseen"][0], tasks["unseen"][3]]
    if "lambda" not in skip:
        jobs["lambda"] = cell_jobs(a.out, seeds, ["behaviorvla"], sweep_tasks,
                                    [float(x) for x in a.lambdas.split(",")], [5], a.sweep_episodes)
    if "k" not in skip:
        jobs["k"] = cell_jobs(a.out, seeds, ["behaviorvla"], sweep_tasks, [1.0],
                               [int(x) for x in a.ks.split(",")], a.sweep_episodes)
    flat = [j for js in jobs.values() for j in js]
    res = _run_cells(a, flat, "rollout cells")
    it = iter(res)
    got = {name: [next(it) for _ in js] for name, js in jobs.items()}
    result["ablation"] = {
        split: rate_table([j for j in jobs["ablation"] if j["task"] in tasks[split]],
                           [r for j, r in zip(jobs["ablation"], got["ablation"]) if j["task"] in tasks[split]],
                           "config", tasks[split], seeds)
        for split in ("seen", "unseen")
    }
    for name, by in (("lambda", "guidance"), ("k", "K")):
        if name not in jobs:
            continue
        result[f"{name}_sweep"] = sweep_table(jobs[name], got[name], by, sweep_tasks, tasks, seeds)
    if "lambda" in jobs and (ROOT / EARLIER_BUILD).is_file() and a.train_tasks == BEHAVIOR_SEEN:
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
        result["variants_train"] = map_units(variant_job, vargs, a.workers, "train (variants)")
        got["variants"] = _extra_rows(a, result, {n: (f, over.get("use_vbe", True), over.get("use_pbd", True))
                                                  for n, (f, over) in variants.items()}, tasks, seeds, "variant cells")
        for name, (folder, over) in variants.items():
            result.setdefault("variants", {})[name] = {"folder": folder, "config": over}
        twins = {n: t for n, t in TASK_OUT_TWINS.items() if n in variants and t in result["ablation"]["seen"]}
        if twins:  # the readers of z_proto trained on other tasks' prototypes too, each against its twin
            result["versus_task_out_twin"] = {
                split: {n: versus({n: result["ablation"][split][n], t: result["ablation"][split][t]},
                                        tasks[split], seeds, baseline=t)[n] for n, t in twins.items()}
                for split in ("seen", "unseen")}
    if "variants" not in skip and "lambda" not in skip and PAPER_MASK in variants:  # its lambda chosen on seen too
        result["lambda_sweep_paper_mask"] = _lambda_choice(a, result, got, VARIANTS[PAPER_MASK][0], PAPER_MASK,
                                                           sweep_tasks, tasks, seeds)
    if "prev_action_dropout" not in skip:  # the paper-mask model on a VBE trained with a_(t-1) dropped
        dargs = [{**_train_args(a, a.out, s), "prior_scale_max": None, "folder": folder, "dropout": p_drop}
                 for folder, p_drop in PREV_DROPOUT_ROWS.values() for s in seeds]  # one pool: no core idles between rows
        result["prev_action_dropout_train"] = map_units(prev_dropout_job, dargs, a.workers, "train (a_(t-1) dropout)")
        result["prev_action_dropout_rows"] = {n: {"folder": f, "dropout": d} for n, (f, d) in PREV_DROPOUT_ROWS.items()}
        got["prev_action_dropout"] = _extra_rows(a, result, {n: (f, True, True) for n, (f, _) in PREV_DROPOUT_ROWS.items()},
                                                 tasks, seeds, "a_(t-1) dropout cells")
        if "prev_action_dropout_lambda" not in skip:  # each row's lambda swept, then chosen on seen tasks only
            result["lambda_sweep_prev_action_dropout"] = {
                name: _lambda_choice(a, result, got, folder, name, sweep_tasks, tasks, seeds)
                for name, (folder, _) in PREV_DROPOUT_ROWS.items()}
        if PAPER_MASK in result["ablation"]["seen"]:
            result["versus_paper_mask"] = {
                split: {k: v for k, v in versus(result["ablation"][split], tasks[split], seeds,
                                                      baseline=PAPER_MASK).items() if k in PREV_DROPOUT_ROWS}
                for split in ("seen", "unseen")}
    if "task_memory" not in skip:  # the unseen tasks' own demos in the bank: does the retrieved prototype limit them?
        models = {PAPER_MASK: VARIANTS[PAPER_MASK][0]} if "variants" not in skip and PAPER_MASK in variants else {}
        if "prev_action_dropout" not in skip:
            top = max(d for _, d in PREV_DROPOUT_ROWS.values())  # the highest rate, the best dropout row on seen
            models.update({n: f for n, (f, d) in PREV_DROPOUT_ROWS.items() if d == top})
        if models:
            result["task_memory"] = _task_memory_part(a, got, models, tasks, seeds)
    if "normalization" not in skip:  # fix 1's ablation: per-task statistics and the earlier retrieved-task rule
        nargs = [{**_train_args(a, a.out, s), "rows": NORMALIZATION_ROWS} for s in seeds]
        result["normalization_train"] = map_units(normalization_job, nargs, a.workers, "train (normalisation rows)")
        got["normalization"] = _extra_rows(a, result, {n: (f, True, True) for n, (f, _) in NORMALIZATION_ROWS.items()},
                                           tasks, seeds, "normalisation cells")
        for name, (folder, mode) in NORMALIZATION_ROWS.items():
            result.setdefault("normalization_rows", {})[name] = {"folder": folder, "normalization": mode}
    if "normalization_paper_mask" not in skip:  # fix 1's ablation again, under the paper's mask
        nargs = [{**_train_args(a, a.out, s), "prior_scale_max": None, "rows": NORMALIZATION_PAPER_MASK_ROWS,
                  "cache": "normalization-paper-mask.json"} for s in seeds]
        result["normalization_paper_mask_train"] = map_units(normalization_job, nargs, a.workers,
                                                            "train (normalisation rows, paper mask)")
        got["normalization_paper_mask"] = _extra_rows(
            a, result, {n: (f, True, True) for n, (f, _) in NORMALIZATION_PAPER_MASK_ROWS.items()}, tasks, seeds,
            "normalisation cells (paper mask)")
        for name, (folder, mode) in NORMALIZATION_PAPER_MASK_ROWS.items():
            result.setdefault("normalization_paper_mask_rows", {})[name] = {"folder": folder, "normalization": mode}
    result["versus_flow"] = {split: versus(result["ablation"][split], tasks[split], seeds)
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
            split: {k: v for k, v in versus(result["ablation"][split], tasks[split], seeds, baseline=per_task).items()
                    if k in rows} for split in ("seen", "unseen")}
    if "residual" not in skip:  # residual PPO / SAC on the full model's prior (benchmarks/residual_rl.py)
        rargs = ["--priors", str(a.out), "--seeds", a.seeds, "--workers", str(a.workers), "--out",
                 str(a.out / "residual"), "--results", str(a.results)] + (["--fresh"] if a.fresh else [])
        result["residual"] = {"results": "behaviorvla_residual.{json,md,png}",
                              "summary": _run_script("residual_rl.py", rargs, a.results / "behaviorvla_residual.json")
                              ["summary"]}
    if "residual_bc" not in skip:  # PPO and SAC again on the same prior, held to it by TD3+BC's term (prior_bc)
        rargs = ["--priors", str(a.out), "--algos", "PPO,SAC", "--prior-bc", str(PRIOR_BC), "--name",
                 "behaviorvla_residual_bc", "--seeds", a.seeds, "--workers", str(a.workers), "--out",
                 str(a.out / "residual"), "--results", str(a.results)] + (["--fresh"] if a.fresh else [])
        result["residual_bc"] = {"results": "behaviorvla_residual_bc.{json,md,png}",
                                 "summary": _run_script("residual_rl.py", rargs,
                                                        a.results / "behaviorvla_residual_bc.json")["summary"]}
    for part, (folder, preset, name) in VISUAL_RUNS.items():
        if part in skip:  # table 3 with pixel models, clean and randomised scenes (benchmarks/behaviorvla_visual.py)
            continue
        vres = _run_script("behaviorvla_visual.py",
                           ["--out", str(a.out / folder), "--seeds", a.seeds, "--workers", str(a.workers),
                            "--episodes", str(a.episodes), "--results", str(a.results),
                            *(("--preset", preset) if preset else ())] + (["--fresh"] if a.fresh else []),
                           a.results / f"{name}.json")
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
    md = ablation_markdown(result, paper_mask=PAPER_MASK, task_out_twins=TASK_OUT_TWINS, earlier_build=EARLIER_BUILD)
    write_text(a.results / f"{prefix}_ablation.md", md)
    if not a.quick:
        ablation_plots(result, a.results, bank if bank.is_dir() else None)
    print(md)
    return result


if __name__ == "__main__":
    main()
