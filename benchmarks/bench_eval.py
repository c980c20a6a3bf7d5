"""The rollout engine against raw Meta-World, its backends, the fused forward, and batching's rounding.

    python benchmarks/bench_eval.py [--root artifacts/quick] [--tasks block-push-behind,block-place-behind]
                                    [--episodes 30] [--repeats 3] [--no-ray] [--trials 300]
    python benchmarks/bench_eval.py --forward-only [--trials 300]   # part 3 alone, into the committed results

Measured in one run, on this machine:

1. **Evaluation steps/s vs raw Meta-World steps/s, one core.** Per task, one engine job of
   ``--episodes`` episodes run in-process (``LocalBackend(1)``): the base policy, and VLA-Pro
   with the oracle extractor at k=2 (retrieval, annotation, a batched fused forward per chunk),
   against two raw Meta-World figures: (a) *the same episodes*: the task's Meta-World env itself
   reset from each episode's seed and stepped with the actions the engine's base job sent it
   (recorded in an untimed run), resets included, which is the work the engine cannot avoid; and
   (b) *random steps*: ``step`` alone with uniform random actions, no resets (``bench_env.py``'s
   measure; random actions rarely touch an object, so they are cheaper than a policy's).
   Ratio = engine env-steps per second / raw steps per second (the goal is >= 0.8 for the base).
   The engine jobs and both raw measures alternate ``--repeats`` rounds and each reports its
   median, so other load on the machine biases all alike.
2. **Backends.** Wall time of one fixed job list on ``local`` with 1 and 2 workers and on
   ``ray`` (a local instance, 2 CPUs; the records must be identical to the local ones).
3. **Fused forward.** The base policy's forward at batch 1 and 32: plain, factored k=2,
   per-sample k=2 (``activate_batch`` with one pair for every sample), per-sample with two
   pairs that share a task (what a job's episodes retrieve: a union of 3 tasks; batch 32 only)
   and merged k=2 (every fused weight written at activation); median of ``--trials`` interleaved
   trials, and the activation (switch) cost beside it, since the engine activates once per forward.
   ``--forward-only`` measures this part (and part 5) alone and writes it into the existing
   results (the other parts and their command kept), printing its ratios.
4. **Batching and rounding.** Each episode of the job list run alone (batch 1) against in its
   job's batch: how many outcomes (success, steps) differ.
5. **Extractor per chunk, beside fusion.** What a chunk boundary costs besides the forward, as
   the engine builds it (:class:`vlapro_envs.experiments.methods.RunContext`): each extractor's
   call (eq. 3: oracle, zero-shot on the state, zero-shot on proprioception, and the learned one
   where the run has it fitted; nothing is trained here), eq. 4-6 retrieval at k=2, and the
   fusion of the chunk (switch to a k=2 pair, one forward, unload), each over the chunk
   boundaries of one expert episode of a paper-track unseen task, interleaved in every trial
   with the baseline, the base policy's forward at batch 1; ratios against it. The extractor's
   ``reset`` (once per episode; the zero-shot plan and the learned instruction embedding are
   memoised per instruction) is timed apart, cold (the text model already loaded).
6. **The README's main job on a fresh clone** (run first). ``git clone`` of this checkout's HEAD into a
   temporary folder, then the README's main-job command (its first ``bash`` block that runs
   ``vlapro eval``: venv, ``pip install ".[eval]"``, the quick pipeline), each ``&&`` step timed
   (the goal: the whole at most 5 minutes, install included). pip's download cache is whatever
   this machine holds (the JSON records its size); a machine with an empty cache downloads more.
   ``--no-main-job`` skips it.

The three goal figures (the base's eval ratio, the per-sample fused forward at batch 1 and 32,
the main job's time) head the results, measured in this one run.

Needs a trained run (``--root``: the main job's ``vlapro eval --quick --root artifacts/quick``
folder; built with the quick preset if missing). Writes ``docs/results/speed/engine_bench.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import json
import copy
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402

from vlapro_envs.experiments.results import environment, markdown_table, write_json, write_text  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"


def time_steps(env, actions: np.ndarray) -> float:
    """Seconds per ``env.step`` over ``actions`` (the measure of ``bench_env.py``)."""
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return (time.perf_counter() - t0) / len(actions)


def raw_steps_per_s(task: str, steps: int = 1000, block: int = 250) -> float:
    """Raw Meta-World ``step`` of the task's own Meta-World class (a stock task, or the variant subclass)."""
    from vlapro_envs.env import VLAProTaskEnv

    env = VLAProTaskEnv(task).unwrapped_metaworld  # the Meta-World env itself, set up as bench_env's stock_env
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (steps, 4)).astype(np.float32)
    env.reset()
    best = min(time_steps(env, actions[i:i + block]) for i in range(0, steps, block))
    env.close()
    return 1.0 / best


def engine_steps_per_s(job, cache: dict) -> tuple[float, list]:
    from vlapro_envs.experiments.engine import run_job

    t0 = time.perf_counter()
    recs = run_job(job, cache)
    wall = time.perf_counter() - t0
    return sum(r.steps for r in recs) / wall, recs


def record_episodes(job, cache: dict) -> list[tuple[int, list]]:
    """Each episode's seed and the actions its Meta-World env received, from one untimed run of ``job``."""
    from vlapro_envs.catalog import get_task
    from vlapro_envs.experiments.engine import pooled_env, run_job

    env_id = get_task(job.task).env_id
    logs: list[list] = []
    mws = []
    for i in range(len(job.seeds)):
        mw = pooled_env(cache, env_id, i, max_steps=job.max_steps, **dict(job.env_kwargs)).unwrapped.unwrapped_metaworld
        log: list = []
        logs.append(log)
        mws.append(mw)
        mw.step = (lambda step, log: lambda a: (log.append(np.array(a, copy=True)), step(a))[1])(mw.step, log)
    try:
        run_job(job, cache)
    finally:
        for mw in mws:
            del mw.step  # the class's step again
    return list(zip(job.seeds, logs))


def raw_episodes_steps_per_s(mw, episodes: list[tuple[int, list]]) -> float:
    """Raw Meta-World on the same episodes: reset from each episode's seed (as the suite seeds it), then its actions."""
    t0 = time.perf_counter()
    n = 0
    for seed, actions in episodes:
        mw.np_random = np.random.default_rng(int(np.random.default_rng(seed).integers(2**63 - 1)))
        mw.reset()
        for a in actions:
            mw.step(a)
        n += len(actions)
    return n / (time.perf_counter() - t0)


def forward_ratios(run: Path, trials: int = 300) -> dict:
    import torch

    from vlapro_envs.memory.bank import ProceduralMemoryBank
    from vlapro_envs.memory.fusion import attach
    from vlapro_envs.policies.base import load_policy

    torch.set_num_threads(1)
    pol = load_policy(run / "policy").eval()
    merged_pol = copy.deepcopy(pol)  # before anything is attached: a copy would carry the patched layers
    bank = ProceduralMemoryBank.load(run / "bank", module=pol)
    a, b, c = bank.tasks[:3]
    two = {a: 0.6, b: 0.4}
    merged = attach(merged_pol, bank, mode="merged")
    fact = attach(pol, bank)
    torch.manual_seed(0)
    out = {}
    for B in (1, 32):
        x, e = torch.randn(B, 39), torch.randn(B, 384)
        mixed = [two if i % 2 else {a: 0.5, c: 0.5} for i in range(B)]  # two pairs sharing a task, as episodes retrieve
        switch = {"factored_k2": lambda: fact.activate(two), "per_sample_k2": lambda: fact.activate_batch([two] * B),
                  "per_sample_mixed_k2": lambda: fact.activate_batch(mixed), "merged_k2": lambda: merged.activate(two)}
        names = ["base", "factored_k2", "per_sample_k2"] + (["per_sample_mixed_k2"] if B > 1 else []) + ["merged_k2"]
        times: dict[str, list] = {k: [] for k in names}
        switches: dict[str, list] = {k: [] for k in names if k != "base"}

        def once(name: str, n: int = 20) -> None:
            net = merged_pol if name == "merged_k2" else pol
            with torch.no_grad():
                if name == "base":
                    fact.deactivate()
                else:
                    t0 = time.perf_counter()
                    switch[name]()
                    switches[name].append(time.perf_counter() - t0)
                net(x, e)
                t0 = time.perf_counter()
                for _ in range(n):
                    net(x, e)
                times[name].append((time.perf_counter() - t0) / n)
            fact.deactivate()
            merged.deactivate()

        for _ in range(trials):
            for name in names:
                once(name)
        med = {k: float(np.median(v)) for k, v in times.items()}
        out[str(B)] = {k: v * 1e6 for k, v in med.items()}
        out[str(B)].update({f"{k}_ratio": v / med["base"] for k, v in med.items() if k != "base"})
        out[str(B)].update({f"{k}_switch": float(np.median(v)) * 1e6 for k, v in switches.items()})
    fact.detach()
    merged.detach()
    return out


def chunk_boundaries(task: str, seed: int = 1000, horizon: int = 8, steps: int = 200) -> tuple[str, list]:
    """The instruction and the ``(obs, info)`` of every chunk boundary of one expert episode of ``task``."""
    from vlapro_envs.env import VLAProTaskEnv
    from vlapro_envs.experts import make_expert

    env = VLAProTaskEnv(task)
    obs, info = env.reset(seed=seed)
    expert = make_expert(task)
    out = []
    for t in range(steps):
        if t % horizon == 0:
            out.append((obs.copy(), dict(info)))
        obs, _, term, trunc, info = env.step(expert(obs))
        if term or trunc or info.get("success"):
            break
    env.close()
    return str(out[0][1]["instruction"]), out


EXTRACTOR_ROWS = ("oracle", "zero_shot", "zero_shot_proprio", "learned")
"""The extractors part 5 times (:data:`vlapro_envs.experiments.engine.EXTRACTORS`); the learned one where fitted."""


def extractor_latency(run: Path, task: str = "block-place-behind", trials: int = 200) -> dict:
    """Part 5: per chunk boundary, each extractor's call, retrieval and the chunk's fusion against the base forward (us)."""
    import torch

    from vlapro_envs.experiments.engine import EngineError
    from vlapro_envs.experiments.methods import RunContext
    from vlapro_envs.policies.extractors import append_dedup

    torch.set_num_threads(1)
    ctx = RunContext(str(run), "minilm")
    instruction, boundaries = chunk_boundaries(task, horizon=ctx.horizon)
    emb = ctx.encoder([instruction])  # loads the text model: the resets below time their own work, not its load
    exts, missing, reset_us = {}, {}, {}
    for name in EXTRACTOR_ROWS:
        try:
            exts[name] = ctx.extractor(name)
        except EngineError as exc:
            missing[name] = str(exc)
            continue
        t0 = time.perf_counter()
        exts[name].reset(instruction)  # cold: the first episode of this instruction
        reset_us[name] = (time.perf_counter() - t0) * 1e6
    queries = [exts["oracle"](o, i, []) for o, i in boundaries]
    xs = [torch.as_tensor(np.asarray(o, dtype=np.float32)[None]) for o, _ in boundaries]
    a, b = ctx.bank.tasks[:2]
    pair = {a: 0.6, b: 0.4}

    def forward() -> None:
        for x in xs:
            ctx.policy(x, emb)

    def fused_chunk() -> None:
        for x in xs:
            ctx.handle.activate(pair)
            ctx.policy(x, emb)
            ctx.handle.deactivate()

    def extract(ext):
        def f() -> None:
            ext.reset(instruction)
            history: list = []
            for o, i in boundaries:
                append_dedup(history, ext(o, i, history))
        return f

    def retrieve() -> None:
        for q in queries:
            ctx.bank.retrieve(q, k=2)

    fns = {"base_forward": forward, "fusion_k2": fused_chunk, "retrieval_k2": retrieve,
           **{f"extract_{n}": extract(e) for n, e in exts.items()}}
    times: dict[str, list] = {k: [] for k in fns}
    order = list(fns)
    rng = np.random.default_rng(0)
    with torch.no_grad():
        for f in fns.values():
            f()  # warm-up
        for _ in range(trials):
            rng.shuffle(order)
            for k in order:
                t0 = time.perf_counter()
                fns[k]()
                times[k].append((time.perf_counter() - t0) / len(boundaries))
    ctx.handle.detach()
    med = {k: float(np.median(v)) * 1e6 for k, v in times.items()}
    return {"task": task, "instruction": instruction, "boundaries": len(boundaries), "trials": trials,
            "per_chunk_us": med, "ratio_to_base_forward": {k: v / med["base_forward"] for k, v in med.items()},
            "reset_cold_us": reset_us, "not_timed": missing}


def extractor_markdown(e: dict) -> list[str]:
    """Part 5's section (the rows of :func:`extractor_latency`)."""
    us, ratio, reset = e["per_chunk_us"], e["ratio_to_base_forward"], e["reset_cold_us"]
    rows = [["base forward, batch 1 (baseline)", "base_forward", ""],
            ["fusion: switch to a k=2 pair, forward, unload", "fusion_k2", ""],
            ["retrieval, eq. 4-6, k=2", "retrieval_k2", ""]]
    rows += [[f"extractor {n} (eq. 3)", f"extract_{n}", n] for n in EXTRACTOR_ROWS]
    table = [[label, f"{us[key]:.1f}", f"{ratio[key]:.2f}x", f"{reset[n] / 1e3:.1f}" if n in reset else ""]
             if key in us else [label, "not timed", "", e["not_timed"].get(n, "").split(";")[0]]
             for label, key, n in rows]
    return ["", f"## Extractor per chunk, beside fusion (us per chunk boundary, median of {e['trials']} interleaved trials)",
            "", f"Over the {e['boundaries']} chunk boundaries of one expert episode of {e['task']} (the paper track's), "
            "as the engine builds each piece (`RunContext`); ratios against the base forward timed in the same trials. "
            "Reset: the extractor's once-per-episode call, cold (the first episode of the instruction, the text model "
            "loaded; the zero-shot extractors share one process-wide cache of the schema values' description "
            "embeddings, which the first one fills).", "",
            markdown_table(["per chunk", "us", "/ base forward", "reset, cold (ms)"], table)]


MAIN_JOB_GOAL_S = 300.0
"""The README's main job on a fresh machine, install included, at most 5 minutes (issue 39)."""
EVAL_RATIO_GOAL = 0.8
FUSED_RATIO_GOAL = 1.2


def readme_main_job(readme: Path) -> list[str]:
    """The README's main-job command split at ``&&``: its first ``bash`` block that runs ``vlapro eval``."""
    for block in re.findall(r"```bash\n(.*?)```", readme.read_text(), re.DOTALL):
        if "vlapro eval" in block:
            return [step.strip() for step in " ".join(block.replace("\\\n", " ").split()).split(" && ")]
    raise SystemExit(f"{readme.name} has no ```bash block that runs `vlapro eval`: nothing to time as the main job")


def _tree_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20 if path.is_dir() else 0.0


def main_job_fresh(repo: Path, *, timeout_s: float = 1800.0) -> dict:
    """Part 6: the README's main job in a fresh clone of ``repo``'s HEAD, each ``&&`` step timed (s)."""
    steps = readme_main_job(repo / "README.md")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    venv_bin = str(Path(sys.prefix) / "bin")
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if p != venv_bin)
    cache = subprocess.run(["python3", "-m", "pip", "cache", "dir"], capture_output=True, text=True, env=env, timeout=60)
    cache_mb = _tree_mb(Path(cache.stdout.strip())) if cache.returncode == 0 else None
    deadline = time.monotonic() + timeout_s
    with tempfile.TemporaryDirectory(prefix="vlapro-main-job-") as tmp:
        clone = Path(tmp) / "vlapro-envs"
        subprocess.run(["git", "clone", "--quiet", str(repo), str(clone)], check=True, timeout=300)
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=clone, capture_output=True, text=True,
                                check=True).stdout.strip()
        timed = []
        for step in steps:
            t0 = time.perf_counter()
            try:
                p = subprocess.run(step, shell=True, cwd=clone, env=env, capture_output=True, text=True,
                                   timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise SystemExit(f"the main job ran past {timeout_s:.0f} s at `{step}`") from None
            timed.append({"command": step, "wall_s": time.perf_counter() - t0})
            if p.returncode:
                raise SystemExit(f"the main job's step `{step}` failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
        venv_mb = _tree_mb(clone / ".venv")
        printed = p.stdout.strip().splitlines()
        written = sorted(clone.glob("artifacts/quick/eval/*_table1.json"))
        phases = json.loads(written[0].read_text()).get("wall_s") if written else None  # the job's own split
    install = sum(t["wall_s"] for t in timed if "vlapro eval" not in t["command"])
    total = sum(t["wall_s"] for t in timed)
    return {"commit": commit, "steps": timed, "install_s": install, "job_s": total - install, "total_s": total,
            "goal_s": MAIN_JOB_GOAL_S, "pip_cache_mb": cache_mb, "venv_mb": venv_mb, "job_phases_s": phases,
            "printed_tail": printed[-16:]}


def goals_markdown(result: dict) -> list[str]:
    """The three speed goals of issue 39, as this run measured them."""
    rows = []
    for r in result["steps"]:
        rows.append([f"evaluation steps/s over raw Meta-World's, base, {r['task']} (same episodes)",
                     f"{r['base_ratio']:.2f}", f">= {EVAL_RATIO_GOAL}", "met" if r["base_ratio"] >= EVAL_RATIO_GOAL else "missed"])
    for bt, v in result["forward_us"].items():
        rows.append([f"per-sample fused forward k=2 over the base's, batch {bt}", f"{v['per_sample_k2_ratio']:.2f}x",
                     f"<= {FUSED_RATIO_GOAL}x", "met" if v["per_sample_k2_ratio"] <= FUSED_RATIO_GOAL else "missed"])
    mj = result.get("main_job")
    if mj:
        rows.append(["the README's main job on a fresh clone, install included (s)",
                     f"{mj['total_s']:.0f} (install {mj['install_s']:.0f}, job {mj['job_s']:.0f})",
                     f"<= {mj['goal_s']:.0f}", "met" if mj["total_s"] <= mj["goal_s"] else "missed"])
    else:
        rows.append(["the README's main job on a fresh clone, install included (s)", "not measured in this run",
                     f"<= {MAIN_JOB_GOAL_S:.0f}", ""])
    return ["## The speed goals, measured in this run", "",
            markdown_table(["figure", "measured", "goal", ""], rows)]


def main_job_markdown(mj: dict) -> list[str]:
    """Part 6's section."""
    cache = "unknown" if mj["pip_cache_mb"] is None else f"{mj['pip_cache_mb']:.0f} MB"
    md = ["", "## The README's main job on a fresh clone", "",
          f"`git clone` of commit `{mj['commit'][:12]}` into a temporary folder, then the README's command, "
          f"each step timed; pip's download cache held {cache} before the run (a machine with an empty one "
          f"downloads what it lacks); the venv came to {mj['venv_mb']:.0f} MB."
          + (f" Measured alone by `{mj['command']}`." if mj.get("command") else ""), "",
          markdown_table(["step", "wall s"], [[f"`{t['command']}`", f"{t['wall_s']:.1f}"] for t in mj["steps"]]
                         + [["total", f"{mj['total_s']:.1f}"]])]
    ph = mj.get("job_phases_s")
    if ph:
        parts = ", ".join(f"{k.replace('_', ' ')} {v:.0f} s" for k, v in ph.items() if v is not None and k != "total")
        rest = ph["total"] - sum(v for k, v in ph.items() if v is not None and k != "total")
        md += ["", f"The job's own split (its results JSON's `wall_s`): {parts}, the rest (fitting the learned "
               f"extractor, its accuracy, the statistics and the report) {rest:.0f} s, of {ph['total']:.0f} s."]
    return md


def render(result: dict) -> str:
    """The results Markdown of one ``result`` (what :func:`main` writes to JSON)."""
    rows, fwd, bk = result["steps"], result["forward_us"], result["backends"]
    backends = {k: v for k, v in bk.items() if isinstance(v, dict)}
    repeats = result.get("repeats") or len(rows[0]["rounds"]["base"])
    f = result.get("forward") or {"command": result["command"], "trials": 300, "load_average": result["load_average"]}
    loads = lambda la: ", ".join(f"{x:.1f}" for x in la)  # noqa: E731
    fwd_note = "" if f["command"] == result["command"] else (
        f" Measured alone by `{f['command']}`; load average at its end {loads(f['load_average'])}.")
    md = ["# Rollout engine benchmark", "", f"`{result['command']}`; load average at the end "
          f"{loads(result['load_average'])} (2 cores, shared with other work: ratios, not absolute times).", "",
          *goals_markdown(result), "",
          "## Evaluation steps/s against raw Meta-World (one core)", "",
          f"Medians of {repeats} interleaved rounds. Raw, same episodes: the task's Meta-World env reset from each "
          "episode's seed and stepped with the actions the base job sent it (resets included); raw, random steps: "
          "`step` alone with random actions (`bench_env.py`'s measure). Ratios are eval steps/s over raw steps/s.", "",
          markdown_table(["task", "env steps (episodes)", "raw, same episodes", "raw, random steps", "base eval",
                          "ratio (same episodes)", "ratio (random steps)", "VLA-Pro k=2 eval", "ratio (same episodes)",
                          "ratio (random steps)"],
                         [[r["task"], f"{r['base_env_steps']} ({r['episodes']})", f"{r['raw_episodes_steps_per_s']:.0f}",
                           f"{r['raw_steps_per_s']:.0f}", f"{r['base_steps_per_s']:.0f}", f"{r['base_ratio']:.2f}",
                           f"{r['base_ratio_random']:.2f}", f"{r['vlapro[oracle,k=2]_steps_per_s']:.0f}",
                           f"{r['vlapro[oracle,k=2]_ratio']:.2f}", f"{r['vlapro[oracle,k=2]_ratio_random']:.2f}"]
                          for r in rows]),
          "", f"## Backends ({bk['jobs']} jobs, {bk['episodes']} episodes)", "",
          markdown_table(["backend", "wall s", "records identical to local, 1 worker"],
                         [[k, f"{v['wall_s']:.1f}", v["identical_to_local_1"]] for k, v in backends.items()]),
          "", f"## Fused forward of the base policy (us, median of {f['trials']} interleaved trials; switch cost in brackets)",
          "", f"Ratios against the base forward timed in the same trials.{fwd_note}", "",
          markdown_table(["batch", "base", "factored k=2", "per-sample k=2", "per-sample, two pairs (union 3)", "merged k=2"],
                         [[bt, f"{v['base']:.1f}"] + [
                             f"{v[k]:.1f} ({v[k + '_ratio']:.2f}x) [{v[k + '_switch']:.0f}]" if k in v else "n/a (one sample)"
                             for k in ("factored_k2", "per_sample_k2", "per_sample_mixed_k2", "merged_k2")]
                          for bt, v in fwd.items()]),
          "", "## Batching and rounding", "",
          f"{result['rounding']['outcome_differs']} of {result['rounding']['episodes']} episodes end differently "
          "(success or step count) run alone than in their job's batch."]
    if result.get("extractors"):
        md += extractor_markdown(result["extractors"])
    if result.get("main_job"):
        md += main_job_markdown(result["main_job"])
    return "\n".join(md)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=ROOT / "artifacts" / "quick")
    ap.add_argument("--tasks", default="block-push-behind,block-place-behind")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--out", type=Path, default=RESULTS / "speed" / "engine_bench")
    ap.add_argument("--trials", type=int, default=300, help="interleaved trials of the fused-forward timing")
    ap.add_argument("--no-main-job", action="store_true",
                    help="skip part 6, the README's main job on a fresh clone (about 5 minutes)")
    ap.add_argument("--forward-only", action="store_true",
                    help="measure the fused forward alone and write it into the existing results")
    ap.add_argument("--main-job-only", action="store_true",
                    help="measure part 6 alone (the README's main job) and write it into the existing results")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from vlapro_envs.experiments.engine import Job, LocalBackend, Method, make_backend, run_job, run_jobs

    run = a.root / "seed_0"
    if not (run / "bank" / "bank.json").is_file():
        from vlapro_envs.experiments.pipeline import build

        print(f"no run under {a.root}; building the quick pipeline there", file=sys.stderr)
        build(a.root, train_seeds=[0], quick=True)
    command = "python benchmarks/bench_eval.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if a.forward_only:
        import json

        path = a.out.with_suffix(".json")
        if not path.is_file():
            raise SystemExit(f"--forward-only writes into {path}, which does not exist yet; run the whole benchmark first")
        result = json.loads(path.read_text())
        result["forward_us"] = forward_ratios(run, a.trials)
        result["extractors"] = extractor_latency(run)
        result["forward"] = {"command": command, "trials": a.trials, "load_average": os.getloadavg()}
        write_json(path, result)
        md = render(result)
        write_text(a.out.with_suffix(".md"), md)
        print(md[md.index("## Fused forward"):md.index("## Batching")].strip())
        print(md[md.index("## Extractor per chunk"):].strip())
        return result
    if a.main_job_only:
        import json

        path = a.out.with_suffix(".json")
        if not path.is_file():
            raise SystemExit(f"--main-job-only writes into {path}, which does not exist yet; run the whole benchmark first")
        result = json.loads(path.read_text())
        result["main_job"] = {**main_job_fresh(ROOT), "command": command}
        write_json(path, result)
        md = render(result)
        write_text(a.out.with_suffix(".md"), md)
        print(md[md.index("## The README's main job"):].strip())
        return result
    main_job = None  # first: the part whose figure is absolute seconds, before this process holds models and envs
    if not a.no_main_job:
        print("part 6: the README's main job on a fresh clone", file=sys.stderr, flush=True)
        main_job = main_job_fresh(ROOT)
        print(f"part 6 done: {main_job['total_s']:.0f} s", file=sys.stderr, flush=True)
    tasks = [t for t in a.tasks.split(",") if t]
    seeds = tuple(range(1000, 1000 + a.episodes))
    rows = []
    cache: dict = {}
    for task in tasks:
        from vlapro_envs.env import VLAProTaskEnv

        jobs = {"base": Job(Method("base"), task, seeds, 0, str(run.resolve())),
                "vlapro[oracle,k=2]": Job(Method("vlapro", extractor="oracle", k=2), task, seeds, 0, str(run.resolve()))}
        for job in jobs.values():
            run_job(job, cache)  # load models and embedder once (the per-process cache), make the pooled envs
        episodes = record_episodes(jobs["base"], cache)
        mw = VLAProTaskEnv(task).unwrapped_metaworld
        got: dict[str, list] = {"raw_episodes": [], "raw_random": [], **{k: [] for k in jobs}}
        for _ in range(a.repeats):
            got["raw_episodes"].append(raw_episodes_steps_per_s(mw, episodes))
            got["raw_random"].append(raw_steps_per_s(task))
            for name, job in jobs.items():
                got[name].append(engine_steps_per_s(job, cache)[0])
        mw.close()
        med = {k: float(np.median(v)) for k, v in got.items()}
        rows.append({"task": task, "episodes": len(seeds), "base_env_steps": sum(len(x) for _, x in episodes),
                     "raw_episodes_steps_per_s": med["raw_episodes"], "raw_steps_per_s": med["raw_random"],
                     **{f"{k}_steps_per_s": med[k] for k in jobs},
                     **{f"{k}_ratio": med[k] / med["raw_episodes"] for k in jobs},
                     **{f"{k}_ratio_random": med[k] / med["raw_random"] for k in jobs},
                     "rounds": {k: v for k, v in got.items()}})
    # backends and rounding
    jl = [Job(Method(m, **kw), t, seeds[:10], 0, str(run.resolve()))
          for t in tasks for m, kw in (("base", {}), ("vlapro", {"extractor": "oracle", "k": 2}), ("source_lora", {}))]
    backends = {}
    ref = None
    for name, backend in [("local, 1 worker", LocalBackend(1)), ("local, 2 workers", LocalBackend(2))] + \
            ([] if a.no_ray else [("ray (local, 2 CPUs)", make_backend("ray", workers=2))]):
        t0 = time.perf_counter()
        recs = run_jobs(jl, backend, progress=False)
        backends[name] = {"wall_s": time.perf_counter() - t0,
                          "identical_to_local_1": ref is None or [r.to_dict() for r in recs] == ref}
        if ref is None:
            ref = [r.to_dict() for r in recs]
    if not a.no_ray:
        import ray

        ray.shutdown()  # its idle workers would otherwise run beside the parts below
    diffs = total = 0
    for job in jl:
        together = run_job(job)
        for r in together:
            alone = run_job(Job(job.method, job.task, (r.seed,), job.train_seed, job.run))[0]
            total += 1
            diffs += (alone.success, alone.steps) != (r.success, r.steps)
    fwd = forward_ratios(run, a.trials)
    result = {"main_job": main_job, "command": command, "steps": rows, "repeats": a.repeats,
              "backends": {"jobs": len(jl), "episodes": sum(len(j.seeds) for j in jl), **backends},
              "rounding": {"episodes": total, "outcome_differs": diffs}, "forward_us": fwd,
              "extractors": extractor_latency(run),
              "forward": {"command": command, "trials": a.trials, "load_average": os.getloadavg()},
              "load_average": os.getloadavg(), "environment": environment()}
    md = render(result)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(a.out.with_suffix(".json"), result)
    write_text(a.out.with_suffix(".md"), md)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vlapro_envs.experiments.report import save_figure

    fig, ax = plt.subplots(figsize=(6, 3))
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["base_ratio"] for r in rows], 0.4, label="base")
    ax.bar(x + 0.2, [r["vlapro[oracle,k=2]_ratio"] for r in rows], 0.4, label="VLA-Pro oracle k=2")
    ax.axhline(0.8, ls="--", color="grey", lw=0.8)
    ax.set_xticks(x, [r["task"] for r in rows])
    ax.set_ylabel("eval / raw Meta-World steps/s\n(same episodes)")
    ax.legend(fontsize=7)
    save_figure(fig, a.out.with_suffix(".png"))
    print(md)
    return result


if __name__ == "__main__":
    main()
