"""Refreshes the README's generated sections from the catalog and benchmarks/results/.

    python tools/update_readme.py

Each section sits between ``<!-- BEGIN name -->`` and ``<!-- END name -->``; everything else in
the README is left alone. Run it after a benchmark script has rewritten its results.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def design() -> str:
    from vlapro_envs.experiments.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        main(["design", "--ceiling", str(RESULTS / "transfer_ceiling.json")])
    return buf.getvalue().strip()


def body(name: str) -> str:
    """A results Markdown file without its top-level heading."""
    path = RESULTS / name
    if not path.is_file():
        return f"_`{name}` not generated yet._"
    text = path.read_text().strip()
    text = re.sub(r"^# .*\n+", "", text)
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + 2) + " ", text, flags=re.MULTILINE)


def experts_summary() -> str:
    path = RESULTS / "experts.json"
    if not path.is_file():
        return "_experts.json not generated yet._"
    doc = json.loads(path.read_text())
    rows = doc["tasks"]
    rates = {n: r["successes"] / r["trials"] for n, r in rows.items()}
    worst = sorted(rates.items(), key=lambda kv: kv[1])[:6]
    return (
        f"Scripted experts over seeds {doc['seeds']} (`python benchmarks/bench_experts.py`): "
        f"{len(rates)} tasks, every one at >= {min(rates.values()):.0%}; "
        f"{sum(v == 1.0 for v in rates.values())} at 100 %. Lowest: "
        + ", ".join(f"{n} {v:.0%}" for n, v in worst)
        + ". Per-task table: [benchmarks/results/experts.md](benchmarks/results/experts.md)."
    )


SECTIONS = {
    "design": design,
    "experts": experts_summary,
    "env_bench": lambda: body("env_bench.md"),
    "memory_bench": lambda: body("memory_bench.md"),
    "demos_bench": lambda: body("demos_bench.md"),
    "behaviorvla": lambda: body("behaviorvla_ablation.md"),
    "phase_bench": lambda: body("phase_bench.md"),
    "vlapro_full": lambda: body("vlapro_table1.md"),
    "vlapro_quick6": lambda: body("vlapro_table1_quick6.md"),
    "vlapro_quick_extra": lambda: body("vlapro_table1_extra.md"),
}


def main() -> int:
    os.chdir(ROOT)
    readme = ROOT / "README.md"
    text = readme.read_text()
    for name, fn in SECTIONS.items():
        pattern = re.compile(rf"(<!-- BEGIN {name} -->\n)(?:.*?\n)?(<!-- END {name} -->)", re.DOTALL)
        if not pattern.search(text):
            print(f"README has no section {name!r}", file=sys.stderr)
            continue
        text = pattern.sub(lambda m: m.group(1) + fn() + "\n" + m.group(2), text)
    tmp = readme.with_name(".README.md.tmp")
    tmp.write_text(text)
    os.replace(tmp, readme)
    return 0


if __name__ == "__main__":
    sys.exit(main())
