"""The ``vlapro`` command line: list the catalog, run an expert with its stage trace.

``vlapro tasks`` lists tasks (``--family``, ``--split``, ``--json``); ``vlapro families`` prints
the family table; ``vlapro rollout --task T --expert`` runs one episode and prints each stage
change with the step it happened at, then the success.

Families are taken in either spelling (``--family pick-place`` or ``pick_place``); an unknown
task or family names the closest and points at ``vlapro tasks`` / ``vlapro families``; a
misspelt flag or subcommand gets the closest one suggested (``--sed 3``: did you mean
``--seed``?) under the usage of the subcommand typed; output into a pipe that closes early
(``vlapro tasks --json | head -1``) ends quietly with status 141, as ``yes | head`` does.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Sequence

from vlapro_envs.errors import ConfigError, UnknownTaskError, VLAProError

from .cliargs import (SuggestingParser, add_backend, command_line, family, int_list, name_list, nonneg_int, pos_float,
                      pos_int, pos_int_or_end, task_name, task_names, timeout_kwargs)
from .engine import make_backend

__all__ = ["main", "eval_config", "CLIError"]


class CLIError(ConfigError):
    """A ``vlapro`` flag whose value cannot be used (``field`` is the flag; the message says what is allowed)."""


def _cmd_tasks(args: argparse.Namespace) -> int:
    from vlapro_envs import list_tasks

    tasks = list_tasks(family=args.family, split=args.split)
    if args.json:
        print(json.dumps([t.to_dict() for t in tasks], indent=1))
        return 0
    print("| task | family | split | source | D_i (action/entity/ee/target) |")
    print("|---|---|---|---|---|")
    for t in tasks:
        d = " ; ".join("/".join(s.key()) for s in t.procedural_states)
        print(f"| {t.name} | {t.family} | {t.split} | {t.source_task or ''} | {d} |")
    print(f"\n{len(tasks)} tasks")
    return 0


def _cmd_families(args: argparse.Namespace) -> int:
    from vlapro_envs import list_families

    fams = list_families()
    if args.json:
        print(json.dumps(fams, indent=1))
        return 0
    print("| family | seen | unseen | pretrain |\n|---|---|---|---|")
    for fam, splits in sorted(fams.items()):
        print(f"| {fam} | " + " | ".join(", ".join(splits.get(s, [])) for s in ("seen", "unseen", "pretrain")) + " |")
    return 0


def _cmd_design(args: argparse.Namespace) -> int:
    """The README's family design table: D_i per task; source, reasoning and ceiling per unseen task."""
    from pathlib import Path

    from vlapro_envs import list_families, get_task

    ceilings: dict[str, str] = {}
    if args.ceiling is not None:
        path = Path(args.ceiling)
        if not path.is_file():
            raise CLIError("--ceiling", str(path), "must be a results file of `python benchmarks/transfer_ceiling.py`")
        for name, row in json.loads(path.read_text()).get("tasks", {}).items():
            best = "" if row.get("declared_is_best", True) else f" (best: {row['best_source']} {row['best_ceiling']:.0%})"
            ceilings[name] = f"{row['successes']}/{row['trials']}{best}"
    else:
        print("vlapro design: the transfer-ceiling column reads n/a; run `python benchmarks/transfer_ceiling.py` "
              "and pass its results file as --ceiling FILE to fill it", file=sys.stderr)
    stage = lambda t: " → ".join("/".join(s.key()) for s in t.procedural_states)  # noqa: E731
    print("| family | split | task | D_i (action/entity_shape/ee_orientation/target_point per stage) | source | transfer ceiling | why |")
    print("|---|---|---|---|---|---|---|")
    for fam, splits in sorted(list_families().items()):
        for split in ("seen", "unseen", "pretrain"):
            for name in splits.get(split, []):
                t = get_task(name)
                extra = (f"{t.source_task} | {ceilings.get(name, 'n/a')} | {t.rationale}" if split == "unseen" else " | | ")
                print(f"| {fam} | {split} | {name} | {stage(t)} | {extra} |")
    return 0


def _cmd_rollout(args: argparse.Namespace) -> int:
    import gymnasium as gym
    import numpy as np

    from vlapro_envs import get_task
    from vlapro_envs.experts import make_expert

    task = get_task(args.task)
    env = gym.make(task.env_id, max_episode_steps=args.max_steps)
    policy = make_expert(args.policy_of or task.name) if args.expert else None
    rng = np.random.default_rng(args.seed)
    obs, info = env.reset(seed=args.seed)
    print(f"task {task.name} seed {args.seed}: {info['instruction']!r}")
    print(f"  step   0  stage 0  {info['procedural_state']}")
    stage, ret, t = 0, 0.0, 0
    for t in range(1, args.max_steps + 1):
        action = policy(obs) if policy else rng.uniform(-1, 1, 4)
        obs, reward, terminated, truncated, info = env.step(action)
        ret += float(reward)
        if info["stage"] != stage:
            stage = info["stage"]
            print(f"  step {t:3d}  stage {stage}  {info['procedural_state']}")
        if info["success"] and not args.continue_after_success:
            break
        if terminated or truncated:
            break
    env.close()
    print(f"success={info['success']} steps={t} return={ret:.1f}")
    return 0 if info["success"] or not args.expert else 1


def _cmd_demos(args: argparse.Namespace) -> int:
    """Record scripted-expert demonstrations as Minari datasets (resumable: rerun to continue)."""
    import time

    from vlapro_envs.experiments.demos import DemosError, default_root, record_split

    if args.format == "lerobot":
        _check_lerobot_export(args)  # before recording anything
    tasks = list(args.tasks) if args.tasks else None
    root = args.root if args.root is not None else default_root()
    t0 = time.perf_counter()
    try:
        summaries = record_split(
            args.split, args.episodes, root, seed=args.seed, keep_failures=args.keep_failures,
            pixels=args.pixels, overwrite=args.overwrite, tasks=tasks, jpeg=args.jpeg, frame_size=args.frame_size,
            camera=args.camera,
        )
    except KeyboardInterrupt:
        print("vlapro: interrupted; rerun the same command to continue from the finished episodes", file=sys.stderr)
        return 130
    except (DemosError, OSError) as exc:
        print(f"vlapro: error: {exc}", file=sys.stderr)
        return 2
    print("| task | dataset | episodes | failed seeds | env steps | MB | s |\n|---|---|---|---|---|---|---|")
    for s in summaries:
        note = " (existing, same parameters: kept; --overwrite re-records)" if s.skipped_existing else ""
        print(f"| {s.task} | {s.dataset_id}{note} | {s.episodes} | {len(s.failed_seeds)} | {s.env_steps} "
              f"| {s.size_bytes / 1e6:.2f} | {s.wall_s:.1f} |")
    total = sum(s.size_bytes for s in summaries) / 1e6
    print(f"\n{len(summaries)} datasets under {root} ({total:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    if args.format == "lerobot":
        return _export_lerobot(args, [s.task for s in summaries], root)
    return 0


def _check_lerobot_export(args: argparse.Namespace) -> None:
    from vlapro_envs.experiments.lerobot_bridge import lerobot_available

    if args.out is None:
        raise CLIError("--out", None, "is required with --format lerobot (the LeRobotDataset folder)")
    if not lerobot_available():
        raise CLIError("--format", "lerobot", "needs LeRobot (pip install 'lerobot[dataset]', Python >= 3.12; "
                       "tools/lerobot_lane.sh builds such a venv)")
    from vlapro_envs.experiments.lerobot_bridge.dataset import export_obs_type

    export_obs_type(args.state, args.pixels)  # a --state no observation type serves fails before recording
    if args.phase_prior is not None:  # a folder that serves no prior fails before recording
        from vlapro_envs.experiments.lerobot_bridge.prior import load_prior_model

        load_prior_model(args.phase_prior)


def _export_lerobot(args: argparse.Namespace, tasks: list[str], root: Any) -> int:
    """``vlapro demos --format lerobot``: the recorded demos as one LeRobotDataset (needs LeRobot)."""
    import time

    from vlapro_envs.experiments.lerobot_bridge.dataset import export_lerobot

    t0 = time.perf_counter()
    s = export_lerobot(tasks, args.out, root=root, repo_id=args.repo_id, video=args.video, overwrite=args.overwrite,
                       max_episodes=args.episodes, state=args.state, phase_prior=args.phase_prior, progress=True)
    prior = f"; phase prior {s['phase_prior']['dim']} floats in observation.state" if s["phase_prior"] else ""
    print(f"LeRobotDataset {s['repo_id']} at {s['root']}: {s['episodes']} episodes, {s['frames']} frames "
          f"({', '.join(s['tasks'])}; state {s['state']}, obs_type {s['obs_type']}{prior}) in {time.perf_counter() - t0:.1f} s")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    """VLA-Pro Algorithm 1: demos (if missing), backbone, base LoRA, task LoRAs, memory bank; optional evaluation."""
    from vlapro_envs.experiments.pipeline import build, evaluate, format_table
    from vlapro_envs.storage import atomic_write_text, dumps_json

    result = build(args.root, train_seeds=list(args.seeds), quick=args.quick, workers=args.workers or os.cpu_count() or 1)
    print(f"built {len(result.runs)} run(s) under {result.root} in {result.summary['wall_s']:.0f} s; summary: {result.summary_path}")
    if args.eval:
        for run in result.runs:
            res = evaluate(run["run"], episode_seeds=range(args.eval_seed, args.eval_seed + args.eval_episodes))
            atomic_write_text(run["run"] / "eval.json", dumps_json(res))
            print(f"\nseed {run['seed']}:\n{format_table(res)}")
    return 0


def _cmd_behavior(args: argparse.Namespace) -> int:
    """BehaviorVLA: demos (if missing), stage 1 (VBE), prototype bank, stage 2 for each table-3 configuration."""
    from pathlib import Path

    import numpy as np

    from vlapro_envs.experiments.behavior import build_behavior, load_training_demos, training_tasks
    from vlapro_envs.experiments.engine import Job, Method, run_jobs
    from vlapro_envs.policies.base import InstructionEncoder
    from vlapro_envs.policies.behavior_config import ABLATIONS, BehaviorVLAConfig
    from vlapro_envs.policies.stage1 import Stage1Config

    tasks = list(training_tasks(args.tasks or "relational", allow_unseen=True))
    names = list(args.configs)
    bad = [c for c in names if c not in ABLATIONS]
    if bad:
        raise ConfigError("--configs", ",".join(bad), f"must be among {sorted(ABLATIONS)}")
    root = Path(args.root)
    embed = InstructionEncoder()
    demos = load_training_demos(tasks, root / "demos", args.demos)
    s1 = Stage1Config(steps=args.stage1_steps, lr=args.lr, vision_lr=args.lr)
    cfgs = {n: BehaviorVLAConfig(use_vbe=ABLATIONS[n][0], use_pbd=ABLATIONS[n][1], steps=args.stage2_steps, lr=args.lr)
            for n in names}
    run = root / f"seed_{args.seed}"
    out = build_behavior(demos, run, seed=args.seed, embed=embed, stage1=s1, configs=cfgs)
    secs = ", ".join(f"{k} {v:.0f} s" for k, v in out["seconds"].items())
    print(f"trained {', '.join(names)} under {run} ({secs})")
    if args.eval_episodes:
        seeds = tuple(range(args.eval_seed, args.eval_seed + args.eval_episodes))
        jobs = [Job(Method("behaviorvla", params=(("config", n),)), t, seeds, args.seed, str((run / n).resolve()))
                for n in out["models"] for t in tasks]
        recs = run_jobs(jobs, make_backend(args.backend, workers=args.workers, address=args.address,
                                           **timeout_kwargs(args)))
        print("| config | " + " | ".join(tasks) + " |")
        print("|---|" + "---|" * len(tasks))
        for n in out["models"]:
            m = f"behaviorvla[config={n}]"
            rates = [np.mean([r.success for r in recs if r.method == m and r.task == t]) for t in tasks]
            print(f"| {n} | " + " | ".join(f"{r:.2f}" for r in rates) + " |")
    return 0


def eval_config(args: argparse.Namespace) -> Any:
    """``vlapro eval``'s flags as the one :class:`~.eval_config.EvalConfig` (validated there, once).

    A flag left out is ``None`` and takes the preset's value (``--quick`` or not): the CLI decides nothing.
    """
    from vlapro_envs.experiments.eval_config import EvalConfig
    from vlapro_envs.experiments.gate_fit import GateFitConfig

    return EvalConfig(
        track=args.track, quick=args.quick, tasks=args.tasks, kinds=args.methods, extractors=tuple(args.extractors),
        ks=args.k, trials=args.trials, eval_seed=args.eval_seed, max_steps=args.max_steps, gate_trials=args.gate_trials,
        train_seeds=tuple(args.seeds), reuse=not args.rebuild, fresh=args.fresh, backend=args.backend,
        workers=args.workers, address=args.address, job_timeout=args.job_timeout, out=args.out, name=None, plots=not args.no_plots,
        progress=not args.no_progress, command=command_line(args),
        perception=args.perception, visual=args.visual, train_on=args.train_on,
        gate_fit=GateFitConfig(chunks=args.gate_chunks, credit=args.gate_credit, loto_base=not args.no_gate_loto_base,
                               continuation=args.gate_continuation, stretch=args.gate_stretch))


def _cmd_eval(args: argparse.Namespace) -> int:
    """VLA-Pro table 1 on unseen tasks on the rollout engine (vlapro_envs.experiments.evaluation)."""
    from vlapro_envs.experiments.evaluation import format_markdown, run_eval

    config = eval_config(args)
    result = run_eval(args.root, config)
    print(format_markdown(result))
    print(f"written to {config.out or Path(args.root) / 'eval'}: {', '.join(result['written'])}")
    return 0


def _cmd_frames(args: argparse.Namespace) -> int:
    """The labelled frame dataset for perception (vlapro_envs.experiments.frames)."""
    from vlapro_envs.experiments.frames import FramesConfig, generate_frames

    kw: dict[str, Any] = dict(tasks=tuple(args.tasks or ()), bimanual=not args.no_bimanual, episodes=args.episodes,
                              steps=args.steps, every=args.every, size=args.size, depth=not args.no_depth,
                              seed=args.seed, episodes_per_shard=args.episodes_per_shard, segmentation=args.segmentation)
    if args.visuals:
        kw["visuals"] = tuple(args.visuals)
    if args.camera:
        kw["camera"] = args.camera
    if args.crop:
        try:
            kw["crop"] = tuple(int(c) for c in args.crop)
        except ValueError:
            raise ConfigError("--crop", ",".join(args.crop), "must be four integers TOP,LEFT,HEIGHT,WIDTH") from None
    out = generate_frames(FramesConfig(**kw), args.out, overwrite=args.overwrite, progress=not args.no_progress)
    index = json.loads((out / "index.json").read_text())
    frames = {r: sum(s["frames"] for s in index["shards"] if s["role"] == r) for r in ("train", "test")}
    print(f"{len(index['tasks'])} tasks, {frames['train']} train frames, {frames['test']} held-out test frames "
          f"(unseen tasks) in {len(index['shards'])} shards under {out}")
    return 0


def _cmd_perception(args: argparse.Namespace) -> int:
    """Train the perception backbone on a frame dataset; report held-out errors against the training mean."""
    import time

    import torch

    from vlapro_envs.policies.frame_shards import load_frames
    from vlapro_envs.policies.perception import (PerceptionConfig, evaluate_perception, inference_ms, save_perception,
                                                 train_perception)
    from vlapro_envs.storage import atomic_write_text, dumps_json

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = PerceptionConfig(inputs=args.inputs, readout=args.readout, targets=tuple(args.targets), steps=args.steps,
                           batch=args.batch, lr=args.lr, shift=args.shift, heatmap=args.heatmap, width=args.width,
                           seed=args.seed)
    train = load_frames(args.data, role="train")
    test = load_frames(args.data, role="test")
    t0 = time.perf_counter()
    log = (lambda step, loss: print(f"  step {step:5d}  loss {loss:.4f}", file=sys.stderr)) if not args.no_progress else None
    model = train_perception(train, cfg, callback=log, checkpoint=lambda m, step: save_perception(m, args.out),
                             checkpoint_every=args.checkpoint_every)
    size = int(train["rgb"].shape[1])
    result = {"command": command_line(args), "data": str(args.data), "config": model.config.to_dict(),
              "frames_config": (train.get("index") or {}).get("config"),
              "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": model.info["cpu_s"],
              "train": {"frames": int(len(train["rgb"])), "tasks": sorted(set(train["task_names"][i] for i in set(train["task"].tolist())))},
              "test": evaluate_perception(model, test), "inference_ms_one_core": round(inference_ms(model, size), 2)}
    result["test"]["tasks"] = sorted(set(test["task_names"][i] for i in set(test["task"].tolist())))
    model.info.update(data=str(args.data), test=result["test"], inference_ms_one_core=result["inference_ms_one_core"])
    save_perception(model, args.out)
    atomic_write_text(Path(args.out).with_name(Path(args.out).name + "_eval.json"), dumps_json(result))
    print(f"trained on {result['train']['frames']} frames in {result['wall_s']} s (cpu {result['cpu_s']} s); "
          f"held-out unseen tasks {result['test']['tasks']} ({result['test']['frames']} frames); "
          f"{result['inference_ms_one_core']} ms a frame on one core")
    print("| target | median error (cm) | training-mean baseline (cm) |\n|---|---|---|")
    for t, row in result["test"]["targets"].items():
        print(f"| {t} | {row['median']:.2f} | {row['baseline']:.2f} |")
    print(f"saved to {args.out}")
    return 0


def _cmd_perception_demos(args: argparse.Namespace) -> int:
    """Replay recorded demos with perceived observations (vlapro_envs.experiments.demo_perceive)."""
    from vlapro_envs.experiments.demo_perceive import perceive_demos

    visuals = [None if v == "clean" else v for v in args.visuals]
    rows = perceive_demos(list(args.tasks), args.source, args.to, perception=args.perception, visual=visuals,
                          privileged=args.privileged, overwrite=args.overwrite, progress=not args.no_progress,
                          frames=args.frames)
    for r in rows:
        err = ", ".join(f"{k} median {v:.2f} cm" for k, v in r.median_error_cm.items()) or "kept (already perceived)"
        print(f"{r.task}: {r.episodes} episodes, {r.env_steps} steps -> {r.path} ({err}; {r.wall_s:.1f} s)")
    return 0


def _cmd_perception_finetune(args: argparse.Namespace) -> int:
    """Fine-tune a backbone through the policy's loss on a build's demos (vlapro_envs.experiments.perception_finetune)."""
    from vlapro_envs.experiments.perception_finetune import FinetuneConfig, finetune_perception, format_finetune

    cfg = FinetuneConfig(steps=args.steps, batch=args.batch, lr=args.lr, policy_lr=args.policy_lr, warmup_frac=args.warmup_frac,
                         policy_weight=args.policy_weight, aux_weight=args.aux_weight, heatmap=args.heatmap,
                         policy_warmup=args.policy_warmup, replay_weight=args.replay_weight,
                         replay_batch=args.replay_batch, shift=args.shift, seed=args.seed, threads=args.threads)
    r = finetune_perception(args.root, args.out, frames=args.frames, test_frames=args.test_frames,
                            replay_frames=args.replay_frames, config=cfg,
                            perception=args.perception, policy=args.policy, track=args.track, quick=args.quick,
                            instruction_embedder=args.embedder, overwrite=args.overwrite, progress=not args.no_progress,
                            command=command_line(args))
    print(format_finetune(r))
    return 0


def _cmd_perception_ship(args: argparse.Namespace) -> int:
    """Copy a trained backbone into the package (or anywhere) with its model card."""
    from vlapro_envs.experiments.perception_card import ship_perception

    out = ship_perception(args.model, args.to)
    print(f"shipped {args.model} to {out} (perception.json, perception.safetensors, CARD.md)")
    return 0


def _cmd_memory_add(args: argparse.Namespace) -> int:
    """Add a new task's memory to a trained bank; with --eval, base and VLA-Pro before and after (experiments.expand)."""
    from vlapro_envs.experiments.expand import add_and_evaluate, format_expansion

    res = add_and_evaluate(args.root, args.task, out=args.out, episodes=args.episodes, seed=args.seed, demos=args.demos,
                           evaluate=args.eval, tasks=args.eval_tasks, trials=args.trials, eval_seed=args.eval_seed,
                           embedder=args.embedder, workers=args.workers, results=args.results,
                           command=command_line(args), progress=not args.no_progress)
    e = res["expansion"]
    print(f"added the memory of {e['task']} ({e['episodes']} demos, final loss {e['final_loss']:.4f}) to {res['out']} "
          f"in {e['wall_s']['total']:.1f} s; the bank holds {len(e['bank_tasks'])} memories")
    if args.eval:
        print(format_expansion(res["eval"]))
        print(f"written to {', '.join(res['written'])}")
    return 0


def _cmd_merge(args: argparse.Namespace) -> int:
    """Table 1 run in parts (``vlapro eval --tasks``), merged into one (experiments.merge)."""
    from vlapro_envs.experiments.evaluation import format_markdown
    from vlapro_envs.experiments.merge import merge_tables

    res = merge_tables(args.parts, out=args.out, name=args.name, plots=not args.no_plots,
                       command=command_line(args))
    print(format_markdown(res))
    print(f"written to {args.out}: {', '.join(res['written'])}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """The ``vlapro`` entry point: the exit status of the command (2: a refused flag or value).

    A closed standard output (``vlapro tasks --json | head -1``) ends the command quietly with
    status 141 (128 + SIGPIPE, what the shell reports for ``yes | head``): Python's recipe, the
    rest of the output sent to ``os.devnull`` so nothing fails again at exit.
    """
    try:
        code = _main(argv)
        sys.stdout.flush()  # a closed pipe raises here, inside the handler, rather than at exit
        return code
    except BrokenPipeError:
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):  # stdout is not a file (replaced by a caller): nothing to redirect
            pass
        return 141


def _main(argv: Sequence[str] | None) -> int:
    parser = SuggestingParser(prog="vlapro", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("tasks", help="list the task catalog")
    p.add_argument("--family", type=family, help="a family, e.g. pick-place (or pick_place); `vlapro families` lists them")
    p.add_argument("--split", choices=["seen", "unseen", "pretrain"])
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=_cmd_tasks)
    p = sub.add_parser("families", help="family -> split -> tasks")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=_cmd_families)
    p = sub.add_parser("design", help="Markdown table of families, D_i, sources and transfer ceilings")
    p.add_argument("--ceiling", default=None, metavar="FILE",
                   help="fill the transfer-ceiling column from this results file of benchmarks/transfer_ceiling.py "
                        "(run `python benchmarks/transfer_ceiling.py` to write one; default: the column reads n/a)")
    p.set_defaults(fn=_cmd_design)
    p = sub.add_parser("rollout", help="run one episode and print its stage trace")
    p.add_argument("--task", required=True, type=task_name, help="a task (`vlapro tasks` lists them)")
    p.add_argument("--expert", action="store_true", help="act with the task's scripted expert (else random)")
    p.add_argument("--policy-of", type=task_name,
                   help="use this task's expert instead (e.g. a source task on an unseen task)")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--max-steps", type=pos_int, default=500)
    p.add_argument("--continue-after-success", action="store_true")
    p.set_defaults(fn=_cmd_rollout)
    p = sub.add_parser("demos", help="record scripted-expert demonstrations as Minari datasets (resumable)")
    p.add_argument("--split", default="seen", choices=["seen", "unseen", "pretrain"])
    p.add_argument("--episodes", type=pos_int, default=50, help="successful episodes per task (default 50)")
    p.add_argument("--tasks", type=task_names, help="comma-separated task names (default: every task of --split; "
                   "`vlapro tasks` lists them)")
    p.add_argument("--root", help="datasets folder (default: $MINARI_DATASETS_PATH, else ~/.minari/datasets)")
    p.add_argument("--pixels", action="store_true", help="also record frames (obs_mode=state+pixels; 224x224 unless --frame-size)")
    p.add_argument("--frame-size", type=pos_int, default=None, help="frames' side in pixels with --pixels (default 224)")
    p.add_argument("--camera", default=None, help="frames' camera with --pixels (default corner2; any of "
                   "vlapro_envs.rendering.CAMERAS)")
    p.add_argument("--jpeg", action="store_true", help="store frames JPEG-encoded (lossy, smaller)")
    p.add_argument("--overwrite", action="store_true", help="replace existing datasets")
    p.add_argument("--keep-failures", action="store_true", help="also keep failed episodes (success=False)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="first seed (default 0)")
    p.add_argument("--format", default="minari", choices=["minari", "lerobot"],
                   help="minari (default), or lerobot: also write them as one LeRobotDataset at --out (needs LeRobot)")
    p.add_argument("--out", help="with --format lerobot: the LeRobotDataset folder")
    p.add_argument("--repo-id", default="vlapro/demos", help="with --format lerobot: the dataset's repo id (default vlapro/demos)")
    p.add_argument("--video", action="store_true", help="with --format lerobot: store frames as MP4 videos (default: images)")
    p.add_argument("--state", choices=["none", "agent_pos", "full"], default=None,
                   help="with --format lerobot: the state features: none, agent_pos (hand + gripper; default with --pixels) "
                        "or full (agent_pos + the 39-dim state; default without --pixels, refused with it)")
    p.add_argument("--phase-prior", default=None, metavar="MODEL",
                   help="with --format lerobot: a BehaviorVLA checkpoint folder whose phase prior (z_phase, prior mean "
                        "and scale, as PhasePriorWrapper gives them) is appended to observation.state")
    p.set_defaults(fn=_cmd_demos)
    p = sub.add_parser("train", help="VLA-Pro Algorithm 1: backbone, base LoRA, task LoRAs and the memory bank")
    p.add_argument("--root", required=True, help="output folder (datasets, runs, summary.json)")
    p.add_argument("--quick", action="store_true", help="8 seen + 3 pretrain tasks, 15 demos each, short training (~5 min)")
    p.add_argument("--seeds", type=int_list, default=(0,), help="comma-separated training seeds (default 0)")
    p.add_argument("--eval", action="store_true", help="then measure base vs. base + memory on 4 seen and 4 unseen tasks")
    p.add_argument("--eval-episodes", type=pos_int, default=10, help="episodes per task and condition (default 10)")
    p.add_argument("--eval-seed", type=nonneg_int, default=1000, help="first evaluation seed (default 1000)")
    p.add_argument("--workers", type=pos_int, help="processes for the demos and the task LoRAs (default: all cores)")
    p.set_defaults(fn=_cmd_train)
    p = sub.add_parser("behavior", help="BehaviorVLA: stage 1 (VBE), prototype bank, stage 2 for table 3's configurations")
    p.add_argument("--root", required=True, help="output folder (demos/, seed_<s>/<config>/ checkpoints)")
    p.add_argument("--tasks", type=name_list,
                   help="comma-separated training tasks, or a bank: relational (default; the pick-place/push family's "
                        "8 seen tasks) or wide (21 tasks)")
    p.add_argument("--demos", type=pos_int, default=30, help="demonstrations per task (default 30)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="training seed (default 0)")
    p.add_argument("--configs", type=name_list, default=("behaviorvla",), help="comma-separated: flow, flow+vbe, flow+pbd, behaviorvla")
    p.add_argument("--stage1-steps", type=pos_int, default=600)
    p.add_argument("--stage2-steps", type=pos_int, default=2000)
    p.add_argument("--lr", type=pos_float, default=1e-3, help="learning rate of both stages (CPU recipe; paper 1e-4/5e-5)")
    p.add_argument("--eval-episodes", type=nonneg_int, default=0, help="then this many episodes per training task (default 0)")
    p.add_argument("--eval-seed", type=nonneg_int, default=1000)
    add_backend(p)
    p.set_defaults(fn=_cmd_behavior)
    p = sub.add_parser("eval", help="VLA-Pro table 1 on unseen tasks: base, VLA-Pro (oracle/learned, k), references")
    p.add_argument("--root", required=True, help="pipeline folder (runs are built there if missing, reused if complete)")
    p.add_argument("--quick", action="store_true",
                   help="the track's quick pipeline preset (15 demos per seen task, short training), 10 trials, k=2")
    p.add_argument("--track", default="paper",
                   help="paper (VLA-Pro's protocol: curated memories, table-4 pairs; default) or open (every catalog "
                        "family); the two are reported side by side, never pooled")
    p.add_argument("--seeds", type=int_list, default=(0,), help="comma-separated training seeds (default 0)")
    p.add_argument("--tasks", type=name_list,
                   help="comma-separated unseen tasks (default: the track's; open: the 4 biased ones with --quick, else 9)")
    p.add_argument("--methods", type=name_list,
                   help="comma-separated row kinds: base, vlapro, gated (k=2, gate fitted leave one task out on seen "
                        "tasks), dropout (k=2 oracle on a build with instruction dropout), source_lora, reconditioned, "
                        "temperature (k=2 at eq. 6 temperature 0.05, ablation), source_expert (default: all; with --quick all but "
                        "gated, dropout and temperature)")
    p.add_argument("--extractors", type=name_list, default=("oracle", "learned"),
                   help="procedural-state extractors of the vlapro rows: oracle, learned, learned_tokens, zero_shot, "
                   "zero_shot_proprio (default oracle,learned)")
    p.add_argument("--perception", default=None,
                   help="read the object and goal from RGB-D frames: 'default' (the shipped backbone) or a backbone "
                   "folder (default: the simulator's state, privileged)")
    p.add_argument("--visual", default=None, help="the envs' visual randomisation: randomized, low, medium, high "
                   "(default: clean scenes; it changes the frames, never the state)")
    p.add_argument("--train-on", default="state", choices=["state", "perceived"],
                   help="with --perception: 'state' (runs trained on the simulator's state, default) or 'perceived' "
                   "(the pixel rows: runs under ROOT/perceived trained on the demos the backbone perceived, nothing "
                   "privileged at training or inference)")
    p.add_argument("--k", type=int_list, help="memories fused per chunk, e.g. 1,2,3 (default 1,2,3; 2 with --quick)")
    p.add_argument("--trials", type=pos_int, help="episodes per task, method and training seed (default 30; 10 with --quick)")
    p.add_argument("--eval-seed", type=nonneg_int, default=1000, help="first evaluation seed (default 1000)")
    p.add_argument("--gate-trials", type=pos_int, default=10,
                   help="episodes per seen task of the gated rows' gate-fitting rollouts (default 10)")
    p.add_argument("--gate-credit", default="chunk", choices=["chunk", "return", "switch"],
                   help="the gated rows' credit per chunk: chunk (its own effect on success, default), return (the same "
                        "continuations by shaped return), switch (memories on from the chunk on)")
    p.add_argument("--gate-chunks", type=pos_int, default=4, help="chunk boundaries credited per gate-fitting episode "
                   "(default 4; two continuations each)")
    p.add_argument("--gate-continuation", type=pos_int, default=None,
                   help="at most this many steps per credit continuation (default: to the episode's end)")
    p.add_argument("--gate-stretch", type=pos_int_or_end, default=1, metavar="M|end", help="chunks of memories in "
                   "the credit's memory continuation before the base (default 1: the chunk alone; end: to the episode's end)")
    p.add_argument("--no-gate-loto-base", action="store_true",
                   help="fit the gate on the run's own base and fitted extractors (trained on each seen task) instead of "
                        "leave-one-task-out ones")
    p.add_argument("--max-steps", type=pos_int, default=500)
    add_backend(p)
    p.add_argument("--out", help="folder for vlapro_<track>[_quick]_table1.{json,md} and the PNGs (default ROOT/eval)")
    p.add_argument("--rebuild", action="store_true", help="retrain runs even if complete")
    p.add_argument("--fresh", action="store_true",
                   help="ignore the checkpoints in ROOT/eval/checkpoint and re-run every job (default: an interrupted run "
                        "resumes, loading each finished job whose fingerprint of the job and model files matches)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=_cmd_eval, argv=None if argv is None else list(argv))
    p = sub.add_parser("frames", help="labelled frames for perception: every task, clean and randomised, "
                       "the arm decorrelated from the objects (unseen tasks held out)")
    p.add_argument("--out", required=True, help="dataset folder (index.json + shards/; rerun to resume)")
    p.add_argument("--tasks", type=name_list, help="comma-separated tasks (default: every catalog and bimanual task)")
    p.add_argument("--no-bimanual", action="store_true", help="without --tasks, leave the bimanual family out")
    p.add_argument("--episodes", type=pos_int, default=36, help="episodes per task (default 36)")
    p.add_argument("--steps", type=pos_int, default=150, help="env steps per episode (default 150)")
    p.add_argument("--every", type=pos_int, default=10, help="a frame every this many steps (default 10)")
    p.add_argument("--size", type=pos_int, default=64, help="rendered frame side in pixels (default 64)")
    p.add_argument("--crop", type=name_list, default=None,
                   help="TOP,LEFT,HEIGHT,WIDTH of the rendered frame to store (default: all of it)")
    p.add_argument("--camera", default=None, help="camera (default corner2)")
    p.add_argument("--visuals", type=name_list, help="visual conditions (default: all of experiments.frames.VISUALS)")
    p.add_argument("--no-depth", action="store_true", help="do not store depth")
    p.add_argument("--segmentation", action="store_true", help="also store a semantic mask per frame (frame_shards.SEGMENTATION_CLASSES)")
    p.add_argument("--episodes-per-shard", type=pos_int, default=12)
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace a dataset of another config")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=_cmd_frames)
    p = sub.add_parser("perception", help="the perception backbone (train, ship) and demos it perceived")
    psub = p.add_subparsers(dest="perception_command", required=True)
    p = psub.add_parser("train", help="train the backbone on a `vlapro frames` dataset; held-out error vs the mean")
    p.add_argument("--data", required=True, help="a `vlapro frames` folder")
    p.add_argument("--out", required=True, help="checkpoint folder (perception.json + perception.safetensors)")
    p.add_argument("--inputs", default="rgbd", choices=["rgb", "depth", "rgbd"])
    p.add_argument("--readout", default="camera", choices=["camera", "mlp"],
                   help="camera: keypoints back-projected through the frames' camera (default); mlp: regress all")
    p.add_argument("--heatmap", type=float, default=1.0, help="weight of the keypoint heatmap loss (default 1; 0: off)")
    p.add_argument("--checkpoint-every", type=pos_int, default=1000, help="save the model every this many steps")
    p.add_argument("--targets", type=name_list, default=("obj", "goal", "hand", "grip"))
    p.add_argument("--steps", type=pos_int, default=3000)
    p.add_argument("--batch", type=pos_int, default=64)
    p.add_argument("--lr", type=pos_float, default=1e-3)
    p.add_argument("--shift", type=nonneg_int, default=4, help="DrQ random-shift padding in pixels (default 4)")
    p.add_argument("--width", type=pos_int, default=32)
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--threads", type=nonneg_int, default=0, help="torch threads (default: torch's)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=_cmd_perception)
    p = psub.add_parser("ship", help="copy a trained backbone with its model card (e.g. into vlapro_envs/data/perception)")
    p.add_argument("--model", required=True, help="a `vlapro perception train` folder (its MODEL_eval.json beside it)")
    p.add_argument("--to", required=True, help="destination folder (vlapro_envs/data/perception: the package default)")
    p.set_defaults(fn=_cmd_perception_ship)
    p = psub.add_parser("finetune", help="fine-tune a backbone through the policy's loss on a build's demos (their "
                        "frames replayed, the BC loss back-propagated into it, its perception loss kept); save and measure it")
    p.add_argument("--root", required=True, help="the build's root: its demos are ROOT/datasets[-quick] (recorded where missing)")
    p.add_argument("--out", required=True, help="folder of the fine-tuned backbone (perception.json + .safetensors + eval.json)")
    p.add_argument("--frames", help="the demos' frame dataset (default OUT-frames; written where missing, kept on a rerun)")
    p.add_argument("--test-frames", help="a `vlapro frames` dataset whose held-out frames measure both backbones "
                   "(artifacts/perception/frames128: the shipped card's)")
    p.add_argument("--perception", default="default", help="the backbone to start from: 'default' (shipped) or a folder")
    p.add_argument("--policy", help="a policy folder to start the joint policy from (default: a fresh BasePolicy)")
    p.add_argument("--track", default="paper", help="the build's track (default paper)")
    p.add_argument("--quick", action="store_true", help="the quick preset's build (its demos: ROOT/datasets-quick)")
    p.add_argument("--embedder", default="minilm", help="the policy's instruction embedder (default minilm)")
    p.add_argument("--steps", type=pos_int, default=1500)
    p.add_argument("--batch", type=pos_int, default=32)
    p.add_argument("--lr", type=pos_float, default=1e-4, help="the backbone's peak learning rate (default 1e-4)")
    p.add_argument("--warmup-frac", type=float, default=0.1, help="fraction of steps of linear lr warm-up (default 0.1)")
    p.add_argument("--policy-lr", type=pos_float, default=3e-4)
    p.add_argument("--policy-weight", type=float, default=1.0, help="weight of the BC loss (default 1; 0: perception only)")
    p.add_argument("--aux-weight", type=float, default=0.1, help="weight of the backbone's perception loss (default 0.1)")
    p.add_argument("--heatmap", type=float, default=1.0, help="the heatmap term inside the perception loss (default 1)")
    p.add_argument("--policy-warmup", type=nonneg_int, default=0, help="first steps training the policy alone (default 0)")
    p.add_argument("--replay-frames", help="a `vlapro frames` dataset whose training frames are rehearsed at every "
                   "step (the parent's own: artifacts/perception/frames128 for the shipped backbone); needs --replay-weight")
    p.add_argument("--replay-weight", type=float, default=0.0,
                   help="weight of the perception loss on the rehearsal frames (default 0: no rehearsal)")
    p.add_argument("--replay-batch", type=pos_int, default=32, help="rehearsal frames per step (default 32)")
    p.add_argument("--shift", type=nonneg_int, default=4, help="DrQ random-shift padding in pixels (default 4)")
    p.add_argument("--seed", type=nonneg_int, default=0)
    p.add_argument("--threads", type=pos_int, default=2, help="torch threads (default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace a backbone fine-tuned with other settings")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=_cmd_perception_finetune, argv=None if argv is None else list(argv))
    p = psub.add_parser("demos", help="recorded demos replayed with the object and goal read from frames by a backbone "
                        "(what the pixel rows train on)")
    p.add_argument("--from", dest="source", required=True, help="the recorded demos' root (`vlapro demos --root`)")
    p.add_argument("--to", required=True, help="root of the perceived demos (rerun to resume)")
    p.add_argument("--tasks", type=name_list, required=True, help="comma-separated tasks whose demos exist under --from")
    p.add_argument("--perception", default="default", help="'default' (the shipped backbone) or a backbone folder")
    p.add_argument("--visuals", type=name_list, default=("clean", "randomized"),
                   help="visual conditions cycled over episodes: clean or a level (default clean,randomized)")
    p.add_argument("--privileged", default="zero", choices=["zero", "keep"],
                   help="the object's quaternion and the second object: zeroed (default) or the simulator's")
    p.add_argument("--overwrite", action="store_true", help="replace demos perceived with other settings")
    p.add_argument("--frames", help="the demos' frames (`vlapro perception finetune --frames`): the sensor plays them back "
                   "instead of rendering (same observations, the physics still replayed and checked)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=_cmd_perception_demos)
    p = sub.add_parser("memory", help="the procedural memory bank of a trained run (add a new task's memory)")
    msub = p.add_subparsers(dest="memory_command", required=True)
    p = msub.add_parser("add", help="add a new task's memory (its LoRA from the base adapter on its demos, D_i indexed); "
                        "with --eval, base and VLA-Pro (oracle, k=1) before and after")
    p.add_argument("--root", required=True, help="a trained run folder (seed_<s> of `vlapro train` / `vlapro eval`)")
    p.add_argument("--task", required=True, type=task_name, help="a catalog task the bank does not hold")
    p.add_argument("--out", help="write a copy of the run with the new memory here (default: expand the run in place)")
    p.add_argument("--episodes", type=pos_int, help="expert demos to record (default: the run's demos per seen task, else 50)")
    p.add_argument("--seed", type=nonneg_int, help="training seed of the new LoRA (default: the run's)")
    p.add_argument("--demos", help="datasets folder holding the task's demos, or to record them into (default: RUN/demos)")
    p.add_argument("--embedder", default="minilm", help="the run's instruction embedder (default minilm)")
    p.add_argument("--eval", action="store_true", help="evaluate base and VLA-Pro (oracle, k=1) before and after")
    p.add_argument("--eval-tasks", type=task_names, help="comma-separated tasks to evaluate (default: --task)")
    p.add_argument("--trials", type=pos_int, default=10, help="episodes per task, method and phase (default 10)")
    p.add_argument("--eval-seed", type=nonneg_int, default=1000, help="first evaluation seed (default 1000)")
    p.add_argument("--workers", type=pos_int, help="local worker processes (default: all cores)")
    p.add_argument("--results", help="folder for expand_<task>.{json,md} (default: an expansion/ folder beside the run written)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(fn=_cmd_memory_add, argv=None if argv is None else list(argv))
    p = sub.add_parser("merge", help="merge table 1 run in parts (`vlapro eval --tasks`) into the one table")
    p.add_argument("parts", nargs="+", help="the parts' table-1 JSONs (the same command but for --tasks and --out)")
    p.add_argument("--out", required=True, help="folder for the merged table (JSON, Markdown, PNGs)")
    p.add_argument("--name", help="file stem (default: the first part's)")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(fn=_cmd_merge, argv=None if argv is None else list(argv))
    args = parser.parse_args(argv)
    import warnings

    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")  # Meta-World's experts
    try:
        return args.fn(args)
    except (VLAProError, KeyError, ValueError) as exc:
        hint = " (`vlapro tasks` lists every task)" if isinstance(exc, UnknownTaskError) else ""
        print(f"vlapro: error: {exc.args[0] if exc.args else exc}{hint}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
