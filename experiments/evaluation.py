"""VLA-Pro's table 1 on the suite: every method on unseen tasks, on the one rollout engine.

``vlapro eval`` calls :func:`run_eval`: it builds (or reuses) one run of
:func:`vlapro_envs.experiments.pipeline.build` per training seed, fits the learned extractor of
each run if a learned row is asked for, turns :class:`EvalConfig` into one engine
:class:`~vlapro_envs.experiments.engine.Job` per (method, task, training seed) over the fixed
evaluation seeds ``eval_seed .. eval_seed + trials - 1``, runs them on the chosen backend
(local processes or Ray; checkpointed under ``<root>/eval/checkpoint`` so an interrupted run resumes),
and reports with rliable (:mod:`.stats`, :mod:`.report`). The rows
(:mod:`vlapro_envs.experiments.methods` says what each one runs) are typed
:class:`~vlapro_envs.experiments.engine.Method` values: ``base``, ``vlapro[oracle|learned,k=K]``,
``source_lora``, ``reconditioned`` and ``source_expert``; :func:`table1_methods` builds them from
``--methods``, ``--extractors`` and ``--k``.

Retrieval (VLA-Pro fig. 7a): over every chunk boundary of every ``vlapro`` episode, the MRR of
the declared source in the bank's eq. 4 ranking of the query, its top-1 rate, and the most
frequent top-1 memory per task (where retrieval goes instead).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError, VLAProError, check_int

from .engine import DEFAULT_K, EpisodeRecord, Job, Method, make_backend, run_jobs

__all__ = [
    "EvalError",
    "EvalConfig",
    "TABLE1_KINDS",
    "ROW_KINDS",
    "ABLATION_BUILD",
    "table1_methods",
    "QUICK_METHODS",
    "FULL_TASKS",
    "QUICK_TASKS",
    "LABELS",
    "table1_jobs",
    "prepare_learned_extractors",
    "summarize",
    "retrieval_summary",
    "format_markdown",
    "run_eval",
    "extractor_accuracy",
]

TABLE1_KINDS = ("base", "vlapro", "source_lora", "reconditioned", "source_expert")
"""The engine method kinds of table 1's rows."""
ROW_KINDS = ("base", "vlapro", "gated", "dropout", "source_lora", "reconditioned", "source_expert")
"""What ``--methods`` names: the kinds, plus ``gated`` (``vlapro`` at k=2 with the gate fitted leave
one task out on seen tasks, :mod:`.gating`, per extractor) and ``dropout`` (oracle ``vlapro`` at
k=2 on a second build whose LoRAs were trained with instruction dropout, the ablation row)."""
ABLATION_BUILD = "dropout"
"""``Method.params`` ``build`` value of the dropout-ablation row; its runs live in ``<root>/dropout/``."""
FULL_TASKS = ("block-place-behind", "block-place-left", "block-place-right", "block-push-behind",
              "pick-out-of-hole", "pick-place-wall", "push-wall", "soccer", "plate-slide-back-side")
"""The 4 biased relational unseen tasks and the 5 unseen tasks whose source is in the quick seen set."""
QUICK_TASKS = FULL_TASKS[:4]

LABELS = {
    "base": "the base policy (backbone + base LoRA) on the task's instruction",
    "source_lora": "the declared source task's LoRA, every chunk (no retrieval)",
    "reconditioned": "the base on the top-1 retrieved task's instruction, no adapter",
    "source_expert": "the declared source's scripted expert (transfer ceiling)",
}


def label(m: Method) -> str:
    if m.kind == "vlapro":
        return (f"VLA-Pro: {m.extractor} procedural state, top-{m.k} memories fused (eq. 4-6) per chunk"
                + (f", gate {m.gate} (base where retrieval is unsure; fitted on seen tasks only)" if m.gate else "")
                + (", memories trained with instruction dropout (0.3 base, 0.5 task; ablation)"
                   if m.param("build") == ABLATION_BUILD else ""))
    return LABELS.get(m.kind, m.kind)


class EvalError(ConfigError):
    """An evaluation argument that cannot be used (``field``, ``value``, what is allowed)."""


def table1_methods(kinds: Sequence[str] = ROW_KINDS, *, extractors: Sequence[str] = ("oracle", "learned"),
                   ks: Sequence[int] = (1, 2, 3), gates: Sequence[str | None] = (None,),
                   k: int = DEFAULT_K) -> tuple[Method, ...]:
    """The rows for ``kinds`` (:data:`ROW_KINDS`); ``vlapro`` expands to every (extractor, k in
    ``ks``, gate), ``gated`` to each extractor at ``k`` with its leave-one-task-out gate and
    ``dropout`` to the oracle at ``k`` on the dropout-ablation build.

    Example:
        >>> [m.name for m in table1_methods(("base", "vlapro", "gated", "dropout"), extractors=("oracle",), ks=(1, 2))]
        ['base', 'vlapro[oracle,k=1]', 'vlapro[oracle,k=2]', 'vlapro[oracle,k=2,gate=loto-oracle-k2]', 'vlapro[oracle,k=2,build=dropout]']
    """
    from .gating import gate_name

    out: list[Method] = []
    for kind in kinds:
        if kind not in ROW_KINDS:
            raise EvalError("methods", kind, f"must be among {list(ROW_KINDS)}")
        if kind == "vlapro":
            out += [Method("vlapro", extractor=e, k=int(kk), gate=g) for e in extractors for kk in ks for g in gates]
        elif kind == "gated":
            out += [Method("vlapro", extractor=e, k=int(k), gate=gate_name(e, k)) for e in extractors]
        elif kind == "dropout":
            out.append(Method("vlapro", extractor="oracle", k=int(k), params=(("build", ABLATION_BUILD),)))
        else:
            out.append(Method(kind))
    return tuple(out)


QUICK_METHODS = table1_methods(TABLE1_KINDS, ks=(DEFAULT_K,))
"""The quick preset's rows: every kind at k=2, without the gated and dropout rows (they need
seen-task rollouts and a second build; add them with ``--methods``)."""


@dataclass(frozen=True)
class EvalConfig:
    """What :func:`run_eval` measures.

    Args:
        tasks: unseen tasks with a declared source in the bank.
        methods: the rows (:class:`Method` values; :func:`table1_methods`).
        track: ``"open"`` (every catalog family; sources from the catalog) or a track of
            :mod:`vlapro_envs.tracks` (``"paper"``: VLA-Pro's protocol; sources from the track).
            Tracks are reported side by side, never pooled.
        trials: episodes per task, method and training seed (paper table 1: 30).
        eval_seed: first evaluation seed; seeds are ``eval_seed .. eval_seed + trials - 1``.
        max_steps: episode limit (Meta-World: 500).
        learned_epochs: epochs of the learned extractor.
        bootstrap: bootstrap draws for the CIs.
        gate_trials: episodes per seen task of the gate-fitting rollouts (gated rows only, :mod:`.gating`).
        gate_seed: their first episode seed (disjoint from the demos' and the evaluation's).
    """

    tasks: tuple[str, ...] = FULL_TASKS
    methods: tuple[Method, ...] = table1_methods()
    track: str = "open"
    trials: int = 30
    eval_seed: int = 1000
    max_steps: int = 500
    learned_epochs: int = 30
    bootstrap: int = 2000
    gate_trials: int = 10
    gate_seed: int = 2000

    def __post_init__(self) -> None:
        from ..catalog import get_task

        for name in ("tasks", "methods"):
            v = getattr(self, name)
            if isinstance(v, str) or not v:
                raise EvalError(f"EvalConfig.{name}", v, "must be a non-empty list")
            object.__setattr__(self, name, tuple(v))
        for m in self.methods:
            if not isinstance(m, Method) or m.kind not in TABLE1_KINDS:
                raise EvalError("EvalConfig.methods", m, f"must be Method values of kinds {list(TABLE1_KINDS)} "
                                "(see table1_methods)")
        names = [m.name for m in self.methods]
        if len(set(names)) != len(names):
            raise EvalError("EvalConfig.methods", names, "must not repeat a row")
        if self.track != "open":
            from ..tracks import list_tracks

            tracks = list_tracks()
            if self.track not in tracks:
                raise EvalError("EvalConfig.track", self.track, f"must be 'open' or one of {sorted(tracks)}")
        for t in self.tasks:
            try:
                spec = get_task(t)
            except (KeyError, VLAProError):
                raise EvalError("EvalConfig.tasks", t, "must be catalog task names (see `vlapro tasks --split unseen`)") from None
            if self.track == "open" and (spec.split != "unseen" or not spec.source_task):
                raise EvalError("EvalConfig.tasks", t, f"is a {spec.split} task; evaluation runs unseen tasks with a declared source")
            if self.track != "open" and t not in tracks[self.track].unseen_tasks:
                raise EvalError("EvalConfig.tasks", t, f"is not an unseen task of track {self.track!r} "
                                f"({list(tracks[self.track].unseen_tasks)})")
        for name, low in (("trials", 1), ("max_steps", 1), ("learned_epochs", 1), ("bootstrap", 10), ("eval_seed", 0),
                          ("gate_trials", 1), ("gate_seed", 0)):
            check_int(f"EvalConfig.{name}", getattr(self, name), low=low, error=EvalError)

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(range(self.eval_seed, self.eval_seed + self.trials))

    @property
    def sources(self) -> dict[str, str]:
        """Each task's declared source memory on this config's track."""
        if self.track == "open":
            from ..catalog import get_task

            return {t: get_task(t).source_task for t in self.tasks}
        from ..tracks import get_track

        tr = get_track(self.track)
        return {t: tr.source_of(t) for t in self.tasks}

    @property
    def needs_learned(self) -> bool:
        return any(m.kind == "vlapro" and m.extractor == "learned" for m in self.methods)

    @property
    def fitted_gates(self) -> tuple[tuple[str, int], ...]:
        """``(extractor, k)`` of each row whose gate :func:`run_eval` fits (named by :func:`.gating.gate_name`)."""
        from .gating import gate_name

        return tuple(dict.fromkeys((m.extractor, m.k) for m in self.methods
                                   if m.kind == "vlapro" and m.gate == gate_name(m.extractor, m.k)))

    @property
    def needs_ablation(self) -> bool:
        return any(m.param("build") == ABLATION_BUILD for m in self.methods)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["tasks"], d["methods"], d["eval_seeds"] = list(self.tasks), [m.name for m in self.methods], list(self.seeds)
        return d


def table1_jobs(config: EvalConfig, runs: Sequence[tuple[int, str | Path]], *, embedder: str = "minilm",
                ablation_runs: Sequence[tuple[int, str | Path]] = ()) -> list[Job]:
    """One job per (method, task, training seed); ``source_expert`` once per task (it does not train).

    The dropout-ablation rows read ``ablation_runs`` (the same training seeds, built with
    instruction dropout) instead of ``runs``.
    """
    jobs = []
    sources = config.sources
    if config.needs_ablation and not ablation_runs:
        raise EvalError("ablation_runs", [], "the dropout-ablation rows need the runs of the dropout build")
    for t in config.tasks:
        for m in config.methods:
            if m.kind == "source_expert":
                jobs.append(Job(m, t, config.seeds, None, None, config.max_steps, options=(("source", sources[t]),)))
                continue
            for seed, run in (ablation_runs if m.param("build") == ABLATION_BUILD else runs):
                jobs.append(Job(m, t, config.seeds, seed, str(Path(run).resolve()), config.max_steps,
                                options=(("embedder", embedder), ("source", sources[t]))))
    return jobs


# -- the learned extractor ---------------------------------------------------------------------------


def _seen_episodes(root: Path, tasks: Sequence[str]) -> list[Any]:
    from .demos import dataset_path, load_demos

    summary = root / "summary.json"
    datasets = None
    if summary.is_file():
        datasets = json.loads(summary.read_text()).get("stages", {}).get("demos", {}).get("datasets")
    cands = ([Path(datasets)] if datasets else []) + [root / "datasets-quick", root / "datasets"]
    for d in cands:
        if all(dataset_path(t, d).exists() for t in tasks):
            return [e for t in tasks for e in load_demos(t, root=d)]
    raise EvalError("root", str(root), f"holds no demonstrations of {list(tasks)} (looked in datasets-quick/, datasets/)")


def prepare_learned_extractors(root: str | Path, runs: Sequence[tuple[int, str | Path]], *, epochs: int,
                               embedder: str = "minilm", progress: bool = False) -> dict[int, dict[str, Any]]:
    """Fit (or reuse) each run's :class:`~vlapro_envs.policies.extractors.LearnedExtractor`, seeded by its training seed.

    Trained on the seen demonstrations the pipeline recorded, saved as ``<run>/learned_extractor``;
    a saved one is reused when its epochs and seed match.
    """
    from vlapro_envs.memory.bank import ProceduralMemoryBank
    from vlapro_envs.policies.extractors import ExtractorFormatError, LearnedExtractor

    from .embedders import resolve_embedder

    emb = resolve_embedder(embedder)
    root = Path(root)
    info: dict[int, dict[str, Any]] = {}
    for seed, run in runs:
        path = Path(run) / "learned_extractor"
        if path.is_dir():
            try:
                ext = LearnedExtractor.load(path, emb)
                fit = ext.config.get("fit", {})
                if fit.get("epochs") == epochs and fit.get("seed") == seed:
                    info[seed] = {"reused": True, "epochs": epochs}
                    continue
            except ExtractorFormatError:
                pass
        t0 = time.perf_counter()
        summary = root / "summary.json"
        seen = json.loads(summary.read_text()).get("config", {}).get("seen_tasks") if summary.is_file() else None
        seen = seen or ProceduralMemoryBank.load(Path(run) / "bank").tasks
        eps = _seen_episodes(root, seen)
        ext = LearnedExtractor.fit(eps, emb, epochs=epochs, seed=seed, progress=progress)
        ext.save(path)
        info[seed] = {"reused": False, "epochs": epochs, "fit_wall_s": time.perf_counter() - t0}
    return info


# -- summary -------------------------------------------------------------------------------------------


def retrieval_summary(records: Sequence[EpisodeRecord], sources: Mapping[str, str]) -> dict[str, Any]:
    """Per ``vlapro`` row and task: MRR / top-1 rate of the declared source, the most frequent top-1 memory."""
    out: dict[str, Any] = {}
    for r in records:
        if not r.method.startswith("vlapro["):
            continue
        q = r.extra.get("queries", [])
        cell = out.setdefault(r.method, {}).setdefault(r.task, {"ranks": [], "top1": Counter(), "gated": 0})
        for key, tops, weights, rank, gated, *_ in q:
            cell["ranks"].append(rank)
            cell["top1"][tops[0] if tops else "(none)"] += 1
            cell["gated"] += int(gated)
    for m, per in out.items():
        for t, c in list(per.items()):
            src = sources[t]
            ranks = c["ranks"]
            top = c["top1"].most_common(3)
            per[t] = {"source": src, "boundaries": len(ranks),
                      "mrr": float(np.mean([1.0 / x if x else 0.0 for x in ranks])) if ranks else float("nan"),
                      "source_top1": float(np.mean([x == 1 for x in ranks])) if ranks else float("nan"),
                      "top1_memories": [[name, n / max(1, len(ranks))] for name, n in top],
                      "gated": c["gated"] / max(1, len(ranks))}
        out[m] = {"tasks": per, "mean_mrr": float(np.nanmean([v["mrr"] for v in per.values()]))}
    return out


def summarize(records: Sequence[EpisodeRecord], config: EvalConfig) -> dict[str, Any]:
    """rliable aggregates and per-task cells (:func:`.report.summarize_records`) plus retrieval."""
    from .report import summarize_records

    names = [m.name for m in config.methods]
    s = summarize_records(records, names, config.tasks, baseline="base", reps=config.bootstrap,
                          labels={m.name: label(m) for m in config.methods})
    s["retrieval"] = retrieval_summary(records, config.sources)
    if "reconditioned" in names:  # fusion against retrieval as re-conditioning alone (paired, same runs and tasks)
        from .stats import aggregate

        ref = np.asarray(s["scores"]["reconditioned"])
        rows = [m.name for m in config.methods if m.kind == "vlapro"]
        agg = aggregate({"reconditioned": ref, **{m: np.asarray(s["scores"][m]) for m in rows}},
                        baseline="reconditioned", reps=config.bootstrap)
        s["vs_reconditioned"] = {m: {k: agg[m][k] for k in ("diff_vs_base", "diff_ci95", "p_improve")} for m in rows}
    return s


def format_markdown(result: Mapping[str, Any]) -> str:
    """The run line, the aggregate and per-task tables, and the retrieval table."""
    from .report import format_markdown as fmt

    s = result["summary"]
    cfg = result["config"]
    notes = [f"{cfg['trials']} episodes per cell and training seed (eval seeds {cfg['eval_seeds'][0]}.."
             f"{cfg['eval_seeds'][-1]}), training seeds {result['training_seeds']}; {_run_line(result)}"]
    if len(result["training_seeds"]) == 1:
        notes.append("One training seed: rliable's CIs resample runs and collapse to the point; read the per-task "
                     "episode CIs.")
    text = fmt(s, notes=notes)
    if s.get("retrieval"):
        tasks = cfg["tasks"]
        text += ("\nRetrieval of the declared source at chunk boundaries (VLA-Pro fig. 7a): MRR / top-1 rate; "
                 "then the most frequent top-1 memory.\n\n| row | " + " | ".join(tasks) + " | mean MRR |\n|---|"
                 + "---|" * (len(tasks) + 1) + "\n")
        for m, v in s["retrieval"].items():
            cells = [f"{v['tasks'][t]['mrr']:.2f} / {v['tasks'][t]['source_top1']:.2f}" if t in v["tasks"] else "n/a"
                     for t in tasks]
            text += f"| {m} | " + " | ".join(cells) + f" | {v['mean_mrr']:.2f} |\n"
        text += "\n| row | task | source | top-1 memories (share of boundaries) |\n|---|---|---|---|\n"
        for m, v in s["retrieval"].items():
            for t in tasks:
                c = v["tasks"].get(t)
                if c:
                    tops = ", ".join(f"{n} {share:.0%}" for n, share in c["top1_memories"])
                    text += f"| {m} | {t} | {c['source']} | {tops} |\n"
    if s.get("vs_reconditioned"):
        text += ("\nFusion against re-conditioning (the base on the top-1 retrieved task's instruction, no adapter): "
                 "paired difference over (training seed, task), stratified bootstrap 95 % CI.\n\n"
                 "| row | minus reconditioned [95 % CI] | P(> reconditioned) |\n|---|---|---|\n")
        for m, v in s["vs_reconditioned"].items():
            text += (f"| {m} | {v['diff_vs_base']:+.2f} [{v['diff_ci95'][0]:+.2f}, {v['diff_ci95'][1]:+.2f}] "
                     f"| {v['p_improve']:.2f} |\n")
    if result.get("gates"):
        text += ("\nRetrieval gates, fitted on seen tasks only (each task's own memory left out of the bank) and frozen "
                 "before the unseen episodes: the gate opens iff top-1 score >= min score and top-1/top-2 margin >= "
                 "min margin (and, where required, the actions agree). Gain: chunk-summed success over the base on "
                 "seen tasks; leave-one-task-out is the gain on each task under the gate fitted without it.\n\n"
                 "| gate | training seed | min score | min margin | action agreement | LOTO gain | always-open gain "
                 "| seen chunks |\n|---|---|---|---|---|---|---|---|\n")
        fmt_t = lambda v: "none" if v is None else f"{v:.3f}"  # noqa: E731
        for name, g in result["gates"].items():
            for seed, d in g["gates"].items():
                r = d.get("report", {})
                text += (f"| {name} | {seed} | {fmt_t(d['min_score'])} | {fmt_t(d['min_margin'])} | "
                         f"{'required' if d['require_action_agreement'] else 'no'} | {r.get('loto_gain', float('nan')):.1f} | "
                         f"{r.get('always_open_gain', float('nan')):.1f} | {r.get('samples', 0)} |\n")
    if s.get("extraction"):
        from vlapro_envs.schema import SCORED_FIELDS

        text += ("\nLearned extractor on the unseen tasks (per-field accuracy at chunk boundaries along the task's own "
                 "expert demos, never trained on; mean over training seeds).\n\n| task | "
                 + " | ".join(SCORED_FIELDS) + " | all four |\n|---|" + "---|" * (len(SCORED_FIELDS) + 1) + "\n")
        for t, v in s["extraction"].items():
            text += f"| {t} | " + " | ".join(f"{v[f]:.2f}" for f in SCORED_FIELDS) + f" | {v['all']:.2f} |\n"
    return text


def _run_line(result: Mapping[str, Any]) -> str:
    w = result.get("wall_s", {})
    ck = result.get("engine", {})
    resumed = f", {ck.get('resumed')} of {ck.get('jobs')} jobs resumed from checkpoints" if ck.get("resumed") else ""
    build = "runs reused" if w.get("build") is None else f"build {w['build']:.0f} s"
    return (f"wall time {w.get('total', 0):.0f} s ({build}, eval {w.get('eval', 0):.0f} s"
            f"{resumed}) on backend {ck.get('backend')} with {result.get('workers')} workers; max "
            f"{result['config']['max_steps']} steps; sources: "
            + ", ".join(f"{t} <- {s}" for t, s in result.get("sources", {}).items()) + ".")


# -- the whole job ----------------------------------------------------------------------------------------


def _complete(run: Path) -> bool:
    return (run / "policy").is_dir() and (run / "bank" / "bank.json").is_file()


def run_eval(
    root: str | Path,
    *,
    seeds: Sequence[int] = (0,),
    quick: bool = False,
    config: EvalConfig | None = None,
    build_config: Any = None,
    embedder: Any = None,
    instruction_embedder: str = "minilm",
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    reuse: bool = True,
    out: str | Path | None = None,
    name: str = "vlapro_table1",
    plots: bool = True,
    progress: bool = True,
    command: str = "",
    fresh: bool = False,
    full_records: bool = False,
) -> dict[str, Any]:
    """Build the runs of ``seeds`` under ``root`` (reusing complete ``seed_<s>`` folders with
    ``reuse``), evaluate them with ``config`` on ``backend`` and write ``<name>.{json,md}`` and the
    PNGs to ``out`` (default ``root/eval``). Returns the JSON-ready result.

    ``instruction_embedder`` is a name (``"minilm"``, ``"hash"`` or ``"module:attribute"``, see
    :mod:`.embedders`) so every worker builds the same one. Resumable: each finished job is
    checkpointed under ``<root>/eval/checkpoint/`` (whatever ``out`` is); ``fresh`` re-runs all.
    The written JSON holds every episode's outcome; ``full_records`` keeps their per-chunk
    retrieval logs too (the returned result always has them).
    """
    from .embedders import resolve_embedder
    from .pipeline import build

    if config is None:
        config = EvalConfig(tasks=QUICK_TASKS, methods=QUICK_METHODS, trials=10) if quick else EvalConfig()
    if build_config is None and config.track != "open":
        from .pipeline import PipelineConfig

        build_config = PipelineConfig.for_track(config.track, quick=quick)
    if not isinstance(config, EvalConfig):
        raise EvalError("config", config, "must be an EvalConfig")
    if isinstance(seeds, (int, str)) or not seeds:
        raise EvalError("seeds", seeds, "must be a non-empty list of ints >= 0")
    for s in seeds:
        check_int("seeds", s, low=0, error=EvalError)
    backend_obj = make_backend(backend, workers=workers, address=address)
    root = Path(root).expanduser()
    t0 = time.perf_counter()
    todo = [s for s in seeds if not (reuse and _complete(root / f"seed_{s}"))]
    build_wall = None
    if todo:
        r = build(root, seeds=todo, quick=quick, config=build_config, embedder=embedder,
                  instruction_embedder=resolve_embedder(instruction_embedder), progress=progress)
        build_wall = r.summary["wall_s"]
    runs = [(s, root / f"seed_{s}") for s in seeds]
    import torch

    torch.set_num_threads(1)  # as in every engine worker: small nets, and the cores go to the rollouts
    learned = (prepare_learned_extractors(root, runs, epochs=config.learned_epochs, embedder=instruction_embedder,
                                          progress=progress) if config.needs_learned else {})
    ablation_runs: list[tuple[int, Path]] = []
    ablation_wall = None
    if config.needs_ablation:
        ablation_runs, ablation_wall = _ablation_runs(root, seeds, quick=quick, build_config=build_config, embedder=embedder,
                                                      instruction_embedder=instruction_embedder, reuse=reuse,
                                                      progress=progress)
    t_gates = time.perf_counter()
    gates = _fit_gates(root, runs, config, backend_obj, embedder=instruction_embedder, reuse=reuse and not fresh,
                       progress=progress) if config.fitted_gates else {}
    gates_wall = time.perf_counter() - t_gates if config.fitted_gates else None
    out = Path(out).expanduser() if out is not None else root / "eval"
    jobs = table1_jobs(config, runs, embedder=instruction_embedder, ablation_runs=ablation_runs)
    t_eval = time.perf_counter()
    engine_stats: dict[str, Any] = {}
    records = run_jobs(jobs, backend_obj, checkpoint_dir=root / "eval" / "checkpoint", fresh=fresh, progress=progress,
                       desc="eval episodes", stats=engine_stats)
    eval_wall = time.perf_counter() - t_eval
    summary = summarize(records, config)
    if config.needs_learned:
        summary["extraction"] = extractor_accuracy(root, runs, config.tasks, embedder=instruction_embedder,
                                                   progress=progress)
    result = {
        "description": "VLA-Pro table 1 on vlapro-envs (vlapro_envs.experiments.evaluation)",
        "command": command,
        "quick": bool(quick),
        "config": config.to_dict(),
        "training_seeds": list(seeds),
        "built_seeds": todo,
        "track": config.track,
        "sources": config.sources,
        "ci": "rliable stratified bootstrap (runs = training seeds) for aggregates; two-level percentile "
              "bootstrap (training seeds, then episodes) per task",
        "wall_s": {"total": time.perf_counter() - t0, "build": build_wall, "ablation_build": ablation_wall,
                   "gates": gates_wall, "eval": eval_wall},
        "gates": gates,
        "workers": getattr(backend_obj, "workers", workers),
        "engine": engine_stats,
        "learned_extractor": {str(k): v for k, v in learned.items()},
        "records": [r.to_dict() for r in records],
        "environment": _environment(),
    }
    result["summary"] = summary
    from .report import write_report

    extra = {k: v for k, v in result.items() if k != "summary"}
    if not full_records:  # the per-chunk retrieval logs stay in the checkpoints; the summary holds their analysis
        extra["records"] = [{**r, "extra": {k: v for k, v in r["extra"].items() if k != "queries"}} for r in extra["records"]]
        extra["records_note"] = "per-episode outcomes; the per-chunk retrieval logs are in <root>/eval/checkpoint"
    result["written"] = write_report(summary, out, name, title=f"VLA-Pro table 1 on vlapro-envs, {config.track} track",
                                     markdown=f"Command: `{command}`\n\n" + format_markdown(result),
                                     extra=extra, plots=plots)
    return result


def _ablation_runs(root: Path, seeds: Sequence[int], *, quick: bool, build_config: Any, embedder: Any,
                   instruction_embedder: str, reuse: bool, progress: bool) -> tuple[list[tuple[int, Path]], float | None]:
    """The dropout-ablation build under ``<root>/dropout`` (same seeds, same demos, instruction dropout on)."""
    from .embedders import resolve_embedder
    from .pipeline import DROPOUT_ABLATION, PipelineConfig, build, datasets_dir

    abl = root / ABLATION_BUILD
    todo = [s for s in seeds if not (reuse and _complete(abl / f"seed_{s}"))]
    wall = None
    if todo:
        base = build_config if build_config is not None else (PipelineConfig.quick() if quick else PipelineConfig())
        cfg = dataclasses.replace(base, instruction_dropout=DROPOUT_ABLATION)
        r = build(abl, seeds=todo, quick=quick, config=cfg, embedder=embedder, datasets=datasets_dir(root, quick),
                  instruction_embedder=resolve_embedder(instruction_embedder), progress=progress)
        wall = r.summary["wall_s"]
    return [(s, abl / f"seed_{s}") for s in seeds], wall


def _memory_tasks(run: Path) -> list[str]:
    """The tasks that hold a memory in a run's saved bank (its ``bank.json``; no adapter is loaded)."""
    return [e["task"] for e in json.loads((run / "bank" / "bank.json").read_text(encoding="utf-8"))["entries"]]


def _fit_gates(root: Path, runs: Sequence[tuple[int, Path]], config: EvalConfig, backend: Any, *, embedder: str,
               reuse: bool, progress: bool) -> dict[str, Any]:
    """Fit (or reuse) the leave-one-task-out gate of each gated row's (extractor, k), before any unseen episode."""
    from .engine import gate_path
    from .gating import fit_gates, gate_name

    from vlapro_envs.policies.gate import RetrievalGate

    out: dict[str, Any] = {}
    todo: dict[int, list[str]] = {}  # k -> extractors to fit: one rollout set per k, the base runs shared
    for extractor, k in config.fitted_gates:
        name = gate_name(extractor, k)
        if reuse and all(gate_path(run, name).is_file() for _, run in runs):
            out[name] = {"reused": True, "gates": {str(s): RetrievalGate.load(gate_path(run, name)).to_dict()
                                                   for s, run in runs}}
        else:
            todo.setdefault(k, []).append(extractor)
    tasks = _memory_tasks(Path(runs[0][1])) if todo else []
    for k, extractors in todo.items():
        rep = fit_gates(runs, tasks, extractors=extractors, k=k, trials=config.gate_trials, seed=config.gate_seed,
                        max_steps=config.max_steps, embedder=embedder, backend=backend,
                        checkpoint_dir=root / "eval" / "gate-checkpoint", progress=progress)
        for extractor in extractors:
            name = gate_name(extractor, k)
            out[name] = {"reused": False, "tasks": rep["tasks"], "seeds": rep["seeds"], "wall_s": rep["wall_s"],
                         "success": rep["success"], "gates": {s: g[name] for s, g in rep["gates"].items()}}
    return out


def extractor_accuracy(root: str | Path, runs: Sequence[tuple[int, str | Path]], tasks: Sequence[str], *,
                       embedder: str = "minilm", episodes: int = 5, seed: int = 2000, chunk_len: int = 8,
                       progress: bool = False) -> dict[str, Any]:
    """Per-field accuracy of each run's learned extractor on unseen tasks, along their own expert's demos.

    The demos (``episodes`` per task from ``seed``, recorded once under ``root/datasets-unseen-eval``)
    are used for this measurement only, never for training; one query per ``chunk_len`` steps,
    history from the extractor's own predictions. Returns ``{task: {field: mean accuracy}}``.
    """
    from vlapro_envs.policies.extractors import LearnedExtractor

    from .demos import dataset_path, load_demos, record_demos
    from .embedders import resolve_embedder

    emb = resolve_embedder(embedder)
    data = Path(root) / "datasets-unseen-eval"
    out: dict[str, Any] = {}
    exts = {s: LearnedExtractor.load(Path(run) / "learned_extractor", emb) for s, run in runs}
    for t in tasks:
        if not dataset_path(t, data).exists():
            record_demos(t, n_episodes=episodes, root=data, seed=seed, progress=progress)
        demos = load_demos(t, root=data)
        per = [{"train_seed": s, **ext.evaluate(demos, chunk_len=chunk_len)} for s, ext in exts.items()]
        keys = [k for k in per[0] if k not in ("train_seed", "n")]
        out[t] = {**{k: float(np.mean([p[k] for p in per])) for k in keys}, "n": per[0]["n"], "per_seed": per}
    return out


def _environment() -> dict[str, Any]:
    import platform

    return {"python": platform.python_version(), "platform": platform.machine(), "cpus": os.cpu_count()}
