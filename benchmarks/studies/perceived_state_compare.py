"""What the policies keep when the object and goal are perceived: table-1 rows on the simulator's state against the same rows on the shipped backbone's readings.

    python benchmarks/studies/perceived_state_compare.py [--dir docs/results/perceived_state]

Reads the reports `vlapro eval` wrote into ``--dir`` for the same models, rows and episode seeds
(``vlapro_paper_quick_table1.json``: simulator state; ``..._perceived_table1.json``: perceived,
clean; ``..._perceived_randomized_table1.json``: perceived under ``visual="randomized"``; the ``_pixel``
reports of the runs trained on perceived demos, :data:`REPORTS`; each when it exists) and writes
``comparison.{json,md,png}`` there, for the true-state report's rows (``-`` where a report did not run one): each row's success on each, the
perceived/true ratio (issue 37's goal: at least 0.85), each row's gain over the base in each, and
per task, the paired episode outcomes (both succeed / only true / only perceived / neither).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlapro_envs.storage import atomic_write_bytes, atomic_write_text, dumps_json

REPORTS = {"true state": "vlapro_paper_quick_table1.json", "perceived, clean": "vlapro_paper_quick_perceived_table1.json",
           "perceived, randomized": "vlapro_paper_quick_perceived_randomized_table1.json",
           "pixel, clean": "vlapro_paper_quick_pixel_table1.json",
           "pixel, randomized": "vlapro_paper_quick_pixel_randomized_table1.json",
           "pixel fine-tuned, clean": "vlapro_paper_quick_pixel_finetuned_table1.json",
           "pixel fine-tuned, randomized": "vlapro_paper_quick_pixel_finetuned_randomized_table1.json"}
"""Column -> report. ``perceived``: policies trained on the simulator's state, acting on the backbone's readings
(object quaternion and second object still the simulator's); ``pixel``: policies trained on demos the backbone
perceived, acting on the same, nothing privileged (``vlapro eval --train-on perceived``); ``pixel fine-tuned``: the
same with the backbone fine-tuned through the policy's loss (``vlapro perception finetune``, then ``vlapro eval
--perception artifacts/perception/finetuned --train-on perceived``)."""


def _num(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _rate(outcomes: list[bool]) -> float | None:
    return sum(outcomes) / len(outcomes) if outcomes else None


def _outcomes(report: dict) -> dict[tuple[str, str, int], bool]:
    return {(r["method"], r["task"], r["seed"]): bool(r["success"]) for r in report["records"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default="docs/results/perceived_state")
    args = ap.parse_args(argv)
    root = Path(args.dir)
    reports = {k: json.loads((root / f).read_text()) for k, f in REPORTS.items() if (root / f).is_file()}
    if "true state" not in reports or len(reports) < 2:
        raise SystemExit(f"{root}: needs {REPORTS['true state']} and at least one perceived report")
    tasks = reports["true state"]["summary"]["tasks"]
    for name, rep in reports.items():
        if rep["summary"]["tasks"] != tasks or rep["config"]["eval_seeds"] != reports["true state"]["config"]["eval_seeds"]:
            raise SystemExit(f"{name}: other tasks or episode seeds than the true-state report; not comparable")
    # the true-state report's rows, in its order; a report that did not run a row has None there
    methods = [m for m in reports["true state"]["summary"]["methods"]
               if sum(m in rep["summary"]["methods"] for rep in reports.values()) >= 2]
    mean = {name: {m: rep["summary"]["aggregates"][m]["mean"] if m in rep["summary"]["methods"] else None for m in methods}
            for name, rep in reports.items()}
    out = {"question": "Do the table-1 rows keep their success when the object and goal are read from each RGB-D frame "
                       "by the shipped backbone (PerceivedStateWrapper) instead of the simulator?",
           "script": "python benchmarks/studies/perceived_state_compare.py",
           "reports": {k: REPORTS[k] for k in reports}, "observations": {k: r["config"].get("observations", "simulator state")
                                                                          for k, r in reports.items()},
           "methods": methods, "tasks": tasks, "mean": mean,
           "ratio_to_true": {name: {m: (mean[name][m] / mean["true state"][m]
                                        if mean["true state"][m] and mean[name][m] is not None else None)
                                    for m in methods} for name in reports if name != "true state"},
           "gain_over_base": {name: {m: None if mean[name][m] is None else mean[name][m] - mean[name]["base"]
                                     for m in methods} for name in reports},
           "per_task": {}, "paired": {}}
    true = _outcomes(reports["true state"])
    for name, rep in reports.items():
        rec = {k: v for k, v in _outcomes(rep).items() if k[0] in methods}
        out["per_task"][name] = {m: {t: _rate([v for (mm, tt, _), v in rec.items() if mm == m and tt == t]) for t in tasks}
                                 for m in methods}
        if name != "true state":
            pairs = {m: {"both": 0, "only_true": 0, "only_perceived": 0, "neither": 0} for m in methods}
            for key, v in rec.items():
                t = true.get(key)
                if t is None or key[0] not in pairs:
                    continue
                pairs[key[0]]["both" if t and v else "only_true" if t else "only_perceived" if v else "neither"] += 1
            out["paired"][name] = pairs
    cols = list(reports)
    lines = ["# Table-1 rows on the simulator's state and on the shipped backbone's readings", "",
             f"Written by `{out['script']}` from the `vlapro eval` reports beside it ({', '.join(out['reports'].values())}): "
             "the quick preset's models (paper track, one training seed), the same rows and episode seeds. What each "
             "column observes: " + "; ".join(f"**{k}**: {v}" for k, v in out["observations"].items()) + ".", "",
             "| row | " + " | ".join(cols) + " | " + " | ".join(f"{c} / true" for c in cols[1:]) + " |",
             "|---|" + "---|" * (2 * len(cols) - 1)]
    for m in methods:
        ratios = [out["ratio_to_true"][c][m] for c in cols[1:]]
        lines.append(f"| {m} | " + " | ".join(_num(mean[c][m], ".2f") for c in cols) + " | "
                     + " | ".join("-" if r is None else f"{r:.2f}" for r in ratios) + " |")
    lines += ["", "Gain over the base in each (the paper's claim is about this difference):", "",
              "| row | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for m in methods[1:]:
        lines.append(f"| {m} | " + " | ".join(_num(out["gain_over_base"][c][m], "+.2f") for c in cols) + " |")
    lines += ["", "Per task, success (" + " / ".join(cols) + "):", "", "| row | " + " | ".join(tasks) + " |",
              "|---|" + "---|" * len(tasks)]
    for m in methods:
        lines.append(f"| {m} | " + " | ".join(" / ".join(_num(out["per_task"][c][m][t], ".1f") for c in cols) for t in tasks)
                     + " |")
    for c in cols[1:]:
        lines += ["", f"Paired episodes, true state against {c} (same seed): both succeed / only true / only perceived / neither.",
                  "", "| row | both | only true | only perceived | neither |", "|---|---|---|---|---|"]
        for m in methods:
            p = out["paired"][c][m]
            if mean[c][m] is None:
                continue
            lines.append(f"| {m} | {p['both']} | {p['only_true']} | {p['only_perceived']} | {p['neither']} |")
    atomic_write_text(root / "comparison.json", dumps_json(out))
    atomic_write_text(root / "comparison.md", "\n".join(lines) + "\n")
    import io

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 3.6))
    x = np.arange(len(methods))
    w = 0.8 / len(cols)
    for i, c in enumerate(cols):
        ax.bar(x + (i - (len(cols) - 1) / 2) * w, [np.nan if mean[c][m] is None else mean[c][m] for m in methods], w,
               label=c)
    ax.set_xticks(x, methods, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("success (10 unseen tasks)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("paper track, quick preset: simulator state vs perceived object and goal", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    atomic_write_bytes(root / "comparison.png", buf.getvalue())
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
