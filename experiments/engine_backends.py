"""Where the engine's jobs run: :class:`LocalBackend` (worker processes of this machine) or :class:`RayBackend`.

A backend has one method, ``map(payloads)``: the jobs as plain data (``Job.to_dict()``) in,
``(index, records)`` pairs out as jobs finish, in any order. Records depend on the job alone,
so every backend gives the same records, bit for bit.
"""

from __future__ import annotations

import os
from typing import Any, Iterator, Sequence

from vlapro_envs.errors import check_choice, check_int, check_number, short_repr
from vlapro_envs.experiments.engine_episodes import quiet_worker, run_job_payload
from vlapro_envs.experiments.engine_jobs import EngineError, _MethodError
from vlapro_envs.experiments.engine_workers import JOB_TIMEOUT_S, supervise

__all__ = ["LocalBackend", "RayBackend", "make_backend", "BACKENDS"]

BACKENDS = ("local", "ray")


class LocalBackend:
    """Jobs on local worker processes (``spawn``), ``workers`` at a time; ``workers=1`` runs in this process.

    The workers are watched (:mod:`vlapro_envs.experiments.engine_workers`): a worker that dies
    (killed, out of memory) costs only its own job, which runs again on a fresh worker at most
    ``max_retries`` times (then :class:`~vlapro_envs.experiments.engine_workers.WorkerLostError`
    names it); a job still running after ``job_timeout`` seconds (a stopped or deadlocked worker)
    has its worker killed and runs once more (``timeout_retries``), then
    :class:`~vlapro_envs.experiments.engine_workers.JobTimeoutError` names it. SIGTERM or SIGINT
    to this process ends every worker first.

    Args:
        workers: processes (default: every core).
        max_retries: re-runs of a job whose worker died.
        job_timeout: seconds one job may run in a worker (default one hour; ``None``: no limit).
        timeout_retries: re-runs of a job that ran past ``job_timeout``.
        in_process: run the jobs in this process, one after the other (default: when
            ``workers == 1``). In-process there is no worker to kill, so no timeout applies; pass
            ``in_process=False`` for one watched worker.
    """

    name = "local"

    def __init__(self, workers: int | None = None, *, max_retries: int = 2, job_timeout: float | None = JOB_TIMEOUT_S,
                 timeout_retries: int = 1, in_process: bool | None = None) -> None:
        self.workers = check_int("workers", workers if workers is not None else (os.cpu_count() or 1), low=1,
                                 error=_MethodError)
        self.max_retries = check_int("max_retries", max_retries, low=0, error=_MethodError)
        self.job_timeout = None if job_timeout is None else check_number("job_timeout", job_timeout, low=0.01,
                                                                        error=_MethodError)
        self.timeout_retries = check_int("timeout_retries", timeout_retries, low=0, error=_MethodError)
        if in_process is not None and not isinstance(in_process, bool):
            raise _MethodError("in_process", in_process, "must be None, True or False")
        self.in_process = self.workers == 1 if in_process is None else in_process
        if self.in_process and self.workers != 1:
            raise _MethodError("in_process", in_process, f"applies to workers=1 only (got workers={self.workers})")

    def map(self, payloads: Sequence[dict[str, Any]]) -> Iterator[tuple[int, list[dict[str, Any]]]]:
        """Yield ``(index, records)`` as jobs finish (any order)."""
        if self.in_process:
            quiet_worker()
            for i, p in enumerate(payloads):
                yield i, run_job_payload(p)
            return
        yield from supervise(payloads, self.workers, job_timeout=self.job_timeout, max_retries=self.max_retries,
                             timeout_retries=self.timeout_retries)


class RayBackend:
    """Jobs as Ray tasks (one CPU each) on a Ray cluster: ``address=None`` starts a local one.

    Ray re-runs a task whose worker died (``max_retries``), so a killed node or worker costs
    only its job. ``num_cpus`` caps a local instance (default: all cores); with an ``address``
    the cluster's own resources apply. Needs the ``[ray]`` extra.
    """

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, max_retries: int = 3) -> None:
        try:
            import ray  # noqa: F401  (only: is it installed)
        except ImportError:
            raise EngineError("backend 'ray' needs Ray: pip install 'vlapro-envs[ray]'") from None
        self.address = address
        self.num_cpus = None if num_cpus is None else check_int("num_cpus", num_cpus, low=1, error=_MethodError)
        self.max_retries = check_int("max_retries", max_retries, low=0, error=_MethodError)

    def _init(self) -> None:
        import ray

        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "ignore_reinit_error": True, "log_to_driver": False}
            if self.address is not None:
                kw["address"] = self.address
            elif self.num_cpus is not None:
                kw["num_cpus"] = self.num_cpus
            ray.init(**kw)

    def map(self, payloads: Sequence[dict[str, Any]]) -> Iterator[tuple[int, list[dict[str, Any]]]]:
        import ray

        self._init()
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries, retry_exceptions=False)(run_job_payload)
        refs = {remote.remote(p): i for i, p in enumerate(payloads)}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    yield refs[ref], ray.get(ref)
                except ray.exceptions.RayError as exc:
                    raise EngineError(f"a Ray task failed for good: {short_repr(exc, 400)}") from exc


def make_backend(name: str = "local", *, workers: int | None = None, address: str | None = None,
                 job_timeout: float | None = JOB_TIMEOUT_S) -> Any:
    """``local`` (``workers`` processes, each job limited to ``job_timeout`` seconds) or ``ray``
    (``address``: a cluster; ``None``: a local instance)."""
    check_choice("backend", name, BACKENDS, error=_MethodError)
    if name == "local":
        if address is not None:
            raise _MethodError("address", address, "applies to backend 'ray' only")
        return LocalBackend(workers, job_timeout=job_timeout)
    if job_timeout not in (None, JOB_TIMEOUT_S):  # Ray keeps its own retries; a timeout asked for would be dropped
        raise _MethodError("job_timeout", job_timeout, "applies to backend 'local' only")
    return RayBackend(address, num_cpus=workers if address is None else None)

