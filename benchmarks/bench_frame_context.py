"""Cost of a frame-reading flow+pbd (``BehaviorVLAConfig.context_obs="frame"``): each frame encoded once, against
encoding it once per reader.

The frame context (the stand-in for ``z_proto`` / ``z_phase`` in the rows without the VBE) and the flow's
``Phi(O_t, L)`` read the same frame features (:meth:`FlowPolicy.frame_features`). ``BehaviorVLAPolicy.act`` and
``stage2_loss`` encode each frame once (:meth:`FlowPolicy.image_features`) and hand the features to both; the
baseline, timed in the same run and interleaved, lets each reader encode the frame itself (the context through
``OnlinePrior.observe(pixels=...)``, the flow through ``sample(pixels=...)`` / ``loss(pixels=...)``). Both give
the same numbers (checked here, bit for bit, before timing).

Measured on one core (``torch.set_num_threads(1)``), the visual table's model (64x64 frames, the small
preset's widths, the ``keypoints`` encoder by default, DrQ's 4 px shift in training):

1. Acting: one chunk (``act`` over ``replan`` env steps: the phase prior and the flow's Euler steps at the first)
   for B = 1 and 8 envs.
2. Training: one stage-2 step (eq. 17 forward and backward) at the config's batch size, the frame encoder
   trained (the default) or frozen (``flow_image_frozen``: no gradient through the encoder).

Writes ``docs/results/speed/frame_context_bench.{json,md}`` atomically and prints the Markdown table.

    python benchmarks/bench_frame_context.py            # ~2 min
    python benchmarks/bench_frame_context.py --quick    # fewer repetitions
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from vlapro_envs.experiments.results import environment, markdown_table, publish

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"

HW = 64


def _median_ms(fns: dict, rounds: int, n: int) -> dict[str, float]:
    """Median ms per call of each fn over ``rounds`` interleaved blocks of ``n`` calls."""
    blocks: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            blocks[k].append((time.perf_counter() - t0) / n * 1e3)
    return {k: statistics.median(v) for k, v in blocks.items()}


def _demos(tasks=("reach", "push"), episodes=2):
    """Real expert demos with 64x64 frames (Minari datasets, recorded into a temporary folder)."""
    import tempfile

    from vlapro_envs.experiments.behavior import load_training_demos

    with tempfile.TemporaryDirectory() as root:
        return load_training_demos(tasks, root, episodes, pixels=True, frame_size=HW, progress=False)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--image-encoder", default="keypoints", help="BehaviorVLAConfig.flow_image_encoder")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from vlapro_envs.experiments.embedders import resolve_embedder
    from vlapro_envs.policies.base import InstructionEncoder
    from vlapro_envs.policies.behavior_data import BehaviorSequences
    from vlapro_envs.policies.behavior_vla import BehaviorVLA
    from vlapro_envs.policies.behavior_config import BehaviorVLAConfig
    from vlapro_envs.policies.behavior_policy import BehaviorVLAPolicy
    from vlapro_envs.policies.online_prior import OnlinePrior
    from vlapro_envs.policies.behavior_frames import frame_batch
    from vlapro_envs.policies.stage2 import stage2_features, stage2_loss
    from vlapro_envs.policies.pbd import prior_nll
    from vlapro_envs.policies.vision import random_shift

    torch.set_num_threads(args.threads)
    rounds, n = (3, 3) if args.quick else (7, 5)
    embed = InstructionEncoder(resolve_embedder("hash"))
    eps = _demos()
    data = BehaviorSequences(eps, frame_skip=4, pixels=True)

    def model(**kw) -> BehaviorVLA:
        torch.manual_seed(0)
        cfg = BehaviorVLAConfig(use_vbe=False, use_pbd=True, flow_obs="pixels", context_obs="frame",
                                flow_image_encoder=args.image_encoder, flow_image_shift=4, progress=False, **kw)
        return BehaviorVLA(cfg, obs_dim=39, action_dim=4, instruction_dim=384, pooled=data.pooled,
                           image_shape=(HW, HW))

    fc = model().eval()
    rng = np.random.default_rng(0)
    results: dict = {"act": [], "train": []}

    # 1. acting: one chunk per call
    for B in (1, 8):
        states = np.repeat(np.asarray(eps[0].observations["state"][:1]), B, 0).astype(np.float32)
        frames = rng.integers(0, 256, (B, HW, HW, 3), dtype=np.uint8)
        instr = [data.instructions[0]] * B
        pol = BehaviorVLAPolicy(fc, embed)
        online = OnlinePrior(fc, embed)
        px = torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))
        o = torch.from_numpy(states)

        pol.reset(states, instr, seeds=list(range(B)), pixels=frames)
        online.begin(states, instr, pixels=frames)

        def shared():  # one chunk: act at a replan step, then the chunk's other steps
            out = pol.act(states, frames)
            for _ in range(fc.replan - 1):
                pol.act(states, frames)
            return out

        gens = [torch.Generator().manual_seed(s) for s in range(B)]

        def baseline():  # the same chunk, with the context and the flow each encoding the frame
            _, prior = online.observe(states, None, frames)
            nz = torch.stack([torch.randn((fc.config.horizon, 4), generator=g) for g in gens])
            chunk = fc.flow.sample(o, online.instruction, prior_mean=prior.mean, guidance=fc.config.guidance,
                                   noise=nz, pixels=px)
            return np.clip(chunk[:, 0].numpy(), -1, 1)

        with torch.no_grad():
            np.testing.assert_array_equal(shared(), baseline())  # the same flow noise: the same first chunk
            ms = _median_ms({"shared": shared, "baseline": baseline}, rounds, n)
        results["act"].append({"envs": B, **{f"{k}_ms": v for k, v in ms.items()},
                               "speedup": ms["baseline"] / ms["shared"]})
        print(results["act"][-1], flush=True)

    # 2. training: one stage-2 step (forward + backward)
    for frozen in (False, True):
        m = model()
        if frozen:  # as train_stage2 leaves it with flow_image_frozen
            m.flow.image_encoder.requires_grad_(False)
        m.train()
        feats = stage2_features(m, data, embed)
        idx = torch.from_numpy(rng.integers(0, len(feats["obs"]), m.config.batch_size))
        params = m.trainable_parameters()

        def step_shared():
            m.zero_grad(set_to_none=True)
            loss = stage2_loss(m, feats, idx, torch.Generator().manual_seed(0))["loss"]
            loss.backward()
            return loss.item()

        def step_baseline():  # eq. 17 with the frame at O_t encoded by the context and by the flow
            m.zero_grad(set_to_none=True)
            gen = torch.Generator().manual_seed(0)
            obs, ep = feats["obs"][idx], feats["episode"][idx]
            instr_t = feats["instructions"][feats["instruction_ids"][idx]]
            shift = m.config.flow_image_shift
            pixels, first = frame_batch(feats, idx), frame_batch(feats, idx, first=True)
            if shift:
                pixels, first = random_shift(pixels, shift, gen), random_shift(first, shift, gen)
            z_proto, z_phase = m.context(m.flow.frame_features(feats["obs0_state"][ep], first), instr_t,
                                         m.flow.frame_features(obs, pixels))
            prior = m.prior(z_proto, z_phase)
            loss = m.flow.loss(feats["chunks"][idx], obs, instr_t, prior_mean=prior.mean,
                               action_mask=feats["chunk_mask"][idx], generator=gen, pixels=pixels)
            loss = loss + m.config.lambda_prior * prior_nll(prior, feats["chunks"][idx], feats["chunk_mask"][idx])
            loss.backward()
            return loss.item()

        a, b = step_shared(), step_baseline()
        assert abs(a - b) <= 1e-5 * max(1.0, abs(a)), (a, b)
        ms = _median_ms({"shared": step_shared, "baseline": step_baseline}, rounds, max(1, n // 2))
        results["train"].append({"encoder": "frozen" if frozen else "trained", "batch": m.config.batch_size,
                                 "trainable_params": sum(p.numel() for p in params),
                                 **{f"{k}_ms": v for k, v in ms.items()}, "speedup": ms["baseline"] / ms["shared"]})
        print(results["train"][-1], flush=True)

    load = os.getloadavg()
    act_table = markdown_table(
        ["acting (phase prior + flow, batch of envs)", "envs", "each reader encodes (baseline) ms", "encoded once ms",
         "baseline / once"],
        [[f"one chunk ({fc.replan} env steps)", r["envs"], f"{r['baseline_ms']:.2f}", f"{r['shared_ms']:.2f}",
          f"{r['speedup']:.2f}"] for r in results["act"]])
    train_table = markdown_table(
        ["training: one stage-2 step (eq. 17, forward + backward)", "batch", "each reader encodes (baseline) ms",
         "encoded once ms", "baseline / once"],
        [[f"frame encoder {r['encoder']}", r["batch"], f"{r['baseline_ms']:.1f}", f"{r['shared_ms']:.1f}",
          f"{r['speedup']:.2f}"] for r in results["train"]])
    md = ("# Frame-context flow+pbd: each frame encoded once\n\n"
          "`python benchmarks/bench_frame_context.py" + (" --quick" if args.quick else "") +
          (f" --image-encoder {args.image_encoder}" if args.image_encoder != "keypoints" else "") + "`, "
          f"torch threads = {args.threads}, {HW}x{HW} frames, encoder `{args.image_encoder}`, the small preset's "
          f"widths; median of {rounds} interleaved rounds; {os.cpu_count()} CPUs, load average {load[0]:.1f} at "
          f"the end of the run. Both paths give the same actions (bit for bit) and losses (checked first).\n\n"
          f"{act_table}\n\n{train_table}\n")
    out = {"threads": args.threads, "quick": args.quick, "image_encoder": args.image_encoder, "frame_size": HW,
           **results, "torch": torch.__version__, "loadavg": load, "environment": environment()}
    return publish("frame_context_bench", out, md, RESULTS / "speed")


if __name__ == "__main__":
    main()
