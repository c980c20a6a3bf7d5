"""The backbone fine-tuned through the policy's loss against its parent: held-out accuracy and what the run cost.

    python benchmarks/studies/finetuned_backbone.py [--model artifacts/perception/finetuned] [--dir docs/results/perceived_state]

Reads the ``eval.json`` that ``vlapro perception finetune --test-frames ...`` writes beside the weights (both
backbones measured by ``evaluate_perception`` on the same held-out frames of unseen tasks) and writes
``finetuned_backbone.{json,md}`` into ``--dir``: the median error per target, overall and per visual condition,
parent against fine-tuned, and the run's settings, CPU and wall time and fixed-batch losses.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlapro_envs.storage import atomic_write_text, dumps_json

CONDITIONS = ("clean", "medium", "textures", "camera")
"""The visual conditions the table shows beside all of them together (``medium`` is ``visual="randomized"``)."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="artifacts/perception/finetuned")
    ap.add_argument("--dir", default="docs/results/perceived_state")
    args = ap.parse_args(argv)
    path = Path(args.model) / "eval.json"
    if not path.is_file():
        raise SystemExit(f"{path}: missing; run `vlapro perception finetune ... --test-frames FRAMES` first")
    ev = json.loads(path.read_text())
    ft, acc = ev["finetuned"], ev["accuracy"]
    if not acc:
        raise SystemExit(f"{path}: has no accuracy (the run had no --test-frames)")
    cols = ["all", *[c for c in CONDITIONS if c in acc["parent"]["targets"]["obj"].get("per_visual", {})]]
    out = {"question": "Does fine-tuning the shipped backbone through the policy's BC loss keep its readout accurate?",
           "script": "python benchmarks/studies/finetuned_backbone.py", "model": args.model,
           "test_frames": acc["frames"], "frames": acc["finetuned"]["frames"], "run": {k: ft[k] for k in (
               "command", "parent", "parent_sha256", "demos", "frames", "tasks", "windows", "frames_count", "policy_init",
               "config", "cpu_s", "wall_s", "threads", "fixed_batch_losses")}, "median_cm": {}}
    out["run"]["replay"] = ft.get("replay")
    how = ("through the policy's loss" if ft["config"].get("policy_weight", 1.0) else
           "on its own perception loss alone (policy_weight 0: the control)")
    if ft.get("replay"):
        how += (f", rehearsing {ft['replay']['count']} frames of `{ft['replay']['frames']}` "
                f"(weight {ft['config']['replay_weight']}, {ft['config']['replay_batch']} a step)")
    lines = [f"# The backbone fine-tuned {how}, against the shipped one", "",
             f"Written by `{out['script']}` from `{args.model}/eval.json`. Command: `{ft['command']}` "
             f"({ft['config']['steps']} steps of batch {ft['config']['batch']} on {ft['windows']} demo windows of "
             f"{len(ft['tasks'])} tasks, {ft['frames_count']} frames; {ft['wall_s']:.0f} s wall, {ft['cpu_s']:.0f} s CPU "
             f"on {ft['threads']} thread(s)). Parent: {ft['parent']} (sha256 {ft['parent_sha256'][:12]}...).", "",
             f"Fixed batch of 256 demo windows (no shift): BC loss {ft['fixed_batch_losses']['before']['bc']:.4f} -> "
             f"{ft['fixed_batch_losses']['after']['bc']:.4f}, perception loss "
             f"{ft['fixed_batch_losses']['before']['aux']:.3f} -> {ft['fixed_batch_losses']['after']['aux']:.3f}.", "",
             f"Median error (cm; grip x100) on the {acc['finetuned']['frames']} held-out frames of the unseen tasks "
             f"(`{acc['frames']}`, role test), shipped / fine-tuned:", "",
             "| target | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for t, row in acc["finetuned"]["targets"].items():
        par = acc["parent"]["targets"][t]
        cells, vals = [], {}
        for c in cols:
            a = par["median"] if c == "all" else par["per_visual"][c]
            b = row["median"] if c == "all" else row["per_visual"][c]
            vals[c] = {"shipped": a, "finetuned": b}
            cells.append(f"{a:.2f} / {b:.2f}")
        out["median_cm"][t] = vals
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    root = Path(args.dir)
    atomic_write_text(root / "finetuned_backbone.json", dumps_json(out))
    atomic_write_text(root / "finetuned_backbone.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
