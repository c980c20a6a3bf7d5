"""The local backend's worker processes: no hang, no orphan, and a lost worker charged to its own job.

:func:`supervise` runs a job list on ``workers`` ``spawn`` processes that it starts, watches and
ends itself (not a ``concurrent.futures`` pool, which cannot tell whose worker died: a broken
pool fails every unfinished job at once). Each worker runs one job at a time, so the parent
always knows which job a worker holds:

* **a worker that dies** (SIGKILL, out of memory, a crash in C) costs only its own job: that job
  is run again on a fresh worker, at most ``max_retries`` times, then a :class:`WorkerLostError`
  names it; the other workers go on undisturbed;
* **a worker that is stuck** (stopped by SIGSTOP, deadlocked, or slower than ``job_timeout``
  seconds on one job, counted from when the worker took the job up; taking it up may take
  :data:`START_TIMEOUT_S`) is killed and its job run once more (``timeout_retries``), then a
  :class:`JobTimeoutError` names it. The default timeout (:data:`JOB_TIMEOUT_S`, an hour) is far
  above any job of the project (a table-1 job of 30 episodes takes seconds to minutes);
* **SIGTERM or SIGINT to the parent** ends every worker (SIGTERM, SIGCONT for a stopped one, then
  SIGKILL after :data:`SHUTDOWN_GRACE_S`), then the multiprocessing resource tracker if this
  pool started it, then the parent goes on as the signal says: SIGTERM ends it (the handler that
  was in place runs, by default the process dies by SIGTERM), SIGINT raises KeyboardInterrupt.
  Workers ignore SIGINT (a Ctrl-C in a terminal reaches the whole process group; the parent
  decides), and on Linux each worker is SIGKILLed by the kernel if its parent dies without
  cleaning up (``PR_SET_PDEATHSIG``), so a SIGKILLed parent leaves no orphan either;
* nothing waits without a bound: the parent reads each worker's pipe on a reader thread and
  polls at most every :data:`POLL_S` seconds, so a worker stopped in the middle of sending its
  result blocks nothing but its own (killed, at the timeout) job.

A job that raises in its worker raises the same exception in the parent (its worker's traceback
as ``__cause__``), as ``concurrent.futures`` does. Records do not depend on which worker ran a job
or how often, so re-runs keep the engine's guarantee: the same records on any backend.
"""

from __future__ import annotations

import os
import pickle
import queue
import signal
import sys
import threading
import time
import traceback
from collections import Counter, deque
from typing import Any, Iterator, Mapping, Sequence

from vlapro_envs.errors import VLAProError
from vlapro_envs.experiments.engine_jobs import METHOD_KINDS, EngineError, Method

__all__ = [
    "JOB_TIMEOUT_S",
    "SHUTDOWN_GRACE_S",
    "POLL_S",
    "START_TIMEOUT_S",
    "JobTimeoutError",
    "WorkerLostError",
    "supervise",
]

JOB_TIMEOUT_S = 3600.0
"""Default per-job limit: generous (jobs of the project take seconds to minutes); only a stuck worker reaches it."""
SHUTDOWN_GRACE_S = 2.0
"""How long a worker asked to stop (end of the run, or the parent interrupted) gets before SIGKILL."""
POLL_S = 0.2
"""Longest the parent waits between two looks at its workers (deaths, deadlines, signals)."""
START_TIMEOUT_S = 120.0
"""How long a worker may take to take up a job it was handed (a fresh worker imports the package first);
``job_timeout`` counts from then on. Applies when ``job_timeout`` is set."""


class JobTimeoutError(EngineError, TimeoutError):
    """A job ran past ``job_timeout`` on every try: its worker was stopped, deadlocked or too slow (names the job)."""


class WorkerLostError(EngineError, ChildProcessError):
    """A job's own worker died on every try (killed, out of memory, crashed) (names the job)."""


class _RemoteTraceback(VLAProError):
    """The traceback of a job that raised in its worker, attached as ``__cause__``."""

    def __str__(self) -> str:
        return "\n\n" + str(self.args[0]) if self.args else ""


# -- the worker side ------------------------------------------------------------------------------


def _die_with_parent(parent_pid: int) -> None:
    """Linux: the kernel SIGKILLs this worker when its parent dies, cleanly or not."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the line above
        os._exit(1)


def _worker_main(conn: Any, kinds: Mapping[str, str], parent_pid: int) -> None:
    """One worker: receive ``(index, payload)``, run it, send ``("ok", index, records)`` or ``("error", ...)``."""
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    METHOD_KINDS.update(kinds)  # kinds the parent registered (register_method_kind) exist here too
    from vlapro_envs.experiments.engine_episodes import quiet_worker, run_job_payload

    quiet_worker()
    while True:
        try:
            msg = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            return  # the parent is gone
        if msg is None:
            return
        i, payload = msg
        try:
            conn.send_bytes(pickle.dumps(("start", i)))  # job_timeout counts from here
        except OSError:
            return
        try:
            reply = pickle.dumps(("ok", i, run_job_payload(payload)))
        except BaseException as exc:  # noqa: BLE001  (reported to the parent, which raises it)
            tb = traceback.format_exc()
            try:
                reply = pickle.dumps(("error", i, exc, tb))
            except Exception:  # noqa: BLE001  (an exception that cannot travel: its text does)
                reply = pickle.dumps(("error", i, None, tb))
        try:
            conn.send_bytes(reply)
        except OSError:
            return


# -- the parent side ------------------------------------------------------------------------------


class _Worker:
    """One worker process, its pipe and the reader thread that posts what it sends to ``events``."""

    def __init__(self, ctx: Any, wid: int, events: queue.Queue) -> None:
        parent, child = ctx.Pipe(duplex=True)
        self.wid = wid
        self.proc = ctx.Process(target=_worker_main, args=(child, dict(METHOD_KINDS), os.getpid()),
                                name=f"vlapro-engine-worker-{wid}")
        self.proc.start()
        child.close()
        self.conn = parent
        self.job: int | None = None
        self.started = 0.0
        self.deadline = float("inf")
        self.dead_since: float | None = None
        threading.Thread(target=self._read, args=(events,), daemon=True, name=f"vlapro-engine-reader-{wid}").start()

    def _read(self, events: queue.Queue) -> None:
        while True:
            try:
                data = self.conn.recv_bytes()
            except (EOFError, OSError):
                events.put((self.wid, None))
                return
            try:
                events.put((self.wid, pickle.loads(data)))
            except Exception as exc:  # noqa: BLE001  (a reply that cannot be unpickled here)
                events.put((self.wid, ("error", self.job, None, f"the worker's reply could not be read: {exc!r}")))

    def give(self, i: int, payload: Mapping[str, Any], job_timeout: float | None) -> bool:
        self.job, self.started = i, time.monotonic()
        self.deadline = self.started + START_TIMEOUT_S if job_timeout else float("inf")
        try:
            self.conn.send_bytes(pickle.dumps((i, dict(payload))))
            return True
        except (OSError, ValueError):
            return False

    def how_it_ended(self) -> str:
        code = self.proc.exitcode
        if code is None:
            return "still running"
        if code < 0:
            try:
                return f"killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"killed by signal {-code}"
        return f"exited with status {code}"


def _describe(payload: Mapping[str, Any]) -> str:
    from vlapro_envs.experiments.engine_jobs import Job

    try:
        job = Job.from_dict(payload)
        return f"job {job.key} (task {job.task}, method {job.method.name}, seeds {list(job.seeds)[:6]}" + \
               ("...)" if len(job.seeds) > 6 else ")")
    except Exception:  # noqa: BLE001  (a description never fails)
        return f"job {payload.get('task')!r} ({Method.from_dict(payload['method']).name})"


def _end(pool: Sequence[_Worker], *, polite: bool) -> None:
    """End every worker within a bounded time: ask (``polite``), then SIGTERM (and SIGCONT), then SIGKILL."""
    if polite:
        for w in pool:
            if w.job is None and w.proc.exitcode is None:
                try:
                    w.conn.send_bytes(pickle.dumps(None))
                except (OSError, ValueError):
                    pass
        deadline = time.monotonic() + SHUTDOWN_GRACE_S
        for w in pool:
            w.proc.join(max(0.0, deadline - time.monotonic()))
    alive = [w for w in pool if w.proc.exitcode is None]
    for w in alive:
        for sig in (signal.SIGTERM, signal.SIGCONT):  # a stopped worker acts on SIGTERM once continued
            try:
                os.kill(w.proc.pid, sig)
            except OSError:
                pass
    deadline = time.monotonic() + SHUTDOWN_GRACE_S
    for w in alive:
        w.proc.join(max(0.0, deadline - time.monotonic()))
    for w in alive:
        if w.proc.exitcode is None:
            w.proc.kill()
            w.proc.join(SHUTDOWN_GRACE_S)


def _tracker_pid() -> int | None:
    from multiprocessing import resource_tracker

    return getattr(resource_tracker._resource_tracker, "_pid", None)


def _stop_tracker() -> None:
    """End the multiprocessing resource tracker this pool started (bounded: SIGKILL if it lingers)."""
    from multiprocessing import resource_tracker

    rt = resource_tracker._resource_tracker
    fd, pid = getattr(rt, "_fd", None), getattr(rt, "_pid", None)
    if fd is None or pid is None:
        return
    try:
        os.close(fd)  # the tracker exits when every copy of its pipe is closed
    except OSError:
        pass
    rt._fd = rt._pid = None
    deadline = time.monotonic() + SHUTDOWN_GRACE_S
    try:
        while os.waitpid(pid, os.WNOHANG) == (0, 0):
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                break
            time.sleep(0.02)
    except (ChildProcessError, OSError):
        pass


class _Signals:
    """While the supervisor runs in the main thread, SIGTERM sets a flag the loop acts on (within POLL_S)."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._old: Any = None

    def __enter__(self) -> "_Signals":
        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
            self._old = signal.signal(signal.SIGTERM, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.received = signum

    def __exit__(self, *exc: Any) -> None:
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)
        if self.received is not None:
            signal.raise_signal(self.received)  # the handler that was in place decides (by default: the process ends)


def supervise(payloads: Sequence[Mapping[str, Any]], workers: int, *, job_timeout: float | None = JOB_TIMEOUT_S,
              max_retries: int = 2, timeout_retries: int = 1) -> Iterator[tuple[int, list[dict[str, Any]]]]:
    """Run ``payloads`` (``Job.to_dict()`` values) on ``workers`` processes; yield ``(index, records)`` as jobs end."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    events: queue.Queue = queue.Queue()
    todo = deque(range(len(payloads)))
    lost: Counter = Counter()
    timeouts: Counter = Counter()
    pool: dict[int, _Worker] = {}
    size = min(workers, len(payloads))
    tracker_was_running = _tracker_pid() is not None
    clean_end = False
    failed: list[EngineError] = []  # jobs given up: raised once every other job has run
    wid = 0
    with _Signals() as signals:
        try:
            while (todo or any(w.job is not None for w in pool.values())) and signals.received is None:
                while todo and len(pool) < size:
                    pool[wid] = _Worker(ctx, wid, events)
                    wid += 1
                for w in list(pool.values()):
                    if w.job is None and todo and w.dead_since is None:
                        i = todo.popleft()
                        if not w.give(i, payloads[i], job_timeout):
                            w.dead_since = time.monotonic()
                now = time.monotonic()
                deadlines = [w.deadline - now for w in pool.values() if w.job is not None]
                try:
                    got, msg = events.get(timeout=max(0.0, min([POLL_S, *deadlines])))
                except queue.Empty:
                    got, msg = None, None
                if got in pool:
                    w = pool[got]
                    if msg is None:  # its pipe closed: the worker died (every message it sent came first)
                        w.proc.join(SHUTDOWN_GRACE_S)
                        failed += _lose(pool.pop(got), payloads, todo, lost, max_retries, "died")
                    elif msg[0] == "start":
                        if job_timeout and w.job == msg[1]:
                            w.started = time.monotonic()
                            w.deadline = w.started + job_timeout
                    elif msg[0] == "ok":
                        w.job = None
                        yield msg[1], msg[2]
                    else:
                        _, i, exc, tb = msg
                        w.job = None
                        if exc is None:
                            exc = EngineError(f"{_describe(payloads[i]) if i is not None else 'a job'} failed in its "
                                              f"worker: {tb.strip().splitlines()[-1] if tb.strip() else 'no detail'}")
                        raise exc from _RemoteTraceback(tb)
                now = time.monotonic()
                for k, w in list(pool.items()):
                    if w.dead_since is None and w.proc.exitcode is not None:
                        w.dead_since = now
                    if w.dead_since is not None and now - w.dead_since > 1.0:  # dead, and its pipe held elsewhere
                        failed += _lose(pool.pop(k), payloads, todo, lost, max_retries, "died")
                    elif w.job is not None and now > w.deadline:
                        w.proc.kill()
                        w.proc.join(SHUTDOWN_GRACE_S)
                        failed += _lose(pool.pop(k), payloads, todo, timeouts, timeout_retries, "timeout", job_timeout)
            clean_end = signals.received is None  # else signals.__exit__ delivers it again once the workers are ended
            if failed and clean_end:
                if len(failed) > 1:
                    failed[0].args = (f"{failed[0].args[0]}. also given up: "
                                      + "; ".join(f"{e.job_key} ({type(e).__name__})" for e in failed[1:]),)
                raise failed[0]
        finally:
            blocked = {signal.SIGINT, signal.SIGTERM}
            if hasattr(signal, "pthread_sigmask"):
                signal.pthread_sigmask(signal.SIG_BLOCK, blocked)  # a second Ctrl-C does not cut the clean-up short
            try:
                _end(list(pool.values()), polite=clean_end)
                if not clean_end and not tracker_was_running:
                    _stop_tracker()
            finally:
                if hasattr(signal, "pthread_sigmask"):
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, blocked)
    if signals.received is not None:  # the handler in place let this process live on: say what was not run
        left = len(todo) + sum(w.job is not None for w in pool.values())
        raise EngineError(f"the run was stopped by {signal.Signals(signals.received).name}: {left} job(s) not run; "
                          f"the finished ones are kept in checkpoint_dir if one was given")


def _lose(w: _Worker, payloads: Sequence[Mapping[str, Any]], todo: deque, tries: Counter, limit: int, why: str,
          job_timeout: float | None = None) -> list[EngineError]:
    """Charge the loss of worker ``w`` to the job it held (if any): re-queue it first, or give up naming it
    (the error is returned, and raised once the other jobs have run)."""
    i = w.job
    w.job = None
    if w.proc.exitcode is None:
        w.proc.kill()
        w.proc.join(SHUTDOWN_GRACE_S)
    if i is None:
        return []  # an idle worker died: nothing to re-run (a fresh worker takes its place)
    tries[i] += 1
    if tries[i] <= limit:
        todo.appendleft(i)
        return []
    what = _describe(payloads[i])
    if why == "timeout":
        err: EngineError = JobTimeoutError(
            f"{what} ran past job_timeout={job_timeout:g} s {tries[i]} times: its worker was stuck (stopped, "
            f"deadlocked) or the job is slower than the limit; the worker was killed each time. If the job is only "
            f"slow, raise the limit: LocalBackend(job_timeout=...) (None: no limit). The other jobs ran to their end")
    else:
        err = WorkerLostError(f"{what} lost its worker {tries[i]} times (last {w.how_it_ended()}); giving up. The "
                              f"other jobs ran to their end (kept in checkpoint_dir if one was given)")
    err.job_key = what.split(" ")[1]  # type: ignore[attr-defined]
    err.tries = tries[i]  # type: ignore[attr-defined]
    return [err]
