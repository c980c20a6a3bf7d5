"""Shared helpers for the benchmark scripts: episodes, progress bar, atomic JSON / Markdown output.

A benchmark :class:`Job` is an expert of some task on one task's env over a list of seeds;
``run_jobs`` runs them on the project's rollout engine (:mod:`vlapro_envs.experiments.engine`)
and returns one :class:`JobResult` per job (``wall_s``: the run's wall time shared out by
episodes). Results are written with ``write_json`` / ``write_text``: to a temp file in the same
folder, then ``os.replace``, into ``docs/results/``.
"""

from __future__ import annotations

import json
import platform
import shlex
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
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


def engine_job(job: Job) -> Any:
    """The rollout engine's job for a benchmark job: the expert of ``policy_task`` on ``env_task``."""
    from vlapro_envs.experiments.engine import Job as EngineJob, Method

    params = (() if job.policy_task == job.env_task else (("of", job.policy_task),)) + \
        ((("policy", "metaworld"),) if job.metaworld else ())
    return EngineJob(Method("expert", params=params), job.env_task, tuple(job.seeds), max_steps=job.max_steps)


def run_jobs(jobs: Sequence[Job], workers: int = 1, desc: str = "episodes", backend: Any = None) -> list[JobResult]:
    """Run ``jobs`` on the rollout engine (``workers`` local processes, or ``backend``), in the jobs' order."""
    from vlapro_envs.experiments.engine import LocalBackend, run_jobs as engine_run

    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    t0 = time.perf_counter()
    records = engine_run([engine_job(j) for j in jobs], backend or LocalBackend(max(1, workers)), desc=desc)
    wall = time.perf_counter() - t0
    results, i = [], 0
    for j in jobs:
        res = JobResult(j, wall_s=wall * len(j.seeds) / max(1, sum(len(x.seeds) for x in jobs)))
        for r in records[i:i + len(j.seeds)]:
            res.episodes.append(Episode(r.seed, r.success, r.first_success, r.steps, r.extra["stage_trace_ok"]))
        i += len(j.seeds)
        results.append(res)
    return results


def digest(obj: Any, length: int = 16) -> str:
    """A short, stable hex name for a JSON-able fingerprint (sorted keys)."""
    import hashlib

    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:length]


def cached_json(path: Path, fingerprint: Any, fresh: bool = False) -> dict | None:
    """The JSON at ``path`` if it records ``fingerprint`` (compared as JSON: tuples were saved as lists)."""
    if fresh or not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
    except ValueError:
        return None
    return d if d.get("fingerprint") == json.loads(json.dumps(fingerprint)) else None


def pool_map(fn: Any, jobs: Sequence[dict], workers: int, desc: str) -> list[Any]:
    """``[fn(j) for j in jobs]`` on ``workers`` spawned processes (in this process for 1), in order, with a bar."""
    from tqdm.auto import tqdm

    if not jobs:
        return []
    if workers <= 1:
        return [fn(j) for j in tqdm(jobs, desc=desc)]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results: list[Any] = [None] * len(jobs)
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(fn, j): i for i, j in enumerate(jobs)}
        for f in tqdm(as_completed(futs), total=len(futs), desc=desc):
            results[futs[f]] = f.result()
    return results


def write_json(path: Path, obj: Any) -> None:
    from vlapro_envs.storage import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def write_text(path: Path, text: str) -> None:
    from vlapro_envs.storage import atomic_write_text

    atomic_write_text(path, text if text.endswith("\n") else text + "\n")


def write_png(fig: Any, path: Path, dpi: int = 120) -> str:
    """Save a matplotlib figure as PNG atomically (the project's one figure writer)."""
    from vlapro_envs.experiments.report import save_figure

    return save_figure(fig, path, dpi=dpi)


def publish(name: str, result: dict[str, Any], md: str, results: Path = RESULTS) -> dict[str, Any]:
    """Write ``<results>/<name>.json`` and ``<results>/<name>.md`` atomically (default ``docs/results``),
    print the Markdown, return ``result``."""
    results.mkdir(parents=True, exist_ok=True)
    write_json(results / f"{name}.json", result)
    write_text(results / f"{name}.md", md)
    print(md)
    return result


def run_line(script: str, argv: Sequence[str] | None = None) -> str:
    """The command that produced a result, in backticks: ``python benchmarks/<script> <args>`` (``argv``, default
    ``sys.argv[1:]``), each argument shell-quoted so the line can be pasted back."""
    args = sys.argv[1:] if argv is None else list(argv)
    return f"`{shlex.join(['python', f'benchmarks/{script}', *args])}`"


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
    "markdown_table", "parse_seeds", "pct", "engine_job", "run_jobs", "seed_spec",
    "write_json", "write_text", "write_png",
]
