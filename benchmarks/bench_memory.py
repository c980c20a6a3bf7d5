"""Memory benchmarks: retrieval latency vs bank size, fused-LoRA switch and forward vs peft.

    python benchmarks/bench_memory.py [--quick]

Everything is measured side by side in one run, on one thread (``torch.set_num_threads(1)``);
ratios are against the baseline of the same run. Each figure is the best, over many short
rounds that interleave the variants, of the mean time per call in a round, in a shuffled order (as ``timeit``
advises: on a shared machine the minimum is the figure least disturbed by other processes). Writes docs/results/speed/memory_bench.{json,md} and memory_retrieval.png.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402
from tqdm import tqdm  # noqa: E402

from vlapro_envs.memory import FunctionEmbedder, LoRAAdapter, MiniLMEmbedder, ProceduralMemoryBank, ProceduralState, attach  # noqa: E402
from vlapro_envs.memory.embedders import schema_texts  # noqa: E402
from vlapro_envs.schema import SCHEMA  # noqa: E402
from vlapro_envs.storage import atomic_write_bytes, atomic_write_text  # noqa: E402

torch.set_num_threads(1)
RESULTS = ROOT / "docs" / "results" / "speed"


def timed(fns: dict, calls: int, rounds: int) -> dict:
    """Best over ``rounds`` of the mean seconds per call of each zero-argument function."""
    per = {k: [] for k in fns}
    for f in fns.values():  # warm-up
        for _ in range(max(1, calls // 10)):
            f()
    order = list(fns)
    rng = np.random.default_rng(0)
    for _ in range(rounds):
        rng.shuffle(order)  # no variant always runs first or after the same neighbour
        for k in order:
            f = fns[k]
            t = time.perf_counter()
            for _ in range(calls):
                f()
            per[k].append((time.perf_counter() - t) / calls)
    return {k: min(v) for k, v in per.items()}


# ----------------------------------------------------------------- retrieval
def random_states(rng: np.random.Generator, n: int) -> list[ProceduralState]:
    def pick(f):
        return SCHEMA[f][rng.integers(len(SCHEMA[f]))]

    return [ProceduralState("", pick("action"), pick("entity_shape"), pick("ee_orientation"), pick("target_point"))
            for _ in range(n)]


def bench_retrieval(sizes, n_tasks, embedder, queries, rounds):
    rng = np.random.default_rng(0)
    pool = random_states(rng, 4000)
    tiny = {"0.lora_A.weight": torch.zeros(1, 2), "0.lora_B.weight": torch.zeros(2, 1)}
    qs = random_states(rng, queries)
    rows = []
    for size in tqdm(sizes, desc="retrieval: bank sizes"):
        bank = ProceduralMemoryBank(embedder)
        per_task = size // n_tasks
        for t in range(n_tasks):
            idx = rng.integers(len(pool), size=per_task)
            bank.add(f"task{t:02d}", [pool[i] for i in idx], tiny, lora_alpha=1)
        bank.retrieve(qs[0], k=2, method="exact")  # embeds the field texts, gathers the codes
        t0 = time.perf_counter()
        bank.retrieve(qs[0], k=2, method="index")  # builds the index
        build = time.perf_counter() - t0
        same = all(
            [r.task for r in bank.retrieve(q, k=2, method="exact")] == [r.task for r in bank.retrieve(q, k=2, method="index")]
            for q in qs
        )
        it = {"i": 0}

        def query(method):
            def f():
                it["i"] = (it["i"] + 1) % len(qs)
                bank.retrieve(qs[it["i"]], k=2, method=method)
            return f

        calls = max(2, min(100, 1_000_000 // size))
        t = timed({"exact": query("exact"), "index": query("index")}, calls, rounds)
        rows.append({"states": bank.n_states, "tasks": n_tasks, "exact_us": t["exact"] * 1e6,
                     "index_us": t["index"] * 1e6, "index_build_s": build, "same_top_k": same})
        del bank
    return rows


# ----------------------------------------------------------------- fusion
def mlp() -> nn.Sequential:
    return nn.Sequential(nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 256)).eval()


def bench_fusion(n_adapters, r, calls, rounds):
    from peft import LoraConfig, get_peft_model
    from peft.tuners.lora import LoraLayer

    torch.manual_seed(0)
    base = mlp()
    targets = ["0", "2", "4"]
    names = [f"t{i}" for i in range(n_adapters)]
    peft_model = get_peft_model(copy.deepcopy(base), LoraConfig(r=r, lora_alpha=2 * r, target_modules=targets,
                                                                  init_lora_weights=False), adapter_name=names[0])
    for n in names[1:]:
        peft_model.add_adapter(n, LoraConfig(r=r, lora_alpha=2 * r, target_modules=targets, init_lora_weights=False))
    peft_model.eval()
    lora_layers = [m for m in peft_model.modules() if isinstance(m, LoraLayer)]
    adapters = {n: LoRAAdapter.from_peft_model(peft_model, adapter_name=n) for n in names}

    ours = copy.deepcopy(base)
    handle = attach(ours, adapters)
    merged = copy.deepcopy(base)
    handle_m = attach(merged, adapters, mode="merged")
    pairs = [((names[i], names[(i + 1) % n_adapters]), (0.6, 0.4)) for i in range(n_adapters)]

    def peft_switch(pair, alphas):
        peft_model.base_model.set_adapter(list(pair))
        for layer in lora_layers:
            for n, a in zip(pair, alphas):
                layer.set_scale(n, a)

    x = torch.randn(1, 256)
    with torch.inference_mode():
        # correctness of the three fused paths against each other for one pair
        pair, al = pairs[3]
        peft_switch(pair, al)
        handle.activate(dict(zip(pair, al)))
        handle_m.activate(dict(zip(pair, al)))
        y_peft, y_ours, y_merged = peft_model(x), ours(x), merged(x)
        max_diff = max((y_ours - y_peft).abs().max().item(), (y_merged - y_peft).abs().max().item())
        handle.deactivate()
        base_equal = bool(torch.equal(ours(x), base(x)))

        state = {"i": 0}

        def cycling(fn):
            def f():
                state["i"] = (state["i"] + 1) % n_adapters
                p, a = pairs[state["i"]]
                fn(p, a)
            return f

        sw = timed({
            "peft": cycling(peft_switch),
            "ours": cycling(lambda p, a: handle.activate(dict(zip(p, a)))),
            "ours_merged": cycling(lambda p, a: handle_m.activate(dict(zip(p, a)))),
        }, max(50, calls // 10), rounds)
        deact = timed({"ours": handle.deactivate}, calls, rounds)["ours"]
        peft_switch(*pairs[0])
        handle.activate(dict(zip(*pairs[0])))
        handle_m.activate(dict(zip(*pairs[0])))
        idle = attach(copy.deepcopy(base), adapters)
        idle_model = idle.module
        fw = timed({
            "base": lambda: base(x),
            "peft_k2": lambda: peft_model(x),
            "ours_k2": lambda: ours(x),
            "ours_merged_k2": lambda: merged(x),
            "ours_inactive": lambda: idle_model(x),
        }, calls, rounds)
    return {"switch_us": {k: v * 1e6 for k, v in sw.items()}, "deactivate_us": deact * 1e6,
            "forward_us": {k: v * 1e6 for k, v in fw.items()}, "max_abs_diff_vs_peft": max_diff,
            "deactivated_bit_exact": base_equal, "n_adapters": n_adapters, "r": r, "k": 2}


# ----------------------------------------------------------------- report
def markdown(res) -> str:
    f = res["fusion"]
    fw, sw = f["forward_us"], f["switch_us"]
    lines = [
        "# Memory benchmarks",
        "",
        f"`{res['command']}` on {res['machine']}, torch {res['torch']}, 1 thread; best of {res['rounds']} interleaved rounds.",
        "",
        f"## Fused LoRA: 3-layer 256-wide MLP, batch 1, {f['n_adapters']} adapters (r={f['r']}), k=2",
        "",
        "| measure | peft multi-adapter (baseline) | ours, factored (default) | ours, merged mode |",
        "|---|---|---|---|",
        f"| switch to a new pair (us) | {sw['peft']:.1f} | {sw['ours']:.1f} ({sw['ours'] / sw['peft']:.3f}x) | "
        f"{sw['ours_merged']:.1f} ({sw['ours_merged'] / sw['peft']:.3f}x) |",
        f"| k=2 forward (us) | {fw['peft_k2']:.1f} | {fw['ours_k2']:.1f} | {fw['ours_merged_k2']:.1f} |",
        f"| k=2 forward / base forward ({fw['base']:.1f} us) | {fw['peft_k2'] / fw['base']:.2f}x | "
        f"{fw['ours_k2'] / fw['base']:.2f}x | {fw['ours_merged_k2'] / fw['base']:.2f}x |",
        "",
        f"Deactivate: {f['deactivate_us']:.1f} us. Attached but inactive forward: {fw['ours_inactive']:.1f} us "
        f"({fw['ours_inactive'] / fw['base']:.2f}x base), bit-exact to the base: {f['deactivated_bit_exact']}. "
        f"Max |ours - peft| on the fused output: {f['max_abs_diff_vs_peft']:.2e}.",
        "",
        f"## Retrieval: {res['retrieval'][0]['tasks']} tasks, k=2, embedder `{res['embedder']}`",
        "",
        "| states | brute force (us) | index (us) | brute / index | index build (s) | same top-k |",
        "|---|---|---|---|---|---|",
    ]
    for row in res["retrieval"]:
        lines.append(
            f"| {row['states']:,} | {row['exact_us']:.1f} | {row['index_us']:.1f} | "
            f"{row['exact_us'] / row['index_us']:.1f}x | {row['index_build_s']:.3f} | {row['same_top_k']} |"
        )
    return "\n".join(lines) + "\n"


def plot(rows, path):
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    n = [r["states"] for r in rows]
    ax.loglog(n, [r["exact_us"] for r in rows], "o-", label="brute force (eq. 4-5 per state)")
    ax.loglog(n, [r["index_us"] for r in rows], "s-", label="index (distinct states, inner product)")
    ax.set_xlabel("states in the bank (32 tasks)")
    ax.set_ylabel("retrieval latency per query (us)")
    ax.set_title("Procedural memory retrieval, k=2")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller banks and fewer repetitions (about a minute)")
    ap.add_argument("--embedder", choices=["minilm", "random"], default="minilm",
                    help="field-text embedder for the retrieval bench (random: 384-d random vectors, no model)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    sizes = [1_000, 10_000, 100_000] if args.quick else [1_000, 10_000, 100_000, 1_000_000]
    rounds = 15 if args.quick else 30
    if args.embedder == "minilm":
        embedder = MiniLMEmbedder()
    else:
        rng = np.random.default_rng(0)
        table = {t: rng.normal(size=384) for t in schema_texts()}
        embedder = FunctionEmbedder(lambda texts: [table[t] for t in texts], id="random-384")
    print("fused LoRA vs peft ...", flush=True)
    fusion = bench_fusion(16, 8, calls=200 if args.quick else 500, rounds=rounds)
    retrieval = bench_retrieval(sizes, 32, embedder, queries=16, rounds=rounds)
    res = {
        "command": "python benchmarks/bench_memory.py" + (" --quick" if args.quick else "")
        + ("" if args.embedder == "minilm" else f" --embedder {args.embedder}"),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip() + f", {os.cpu_count()} cores",
        "torch": torch.__version__,
        "embedder": embedder.id,
        "rounds": rounds,
        "fusion": fusion,
        "retrieval": retrieval,
    }
    md = markdown(res)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "memory_bench.json", json.dumps(res, indent=1) + "\n")
    atomic_write_text(args.out / "memory_bench.md", md)
    plot(retrieval, args.out / "memory_retrieval.png")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
