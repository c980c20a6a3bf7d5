"""The mended learned extractor (``learned_tokens``) vs the learned one and the zero-shot one, per field, on a track's unseen tasks.

    python benchmarks/studies/extractor_tokens.py [--track paper] [--train-eps 15] [--test-eps 5] [--seeds 0,1] [--chunk 8]

The track's seen tasks' scripted demonstrations (``--train-eps`` each, the quick build's 15 by
default) train :class:`~vlapro_envs.policies.learned_extractor.LearnedExtractor` (``learned``, the
factored default, 30 epochs) and :class:`~vlapro_envs.policies.token_extractor.TokenExtractor`
(``learned_tokens``, its config's defaults) per seed, with MiniLM; the zero-shot extractor is trained
on nothing. Each runs on ``--test-eps`` demonstrations of every unseen task as the memory wrapper runs
it (a query every ``--chunk`` steps, ``info`` empty, its own predictions as the history) and is scored
field by field against the demonstration's ``procedural_state``. Rows ``learned_tokens[perceived]``
and ``zero_shot[perceived]`` read the state with the slots no perception backbone fills (7-17, 25-35:
``PerceivedStateWrapper(privileged="zero")``) set to zero. Demonstrations go to a temporary folder.
Writes ``docs/results/extractor/extractor_tokens_<track>.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vlapro_envs.experiments.results import environment, markdown_table, run_line, write_json, write_text

DOCS = Path(__file__).resolve().parents[2] / "docs"
KEYS = ("action", "entity_shape", "ee_orientation", "target_point", "all")
HIDDEN = [*range(7, 18), *range(25, 36)]
ROWS = ("learned", "learned_tokens", "learned_tokens[perceived]", "zero_shot", "zero_shot[perceived]")


def evaluate(ex, episodes, chunk: int, hide: bool = False) -> dict[str, float]:
    """Per-field accuracy of ``ex`` along ``episodes`` (a query every ``chunk`` steps, its own predictions as
    history: :func:`~vlapro_envs.policies.extractors.field_accuracy`); ``hide``: the privileged slots zeroed first."""
    from vlapro_envs.policies.extractors import field_accuracy

    def seen(ep):
        obs = np.array(ep.observations, dtype=np.float64)
        if hide:
            obs[:, HIDDEN] = 0.0
        return {"observations": obs, "procedural_states": ep.procedural_states, "instruction": ep.instruction}

    return field_accuracy(ex, [seen(ep) for ep in episodes], chunk_len=chunk)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="paper")
    ap.add_argument("--train-eps", type=int, default=15)
    ap.add_argument("--test-eps", type=int, default=5)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--learned-epochs", type=int, default=30)
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args(argv)

    import torch

    from vlapro_envs.experiments.demos import load_demos, record_demos
    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.policies.learned_extractor import LearnedExtractor
    from vlapro_envs.policies.token_extractor import TokenExtractor, TokenExtractorConfig
    from vlapro_envs.policies.zero_shot_extractor import ZeroShotExtractor
    from vlapro_envs.tracks import get_track

    torch.set_num_threads(1)
    track = get_track(args.track)
    seeds = [int(s) for s in args.seeds.split(",")]
    emb = resolve_embedder("minilm")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="extractor-tokens-") as root:
        for t in track.seen:
            record_demos(t, n_episodes=args.train_eps, root=root, progress=False)
        for t in track.unseen_tasks:
            record_demos(t, n_episodes=args.test_eps, root=root, seed=2000, progress=False)
        train = [e for t in track.seen for e in load_demos(t, root=root)]
        test = {t: load_demos(t, root=root) for t in track.unseen_tasks}
    rec_wall = time.perf_counter() - t0
    per_seed: dict[str, list[dict]] = {r: [] for r in ROWS}
    fit_wall: dict[str, list[float]] = {"learned": [], "learned_tokens": []}
    zs = ZeroShotExtractor(emb)
    for seed in seeds:
        t1 = time.perf_counter()
        learned = LearnedExtractor.fit(train, emb, epochs=args.learned_epochs, seed=seed, progress=False)
        fit_wall["learned"].append(time.perf_counter() - t1)
        t1 = time.perf_counter()
        tokens = TokenExtractor.fit(train, emb, TokenExtractorConfig(seed=seed))
        fit_wall["learned_tokens"].append(time.perf_counter() - t1)
        for name, ex, hide in (("learned", learned, False), ("learned_tokens", tokens, False),
                               ("learned_tokens[perceived]", tokens, True)):
            per_seed[name].append({t: evaluate(ex, eps, args.chunk, hide) for t, eps in test.items()})
    for name, hide in (("zero_shot", False), ("zero_shot[perceived]", True)):  # trained on nothing: one run
        per_seed[name].append({t: evaluate(zs, eps, args.chunk, hide) for t, eps in test.items()})
    results: dict = {}
    for name, runs in per_seed.items():
        results[name] = {t: {k: float(np.mean([r[t][k] for r in runs])) for k in KEYS} for t in test}
        results[name]["unseen mean"] = {k: float(np.mean([results[name][t][k] for t in test])) for k in KEYS}
        results[name]["unseen min"] = {k: float(np.min([results[name][t][k] for t in test])) for k in KEYS}
        results[name]["tasks with every field >= 0.9"] = {
            "count": int(sum(all(results[name][t][k] >= 0.9 for k in KEYS[:4]) for t in test))}
    wall = time.perf_counter() - t0

    rows = []
    for t in [*track.unseen_tasks, "unseen mean", "unseen min"]:
        cells = [t] + [f"{results[n][t]['all']:.2f}" for n in ROWS]
        r = results["learned_tokens"][t]
        cells.append(" / ".join(f"{r[k]:.2f}" for k in KEYS[:4]))
        rows.append(cells)
    rows.append(["tasks with every field >= 0.9"] + [str(results[n]["tasks with every field >= 0.9"]["count"]) for n in ROWS] + [""])
    head = ("task", *(f"{n}: all four" for n in ROWS), "learned_tokens: a / o / e / p")
    table = markdown_table(head, rows)
    print(table)
    print(f"\nwall {wall:.0f} s (demos {rec_wall:.0f} s); seeds {seeds}; fit s {fit_wall}")
    if args.no_save:
        return 0
    out = DOCS / "results" / "extractor" / f"extractor_tokens_{track.name}"
    cmd = run_line("studies/extractor_tokens.py", argv)
    full = {n: {t: {k: round(v, 3) for k, v in r.items()} for t, r in res.items()} for n, res in results.items()}
    write_json(out.with_suffix(".json"), {
        "description": "Per-field accuracy on the track's unseen tasks of the learned extractor, the mended one "
                       "(learned_tokens) and the zero-shot one, run as the memory wrapper runs them; means over seeds.",
        "command": cmd, "track": track.name, "seeds": seeds, "chunk": args.chunk, "learned_epochs": args.learned_epochs,
        "token_config": TokenExtractorConfig().to_dict(), "train_episodes_per_task": args.train_eps,
        "test_episodes_per_task": args.test_eps, "test_demo_seed": 2000, "environment": environment(),
        "wall_s": round(wall, 1), "fit_wall_s": {k: [round(x, 1) for x in v] for k, v in fit_wall.items()},
        "results": full})
    write_text(out.with_suffix(".md"),
               f"# The mended learned extractor on the {track.name} track's unseen tasks\n\n"
               f"Produced by {cmd} ({wall:.0f} s). Trained on "
               f"{args.train_eps} scripted demonstrations of each seen task (MiniLM; `learned`: the factored "
               f"LearnedExtractor, {args.learned_epochs} epochs; `learned_tokens`: TokenExtractor, its defaults), run "
               f"on {args.test_eps} demonstrations of each unseen task (seed 2000, paraphrased instructions) as the "
               f"wrapper runs it: a query every {args.chunk} steps, `info` empty, its own predictions as history. "
               f"Means over training seeds {seeds} (the zero-shot rows train on nothing). *all four*: every scored "
               "field right. `[perceived]`: the state's slots 7-17 and 25-35 (what no backbone fills) zeroed, as "
               "`PerceivedStateWrapper(privileged=\"zero\")` gives them.\n\n" + table
               + f"\n\nEvery field of every task and row: `{out.with_suffix('.json').name}`.\n\n"
               f"![accuracy]({out.with_suffix('.png').name})\n")
    _plot(results, list(track.unseen_tasks), out.with_suffix(".png"))
    print(f"wrote {out}.{{json,md,png}}")
    return 0


def _plot(results, tasks, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ("learned", "learned_tokens", "zero_shot")
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, key, title in zip(axes, ("all", "target_point"), ("all four fields right", "target point")):
        for i, n in enumerate(names):
            ax.bar([j + (i - 1) * 0.27 for j in range(len(tasks))], [results[n][t][key] for t in tasks], 0.27, label=n)
        ax.set_xticks(range(len(tasks)), tasks, rotation=40, ha="right", fontsize=7)
        ax.set_title(title)
        ax.set_ylim(0, 1.05)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    from vlapro_envs.experiments.report import save_figure

    save_figure(fig, path, dpi=120)


if __name__ == "__main__":
    sys.exit(main())
