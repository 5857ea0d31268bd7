"""The campaign engine: run a function over a list of items serially, on a local process pool or on a Dask
distributed cluster, with the results in the items' order whatever the order they finish in.

Every executor has ``map(fn, items, on_done=None) -> list``: ``fn`` and the items must pickle (a module-level
function; plain data), and ``fn`` must be deterministic in its item (a campaign run is: its seed is in it), so
a run that is resubmitted gives the same result. ``on_done(index, result)`` is called in this process as each
result arrives.

Losing a worker loses no run:

- :class:`PoolExecutor` (``concurrent.futures.ProcessPoolExecutor``): a worker process that dies (killed, out of
  memory) breaks the whole pool (``BrokenProcessPool``); the runs that had not finished are resubmitted to a fresh
  pool, up to ``max_restarts`` times in a row without progress;
- :class:`DaskExecutor`: the scheduler reschedules the tasks of a worker that died on the others (a task that
  was on ``allowed-failures`` + 1 dying workers is declared ``KilledWorker``: then it is resubmitted under a new
  key, up to ``retries`` times).

Each result comes back with the worker's pid, its peak resident set size (``ru_maxrss``) and the CPU time the
run took: ``worker_rss`` (pid -> bytes) is the memory figure per worker process, ``cpu_seconds`` the CPU the runs
used (on a busy machine, wall time says little). Dask is imported only by :class:`DaskExecutor`.
"""

from __future__ import annotations

import multiprocessing
import os
import resource
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol, TypeVar

from wmr_rt.errors import WmrRtError

T = TypeVar("T")
R = TypeVar("R")

OnDone = Callable[[int, Any], None]


class EngineError(WmrRtError, RuntimeError):
    """The executor could not finish the runs (workers kept dying, the cluster went away)."""


def measured(fn: Callable[[T], R], item: T) -> tuple[R, int, int, float]:
    """``fn(item)`` in a worker, with the worker's pid, its peak RSS [bytes] (Linux's ru_maxrss is in KiB) and
    the CPU time the call took [s]."""
    cpu0 = time.process_time()
    result = fn(item)
    cpu = time.process_time() - cpu0
    return result, os.getpid(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, cpu


class Executor(Protocol):
    """What runs a campaign's items."""

    worker_rss: dict[int, int]
    resubmitted: int
    cpu_seconds: float

    def map(self, fn: Callable[[T], R], items: Sequence[T], on_done: OnDone | None = None) -> list[R]: ...

    def describe(self) -> str: ...


class _Base:
    def __init__(self) -> None:
        self.worker_rss: dict[int, int] = {}  # pid -> peak RSS [bytes] seen in its results
        self.resubmitted = 0  # runs submitted again after a worker died
        self.cpu_seconds = 0.0  # CPU time of the results taken, summed over the workers [s]

    def _take(self, out: tuple[Any, int, int, float]) -> Any:
        result, pid, rss, cpu = out
        self.worker_rss[pid] = max(rss, self.worker_rss.get(pid, 0))
        self.cpu_seconds += cpu
        return result


class SerialExecutor(_Base):
    """Every item in this process, in order."""

    def map(self, fn: Callable[[T], R], items: Sequence[T], on_done: OnDone | None = None) -> list[R]:
        results: list[R] = []
        for i, item in enumerate(items):
            res: R = self._take(measured(fn, item))
            results.append(res)
            if on_done is not None:
                on_done(i, res)
        return results

    def describe(self) -> str:
        return "serially in this process"


class PoolExecutor(_Base):
    """A local pool of ``workers`` processes (``forkserver`` start: workers fork from a clean server, never from
    a parent with threads). A broken pool (a worker died) is replaced and the unfinished items resubmitted."""

    def __init__(
        self,
        workers: int,
        max_restarts: int = 3,
        start_method: str = "forkserver",
        preload: Sequence[str] = ("hil.campaign.runner", "hil.hil_run"),
    ) -> None:
        super().__init__()
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self.max_restarts = max_restarts
        self.start_method = start_method
        self.preload = list(preload)  # modules the fork server imports once (not every worker of every pool)
        self.restarts = 0  # pools replaced

    def map(self, fn: Callable[[T], R], items: Sequence[T], on_done: OnDone | None = None) -> list[R]:
        results: dict[int, R] = {}
        pending = list(range(len(items)))
        ctx = multiprocessing.get_context(self.start_method)
        if isinstance(ctx, multiprocessing.context.ForkServerContext):
            ctx.set_forkserver_preload(self.preload)  # effective when this process starts its server
        fruitless = 0
        while pending:
            done_before = len(results)
            pool = ProcessPoolExecutor(max_workers=min(self.workers, len(pending)), mp_context=ctx)
            try:
                futures: dict[Future[tuple[R, int, int, float]], int] = {
                    pool.submit(measured, fn, items[i]): i for i in pending
                }
                waiting = set(futures)
                while waiting:
                    finished, waiting = wait(waiting, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        i = futures[fut]
                        try:
                            out = fut.result()
                        except BrokenProcessPool:
                            continue  # resubmitted below, to a fresh pool
                        res: R = self._take(out)
                        results[i] = res
                        if on_done is not None:
                            on_done(i, res)
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            pending = [i for i in pending if i not in results]
            if pending:
                self.restarts += 1
                self.resubmitted += len(pending)
                fruitless = 0 if len(results) > done_before else fruitless + 1
                if fruitless > self.max_restarts:
                    raise EngineError(
                        f"the process pool broke {fruitless} times in a row without finishing a run "
                        f"({len(pending)} runs left, the first: item {pending[0]}): a run kills its worker?"
                    )
        return [results[i] for i in range(len(items))]

    def describe(self) -> str:
        return f"on a process pool of {self.workers} workers"


class DaskExecutor(_Base):
    """A Dask distributed cluster: its scheduler's ``address`` (``tcp://host:8786``), or a ``client`` already
    connected (a :class:`distributed.LocalCluster`'s). Its workers must import this project (the same checkout,
    installed) and should run one thread each (``dask worker ADDRESS --nthreads 1 --nworkers N``: the runs are
    pure Python, the GIL serialises threads). A task lost with a worker is rescheduled by the scheduler; one
    declared ``KilledWorker`` (it was on too many dying workers: the scheduler's ``allowed-failures``) is
    resubmitted under a new key up to ``retries`` times."""

    def __init__(
        self, address: str | None = None, client: Any = None, retries: int = 3, timeout: float | None = None
    ) -> None:
        super().__init__()
        if (address is None) == (client is None):
            raise ValueError("give a scheduler address or a client")
        self.address = address
        self.client = client
        self.retries = retries
        self.timeout = timeout  # [s] for the whole map (None: no limit); then EngineError, the rest cancelled

    def map(self, fn: Callable[[T], R], items: Sequence[T], on_done: OnDone | None = None) -> list[R]:
        from distributed import Client, KilledWorker, as_completed

        own = self.client is None
        client = Client(self.address) if own else self.client  # type: ignore[no-untyped-call]
        tag = uuid.uuid4().hex[:12]
        results: dict[int, R] = {}
        tries = [0] * len(items)
        index: dict[str, int] = {}
        live: list[Any] = []  # every future submitted and not yet released

        def submit(i: int, key: str) -> Any:
            fut = client.submit(measured, fn, items[i], key=key, pure=False)
            index[str(fut.key)] = i
            live.append(fut)
            return fut

        try:
            first = [submit(i, f"wmr-run-{tag}-{i}") for i in range(len(items))]
            queue = as_completed(first, timeout=self.timeout)  # type: ignore[no-untyped-call]
            for fut in queue:
                i = index[str(fut.key)]
                try:
                    out = fut.result()
                except KilledWorker:
                    tries[i] += 1
                    if tries[i] > self.retries:
                        raise EngineError(
                            f"item {i}: its task was on dying workers {tries[i]} times (KilledWorker)"
                        ) from None
                    self.resubmitted += 1
                    queue.add(submit(i, f"wmr-run-{tag}-{i}-r{tries[i]}"))  # type: ignore[no-untyped-call]
                    continue
                finally:
                    fut.release()
                res: R = self._take(out)
                results[i] = res
                if on_done is not None:
                    on_done(i, res)
        except TimeoutError:
            client.cancel([f for f in live if not f.done()])
            raise EngineError(f"{len(items) - len(results)} runs not done after {self.timeout:g} s") from None
        except BaseException:
            client.cancel([f for f in live if not f.done()])
            raise
        finally:
            if own:
                client.close()
        return [results[i] for i in range(len(items))]

    def describe(self) -> str:
        return f"on the Dask cluster at {self.address}" if self.address else "on a Dask cluster"


def make_executor(workers: int | None = None, dask: str | None = None) -> Executor:
    """The executor of a command line: ``--dask ADDRESS``, else a pool of ``--workers`` (default: one per CPU;
    1: serially in this process)."""
    if dask:
        return DaskExecutor(address=dask)
    n = workers if workers is not None else (os.cpu_count() or 1)
    return SerialExecutor() if n <= 1 else PoolExecutor(n)
