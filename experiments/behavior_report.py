"""BehaviorVLA's ablation result (``benchmarks/behaviorvla_eval.py``'s JSON) as Markdown tables and PNG figures.

:func:`ablation_markdown` renders the tables of ``docs/results/behaviorvla_ablation/`` from the
result dict alone, so a committed table re-renders from its JSON; :func:`ablation_plots` draws the
paper's figures from it: the table-3 bars, the lambda sweep (fig. 4), the K sweep (fig. 5) and
the prototype map (fig. 7). Figures go through the one figure writer
(:func:`vlapro_envs.experiments.report.save_figure`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from vlapro_envs.experiments.report import save_figure
from vlapro_envs.experiments.results import markdown_table

__all__ = ["PAPER_MASK", "ablation_markdown", "ablation_plots"]

PAPER_MASK = "behaviorvla (paper mask m in {0,1})"
"""The row of the full model trained with the paper's mask m in {0, 1} (eq. 19)."""


def ablation_plots(result: dict, out_dir: str | Path, bank_path: str | Path | None = None) -> list[str]:
    """The ablation bars (seen and unseen tasks), the lambda and K sweeps (fig. 4, 5) and, with ``bank_path``, a
    2-D PCA of the prototype bank's ``z_proto`` coloured by task (fig. 7), as PNGs in ``out_dir``; their paths."""
    out_dir = Path(out_dir)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    abl = result["ablation"]
    names = list(abl["seen"])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2 + 0.2 * -(-len(names) // 2)), sharey=True, layout="constrained")
    w = 0.8 / len(names)
    for ax, split in zip(axes, ("seen", "unseen")):
        tasks = result["tasks"][split]
        for i, n in enumerate(names):
            rates = [abl[split][n][t]["successes"] / abl[split][n][t]["trials"] for t in tasks]
            ax.bar(np.arange(len(tasks)) + i * w, rates, w, color=f"C{i}",
                   label=f"{n} (seen {abl['seen'][n]['mean']:.2f}, unseen {abl['unseen'][n]['mean']:.2f})")
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - w / 2, tasks, rotation=20, ha="right", fontsize=8)
        ax.set_title(f"{split} tasks")
        ax.set_ylim(0, 1.0)
    axes[0].set_ylabel("success rate")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize=8)
    files.append(_save(fig, out_dir / "behaviorvla_ablation.png"))
    for name, xlabel in (("lambda", "guidance strength lambda"), ("k", "retrieved prototypes K")):
        sweep = result.get(f"{name}_sweep")
        if not sweep:
            continue
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        curves = [(sweep, "prior strength drawn in training", "-")]
        if name == "lambda" and result.get("lambda_sweep_paper_mask"):
            curves.append((result["lambda_sweep_paper_mask"], "paper mask", "--"))
        if name == "lambda" and result.get("lambda_sweep_earlier_build"):
            curves.append((result["lambda_sweep_earlier_build"], "earlier build", ":"))
        for sw, label, ls in curves:
            for split in ("seen", "unseen"):
                xs = sorted(sw[split], key=float)
                ys = [sw[split][x]["mean"] for x in xs]
                lo = [sw[split][x]["ci95"][0] for x in xs]
                hi = [sw[split][x]["ci95"][1] for x in xs]
                ax.errorbar([float(x) for x in xs], ys, yerr=[np.subtract(ys, lo), np.subtract(hi, ys)], marker="o",
                            capsize=3, ls=ls, label=f"{split}, {label}" if len(curves) > 1 else split)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mean success")
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        files.append(_save(fig, out_dir / f"behaviorvla_{name}.png"))
    if bank_path is not None:
        from vlapro_envs.memory.prototypes import PrototypeBank

        bank = PrototypeBank.load(bank_path)
        z = bank.prototypes.numpy()
        zc = z - z.mean(0)
        _, _, vt = np.linalg.svd(zc, full_matrices=False)
        xy = zc @ vt[:2].T
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for t in sorted(set(bank.tasks)):
            m = np.array([x == t for x in bank.tasks])
            ax.scatter(xy[m, 0], xy[m, 1], s=12, label=t)
        ax.set_title("behavior prototypes z_proto (PCA, seed 0)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        files.append(_save(fig, out_dir / "behaviorvla_prototypes.png"))
    return files


def _save(fig: Any, path: Path) -> str:
    return save_figure(fig, path, dpi=110)


def _pct(c: dict) -> str:
    return f"{c['successes']}/{c['trials']}"


def ablation_markdown(result: dict, *, paper_mask: str = PAPER_MASK, task_out_twins: Mapping[str, str] | None = None,
                      earlier_build: str = "") -> str:
    """The Markdown of an ablation result: table 3 per split with the paired differences to the flow, the
    normalisation comparisons, the sweeps, the extra rows' comparisons, the task-memory rows and the prior's fit.

    ``paper_mask`` names the paper-mask row, ``task_out_twins`` maps each leave-task-out row to its twin, and
    ``earlier_build`` is the file the earlier build's lambda sweep came from (named in its heading)."""
    twins = dict(task_out_twins or {})
    lines = [f"# BehaviorVLA on the suite ({result['run_line']})", ""]
    if result.get("size"):
        z = result["size"]
        lines += [f"Model size: preset `{z['preset']}` (VBE L = {z['vbe_layers']}, D = {z['d_model']}); "
                  f"{z['stage1_steps']} stage-1 and {z['stage2_steps']} stage-2 steps.", ""]
    if result.get("train_tasks"):
        lines += [f"Training tasks ({len(result['train_tasks'])}): {', '.join(result['train_tasks'])}.", ""]
    for split in ("seen", "unseen"):
        tasks = result["tasks"][split]
        rows = []
        for name, row in result["ablation"][split].items():
            vbe, pbd = result["ablations"][name]
            vs = result.get("versus_flow", {}).get(split, {}).get(name)
            diff = "" if vs is None else f"{vs['diff']:+.2f} [{vs['diff_ci95'][0]:+.2f}, {vs['diff_ci95'][1]:+.2f}]"
            rows.append([name, "x" if vbe else "", "x" if pbd else "", *(_pct(row[t]) for t in tasks),
                         f"{row['mean']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]", diff])
        lines += [f"## Table 3 ablation, {split} tasks", "",
                  "Successes / trials pooled over the training seeds; guidance lambda = 1 (the config default) "
                  "where the PBD is on unless the row names another; K = 5.", "",
                  markdown_table(["config", "VBE", "PBD", *tasks, "mean [95% CI]", "minus flow [95% CI]"], rows),
                  "", "Minus flow: the mean paired difference over (training seed, task), rliable's stratified "
                  "bootstrap 95 % CI.", ""]
    for key, pooled, title in (("versus_per_task_statistics", "behaviorvla", ""),
                               ("versus_per_task_statistics_paper_mask", paper_mask, " (the paper's mask m in {0, 1})")):
        if not result.get(key):
            continue
        vs = result[key]
        rows = [[name, *(f"{vs[sp][name]['diff']:+.2f} [{vs[sp][name]['diff_ci95'][0]:+.2f}, "
                         f"{vs[sp][name]['diff_ci95'][1]:+.2f}]" for sp in ("seen", "unseen"))]
                for name in vs["seen"]]
        lines += [f"## Normalisation of the VBE's inputs, against the paper's per-task statistics{title}", "",
                  f"`{pooled}` normalises with pooled statistics (its VBE trained so); the per-task and retrieved rows "
                  "share a VBE trained on per-task statistics and differ only at inference. Mean paired difference "
                  "over (training seed, task) [95 % CI].", "",
                  markdown_table(["row", "seen minus per-task", "unseen minus per-task"], rows), ""]
    owner = {"lambda_sweep_paper_mask": paper_mask, "lambda_sweep_earlier_build": f"the earlier build, from {earlier_build}"}
    sweeps = [(label, result.get(key), owner.get(key, "full model"))
              for key, label in (("lambda_sweep", "lambda"), ("lambda_sweep_paper_mask", "lambda"),
                                 ("lambda_sweep_earlier_build", "lambda"), ("k_sweep", "K"))]
    sweeps += [("lambda", sw, row) for row, sw in result.get("lambda_sweep_prev_action_dropout", {}).items()]
    for label, sweep, model in sweeps:
        if not sweep:
            continue
        rows = []
        for split in ("seen", "unseen"):
            for x in sorted(sweep[split], key=float):
                c = sweep[split][x]
                rows.append([split, x, f"{c['mean']:.2f} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"])
        lines += [f"## Sweep over {label} ({model})", "", markdown_table(["split", label, "mean [95% CI]"], rows), ""]
    if result.get("versus_paper_mask"):
        vs = result["versus_paper_mask"]
        rows = [[name, *(f"{vs[sp][name]['diff']:+.2f} [{vs[sp][name]['diff_ci95'][0]:+.2f}, "
                         f"{vs[sp][name]['diff_ci95'][1]:+.2f}]" for sp in ("seen", "unseen"))]
                for name in vs["seen"]]
        lines += [f"## The VBE trained with a_(t-1) dropped, against `{paper_mask}`", "",
                  "The same full model (the paper's mask) on a stage-1 VBE trained with each step's previous action "
                  "zeroed at the row's rate (ours; `Stage1Config.prev_action_dropout`). Mean paired difference over "
                  "(training seed, task) [95 % CI].", "",
                  markdown_table(["row", "seen minus paper mask", "unseen minus paper mask"], rows), ""]
    if result.get("versus_task_out_twin"):
        vs = result["versus_task_out_twin"]
        rows = [[name, twins[name], *(f"{vs[sp][name]['diff']:+.2f} [{vs[sp][name]['diff_ci95'][0]:+.2f}, "
                                               f"{vs[sp][name]['diff_ci95'][1]:+.2f}]" for sp in ("seen", "unseen"))]
                for name in vs["seen"]]
        lines += ["## The readers of z_proto trained on other tasks' prototypes too", "",
                  "Each row is its twin trained on the same VBE and bank, except that a share of its stage-2 rows (the "
                  "row's number, `BehaviorVLAConfig.proto_task_out`, ours) read "
                  "the prototype retrieved with the episode's own task left out of the bank, as an unseen task's "
                  "always is. Mean paired difference "
                  "over (training seed, task) [95 % CI].", "",
                  markdown_table(["row", "twin", "seen minus twin", "unseen minus twin"], rows), ""]
    if result.get("phase_action"):
        seeds = result["seeds"]
        rows = []
        for model, pa in result["phase_action"].items():
            for split in ("seen", "unseen"):
                for name, row in pa[split].items():
                    vs = pa[f"{split}_versus_executed"].get(name)
                    diff = ("" if vs is None else
                            f"{vs['diff']:+.2f} [{vs['diff_ci95'][0]:+.2f}, {vs['diff_ci95'][1]:+.2f}]")
                    rows.append([model, split, name, *(f"{row['per_seed'][str(sd)]:.2f}" for sd in seeds),
                                 f"{row['mean']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]", diff])
        lines += ["## Which a_(t-1) the phase step reads", "",
                  "Eq. 7 updates the phase state from (O_t, a_(t-1)): `executed` is the paper's (the policy's own "
                  "last action, the table row); `expert` feeds the scripted expert's action at the same state, "
                  "`none` feeds no action (zeros in the VBE's normalised units, as at an episode's first step). "
                  "Mean success per training seed, pooled mean [95 % CI], and the mean paired difference to "
                  "`executed` over (training seed, task) [95 % CI].", "",
                  markdown_table(["model", "split", "a_(t-1)", *(f"seed {sd}" for sd in seeds), "mean [95% CI]",
                                  "minus executed [95% CI]"], rows), ""]
    if result.get("task_memory"):
        tm = result["task_memory"]
        rows = []
        for model, rec in tm["models"].items():
            for name, row in rec["rows"].items():
                vs = rec["versus_flow"].get(name)
                g = name.rsplit("lambda=", 1)[-1] if "lambda=" in name else None
                pair = rec["memory_versus_training_bank"].get(g, {}).get(name)
                own = rec["own_prototypes"].get(name)
                rows.append([model, name, f"{row['mean']:.2f} [{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}]",
                             "" if vs is None else f"{vs['diff']:+.2f} [{vs['diff_ci95'][0]:+.2f}, {vs['diff_ci95'][1]:+.2f}]",
                             "" if pair is None else
                             f"{pair['diff']:+.2f} [{pair['diff_ci95'][0]:+.2f}, {pair['diff_ci95'][1]:+.2f}]",
                             "" if own is None else f"{own['top1']:.2f} / {own['fused']:.2f}"])
        lines += ["## Unseen tasks with their own demos in the bank", "",
                  f"The bank (eq. 6) holds the training tasks' demos; here {tm['demos']} expert demos of the evaluated "
                  f"unseen task itself (seeds {tm['demo_seeds'][0]}-{tm['demo_seeds'][1]}, neither training nor "
                  "evaluation seeds) are added to it (`+`), or replace it (`only`: retrieval can fuse nothing "
                  "else, an oracle of retrieval), encoded by the frozen VBE; nothing is retrained "
                  "(`with_memory`, engine params `memory_demos`, `memory`). Unseen tasks, pooled mean [95 % CI]; mean paired "
                  "differences over (training seed, task) [95 % CI]; the share of episodes whose top-1 prototype is "
                  "the task's own / the share of the K fused prototypes that are.", "",
                  markdown_table(["model", "row", "unseen mean [95% CI]", "minus flow [95% CI]",
                                  "minus training bank, same lambda [95% CI]", "own prototypes: top-1 / fused"],
                                 rows), ""]
    if result.get("prior_fit"):
        rows = []
        for name, per in result["prior_fit"].items():
            for t, c in per.items():
                own = "-" if c["top1_own_task"] is None else f"{c['top1_own_task']:.2f}"
                rows.append([name, t, f"{c['prior_mse']:.3f}", f"{c['mean_action_mse']:.3f}",
                             f"{c['mean_action_mse'] / max(c['prior_mse'], 1e-9):.1f}x", own])
        lines += ["## The prior along held-out expert demos (open loop, training seed 0)", "",
                  markdown_table(["config", "task", "prior mean MSE", "demo mean-action MSE", "ratio",
                                  "top-1 prototype from the task itself"], rows), ""]
    return "\n".join(lines)
