"""VLA-Pro eq. 5's weight rows and eq. 6's temperature on a trained run: what changes, at which score gaps.

    python benchmarks/studies/eq5_eq6_spread.py [--root artifacts/quick] [--track paper] [--checkpoints DIR]

1. **Rows.** Every procedural state of the track's unseen tasks (the oracle queries) is retrieved
   from the run's bank (``<root>/seed_0/bank``) at k=2 under ``weight_rows="literal"`` (the
   table as printed, what the bank was built with before) and ``"normalized"`` (every row over
   its sum, the default now): how many top-1 and top-k differ, and how many queries take the
   default row (the only one the two rules tell apart).
2. **Gaps.** From the engine checkpoints of the run's evaluation (``--checkpoints``, default
   ``<root>/eval/checkpoint``), each ``vlapro`` row at k >= 2 that fused at T=1: per chunk
   boundary, the top-1 minus top-2 eq. 4 score gap, ``ln(alpha_1 / alpha_2)`` of the logged
   weights (eq. 6 at T=1), its quartiles, the share of boundaries whose query takes the default
   row, and the top-1's weight those gaps give at T = 1, 0.1, 0.05 and 0.02 (what
   :data:`vlapro_envs.experiments.eval_config.ABLATION_TEMPERATURE` is chosen from).

Seconds, no rollout. Writes ``docs/results/retrieval_rows/eq5_eq6_spread.{json,md}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np

from vlapro_envs.experiments.results import markdown_table, publish, run_line

ROOT = Path(__file__).resolve().parents[2]
TEMPERATURES = (1.0, 0.1, 0.05, 0.02)


def rows_study(bank, track: str) -> dict:
    """Part 1: the track's unseen tasks' oracle states retrieved under both rules."""
    import vlapro_envs
    from vlapro_envs.schema import emphasized_field
    from vlapro_envs.tracks import get_track

    rules = {r: dataclasses.replace(bank.config, weight_rows=r, k=2) for r in ("literal", "normalized")}
    out = []
    for pair in get_track(track).unseen:
        for stage, z in enumerate(vlapro_envs.get_task(pair.task).procedural_states):
            got = {r: bank.retrieve(z, config=c) for r, c in rules.items()}
            out.append({"task": pair.task, "stage": stage, "action": z.action,
                        "default_row": emphasized_field(z.action) == "action",
                        **{f"{r}_tasks": [m.task for m in got[r]] for r in rules},
                        **{f"{r}_scores": [round(m.score, 6) for m in got[r]] for r in rules}})
    return {"saved_rows": bank.config.weight_rows, "queries": len(out),
            "default_row_queries": sum(q["default_row"] for q in out),
            "top1_changed": sum(q["literal_tasks"][0] != q["normalized_tasks"][0] for q in out),
            "topk_changed": sum(q["literal_tasks"] != q["normalized_tasks"] for q in out), "per_query": out}


def gaps_study(checkpoints: Path) -> dict:
    """Part 2: the logged eq. 6 weights of every k >= 2 ``vlapro`` row of the checkpoints, as score gaps."""
    from vlapro_envs.schema import emphasized_field

    per: dict[str, dict] = {}
    for f in sorted(checkpoints.glob("*.json")):
        for r in json.loads(f.read_text()).get("records", []):
            m = r["method"]
            k = re.search(r"[,\[]k=(\d+)", m)
            if not m.startswith("vlapro[") or "temperature=" in m or k is None or int(k.group(1)) < 2:
                continue  # k=1 rows fuse only ties: no eq. 6 weighting to measure
            for q in r["extra"].get("queries", []):
                cell = per.setdefault(m, {"gaps": [], "boundaries": 0, "default_row": 0})
                cell["boundaries"] += 1
                cell["default_row"] += emphasized_field(q[0][0]) == "action"
                w = q[2]
                if len(w) >= 2 and w[1] > 0 and not q[4]:
                    cell["gaps"].append(math.log(w[0] / w[1]))
    out = {}
    for m, c in per.items():
        g = np.asarray(c["gaps"])
        if not len(g):
            continue
        q25, q50, q75 = (float(x) for x in np.percentile(g, [25, 50, 75]))
        out[m] = {"boundaries": c["boundaries"], "fused_pairs": len(g), "default_row": c["default_row"],
                  "gap_quartiles": [q25, q50, q75], "gap_max": float(g.max()),
                  "top1_weight": {str(t): [float(1 / (1 + math.exp(-x / t))) for x in (q25, q50, q75)]
                                  for t in TEMPERATURES}}
    return out


def render(res: dict) -> str:
    r = res["rows"]
    lines = ["# Eq. 5's weight rows and eq. 6's temperature on a trained run", "", res["command"], "",
             f"## Rows: the {r['queries']} oracle queries of the {res['track']} track's unseen tasks (k=2)", "",
             f"The bank was saved with weight rows `{r['saved_rows']}`. Top-1 changed under normalised rows: "
             f"{r['top1_changed']} of {r['queries']}; top-k changed: {r['topk_changed']}; queries whose action takes the "
             f"default row (the only row the two rules tell apart): {r['default_row_queries']}.", ""]
    lines.append(markdown_table(["task", "stage", "action", "row", "top-2, literal", "scores, literal", "scores, normalised"],
                                [[q["task"], q["stage"], q["action"], "default" if q["default_row"] else q["action"],
                                  ", ".join(q["literal_tasks"]), ", ".join(f"{s:.3f}" for s in q["literal_scores"]),
                                  ", ".join(f"{s:.3f}" for s in q["normalized_scores"])] for q in r["per_query"]]))
    lines += ["", "## Gaps at the chunk boundaries (eq. 6 at T=1, from the evaluation's checkpoints)", "",
              "Top-1 minus top-2 eq. 4 score, `ln(alpha_1 / alpha_2)` of the logged weights; then the top-1's eq. 6 "
              "weight those gap quartiles give at each temperature.", ""]
    rows = []
    for m, g in res["gaps"].items():
        rows.append([m, g["boundaries"], g["fused_pairs"], g["default_row"], " / ".join(f"{x:.3f}" for x in g["gap_quartiles"])]
                    + [" / ".join(f"{w:.2f}" for w in g["top1_weight"][str(t)]) for t in TEMPERATURES])
    lines.append(markdown_table(["row", "boundaries", "fused pairs", "default-row queries", "gap quartiles"]
                                + [f"top-1 weight, T={t}" for t in TEMPERATURES], rows) if rows else "_no k >= 2 row in the checkpoints_")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT / "artifacts" / "quick", help="a run root (seed_0/bank inside)")
    ap.add_argument("--track", default="paper")
    ap.add_argument("--checkpoints", type=Path, help="engine checkpoints of its evaluation (default <root>/eval/checkpoint)")
    ap.add_argument("--results", type=Path, default=ROOT / "docs" / "results" / "retrieval_rows")
    a = ap.parse_args(argv)
    from vlapro_envs.memory import ProceduralMemoryBank

    bank = ProceduralMemoryBank.load(a.root / "seed_0" / "bank")
    res = {"command": run_line("studies/eq5_eq6_spread.py", argv), "track": a.track, "rows": rows_study(bank, a.track),
           "gaps": gaps_study(a.checkpoints or a.root / "eval" / "checkpoint")}
    return publish("eq5_eq6_spread", res, render(res), a.results)


if __name__ == "__main__":
    main()
