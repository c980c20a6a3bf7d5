"""Tables and figures of a results dict: Markdown, an aggregate CI figure, a gain heatmap, profiles.

Every experiment summarises its records into the same shape (:func:`summarize_records`) and
writes it with :func:`write_report`: ``<name>.json`` (everything), ``<name>.md`` (aggregate table
with rliable's mean / IQM and their 95 % CIs and P(improvement over the base), then per-task
cells) and PNGs (``<name>_aggregate.png``: one row per method with CIs; ``<name>_gain.png``: a
per-task heatmap of the gain over the base; ``<name>_profiles.png``: performance profiles; and,
where the summary holds VLA-Pro fig. 7b's points, ``<name>_similarity_gain.png``: each row's
retrieval similarity per task against its gain over the base).
Files are written atomically (temporary name, then rename); paths in them are relative to the
output folder or to a root the user gave, never absolute machine paths.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .engine import EpisodeRecord
from .stats import aggregate, per_task_cells, performance_profiles, score_matrix

__all__ = ["summarize_records", "format_markdown", "write_report", "save_figure", "similarity_gain_figure"]


def summarize_records(records: Sequence[EpisodeRecord], methods: Sequence[str], tasks: Sequence[str], *,
                      baseline: str | None = "base", reps: int = 2000, labels: Mapping[str, str] | None = None
                      ) -> dict[str, Any]:
    """Aggregates (rliable), per-task cells and the score matrices of ``methods`` on ``tasks``."""
    scores, seeds = {}, {}
    for m in methods:
        scores[m], seeds[m] = score_matrix(records, m, tasks)
    agg = aggregate(scores, baseline=baseline if baseline in scores else None, reps=reps)
    cells = {m: per_task_cells(records, m, tasks, draws=reps) for m in methods}
    return {"methods": list(methods), "tasks": list(tasks), "baseline": baseline if baseline in scores else None,
            "labels": dict(labels or {}), "aggregates": agg, "cells": cells,
            "scores": {m: s.tolist() for m, s in scores.items()},
            "train_seeds": {m: s for m, s in seeds.items()},
            "profiles": performance_profiles(scores, reps=min(reps, 500))}


def _ci(v: float, ci: Sequence[float]) -> str:
    return f"{v:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]"


def format_markdown(summary: Mapping[str, Any], *, title: str = "", notes: Sequence[str] = ()) -> str:
    """The aggregate table, then the per-task table (mean [95 % CI] per cell)."""
    m_list, tasks, agg = summary["methods"], summary["tasks"], summary["aggregates"]
    labels = summary.get("labels", {})
    base = summary.get("baseline")
    lines = [f"## {title}", ""] if title else []
    lines += list(notes) + ([""] if notes else [])
    lines += ["| method | what it is | mean [95 % CI] | IQM [95 % CI] | P(> base) | difference to base [95 % CI] "
              "| runs x tasks |", "|---|---|---|---|---|---|---|"]
    for m in m_list:
        a = agg[m]
        p = f"{a['p_improve']:.2f} [{a['p_improve_ci95'][0]:.2f}, {a['p_improve_ci95'][1]:.2f}]" if "p_improve" in a else ""
        d = _ci(a["diff_vs_base"], a["diff_ci95"]) if "diff_ci95" in a else ""
        lines.append(f"| {m} | {labels.get(m, '')} | {_ci(a['mean'], a['mean_ci95'])} | {_ci(a['iqm'], a['iqm_ci95'])} "
                     f"| {p} | {d} | {a['runs']} x {a['tasks']} |")
    lines += ["", "Per task: success rate, mean [95 % CI] (two-level bootstrap: training seeds, then episodes)"
              + (f"; last column: mean gain over {base}." if base else "."), ""]
    lines += ["| method | " + " | ".join(tasks) + (" | gain |" if base else " |"), "|---|" + "---|" * (len(tasks) + bool(base))]
    for m in m_list:
        c = summary["cells"][m]
        gain = f" {agg[m]['mean'] - agg[base]['mean']:+.2f} |" if base else ""
        lines.append(f"| {m} | " + " | ".join(_ci(c[t]["mean"], c[t]["ci95"]) for t in tasks) + f" |{gain}")
    return "\n".join(lines) + "\n"


def save_figure(fig: Any, path: str | Path, dpi: int = 120) -> str:
    """Render ``fig`` to PNG bytes, then write them atomically (temporary name, then rename)."""
    import matplotlib.pyplot as plt

    from vlapro_envs.storage import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return str(path)


def similarity_gain_figure(sg: Mapping[str, Any], path: str | Path, title: str = "") -> str:
    """VLA-Pro fig. 7b as a PNG: per row, one point per task (retrieval similarity, gain over the base).

    ``sg`` is :func:`vlapro_envs.experiments.evaluation.similarity_gain`'s ``{"points", "rows"}``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    markers = "os^Dv<>P*X"
    for i, (m, v) in enumerate(sg["rows"].items()):
        pts = [p for p in sg["points"] if p["method"] == m]
        r = "" if v["pearson_r"] is None else f" (r = {v['pearson_r']:+.2f})"
        ax.scatter([p["similarity"] for p in pts], [p["gain"] for p in pts], marker=markers[i % len(markers)],
                   label=m + r, alpha=0.8)
        for p in pts:
            ax.annotate(p["task"], (p["similarity"], p["gain"]), fontsize=5.5, alpha=0.7)
    ax.axhline(0, color="grey", lw=0.6)
    ax.set_xlabel("retrieval similarity of the fused memories (eq. 4 score, eq. 6-weighted)")
    ax.set_ylabel("success gain over the base")
    ax.set_title(f"{title}: similarity vs. gain (fig. 7b)" if title else "similarity vs. gain (fig. 7b)")
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def _plots(summary: Mapping[str, Any], out: Path, name: str, title: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods, tasks, agg = summary["methods"], summary["tasks"], summary["aggregates"]
    written = []
    # 1. aggregate: one row per method, mean and IQM with their CIs
    fig, axes = plt.subplots(1, 2, figsize=(9, 0.38 * len(methods) + 1.4), sharey=True)
    y = np.arange(len(methods))[::-1]
    for ax, key in zip(axes, ("mean", "iqm")):
        pts = np.array([agg[m][key] for m in methods])
        lo = np.array([agg[m][f"{key}_ci95"][0] for m in methods])
        hi = np.array([agg[m][f"{key}_ci95"][1] for m in methods])
        ax.errorbar(pts, y, xerr=[pts - lo, hi - pts], fmt="o", capsize=3)
        if summary.get("baseline"):
            ax.axvline(agg[summary["baseline"]][key], color="grey", lw=0.8, ls="--")
        ax.set_xlim(-0.02, 1.02)
        ax.set_xlabel(f"success ({key.upper() if key == 'iqm' else key}, 95 % stratified bootstrap CI)")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, methods)
    fig.suptitle(title or "aggregate success")
    written.append(save_figure(fig, out / f"{name}_aggregate.png"))
    # 2. per-task gain over the base
    base = summary.get("baseline")
    rows = [m for m in methods if m != base]
    if base and rows:  # a table of the base alone has no gain to draw
        gain = np.array([[summary["cells"][m][t]["mean"] - summary["cells"][base][t]["mean"] for t in tasks] for m in rows])
        fig, ax = plt.subplots(figsize=(0.55 * len(tasks) + 3, 0.4 * len(rows) + 1.8))
        im = ax.imshow(gain, cmap="RdBu", vmin=-1, vmax=1, aspect="auto")
        ax.set_xticks(np.arange(len(tasks)), tasks, rotation=60, ha="right", fontsize=7)
        ax.set_yticks(np.arange(len(rows)), rows, fontsize=8)
        if gain.size <= 400:
            for i in range(gain.shape[0]):
                for j in range(gain.shape[1]):
                    ax.text(j, i, f"{gain[i, j]:+.1f}", ha="center", va="center", fontsize=5.5)
        fig.colorbar(im, ax=ax, label=f"success minus {base}")
        ax.set_title(f"{title}: per-task gain over {base}" if title else f"per-task gain over {base}")
        written.append(save_figure(fig, out / f"{name}_gain.png"))
    # 3. performance profiles
    prof = summary.get("profiles")
    if prof:
        fig, ax = plt.subplots(figsize=(6, 4))
        taus = prof["taus"]
        for m in methods:
            ax.plot(taus, prof["profiles"][m], label=m)
            lo, hi = prof["ci95"][m]
            ax.fill_between(taus, lo, hi, alpha=0.15)
        ax.set_xlabel("success threshold tau")
        ax.set_ylabel("fraction of (run, task) with success > tau")
        ax.legend(fontsize=6)
        ax.set_title("performance profiles")
        written.append(save_figure(fig, out / f"{name}_profiles.png"))
    # 4. VLA-Pro fig. 7b: retrieval similarity vs. gain over the base
    if summary.get("similarity_gain", {}).get("points"):
        written.append(similarity_gain_figure(summary["similarity_gain"], out / f"{name}_similarity_gain.png", title))
    return written


def write_report(summary: Mapping[str, Any], out: str | Path, name: str, *, title: str = "",
                 notes: Sequence[str] = (), extra_markdown: str = "", extra: Mapping[str, Any] | None = None,
                 markdown: str | None = None, plots: bool = True) -> list[str]:
    """``<name>.json``, ``<name>.md`` and the PNGs into ``out``; returns the file names written.

    The Markdown is :func:`format_markdown` with ``notes`` then ``extra_markdown``, or ``markdown``
    verbatim (after the title) when given.
    """
    from vlapro_envs.storage import atomic_write_text, dumps_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / f"{name}.json", out / f"{name}.md"]
    atomic_write_text(files[0], dumps_json({**dict(extra or {}), "summary": summary}))
    body = markdown if markdown is not None else (format_markdown(summary, notes=notes)
                                                   + (f"\n{extra_markdown}" if extra_markdown else ""))
    atomic_write_text(files[1], f"# {title or name}\n\n" + body)
    written = [str(p) for p in files]
    if plots:
        written += _plots(summary, out, name, title)
    return [Path(p).name for p in written]
