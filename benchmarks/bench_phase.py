"""Per-step cost of BehaviorVLA's online phase state (eq. 7): ours vs mambapy's own ``Mamba.step``.

Measures, on one core (``torch.set_num_threads(1)``), batch 1, under ``torch.no_grad``:

1. Flat in t: the cost of one ``VBE.step`` after t = 10, 100, 1000 steps (paper size), which must
   not grow with t (the state is O(1)).
2. Paper size (L=8, D=256, three streams): our fused step (all three streams of a layer batched,
   plus eq. 4-5 attention), our unfused step (mambapy's ``ResidualBlock.step`` per stream), and
   the baseline -- mambapy's own ``Mamba(MambaConfig(d_model=256, n_layers=8)).step`` called once
   per stream (three calls, no attention) -- timed side by side in the same run, interleaved;
   and the fused step's matrix products alone (the fp32 weight-traffic floor).
3. Vectorised envs: B = 1, 4, 16 envs stepped in one call, per env step, ours vs the baseline.

Writes ``benchmarks/results/phase_bench.{json,md}`` atomically and prints the Markdown table.

    python benchmarks/bench_phase.py            # full run (~1-2 min)
    python benchmarks/bench_phase.py --quick    # fewer repetitions
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from _common import RESULTS, environment, markdown_table, write_json, write_text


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

    from policies.vbe import VBE, VBEConfig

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

        st = {"fused": vbe.init_state(1), "unfused": vbe.init_state(1)}

        def ours(kind):
            def f():
                _, st[kind] = vbe.step(st[kind], obs, a_prev, fused=(kind == "fused"))
            return f

        # 1. flat in t (fused path)
        flat = []
        s = vbe.init_state(1)
        done = 0
        for t in (10, 100, 1000):
            while done < t:
                _, s = vbe.step(s, obs, a_prev)
                done += 1
            st["fused"] = s
            ms = _time_steps(ours("fused"), n)
            flat.append({"t": t, "ms_per_step": ms})
            s = st["fused"]
            done = s.t

        # the floor: only the fused step's matrix products (its ~55 MB of fp32 weights read once)
        eng = vbe._fused_engine()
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

        # 2. paper size, side by side, interleaved rounds
        for f in (base_step, base_one, ours("fused"), ours("unfused"), matmuls_only):
            for _ in range(10):
                f()
        rows = {"mambapy Mamba.step x3 streams (baseline)": [], "mambapy Mamba.step, one stream": [],
                "ours: VBE.step fused (3 streams + eq. 4-5)": [],
                "ours: VBE.step unfused (mambapy step per stream + eq. 4-5)": [],
                "floor: the fused step's matrix products alone": []}
        fns = [base_step, base_one, ours("fused"), ours("unfused"), matmuls_only]
        for _ in range(3):
            for name, f in zip(rows, fns):
                rows[name].append(_time_steps(f, max(n // 3, 5)))
        # 3. vectorised envs: B envs step together (weights read once per call)
        batched = []
        for B in (1, 4, 16):
            ob, ab, xb = torch.randn(B, cfg.obs_dim), torch.randn(B, cfg.action_dim), torch.randn(B, cfg.d_model)
            sb = {"s": vbe.init_state(B)}
            cb = [[(None, torch.zeros(B, ed, cfg.d_conv - 1)) for _ in range(cfg.n_layers)]
                  for _ in range(3)]

            def ours_b():
                _, sb["s"] = vbe.step(sb["s"], ob, ab)

            def base_b():
                for st_ in range(3):
                    _, cb[st_] = base[st_].step(xb, cb[st_])

            for f in (ours_b, base_b):
                for _ in range(5):
                    f()
            o_ms, b_ms = _time_steps(ours_b, max(n // 4, 5)), _time_steps(base_b, max(n // 4, 5))
            batched.append({"batch": B, "fused_ms_per_call": o_ms, "fused_ms_per_env": o_ms / B,
                            "baseline_ms_per_call": b_ms, "baseline_ms_per_env": b_ms / B})
    res = {name: statistics.median(v) for name, v in rows.items()}
    load = os.getloadavg()
    base_ms = res["mambapy Mamba.step x3 streams (baseline)"]
    goal_ms = 3.0

    table = markdown_table(
        ["step (paper size: L=8, D=256, batch 1, one core)", "ms / env step",
         "baseline ms / this ms"],
        [[k, f"{v:.2f}", f"{base_ms / v:.2f}"] for k, v in res.items()])
    flat_table = markdown_table(["t (steps already taken)", "fused VBE.step ms"],
                                [[r["t"], f"{r['ms_per_step']:.2f}"] for r in flat])
    batch_table = markdown_table(
        ["envs stepped together (B)", "fused ms / call", "fused ms / env step",
         "baseline ms / env step", "baseline / fused"],
        [[r["batch"], f"{r['fused_ms_per_call']:.2f}", f"{r['fused_ms_per_env']:.2f}",
          f"{r['baseline_ms_per_env']:.2f}", f"{r['baseline_ms_per_call'] / r['fused_ms_per_call']:.2f}"]
         for r in batched])
    fused_ms = res["ours: VBE.step fused (3 streams + eq. 4-5)"]
    floor_ms = res["floor: the fused step's matrix products alone"]
    verdict = (f"goal <= {goal_ms:.0f} ms per env step: {'met' if fused_ms <= goal_ms else 'not met'} "
               f"(fused {fused_ms:.2f} ms; its matrix products alone, reading {weight_mb:.0f} MB of fp32 "
               f"weights per step, take {floor_ms:.2f} ms)")
    md = ("# BehaviorVLA phase state (eq. 7): per-step cost\n\n"
          "`python benchmarks/bench_phase.py`" + (" --quick" if args.quick else "") +
          f", torch threads = {args.threads}, median of interleaved rounds; "
          f"{os.cpu_count()} CPUs, load average {load[0]:.1f} at the end of the run.\n\n"
          f"{table}\n\n{verdict}\n\nFlat in t (the state is O(1)):\n\n{flat_table}\n\n"
          f"Vectorised envs (one call steps B envs; paper size):\n\n{batch_table}\n")
    out = {"config": cfg.to_dict(), "threads": args.threads, "quick": args.quick,
           "paper_size_ms": res, "baseline_ms": base_ms, "fused_ms": fused_ms,
           "speedup_vs_baseline": base_ms / fused_ms, "goal_ms": goal_ms,
           "goal_met": fused_ms <= goal_ms, "fused_weight_mb": weight_mb, "flat_in_t": flat, "batched": batched, "torch": torch.__version__, "loadavg": load,
           "environment": environment()}
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json(RESULTS / "phase_bench.json", out)
    write_text(RESULTS / "phase_bench.md", md)
    print(md)
    return out


if __name__ == "__main__":
    main()
