"""Learned extractor on a track's unseen tasks: shared trunk vs factored (one network per field).

    python benchmarks/studies/extractor_compose.py [--track paper] [--train-eps 5] [--test-eps 3] [--seeds 0,1] [--epochs 30]

Both architectures of :class:`vlapro_envs.policies.extractors.LearnedExtractor` are trained on the
track's seen tasks' scripted demonstrations (MiniLM instruction embeddings, the evaluation's
default) and run as the memory wrapper runs them (chunk boundaries every ``--chunk`` steps, the
history made of their own predictions) on demonstrations of the track's unseen tasks. Per task:
each field's accuracy, all four right, and *retrieval agreement*: the share of chunks where the
predicted state's top-1 memory under eq. 4 (exact-match fields, the track's memories) is the
one the oracle state retrieves. Demonstrations go to a temporary folder. Writes
``docs/results/extractor/extractor_compose_<track>.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vlapro_envs.experiments.results import environment, markdown_table, write_json, write_text

DOCS = Path(__file__).resolve().parents[2] / "docs"
FIELDS = ("action", "entity_shape", "ee_orientation", "target_point", "all")


def agreement(ex, episodes, memories, chunk: int) -> float:
    """Share of chunk boundaries where the prediction's eq. 4 top-1 memory is the oracle state's."""
    from vlapro_envs.schema import ProceduralState
    from vlapro_envs.policies.extractors import append_dedup
    from vlapro_envs.tracks import exact_similarity

    def top(z):
        return max(memories, key=lambda m: (max(exact_similarity(z, y) for y in m.procedural_states), m.name)).name

    hits = n = 0
    for ep in episodes:
        ex.reset(ep.instruction)
        history: list = []
        states = [ProceduralState.from_dict(s) for s in ep.procedural_states]
        for t in range(0, len(states), chunk):
            pred = ex(ep.observations[t], {}, history)
            hits += top(pred) == top(states[t])
            n += 1
            append_dedup(history, pred)
    return hits / max(1, n)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="paper")
    ap.add_argument("--train-eps", type=int, default=5)
    ap.add_argument("--test-eps", type=int, default=3)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--embedder", default="minilm", help="instruction embedder (vlapro_envs.experiments.embedders)")
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args(argv)

    import torch

    import vlapro_envs
    from vlapro_envs.experiments.demos import load_demos, record_demos
    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.policies.learned_extractor import LearnedExtractor
    from vlapro_envs.tracks import get_track

    torch.set_num_threads(1)
    track = get_track(args.track)
    seeds = [int(s) for s in args.seeds.split(",")]
    emb = resolve_embedder(args.embedder)
    memories = [vlapro_envs.get_task(m) for m in track.memories]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="extractor-compose-") as root:
        for t in track.seen:
            record_demos(t, n_episodes=args.train_eps, root=root, progress=False)
        for t in track.unseen_tasks:
            record_demos(t, n_episodes=args.test_eps, root=root, progress=False)
        train = [e for t in track.seen for e in load_demos(t, root=root)]
        test = {t: load_demos(t, root=root) for t in track.unseen_tasks}
    rec_wall = time.perf_counter() - t0
    results: dict = {}
    for arch in ("shared", "factored"):
        per_seed = []
        for seed in seeds:
            ex = LearnedExtractor.fit(train, emb, epochs=args.epochs, seed=seed, architecture=arch, progress=False)
            row = {}
            for t, eps in test.items():
                acc = ex.evaluate(eps, chunk_len=args.chunk)
                acc["retrieval_agreement"] = agreement(ex, eps, memories, args.chunk)
                row[t] = acc
            row["seen (train)"] = ex.evaluate(train, chunk_len=args.chunk)
            per_seed.append(row)
        keys = (*FIELDS, "retrieval_agreement")
        results[arch] = {t: {k: float(np.mean([r[t][k] for r in per_seed])) for k in keys if k in per_seed[0][t]}
                         for t in per_seed[0]}
        unseen = [t for t in per_seed[0] if t != "seen (train)"]
        results[arch]["unseen mean"] = {k: float(np.mean([results[arch][t][k] for t in unseen])) for k in keys}
    wall = time.perf_counter() - t0

    rows = []
    for t in [*track.unseen_tasks, "unseen mean", "seen (train)"]:
        cells = [t]
        for arch in ("shared", "factored"):
            r = results[arch][t]
            cells += [f"{r['all']:.2f}", f"{r['entity_shape']:.2f}", f"{r['target_point']:.2f}",
                      f"{r['retrieval_agreement']:.2f}" if "retrieval_agreement" in r else ""]
        rows.append(cells)
    head = ("task", "shared: all four", "shared: entity", "shared: target", "shared: retrieval agreement",
            "factored: all four", "factored: entity", "factored: target", "factored: retrieval agreement")
    table = markdown_table(head, rows)
    full = {arch: {t: {k: round(v, 3) for k, v in r.items()} for t, r in results[arch].items()} for arch in results}
    print(table)
    print(f"\nwall {wall:.0f} s (demos {rec_wall:.0f} s); seeds {seeds}, {args.epochs} epochs, chunk {args.chunk}")
    if args.no_save:
        return 0
    out = DOCS / "results" / "extractor" / f"extractor_compose_{track.name}"
    write_json(out.with_suffix(".json"), {
        "description": "Learned extractor, shared trunk vs factored, trained on the track's seen demos, "
                       "run on its unseen tasks' demos with its own predictions as history; means over seeds.",
        "track": track.name, "seeds": seeds, "epochs": args.epochs, "chunk": args.chunk,
        "train_episodes_per_task": args.train_eps, "test_episodes_per_task": args.test_eps,
        "embedder": args.embedder, "environment": environment(), "wall_s": round(wall, 1), "results": full})
    write_text(out.with_suffix(".md"),
               f"# Learned extractor on the {track.name} track's unseen tasks\n\n"
               f"Trained on {args.train_eps} demonstrations of each seen task ({args.embedder} instruction "
               f"embeddings, {args.epochs} epochs), run on {args.test_eps} demonstrations of each unseen task as "
               f"the wrapper runs it (a query every {args.chunk} steps, its own predictions as history); means over "
               f"training seeds {seeds}. *retrieval agreement*: share of queries whose eq. 4 top-1 memory "
               "(exact-match fields) is the oracle state's. Produced by "
               f"`python benchmarks/studies/extractor_compose.py --track {track.name}`.\n\n" + table
               + f"\n\nPer-field accuracies of every task: `{out.with_suffix('.json').name}`.\n\n"
               f"![accuracy]({out.with_suffix('.png').name})\n")
    _plot(results, [*track.unseen_tasks], out.with_suffix(".png"))
    print(f"wrote {out}.{{json,md,png}}")
    return 0


def _plot(results, tasks, path: Path) -> None:

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, key, title in zip(axes, ("all", "retrieval_agreement"), ("all four fields right", "retrieval agreement")):
        for i, arch in enumerate(("shared", "factored")):
            ax.bar([j + (i - 0.5) * 0.4 for j in range(len(tasks))], [results[arch][t][key] for t in tasks], 0.4, label=arch)
        ax.set_xticks(range(len(tasks)), tasks, rotation=40, ha="right", fontsize=7)
        ax.set_title(title)
        ax.set_ylim(0, 1.05)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    from vlapro_envs.experiments.report import save_figure

    save_figure(fig, path, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
