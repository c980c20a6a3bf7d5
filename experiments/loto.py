"""The leave-one-task-out artefacts of a run: what a seen task ``T`` runs on in the gate fit so that it looks unseen.

The gate fit (:mod:`.gate_fit`, :func:`~.gate_fit.fit_credit_gates`) credits the memories on every
seen task ``T`` of a run. On the run's own models ``T`` is no unseen task: its base LoRA and its
fitted extractor were both trained on ``T``'s demos. This module re-trains each by the run's own
recipe on the run's seen tasks less ``T`` and keeps it under ``<run>/gates/loto/<T>/``
(:func:`loto_folder`; under the run's ``gates`` folder, which the engine's checkpoint fingerprints
leave out of the run's digest, so building it leaves every finished job of the run valid):

* **the base** (:func:`train_loto_base`, :func:`build_loto_bases`): ``base_lora/`` (peft's format),
  ``policy/`` (the backbone with it merged) and ``loto.json`` (held-out task, training tasks,
  recipe, embedder); the run's ``base_lora/train_log.json`` is the recipe;
* **the fitted extractors** (:func:`train_loto_extractor`, :func:`build_loto_extractors`), for the
  rows of :data:`~vlapro_envs.experiments.methods.LEARNED_EXTRACTORS` (``learned``,
  ``learned_tokens``): ``<folder>/`` in the extractor's own format (``extractor.json`` +
  ``model.safetensors``, the run's folder name, e.g. ``learned_extractor/``) and
  ``<folder>.loto.json`` (held-out task, training tasks, recipe, embedder, episodes per task). The
  recipe is the one the run's own extractor records (:func:`.extractor_fit.saved_recipe`), and the
  fit is :func:`.extractor_fit.fit_or_reuse_extractor`, the one that fitted the run's: with nothing
  held out it reproduces the run's extractor bit for bit. Without it a learned row's queries on
  ``T`` come from an extractor trained on ``T``'s own labels, better than on an unseen task, and
  the gate would learn to trust them.

A saved artefact is reused when its record names the same held-out task, training tasks, recipe
and embedder (and, for an extractor, it loads and records that recipe).

Example:
    >>> loto_folder("runs/seed_0", "push").as_posix()
    'runs/seed_0/gates/loto/push'
    >>> loto_extractor_path("runs/seed_0", "push", "learned").as_posix()
    'runs/seed_0/gates/loto/push/learned_extractor'
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

from vlapro_envs.errors import ConfigError

from .engine_checkpoints import GATES_DIR

__all__ = [
    "LOTO_DIR",
    "GateFitError",
    "loto_folder",
    "loto_extractor_path",
    "train_loto_base",
    "build_loto_bases",
    "train_loto_extractor",
    "build_loto_extractors",
]

LOTO_DIR = "loto"
"""``<run>/gates/loto/<task>/``: the leave-one-task-out base of ``task`` (``base_lora``, ``policy``, ``loto.json``) and
its fitted extractors (``learned_extractor``, ``learned_tokens_extractor``, each with its ``<folder>.loto.json``)."""


class GateFitError(ConfigError):
    """A gate-fit setting or input that cannot be used (names the field and what is allowed)."""


def loto_folder(run: str | Path, task: str) -> Path:
    """``<run>/gates/loto/<task>``: where ``task``'s leave-one-task-out base and extractors are kept."""
    return Path(run) / GATES_DIR / LOTO_DIR / task


def _record_matching(record: Path, want: dict[str, Any]) -> dict[str, Any] | None:
    """The saved record ``record`` (JSON) when it holds every entry of ``want`` as is; else ``None`` (missing,
    unreadable or stale)."""
    try:
        old = json.loads(record.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return old if isinstance(old, dict) and {k: old.get(k) for k in want} == want else None


def _embedder(embedder: Any) -> Any:
    """The instruction embedder ``embedder`` names (:func:`.embedders.resolve_embedder`), or ``embedder`` itself."""
    from .embedders import resolve_embedder

    return resolve_embedder(embedder) if isinstance(embedder, str) else embedder


def _base_recipe(run: Path) -> tuple[Any, list[str]]:
    """The run's base LoRA config and training tasks, from its ``base_lora/train_log.json``, the tasks in
    the build's order (its ``summary.json``'s ``seen_tasks``: the order of the demo files sets which
    window each sampled index is)."""
    from vlapro_envs.policies.train import LoRATrainConfig

    log = run / "base_lora" / "train_log.json"
    try:
        d = json.loads(log.read_text(encoding="utf-8"))
        cfg = LoRATrainConfig.from_dict(d["config"])
        tasks = [str(t) for t in d["tasks"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise GateFitError("run", str(run), f"needs a readable base_lora/train_log.json (the base LoRA's recipe): {exc}") from None
    try:
        order = [str(t) for t in json.loads((run.parent / "summary.json").read_text(encoding="utf-8"))["config"]["seen_tasks"]]
    except (OSError, ValueError, KeyError, TypeError):
        order = []
    if sorted(order) == sorted(tasks):
        tasks = order
    import dataclasses

    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, progress=False)), tasks


def train_loto_base(run: str | Path, held_out: str | None, *, datasets: str | Path, embedder: Any,
                    out: str | Path | None = None) -> tuple[Any, dict[str, Any]]:
    """The base LoRA of ``run`` re-trained without ``held_out``'s demos (``None``: none left out).

    The recipe is the run's own (``base_lora/train_log.json``: rank, steps, lr, training seed),
    on ``run/backbone``, with the demos under ``datasets`` of the run's base tasks less
    ``held_out``; ``held_out=None`` reproduces ``run/base_lora``. ``embedder``: the run's
    instruction embedder (a name or an embedder). With ``out``, writes ``out/base_lora`` (peft's
    format) and ``out/policy`` (the backbone with it merged, the run-time base). Returns the
    base-merged policy and a summary (tasks, wall time, final loss).
    """
    from vlapro_envs.policies.base import InstructionEncoder, save_policy
    from vlapro_envs.policies.train import merge_adapter, train_base_lora

    from .pipeline import task_instructions, task_windows

    run = Path(run)
    cfg, tasks = _base_recipe(run)
    if held_out is not None and held_out not in tasks:
        raise GateFitError("held_out", held_out, f"is not among the tasks the run's base was trained on ({tasks})")
    keep = [t for t in tasks if t != held_out]
    if not keep:
        raise GateFitError("held_out", held_out, "leaves no task to train the base on")
    from vlapro_envs.policies.base import load_policy

    t0 = time.perf_counter()
    backbone = load_policy(run / "backbone")
    encoder = InstructionEncoder(_embedder(embedder))
    windows = task_windows(keep, Path(datasets), backbone.config.horizon)
    lora_out = None if out is None else Path(out) / "base_lora"
    model, result = train_base_lora(backbone, windows, config=cfg, encoder=encoder,
                                    instructions=task_instructions(keep), out_dir=lora_out)
    policy = merge_adapter(backbone, lora_out if lora_out is not None else model)
    if out is not None:
        save_policy(policy, Path(out) / "policy", extra={"stage": f"baseline without {held_out} (leave-one-task-out)",
                                                          "held_out": held_out, "seed": cfg.train.seed})
    return policy, {"held_out": held_out, "tasks": keep, "wall_s": time.perf_counter() - t0,
                    "final_loss": result.final_loss, "steps": cfg.train.steps, "encoder": encoder.id}


def build_loto_bases(run: str | Path, tasks: Sequence[str], *, datasets: str | Path, embedder: Any,
                     progress: bool = False) -> dict[str, Any]:
    """Each of ``tasks``' leave-one-task-out base under :func:`loto_folder`, trained where missing or stale.

    A folder is reused when its ``loto.json`` names the same held-out task, training tasks,
    recipe and instruction embedder. Returns ``{task: summary}`` (``reused``, ``wall_s``...).
    """
    from vlapro_envs.storage import atomic_write_text, dumps_json

    run = Path(run)
    cfg, base_tasks = _base_recipe(run)
    out: dict[str, Any] = {}
    for t in tasks:
        folder = loto_folder(run, t)
        want = {"held_out": t, "tasks": [x for x in base_tasks if x != t], "config": cfg.to_dict(),
                "embedder": embedder if isinstance(embedder, str) else str(getattr(embedder, "id", embedder))}
        record = folder / "loto.json"
        old = _record_matching(record, want)
        if old is not None and (folder / "policy").is_dir():
            out[t] = {**old, "reused": True}
            continue
        if progress:
            print(f"gate fit: leave-one-task-out base without {t} ({run.name})", flush=True)
        _, summary = train_loto_base(run, t, datasets=datasets, embedder=embedder, out=folder)
        atomic_write_text(record, dumps_json({**want, **summary}))
        out[t] = {**want, **summary, "reused": False}
    return out


# -- leave-one-task-out fitted extractors ---------------------------------------------------------------------


def loto_extractor_path(run: str | Path, task: str, extractor: str) -> Path:
    """``<run>/gates/loto/<task>/<folder>``: row ``extractor``'s fitted extractor without ``task``, in the folder
    the run keeps its own under (:data:`~vlapro_envs.experiments.methods.LEARNED_EXTRACTORS`)."""
    return loto_folder(run, task) / _extractor_folder(extractor)


def _extractor_folder(extractor: str) -> str:
    from .methods import LEARNED_EXTRACTORS

    if extractor not in LEARNED_EXTRACTORS:
        raise GateFitError("extractor", extractor, f"must be a fitted extractor row {list(LEARNED_EXTRACTORS)} (the "
                           "oracle and zero-shot extractors learn nothing, so none is re-trained)")
    return LEARNED_EXTRACTORS[extractor]


def _record_of(path: Path) -> Path:
    """``<folder>.loto.json`` beside a leave-one-task-out extractor's folder."""
    return path.with_name(f"{path.name}.loto.json")


def _run_recipe(run: Path, extractor: str, emb: Any, seed: int | None, epochs: int | None) -> dict[str, Any]:
    """The recipe (:func:`.extractor_fit.extractor_recipe`'s form) of ``run``'s own ``extractor``: the one its saved
    extractor records, else the one :func:`.extractor_fit.prepare_learned_extractors` fits by (``seed``,
    ``epochs``). A given ``seed`` (or, for ``"learned"``, ``epochs``) that differs from the saved one's is refused."""
    from .extractor_fit import extractor_recipe, saved_recipe
    from .methods import load_learned_extractor

    if not (run / _extractor_folder(extractor)).is_dir():
        if seed is None or (extractor == "learned" and epochs is None):
            raise GateFitError("run", str(run), f"holds no {extractor} extractor to take the recipe from: fit it first "
                               "(vlapro_envs.experiments.extractor_fit.prepare_learned_extractors) or give seed= and epochs=")
        return extractor_recipe(extractor, seed=seed, epochs=epochs)
    own = saved_recipe(extractor, load_learned_extractor(extractor, run, emb))
    mine = own.get("config", own)  # the token row's seed and epochs are its config's
    for name, value in (("seed", seed), ("epochs", epochs if extractor == "learned" else None)):
        if value is not None and mine.get(name) != value:
            raise GateFitError(name, value, f"must be the run's own {extractor} extractor's ({mine.get(name)}): the "
                               "leave-one-task-out one is fitted as the run's was")
    return own


def train_loto_extractor(run: str | Path, held_out: str | None, extractor: str, *, datasets: str | Path | None,
                         embedder: Any, epochs: int | None = None, seed: int | None = None, out: str | Path | None = None,
                         progress: bool = False) -> tuple[Any, dict[str, Any]]:
    """Row ``extractor``'s fitted extractor of ``run`` re-trained without ``held_out``'s demos (``None``: none left out).

    The recipe is the run's own: the one its saved extractor records (``"learned"``: epochs and seed;
    ``"learned_tokens"``: its whole config), else :func:`.extractor_fit.extractor_recipe` of ``seed`` and
    ``epochs`` (a given one that differs from the saved one's is refused). The demos are the run's seen
    tasks in the order its own extractor read them (:func:`.extractor_fit.seen_task_list` of the build
    ``run.parent``) less ``held_out``, from ``datasets`` (``None``: where the build recorded them), and
    the fit is :func:`.extractor_fit.fit_or_reuse_extractor`, the one that fitted the run's: with
    ``held_out=None`` this reproduces the run's extractor bit for bit. ``embedder``: the instruction
    embedder it was fitted with (a name or an embedder).

    Saved at ``out`` (default: :func:`loto_extractor_path` of ``held_out``; with ``held_out=None`` and no
    ``out``, not saved) in the extractor's own format, with the record ``<out>.loto.json``; reused when
    the record names the same held-out task, training tasks, recipe and embedder and the extractor loads
    with that recipe. Returns the extractor and the record with ``reused`` (and the fit's ``wall_s``).
    """
    from vlapro_envs.storage import atomic_write_text, dumps_json

    from .extractor_fit import _seen_episodes, fit_or_reuse_extractor, seen_task_list

    run = Path(run)
    _extractor_folder(extractor)
    emb = _embedder(embedder)
    tasks = seen_task_list(run.parent, run)
    if held_out is not None and held_out not in tasks:
        raise GateFitError("held_out", held_out, f"is not among the seen tasks the run's extractors are fitted on ({tasks})")
    keep = [t for t in tasks if t != held_out]
    if not keep:
        raise GateFitError("held_out", held_out, "leaves no task to fit the extractor on")
    path = Path(out) if out is not None else None if held_out is None else loto_extractor_path(run, held_out, extractor)
    want = {"held_out": held_out, "extractor": extractor, "tasks": keep,
            "recipe": _run_recipe(run, extractor, emb, seed, epochs), "embedder": str(getattr(emb, "id", emb))}
    want = json.loads(json.dumps(want))  # as the record reads back
    old = None if path is None else _record_matching(_record_of(path), want)
    same = old is not None
    counts: Counter = Counter()

    def episodes() -> list[Any]:  # read when a fit is due; checked before anything is fitted or saved
        eps = _seen_episodes(run.parent, keep, datasets)
        counts.update(e.task for e in eps)
        if held_out is not None and held_out in counts:  # a demos file held episodes of a task it was not asked for
            raise GateFitError("datasets", str(datasets), f"gave demos of the held-out task {held_out!r}")
        return eps

    if progress and not same:
        print(f"gate fit: {extractor} extractor without {held_out} ({run.name})", flush=True)
    ext, info = fit_or_reuse_extractor(extractor, path, emb, want["recipe"], episodes, reuse=same, progress=progress)
    if info["reused"]:
        return ext, {**old, "reused": True}
    record = {**want, "episodes": {t: counts[t] for t in keep}, "wall_s": info["fit_wall_s"]}
    if path is not None:
        atomic_write_text(_record_of(path), dumps_json(record))
    return ext, {**record, "reused": False}


def build_loto_extractors(run: str | Path, tasks: Sequence[str], extractors: Sequence[str], *, datasets: str | Path | None,
                          embedder: Any, epochs: int | None = None, seed: int | None = None,
                          progress: bool = False) -> dict[str, dict[str, Any]]:
    """Each of ``extractors``' leave-one-task-out extractor for each of ``tasks`` (:func:`train_loto_extractor`,
    at :func:`loto_extractor_path`), fitted where missing or stale. Returns ``{task: {extractor: record}}``
    (``reused``, ``tasks``, ``episodes``, ``wall_s``...)."""
    for e in extractors:
        _extractor_folder(e)
    emb = _embedder(embedder)
    out: dict[str, dict[str, Any]] = {}
    for t in tasks:
        for e in extractors:
            _, out.setdefault(t, {})[e] = train_loto_extractor(run, t, e, datasets=datasets, embedder=emb, epochs=epochs,
                                                               seed=seed, progress=progress)
    return out
