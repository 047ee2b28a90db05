"""Run independent rollout jobs in this process, in a pool of spawned worker processes, or on a Ray cluster.

Every backend calls the same module-level function on the same picklable job, with torch limited to the same
number of threads, so the results are identical whichever backend ran them; they come back in job order.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import os
import pickle
import shutil
import signal
import socket
import sys
import tempfile
import threading
from collections.abc import Callable, Hashable, Iterable, Iterator, Sized
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from types import ModuleType
from typing import Any, NoReturn, TypeVar

from crowdpilot.errors import ConfigError, CrowdpilotError

J = TypeVar("J")
R = TypeVar("R")
T = TypeVar("T")

KINDS = ("serial", "local", "ray")
_RAY_INSTALL = "pip install 'crowdpilot[ray]'"
_CONNECT_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class Backend:
    """Where rollouts run: 'serial' (this process), 'local' (a pool of worker processes), or 'ray'.

    ``ray_address`` is 'local' (start a Ray instance on this machine for the run), 'auto' (the cluster this
    machine belongs to), 'host:port' (a cluster's GCS) or 'ray://host:port' (Ray Client, needs ``ray[client]``);
    None means ``$RAY_ADDRESS``, else 'local'.
    """

    kind: str = "local"
    workers: int = 0  # 0: one per CPU (os.cpu_count(); on a Ray cluster, its CPUs / threads_per_worker)
    ray_address: str | None = None
    threads_per_worker: int = 1  # torch.set_num_threads in each worker, and in serial mode while a job runs

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"kind={self.kind!r}: expected one of {', '.join(KINDS)}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 0:
            raise ConfigError(f"workers={self.workers!r}: expected 0 (one per CPU) or a positive integer")
        if (isinstance(self.threads_per_worker, bool) or not isinstance(self.threads_per_worker, int)
                or self.threads_per_worker < 1):
            raise ConfigError(f"threads_per_worker={self.threads_per_worker!r}: expected a positive integer")
        if self.ray_address is not None:
            if self.kind != "ray":
                raise ConfigError(f"ray_address={self.ray_address!r}: only used with kind='ray', not {self.kind!r}")
            if self.ray_address not in ("auto", "local"):
                _host_port(self.ray_address)


def _host_port(address: str) -> tuple[str, int]:
    """The host and port of a 'host:port' or 'ray://host:port' address; ConfigError if it is neither."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--ray {address}: expected auto, local, host:port or ray://host:port")
    return host.strip("[]"), int(port)


_CACHE: dict[Hashable, Any] = {}


def worker_cache(key: Hashable, factory: Callable[[], T]) -> T:
    """The object cached under ``key`` in this process, built by ``factory()`` on first use.

    A worker builds its expensive objects (an env with its renderer, a loaded policy) once and reuses them
    across the jobs it runs; in serial mode the cache lives in the caller's process and outlasts the run.
    """
    try:
        return _CACHE[key]
    except KeyError:
        value = _CACHE[key] = factory()
        return value


def run_jobs(fn: Callable[[J], R], jobs: Iterable[J], backend: Backend = Backend(),
             on_result: Callable[[int, R], None] | None = None,
             until: Callable[[], bool] | None = None,
             in_order: Callable[[J, R], None] | None = None) -> list[R]:
    """Run ``fn(job)`` for every job; returns the results in job order (with ``in_order``, which
    takes each result, an empty list: none is kept).

    ``jobs`` is drawn lazily, a job only when a worker is about to be free (one queued beyond the
    workers), so it may be an endless generator when ``until`` is given: ``until()`` is asked before
    each job is started, and once it returns True no job is started again and those still running
    are stopped and dropped (their results never reported, None in the returned list).

    ``in_order(job, result)`` is the ordered mode: it is called in the caller's process with each
    result in job order (a result that finishes early waits for those before it), and ``until()``
    is asked before each call: once it holds, no result is handed on. A caller that keeps results
    in job order up to a budget (``in_order`` writes them and counts, ``until``: "the budget is
    met") so gets the same results whichever backend ran them, and drives only what it keeps and
    at most a job per worker more, whatever the workers' speed.

    ``fn`` must be a module-level function and the jobs and results picklable. ``on_result(index, result)`` is
    called in the caller's process as each job finishes (in completion order, before ``in_order``), e.g. to
    advance a progress bar. A job's CrowdpilotError is re-raised as is (a note names the job); any other
    exception becomes ``RuntimeError("rollout job I (JOB) failed: ...")``. On an error or KeyboardInterrupt the
    remaining jobs are cancelled and the workers stopped; no worker outlives the call. A SIGTERM to the caller
    (when run_jobs runs in its main thread) stops the workers and raises ``SystemExit(143)``; a local worker
    whose caller is killed outright (SIGKILL) is killed by the kernel with it (Linux's parent-death signal).

    The local backend starts its workers with the spawn method (forking after torch, OpenMP or EGL have started
    threads is unsafe), which re-imports the caller's main script in each worker: a script calling run_jobs must
    guard its entry point with ``if __name__ == "__main__":`` (console scripts such as crowdpilot's do). With one
    worker or at most one job the local backend runs serially, computing the same results. On Ray,
    one actor per worker holds its own ``worker_cache``. A Ray instance that run_jobs starts ('local', or an
    address) is shut down on return; one already initialised in this process is used as is. Workers on a remote
    cluster must have crowdpilot (and the module of ``fn``) installed, in the versions used here, and be able to
    read the files the jobs name (checkpoints); setting that up, e.g. with a runtime_env, is the user's business.
    """
    queue = _Queue(jobs, until)
    results: dict[int, Any] = {}
    ordered = _InOrder(queue, in_order) if in_order is not None else None

    def finished(index: int, result: Any) -> None:
        if on_result is not None:
            on_result(index, result)
        if ordered is None:
            results[index] = result
        else:
            ordered.put(index, result)

    if queue.stopped() or queue.empty():
        return []
    workers = backend.workers or os.cpu_count() or 1
    if queue.size is not None:
        workers = min(workers, queue.size)
    if backend.kind == "ray":
        _run_ray(fn, queue, backend, finished)
    elif backend.kind == "local" and workers > 1:
        _run_local(fn, queue, workers, backend.threads_per_worker, finished)
    else:
        _run_serial(fn, queue, backend.threads_per_worker, finished)
    return [] if ordered is not None else [results.get(index) for index in range(queue.drawn)]


_NO_JOB = object()


class _Queue:
    """The jobs, drawn one at a time in order (``next()``: (index, job), or None once they are
    exhausted or ``until()`` holds); ``job(index)`` names a drawn one for an error."""

    def __init__(self, jobs: Iterable[Any], until: Callable[[], bool] | None):
        self.size = len(jobs) if isinstance(jobs, Sized) else None  # None: a generator, drawn till it ends
        self._jobs = iter(jobs)
        self._until = until
        self._drawn: list[Any] = []
        self._ahead: Any = _NO_JOB  # the job drawn ahead by empty(), handed out by next()

    @property
    def drawn(self) -> int:
        return len(self._drawn)

    def empty(self) -> bool:
        """Whether there is no job left (one is drawn ahead and kept for ``next()``)."""
        if self._ahead is _NO_JOB:
            self._ahead = next(self._jobs, _NO_JOB)
        return self._ahead is _NO_JOB

    def stopped(self) -> bool:
        """Whether ``until()`` holds."""
        return self._until is not None and self._until()

    def next(self) -> tuple[int, Any] | None:
        if self.stopped():
            return None
        if self.empty():
            return None
        job, self._ahead = self._ahead, _NO_JOB
        self._drawn.append(job)
        return len(self._drawn) - 1, job

    def job(self, index: int) -> Any:
        return self._drawn[index]


class _InOrder:
    """run_jobs's ordered mode: results handed to ``take(job, result)`` in job order, each once
    those before it are; none once ``until()`` holds (the budget is met: later results are not wanted)."""

    def __init__(self, queue: _Queue, take: Callable[[Any, Any], None]):
        self._queue = queue
        self._take = take
        self._pending: dict[int, Any] = {}  # results that finished before one ahead of them
        self._next = 0  # the index of the next result to hand on
        self._closed = False

    def put(self, index: int, result: Any) -> None:
        if self._closed:
            return
        self._pending[index] = result
        while self._next in self._pending:
            if self._queue.stopped():
                self._closed = True
                self._pending.clear()
                return
            result = self._pending.pop(self._next)
            self._take(self._queue.job(self._next), result)
            self._next += 1


def _reraise(index: int, job: Any, exc: BaseException, cause: BaseException | None = None) -> NoReturn:
    """Raise job ``index``'s exception: a CrowdpilotError as is, anything else wrapped with the job named."""
    if isinstance(exc, CrowdpilotError):
        exc.add_note(f"in rollout job {index} ({job!r})")
        raise exc
    raise RuntimeError(f"rollout job {index} ({job!r}) failed: {exc}") from (cause or exc)


def _torch() -> ModuleType | None:
    try:
        import torch
    except ImportError:
        return None
    return torch


def _set_threads(threads: int) -> None:
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch = _torch()
    if torch is not None:
        torch.set_num_threads(threads)


@contextmanager
def _torch_threads(threads: int) -> Iterator[None]:
    """Limit torch to ``threads`` threads, as in a worker, and restore the caller's setting afterwards."""
    torch = _torch()
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _run_serial(fn: Callable, queue: _Queue, threads: int, finished: Callable[[int, Any], None]) -> None:
    while (item := queue.next()) is not None:
        index, job = item
        try:
            with _torch_threads(threads):
                result = fn(job)
        except Exception as exc:
            _reraise(index, job, exc)
        finished(index, result)


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux; elsewhere a no-op), so a killed
    caller leaves no worker, holding its hundreds of MB, behind. (Strictly when the parent's thread that
    started it ends: run_jobs's own thread, which outlives the pool.)"""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before the signal was set: nothing would send it
        os._exit(1)


def _init_worker(threads: int, parent_pid: int) -> None:
    """Local pool worker start-up: die with the caller; the caller handles Ctrl-C (and stops the pool);
    fix the thread count."""
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _set_threads(threads)


def _terminated(signum: int, frame: Any) -> NoReturn:
    raise SystemExit(128 + signum)


@contextmanager
def _sigterm_stops_pool() -> Iterator[None]:
    """While the pool runs, SIGTERM raises SystemExit in the caller, whose clean-up stops the workers
    (the default action would end the caller at once and leave them running). Only the main thread can
    set a handler; one the caller set itself (not the default) is kept."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) not in (
            signal.SIG_DFL, None):
        yield
        return
    before = signal.signal(signal.SIGTERM, _terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def _stop_pool(pool: ProcessPoolExecutor, futures: dict[Future, int], before: set) -> None:
    """Cancel the queued jobs and kill the workers still running one: the pool's own (Python >= 3.14),
    else this process's children that were not there before the pool (``before``), i.e. its workers,
    those still starting too."""
    for future in futures:
        future.cancel()
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    for process in multiprocessing.active_children():
        if process not in before:
            process.terminate()


def _run_local(fn: Callable, queue: _Queue, workers: int, threads: int,
               finished: Callable[[int, Any], None]) -> None:
    with _sigterm_stops_pool():
        _pool_loop(fn, queue, workers, threads, finished)


def _via_file(fn: Callable, folder: str, job: Any) -> str:
    """``fn(job)`` in a pool worker, its result handed back as a pickle file in ``folder``: the pipe to
    the caller then carries only the file's name, one write short enough to be atomic. A worker
    stopped while it handed back a result of megabytes (the episodes) left the pool's reader waiting
    for the rest of the message for ever, and ``run_jobs`` with it."""
    result = fn(job)
    fd, path = tempfile.mkstemp(dir=folder, suffix=".pickle")
    with os.fdopen(fd, "wb") as f:
        pickle.dump(result, f, protocol=pickle.HIGHEST_PROTOCOL)
    return path


def _from_file(path: str) -> Any:
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    finally:
        os.unlink(path)


def _pool_loop(fn: Callable, queue: _Queue, workers: int, threads: int,
               finished: Callable[[int, Any], None]) -> None:
    before = set(multiprocessing.active_children())  # the caller's own children, which _stop_pool leaves
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
                               initargs=(threads, os.getpid()))
    folder = tempfile.mkdtemp(prefix="crowdpilot-results-")
    futures: dict[Future, int] = {}

    def submit() -> None:
        if (item := queue.next()) is not None:
            futures[pool.submit(_via_file, fn, folder, item[1])] = item[0]

    try:
        for _ in range(workers + 1):  # one queued beyond the workers, so none waits for the next job
            submit()
        while futures:
            done, _ = wait(futures, return_when=FIRST_COMPLETED)
            for future in sorted(done, key=futures.__getitem__):
                index = futures.pop(future)
                try:
                    result = _from_file(future.result())
                except Exception as exc:
                    _reraise(index, queue.job(index), exc)
                submit()  # before the caller handles the result (e.g. writes an episode), so the worker goes on
                finished(index, result)
            if futures and queue.stopped():
                _stop_pool(pool, futures, before)  # until() holds: the jobs still running are not wanted
                futures.clear()
    except BaseException:
        _stop_pool(pool, futures, before)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        shutil.rmtree(folder, ignore_errors=True)  # the results of jobs stopped or dropped


class _RayWorker:
    """A Ray actor: one worker process with its own torch thread setting and worker_cache."""

    def __init__(self, threads: int, sys_path: list[str]) -> None:
        # like a spawned worker, find what the caller can import (e.g. the module of fn) when run on this machine
        sys.path.extend(p for p in sys_path if p not in sys.path)
        _set_threads(threads)

    def run(self, fn: Callable, job: Any) -> bytes:
        # pickled here and unpickled by the caller, as from a pool worker: no results pinned in the object store
        return pickle.dumps(fn(job), protocol=pickle.HIGHEST_PROTOCOL)


def _import_ray(address: str) -> ModuleType:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--ray {address}: Ray is not installed; {_RAY_INSTALL}") from None
    return ray


def _connect_ray(ray: ModuleType, address: str, cpus: int) -> None:
    if address == "local":
        ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        return
    if address != "auto":
        host, port = _host_port(address)
        try:  # ray.init waits minutes for an address where nothing listens
            socket.create_connection((host, port), timeout=_CONNECT_TIMEOUT_S).close()
        except OSError as exc:
            raise ConfigError(f"--ray {address}: no Ray cluster reachable there ({exc.strerror or exc})") from None
    try:
        ray.init(address=address, ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"--ray {address}: cannot connect ({reason})") from None


def _run_ray(fn: Callable, queue: _Queue, backend: Backend, finished: Callable[[int, Any], None]) -> None:
    address = backend.ray_address or os.environ.get("RAY_ADDRESS") or "local"
    ray = _import_ray(address)
    threads = backend.threads_per_worker
    started = not ray.is_initialized()
    if started:
        _connect_ray(ray, address, (backend.workers or os.cpu_count() or 1) * threads)
    actors: list = []
    try:
        cpus = int(ray.cluster_resources().get("CPU", 0))
        workers = backend.workers or max(1, cpus // threads)
        if workers * threads > cpus:
            raise ConfigError(f"workers={workers}: the Ray cluster at {address} has {cpus} CPUs, fewer than "
                              f"{workers} workers x {threads} threads")
        actor_class = ray.remote(_RayWorker).options(num_cpus=threads)
        actors = [actor_class.remote(threads, list(sys.path))
                  for _ in range(workers if queue.size is None else min(workers, queue.size))]
        fn_ref = ray.put(fn)
        in_flight: dict[Any, tuple[int, Any]] = {}

        def submit(actor: Any) -> None:
            if (item := queue.next()) is not None:
                in_flight[actor.run.remote(fn_ref, item[1])] = item[0], actor

        for _ in range(2):  # two jobs queued per actor, so it starts the next as soon as one ends
            for actor in actors:
                submit(actor)
        while in_flight:
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            index, actor = in_flight.pop(ref)
            try:
                result = pickle.loads(ray.get(ref))
            except ray.exceptions.RayTaskError as exc:
                _reraise(index, queue.job(index), exc.cause if isinstance(exc.cause, BaseException) else exc, exc)
            except ray.exceptions.RayError as exc:  # the actor died (e.g. a crash in native code)
                _reraise(index, queue.job(index), exc)
            submit(actor)
            finished(index, result)
            if queue.stopped():
                break  # until() holds: the jobs still running are dropped (their actors killed below)
    finally:
        for actor in actors:
            ray.kill(actor)
        if started:
            ray.shutdown()
