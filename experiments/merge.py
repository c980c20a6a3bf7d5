"""Table 1 run in parts, merged into one: ``vlapro merge PART.json ... --out DIR``.

A long table can be run task by task (``vlapro eval ... --tasks A,B`` then ``--tasks C,D``), on
one machine or several, and its parts merged into the table the whole command would have
written. What a part's records hold (every episode's outcome) is pooled and summarised again:
rliable's aggregates, the per-task cells, the score matrices, the performance profiles and the
rows against re-conditioning come out exactly as one run's would (each per-task cell's bootstrap is
seeded per cell, every aggregate's per call). What a part's JSON keeps only as a per-task summary
(the per-chunk retrieval logs stay in the checkpoints of the machine that ran it) is joined task by
task: fig. 7a's retrieval cells, fig. 7b's (row, task) similarity points (their gains recomputed
from the merged cells), the extractors' per-task accuracy. The parts must be one table split by
tasks: the same command but for ``--tasks``, ``--out`` and how each part ran (``--workers``,
``--backend``, ``--address``, ``--job-timeout``, ``--no-progress``, ``--no-plots``), the same training
seeds, rows, episode seeds and settings, disjoint tasks, and the same fitted gates; anything else is refused with what
differs (:class:`MergeError`). The code each part ran is not compared (a part's JSON does not
record it): the merged JSON keeps every part's command, wall time and environment (``merged_from``).

Example:
    >>> from vlapro_envs.experiments.merge import merge_tables   # doctest: +SKIP
    >>> result = merge_tables(["part_a/vlapro_paper_quick_table1.json",
    ...                        "part_b/vlapro_paper_quick_table1.json"], out="merged")
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vlapro_envs.errors import ConfigError
from vlapro_envs.storage import read_json

from .engine import EpisodeRecord

__all__ = ["MergeError", "merge_results", "merge_tables"]

_SPLIT_FLAGS = ("--tasks", "--out", "--workers", "--backend", "--address", "--job-timeout")
"""Flags (with a value) the parts' commands may differ in: the split and where and how each part ran."""
_RUN_SWITCHES = ("--no-progress", "--no-plots")  # switches that change nothing measured


class MergeError(ConfigError):
    """Parts of table 1 that are not one table split by tasks (``field`` names what differs)."""


def _command_without_split(command: str) -> list[str]:
    words, out, skip = shlex.split(command), [], False
    for w in words:
        if skip:
            skip = False
            continue
        if w in _SPLIT_FLAGS:
            skip = True
            continue
        if w in _RUN_SWITCHES:
            continue
        if any(w.startswith(f + "=") for f in _SPLIT_FLAGS):
            continue
        out.append(w)
    return out


def _same(parts: Sequence[Mapping[str, Any]], field: str, get: Any, what: str) -> Any:
    first = get(parts[0])
    for i, p in enumerate(parts[1:], 1):
        if get(p) != first:
            raise MergeError(field, f"part 1: {first!r}; part {i + 1}: {get(p)!r}", what)
    return first


def _join_per_task(parts: Sequence[Mapping[str, Any]], key: str) -> dict[str, Any]:
    """``summary[key]`` of every part, ``{row: {"tasks": {task: cell}}}``, joined task by task (mean MRR again)."""
    out: dict[str, Any] = {}
    for p in parts:
        for row, v in p["summary"].get(key, {}).items():
            out.setdefault(row, {"tasks": {}})["tasks"].update(v["tasks"])
    for v in out.values():
        v["mean_mrr"] = float(np.nanmean([c["mrr"] for c in v["tasks"].values()]))
    return out


def merge_results(parts: Sequence[Mapping[str, Any]], *, command: str = "") -> dict[str, Any]:
    """One table-1 result from ``parts`` (results of :func:`.evaluation.run_eval`, as their JSON reads).

    The merged tasks are the parts' in the order given. Raises :class:`MergeError` unless the parts
    are one table split by tasks (module docstring)."""
    from .evaluation import TABLE1_DESCRIPTION, similarity_rows, vs_reconditioned
    from .report import summarize_records

    if len(parts) < 2:
        raise MergeError("parts", len(parts), "must be at least two table-1 results")
    for i, p in enumerate(parts):
        if not isinstance(p, Mapping) or p.get("description") != TABLE1_DESCRIPTION or "records" not in p:
            raise MergeError(f"part {i + 1}", _describe(p), f"must be a table-1 JSON ({TABLE1_DESCRIPTION!r})")
    _same(parts, "command", lambda p: _command_without_split(p.get("command", "")),
          "the parts' commands must be the same but for --tasks, --out and how they ran "
          "(--workers, --backend, --address, --job-timeout, --no-progress, --no-plots)")
    config = _same(parts, "config", lambda p: {k: v for k, v in p["config"].items() if k != "tasks"},
                   "the parts must share every setting but their tasks")
    _same(parts, "training_seeds", lambda p: p["training_seeds"], "the parts must share their training seeds")
    _same(parts, "gates", lambda p: {n: g.get("gates") for n, g in p.get("gates", {}).items()},
          "the parts must share their fitted gates")
    gates = {n: next((p["gates"][n] for p in parts if not p["gates"][n].get("reused")), g)  # the part that fitted it
             for n, g in parts[0].get("gates", {}).items()}
    _same(parts, "learned_extractor", lambda p: p.get("learned_extractor", {}),
          "the parts must share their fitted extractors")
    tasks: list[str] = []
    for i, p in enumerate(parts):
        twice = sorted(set(tasks) & set(p["config"]["tasks"]))
        if twice:
            raise MergeError("tasks", twice, f"are in part {i + 1} and an earlier one: the parts' tasks must be disjoint")
        tasks += list(p["config"]["tasks"])
    first = parts[0]["summary"]
    methods, labels, reps = first["methods"], first.get("labels", {}), int(config["bootstrap"])
    records = [EpisodeRecord.from_dict(r) for p in parts for r in p["records"]]
    summary = summarize_records(records, methods, tasks, baseline="base", reps=reps, labels=labels)
    retrieval = _join_per_task(parts, "retrieval")
    if retrieval:
        summary["retrieval"] = retrieval
    points = [dict(pt) for p in parts for pt in p["summary"].get("similarity_gain", {}).get("points", [])]
    base = summary["baseline"]
    for pt in points:
        pt["gain"] = float(summary["cells"][pt["method"]][pt["task"]]["mean"] - summary["cells"][base][pt["task"]]["mean"])
    if points:
        summary["similarity_gain"] = similarity_rows(points, summary)
    if "reconditioned" in methods:
        summary["vs_reconditioned"] = vs_reconditioned(summary, reps=reps)
    # the extractors' per-task accuracy: "extraction" (learned) and "extraction_<name>" (evaluation.run_eval)
    for key in dict.fromkeys(k for p in parts for k in p["summary"] if k.startswith("extraction")):
        joined = {t: v for p in parts for t, v in p["summary"].get(key, {}).items()}
        if joined:
            summary[key] = joined
    walls = [p.get("wall_s", {}) for p in parts]
    engines = [p.get("engine", {}) for p in parts]
    total = lambda rows, k: sum(float(r.get(k) or 0.0) for r in rows)  # noqa: E731
    return {
        **{k: v for k, v in parts[0].items() if k not in ("summary", "records", "written")},
        "command": command,
        "config": {**parts[0]["config"], "tasks": tasks},
        "gates": gates,
        "sources": {t: s for p in parts for t, s in p.get("sources", {}).items()},
        "built_seeds": sorted({s for p in parts for s in p.get("built_seeds", [])}),
        "wall_s": {k: total(walls, k) for k in ("total", "eval")},
        "engine": {"jobs": int(total(engines, "jobs")), "resumed": int(total(engines, "resumed")),
                   "run": int(total(engines, "run")), "wall_s": total(engines, "wall_s"),
                   "backend": _same(parts, "backend", lambda p: p.get("engine", {}).get("backend"),
                                    "the parts must run on one kind of backend")},
        "merged_from": [{"command": p.get("command", ""), "tasks": p["config"]["tasks"], "wall_s": p.get("wall_s", {}),
                         "engine": p.get("engine", {}), "environment": p.get("environment", {})} for p in parts],
        "records": [r.to_dict() for r in records],
        "summary": summary,
    }


def _describe(part: Any) -> str:
    if isinstance(part, Mapping):
        return repr(part.get("description", "(no description)"))[:80]
    return type(part).__name__


def merge_tables(paths: Sequence[str | Path], *, out: str | Path, name: str | None = None, command: str = "",
                 plots: bool = True) -> dict[str, Any]:
    """Read the parts' JSONs, :func:`merge_results` them and write ``<name>.{json,md}`` and the PNGs into ``out``
    (``name``: the first part's file stem). Returns the merged result, ``"written"`` the file names."""
    from .evaluation import format_markdown
    from .report import write_report

    files = [Path(p) for p in paths]
    for f in files:
        if not f.is_file():
            raise MergeError("part", str(f), "must be a table-1 JSON written by `vlapro eval`")
    parts = [read_json(f, "a table-1 part") for f in files]
    result = merge_results(parts, command=command)
    name = name or files[0].stem
    run_line = ("Merged by task from " + str(len(parts)) + " parts: "
                + "; ".join(f"`{p['command']}`" for p in result["merged_from"]) + ".")
    extra = {k: v for k, v in result.items() if k != "summary"}
    result["written"] = write_report(result["summary"], out, name, title=f"VLA-Pro table 1 on vlapro-envs, "
                                     f"{result['track']} track", extra=extra, plots=plots,
                                     markdown=f"Command: `{command}`\n\n{run_line}\n\n" + format_markdown(result))
    return result
