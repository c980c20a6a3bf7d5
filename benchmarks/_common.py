"""Shared helpers for the benchmark scripts: episodes, progress bar, atomic JSON / Markdown output.

``run_job`` runs one policy (an expert of some task) on one task's env over a list of seeds and
returns one :class:`Episode` per seed; ``run_jobs`` runs many jobs serially (progress bar per
episode) or in a process pool (``workers > 1``, progress per job). Results are written with
``write_json`` / ``write_text``: to a temp file in the same folder, then ``os.replace``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
if str(ROOT) not in sys.path:  # run as `python benchmarks/x.py` from a checkout
    sys.path.insert(0, str(ROOT))

MAX_STEPS = 500
PASS_RATE = 0.95


@dataclass
class Episode:
    seed: int
    success: bool
    steps_to_success: int | None  # env steps until info["success"] first held (1-based)
    steps: int  # steps run (stops at first success or at max_steps)
    stage_trace_ok: bool  # starts at 0, +0/+1 per step, last stage once successful


@dataclass
class Job:
    env_task: str  # the env the episodes run in
    policy_task: str  # whose expert acts
    seeds: list[int]
    max_steps: int = MAX_STEPS
    metaworld: bool = False  # Meta-World's own policy instead of make_expert's


@dataclass
class JobResult:
    job: Job
    episodes: list[Episode] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def trials(self) -> int:
        return len(self.episodes)

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    def summary(self) -> dict[str, Any]:
        steps = [e.steps_to_success for e in self.episodes if e.success]
        return {
            "env_task": self.job.env_task,
            "policy_task": self.job.policy_task,
            "successes": self.successes,
            "trials": self.trials,
            "success_rate": round(self.rate, 4),
            "seeds": seed_spec(self.job.seeds),
            "failed_seeds": [e.seed for e in self.episodes if not e.success],
            "mean_steps_to_success": round(float(np.mean(steps)), 1) if steps else None,
            "stage_trace_violations": [e.seed for e in self.episodes if not e.stage_trace_ok],
            "wall_s": round(self.wall_s, 1),
        }


def seed_spec(seeds: Sequence[int]) -> str | list[int]:
    """``"0..49"`` for a contiguous range, else the list."""
    s = list(seeds)
    if s and s == list(range(s[0], s[0] + len(s))):
        return f"{s[0]}..{s[-1]}"
    return s


def parse_seeds(n: int | None, spec: str | None) -> list[int]:
    """``--seeds N`` -> 0..N-1; ``--seed-list 3,7,10-12`` -> explicit list."""
    if spec:
        out: list[int] = []
        for part in spec.split(","):
            if "-" in part:
                a, b = part.split("-")
                out += range(int(a), int(b) + 1)
            elif part:
                out.append(int(part))
        return out
    return list(range(int(n if n is not None else 50)))


def _quiet() -> None:
    warnings.filterwarnings("ignore")  # Meta-World's "Constant(s) may be too high" etc.


def run_episode(env: Any, policy: Callable[[np.ndarray], np.ndarray], seed: int, max_steps: int,
                num_stages: int) -> Episode:
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    obs, info = env.reset(seed=seed)
    stage = info["stage"]
    ok = stage == 0
    for t in range(1, max_steps + 1):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        new = info["stage"]
        if not 0 <= new - stage <= 1:
            ok = False
        stage = new
        if info["success"]:
            if stage != num_stages - 1:
                ok = False
            return Episode(seed, True, t, t, ok)
        if terminated or truncated:
            break
    return Episode(seed, False, None, t, ok)


def run_job(job: Job, on_episode: Callable[[Episode], None] | None = None) -> JobResult:
    _quiet()
    import gymnasium as gym

    import vlapro_envs  # noqa: F401  (registers the ids)
    from vlapro_envs.experts import MetaWorldExpert, make_expert

    t0 = time.perf_counter()
    task = vlapro_envs.get_task(job.env_task)
    env = gym.make(task.env_id, max_episode_steps=job.max_steps)
    if job.metaworld:
        source = vlapro_envs.get_task(job.policy_task)
        policy = MetaWorldExpert(source.name, source.metaworld_env)
    else:
        policy = make_expert(job.policy_task)
    res = JobResult(job)
    try:
        for seed in job.seeds:
            ep = run_episode(env, policy, seed, job.max_steps, task.num_stages)
            res.episodes.append(ep)
            if on_episode is not None:
                on_episode(ep)
    finally:
        env.close()
    res.wall_s = time.perf_counter() - t0
    return res


def run_jobs(jobs: Sequence[Job], workers: int = 1, desc: str = "episodes") -> list[JobResult]:
    """Run ``jobs`` (serially, or over ``workers`` processes), with one tqdm bar over episodes."""
    from tqdm import tqdm

    total = sum(len(j.seeds) for j in jobs)
    results: list[JobResult] = []
    with tqdm(total=total, desc=desc, unit="ep", dynamic_ncols=True, file=sys.stderr) as bar:
        if workers <= 1:
            for job in jobs:
                bar.set_postfix_str(_label(job))
                results.append(run_job(job, on_episode=lambda ep: bar.update(1)))
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(workers) as pool:
                for res in pool.imap_unordered(run_job, jobs):
                    results.append(res)
                    bar.set_postfix_str(_label(res.job))
                    bar.update(res.trials)
    key = {(j.env_task, j.policy_task, j.metaworld): i for i, j in enumerate(jobs)}  # back to the jobs' order
    results.sort(key=lambda r: key[(r.job.env_task, r.job.policy_task, r.job.metaworld)])
    return results


def _label(job: Job) -> str:
    label = job.env_task if job.env_task == job.policy_task else f"{job.policy_task}->{job.env_task}"
    return label + (" (Meta-World)" if job.metaworld else "")


def _atomic_write(path: Path, data: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj: Any) -> None:
    _atomic_write(path, json.dumps(obj, indent=1) + "\n")


def write_text(path: Path, text: str) -> None:
    _atomic_write(path, text if text.endswith("\n") else text + "\n")


def publish(name: str, result: dict[str, Any], md: str) -> dict[str, Any]:
    """Write ``results/<name>.json`` and ``results/<name>.md`` atomically, print the Markdown, return ``result``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json(RESULTS / f"{name}.json", result)
    write_text(RESULTS / f"{name}.md", md)
    print(md)
    return result


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join("" if c is None else str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def environment() -> dict[str, Any]:
    import metaworld
    import mujoco

    return {
        "python": platform.python_version(),
        "metaworld": getattr(metaworld, "__version__", "3.1.1"),
        "mujoco": mujoco.__version__,
        "platform": platform.platform(),
    }


def pct(successes: int, trials: int) -> str:
    return f"{100.0 * successes / trials:.0f}%" if trials else "n/a"


__all__ = [
    "Episode", "Job", "JobResult", "MAX_STEPS", "PASS_RATE", "RESULTS", "ROOT", "environment",
    "markdown_table", "parse_seeds", "pct", "run_episode", "run_job", "run_jobs", "seed_spec",
    "write_json", "write_text",
]
