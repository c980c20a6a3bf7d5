"""Per-step cost of BehaviorVLA's online phase state (eq. 7): ours vs mambapy's own ``Mamba.step``.

Measures, on one core (``torch.set_num_threads(1)``), batch 1, under ``torch.no_grad``:

1. Flat in t: the cost of one ``VBE.step`` (fused and native-int8) after t = 10, 100, 1000 steps
   (paper size), which must not grow with t (the state is O(1)).
2. Paper size (L=8, D=256, three streams): our fused step (all three streams of a layer batched,
   plus eq. 4-5 attention), our unfused step (mambapy's ``ResidualBlock.step`` per stream), the
   native engines (:mod:`vlapro_envs.policies.phase_kernel`: the whole step as one C++ call, fp32 or int8
   weight-only) with their accuracy against the whole-sequence forward, and
   the baseline -- mambapy's own ``Mamba(MambaConfig(d_model=256, n_layers=8)).step`` called once
   per stream (three calls, no attention) -- timed side by side in the same run, interleaved;
   and the fused step's matrix products alone (the fp32 weight-traffic floor).
3. Vectorised envs: B = 1, 4, 16 envs stepped in one call, per env step, ours vs the baseline.

Writes ``docs/results/speed/phase_bench.{json,md}`` atomically and prints the Markdown table.

    python benchmarks/bench_phase.py            # full run (~1-2 min)
    python benchmarks/bench_phase.py --quick    # fewer repetitions
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from vlapro_envs.experiments.results import environment, markdown_table, publish

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def _time_steps(fn, n: int) -> float:
    """Median per-call ms over 5 blocks of n calls."""
    blocks = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        blocks.append((time.perf_counter() - t0) / n * 1e3)
    return statistics.median(blocks)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch
    from mambapy.mamba import Mamba, MambaConfig

    from vlapro_envs.policies.phase_kernel import load_extension
    from vlapro_envs.policies.vbe import VBE, VBEConfig

    torch.set_num_threads(args.threads)
    n = 20 if args.quick else 60
    cfg = VBEConfig.paper()
    vbe = VBE(cfg, seed=0).eval()
    obs, a_prev = torch.randn(1, cfg.obs_dim), torch.randn(1, cfg.action_dim)
    ed = cfg.expand * cfg.d_model

    with torch.no_grad():
        # the baseline: mambapy's own recurrent step, one Mamba per stream
        torch.manual_seed(0)
        base = [Mamba(MambaConfig(d_model=cfg.d_model, n_layers=cfg.n_layers, d_state=cfg.d_state,
                                  expand_factor=cfg.expand, d_conv=cfg.d_conv)).eval()
                for _ in range(3)]
        x_in = torch.randn(1, cfg.d_model)
        base_caches = [[(None, torch.zeros(1, ed, cfg.d_conv - 1)) for _ in range(cfg.n_layers)]
                       for _ in range(3)]

        def base_step():
            for s in range(3):
                _, base_caches[s] = base[s].step(x_in, base_caches[s])

        def base_one():
            _, base_caches[0] = base[0].step(x_in, base_caches[0])

        engines = {"fused": "fused", "unfused": "mambapy", "native": "native", "native-int8": "native-int8"}
        st = {k: vbe.init_state(1) for k in engines}

        def ours(kind):
            def f():
                _, st[kind] = vbe.step(st[kind], obs, a_prev, engine=engines[kind])
            return f

        t0 = time.perf_counter()
        load_extension()  # compiles csrc/phase_step.cpp on the first run on a machine (then cached)
        ext_load_s = time.perf_counter() - t0

        # accuracy against the whole-sequence forward, 100 steps of random inputs
        g = torch.Generator().manual_seed(0)
        seq_o, seq_a = torch.randn(1, 100, cfg.obs_dim, generator=g), torch.randn(1, 100, cfg.action_dim, generator=g)
        full = vbe(seq_o, seq_a).tokens[0]
        accuracy = {}
        for kind in ("fused", "native", "native-int8"):
            s, zs = vbe.init_state(1), []
            for t in range(100):
                z, s = vbe.step(s, seq_o[:, t], seq_a[:, t], engine=engines[kind])
                zs.append(z[0])
            zs = torch.stack(zs)
            accuracy[kind] = {"max_abs_diff": float((zs - full).abs().max()),
                              "min_cosine": float(torch.nn.functional.cosine_similarity(zs, full, dim=-1).min())}

        # 1. flat in t (fused and native-int8)
        flat = []
        for kind in ("fused", "native-int8"):
            s = vbe.init_state(1)
            for t in (10, 100, 1000):
                while s.t < t:
                    _, s = vbe.step(s, obs, a_prev, engine=engines[kind])
                st[kind] = s
                flat.append({"engine": kind, "t": t, "ms_per_step": _time_steps(ours(kind), n)})
                s = st[kind]

        # the floor: only the fused step's matrix products (its ~55 MB of fp32 weights read once)
        eng = vbe.fused_engine()
        xs = (torch.randn(3, 1, cfg.d_model), torch.randn(3, 1, ed), torch.randn(2, 1, cfg.d_model),
              torch.randn(1, cfg.d_model))

        def matmuls_only():
            x3, xc, va, z1 = xs
            for L in eng.layers:
                dbc = torch.bmm(xc, L["x_w"])
                torch.baddbmm(L["dt_b"], dbc[..., :L["dt_w"].shape[1]], L["dt_w"])
                torch.bmm(x3, L["in_w"]), torch.baddbmm(x3, xc, L["out_w"])
                torch.baddbmm(va, va, L["va_w"]), torch.matmul(va, L["kv_w"])
                torch.addmm(L["q_b"], z1, L["q_w"]), torch.addmm(L["o_b"], z1, L["o_w"])

        weight_mb = sum(t.numel() * t.element_size() for L in eng.layers for t in L.values()
                        if isinstance(t, torch.Tensor)) / 1e6
        int8_mb = vbe.step_engine("native-int8").weight_bytes / 1e6

        # 2. paper size, side by side, interleaved rounds
        rows = {"mambapy Mamba.step x3 streams (baseline)": base_step, "mambapy Mamba.step, one stream": base_one,
                "ours: VBE.step fused (3 streams + eq. 4-5)": ours("fused"),
                "ours: VBE.step unfused (mambapy step per stream + eq. 4-5)": ours("unfused"),
                "ours: VBE.step native (one C++ call, fp32)": ours("native"),
                "ours: VBE.step native-int8 (one C++ call, int8 weights)": ours("native-int8"),
                "floor: the fused step's fp32 matrix products alone": matmuls_only}
        for f in rows.values():
            for _ in range(10):
                f()
        times = {k: [] for k in rows}
        for _ in range(3):
            for name, f in rows.items():
                times[name].append(_time_steps(f, max(n // 3, 5)))
        # 3. vectorised envs: B envs step together (weights read once per call)
        batched = []
        for B in (1, 4, 16):
            ob, ab, xb = torch.randn(B, cfg.obs_dim), torch.randn(B, cfg.action_dim), torch.randn(B, cfg.d_model)
            sb = {k: vbe.init_state(B) for k in ("fused", "native-int8")}
            cb = [[(None, torch.zeros(B, ed, cfg.d_conv - 1)) for _ in range(cfg.n_layers)]
                  for _ in range(3)]

            def ours_b(kind):
                def f():
                    _, sb[kind] = vbe.step(sb[kind], ob, ab, engine=kind)
                return f

            def base_b():
                for st_ in range(3):
                    _, cb[st_] = base[st_].step(xb, cb[st_])

            fb = {"fused": ours_b("fused"), "native-int8": ours_b("native-int8"), "baseline": base_b}
            for f in fb.values():
                for _ in range(5):
                    f()
            ms = {k: _time_steps(f, max(n // 4, 5)) for k, f in fb.items()}
            batched.append({"batch": B, **{f"{k}_ms_per_call": v for k, v in ms.items()},
                            **{f"{k}_ms_per_env": v / B for k, v in ms.items()}})
    res = {name: statistics.median(v) for name, v in times.items()}
    load = os.getloadavg()
    base_ms = res["mambapy Mamba.step x3 streams (baseline)"]
    goal_ms = 3.0

    table = markdown_table(
        ["step (paper size: L=8, D=256, batch 1, one core)", "ms / env step",
         "baseline ms / this ms"],
        [[k, f"{v:.2f}", f"{base_ms / v:.2f}"] for k, v in res.items()])
    acc_table = markdown_table(
        ["engine", "max abs diff vs whole-sequence forward", "min cosine"],
        [[k, f"{v['max_abs_diff']:.2e}", f"{v['min_cosine']:.6f}"] for k, v in accuracy.items()])
    flat_table = markdown_table(["t (steps already taken)", "fused ms", "native-int8 ms"],
                                [[t, *(f"{r['ms_per_step']:.2f}" for r in flat if r["t"] == t)]
                                 for t in (10, 100, 1000)])
    batch_table = markdown_table(
        ["envs stepped together (B)", "fused ms / env step", "native-int8 ms / env step",
         "baseline ms / env step", "baseline / native-int8"],
        [[r["batch"], f"{r['fused_ms_per_env']:.2f}", f"{r['native-int8_ms_per_env']:.2f}",
          f"{r['baseline_ms_per_env']:.2f}", f"{r['baseline_ms_per_call'] / r['native-int8_ms_per_call']:.2f}"]
         for r in batched])
    fused_ms = res["ours: VBE.step fused (3 streams + eq. 4-5)"]
    native_ms = res["ours: VBE.step native (one C++ call, fp32)"]
    int8_ms = res["ours: VBE.step native-int8 (one C++ call, int8 weights)"]
    floor_ms = res["floor: the fused step's fp32 matrix products alone"]
    verdict = (f"goal <= {goal_ms:.0f} ms per env step: {'met' if int8_ms <= goal_ms else 'not met'} by "
               f"native-int8 ({int8_ms:.2f} ms, {int8_mb:.0f} MB of weights read per step, "
               f"max abs diff {accuracy['native-int8']['max_abs_diff']:.3f} on the unit-scale tokens); "
               f"{'met' if native_ms <= goal_ms else 'not met'} by the exact engines (native fp32 "
               f"{native_ms:.2f} ms, fused {fused_ms:.2f} ms), whose fp32 matrix products alone, reading "
               f"{weight_mb:.0f} MB of weights per step, take {floor_ms:.2f} ms")
    md = ("# BehaviorVLA phase state (eq. 7): per-step cost\n\n"
          "`python benchmarks/bench_phase.py`" + (" --quick" if args.quick else "") +
          f", torch threads = {args.threads}, median of interleaved rounds; "
          f"{os.cpu_count()} CPUs, load average {load[0]:.1f} at the end of the run; the native "
          f"extension loaded in {ext_load_s:.1f} s (a first run compiles it).\n\n"
          f"{table}\n\n{verdict}\n\nAccuracy (paper size, 100 steps of random inputs):\n\n{acc_table}\n\n"
          f"Flat in t (the state is O(1)):\n\n{flat_table}\n\n"
          f"Vectorised envs (one call steps B envs; paper size):\n\n{batch_table}\n")
    out = {"config": cfg.to_dict(), "threads": args.threads, "quick": args.quick,
           "paper_size_ms": res, "baseline_ms": base_ms, "fused_ms": fused_ms, "native_ms": native_ms,
           "native_int8_ms": int8_ms, "speedup_vs_baseline": base_ms / int8_ms, "goal_ms": goal_ms,
           "goal_met": int8_ms <= goal_ms, "goal_met_exact": min(native_ms, fused_ms) <= goal_ms,
           "fused_weight_mb": weight_mb, "int8_weight_mb": int8_mb, "accuracy": accuracy,
           "extension_load_s": ext_load_s, "flat_in_t": flat, "batched": batched, "torch": torch.__version__,
           "loadavg": load, "environment": environment()}
    return publish("phase_bench", out, md, RESULTS / "speed")


if __name__ == "__main__":
    main()
