"""The engine under faults: stuck workers time out, a lost worker is charged to its own job, signals leave no
orphan, and checkpoint records are checked before they are reused.

The jobs here run the method kind ``countdown`` (registered below; its builder lives in this file, which the
workers import): a tiny env whose episode succeeds after ``3 + seed % 4`` steps, with options that make a
job slow (``sleep`` seconds a step), stop or deadlock itself (``stall``), and log each run (``log``), so that
every case runs in about a second of job time. The engine is the real one: records, pools, workers, checkpoints.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from vlapro_envs.errors import VLAProError
from vlapro_envs.experiments.engine import (
    FAULT_ENV,
    FAULT_KIND_ENV,
    CheckpointRecordError,
    CheckpointRootError,
    EngineError,
    Job,
    JobTimeoutError,
    LocalBackend,
    Method,
    WorkerLostError,
    register_method_kind,
    run_jobs,
)

register_method_kind("countdown", "test_robust_engine:build_countdown")
HERE = Path(__file__).resolve().parent
LINUX = sys.platform.startswith("linux")


class _Countdown:
    """An episode that succeeds after ``3 + seed % 4`` steps; reward 1 a step."""

    def __init__(self, sleep: float) -> None:
        self.sleep, self.t, self.goal = sleep, 0, 3

    def reset(self, *, seed: int):
        self.t, self.goal = 0, 3 + seed % 4
        return np.zeros(2, dtype=np.float32), {"success": False}

    def step(self, action):
        if self.sleep:
            time.sleep(self.sleep)
        self.t += 1
        done = self.t >= self.goal
        return np.full(2, self.t, dtype=np.float32), 1.0, done, False, {"success": done}

    def close(self) -> None:
        pass


class _Controller:
    def __init__(self, job: Job) -> None:
        self.stall, self.at = job.option("stall"), job.option("stall_at", 2)
        self.t = 0

    def reset(self, obs, infos) -> None:
        self.t = 0

    def act(self, obs, infos, active):
        if self.stall and self.t == self.at:
            if self.stall == "stop":
                os.kill(os.getpid(), signal.SIGSTOP)
            else:  # a deadlock: a lock taken twice
                lock = threading.Lock()
                lock.acquire()
                lock.acquire()
        self.t += 1
        return np.zeros((len(active), 1))

    def extra(self, i, info) -> dict:
        return {"t": self.t}


def build_countdown(job: Job, cache: dict):
    """The ``countdown`` kind's builder (``(job, cache) -> (Controller, make_env)``)."""
    log = job.option("log")
    if log:
        with open(Path(log) / f"{job.key}.{os.getpid()}.{time.monotonic_ns()}", "w"):
            pass
    return _Controller(job), lambda i: _Countdown(job.option("sleep", 0.0))


def jobs(n: int, **options) -> list[Job]:
    return [Job(Method("countdown"), f"task{i}", (i, i + 10), max_steps=20, options=tuple(options.items()))
            for i in range(n)]


def _dicts(records) -> list[dict]:
    return [r.to_dict() for r in records]


def _runs(log: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for p in log.iterdir():
        key = p.name.rsplit(".", 2)[0]
        out[key] = out.get(key, 0) + 1
    return out


class _NoRuns:
    """A backend that fails the test if asked to run anything."""

    name = "none"

    def map(self, payloads):
        assert not payloads, f"{len(payloads)} job(s) sent to run"
        yield from ()


# -- timeouts ---------------------------------------------------------------------------------------


def test_stuck_workers_are_killed_at_their_timeout_rerun_once_then_named(tmp_path, monkeypatch):
    """One run, two stuck jobs: one SIGSTOPs itself once (the engine's fault injection) and is re-run to the same
    records; one deadlocks on every try and is a JobTimeoutError naming it; the others run once and are kept."""
    log = tmp_path / "log"
    log.mkdir()
    js = jobs(3, sleep=0.01, log=str(log))
    stuck = Job(Method("countdown"), "task-stuck", (1,), max_steps=20, options=(("stall", "hang"), ("log", str(log))))
    marker = tmp_path / "stopped"
    monkeypatch.setenv(FAULT_ENV, f"{marker}:{js[1].key}:2")
    monkeypatch.setenv(FAULT_KIND_ENV, "stop")
    t0 = time.perf_counter()
    # each job runs ~0.2 s; the limit leaves room for a loaded machine (CI beside other work: a 1 s limit
    # once killed a healthy job there), while the stuck ones still end within two limits each
    with pytest.raises(JobTimeoutError) as info:
        run_jobs([js[0], stuck, *js[1:]], LocalBackend(2, job_timeout=4.0), checkpoint_dir=tmp_path / "ck",
                 progress=False)
    wall = time.perf_counter() - t0
    assert marker.read_text() == js[1].key  # that worker did SIGSTOP itself mid-job
    err = info.value
    assert isinstance(err, TimeoutError) and isinstance(err, EngineError) and isinstance(err, VLAProError)
    assert err.job_key == stuck.key and err.tries == 2 and stuck.key in str(err) and "job_timeout=4 s" in str(err)
    assert not any(j.key in str(err) for j in js)
    assert _runs(log) == {js[0].key: 1, js[1].key: 2, js[2].key: 1, stuck.key: 2}  # each stuck try killed, re-run once
    monkeypatch.delenv(FAULT_ENV)
    st: dict = {}
    resumed = run_jobs(js, _NoRuns(), checkpoint_dir=tmp_path / "ck", progress=False, stats=st)
    assert st["resumed"] == 3  # nothing lost: every other job, the re-run one included, was checkpointed
    assert _dicts(resumed) == _dicts(run_jobs(js, LocalBackend(1), progress=False))  # the re-run gave the same records
    assert wall < 60  # two 4 s tries of the stuck job, one of the stopped one, worker start-up on a loaded machine
    print(f"SIGSTOP once + deadlock on every try, job_timeout=4 s: JobTimeoutError after {wall:.1f} s")


# -- blame ------------------------------------------------------------------------------------------


def test_a_worker_killed_on_one_job_is_charged_to_that_job_only(tmp_path, monkeypatch):
    log = tmp_path / "log"
    log.mkdir()
    js = jobs(4, sleep=0.04, log=str(log))  # each job ~0.3 s: the others are mid-run when the victim's worker dies
    victim = js[2]
    monkeypatch.setenv(FAULT_ENV, f":{victim.key}:1")  # empty marker: its worker dies on every try
    with pytest.raises(WorkerLostError) as info:
        run_jobs(js, LocalBackend(2, max_retries=1), checkpoint_dir=tmp_path / "ck", progress=False)
    err = info.value
    assert err.job_key == victim.key and err.tries == 2 and "killed by SIGKILL" in str(err)
    assert not any(j.key in str(err) for j in js if j is not victim)
    runs = _runs(log)
    assert runs.pop(victim.key) == 2 and runs == {j.key: 1 for j in js if j is not victim}  # nobody else re-ran
    assert len(list((tmp_path / "ck").glob("*.json"))) == 3


# -- signals ----------------------------------------------------------------------------------------


def _children(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (Linux /proc)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parents[int(d.name)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - out
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


PARENT = """
import signal
import sys
# a Python started from a terminal handles SIGINT; one started in the background of a non-interactive shell
# (nohup ... &, which CI or a user's script may do) inherits SIGINT ignored and would never see the signal
signal.signal(signal.SIGINT, signal.default_int_handler)
from vlapro_envs.experiments.engine import Job, LocalBackend, Method, register_method_kind, run_jobs
register_method_kind("countdown", "test_robust_engine:build_countdown")
if __name__ == "__main__":
    log = sys.argv[1]
    jobs = [Job(Method("countdown"), "stopped", (0,), max_steps=20, options=(("log", log), ("stall", "stop"))),
            Job(Method("countdown"), "busy", (1,), max_steps=20, options=(("log", log), ("sleep", 30.0)))]
    run_jobs(jobs, LocalBackend(2), progress=False)
"""


@pytest.mark.skipif(not LINUX, reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_to_the_parent_ends_every_worker_and_the_tracker(tmp_path, sig):
    log = tmp_path / "log"
    log.mkdir()
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, str(script), str(log)], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while len(list(log.iterdir())) < 2:  # both workers are inside their jobs (one stopped, one busy)
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read().decode()[-2000:]
            time.sleep(0.1)
        time.sleep(0.3)
        kids = _children(proc.pid)
        assert len(kids) >= 3  # two workers and the resource tracker
        t0 = time.monotonic()
        proc.send_signal(sig)
        proc.wait(timeout=20)
        while any(_alive(k) for k in kids) and time.monotonic() - t0 < 20:
            time.sleep(0.02)
        cleanup = time.monotonic() - t0
        assert not [k for k in kids if _alive(k)], "processes survived the parent"
        assert cleanup < 8.0
        if sig == signal.SIGTERM:
            assert proc.returncode == -signal.SIGTERM  # the parent still ends by SIGTERM, as its default says
        else:
            assert proc.returncode != 0 and b"KeyboardInterrupt" in proc.stderr.read()
        print(f"{sig.name}: parent and {len(kids)} descendants gone {cleanup:.2f} s after the signal")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except OSError:
            pass
        proc.wait()


# -- checkpoint records ------------------------------------------------------------------------------


def _set(field, value):
    def tamper(d):
        d["records"][0][field] = value
    return tamper


TAMPERS = {
    "success-as-string": (_set("success", "false"), "records[0].success"),
    "steps-as-string": (_set("steps", "3"), "records[0].steps"),
    "steps-past-max": (_set("steps", 999), "records[0].steps"),
    "reward-as-bool": (_set("reward", True), "records[0].reward"),
    "seed-of-another-episode": (_set("seed", 77), "records[0].seed"),
    "task-of-another-job": (_set("task", "reach"), "records[0].task"),
    "first-success-without-success": (_set("success", False), "records[0].first_success"),
    "extra-as-list": (_set("extra", []), "records[0].extra"),
    "a-field-missing": (lambda d: d["records"][0].pop("steps"), "records[0]"),
    "an-unknown-field": (lambda d: d["records"][0].update(note=1), "records[0]"),
    "an-episode-dropped": (lambda d: d["records"].pop(), "records"),
    "wall-negative": (lambda d: d.update(wall_s=-1), "wall_s"),
}


@pytest.mark.parametrize("case", sorted(TAMPERS))
def test_a_tampered_record_is_a_typed_error_naming_file_and_field_before_any_job_runs(tmp_path, case):
    js = jobs(2)
    first = run_jobs(js, LocalBackend(1), checkpoint_dir=tmp_path, progress=False)
    assert _dicts(run_jobs(js, _NoRuns(), checkpoint_dir=tmp_path, progress=False)) == _dicts(first)  # resumes
    path = tmp_path / f"{js[1].key}.json"
    data = json.loads(path.read_text())
    tamper, field = TAMPERS[case]
    tamper(data)
    path.write_text(json.dumps(data))
    with pytest.raises(CheckpointRecordError) as info:
        run_jobs(js, _NoRuns(), checkpoint_dir=tmp_path, progress=False)
    assert isinstance(info.value, TypeError) and isinstance(info.value, EngineError)
    assert str(path) in str(info.value) and f"field {field} is" in str(info.value)
    assert "fresh=True" in str(info.value)
    st: dict = {}
    again = run_jobs(js, LocalBackend(1), checkpoint_dir=tmp_path, fresh=True, progress=False, stats=st)
    assert st["run"] == 2 and _dicts(again) == _dicts(first)  # fresh=True re-runs past it


def test_a_checkpoint_root_that_is_a_file_fails_before_any_job_runs(tmp_path):
    root = tmp_path / "ckpt"
    root.write_text("not a folder")
    for bad in (root, root / "sub"):
        with pytest.raises(CheckpointRootError, match="checkpoint_dir") as info:
            run_jobs(jobs(1), _NoRuns(), checkpoint_dir=bad, progress=False)
        assert isinstance(info.value, NotADirectoryError) and isinstance(info.value, EngineError)
    assert root.read_text() == "not a folder"  # left as it was
