"""Online memory expansion: add a new task's procedural memory ``(D_i, dtheta_i)`` to a trained bank.

VLA-Pro's bank grows without retraining anything else (sec. 3.3: a new skill is one more memory).
:func:`expand_memory` does, for one trained run folder (``seed_<s>`` of
:func:`vlapro_envs.experiments.pipeline.build`) and one catalog task the bank does not hold:

1. records the task's scripted-expert demonstrations (or loads them from ``demos``), seeds
   ``demo_seed, demo_seed + 1, ...`` as the pipeline records the seen tasks';
2. trains its task LoRA from the run's base adapter on those demos, exactly as the pipeline
   trains the seen tasks' (:func:`vlapro_envs.experiments.pipeline.train_task_memory`, the same
   recipe: by default the run's own, read from its task LoRAs' ``train_log.json``, and its
   training seed);
3. adds ``D_i`` (the catalog's procedural states of the task, as the pipeline indexes the seen
   ones) with the LoRA as a residual on the base-merged policy to the bank, and saves the bank
   through :meth:`~vlapro_envs.memory.ProceduralMemoryBank.save` (atomic: a killed save leaves the
   old bank loadable).

In place, or with ``out`` into a copy of the run built in a temporary sibling folder and renamed
into place (the original run is never written). Each expansion is logged in the run's
``expansions.json``. Deterministic for a seed: the demos, the LoRA and the bank are the same
bytes on a rerun.

:func:`evaluate_expansion` runs the base and VLA-Pro (oracle extractor, k=1) on the new task (or
a list of tasks) on the engine, on the run before and after; ``vlapro memory add --eval`` prints
its table (:func:`format_expansion`).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

from vlapro_envs.errors import ArtifactFormatError, UnknownTaskError, VLAProError, short_repr

__all__ = [
    "ExpansionError",
    "MemoryExistsError",
    "IncompleteRunError",
    "RunNotFoundError",
    "OutExistsError",
    "RUN_PARTS",
    "check_run",
    "check_expandable",
    "expand_memory",
    "add_and_evaluate",
    "evaluate_expansion",
    "format_expansion",
]

RUN_PARTS = {
    "backbone": ("config.json", "model.safetensors"),
    "base_lora": ("adapter_config.json", "adapter_model.safetensors"),
    "policy": ("config.json", "model.safetensors"),
}
"""What a complete run folder holds besides its bank: part -> files (the bank is checked whole)."""


class ExpansionError(VLAProError, ValueError):
    """A memory expansion that cannot be done (the message names what and what is allowed)."""


class MemoryExistsError(ExpansionError):
    """The task already has a memory in the bank: expansion adds new tasks only."""


class IncompleteRunError(ExpansionError, ArtifactFormatError):
    """The folder is not a complete trained run (backbone, base LoRA, policy, task LoRAs, bank)."""


class RunNotFoundError(VLAProError, FileNotFoundError):
    """The run folder does not exist."""


class OutExistsError(VLAProError, FileExistsError):
    """``out`` already exists and is not empty (an expansion never replaces a folder)."""


def check_run(run: Any) -> Path:
    """``run`` as a path if it is a complete run folder (else :class:`RunNotFoundError` / :class:`IncompleteRunError`)."""
    from vlapro_envs.memory.bank import bank_is_complete
    from vlapro_envs.storage import as_path, locate_saved

    run = as_path(run, "run", error=IncompleteRunError)
    if not run.is_dir():
        raise RunNotFoundError(f"run folder {str(run)!r} does not exist; give a trained run (a seed_<s> folder of `vlapro train`)")
    missing = [f"{part}/{f}" for part, files in RUN_PARTS.items() for f in files if not (run / part / f).is_file()]
    if not (run / "task_loras").is_dir():
        missing.append("task_loras/")
    if locate_saved(run / "bank", bank_is_complete) is None:
        missing.append("bank/ (a complete saved bank)")
    if missing:
        raise IncompleteRunError(f"{run} is not a complete trained run: it lacks {', '.join(missing)}; "
                                 "a run is a seed_<s> folder of `vlapro train` (backbone, base_lora, policy, task_loras, bank)")
    return run


def _spec(task: Any) -> Any:
    from vlapro_envs.catalog import get_task

    if not isinstance(task, str) or not task:
        raise ExpansionError(f"task must be a catalog task name, got {short_repr(task)}")
    try:
        return get_task(task)
    except KeyError:
        raise UnknownTaskError(f"unknown task {task!r}: a memory is added for a catalog task (`vlapro tasks` lists them)") from None


def _recipe(run: Path, config: Any, seed: int | None, episodes: int | None) -> tuple[Any, int, int, int]:
    """``(task LoRA config, training seed, episodes, demo seed)``: the given ones, else the run's own."""
    from vlapro_envs.policies.train import LoRATrainConfig

    from .pipeline import PipelineConfig

    summary: dict[str, Any] = {}
    path = run.parent / "summary.json"
    if path.is_file():
        try:
            summary = json.loads(path.read_text()).get("config", {})
        except (OSError, ValueError, AttributeError):
            summary = {}
    if config is not None:
        if not isinstance(config, PipelineConfig):
            raise ExpansionError(f"config must be a PipelineConfig (its task_lora, episodes_seen, demo_seed), got {short_repr(config)}")
        lora, n, demo_seed, run_seed = config.task_lora, config.episodes_seen, config.demo_seed, None
    else:
        logs = sorted((run / "task_loras").glob("*/train_log.json")) + [run / "base_lora" / "train_log.json"]
        lora = run_seed = None
        for log in logs:
            try:
                cfg = json.loads(log.read_text())["config"]
                if log.parent.name != "base_lora":
                    lora = LoRATrainConfig.from_dict(cfg)
                run_seed = int(cfg["train"]["seed"])
                break
            except (OSError, ValueError, KeyError, TypeError):
                continue
        if lora is None:
            lora = PipelineConfig().task_lora
        n, demo_seed = int(summary.get("episodes_seen", 50)), int(summary.get("demo_seed", 0))
    if seed is None:
        seed = run_seed if run_seed is not None else 0
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ExpansionError(f"seed must be an int >= 0 (the training seed of the new LoRA), got {short_repr(seed)}")
    if episodes is not None:
        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ExpansionError(f"episodes must be an int >= 1, got {short_repr(episodes)}")
        n = episodes
    return lora, int(seed), int(n), int(demo_seed)


def _demos(spec: Any, demos: Any, default: Path, episodes: int, demo_seed: int, progress: bool) -> tuple[Path, bool]:
    """The datasets folder holding ``spec``'s demos (recorded there if absent), and whether they were recorded now."""
    from .demos import dataset_path, record_demos

    root = default if demos is None else Path(demos).expanduser()
    if (dataset_path(spec.name, root) / "data" / "metadata.json").is_file():
        return root, False
    record_demos(spec.name, n_episodes=episodes, root=root, seed=demo_seed, progress=progress)
    return root, True


def _check_embedder(run: Path, encoder: Any) -> None:
    path = run.parent / "summary.json"
    if not path.is_file():
        return
    try:
        want = json.loads(path.read_text()).get("instruction_embedder")
    except (OSError, ValueError, AttributeError):
        return
    if want is not None and want != encoder.id:
        raise ExpansionError(f"the run was trained with instruction embedder {want!r}, the one given is {encoder.id!r}; "
                             "pass the run's own (e.g. embedder='minilm')")


def expand_memory(run: Any, task: str, *, demos: Any = None, episodes: int | None = None, out: Any = None,
                  config: Any = None, seed: int | None = None, embedder: str = "minilm", progress: bool = True) -> Path:
    """Add ``task``'s memory to the bank of ``run`` (in place, or into ``out``, a copy of the run); return the run folder written.

    Args:
        run: a complete trained run (``seed_<s>`` of :func:`~vlapro_envs.experiments.pipeline.build`).
        task: a catalog task the bank does not hold (any split).
        demos: a datasets folder: the task's demos are loaded from it if there, else recorded
            into it (default: ``<written run>/demos``).
        episodes: demonstrations to record (default: the run's ``episodes_seen``, else 50).
        out: write a copy of ``run`` with the new memory there (must not exist, or be empty);
            ``None``: in place.
        config: a :class:`~vlapro_envs.experiments.pipeline.PipelineConfig` whose ``task_lora``,
            ``episodes_seen`` and ``demo_seed`` to use (default: the run's own recipe).
        seed: training seed of the new LoRA (default: the run's).
        embedder: the run's instruction embedder (:func:`~vlapro_envs.experiments.embedders.resolve_embedder` name).
        progress: tqdm bars.

    Raises :class:`RunNotFoundError`, :class:`IncompleteRunError`, :class:`MemoryExistsError`,
    :class:`~vlapro_envs.errors.UnknownTaskError`, :class:`OutExistsError`, :class:`ExpansionError`.
    """
    from vlapro_envs.policies.base import InstructionEncoder, load_policy
    from vlapro_envs.storage import as_path, atomic_directory, path_lock

    run, spec = check_expandable(run, task)
    lora, seed, n, demo_seed = _recipe(run, config, seed, episodes)
    from .embedders import resolve_embedder

    encoder = InstructionEncoder(resolve_embedder(embedder))
    _check_embedder(run, encoder)
    if out is None:
        with path_lock(run / "expansions.json", "a memory expansion"):  # one expansion of a run at a time
            bank = _bank_without(run, spec.name)
            _expand_into(run, run, spec, bank, lora, seed, n, demo_seed, demos, encoder, progress, load_policy)
        return run
    out = as_path(out, "out", error=ExpansionError).expanduser()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutExistsError(f"out {str(out)!r} exists and is not an empty folder; an expansion writes a new copy of the run")
    if out.resolve() == run.resolve() or run.resolve() in out.resolve().parents:
        raise ExpansionError(f"out {str(out)!r} must lie outside the run {str(run)!r}")
    bank = _bank_without(run, spec.name)
    with path_lock(out, "a memory expansion"), atomic_directory(out) as tmp:  # out appears whole, or not at all
        shutil.copytree(run, tmp, dirs_exist_ok=True, ignore=shutil.ignore_patterns(".*"))
        _expand_into(run, tmp, spec, bank, lora, seed, n, demo_seed, demos, encoder, progress, load_policy, final=out)
    return out


def _bank_without(run: Path, task: str) -> Any:
    """The run's bank, refused (:class:`MemoryExistsError`) if it already holds ``task``."""
    from vlapro_envs.memory.bank import ProceduralMemoryBank

    bank = ProceduralMemoryBank.load(run / "bank")
    if task in bank:
        raise MemoryExistsError(f"task {task!r} already has a memory in the bank of {run} "
                                f"(it holds {bank.tasks}); expansion adds tasks the bank does not hold")
    return bank


def check_expandable(run: Any, task: Any) -> tuple[Path, Any]:
    """``(run folder, TaskSpec)`` if ``task``'s memory can be added to ``run`` (the checks of :func:`expand_memory`, nothing written)."""
    run = check_run(run)
    spec = _spec(task)
    if spec.name not in _catalog_names():
        raise ExpansionError(f"task {spec.name!r} is not a single-arm catalog task; a run's bank holds single-arm memories")
    _bank_without(run, spec.name)
    return run, spec


def _catalog_names() -> set[str]:
    from vlapro_envs.catalog import list_tasks

    return {t.name for t in list_tasks()}


def _expand_into(source: Path, target: Path, spec: Any, bank: Any, lora: Any, seed: int, n: int, demo_seed: int,
                 demos: Any, encoder: Any, progress: bool, load_policy: Any, final: Path | None = None) -> None:
    """The work of :func:`expand_memory` on ``target`` (the run itself, or the copy being built)."""
    from vlapro_envs.policies.data import DemoWindows
    from vlapro_envs.policies.train import residual_memory
    from vlapro_envs.storage import atomic_write_text, dumps_json

    from .demos import dataset_path, open_dataset
    from .pipeline import train_task_memory

    t0 = time.perf_counter()
    root, recorded = _demos(spec, demos, target / "demos", n, demo_seed, progress)
    t_demos = time.perf_counter() - t0
    policy = load_policy(target / "policy")
    windows = DemoWindows([dataset_path(spec.name, root)], horizon=policy.config.horizon, tasks=[spec.name])
    t1 = time.perf_counter()
    brief = train_task_memory(target / "backbone", target, spec.name, windows, config=lora, seed=seed, encoder=encoder,
                              instructions={spec.name: list(spec.instructions)}, progress=progress)
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    bank.add(spec.name, spec.procedural_states, residual_memory(target / "task_loras" / spec.name, target / "base_lora"))
    bank.save(target / "bank")
    t_bank = time.perf_counter() - t2
    log_path = target / "expansions.json"
    log = json.loads(log_path.read_text()) if log_path.is_file() else []
    log.append({"task": spec.name, "split": spec.split, "from": str(source), "out": str(final or target),
                "demos": "demos" if demos is None else str(root), "episodes": int(open_dataset(spec.name, root).total_episodes),
                "recorded": recorded, "demo_seed": demo_seed, "train_seed": seed, "instruction_embedder": encoder.id,
                "task_lora": lora.to_dict(), "final_loss": brief["final_loss"], "losses": brief["losses"],
                "windows": brief["windows"], "bank_tasks": bank.tasks,
                "wall_s": {"demos": round(t_demos, 2), "train": round(t_train, 2), "bank": round(t_bank, 2),
                           "total": round(time.perf_counter() - t0, 2)}})
    atomic_write_text(log_path, dumps_json(log))


# -- evaluation before / after ---------------------------------------------------------------------

ROWS = ("base", "vlapro[oracle,k=1]")


def _methods() -> list[Any]:
    from .engine import Method

    return [Method("base"), Method("vlapro", extractor="oracle", k=1)]


def evaluate_expansion(before: Any, after: Any, tasks: Sequence[str], new_task: str, *, trials: int = 10,
                       eval_seed: int = 1000, embedder: str = "minilm", workers: int | None = None,
                       max_steps: int = 500, progress: bool = True) -> dict[str, Any]:
    """Base and VLA-Pro (oracle, k=1) on ``tasks`` with the run ``before`` and ``after`` the expansion, on the engine.

    Either may be ``None`` (not run). Each run is read when its jobs start, by fresh worker
    processes, so an in-place expansion is measured by one call with ``after=None`` before it and
    one with ``before=None`` after it.
    Returns ``{"rows": [{method, phase, task, successes, n, flags, new_memory_top1}], ...}``:
    ``new_memory_top1`` is the share of chunk boundaries whose top-1 memory is ``new_task``.
    """
    rows: list[dict[str, Any]] = []
    walls = {}
    for phase, run in (("before", before), ("after", after)):
        if run is None:
            continue
        t0 = time.perf_counter()
        rows += _evaluate_run(run, phase, tasks, new_task, trials=trials, eval_seed=eval_seed, embedder=embedder,
                              workers=workers, max_steps=max_steps, progress=progress)
        walls[phase] = round(time.perf_counter() - t0, 2)
    return {"new_task": new_task, "tasks": list(tasks), "rows": rows, "trials": trials,
            "episode_seeds": list(range(eval_seed, eval_seed + trials)), "embedder": embedder, "max_steps": max_steps,
            "eval_wall_s": walls}


def _evaluate_run(run: Any, phase: str, tasks: Sequence[str], new_task: str, *, trials: int, eval_seed: int,
                  embedder: str, workers: int | None, max_steps: int, progress: bool) -> list[dict[str, Any]]:
    from .engine import Job, LocalBackend, run_jobs

    run = str(check_run(run).resolve())
    seeds = tuple(range(int(eval_seed), int(eval_seed) + int(trials)))
    jobs = [Job(m, _spec(t).name, seeds, _train_seed(run), run, max_steps,
                options=(("embedder", embedder), ("source", new_task)))
            for t in tasks for m in _methods()]
    # fresh worker processes every call: an in-place expansion's "after" must not reuse a worker's cached bank
    backend = LocalBackend(workers, in_process=False)
    records = run_jobs(jobs, backend, progress=progress, desc=f"eval {phase}")
    out = []
    for job in jobs:
        recs = [r for r in records if r.task == job.task and r.method == job.method.name]
        queries = [q for r in recs for q in r.extra.get("queries", [])]
        top1 = (sum(1 for q in queries if q[1] and q[1][0] == new_task) / len(queries)) if queries else None
        flags = [bool(r.success) for r in recs]
        out.append({"method": job.method.name, "phase": phase, "task": job.task, "successes": int(sum(flags)),
                    "n": len(flags), "success": sum(flags) / len(flags), "flags": flags,
                    "new_memory_top1": None if top1 is None else round(top1, 4)})
    return out


def _train_seed(run: str) -> int:
    name = Path(run).name
    if name.startswith("seed_") and name[5:].isdigit():
        return int(name[5:])
    return 0


def format_expansion(result: Mapping[str, Any]) -> str:
    """Markdown: one row per (method, phase), one column per task: successes / n, and for VLA-Pro the share of
    chunk boundaries whose top-1 memory is the new one."""
    tasks = list(result["tasks"])
    by = {(r["method"], r["phase"], r["task"]): r for r in result["rows"]}
    phases = [p for p in ("before", "after") if any(r["phase"] == p for r in result["rows"])]

    def cell(r: Mapping[str, Any]) -> str:
        share = r.get("new_memory_top1")
        return f"{r['successes']}/{r['n']}" + ("" if share is None else f" (top-1 new: {share:.0%})")

    lines = [f"| method | memory of {result['new_task']} | " + " | ".join(tasks) + " |", "|---|---|" + "---|" * len(tasks)]
    for m in ROWS:
        for p in phases:
            lines.append(f"| {m} | {p} | " + " | ".join(cell(by[(m, p, t)]) for t in tasks) + " |")
    return "\n".join(lines)

def add_and_evaluate(run: Any, task: str, *, out: Any = None, episodes: int | None = None, seed: int | None = None,
                     demos: Any = None, evaluate: bool = False, tasks: Sequence[str] | None = None, trials: int = 10,
                     eval_seed: int = 1000, embedder: str = "minilm", workers: int | None = None,
                     results: Any = None, command: str = "", progress: bool = True) -> dict[str, Any]:
    """``vlapro memory add``: :func:`expand_memory`, with ``evaluate`` the table before and after.

    Writes ``expand_<task>.json`` and ``.md`` (atomically) into ``results`` (default: an
    ``expansion`` folder beside the run written) when ``evaluate``; returns the result dict
    (``"written"``: those paths).
    """
    import os
    import platform

    from vlapro_envs.storage import atomic_write_text, dumps_json

    run, spec = check_expandable(run, task)
    tasks = [spec.name] if not tasks else [_spec(t).name for t in tasks]
    if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
        raise ExpansionError(f"trials must be an int >= 1, got {short_repr(trials)}")
    kw = dict(trials=trials, eval_seed=eval_seed, embedder=embedder, workers=workers, progress=progress)
    result: dict[str, Any] = {"command": command, "run": str(run), "task": spec.name, "written": []}
    if evaluate and out is None:  # in place: measure the run before it changes
        result["eval"] = evaluate_expansion(run, None, tasks, spec.name, **kw)
    t0 = time.perf_counter()
    written = expand_memory(run, spec.name, demos=demos, episodes=episodes, out=out, seed=seed, embedder=embedder,
                            progress=progress)
    result["expand_wall_s"] = round(time.perf_counter() - t0, 2)
    result["out"] = str(written)
    result["expansion"] = json.loads((written / "expansions.json").read_text())[-1]
    if not evaluate:
        return result
    if out is None:
        after = evaluate_expansion(None, written, tasks, spec.name, **kw)
        result["eval"]["rows"] += after["rows"]
        result["eval"]["eval_wall_s"].update(after["eval_wall_s"])
    else:
        result["eval"] = evaluate_expansion(run, written, tasks, spec.name, **kw)
    result["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}
    folder = written.parent / "expansion" if results is None else Path(results).expanduser()
    paths = [folder / f"expand_{spec.name}.json", folder / f"expand_{spec.name}.md"]
    result["written"] = [str(p) for p in paths]
    atomic_write_text(paths[0], dumps_json(result))
    atomic_write_text(paths[1], render_markdown(result))
    return result


def render_markdown(result: Mapping[str, Any]) -> str:
    """The ``.md`` of :func:`add_and_evaluate`'s result: command, what was added, the table, the wall times."""
    e, ev = result["expansion"], result["eval"]
    seeds = ev["episode_seeds"]
    walls = e["wall_s"]
    return "\n".join([
        f"# Online memory expansion: {result['task']}", "",
        f"Command: `{result['command']}`", "",
        f"Added the memory of `{e['task']}` ({e['split']} split) to the bank of `{result['run']}`, written to "
        f"`{result['out']}`: {e['episodes']} expert demos (seeds from {e['demo_seed']}, recorded now: {e['recorded']}), "
        f"its task LoRA trained from the run's base adapter ({e['task_lora']['train']['steps']} steps, training seed "
        f"{e['train_seed']}, final loss {e['final_loss']:.4f}), D_i = the catalog's {len(_spec(e['task']).procedural_states)} "
        f"procedural states; the bank now holds {len(e['bank_tasks'])} memories.", "",
        f"Wall time of the expansion: {walls['total']:.1f} s (demos {walls['demos']:.1f} s, LoRA {walls['train']:.1f} s, "
        f"bank {walls['bank']:.1f} s); evaluation {', '.join(f'{k} {v:.0f} s' for k, v in ev['eval_wall_s'].items())}, "
        f"on {result.get('machine', {}).get('cpus', '?')} CPUs.", "",
        f"{ev['trials']} episodes per cell (eval seeds {seeds[0]}..{seeds[-1]}), max {ev['max_steps']} steps, "
        f"instruction embedder {ev['embedder']}. Successes per cell; for VLA-Pro, in brackets, the share of its chunk "
        "boundaries whose top-1 memory is the new one.", "",
        format_expansion(ev), ""])
