"""VLA-Pro's Algorithm 1 end to end on the suite: demos -> backbone -> base LoRA -> task LoRAs -> bank.

The top floor (it imports ``vlapro_envs.memory``, ``vlapro_envs.policies`` and the suite, lazily). :func:`build` does:

1. record scripted-expert demonstrations (:func:`vlapro_envs.experiments.demos.record_split`) of the
   pretrain and seen tasks, if missing (paper: 50 per seen task);
2. :func:`vlapro_envs.policies.train.pretrain_backbone` on the pretrain split (the "pretrained VLA");
3. :func:`vlapro_envs.policies.train.train_base_lora` on all seen tasks (Algorithm 1, lines 1-2: the
   baseline), then :func:`vlapro_envs.policies.train.train_task_lora` per seen task (lines 3-5);
4. a :class:`vlapro_envs.memory.ProceduralMemoryBank` of ``(D_i, dtheta_i)`` per seen task (line 6), with
   the MiniLM embedder, saved under the run folder.

The run-time policy is the baseline (backbone with ``dtheta_base`` merged, saved as
``policy/``); the bank's adapters are the task LoRAs as residuals on it
(:func:`vlapro_envs.policies.train.residual_memory`), so ``vlapro_envs.memory.attach(policy, bank)`` fuses exactly eq. 6
on the backbone and an empty activation is the baseline. The task LoRAs themselves (on the
backbone, the paper's ``dtheta_i``) are saved in peft's format under ``task_loras/<task>/``.

Training follows the paper (Algorithm 1, sec. 3.1, appendix C, scaled; docs/vlapro.md): the
base LoRA on all seen tasks, each task LoRA fine-tuned from it on the task's own demonstrations
with their instructions, no instruction dropout. The former recipe (instruction dropout 0.3 on
the base, 0.5 on the memories, so a memory reproduces its task whatever the instruction says)
is kept as an ablation: ``PipelineConfig(instruction_dropout=DROPOUT_ABLATION)``.
:meth:`PipelineConfig.for_track` builds a track's seen set and curated memories.

A caution when reading the biased unseen tasks' figures with a *state* policy: the relational
variants keep the stock target range and put the visible marker at target minus the offset, so
the marker's own range differs by variant (``behind``: y in 0.68-0.78 against 0.80-0.90 for
the on-marker tasks; ``left``/``right``: x shifted by 0.12). ``obs[36:39]`` alone can then tell
a state policy which variant it faces, whatever the instruction says; compare against a run
with a misleading instruction before crediting language or memory.

Quick mode (``quick=True``, ~5 min on 2 cores): 8 seen tasks (the pick-place / push family and
their marker-relative variants: the sources of the 4 biased unseen tasks and the dominant
procedures they compete with), 3 pretrain tasks, 15 demonstrations each, shorter training.
Full mode: every seen and pretrain task, 50 demonstrations each, the default step counts.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from vlapro_envs.errors import VLAProError
from vlapro_envs.tracks import task_set

__all__ = [
    "PipelineConfig",
    "PipelineError",
    "BuildResult",
    "build",
    "load_run",
    "evaluate",
    "QUICK_SEEN",
    "QUICK_PRETRAIN",
    "EVAL_SEEN",
    "EVAL_UNSEEN",
    "DROPOUT_ABLATION",
    "datasets_dir",
    "train_task_memory",
    "record_build_demos",
    "task_windows",
    "task_instructions",
]

QUICK_SEEN = task_set("relational-seen")
"""The quick preset's seen tasks: ``data/tracks.json``'s ``relational-seen`` set."""
QUICK_PRETRAIN = task_set("quick-pretrain")
"""The quick preset's pretrain tasks: the ``quick-pretrain`` set."""
EVAL_SEEN = task_set("pipeline-check-seen")
""":func:`evaluate`'s seen tasks: the ``pipeline-check-seen`` set (not BehaviorVLA's table-3 set, ``behaviorvla-eval-seen``)."""
EVAL_UNSEEN = task_set("relational-unseen")
""":func:`evaluate`'s unseen tasks: the ``relational-unseen`` set."""
DROPOUT_ABLATION = (0.3, 0.5)
"""``PipelineConfig.instruction_dropout`` of the ablation row: this build's former (base LoRA, task LoRA) recipe."""


class PipelineError(VLAProError, ValueError):
    """A pipeline argument that cannot be used (the message names it and what is allowed)."""


def _policy_config() -> Any:
    from vlapro_envs.policies.base import PolicyConfig

    return PolicyConfig()


def _pretrain_config() -> Any:
    from vlapro_envs.policies.train import TrainConfig

    return TrainConfig(steps=4000, lr=1e-3, instruction_dropout=0.1)


def _base_config() -> Any:
    from vlapro_envs.policies.train import LoRATrainConfig, TrainConfig

    # The paper fine-tunes with the instructions as given: no instruction dropout (ablation: PipelineConfig.instruction_dropout).
    return LoRATrainConfig(r=8, alpha=8.0, train=TrainConfig(steps=6000, lr=3e-3, instruction_dropout=0.0))


def _task_config() -> Any:
    from vlapro_envs.policies.train import LoRATrainConfig, TrainConfig

    # Algorithm 1 line 5: from dtheta_base (same rank), on the task's own demos with their instructions.
    return LoRATrainConfig(r=8, alpha=8.0, train=TrainConfig(steps=1500, lr=1e-3, instruction_dropout=0.0))


@dataclass(frozen=True)
class PipelineConfig:
    """What :func:`build` records and trains.

    Args:
        seen_tasks: seen tasks for the base LoRA and the memories (``None``: every seen task).
        pretrain_tasks: tasks for the backbone (``None``: every pretrain task).
        episodes_seen / episodes_pretrain: demonstrations per task (paper: 50).
        demo_seed: first seed of the recorded demonstrations.
        policy: :class:`vlapro_envs.policies.PolicyConfig`.
        pretrain: :class:`vlapro_envs.policies.train.TrainConfig` of the backbone.
        base_lora / task_lora: :class:`vlapro_envs.policies.train.LoRATrainConfig` of Algorithm 1's two LoRA stages.
        memory_tasks: seen tasks that get a memory (``None``: all of ``seen_tasks``; the paper
            keeps 8 of 18 on RLBench).
        instruction_dropout: ablation only: ``(base LoRA, task LoRA)`` probabilities of replacing a
            window's instruction with the null embedding, overriding ``base_lora``/``task_lora``'s
            (``None``: theirs, 0.0 by default: the paper trains with the instructions as given).
            :data:`DROPOUT_ABLATION` is this build's former recipe, ``(0.3, 0.5)``.
    """

    seen_tasks: tuple[str, ...] | None = None
    pretrain_tasks: tuple[str, ...] | None = None
    episodes_seen: int = 50
    episodes_pretrain: int = 50
    demo_seed: int = 0
    policy: Any = field(default_factory=_policy_config)
    pretrain: Any = field(default_factory=_pretrain_config)
    base_lora: Any = field(default_factory=_base_config)
    task_lora: Any = field(default_factory=_task_config)
    memory_tasks: tuple[str, ...] | None = None
    instruction_dropout: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.instruction_dropout is None:
            return
        d = self.instruction_dropout
        if (isinstance(d, (str, bytes)) or not hasattr(d, "__len__") or len(d) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 <= x <= 1 for x in d)):
            raise PipelineError(f"instruction_dropout must be None or two numbers in [0, 1] (base LoRA, task LoRA), got {d!r}")
        object.__setattr__(self, "instruction_dropout", (float(d[0]), float(d[1])))
        for name, p in (("base_lora", d[0]), ("task_lora", d[1])):
            lora = getattr(self, name)
            object.__setattr__(self, name, dataclasses.replace(lora, train=dataclasses.replace(lora.train, instruction_dropout=float(p))))

    @classmethod
    def for_track(cls, track: str, *, quick: bool = False, **overrides: Any) -> "PipelineConfig":
        """A track's seen tasks and curated memories (:mod:`vlapro_envs.tracks`, e.g. ``"paper"``).

        ``quick``: the quick preset's demo counts and step counts. ``overrides``: any other field.
        """
        from ..tracks import get_track

        t = get_track(track)
        base = cls.quick() if quick else cls()
        fields = {"seen_tasks": t.seen, "memory_tasks": t.memories, **overrides}
        return dataclasses.replace(base, **fields)

    @classmethod
    def quick(cls) -> "PipelineConfig":
        """The quick preset (module docstring): 8 seen, 3 pretrain tasks, 15 demos each, shorter training."""
        base, task, pre = _base_config(), _task_config(), _pretrain_config()
        return cls(
            seen_tasks=QUICK_SEEN, pretrain_tasks=QUICK_PRETRAIN, episodes_seen=15, episodes_pretrain=15,
            pretrain=dataclasses.replace(pre, steps=1200),
            base_lora=dataclasses.replace(base, train=dataclasses.replace(base.train, steps=2500)),
            task_lora=dataclasses.replace(task, train=dataclasses.replace(task.train, steps=500)),
        )

    def resolved(self) -> tuple[list[str], list[str], list[str]]:
        """(seen, pretrain, memory) task names, checked against the catalog."""
        from ..catalog import get_task, list_tasks

        def names(tasks: Any, split: str, what: str) -> list[str]:
            if tasks is None:
                return [t.name for t in list_tasks(split=split)]
            if isinstance(tasks, str):
                raise PipelineError(f"{what} must be a list of task names, got the string {tasks!r}")
            out = []
            for t in tasks:
                try:
                    spec = get_task(t)
                except KeyError:
                    raise PipelineError(f"{what}: unknown task {t!r}; see `vlapro tasks --split {split}`") from None
                if spec.split != split:
                    raise PipelineError(f"{what}: task {t!r} is in the {spec.split} split, not {split}")
                out.append(spec.name)
            if not out:
                raise PipelineError(f"{what} is empty; give at least one {split} task")
            return out

        seen = names(self.seen_tasks, "seen", "seen_tasks")
        pre = names(self.pretrain_tasks, "pretrain", "pretrain_tasks")
        mem = seen if self.memory_tasks is None else names(self.memory_tasks, "seen", "memory_tasks")
        stray = sorted(set(mem) - set(seen))
        if stray:
            raise PipelineError(f"memory_tasks {stray} are not among seen_tasks {seen}")
        for name in ("episodes_seen", "episodes_pretrain"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise PipelineError(f"{name} must be an int >= 1, got {v!r}")
        return seen, pre, mem

    def to_dict(self) -> dict[str, Any]:
        seen, pre, mem = self.resolved()
        return {"seen_tasks": seen, "pretrain_tasks": pre, "memory_tasks": mem,
                "episodes_seen": self.episodes_seen, "episodes_pretrain": self.episodes_pretrain,
                "demo_seed": self.demo_seed, "policy": self.policy.to_dict(), "pretrain": self.pretrain.to_dict(),
                "base_lora": self.base_lora.to_dict(), "task_lora": self.task_lora.to_dict(),
                "instruction_dropout": None if self.instruction_dropout is None else list(self.instruction_dropout)}


@dataclass
class BuildResult:
    """Paths and the JSON summary of one :func:`build` (``runs``: one dict of paths per training seed)."""

    root: Path
    datasets: Path
    runs: list[dict[str, Any]]
    summary: dict[str, Any]
    summary_path: Path


def _with_seed(cfg: Any, seed: int, progress: bool) -> Any:
    from vlapro_envs.policies.train import LoRATrainConfig

    if isinstance(cfg, LoRATrainConfig):
        return dataclasses.replace(cfg, train=_with_seed(cfg.train, seed, progress))
    return dataclasses.replace(cfg, seed=int(seed), progress=bool(progress))


def task_windows(tasks: Sequence[str], datasets: Path, horizon: int) -> Any:
    """The training windows (``horizon``-step action chunks) of ``tasks``' demos under ``datasets``, tasks sorted."""
    from vlapro_envs.policies.data import DemoWindows

    from .demos import dataset_path

    return DemoWindows([dataset_path(t, datasets) for t in tasks], horizon=horizon, tasks=sorted(tasks))


def task_instructions(tasks: Iterable[str]) -> dict[str, list[str]]:
    """Each task's instruction paraphrases, as the trainers take them."""
    from ..catalog import get_task

    return {t: list(get_task(t).instructions) for t in tasks}


def build(
    root: str | Path,
    *,
    train_seeds: Sequence[int] = (0,),
    quick: bool = False,
    config: PipelineConfig | None = None,
    embedder: Any = None,
    instruction_embedder: Any = None,
    progress: bool = True,
    datasets: str | Path | None = None,
    workers: int = 1,
) -> BuildResult:
    """Record demos if missing, train backbone, base LoRA and task LoRAs, build and save the bank.

    Args:
        root: output folder: ``datasets/`` (``datasets-quick/`` in quick mode; Minari datasets),
            ``seed_<s>/{backbone, base_lora, policy, task_loras/<task>, bank}`` per training seed,
            and ``summary.json``.
        train_seeds: training seeds (one full set of models each; use several for confidence intervals).
        quick: the quick preset (:meth:`PipelineConfig.quick`) unless ``config`` is given.
        config: a :class:`PipelineConfig` (overrides ``quick``'s preset).
        embedder: field-text embedder of the bank (default :class:`vlapro_envs.memory.MiniLMEmbedder`).
        instruction_embedder: text embedder of instructions for the policy (default: MiniLM, shared
            with the bank's when both are defaults).
        progress: tqdm bars.
        datasets: folder of the demonstrations (recorded there if missing; default
            ``root/datasets``, ``root/datasets-quick`` in quick mode), e.g. another build's, to
            train a variant on the same demos.
        workers: processes for the stages whose units are independent: the demos (one task each) and
            the task LoRAs (one each, a thread each; forked on Linux): the same files as ``workers=1``,
            bit for bit (tested), in about half the time on two cores.

    Returns a :class:`BuildResult`; ``summary`` (also ``summary.json``) holds every stage's
    losses and wall times.
    """
    from vlapro_envs.memory.bank import ProceduralMemoryBank
    from vlapro_envs.memory.embedders import MiniLMEmbedder
    from vlapro_envs.policies.base import InstructionEncoder, save_policy
    from vlapro_envs.policies.train import (
        merge_adapter,
        pretrain_backbone,
        residual_memory,
        train_base_lora,
    )
    from vlapro_envs.storage import atomic_write_text, dumps_json

    from ..catalog import get_task

    seeds = train_seeds
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise PipelineError(f"workers must be an int >= 1, got {workers!r}")
    if isinstance(seeds, (int, str)) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise PipelineError(f"train_seeds must be a non-empty list of ints, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise PipelineError(f"train_seeds must be distinct, got {list(seeds)}")
    if config is None:
        config = PipelineConfig.quick() if quick else PipelineConfig()
    if not isinstance(config, PipelineConfig):
        raise PipelineError(f"config must be a PipelineConfig, got {type(config).__name__}")
    seen, pre, mem = config.resolved()
    root = Path(root).expanduser()
    if root.exists() and not root.is_dir():
        raise PipelineError(f"root {str(root)!r} is a file; give a folder")
    datasets = datasets_dir(root, quick) if datasets is None else Path(datasets).expanduser()
    t_all = time.perf_counter()
    summary: dict[str, Any] = {"quick": bool(quick), "seeds": list(seeds), "config": config.to_dict(), "stages": {}}

    # (a) demonstrations ------------------------------------------------------------------------
    t0 = time.perf_counter()
    demo_rows = record_build_demos(config, datasets, progress=progress, workers=workers)
    summary["stages"]["demos"] = {"wall_s": time.perf_counter() - t0, "datasets": str(datasets), "tasks": demo_rows}
    observation = _observation(datasets, [*pre, *seen])
    if observation is not None:
        summary["observation"] = observation

    field_embedder = embedder if embedder is not None else MiniLMEmbedder()
    if instruction_embedder is None:
        instruction_embedder = field_embedder if embedder is None else MiniLMEmbedder()
    encoder = InstructionEncoder(instruction_embedder)
    h = config.policy.horizon
    t0 = time.perf_counter()
    pre_w = task_windows(pre, datasets, h)
    seen_w = task_windows(seen, datasets, h)
    task_w = {t: task_windows([t], datasets, h) for t in mem}
    instr = task_instructions([*pre, *seen])
    summary["stages"]["windows"] = {"wall_s": time.perf_counter() - t0, "pretrain": len(pre_w), "seen": len(seen_w)}

    runs = []
    for seed in seeds:
        run = root / f"seed_{seed}"
        rs: dict[str, Any] = {"seed": seed}
        # (b) training ----------------------------------------------------------------------
        backbone, r_pre = pretrain_backbone(pre_w, policy_config=config.policy, train_config=_with_seed(config.pretrain, seed, progress),
                                            encoder=encoder, instructions=instr, out_dir=run / "backbone")
        rs["pretrain"] = _brief(r_pre)
        base_model, r_base = train_base_lora(backbone, seen_w, config=_with_seed(config.base_lora, seed, progress), encoder=encoder,
                                             instructions=instr, out_dir=run / "base_lora")
        rs["base_lora"] = _brief(r_base)
        policy = merge_adapter(backbone, run / "base_lora")
        save_policy(policy, run / "policy", extra={"stage": "baseline (backbone + base LoRA merged)", "seed": seed})
        rs["task_loras"] = _train_task_memories(backbone, run, mem, task_w, datasets, config=config.task_lora, seed=seed,
                                                encoder=encoder, instructions=instr, progress=progress, workers=workers)
        # (c) the bank ----------------------------------------------------------------------
        t0 = time.perf_counter()
        bank = ProceduralMemoryBank(field_embedder)
        for t in mem:
            bank.add(t, get_task(t).procedural_states, residual_memory(run / "task_loras" / t, run / "base_lora"))
        bank.save(run / "bank")
        rs["bank"] = {"wall_s": time.perf_counter() - t0, "tasks": bank.tasks, "n_states": bank.n_states}
        runs.append({"seed": seed, "run": run, "backbone": run / "backbone", "base_lora": run / "base_lora",
                     "policy": run / "policy", "task_loras": run / "task_loras", "bank": run / "bank"})
        summary["stages"][f"seed_{seed}"] = rs
    summary["instruction_embedder"] = encoder.id
    summary["bank_embedder"] = str(getattr(field_embedder, "id", type(field_embedder).__name__))
    summary["wall_s"] = time.perf_counter() - t_all
    summary["runs"] = [{k: str(v) if isinstance(v, Path) else v for k, v in r.items()} for r in runs]
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "summary.json", dumps_json(summary))
    return BuildResult(root, datasets, runs, summary, root / "summary.json")


def record_build_demos(config: PipelineConfig, datasets: str | Path, *, progress: bool = True,
                       workers: int = 1) -> list[dict[str, Any]]:
    """Record the demonstrations ``config``'s pretrain and seen tasks need under ``datasets``, where missing
    (``config.episodes_pretrain`` / ``episodes_seen`` each, from ``config.demo_seed``, tasks on ``workers``
    processes); one row per task."""
    from .demos import record_split

    seen, pre, _ = config.resolved()
    rows = []
    for split, tasks, n in (("pretrain", pre, config.episodes_pretrain), ("seen", seen, config.episodes_seen)):
        for s in record_split(split, n, Path(datasets), seed=config.demo_seed, tasks=tasks, progress=progress,
                              workers=workers):
            rows.append({"task": s.task, "episodes": s.episodes, "env_steps": s.env_steps,
                         "recorded": not s.skipped_existing, "wall_s": s.wall_s})
    return rows


def _observation(datasets: Path, tasks: Sequence[str]) -> dict[str, Any] | None:
    """What the demos under ``datasets`` observe (:func:`.demo_perceive.demos_observation`), ``None`` for the
    simulator's state; demos of one build must all observe the same (:class:`PipelineError` otherwise)."""
    from .demo_perceive import ObservationError, demos_observation

    try:
        return demos_observation(tasks, datasets)
    except ObservationError as exc:
        raise PipelineError(f"{exc} (vlapro perception demos)") from None


def train_task_memory(backbone: Any, run: str | Path, task: str, windows: Any, *, config: Any, seed: int,
                      encoder: Any, instructions: Mapping[str, Sequence[str]], progress: bool = True) -> dict[str, Any]:
    """Algorithm 1, lines 3-5, for one memory task: its LoRA fine-tuned from ``run/base_lora`` (``dtheta_base``).

    ``backbone``: the run's backbone (a policy or its folder); ``windows``: the task's own demo
    windows; ``config``: the :class:`~vlapro_envs.policies.train.LoRATrainConfig` of the task LoRAs,
    trained under training seed ``seed``. Saves the LoRA as ``run/task_loras/<task>`` and returns the
    stage's summary (losses, wall time, path). :func:`build` trains every seen memory with it, and
    :func:`vlapro_envs.experiments.expand.expand_memory` a new task's.
    """
    from vlapro_envs.policies.train import train_task_lora

    run = Path(run)
    _, result = train_task_lora(backbone, run / "base_lora", windows, config=_with_seed(config, seed, progress),
                                encoder=encoder, instructions=instructions, out_dir=run / "task_loras" / task)
    return _brief(result)


def _train_task_memories(backbone: Any, run: Path, tasks: Sequence[str], windows: Mapping[str, Any], datasets: Path, *,
                         config: Any, seed: int, encoder: Any, instructions: Mapping[str, Sequence[str]], progress: bool,
                         workers: int) -> dict[str, Any]:
    """:func:`train_task_memory` for each of ``tasks``, in this process or on ``workers`` others (forked
    where the platform has fork: :data:`.units.FORK`; a spawned worker would spend longer importing
    torch than training one quick-preset LoRA).

    A worker loads the backbone ``run/backbone`` saved (float32 safetensors: the same weights), rebuilds
    the task's windows from ``datasets`` and embeds instructions from this process's table
    (:meth:`~vlapro_envs.policies.base.InstructionEncoder.from_table`: the same vectors, no model to
    load), and trains on one thread: the LoRAs are the serial ones bit for bit (tested).
    """
    if workers <= 1 or len(tasks) < 2:
        return {t: train_task_memory(backbone, run, t, windows[t], config=config, seed=seed, encoder=encoder,
                                     instructions=instructions, progress=progress) for t in tasks}
    from .units import FORK, map_units

    texts = sorted({i for v in instructions.values() for i in v})
    table = (encoder.id, encoder.table(texts))
    payloads = [{"run": str(run), "task": t, "datasets": str(datasets), "horizon": windows[t].horizon, "config": config,
                 "seed": seed, "encoder": table, "instructions": {k: list(v) for k, v in instructions.items()}}
                for t in tasks]
    got = map_units(_task_memory_unit, payloads, min(workers, len(tasks)), f"task LoRAs (seed {seed})", progress=progress,
                    start_method=FORK)
    return dict(zip(tasks, got))


def _task_memory_unit(p: dict[str, Any]) -> dict[str, Any]:
    """One task LoRA in a worker process (:func:`_train_task_memories`)."""
    import torch

    from vlapro_envs.policies.base import InstructionEncoder

    torch.set_num_threads(1)  # first: a forked worker must not use the parent's thread pool; and the workers share the cores
    encoder = InstructionEncoder.from_table(p["encoder"][1], p["encoder"][0])
    run = Path(p["run"])
    return train_task_memory(run / "backbone", run, p["task"], task_windows([p["task"]], Path(p["datasets"]), p["horizon"]),
                             config=p["config"], seed=p["seed"], encoder=encoder, instructions=p["instructions"],
                             progress=False)


def datasets_dir(root: str | Path, quick: bool) -> Path:
    """Where :func:`build` keeps a root's demonstrations by default (the quick preset's demo counts differ)."""
    return Path(root).expanduser() / ("datasets-quick" if quick else "datasets")


def _brief(result: Any) -> dict[str, Any]:
    log = result.log
    return {"final_loss": result.final_loss, "first_loss": float(log[0]["loss"]) if log else None,
            "wall_s": result.wall_s, "steps": result.steps, "windows": result.windows, "path": result.path,
            "losses": [round(float(e["loss"]), 6) for e in log]}


# -- evaluation ----------------------------------------------------------------------------------


def load_run(run: str | Path, *, instruction_embedder: Any = None, embedder: Any = None, **runner_kwargs: Any) -> tuple[Any, Any]:
    """``(PolicyRunner on the baseline policy, ProceduralMemoryBank)`` of one ``seed_<s>`` folder."""
    from vlapro_envs.memory.bank import ProceduralMemoryBank
    from vlapro_envs.policies.base import InstructionEncoder, PolicyRunner, load_policy

    run = Path(run)
    policy = load_policy(run / "policy")
    bank = ProceduralMemoryBank.load(run / "bank", embedder=embedder, module=policy)
    if instruction_embedder is None:
        from vlapro_envs.memory.embedders import MiniLMEmbedder

        instruction_embedder = MiniLMEmbedder()
    return PolicyRunner(policy, InstructionEncoder(instruction_embedder), **runner_kwargs), bank


def evaluate(
    run: str | Path,
    *,
    seen: Sequence[str] = EVAL_SEEN,
    unseen: Sequence[str] = EVAL_UNSEEN,
    episode_seeds: Sequence[int] = tuple(range(1000, 1010)),
    ceiling: bool = True,
    embedder: str = "minilm",
    backend: Any = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Base vs. base + memory on seen tasks (their own memory) and unseen tasks (their source's), on the engine.

    Episode seeds (the envs' reset seeds) default to 1000-1009, disjoint from the demonstrations' (0, 1, ...). Each row: task,
    split, memory used, successes of the base (``base``), of the base with that memory fused with
    weight 1 (``source_lora``; a seen task's source is itself) and, with ``ceiling``, of the
    memory task's scripted expert on the same seeds (for an unseen task, the transfer ceiling).
    Returns ``{"rows": [...], "seeds": [...], "means": {...}}``.
    """
    from .engine import Job, Method, run_jobs

    seeds = tuple(_seeds(episode_seeds))
    run = str(Path(run).resolve())
    opts = (("embedder", embedder),)
    plan = [(t, "seen") for t in seen] + [(t, "unseen") for t in unseen]
    jobs = []
    for name, split in plan:
        spec = _spec(name)
        if split == "unseen" and spec.source_task is None:
            raise PipelineError(f"unseen task {spec.name!r} has no declared source")
        jobs += [Job(Method("base"), spec.name, seeds, 0, run, options=opts),
                 Job(Method("source_lora"), spec.name, seeds, 0, run, options=opts)]
        if ceiling:
            jobs.append(Job(Method("expert" if split == "seen" else "source_expert"), spec.name, seeds))
    records = run_jobs(jobs, backend, progress=progress, desc="pipeline eval")
    by = {(r.method, r.task): [] for r in records}
    for r in records:
        by[(r.method, r.task)].append(bool(r.success))
    rows = []
    for name, split in plan:
        spec = _spec(name)
        base, withm = by[("base", spec.name)], by[("source_lora", spec.name)]
        row = {"task": spec.name, "split": split, "memory": spec.name if split == "seen" else spec.source_task,
               "biased": bool(spec.biased), "base": int(sum(base)), "memory_fused": int(sum(withm)), "n": len(seeds),
               "base_flags": base, "memory_flags": withm}
        if ceiling:
            row["expert_of_memory"] = int(sum(by[("expert" if split == "seen" else "source_expert", spec.name)]))
        rows.append(row)
    means = {}
    for split in ("seen", "unseen"):
        rs = [r for r in rows if r["split"] == split]
        if rs:
            n = sum(r["n"] for r in rs)
            means[split] = {k: sum(r[k] for r in rs) / n for k in ("base", "memory_fused")}
            if ceiling:
                means[split]["expert_of_memory"] = sum(r["expert_of_memory"] for r in rs) / n
    return {"rows": rows, "seeds": list(seeds), "means": means}


def _spec(task: Any) -> Any:
    from ..catalog import TaskSpec, get_task

    if isinstance(task, TaskSpec):
        return task
    if not isinstance(task, str):
        raise PipelineError(f"task must be a task name or a TaskSpec, got {type(task).__name__}")
    return get_task(task)


def _seeds(seeds: Any) -> list[int]:
    if isinstance(seeds, (int, str)) or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise PipelineError(f"episode_seeds must be a list of ints, got {seeds!r}")
    out = list(seeds)
    if not out:
        raise PipelineError("episode_seeds is empty; give at least one seed")
    return out


def format_table(result: Mapping[str, Any]) -> str:
    """Markdown table of :func:`evaluate`'s rows."""
    lines = ["| task | split | memory | base | base + memory | expert of memory |", "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        ce = f"{r['expert_of_memory']}/{r['n']}" if "expert_of_memory" in r else "n/a"
        lines.append(f"| {r['task']} | {r['split']} | {r['memory']} | {r['base']}/{r['n']} | {r['memory_fused']}/{r['n']} | {ce} |")
    for split, m in result.get("means", {}).items():
        ce = f"{m['expert_of_memory']:.2f}" if "expert_of_memory" in m else "n/a"
        lines.append(f"| mean | {split} | | {m['base']:.2f} | {m['memory_fused']:.2f} | {ce} |")
    return "\n".join(lines)
