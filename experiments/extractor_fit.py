"""The fitted extractor rows of table 1: fit (or reuse) each run's, and measure them on unseen tasks' demos.

:func:`prepare_learned_extractors` fits the rows of
:data:`~vlapro_envs.experiments.methods.LEARNED_EXTRACTORS` a config asks for, per training run, on the
seen demonstrations the build recorded; :func:`extractor_accuracy` scores them per field along the
unseen tasks' own expert demos. :func:`vlapro_envs.experiments.evaluation.run_eval` calls both (the fit
in a background process beside a fresh build, :func:`fit_beside`).
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from .eval_config import EvalError

__all__ = ["extractor_accuracy", "extractor_recipe", "fit_beside", "fit_or_reuse_extractor", "prepare_learned_extractors",
           "recipe_epochs", "saved_recipe", "seen_task_list"]


def _seen_episodes(root: Path, tasks: Sequence[str], datasets: str | Path | None = None) -> list[Any]:
    from .demos import dataset_path, load_demos

    summary = root / "summary.json"
    if datasets is None and summary.is_file():
        datasets = json.loads(summary.read_text()).get("stages", {}).get("demos", {}).get("datasets")
    cands = ([Path(datasets)] if datasets else []) + [root / "datasets-quick", root / "datasets"]
    for d in cands:
        if all(dataset_path(t, d).exists() for t in tasks):
            return [e for t in tasks for e in load_demos(t, root=d)]
    raise EvalError("root", str(root), f"holds no demonstrations of {list(tasks)} (looked in datasets-quick/, datasets/)")


def seen_task_list(root: str | Path, run: str | Path, seen_tasks: Sequence[str] | None = None) -> list[str]:
    """The seen tasks a run's fitted extractors are trained on, in the order their demos are read (which
    sets the fit's sample order): ``seen_tasks``, else ``root/summary.json``'s ``config.seen_tasks``, else
    the run's bank's tasks."""
    from vlapro_envs.memory.bank import ProceduralMemoryBank

    seen = list(seen_tasks) if seen_tasks is not None else None
    summary = Path(root) / "summary.json"
    if seen is None and summary.is_file():
        seen = json.loads(summary.read_text()).get("config", {}).get("seen_tasks")
    return [str(t) for t in (seen or ProceduralMemoryBank.load(Path(run) / "bank").tasks)]


def extractor_recipe(name: str, *, seed: int, epochs: int | None) -> dict[str, Any]:
    """What a fitted extractor row is trained by, as :func:`prepare_learned_extractors` trains a run's:
    ``"learned"``: ``{"epochs", "seed"}`` (:meth:`LearnedExtractor.fit
    <vlapro_envs.policies.learned_extractor.LearnedExtractor.fit>`'s other arguments at their defaults);
    ``"learned_tokens"``: ``{"config"}``, the :class:`~vlapro_envs.policies.token_extractor.TokenExtractorConfig`
    at its defaults seeded by ``seed`` (its own epochs; ``epochs`` unused). JSON-ready.

    Example:
        >>> extractor_recipe("learned", seed=3, epochs=30)
        {'epochs': 30, 'seed': 3}
    """
    from .methods import LEARNED_EXTRACTORS

    if name not in LEARNED_EXTRACTORS:
        raise EvalError("extractor", name, f"must be a fitted extractor row {list(LEARNED_EXTRACTORS)}")
    from vlapro_envs.errors import check_int

    seed = check_int(f"{name} extractor seed", seed, low=0, error=EvalError)
    if name == "learned_tokens":
        from vlapro_envs.policies.token_extractor import TokenExtractorConfig

        return {"config": TokenExtractorConfig(seed=seed).to_dict()}
    return {"epochs": check_int(f"{name} extractor epochs", epochs, low=1, error=EvalError), "seed": seed}


def saved_recipe(name: str, ext: Any) -> dict[str, Any]:
    """The recipe (:func:`extractor_recipe`'s form) a fitted extractor of row ``name`` records it was trained by."""
    if name == "learned_tokens":
        return {"config": ext.config.to_dict()}
    fit = ext.config.get("fit", {})
    return {"epochs": fit.get("epochs"), "seed": fit.get("seed")}


def recipe_epochs(recipe: dict[str, Any]) -> int:
    """The epochs a recipe (:func:`extractor_recipe`) trains for."""
    return int(recipe["config"]["epochs"] if "config" in recipe else recipe["epochs"])


def fit_or_reuse_extractor(name: str, path: Path | None, embedder: Any, recipe: dict[str, Any],
                           episodes: Callable[[], list[Any]], *, reuse: bool = True,
                           progress: bool = False) -> tuple[Any, dict[str, Any]]:
    """The extractor of row ``name`` trained by ``recipe`` (:func:`extractor_recipe`): the one saved at ``path``
    when it loads and records that recipe (and ``reuse``), else fitted on ``episodes()`` (the demos, read only
    when a fit is due) and saved at ``path`` (its own format, ``extractor.json`` + ``model.safetensors``,
    atomically; ``None``: not saved). The one fit of a fitted row: :func:`prepare_learned_extractors` (a run's)
    and :func:`vlapro_envs.experiments.loto.train_loto_extractor` (a run's without one seen task) both call it.
    Returns the extractor and ``{"reused", "epochs"}`` (and ``"fit_wall_s"`` after a fit)."""
    from vlapro_envs.policies.extractors import ExtractorFormatError
    from vlapro_envs.policies.learned_extractor import LearnedExtractor
    from vlapro_envs.policies.token_extractor import TokenExtractor, TokenExtractorConfig

    cls = TokenExtractor if name == "learned_tokens" else LearnedExtractor
    if reuse and path is not None and path.is_dir():
        try:
            ext = cls.load(path, embedder)
            if saved_recipe(name, ext) == recipe:
                return ext, {"reused": True, "epochs": recipe_epochs(recipe)}
        except ExtractorFormatError:
            pass
    t0 = time.perf_counter()
    eps = episodes()
    if name == "learned_tokens":
        ext = TokenExtractor.fit(eps, embedder, TokenExtractorConfig.from_dict(recipe["config"]), progress=progress)
    else:
        ext = LearnedExtractor.fit(eps, embedder, epochs=recipe["epochs"], seed=recipe["seed"], progress=progress)
    if path is not None:
        ext.save(path)
    return ext, {"reused": False, "epochs": recipe_epochs(recipe), "fit_wall_s": time.perf_counter() - t0}


def prepare_learned_extractors(root: str | Path, runs: Sequence[tuple[int, str | Path]], *, epochs: int,
                               embedder: str = "minilm", progress: bool = False,
                               extractors: Sequence[str] = ("learned",), seen_tasks: Sequence[str] | None = None,
                               datasets: str | Path | None = None) -> dict[int, dict[str, Any]]:
    """Fit (or reuse) each run's fitted extractors, seeded by its training seed.

    ``extractors``: rows of :data:`~vlapro_envs.experiments.methods.LEARNED_EXTRACTORS`. ``"learned"``:
    the :class:`~vlapro_envs.policies.learned_extractor.LearnedExtractor` (``epochs`` epochs), saved as
    ``<run>/learned_extractor``; ``"learned_tokens"``: the
    :class:`~vlapro_envs.policies.token_extractor.TokenExtractor` (its config's defaults, seeded by the
    training seed), saved as ``<run>/learned_tokens_extractor``. Trained on the seen demonstrations the
    pipeline recorded; a saved one is reused when its epochs and seed match (:func:`fit_or_reuse_extractor`).
    Returns, per seed, the learned row's entry (as before) and, when fitted, ``"learned_tokens"``: the token row's.
    ``seen_tasks`` / ``datasets``: the seen tasks and their demos' folder, for runs not built yet (by
    default read from ``root/summary.json``, else the run's bank: :func:`seen_task_list`).
    """
    from .embedders import resolve_embedder
    from .methods import LEARNED_EXTRACTORS

    unknown = [e for e in extractors if e not in LEARNED_EXTRACTORS]
    if unknown:
        raise EvalError("extractors", unknown, f"must be fitted extractor rows {list(LEARNED_EXTRACTORS)}")
    emb = resolve_embedder(embedder)
    root = Path(root)
    info: dict[int, dict[str, Any]] = {}
    for seed, run in runs:
        eps: list[Any] = []

        def seen_episodes() -> list[Any]:  # read once per run, when a first fit is due
            if not eps:
                eps.extend(_seen_episodes(root, seen_task_list(root, run, seen_tasks), datasets))
            return eps

        entry: dict[str, Any] = {}
        for name in extractors:
            recipe = extractor_recipe(name, seed=seed, epochs=epochs)
            _, entry[name] = fit_or_reuse_extractor(name, Path(run) / LEARNED_EXTRACTORS[name], emb, recipe,
                                                    seen_episodes, progress=progress)
        info[seed] = {**entry.get("learned", {}), **({"learned_tokens": entry["learned_tokens"]} if "learned_tokens" in entry else {})}
    return info


def _fitted_extractors(c: Any) -> list[str]:
    """The fitted extractor rows (:data:`~vlapro_envs.experiments.methods.LEARNED_EXTRACTORS`) ``c``'s vlapro rows use."""
    from .methods import LEARNED_EXTRACTORS

    used = {m.extractor for m in c.methods if m.kind == "vlapro"}
    return [e for e in LEARNED_EXTRACTORS if e in used]


def extractor_accuracy(root: str | Path, runs: Sequence[tuple[int, str | Path]], tasks: Sequence[str], *,
                       embedder: str = "minilm", episodes: int = 5, seed: int = 2000, chunk_len: int = 8,
                       progress: bool = False, extractor: str = "learned", workers: int = 1) -> dict[str, Any]:
    """Per-field accuracy of each run's fitted ``extractor`` (a row of
    :data:`~vlapro_envs.experiments.methods.LEARNED_EXTRACTORS`) on unseen tasks, along their own expert's demos.

    The demos (``episodes`` per task from ``seed``, recorded once under ``root/datasets-unseen-eval``)
    are used for this measurement only, never for training; one query per ``chunk_len`` steps,
    history from the extractor's own predictions (``workers``: processes recording the demos).
    Returns ``{task: {field: mean accuracy}}``.
    """
    from .demos import dataset_path, load_demos, record_split
    from .embedders import resolve_embedder
    from .methods import load_learned_extractor

    emb = resolve_embedder(embedder)
    data = Path(root) / "datasets-unseen-eval"
    out: dict[str, Any] = {}
    exts = {s: load_learned_extractor(extractor, run, emb) for s, run in runs}
    missing = [t for t in tasks if not dataset_path(t, data).exists()]
    if missing:
        record_split(tasks=missing, n_episodes=episodes, root=data, seed=seed, progress=progress, workers=workers)
    for t in tasks:
        demos = load_demos(t, root=data)
        per = [{"train_seed": s, **ext.evaluate(demos, chunk_len=chunk_len)} for s, ext in exts.items()]
        keys = [k for k in per[0] if k not in ("train_seed", "n")]
        out[t] = {**{k: float(np.mean([p[k] for p in per])) for k in keys}, "n": per[0]["n"], "per_seed": per}
    return out


@contextmanager
def fit_beside(active: bool, *args: Any, timeout: float = 3600.0,
               **kwargs: Any) -> Iterator[Callable[[], dict[int, dict[str, Any]]]]:
    """:func:`prepare_learned_extractors` ``(*args, **kwargs)`` in one process (forked on Linux,
    :data:`.units.FORK`) while the block runs
    (``active``; else in this process when asked): yields a function that returns its result.

    :func:`~vlapro_envs.experiments.evaluation.run_eval` fits beside a fresh build, whose backbone and
    base LoRA leave the second core mostly idle; the fit reads only the seen demos, runs on one thread
    as in this process, and saves the same files (tested against the serial fit). Its error is raised
    in the caller; a fit not done ``timeout`` seconds after the call (the engine's job timeout) is
    killed and raises :class:`EvalError`, and so is one the block leaves without asking for.
    """
    if not active:
        yield lambda: prepare_learned_extractors(*args, **kwargs)
        return
    import multiprocessing as mp

    from .units import FORK

    ctx = mp.get_context(FORK)
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_fit_unit, args=(send, args, kwargs), daemon=True)
    start = time.monotonic()
    proc.start()
    send.close()

    def result() -> dict[int, dict[str, Any]]:
        if not recv.poll(max(0.0, timeout - (time.monotonic() - start))):
            raise EvalError("learned extractor fit", f"{timeout:.0f} s", "did not finish in its time; it was stopped")
        try:
            ok, value = recv.recv()
        except EOFError:
            raise EvalError("learned extractor fit", proc.exitcode, "its process died before it answered") from None
        if not ok:
            raise value
        return value

    try:
        yield result
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join()
        recv.close()


def _fit_unit(send: Any, args: tuple, kwargs: dict[str, Any]) -> None:
    import torch

    torch.set_num_threads(1)  # first: a forked worker must not use the parent's thread pool; and as run_eval fits
    try:
        send.send((True, prepare_learned_extractors(*args, **kwargs)))
    except BaseException as exc:  # noqa: BLE001 - the caller raises it
        send.send((False, exc))
    finally:
        send.close()
