"""BehaviorVLA under visual shift: table 3 with pixel models, in clean and in randomised scenes.

The paper's claim for its behavior encoder is robustness to visual distribution shift (RoboTwin 2.0
domain randomisation, LIBERO variants). This measures it on the suite:

* **Training, clean scenes only.** Per training seed, expert demonstrations of the 8 seen tasks
  (:data:`vlapro_envs.experiments.behavior.BEHAVIOR_SEEN`) recorded with ``--frame-size`` square
  frames (default 64, rendered at that size), stage 1 with the light-CNN VBE
  (``VBEConfig(vision="pixels")``), and the four rows of table 3 with a frame-reading flow
  (``BehaviorVLAConfig(flow_obs="pixels")``: the frame plus the robot's own state slots, so every
  row sees the scene only through pixels). The PBD rows use the paper's recipe (pooled
  normalisation, mask m in {0, 1}), the recipe that measured best on states.
* **Evaluation**, on the rollout engine (:mod:`vlapro_envs.experiments.engine`): every row on
  ``--tasks`` (default one seen and one unseen task of the state table; any of its 8) at lambda = 1,
  K = 5, ``--episodes`` fixed env seeds
  (1000, ...), once on clean scenes and once on ``visual="randomized"`` (the suite's seeded
  randomisation of textures, colours, lighting, camera and distractors; same physics, so the
  scripted experts' outcomes are identical). Normalisation reads states; a pixel VBE's retrieval
  query reads the first frame and proprioception (``Stage1Config.query_input="frame"``, the default;
  checkpoints from before it read the state), so the shift reaches the models through their frames:
  the VBE's vision stream, its retrieval query and the flow's.
* **Results**: table 3 under both conditions with rliable paired differences (each row minus
  the flow; the VBE rows minus their VBE-free twins; randomised minus clean), written to
  ``<results>/behaviorvla_visual.{json,md,png}``.

Every unit (a seed's models, a cell) is cached under ``--out`` and reused on a rerun with the same
settings, so an interrupted run resumes. CPU departures from the paper: 64x64 frames (the paper
uses 224), a light CNN trained from scratch, stage-1 / stage-2 steps as in the state table.

**``--perception NAME``: the table from perceived state, nothing privileged.** The state table's models
(state VBE, state flow; the paper's mask, pooled normalisation) trained on the seen tasks' state demos
(recorded under ``<out>/demos``) replayed through the perception backbone ``NAME`` (``default``: the shipped
one; or a backbone folder) into ``<out>/perceived-demos``
(:func:`vlapro_envs.experiments.demo_perceive.perceive_demos`, ``privileged="zero"``, clean and randomised
frames alternating): their 39-d states hold the backbone's object and goal xyz read from each RGB-D frame,
proprioception, and zeros where the simulator alone knows (object quaternion, second object). Normalisation
statistics come from those demos. Every cell's envs are ``PerceivedStateWrapper(privileged="zero")`` on the
same backbone (job options :func:`vlapro_envs.experiments.behavior_cells.perceived_options`), clean and
``visual="randomized"``, so the flow, the VBE and the VBE's retrieval query (which reads the first state)
read the frozen backbone's features, proprioception and the instruction. The frame flags do not apply.
Results default to ``docs/results/behaviorvla_perceived/behaviorvla_perceived.{json,md,png}``.

    python benchmarks/behaviorvla_visual.py --out artifacts/behaviorvla-visual --results docs/results/behaviorvla_visual
    python benchmarks/behaviorvla_visual.py --perception default --out artifacts/behaviorvla-perceived \
        --tasks pick-place,pick-place-behind,push,block-place,block-place-behind,block-place-left,block-place-right,block-push-behind
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vlapro_envs.experiments.behavior_cells import BEHAVIOR_EVAL_SEEN as EVAL_SEEN
from vlapro_envs.experiments.behavior_cells import cell_jobs, perceived_options, rate_table, run_cells, versus
from vlapro_envs.experiments.behavior_units import encoder_job, perceive_job, train_job
from vlapro_envs.experiments.engine import make_backend
from vlapro_envs.experiments.results import environment, markdown_table, run_line, write_json, write_png, write_text
from vlapro_envs.experiments.units import map_units

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"

LEVELS = ("clean", "randomized")
PRETRAINED_NAME = "behaviorvla_visual_wander"
PRETRAINED_ENCODER = ("--camera", "corner", "--image-encoder", "keypoints", "--image-shift", "4",
                      "--image-pretrain", "12000", "--image-frozen", "--image-wander", "40", "--shared-encoder",
                      "--name", PRETRAINED_NAME)
"""The frame settings under which the pixel flow learns the probe tasks (``docs/behaviorvla.md``): the corner
camera, the keypoint encoder with DrQ's 4 px shift, pretrained 12,000 steps on the object and goal xyz of the
demos' frames plus 40 wandering episodes per task, frozen, and shared by the four rows."""
VARIED_NAME = "behaviorvla_visual_varied"
VARIED_ENCODER = (*PRETRAINED_ENCODER[:-2], "--image-wander-visual", "randomized", "--vbe-encoder",
                  "--name", VARIED_NAME)
""":data:`PRETRAINED_ENCODER` with the wandering episodes in randomised scenes (their own seeds, 5000, ...), so the
encoder has seen varied looks, and the pixel VBE's vision stream starting from it at the paper's vision rate (as the
paper's VBE starts from a pretrained CNN); the policies are trained on the clean demos alone."""
EXPERT_NAME = "behaviorvla_visual_expert"
EXPERT_ENCODER = (*VARIED_ENCODER[:-2], "--image-expert", "40", "--name", EXPERT_NAME)
""":data:`VARIED_ENCODER` with 40 scripted-expert episodes per task (their own seeds, 6000, ..., every 2nd step) in
randomised scenes added to the encoder's pretraining, so it has seen the hand at the object in varied looks."""
FRAME_CONTEXT_NAME = "behaviorvla_visual_frame_context"
FRAME_CONTEXT = (*EXPERT_ENCODER[:-2], "--frame-context", "--name", FRAME_CONTEXT_NAME)
""":data:`EXPERT_ENCODER` with the flow+pbd row's frame context reading frames (``--frame-context``), so that no row
reads the scene from the state; the earlier flow+pbd stays beside it."""
PRESETS = {"pretrained": PRETRAINED_ENCODER, "varied": VARIED_ENCODER, "expert": EXPERT_ENCODER,
           "frame_context": FRAME_CONTEXT}
"""``--preset NAME``: the frame settings of one of the runs above, its arguments put where the flag stands (so the
recorded command is the one written out)."""
VBE_ENCODER_DIR = "vbe-encoder"
FRAME_CONTEXT_DIR = "frame-context"
STATE_CONTEXT_ROW = "flow+pbd (state context)"
"""With ``--frame-context`` the flow+pbd row's frame context reads frames (``BehaviorVLAConfig.context_obs="frame"``,
its models in ``seed_<s>/frame-context/``); the earlier flow+pbd, whose context reads states, stays as this row."""
VBE_TWINS = {"flow+vbe": "flow", "behaviorvla": "flow+pbd"}
"""Each row with the VBE -> the same row without it (the paper's claim: the first beats the second under shift)."""
TRAIN_GROUPS = (("flow+vbe", "behaviorvla"), ("flow", "flow+pbd"))
"""Per training seed two jobs, so two cores stay busy: the VBE rows (stage 1 first) and the VBE-free rows."""
PERCEIVED_DEMOS = "perceived-demos"
"""``--perception``: the seen tasks' demos replayed through the backbone, under ``--out``."""
PERCEIVED_NAME = "behaviorvla_perceived"
"""``--perception``: the results' folder (under ``docs/results/``) and file stem by default."""
REFERENCE_ROWS = {"flow": "flow", "flow+vbe": "flow+vbe", "flow+pbd": "flow+pbd (paper mask m in {0,1})",
                  "behaviorvla": "behaviorvla (paper mask m in {0,1})"}
"""``--reference``: each row -> the state table's row trained the same way (the paper's mask, pooled normalisation)."""
FRAME_FLAGS = ("frame_size", "image_encoder", "image_shift", "camera", "image_pretrain", "image_frozen", "image_wander",
               "image_expert", "image_wander_visual", "shared_encoder", "vbe_encoder", "frame_context", "encoders_only")
"""The pixel models' flags (``--frame-size`` ...), which ``--perception`` (state models) refuses."""


def _train_jobs(a: argparse.Namespace, seeds: Sequence[int]) -> list[dict]:
    """Per seed two jobs, so two cores stay busy: the VBE rows (stage 1 first) and the VBE-free rows."""
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN

    base = {"tasks": list(BEHAVIOR_SEEN), "demos_root": str(a.demos_root), "demos": a.demos,
            "stage1_steps": a.stage1_steps, "stage2_steps": a.stage2_steps, "fresh": a.fresh,
            "prior_scale_max": None, "vision": "pixels", "flow_obs": "pixels", "frame_size": a.frame_size}
    if (a.image_encoder, a.image_shift) != ("light_cnn", 0):  # keys absent before the option: old caches hold
        base.update(image_encoder=a.image_encoder, image_shift=a.image_shift)
    if a.camera is not None:
        base["camera"] = a.camera
    if a.image_pretrain:
        base.update(image_pretrain=a.image_pretrain, image_frozen=a.image_frozen)
        if a.image_wander:  # absent before the option: old caches hold
            base["image_wander"] = a.image_wander
        if a.image_expert:  # absent before the option: old caches hold
            base["image_expert"] = a.image_expert
        if a.image_wander_visual is not None:
            base["image_wander_visual"] = a.image_wander_visual
    groups = [list(g) for g in TRAIN_GROUPS]  # the second keeps flow+pbd: its cached models are the state-context row
    if a.frame_context:
        groups.append(["flow+pbd"])
    shared = {s: {"frame_encoder": str(a.out / f"seed_{s}" / "frame_encoder")} if a.shared_encoder else {}
              for s in seeds}
    sub = [_subdir(a, g[0]) if i != 1 else "" for i, g in enumerate(groups)]
    return [{**base, "run": str(a.out / f"seed_{s}" / sub[i]), "seed": s, "configs": g, **shared[s],
             **({"vbe_encoder": True} if sub[i] == VBE_ENCODER_DIR else {}),
             **({"context_obs": "frame"} if sub[i] == FRAME_CONTEXT_DIR else {})}
            for i, g in enumerate(groups) for s in seeds]


def _subdir(a: argparse.Namespace, row: str) -> str:
    """Where a row's models sit under ``<out>/seed_<s>``: the VBE rows whose VBE starts from the shared encoder in
    ``vbe-encoder/``, the flow+pbd row whose frame context reads frames in ``frame-context/`` (the other rows, the
    encoder and their cells are then those of the run without the option)."""
    from vlapro_envs.policies.behavior_config import ABLATIONS

    if a.frame_context and row == "flow+pbd":
        return FRAME_CONTEXT_DIR
    return VBE_ENCODER_DIR if a.vbe_encoder and ABLATIONS[row][0] else ""  # (use_vbe, use_pbd)


def _perceived_train_jobs(a: argparse.Namespace, seeds: Sequence[int]) -> list[dict]:
    """``--perception``: per seed the two groups of :data:`TRAIN_GROUPS` as state models (state VBE, whose query
    reads the first state; state flow) on the perceived demos, with the state table's best recipe (the paper's
    mask, ``prior_scale_max`` None; pooled normalisation, the config default)."""
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN

    base = {"tasks": list(BEHAVIOR_SEEN), "demos_root": str(a.out / PERCEIVED_DEMOS), "demos": a.demos,
            "stage1_steps": a.stage1_steps, "stage2_steps": a.stage2_steps, "fresh": a.fresh,
            "prior_scale_max": None, "perception": a.perception}
    return [{**base, "run": str(a.out / f"seed_{s}"), "seed": s, "configs": list(g)} for g in TRAIN_GROUPS for s in seeds]


def _perceive(a: argparse.Namespace) -> list[dict]:
    """``--perception``: the seen tasks' state demos recorded under ``--demos-root`` (where missing), then replayed
    through the backbone into ``<out>/perceived-demos`` (:func:`~vlapro_envs.experiments.behavior_units.perceive_job`,
    the tasks split over the workers; the datasets already perceived the same way are kept)."""
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN, load_training_demos
    from vlapro_envs.experiments.demo_perceive import TRAIN_VISUALS

    load_training_demos(BEHAVIOR_SEEN, a.demos_root, a.demos)  # the simulator's state, recorded once, here
    n = max(1, min(a.workers, len(BEHAVIOR_SEEN)))
    jobs = [{"tasks": list(BEHAVIOR_SEEN[i::n]), "source": str(a.demos_root), "out": str(a.out / PERCEIVED_DEMOS),
             "perception": a.perception, "visual": list(TRAIN_VISUALS)} for i in range(n)]
    return [r for rows in map_units(perceive_job, jobs, n, "perceive demos") for r in rows]


def _model_reads(a: argparse.Namespace, seeds: Sequence[int], rows: Sequence[str]) -> dict:
    """What each row's model reads of its observation at inference (``BehaviorVLA.privileged_inputs``: the parts
    that read the state's object and goal slots; with ``--perception`` those slots are the backbone's readings)."""
    from vlapro_envs.policies.behavior_vla import load_behavior_vla

    return {r: list(load_behavior_vla(a.out / f"seed_{seeds[0]}" / _subdir(a, r) / r).privileged_inputs) for r in rows}


def _perceived_error(cells: Sequence[dict], got: Sequence[dict], tasks: Sequence[str]) -> dict | None:
    """The backbone's mean absolute error (cm, per coordinate) on the cells' own rollouts, object and goal, over the
    cells of ``tasks``; None where the cells were not perceived."""
    errs = [r["perceived"] for c, r in zip(cells, got) if c["task"] in tasks and "perceived" in r]
    if not errs:
        return None
    out = {}
    for name, want in (("obj", (4, 5, 6)), ("goal", (36, 37, 38))):
        vals = [e["mean_abs_error"][e["slots"].index(s)] for e in errs for s in want if s in e["slots"]]
        if vals:
            out[name] = 100 * float(np.mean(vals))
    return out


def _reference(path: Path, table: dict, tasks: dict, seeds: Sequence[int], episodes: int) -> dict:
    """``--reference``: the state table's (``benchmarks/behaviorvla_eval.py``'s results ``path``) rows of the same
    recipe (:data:`REFERENCE_ROWS`) on the simulator's state, for the same training seeds and tasks and the first
    ``episodes`` of its episode seeds (the same env seeds, 1000, ...), beside this run's clean rows: each split's
    mean and this run's clean row minus it (paired over (training seed, task), rliable 95 % CI)."""
    state = json.loads(Path(path).read_text(encoding="utf-8"))
    out: dict[str, Any] = {"file": str(Path(path).resolve().relative_to(ROOT)) if Path(path).resolve().is_relative_to(ROOT)
                           else str(path), "run_line": state.get("run_line"), "episodes": episodes,
                           "max_steps": 500, "rows": REFERENCE_ROWS, "seen": {}, "unseen": {}}
    for split, ts in tasks.items():
        for name, key in REFERENCE_ROWS.items():
            row = state["ablation"][split].get(key)
            if row is None or any(t not in row or str(s) not in row[t]["flags"]
                                  or len(row[t]["flags"][str(s)]) < episodes for t in ts for s in seeds):
                raise SystemExit(f"--reference {path}: its {split} row {key!r} lacks {episodes} episodes of training "
                                 f"seeds {list(seeds)} on {ts}")
            ref = {t: {"flags": {str(s): row[t]["flags"][str(s)][:episodes] for s in seeds}} for t in ts}
            mean = float(np.mean([ref[t]["flags"][str(s)] for t in ts for s in seeds]))
            d = versus({"perceived": table["clean"][split][name], "state": ref}, ts, seeds, baseline="state")
            out[split][name] = {"mean": mean, "flags": {t: ref[t]["flags"] for t in ts},
                                "perceived_minus_state": d["perceived"]}
    return out


def _encoder_jobs(a: argparse.Namespace, seeds: Sequence[int]) -> list[dict]:
    """Per seed the shared frame encoder's pretraining (:func:`vlapro_envs.experiments.behavior_units.encoder_job`), the cores split."""
    base = {k: v for k, v in _train_jobs(a, seeds[:1])[0].items()
            if k not in ("configs", "run", "seed", "frame_encoder", "vbe_encoder")}  # what the rows read
    threads = max(1, a.workers // len(seeds))
    return [{**base, "run": str(a.out / f"seed_{s}"), "seed": s, "threads": threads} for s in seeds]


def _paired(rows: dict, a: str, b: str, tasks: Sequence[str], seeds: Sequence[int]) -> dict:
    """Mean paired difference ``a - b`` over (training seed, task), rliable stratified-bootstrap 95 % CI."""
    return versus({a: rows[a], b: rows[b]}, tasks, seeds, baseline=b)[a]


def _fmt(d: dict | None) -> str:
    return "" if d is None else f"{d['diff']:+.2f} [{d['diff_ci95'][0]:+.2f}, {d['diff_ci95'][1]:+.2f}]"


def _pretrain_text(result: dict) -> str:
    n = result.get("image_pretrain", 0)
    if not n:
        return ""
    wander, expert = result.get("image_wander", 0), result.get("image_expert", 0)
    look = result.get("image_wander_visual", "clean")
    scenes = "" if look == "clean" else f" in {look} scenes"
    extra = " + ".join([*([f"{wander} wandering"] if wander else []), *([f"{expert} expert"] if expert else [])])
    return (f", the flow's encoder pretrained {n:,} steps on the object and goal xyz"
            f"{f' (clean demo frames + {extra} episodes per task{scenes})' if extra else ''}"
            f"{' and frozen' if result.get('image_frozen') else ''}"
            f"{', once per training seed and shared by the four rows' if result.get('shared_encoder') else ''}"
            f"{'; the VBE rows start their VBE vision stream from it too (stage-1 vision lr 1e-5, appendix B.1.3)' if result.get('vbe_encoder') else ''}")


def _context_text(result: dict) -> str:
    if not result.get("frame_context"):
        return ""
    return (f"; the flow+pbd row's frame context reads the frames and the robot's state slots "
            f"(`context_obs=\"frame\"`), the earlier one, on the whole state, is the row `{STATE_CONTEXT_ROW}`")


def _models_text(result: dict) -> str:
    """The first paragraph's account of the models and what they observe."""
    if not result.get("perception"):
        return (f"Pixel models ({result['frame_size']}x{result['frame_size']} frames, image encoder "
                f"`{result.get('image_encoder', 'light_cnn')}`, training shift {result.get('image_shift', 0)} px, camera "
                f"`{result.get('camera', 'corner2')}`{_pretrain_text(result)}{_context_text(result)}) "
                "trained on clean scenes, ")
    reads = "; ".join(f"{r}: {', '.join(v) or 'nothing'}" for r, v in result.get("model_reads", {}).items())
    return (f"State models on **perceived state, nothing privileged**: {result['observations']}. Trained (stage 1 "
            f"{result['stage1_steps']} steps, stage 2 {result['stage2_steps']} steps, {result['demos']} demos per seen "
            f"task, the paper's mask m in {{0, 1}}, pooled normalisation with statistics from the perceived demos) "
            f"on the seen tasks' demos replayed through the same backbone, clean and randomised frames alternating. "
            f"The parts of each model that read the (perceived) object and goal slots: {reads}. ")


def format_markdown(result: dict) -> str:
    title = "from perceived state" if result.get("perception") else "under visual shift"
    lines = [f"# BehaviorVLA {title} ({result['run_line']})", "",
             _models_text(result) +
             f"{len(result['seeds'])} training seed{'s' if len(result['seeds']) > 1 else ''} x {result['episodes']} "
             "episodes per cell of at most "
             f"{result['max_steps']} steps, lambda = 1, K = 5. "
             + ("Differences: mean paired difference over (training seed, task), rliable stratified bootstrap 95 % CI."
                if len(result["seeds"]) > 1 else
                "Differences: mean paired difference over the tasks; one training seed, so the 95 % CI is the paired "
                "episode bootstrap (the rows' cells share their env seeds; the training seed's own variation is not "
                "in it)."), ""]
    for split in ("seen", "unseen"):
        tasks = result["tasks"][split]
        rows = []
        for name in result["rows"]:
            c, r = (result["table"][lv][split][name] for lv in LEVELS)
            rows.append([name, f"{c['mean']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]",
                         _fmt(result["versus_flow"]["clean"][split].get(name)),
                         f"{r['mean']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]",
                         _fmt(result["versus_flow"]["randomized"][split].get(name)),
                         _fmt(result["shift"][split][name])])
        lines += [f"## Table 3, {split} tasks ({', '.join(tasks)})", "",
                  markdown_table(["row", "clean", "minus flow", "randomised", "minus flow", "randomised minus clean"],
                                 rows), ""]
    rows = [[f"{a} minus {b}", split, *(_fmt(result["vbe_vs_twin"][lv][split][a]) for lv in LEVELS)]
            for a, b in VBE_TWINS.items() for split in ("seen", "unseen")]
    lines += ["## With the VBE minus without it (the paper's claim: above zero under shift)", "",
              markdown_table(["pair", "split", "clean", "randomised"], rows), ""]
    per, cols = [], [(sp, t) for sp in ("seen", "unseen") for t in result["tasks"][sp]]
    for lv in LEVELS:
        for name in result["rows"]:
            per.append([lv, name, *(f"{result['table'][lv][sp][name][t]['successes']}/"
                                    f"{result['table'][lv][sp][name][t]['trials']}" for sp, t in cols)])
    lines += ["## Per task (successes / trials over the training seeds)", "",
              markdown_table(["scene", "row", *(f"{t} ({sp})" for sp, t in cols)], per), ""]
    ref = result.get("reference")
    if ref:
        rows = [[name, split, f"{ref[split][name]['mean']:.2f}",
                 f"{result['table']['clean'][split][name]['mean']:.2f}", _fmt(ref[split][name]["perceived_minus_state"])]
                for split in ("seen", "unseen") for name in result["rows"] if name in ref[split]]
        lines += ["## Against the same recipe on the simulator's state", "",
                  f"The state table's rows trained the same way (`{ref['file']}`: "
                  + ", ".join(f"`{k}`" for k in ref["rows"].values())
                  + f"), the same training seed{'s' if len(result['seeds']) > 1 else ''} and the first "
                  f"{ref['episodes']} of its episode seeds (the same env seeds), at most {ref['max_steps']} steps; "
                  "its models read the simulator's object, goal and quaternion.", "",
                  markdown_table(["row", "split", "simulator state", "perceived, clean", "perceived minus state"],
                                 rows), ""]
    if result.get("perceived_error"):
        err = [[lv, sp, *(f"{result['perceived_error'][lv][sp].get(k, float('nan')):.1f}" for k in ("obj", "goal"))]
               for lv in LEVELS for sp in ("seen", "unseen") if result["perceived_error"][lv][sp]]
        demo = result.get("perceived_demos", [])
        lines += ["## The backbone's readings on the policies' own rollouts", "",
                  "Mean |read - true| per coordinate (cm) over every step of every episode of the four rows"
                  + (f"; on the training demos the median Euclidean error was object "
                     f"{np.median([d['median_error_cm']['obj'] for d in demo if d['median_error_cm']]):.1f} cm, goal "
                     f"{np.median([d['median_error_cm']['goal'] for d in demo if d['median_error_cm']]):.1f} cm (median "
                     f"over tasks)" if any(d["median_error_cm"] for d in demo) else "") + ".", "",
                  markdown_table(["scene", "split", "object (cm)", "goal (cm)"], err), ""]
    return "\n".join(lines)


def _plot(result: dict, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    names = result["rows"]
    w = 0.8 / len(names)
    for ax, split in zip(axes, ("seen", "unseen")):
        for i, n in enumerate(names):
            m = [result["table"][lv][split][n]["mean"] for lv in LEVELS]
            ci = np.array([result["table"][lv][split][n]["ci95"] for lv in LEVELS]).T
            x = np.arange(len(LEVELS)) + (i - (len(names) - 1) / 2) * w
            ax.bar(x, m, w, yerr=[np.array(m) - ci[0], ci[1] - np.array(m)], capsize=3, label=n)
        ax.set_xticks(np.arange(len(LEVELS)), LEVELS)
        ax.set_title(f"{split} tasks")
        ax.set_ylim(0, 1)
    axes[0].set_ylabel("success rate (95% CI)")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"BehaviorVLA, state models on perceived state (backbone {result['perception']}, nothing privileged)"
                 if result.get("perception") else
                 f"BehaviorVLA, pixel models ({result['frame_size']} px, {result.get('image_encoder', 'light_cnn')}), "
                 "trained on clean scenes")
    fig.tight_layout()
    return write_png(fig, path)


def expand_preset(argv: Sequence[str]) -> list[str]:
    """``argv`` with each ``--preset NAME`` replaced, in place, by that preset's arguments (:data:`PRESETS`)."""
    out, it = [], iter(argv)
    for x in it:
        if x == "--preset" or x.startswith("--preset="):
            name = x.split("=", 1)[1] if "=" in x else next(it, None)
            if name not in PRESETS:
                raise SystemExit(f"--preset must be one of {', '.join(PRESETS)}; got {name!r}")
            out += PRESETS[name]
        else:
            out.append(x)
    return out


def main(argv: Sequence[str] | None = None) -> dict:
    argv = expand_preset(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", choices=list(PRESETS), default=None,
                   help="the frame settings of a documented run (PRESETS), its arguments put in place of this flag")
    p.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    p.add_argument("--episodes", type=int, default=30, help="episodes per cell (default 30)")
    p.add_argument("--demos", type=int, default=30, help="demonstrations per seen task (default 30)")
    p.add_argument("--frame-size", type=int, default=64, help="frames' side in pixels (default 64; the paper's 224)")
    p.add_argument("--image-encoder", default="light_cnn", choices=["light_cnn", "keypoints"],
                   help="frame encoder of the VBE and the flow (default light_cnn, global-pooled; keypoints: "
                        "spatial soft-argmax, policies/vision.py)")
    p.add_argument("--image-shift", type=int, default=0,
                   help="random shift of the flow's training frames, in pixels (DrQ; default 0: none)")
    p.add_argument("--camera", default=None, help="frames' camera, of training demos and evaluation (default the "
                   "env's, corner2; e.g. corner, closer to the table)")
    p.add_argument("--image-pretrain", type=int, default=0,
                   help="steps pretraining the flow's frame encoder to regress the object and goal xyz from the "
                        "training frames (BehaviorVLAConfig.flow_image_pretrain; default 0: none)")
    p.add_argument("--image-frozen", action="store_true", help="keep the pretrained frame encoder fixed in stage 2")
    p.add_argument("--image-wander", type=int, default=0,
                   help="episodes per training task of wandering_frames (the hand driven away from the objects) added "
                        "to the encoder's pretraining (default 0: the demos' frames alone; needs --image-pretrain)")
    p.add_argument("--image-expert", type=int, default=0,
                   help="episodes per training task of expert_frames (the scripted expert at work, from seeds 6000, "
                        "..., every 2nd step) added to the encoder's pretraining, in the --image-wander-visual look "
                        "(default 0; needs --image-pretrain)")
    p.add_argument("--image-wander-visual", default=None, metavar="LEVEL",
                   help="the scenes of the extra pretraining episodes (wandering and expert): a level of "
                        "vlapro_envs.visual (e.g. randomized), drawn from their own reset seeds (5000, ... and "
                        "6000, ...), which the evaluation's episodes never show; the demos stay clean (default: "
                        "clean; needs --image-wander or --image-expert)")
    p.add_argument("--shared-encoder", action="store_true",
                   help="pretrain the flow's frame encoder once per training seed (as the flow row's own) and give "
                        "every row a copy: the rows then read frames through one encoder and differ only by the VBE "
                        "and the PBD, for a quarter of the pretraining (needs --image-pretrain)")
    p.add_argument("--vbe-encoder", action="store_true",
                   help="also start the pixel VBE's vision stream from the shared encoder, trained at the paper's "
                        "vision rate 1e-5 (appendix B.1.3: a pretrained CNN); the VBE rows train into "
                        f"seed_<s>/{VBE_ENCODER_DIR}/, the other rows are reused (needs --shared-encoder; the VBE's "
                        "kind and widths must be the flow encoder's)")
    p.add_argument("--frame-context", action="store_true",
                   help="the flow+pbd row's frame context (its stand-in for the VBE's z_proto and z_phase) reads what "
                        "the flow reads of O_0 and O_t, the frame and the robot's state slots, instead of the whole "
                        "state (BehaviorVLAConfig.context_obs='frame'; models in "
                        f"seed_<s>/{FRAME_CONTEXT_DIR}/); the earlier row stays as '{STATE_CONTEXT_ROW}'")
    p.add_argument("--perception", default=None, metavar="BACKBONE",
                   help="the table from perceived state, nothing privileged: state models trained on the seen demos "
                        "replayed through this perception backbone ('default': the shipped one; or a backbone folder) "
                        "and evaluated behind PerceivedStateWrapper(privileged='zero') on it (module doc; the frame "
                        f"flags do not apply; results default to docs/results/{PERCEIVED_NAME}/{PERCEIVED_NAME}.*)")
    p.add_argument("--reference", type=Path, default=None, metavar="JSON",
                   help="the state table's results (benchmarks/behaviorvla_eval.py, e.g. docs/results/"
                        "behaviorvla_ablation/behaviorvla_ablation.json): its rows of the same recipe (REFERENCE_ROWS), "
                        "training seeds and first --episodes episode seeds are set beside the clean rows")
    p.add_argument("--name", default=None,
                   help=f"results file stem (default behaviorvla_visual; with --perception {PERCEIVED_NAME})")
    p.add_argument("--stage1-steps", type=int, default=600)
    p.add_argument("--stage2-steps", type=int, default=2000)
    p.add_argument("--tasks", default="pick-place,block-place-behind",
                   help="evaluation tasks, at least one seen and one unseen of the state table's (default "
                        "pick-place,block-place-behind: each pixel cell renders a frame per step, about 10 ms on a CPU)")
    p.add_argument("--max-steps", type=int, default=200,
                   help="episode limit (default 200, as the residual runs; each step renders a frame, about 10 ms "
                        "on a CPU; the state table's 500 would cost about twice the frames)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes / local Ray CPUs")
    p.add_argument("--backend", default="local", choices=["local", "ray"], help="rollout engine backend")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local instance)")
    p.add_argument("--out", type=Path, default=ROOT / "artifacts" / "behaviorvla-visual")
    p.add_argument("--demos-root", type=Path, default=None, help="frame demos (default <out>/demos)")
    p.add_argument("--results", type=Path, default=None,
                   help=f"results folder (default docs/results/behaviorvla_visual; with --perception "
                        f"docs/results/{PERCEIVED_NAME})")
    p.add_argument("--fresh", action="store_true", help="ignore cached units")
    p.add_argument("--train-only", action="store_true", help="train (or load) the models and stop")
    p.add_argument("--encoders-only", action="store_true",
                   help="pretrain (or load) the shared frame encoders and stop, e.g. to read them with "
                        "readout_shift.py (needs --shared-encoder)")
    a = p.parse_args(argv)
    a.demos_root = a.demos_root or a.out / "demos"
    a.name = a.name or (PERCEIVED_NAME if a.perception else "behaviorvla_visual")
    a.results = a.results or RESULTS / (PERCEIVED_NAME if a.perception else "behaviorvla_visual")
    if a.perception is not None:
        given = [f"--{f.replace('_', '-')}" for f in FRAME_FLAGS if getattr(a, f) != p.get_default(f)]
        if given:
            p.error(f"--perception trains state models on perceived demos; the pixel models' flags {given} do not apply")
        if not a.perception:
            p.error("--perception needs 'default' or a backbone folder")
        if a.perception != "default":
            a.perception = str(Path(a.perception).resolve())
    seeds = [int(s) for s in a.seeds.split(",")]
    from vlapro_envs.policies.behavior_config import ABLATIONS
    from vlapro_envs.experiments.behavior import BEHAVIOR_SEEN, BEHAVIOR_UNSEEN, load_training_demos

    chosen = [t.strip() for t in a.tasks.split(",") if t.strip()]
    bad = [t for t in chosen if t not in EVAL_SEEN + BEHAVIOR_UNSEEN]
    if bad or not any(t in EVAL_SEEN for t in chosen) or not any(t in BEHAVIOR_UNSEEN for t in chosen):
        p.error(f"--tasks must name at least one of the table's seen tasks {list(EVAL_SEEN)} and one of its unseen "
                f"tasks {list(BEHAVIOR_UNSEEN)}; got {chosen}")
    if (a.image_wander or a.image_expert or a.image_frozen or a.shared_encoder) and not a.image_pretrain:
        p.error("--image-wander, --image-expert, --image-frozen and --shared-encoder act on the encoder's "
                "pretraining: give --image-pretrain N (N > 0)")
    if a.encoders_only and not a.shared_encoder:
        p.error("--encoders-only stops after the shared frame encoders: give --shared-encoder")
    if a.vbe_encoder and not a.shared_encoder:
        p.error("--vbe-encoder starts the VBE from the shared frame encoder: give --shared-encoder")
    if a.image_wander_visual is not None and not (a.image_wander or a.image_expert):
        p.error("--image-wander-visual sets the extra pretraining episodes' scenes: give --image-wander N or "
                "--image-expert N (N > 0)")
    if a.image_wander_visual is not None:
        from vlapro_envs.errors import ConfigError
        from vlapro_envs.visual import resolve_visual

        try:
            resolve_visual(a.image_wander_visual)
        except ConfigError as e:
            p.error(f"--image-wander-visual: {e}")
    for flag, n in (("--image-wander", a.image_wander), ("--image-expert", a.image_expert)):
        if n < 0:
            p.error(f"{flag} must be >= 0 episodes per task, got {n}")
    tasks = {"seen": [t for t in EVAL_SEEN if t in chosen], "unseen": [t for t in BEHAVIOR_UNSEEN if t in chosen]}
    t0 = time.perf_counter()
    perceived = _perceive(a) if a.perception else None
    if perceived is None:
        load_training_demos(BEHAVIOR_SEEN, a.demos_root, a.demos, pixels=True, frame_size=a.frame_size,
                            camera=a.camera)  # once, here
    encoders = (map_units(encoder_job, _encoder_jobs(a, seeds), min(a.workers, len(seeds)),
                         "pretrain (shared frame encoders)") if a.shared_encoder else [])
    if a.encoders_only:
        return {"frame_encoders": encoders}
    train = (map_units(train_job, _perceived_train_jobs(a, seeds), a.workers, "train (state models, perceived demos)")
             if perceived is not None else map_units(train_job, _train_jobs(a, seeds), a.workers, "train (pixel models)"))
    if a.train_only:
        return {"train": train}
    rows = list(ABLATIONS) + ([STATE_CONTEXT_ROW] if a.frame_context else [])
    per = []
    for s in seeds:  # seed by seed, both scenes of a seed together: a run stopped early has whole seeds checkpointed
        for lv in LEVELS:
            kw = dict(env_kwargs={**({} if lv == "clean" else {"visual": lv}),
                                  **({} if a.camera is None else {"camera_name": a.camera})}, max_steps=a.max_steps,
                      options=perceived_options(a.perception) if a.perception else ())
            per += [(lv, c) for c in cell_jobs(a.out, [s], list(ABLATIONS), tasks["seen"] + tasks["unseen"], [1.0],
                                                [5], a.episodes, subdir={r: _subdir(a, r) for r in ABLATIONS}, **kw)]
            if a.frame_context:  # the earlier flow+pbd: the same jobs (and cached cells) as without the option
                per += [(lv, {**c, "config": STATE_CONTEXT_ROW})
                        for c in cell_jobs(a.out, [s], ["flow+pbd"], tasks["seen"] + tasks["unseen"], [1.0], [5],
                                            a.episodes, **kw)]
    res = run_cells([c for _, c in per], make_backend(a.backend, workers=a.workers, address=a.address), a.out / "cells",
                    fresh=a.fresh, desc="rollout cells (clean + randomised)")
    cells = {lv: [c for l2, c in per if l2 == lv] for lv in LEVELS}
    got = {lv: [r for (l2, _), r in zip(per, res) if l2 == lv] for lv in LEVELS}
    table = {lv: {split: rate_table([c for c in cells[lv] if c["task"] in tasks[split]],
                                     [r for c, r in zip(cells[lv], got[lv]) if c["task"] in tasks[split]],
                                     "config", tasks[split], seeds)
                  for split in ("seen", "unseen")} for lv in LEVELS}
    result: dict[str, Any] = {
        "tasks": tasks, "rows": rows, "seeds": seeds, "episodes": a.episodes, "frame_size": a.frame_size,
        "image_encoder": a.image_encoder, "image_shift": a.image_shift, "camera": a.camera or "corner2",
        "image_pretrain": a.image_pretrain, "image_frozen": a.image_frozen, "image_wander": a.image_wander,
        "image_expert": a.image_expert,
        "image_wander_visual": a.image_wander_visual or "clean", "shared_encoder": a.shared_encoder,
        "vbe_encoder": a.vbe_encoder, "frame_context": a.frame_context,
        "max_steps": a.max_steps,
        "levels": list(LEVELS), "frame_encoders": encoders, "train": train, "table": table,
        "versus_flow": {lv: {sp: versus(table[lv][sp], tasks[sp], seeds) for sp in tasks} for lv in LEVELS},
        "vbe_vs_twin": {lv: {sp: {v: _paired(table[lv][sp], v, b, tasks[sp], seeds) for v, b in VBE_TWINS.items()}
                             for sp in tasks} for lv in LEVELS},
        "shift": {sp: {n: _paired({lv: table[lv][sp][n] for lv in LEVELS}, "randomized", "clean", tasks[sp], seeds)
                       for n in rows}
                  for sp in tasks},
    }
    if perceived is not None:
        result.update(perception=a.perception, perceived_demos=perceived, demos=a.demos,
                      stage1_steps=a.stage1_steps, stage2_steps=a.stage2_steps,
                      observations=("the 39-d state with the object and goal xyz (slots 4-6, 22-24, 36-38) read from "
                                    f"each RGB-D frame by the perception backbone `{a.perception}`, hand xyz and "
                                    "gripper (0-3, 18-21) from proprioception, zeros in the object-quaternion and "
                                    "second-object slots (7-17, 25-35): `PerceivedStateWrapper(privileged=\"zero\")`, "
                                    "and the instruction; the VBE's retrieval query reads the first such state"),
                      model_reads=_model_reads(a, seeds, rows),
                      perceived_error={lv: {sp: _perceived_error(cells[lv], got[lv], tasks[sp]) for sp in tasks}
                                       for lv in LEVELS})
    if a.reference is not None:
        result["reference"] = _reference(a.reference, table, tasks, seeds, a.episodes)
    units = [r["wall_s"] for r in encoders + train] + [r["wall_s"] for lv in LEVELS for r in got[lv]]
    result["unit_seconds"] = float(sum(units))
    result["wall_s"] = time.perf_counter() - t0
    result["run_line"] = run_line("behaviorvla_visual.py", argv)
    result["environment"] = environment()
    a.results.mkdir(parents=True, exist_ok=True)
    write_json(a.results / f"{a.name}.json", result)
    write_text(a.results / f"{a.name}.md", format_markdown(result))
    _plot(result, a.results / f"{a.name}.png")
    print(format_markdown(result))
    return result


if __name__ == "__main__":
    main()
