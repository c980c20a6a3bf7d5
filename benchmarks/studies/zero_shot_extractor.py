"""Zero-shot procedural-state extractor (VLA-Pro eq. 3, no training): per-field accuracy on a track's tasks.

    python benchmarks/studies/zero_shot_extractor.py [--track paper] [--episodes 3] [--chunk 1] [--noise 0.02]

Scripted-expert demonstrations of every seen and unseen task of the track are recorded to a
temporary folder; each extractor then runs on them as the memory wrapper runs it (a query every
``--chunk`` steps from the observation alone, ``info`` empty, its own predictions as the history)
and is scored against the demonstration's ground truth ``procedural_state`` field by field. Rows:

* ``zero_shot``: instruction + state (the simulator's object and goal slots: perfect perception);
* ``zero_shot+noise``: the same with Gaussian noise of ``--noise`` m on the object and goal slots
  (a stand-in for a perceived state; no frame readout is run here);
* ``zero_shot_proprio``: instruction + proprioception (hand and gripper only);
* ``zero_shot[embedder only]``: keyword rules off: every field from the MiniLM embedder;
* ``learned``: the trained :class:`~vlapro_envs.policies.learned_extractor.LearnedExtractor` at
  ``--learned`` (trained on seen labels; skipped when the folder is absent).

Writes ``docs/results/extractor/zero_shot_accuracy.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vlapro_envs.experiments.results import environment, markdown_table, write_json, write_text

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
KEYS = ("action", "entity_shape", "ee_orientation", "target_point", "all")


def evaluate(ex, episodes, chunk: int, noise: float = 0.0, seed: int = 0) -> dict[str, float]:
    """Per-field accuracy of ``ex`` over ``episodes``, queried every ``chunk`` steps with an empty ``info``."""
    from vlapro_envs.policies.extractors import append_dedup
    from vlapro_envs.schema import ProceduralState

    rng = np.random.default_rng(seed)
    right = np.zeros(5)
    n = 0
    for ep in episodes:
        ex.reset(ep.instruction)
        history: list = []
        states = [ProceduralState.from_dict(s) for s in ep.procedural_states]
        for t in range(0, len(states), chunk):
            obs = np.array(ep.observations[t], dtype=np.float64)
            if noise:
                for sl in (slice(4, 7), slice(36, 39)):
                    obs[sl] += rng.normal(0.0, noise, 3)
            pred = ex(obs, {}, history)
            hit = np.asarray(pred.key()) == np.asarray(states[t].key())
            right += np.append(hit, hit.all())
            n += 1
            append_dedup(history, pred)
    return {**{k: float(v) for k, v in zip(KEYS, right / max(1, n))}, "n": n}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="paper")
    ap.add_argument("--episodes", type=int, default=3, help="demonstrations per task")
    ap.add_argument("--chunk", type=int, default=1, help="query every this many steps (the wrapper: the policy's H)")
    ap.add_argument("--noise", type=float, default=0.02, help="std (m) of the noise row on the object and goal slots")
    ap.add_argument("--learned", default=str(ROOT / "artifacts" / "quick" / "seed_0" / "learned_extractor"))
    ap.add_argument("--no-save", action="store_true")
    args = ap.parse_args(argv)

    import torch

    from vlapro_envs.experiments.demos import load_demos, record_demos
    from vlapro_envs.memory.embedders import MiniLMEmbedder
    from vlapro_envs.policies.zero_shot_extractor import ZeroShotExtractor
    from vlapro_envs.tracks import get_track

    torch.set_num_threads(1)
    track = get_track(args.track)
    emb = MiniLMEmbedder()
    t0 = time.perf_counter()
    tasks = {"unseen": list(track.unseen_tasks), "seen": list(track.seen)}
    with tempfile.TemporaryDirectory(prefix="zero-shot-") as root:
        for t in tasks["unseen"] + tasks["seen"]:
            record_demos(t, n_episodes=args.episodes, root=root, progress=False)
        demos = {t: load_demos(t, root=root) for t in tasks["unseen"] + tasks["seen"]}
    rec_wall = time.perf_counter() - t0

    rows = {
        "zero_shot": (ZeroShotExtractor(emb), 0.0),
        f"zero_shot+noise{args.noise:g}": (ZeroShotExtractor(emb), args.noise),
        "zero_shot_proprio": (ZeroShotExtractor(emb, perception="proprio"), 0.0),
        "zero_shot[embedder only]": (ZeroShotExtractor(emb, keywords=False), 0.0),
    }
    learned_note = None
    if Path(args.learned).is_dir():
        from vlapro_envs.policies.learned_extractor import LearnedExtractor

        rows["learned"] = (LearnedExtractor.load(args.learned, emb), 0.0)
        learned_note = str(Path(args.learned).resolve().relative_to(ROOT)) if Path(args.learned).resolve().is_relative_to(ROOT) else args.learned
    results: dict = {}
    for name, (ex, noise) in rows.items():
        per = {t: evaluate(ex, demos[t], args.chunk, noise) for t in demos}
        for split, ts in tasks.items():
            per[f"{split} mean"] = {k: float(np.mean([per[t][k] for t in ts])) for k in KEYS}
            per[f"{split} min"] = {k: float(np.min([per[t][k] for t in ts])) for k in KEYS}
        results[name] = per
    wall = time.perf_counter() - t0

    names = list(rows)
    head = ("task", "split", *[f"{n}: all four" for n in names], "zero_shot: a / o / e / p")
    lines = []
    for split, ts in tasks.items():
        for t in [*ts, f"{split} mean", f"{split} min"]:
            z = results["zero_shot"][t]
            lines.append([t, split, *[f"{results[n][t]['all']:.2f}" for n in names],
                          " / ".join(f"{z[k]:.2f}" for k in KEYS[:4])])
    table = markdown_table(head, lines)
    print(table)
    print(f"\nwall {wall:.0f} s (demos {rec_wall:.0f} s)")
    if args.no_save:
        return 0
    cmd = "python benchmarks/studies/zero_shot_extractor.py" + "".join(
        f" --{k} {v}" for k, v in (("track", args.track), ("episodes", args.episodes), ("chunk", args.chunk), ("noise", args.noise)))
    out = DOCS / "results" / "extractor" / "zero_shot_accuracy"
    full = {n: {t: {k: round(v, 4) for k, v in r.items()} for t, r in per.items()} for n, per in results.items()}
    write_json(out.with_suffix(".json"), {
        "description": "Per-field accuracy of the zero-shot extractor (no training) and its variants against the "
                       "ground-truth procedural state, on scripted-expert demonstrations; info is never given.",
        "command": cmd, "track": track.name, "episodes_per_task": args.episodes, "chunk": args.chunk,
        "noise_m": args.noise, "learned_extractor": learned_note, "embedder": emb.id, "tasks": tasks,
        "environment": environment(), "wall_s": round(wall, 1), "results": full})
    learned_line = (f"`learned`: the trained learned extractor at `{learned_note}` (trained on seen tasks' labels: "
                    "not zero-shot; shown for reference).\n" if learned_note else "`learned`: not run (no trained extractor found).\n")
    write_text(out.with_suffix(".md"),
               f"# Zero-shot procedural-state extractor on the {track.name} track\n\n"
               f"Produced by `{cmd}` ({wall:.0f} s). {args.episodes} scripted-expert demonstrations per task, a query every "
               f"{args.chunk} step(s) from the observation alone (an empty `info`), the extractor's own predictions as "
               "its history, scored against the demonstration's `procedural_state`. *all four*: every scored field "
               "right; the last column gives the `zero_shot` row's action / entity shape / ee orientation / target "
               "point accuracies.\n\n"
               "Rows: `zero_shot`: instruction + state (the simulator's object and goal slots); "
               f"`zero_shot+noise{args.noise:g}`: the same with {args.noise:g} m Gaussian noise on those slots (a stand-in "
               "for perception; no frame readout was run); `zero_shot_proprio`: instruction + hand and gripper only; "
               "`zero_shot[embedder only]`: keyword rules off, every field from the MiniLM embedder. "
               + learned_line + "\n" + table + f"\n\nEvery field of every task and row: `{out.with_suffix('.json').name}`.\n")
    print(f"wrote {out}.{{json,md}}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
