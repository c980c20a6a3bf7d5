"""VLA-Pro's table 1 on the suite: every method on unseen tasks, on the one rollout engine.

``vlapro eval`` parses its flags into one :class:`~.eval_config.EvalConfig` (every setting, the
``quick`` preset resolved there once) and calls :func:`run_eval`, which reads only that config:
it builds (or reuses) one run of :func:`vlapro_envs.experiments.pipeline.build` per training seed
(``config.train_seeds``), fits the learned extractor of each run if a learned row is asked for,
turns the config into one engine :class:`~vlapro_envs.experiments.engine.Job` per (method, task,
training seed) over the fixed episode seeds (``config.episode_seeds``: ``eval_seed .. eval_seed +
trials - 1``), runs them on the chosen backend
(local processes or Ray; checkpointed under ``<root>/eval/checkpoint`` so an interrupted run resumes),
and reports with rliable (:mod:`.stats`, :mod:`.report`). The rows
(:mod:`vlapro_envs.experiments.methods` says what each one runs) are typed
:class:`~vlapro_envs.experiments.engine.Method` values: ``base``, ``vlapro[oracle|learned,k=K]``,
``source_lora``, ``reconditioned`` and ``source_expert``; :func:`table1_methods` builds them from
``--methods``, ``--extractors`` and ``--k``.

Retrieval (VLA-Pro fig. 7a): over every chunk boundary of every ``vlapro`` episode, the MRR of
the declared source in the bank's eq. 4 ranking of the query, its top-1 rate, and the most
frequent top-1 memory per task (where retrieval goes instead). Similarity vs. gain (VLA-Pro
fig. 7b, :func:`similarity_gain`): per ``vlapro`` row and task, the eq. 4 score of the memories it
fused against its success gain over the base, in the JSON, the Markdown and
``<name>_similarity_gain.png``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections import Counter
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .engine import EpisodeRecord, Job, Method, make_backend, run_jobs
from .extractor_fit import _fitted_extractors, extractor_accuracy, fit_beside, prepare_learned_extractors
from .methods import extractor_code_options
from .units import FORK
from .eval_config import (
    ABLATION_BUILD,
    ABLATION_TEMPERATURE,
    FULL_TASKS,
    PRESETS,
    QUICK_METHODS,
    QUICK_TASKS,
    ROW_KINDS,
    TABLE1_KINDS,
    EvalConfig,
    EvalError,
    EvalPreset,
    PERCEIVED_RUNS,
    table1_methods,
)

__all__ = [
    "EvalError",
    "EvalConfig",
    "EvalPreset",
    "PRESETS",
    "TABLE1_KINDS",
    "ROW_KINDS",
    "ABLATION_BUILD",
    "ABLATION_TEMPERATURE",
    "table1_methods",
    "QUICK_METHODS",
    "FULL_TASKS",
    "QUICK_TASKS",
    "LABELS",
    "TABLE1_DESCRIPTION",
    "table1_jobs",
    "prepare_learned_extractors",
    "summarize",
    "retrieval_summary",
    "similarity_gain",
    "similarity_gain_markdown",
    "similarity_rows",
    "vs_reconditioned",
    "format_markdown",
    "run_eval",
    "extractor_accuracy",
]

TABLE1_DESCRIPTION = "VLA-Pro table 1 on vlapro-envs (vlapro_envs.experiments.evaluation)"
"""A table-1 result's ``description`` (what :mod:`.merge` recognises a part by)."""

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
                   if m.param("build") == ABLATION_BUILD else "")
                + (f", eq. 6 softmax at temperature {m.param('temperature')} (ablation; the paper's is 1)"
                   if m.param("temperature") is not None else ""))
    return LABELS.get(m.kind, m.kind)


def table1_jobs(config: EvalConfig, runs: Sequence[tuple[int, str | Path]], *,
                ablation_runs: Sequence[tuple[int, str | Path]] = ()) -> list[Job]:
    """One job per (method, task, training seed); ``source_expert`` once per task (it does not train).

    Every job runs ``config.episode_seeds`` with ``config.instruction_embedder``. The
    dropout-ablation rows read ``ablation_runs`` (the same training seeds, built with instruction
    dropout) instead of ``runs``.
    """
    jobs = []
    embedder = config.instruction_embedder
    sources = config.sources
    if config.needs_ablation and not ablation_runs:
        raise EvalError("ablation_runs", [], "the dropout-ablation rows need the runs of the dropout build")
    for t in config.tasks:
        for m in config.methods:
            if m.kind == "source_expert":
                jobs.append(Job(m, t, config.episode_seeds, None, None, config.max_steps, options=(("source", sources[t]),)))
                continue
            for seed, run in (ablation_runs if m.param("build") == ABLATION_BUILD else runs):
                jobs.append(Job(m, t, config.episode_seeds, seed, str(Path(run).resolve()), config.max_steps,
                                env_kwargs=config.job_env_kwargs,
                                options=(("embedder", embedder), ("source", sources[t])) + config.job_perception
                                + (extractor_code_options(m.extractor) if m.kind == "vlapro" else ())))
    return jobs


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


def similarity_gain(records: Sequence[EpisodeRecord], summary: Mapping[str, Any]) -> dict[str, Any]:
    """VLA-Pro fig. 7b: per ``vlapro`` row and task, the retrieval similarity of the memories it fused against its gain.

    A chunk boundary's similarity is ``sum_j alpha_j s_j``: the retrieved memories' eq. 4 scores
    weighted by their eq. 6 weights (at k=1, the top-1's score), from the retrieval log's scores
    (:mod:`.methods`); boundaries where nothing was fused (gated, or nothing retrieved) are left
    out. A (row, task) point is the mean over its boundaries (every training seed and episode)
    against the gain, the row's mean success on the task minus the base's (``summary``'s
    per-task cells). Per row, Pearson's r over its tasks (``None`` under 3 tasks or a constant).
    Logs written before the scores were kept give no point. Returns ``{"points": [...],
    "rows": {row: {"tasks", "pearson_r"}}}``, both empty without a ``base`` row.
    """
    base = summary.get("baseline")
    cells = summary.get("cells", {})
    sims: dict[tuple[str, str], list[float]] = {}
    for r in records:
        if base is None or not r.method.startswith("vlapro[") or r.method not in cells:
            continue
        for q in r.extra.get("queries", []):
            if len(q) < 7 or q[4] or not q[1]:  # no scores logged, gated, or nothing retrieved
                continue
            sims.setdefault((r.method, r.task), []).append(float(np.dot(q[2], q[6])))
    points = [{"method": m, "task": t, "similarity": float(np.mean(v)), "boundaries": len(v),
               "gain": float(cells[m][t]["mean"] - cells[base][t]["mean"])}
              for (m, t), v in sims.items() if t in cells[m] and t in cells[base]]
    return similarity_rows(points, summary)


def similarity_rows(points: Sequence[Mapping[str, Any]], summary: Mapping[str, Any]) -> dict[str, Any]:
    """Fig. 7b's ``{"points", "rows"}`` from its (row, task) points: ordered as ``summary``'s rows and
    tasks, with each row's Pearson r of similarity against gain (``None`` under 3 tasks or a constant)."""
    points = sorted(points, key=lambda p: (summary["methods"].index(p["method"]), summary["tasks"].index(p["task"])))
    rows: dict[str, Any] = {}
    for m in dict.fromkeys(p["method"] for p in points):
        x = np.array([p["similarity"] for p in points if p["method"] == m])
        y = np.array([p["gain"] for p in points if p["method"] == m])
        r_xy = float(np.corrcoef(x, y)[0, 1]) if len(x) >= 3 and x.std() > 0 and y.std() > 0 else None
        rows[m] = {"tasks": len(x), "pearson_r": r_xy}
    return {"points": points, "rows": rows}


def similarity_gain_markdown(sg: Mapping[str, Any]) -> str:
    """Fig. 7b's numbers as Markdown: one line per (row, task), then each row's correlation."""
    text = ("\nSimilarity vs. gain (VLA-Pro fig. 7b): per row and task, the eq. 4 score of the memories fused at the "
            "chunk boundaries (eq. 6-weighted, mean over boundaries; gated ones left out) against the row's success "
            "minus the base's; figure `_similarity_gain.png`.\n\n| row | task | similarity | boundaries | gain |\n"
            "|---|---|---|---|---|\n")
    for p in sg["points"]:
        text += f"| {p['method']} | {p['task']} | {p['similarity']:.3f} | {p['boundaries']} | {p['gain']:+.2f} |\n"
    text += "\n| row | tasks | Pearson r (similarity, gain) |\n|---|---|---|\n"
    for m, v in sg["rows"].items():
        text += f"| {m} | {v['tasks']} | {'n/a' if v['pearson_r'] is None else format(v['pearson_r'], '+.2f')} |\n"
    return text


def summarize(records: Sequence[EpisodeRecord], config: EvalConfig) -> dict[str, Any]:
    """rliable aggregates and per-task cells (:func:`.report.summarize_records`) plus retrieval."""
    from .report import summarize_records

    names = [m.name for m in config.methods]
    s = summarize_records(records, names, config.tasks, baseline="base", reps=config.bootstrap,
                          labels={m.name: label(m) for m in config.methods})
    s["retrieval"] = retrieval_summary(records, config.sources)
    sg = similarity_gain(records, s)
    if sg["points"]:
        s["similarity_gain"] = sg
    if "reconditioned" in names:
        s["vs_reconditioned"] = vs_reconditioned(s, reps=config.bootstrap)
    return s


def vs_reconditioned(summary: Mapping[str, Any], *, reps: int) -> dict[str, Any]:
    """Fusion against retrieval as re-conditioning alone: each ``vlapro`` row of ``summary`` minus the
    ``reconditioned`` row, paired over (training seed, task), with rliable's stratified bootstrap CI."""
    from .stats import aggregate

    ref = np.asarray(summary["scores"]["reconditioned"])
    rows = [m for m in summary["methods"] if m.startswith("vlapro[")]
    agg = aggregate({"reconditioned": ref, **{m: np.asarray(summary["scores"][m]) for m in rows}},
                    baseline="reconditioned", reps=reps)
    return {m: {k: agg[m][k] for k in ("diff_vs_base", "diff_ci95", "p_improve")} for m in rows}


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
    if s.get("similarity_gain"):
        text += similarity_gain_markdown(s["similarity_gain"])
    if s.get("vs_reconditioned"):
        text += ("\nFusion against re-conditioning (the base on the top-1 retrieved task's instruction, no adapter): "
                 "paired difference over (training seed, task), stratified bootstrap 95 % CI.\n\n"
                 "| row | minus reconditioned [95 % CI] | P(> reconditioned) |\n|---|---|---|\n")
        for m, v in s["vs_reconditioned"].items():
            text += (f"| {m} | {v['diff_vs_base']:+.2f} [{v['diff_ci95'][0]:+.2f}, {v['diff_ci95'][1]:+.2f}] "
                     f"| {v['p_improve']:.2f} |\n")
    if result.get("gates"):
        text += gates_markdown(result["gates"])
    for key, what in (("extraction", "Learned extractor"), ("extraction_learned_tokens", "Token extractor (learned_tokens)")):
        if not s.get(key):
            continue
        from vlapro_envs.schema import SCORED_FIELDS

        text += (f"\n{what} on the unseen tasks (per-field accuracy at chunk boundaries along the task's own "
                 "expert demos, never trained on; mean over training seeds).\n\n| task | "
                 + " | ".join(SCORED_FIELDS) + " | all four |\n|---|" + "---|" * (len(SCORED_FIELDS) + 1) + "\n")
        for t, v in s[key].items():
            text += f"| {t} | " + " | ".join(f"{v[f]:.2f}" for f in SCORED_FIELDS) + f" | {v['all']:.2f} |\n"
    return text


def _former_gates_markdown(gates: Mapping[str, Any]) -> str:
    """The gates' table as reports of the former fit (episode gain per chunk, before ``gate_fit``) wrote it."""
    text = ("\nRetrieval gates, fitted on seen tasks only (each task's own memory left out of the bank) and frozen "
            "before the unseen episodes: the gate opens iff top-1 score >= min score and top-1/top-2 margin >= "
            "min margin (and, where required, the actions agree). Gain: chunk-summed success over the base on "
            "seen tasks; leave-one-task-out is the gain on each task under the gate fitted without it.\n\n"
            "| gate | training seed | min score | min margin | action agreement | LOTO gain | always-open gain "
            "| seen chunks |\n|---|---|---|---|---|---|---|---|\n")
    fmt_t = lambda v: "none" if v is None else f"{v:.3f}"  # noqa: E731
    for name, g in gates.items():
        for seed, d in g["gates"].items():
            r = d.get("report", {})
            text += (f"| {name} | {seed} | {fmt_t(d['min_score'])} | {fmt_t(d['min_margin'])} | "
                     f"{'required' if d['require_action_agreement'] else 'no'} | {r.get('loto_gain', float('nan')):.1f} | "
                     f"{r.get('always_open_gain', float('nan')):.1f} | {r.get('samples', 0)} |\n")
    return text


def gates_markdown(gates: Mapping[str, Any]) -> str:
    """The fitted gates' table: rule, fit, leave-one-task-out and always-open gains, samples; and their cost.

    Reports whose gates all come from the former fit (no ``report["fit"]``: the committed tables before
    :mod:`.gate_fit`) keep the table they were written with (:func:`_former_gates_markdown`)."""
    if not any(d.get("report", {}).get("fit") for g in gates.values() for d in g["gates"].values()):
        return _former_gates_markdown(gates)
    text = ("\nRetrieval gates, fitted on seen tasks only and frozen before the unseen episodes. `loto-*` "
            "(the gated rows, vlapro_envs.experiments.gate_fit): each seen task run on a base LoRA trained without it, "
            "its own memory left out of the bank, gain = per-chunk credit (the continuation's success from the chunk's "
            "saved state with the memories on for that chunk minus with the base on it); `episode-*` (the former fit, "
            "an ablation): the run's own base, each chunk credited with its episode's success minus the base's. "
            "Leave-one-task-out is the gain on each task under the gate fitted without it.\n\n"
            "| gate | training seed | rule | fit | LOTO gain | always-open gain | fit gain | samples (opened) |\n"
            "|---|---|---|---|---|---|---|---|\n")
    nan = float("nan")
    for name, g in gates.items():
        for seed, d in g["gates"].items():
            r = d.get("report", {})
            text += (f"| {name} | {seed} | {r.get('rule', '?')} | {r.get('fit', {}).get('method', 'episode-gain (old)')} "
                     f"| {r.get('loto_gain', nan):.1f} | {r.get('always_open_gain', nan):.1f} | {r.get('fit_gain', nan):.1f} "
                     f"| {r.get('samples', 0)} ({r.get('opened', '?')}) |\n")
    costs = [(n, g) for n, g in gates.items() if g.get("cost")]
    if costs:
        text += ("\nGate-fit cost (env steps): trunk = the always-open rollouts, continuations = both branches of "
                 "every credited chunk; chunk credits (success) above / at / below 0.\n\n| gate | training seed | episodes | "
                 "credited chunks | trunk steps | continuation steps | per trunk step | chunk credits +/0/- | "
                 "wall s (loto bases / rollouts) |\n|---|---|---|---|---|---|---|---|---|\n")
        for name, g in costs:
            w = g.get("wall_s", {})
            for method, per in g["cost"].items():
                for seed, c in per.items():
                    cc = c["credit"]["chunk"]
                    text += (f"| {name} | {seed} | {c['episodes']} | {c['chunks']} | {c['trunk_steps']} | "
                             f"{c['branch_steps']} | {c['overhead']:.2f} | {cc['+']}/{cc['0']}/{cc['-']} | "
                             f"{w.get('loto', nan):.0f} / {w.get('rollouts', nan):.0f} |\n")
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


def _build_workers(config: EvalConfig) -> int:
    """Processes of the build's independent units (demos, task LoRAs): ``config.workers``, at most this
    machine's cores (a Ray backend's workers may be elsewhere), all of them for ``None``."""
    cores = os.cpu_count() or 1
    return cores if config.workers is None else max(1, min(int(config.workers), cores))


def _complete(run: Path) -> bool:
    return (run / "policy").is_dir() and (run / "bank" / "bank.json").is_file()


def run_eval(root: str | Path, config: EvalConfig | None = None) -> dict[str, Any]:
    """Build the runs of ``config.train_seeds`` under ``root`` (reusing complete ``seed_<s>``
    folders with ``config.reuse``), evaluate them on ``config.backend`` and write
    ``<config.name>.{json,md}`` and the PNGs to ``config.out`` (default ``root/eval``). Returns the
    JSON-ready result.

    ``config`` (default ``EvalConfig()``, the full preset on the open track) holds every setting;
    nothing here decides one. Resumable: each finished job is checkpointed under
    ``<root>/eval/checkpoint/`` (whatever ``out`` is); ``config.fresh`` re-runs all. The written
    JSON holds every episode's outcome; ``config.full_records`` keeps their per-chunk retrieval
    logs too (the returned result always has them).
    """
    from .embedders import resolve_embedder
    from .pipeline import build, record_build_demos

    config = EvalConfig() if config is None else config
    if not isinstance(config, EvalConfig):
        raise EvalError("config", config, "must be an EvalConfig")
    c = config
    backend_obj = make_backend(c.backend, workers=c.workers, address=c.address,
                               **({} if c.job_timeout is None else {"job_timeout": c.job_timeout}))
    top = Path(root).expanduser()
    t0 = time.perf_counter()
    root, datasets, perceive_wall = top, top / c.preset.demos, None
    if c.train_on == "perceived":  # the pixel rows: runs of their own, trained on the demos the backbone perceived
        root, datasets, perceive_wall = _perceived_demos(top, c)
    todo = [s for s in c.train_seeds if not (c.reuse and _complete(root / f"seed_{s}"))]
    build_wall = None
    runs = [(s, root / f"seed_{s}") for s in c.train_seeds]
    fitted = _fitted_extractors(c)
    beside = bool(todo and fitted and FORK == "fork" and _build_workers(c) > 1)  # the fit beside a fresh build
    if beside and c.train_on == "state":  # the seen demos first (perceived ones are there already)
        record_build_demos(c.build_config, datasets, progress=c.progress, workers=_build_workers(c))
    with fit_beside(beside, root, runs, epochs=c.learned_epochs, embedder=c.instruction_embedder, progress=c.progress and not beside,
                    extractors=fitted, **({"seen_tasks": c.build_config.resolved()[0], "datasets": datasets} if beside else {})) as fit:
        if todo:
            r = build(root, train_seeds=todo, config=c.build_config, datasets=datasets, embedder=c.embedder,
                      instruction_embedder=resolve_embedder(c.instruction_embedder), progress=c.progress,
                      workers=_build_workers(c))
            build_wall = r.summary["wall_s"]
        _check_observation(root, c)
        import torch

        torch.set_num_threads(1)  # as in every engine worker: small nets, and the cores go to the rollouts
        learned = fit() if fitted else {}
    ablation_runs: list[tuple[int, Path]] = []
    ablation_wall = None
    if c.needs_ablation:
        ablation_runs, ablation_wall = _ablation_runs(root, c)
    t_gates = time.perf_counter()
    fits_gates = bool(c.fitted_gates or _ablation_gates(c))
    gates = _fit_gates(root, runs, c, backend_obj, fit=c.gate_fit) if fits_gates else {}
    gates_wall = time.perf_counter() - t_gates if fits_gates else None
    out = Path(c.out).expanduser() if c.out is not None else top / "eval"
    jobs = table1_jobs(c, runs, ablation_runs=ablation_runs)
    t_eval = time.perf_counter()
    engine_stats: dict[str, Any] = {}
    records = run_jobs(jobs, backend_obj, checkpoint_dir=top / "eval" / "checkpoint", fresh=c.fresh,
                       progress=c.progress, desc="eval episodes", stats=engine_stats)
    eval_wall = time.perf_counter() - t_eval
    summary = summarize(records, c)
    for name in fitted:  # "extraction": the learned row (as before); "extraction_learned_tokens": the token row
        summary["extraction" if name == "learned" else f"extraction_{name}"] = extractor_accuracy(
            root, runs, c.tasks, embedder=c.instruction_embedder, progress=c.progress, extractor=name,
            workers=_build_workers(c))
    result = {
        "description": TABLE1_DESCRIPTION,
        "command": c.command,
        "quick": c.quick,
        "config": c.to_dict(),
        "training_seeds": list(c.train_seeds),
        "built_seeds": todo,
        "track": c.track,
        "sources": c.sources,
        "ci": "rliable stratified bootstrap (runs = training seeds) for aggregates; two-level percentile "
              "bootstrap (training seeds, then episodes) per task",
        "wall_s": {"total": time.perf_counter() - t0, "perceive_demos": perceive_wall, "build": build_wall, "ablation_build": ablation_wall,
                   "gates": gates_wall, "eval": eval_wall},
        "gates": gates,
        "workers": getattr(backend_obj, "workers", c.workers),
        "engine": engine_stats,
        "learned_extractor": {str(k): v for k, v in learned.items()},
        "records": [r.to_dict() for r in records],
        "environment": _environment(),
    }
    result["summary"] = summary
    from .report import write_report

    extra = {k: v for k, v in result.items() if k != "summary"}
    if not c.full_records:  # the per-chunk retrieval logs stay in the checkpoints; the summary holds their analysis
        extra["records"] = [{**r, "extra": {k: v for k, v in r["extra"].items() if k != "queries"}} for r in extra["records"]]
        extra["records_note"] = "per-episode outcomes; the per-chunk retrieval logs are in <root>/eval/checkpoint"
    result["written"] = write_report(summary, out, c.name, title=f"VLA-Pro table 1 on vlapro-envs, {c.track} track",
                                     markdown=f"Command: `{c.command}`\n\n" + format_markdown(result),
                                     extra=extra, plots=c.plots)
    return result


def _perceived_demos(top: Path, config: EvalConfig) -> tuple[Path, Path, float]:
    """The pixel rows' run root and demos: the build's demos recorded under ``top`` (where missing), then
    replayed through ``config.perception`` into ``<top>/perceived/<demos>`` (:func:`.demo_perceive.perceive_demos`;
    kept when already perceived the same way). Returns ``(run root, perceived demos, wall seconds)``."""
    from .demo_perceive import perceive_demos
    from .pipeline import record_build_demos

    t0 = time.perf_counter()
    source = top / config.preset.demos
    record_build_demos(config.build_config, source, progress=config.progress, workers=_build_workers(config))
    seen, pre, _ = config.build_config.resolved()
    root = top / config.perceived_runs  # keyed by the backbone: another backbone's rows never reuse these
    datasets = root / config.preset.demos
    perceive_demos([*pre, *seen], source, datasets, perception=config.perception, privileged="zero",
                   progress=config.progress)
    return root, datasets, time.perf_counter() - t0


def _check_observation(root: Path, config: EvalConfig) -> None:
    """Refuse runs trained on other observations than ``config.train_on`` (their ``summary.json``'s ``observation``)."""
    summary = root / "summary.json"
    if not summary.is_file():
        return
    observed = json.loads(summary.read_text(encoding="utf-8")).get("observation")
    trained = "state" if observed is None else "perceived"
    if trained != config.train_on or (observed is not None and observed.get("privileged") != "zero"):
        raise EvalError("EvalConfig.train_on", config.train_on, f"the runs under {root} were trained on {trained} "
                        f"observations ({observed}); evaluate them with train_on={trained!r}, or use another root")


def _ablation_runs(root: Path, config: EvalConfig) -> tuple[list[tuple[int, Path]], float | None]:
    """The dropout-ablation build under ``<root>/dropout`` (same seeds, same demos, instruction dropout on)."""
    from .embedders import resolve_embedder
    from .pipeline import DROPOUT_ABLATION, build

    c = config
    abl = root / ABLATION_BUILD
    todo = [s for s in c.train_seeds if not (c.reuse and _complete(abl / f"seed_{s}"))]
    wall = None
    if todo:
        cfg = dataclasses.replace(c.build_config, instruction_dropout=DROPOUT_ABLATION)
        r = build(abl, train_seeds=todo, config=cfg, embedder=c.embedder, datasets=root / c.preset.demos,
                  instruction_embedder=resolve_embedder(c.instruction_embedder), progress=c.progress,
                  workers=_build_workers(c))
        wall = r.summary["wall_s"]
    return [(s, abl / f"seed_{s}") for s in c.train_seeds], wall


def _memory_tasks(run: Path) -> list[str]:
    """The tasks that hold a memory in a run's saved bank (its ``bank.json``; no adapter is loaded)."""
    return [e["task"] for e in json.loads((run / "bank" / "bank.json").read_text(encoding="utf-8"))["entries"]]


def _saved_fit(path: Path) -> Any:
    """``report["fit"]`` of the gate saved at ``path`` (``None`` if absent or unreadable: fit it again)."""
    from vlapro_envs.policies.gate import GateError, RetrievalGate

    try:
        return RetrievalGate.load(path).report.get("fit") if path.is_file() else None
    except GateError:
        return None


def _ablation_gates(config: EvalConfig) -> tuple[tuple[str, int], ...]:
    """``(extractor, k)`` of each row that reads the former fit's gate (:func:`.gating.episode_gate_name`)."""
    from .gating import episode_gate_name

    return tuple(dict.fromkeys((m.extractor, m.k) for m in config.methods
                               if m.kind == "vlapro" and m.gate == episode_gate_name(m.extractor, m.k)))


def _fit_gates(root: Path, runs: Sequence[tuple[int, Path]], config: EvalConfig, backend: Any,
               fit: Any = None) -> dict[str, Any]:
    """Fit (or reuse) each gated row's gate before any unseen episode.

    The gated rows (``gate=loto-<e>-k<k>``) get :func:`.gate_fit.fit_credit_gates`' gate (per-chunk
    credit on leave-one-task-out bases, ``fit``: a :class:`.gate_fit.GateFitConfig`, default
    settings when ``None``); rows that name the former fit's gate (``gate=episode-<e>-k<k>``, an
    ablation) get :func:`.gating.fit_gates`'. A saved gate is reused (``config.reuse``) only
    when its ``report["fit"]`` matches the settings asked for.
    """
    from .engine import gate_path
    from .gate_fit import GateFitConfig, credit_method, fit_credit_gates, fit_signature
    from .gating import episode_fit_signature, episode_gate_name, fit_gates, gate_name

    from vlapro_envs.policies.gate import RetrievalGate

    fit = GateFitConfig() if fit is None else fit
    reuse = config.reuse and not config.fresh
    common = dict(trials=config.gate_trials, seed=config.gate_seed, max_steps=config.max_steps,
                  embedder=config.instruction_embedder)
    out: dict[str, Any] = {}
    todo: dict[tuple[str, int], list[str]] = {}  # (kind, k) -> extractors to fit: one rollout set each, base runs shared
    for kind, rows, name_of, signature in (
            ("credit", config.fitted_gates, gate_name, lambda e, k: fit_signature(fit, extractor=e, k=k, **common)),
            ("episode", _ablation_gates(config), episode_gate_name,
             lambda e, k: episode_fit_signature(extractor=e, k=k, min_gap=fit.min_gap, **common))):
        for extractor, k in rows:
            name = name_of(extractor, k)
            want = json.loads(json.dumps(signature(extractor, k)))
            if reuse and all(_saved_fit(gate_path(run, name)) == want for _, run in runs):
                out[name] = {"reused": True, "gates": {str(s): RetrievalGate.load(gate_path(run, name)).to_dict()
                                                       for s, run in runs}}
            else:
                todo.setdefault((kind, k), []).append(extractor)
    tasks = _memory_tasks(Path(runs[0][1])) if todo else []
    for (kind, k), extractors in todo.items():
        kw = dict(extractors=extractors, k=k, backend=backend, checkpoint_dir=root / "eval" / "gate-checkpoint",
                  progress=config.progress, **common)
        if kind == "credit":
            rep = fit_credit_gates(runs, tasks, datasets=root / config.preset.demos, config=fit, **kw)
        else:
            rep = fit_gates(runs, tasks, min_gap=fit.min_gap, **kw)
        for extractor in extractors:
            name = (gate_name if kind == "credit" else episode_gate_name)(extractor, k)
            out[name] = {"reused": False, "tasks": rep["tasks"], "seeds": rep["seeds"], "wall_s": rep["wall_s"],
                         "success": rep["success"], "gates": {s: g[name] for s, g in rep["gates"].items()},
                         **({"cost": {m: c for m, c in rep["cost"].items() if m == credit_method(extractor, k).name},
                             "loto": rep["loto"], "fit": rep["fit"]} if kind == "credit" else {})}
    return out


def _environment() -> dict[str, Any]:
    import platform

    return {"python": platform.python_version(), "platform": platform.machine(), "cpus": os.cpu_count()}
