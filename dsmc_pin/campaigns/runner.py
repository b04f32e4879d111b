"""Running a campaign: chunks of batched scenarios on local processes or a Dask cluster.

* Scenarios are grouped by :func:`~dsmc_pin.campaigns.spec.batch_group_key` and each
  group is cut into chunks of at most ``chunk_size`` (default 32) scenarios, of near
  equal size.  A chunk is one task and one :func:`~dsmc_pin.simulation.simulate_batch`
  call: a batch of B scenarios costs little more per step than one.  The chunking
  depends on the campaign alone, never on the number of workers, so every scenario is
  computed in the same batch (hence to the same bits) however the campaign is run.
* A worker builds arms once per process (``build_arm`` is cached) and runs the batched
  dynamics on ``DSMC_PIN_THREADS`` threads (1 unless set), so parallelism comes from
  processes and OpenMP does not oversubscribe the cores.
* If a whole batch raises, its scenarios are re-run one by one, so one bad scenario is
  recorded as ``error`` and the others of its chunk still complete.
* The main process commits each finished chunk to the :class:`~.store.ResultStore`
  (fsync) before it counts as done.  One loop, :class:`ChunkExecutor`, holds the
  failure rules for every backend (this process, a ``concurrent.futures`` process pool,
  a Dask client): a local worker that dies breaks the process pool, so the pool is
  restarted and the chunks that were in flight re-run one at a time to find the one
  that kills its worker; on Dask, the scheduler reschedules the tasks of a lost worker
  itself and ``retries`` re-runs tasks that raised.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from ..errors import DsmcError, ParameterError
from .spec import Campaign, PlannedScenario

__all__ = [
    "CampaignRun",
    "Chunk",
    "ChunkExecutor",
    "DaskBackend",
    "InlineBackend",
    "ProcessPoolBackend",
    "make_chunks",
    "check_workers",
    "make_executor",
    "require_dask",
    "run_campaign",
    "run_chunk",
]


# ---------------------------------------------------------------------------- chunks
@dataclass
class Chunk:
    """Scenarios of one batch group, run as one simulate_batch call."""

    id: str
    items: list[PlannedScenario]
    base_dir: str
    attempts: int = 0

    def payload(self) -> dict:
        """What is shipped to a worker: plain data (specs), never built objects."""
        return {"id": self.id, "base_dir": self.base_dir,
                "scenarios": [(p.index, p.key, p.spec) for p in self.items]}

    def split(self) -> list[Chunk]:
        return [Chunk(f"{self.id}.{p.index}", [p], self.base_dir) for p in self.items]

    def __len__(self) -> int:
        return len(self.items)


def make_chunks(planned: Sequence[PlannedScenario], chunk_size: int, base_dir: str | os.PathLike) -> list[Chunk]:
    """Cut each batch group into near-equal chunks of at most ``chunk_size`` scenarios,
    in order of the group's first scenario index."""
    groups: dict[str, list[PlannedScenario]] = {}
    for p in sorted(planned, key=lambda p: p.index):
        groups.setdefault(p.group, []).append(p)
    chunks = []
    for group, items in groups.items():
        n = math.ceil(len(items) / chunk_size)
        size, extra = divmod(len(items), n)
        start = 0
        for j in range(n):
            stop = start + size + (1 if j < extra else 0)
            chunks.append(Chunk(f"{group}-{j}", items[start:stop], str(base_dir)))
            start = stop
    return chunks


# ---------------------------------------------------------------------------- the worker side
def _threads() -> int:
    # One process per core: one dynamics thread each unless DSMC_PIN_THREADS says otherwise.
    from ..arm_loading import default_threads

    return default_threads(1)


def _error_row(index: int, key: str, exc: BaseException | str) -> dict:
    msg = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
    return {"index": index, "key": key, "outcome": "error", "message": msg, "metrics": None, "wall_time_s": None}


def _outcome_row(index: int, key: str, out) -> dict:
    metrics = dict(out.metrics)
    wall = metrics.pop("wall_time_s", None)
    if out.diverged:
        outcome, message = "diverged", f"diverged at t = {out.diverged_time:.6g} s: {out.diverged_reason}"
    else:
        outcome, message = "ok", ""
    return {"index": index, "key": key, "outcome": outcome, "message": message, "metrics": metrics,
            "wall_time_s": wall}


def _simulate(built: list[tuple[int, str, Any, Any, Any]], threads: int) -> list[dict]:
    from ..simulation import simulate_batch

    plant, opts = built[0][2], built[0][4]
    outs = simulate_batch(plant, [b[3] for b in built], opts, threads=threads)
    return [_outcome_row(i, k, o) for (i, k, *_), o in zip(built, outs, strict=True)]


def run_chunk(payload: dict) -> dict:
    """Simulate one chunk (runs on a worker).  Never raises for a bad scenario: its row
    says ``error`` with the exception; returns ``{"id", "rows", "worker"}``."""
    from ..scenarios import Scenario

    threads = _threads()
    base_dir = payload["base_dir"]
    rows: dict[int, dict] = {}
    built = []
    for index, key, spec in payload["scenarios"]:
        try:
            plant, case, opts = Scenario(spec, base_dir).build(record=False)
            built.append((index, key, plant, case, opts))
        except Exception as exc:  # noqa: BLE001 - recorded, the campaign goes on
            rows[index] = _error_row(index, key, exc)
    if built:
        try:
            for r in _simulate(built, threads):
                rows[r["index"]] = r
        except Exception as batch_exc:  # noqa: BLE001
            if len(built) == 1:
                rows[built[0][0]] = _error_row(built[0][0], built[0][1], batch_exc)
            else:
                # One bad scenario must not sink its chunk: run each alone.  A scenario
                # that passed must be rebuilt: the engine may have resolved its case.
                for index, key, *_ in built:
                    spec = next(s for i, _, s in payload["scenarios"] if i == index)
                    try:
                        plant, case, opts = Scenario(spec, base_dir).build(record=False)
                        rows[index] = _simulate([(index, key, plant, case, opts)], threads)[0]
                    except Exception as exc:  # noqa: BLE001
                        rows[index] = _error_row(index, key, exc)
    return {"id": payload["id"], "rows": [rows[i] for i, _, _ in payload["scenarios"]],
            "worker": f"{socket.gethostname()}:{os.getpid()}"}


# ---------------------------------------------------------------------------- executors
# One scheduling loop (ChunkExecutor) holds every rule about failures; a backend only
# submits chunks and reports how each ended: a result, an exception, or "lost" (its
# worker died).  The backends are this process, a concurrent.futures process pool, and
# a Dask client.
Commit = Callable[[Chunk, dict], None]
Task = Callable[[dict], dict]


@dataclass
class Finished:
    """How a submitted chunk ended (exactly one of result / error / lost)."""

    chunk: Chunk
    result: dict | None = None
    error: BaseException | None = None
    lost: bool = False          # its worker died: the chunk may or may not be to blame
    started: bool = True        # False: it never reached a worker (the pool was already broken)


class Backend(Protocol):
    """What :class:`ChunkExecutor` needs from a way of running chunks."""

    capacity: float       # chunks in flight at once
    broken: bool          # the pool died (every chunk in flight was reported lost): start() again

    def describe(self) -> str: ...
    def start(self) -> None: ...
    def submit(self, chunk: Chunk) -> None: ...
    def busy(self) -> int: ...
    def wait(self) -> list[Finished]: ...   # blocks until at least one chunk has ended
    def abort(self) -> None: ...            # stop now: Ctrl-C, an error
    def close(self) -> None: ...


class InlineBackend:
    """Runs each chunk at once in this process (``workers=0``: debugging, tests)."""

    capacity: float = 1
    broken = False

    def __init__(self, task: Task | None = None):
        self.task = task or run_chunk
        self._done: list[Finished] = []

    def describe(self) -> str:
        return "this process (inline)"

    def start(self) -> None:
        pass

    def submit(self, chunk: Chunk) -> None:
        try:
            self._done.append(Finished(chunk, result=self.task(chunk.payload())))
        except Exception as exc:  # noqa: BLE001 - handled by the loop's rules
            self._done.append(Finished(chunk, error=exc))

    def busy(self) -> int:
        return len(self._done)

    def wait(self) -> list[Finished]:
        done, self._done = self._done, []
        return done

    def abort(self) -> None:
        pass

    def close(self) -> None:
        pass


def _init_local_worker(lifeline) -> None:
    """Pool worker set-up: one dynamics thread, Ctrl-C left to the campaign process, and
    exit as soon as the campaign process closes the lifeline or dies (a SIGKILLed parent
    must not leave workers computing for nobody)."""
    os.environ["DSMC_PIN_THREADS"] = "1"
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        with contextlib.suppress(EOFError, OSError):
            lifeline.recv_bytes()    # EOF when the parent's end closes: it said stop, or it died
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="dsmc-pin-lifeline").start()


class ProcessPoolBackend:
    """A :class:`concurrent.futures.ProcessPoolExecutor` of ``workers`` spawned processes.

    A worker that dies breaks the whole pool (every future in flight fails with
    ``BrokenProcessPool`` and the executor terminates the other workers): those chunks
    are reported ``lost`` and the loop starts a fresh pool.  Each pool has a
    *lifeline*, a pipe whose reading end every worker watches: closing the campaign
    process's end (Ctrl-C, an error) or that process dying makes every worker exit at
    once, which ``ProcessPoolExecutor.shutdown`` (it waits for running tasks) cannot.
    """

    def __init__(self, workers: int | None = None, task: Task | None = None):
        if workers is None:
            workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        self.workers = max(1, int(workers))
        self.capacity: float = self.workers + 1      # one queued chunk, so a worker never waits for the next
        self.task = task or run_chunk
        self.broken = False
        self._pool: ProcessPoolExecutor | None = None
        self._lifeline: tuple[Any, Any] | None = None   # (reading end, writing end); workers get the first
        self._in_flight: dict = {}
        self._early: list[Finished] = []

    def describe(self) -> str:
        return f"{self.workers} local worker process{'es' if self.workers != 1 else ''}"

    def start(self) -> None:
        import multiprocessing as mp

        self._stop(now=True)     # after a break its workers are gone already
        ctx = mp.get_context("spawn")                  # clean interpreters
        reader, writer = ctx.Pipe(duplex=False)
        self._lifeline = (reader, writer)
        # Workers are spawned on demand by submit(); each gets a copy of the reading end.
        self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx,
                                         initializer=functools.partial(_init_local_worker, reader))
        self.broken = False

    def submit(self, chunk: Chunk) -> None:
        assert self._pool is not None, "start() first"
        try:
            fut = self._pool.submit(self.task, chunk.payload())
        except BrokenProcessPool:   # it broke before any of its futures said so
            self.broken = True
            self._early.append(Finished(chunk, lost=True, started=False))
            return
        self._in_flight[fut] = chunk

    def busy(self) -> int:
        return len(self._in_flight) + len(self._early)

    def wait(self) -> list[Finished]:
        out, self._early = self._early, []
        if not self._in_flight:
            return out
        done, _ = wait(self._in_flight, return_when=FIRST_COMPLETED)
        if any(isinstance(f.exception(), BrokenProcessPool) for f in done):
            self.broken = True
            for fut, chunk in self._in_flight.items():    # all of them: the pool is gone
                ok = fut.done() and not fut.cancelled() and fut.exception() is None
                out.append(Finished(chunk, result=fut.result()) if ok else Finished(chunk, lost=True))
            self._in_flight.clear()
            return out
        for fut in done:
            chunk = self._in_flight.pop(fut)
            exc = fut.exception()
            out.append(Finished(chunk, error=exc) if exc is not None else Finished(chunk, result=fut.result()))
        return out

    def _stop(self, now: bool) -> None:
        if now and self._lifeline is not None:
            self._lifeline[1].close()     # every worker exits at once
        if self._pool is not None:
            self._pool.shutdown(wait=not now, cancel_futures=True)
            self._pool = None
        if self._lifeline is not None:
            for end in self._lifeline:
                end.close()
            self._lifeline = None
        self._in_flight.clear()
        self._early.clear()

    def abort(self) -> None:
        self._stop(now=True)

    def close(self) -> None:
        self._stop(now=False)


def _probe() -> dict:
    from .. import __version__

    return {"version": __version__, "threads": _threads(), "pid": os.getpid()}


class DaskBackend:
    """Chunks as tasks on a Dask cluster: a ``distributed.Client`` or a scheduler address.

    Workers must be able to import ``dsmc_pin`` (pip-installed, or on ``PYTHONPATH``)
    and should run with ``DSMC_PIN_THREADS=1`` and one thread per core (``--nthreads 1``).
    The scheduler reschedules the tasks of a lost worker itself; a task that raised is
    retried ``retries`` times, and one that keeps killing workers ends as
    ``KilledWorker``: both reach the loop as an error.
    """

    capacity = math.inf       # the scheduler balances the tasks
    broken = False

    def __init__(self, client: Any, retries: int = 3, connect_timeout: float = 30.0,
                 worker_timeout: float = 120.0, task: Task | None = None):
        Client = require_dask()

        self.owns_client = not isinstance(client, Client)
        if self.owns_client:
            try:
                client = Client(client, timeout=connect_timeout)
            except (OSError, TimeoutError) as exc:
                raise DsmcError(f"cannot reach the Dask scheduler at {client!r}: {exc}") from None
            except (TypeError, ValueError) as exc:   # e.g. tls:// without the TLS configuration
                raise DsmcError(f"cannot connect to the Dask scheduler at {client!r}: {exc}; a tls:// scheduler "
                                "needs the client's certificate in the Dask configuration "
                                "(DASK_DISTRIBUTED__COMM__TLS__CA_FILE, ..., see docs/campaigns.md)") from None
        self.client = client
        self.retries = retries
        self.worker_timeout = worker_timeout
        self.task = task or run_chunk
        self.token = uuid.uuid4().hex[:8]
        self._in_flight: dict = {}
        self._ac: Any = None        # distributed.as_completed, made by start()

    def describe(self) -> str:
        info = self.client.scheduler_info()
        workers = info.get("workers", {})
        threads = sum(w.get("nthreads", 0) for w in workers.values())
        return f"Dask cluster {info.get('address', '?')} ({len(workers)} workers, {threads} threads)"

    def start(self) -> None:
        """Check that a worker is there and imports ``dsmc_pin`` (warn on other versions)."""
        from distributed import as_completed

        from .. import __version__

        try:
            self.client.wait_for_workers(1, timeout=self.worker_timeout)
        except TimeoutError:
            raise DsmcError(f"no Dask worker joined the scheduler within {self.worker_timeout:g} s") from None
        try:
            info = self.client.run(_probe)
        except Exception as exc:  # noqa: BLE001
            raise DsmcError(f"the Dask workers cannot run dsmc_pin ({type(exc).__name__}: {exc}); install "
                            "dsmc-pin on every worker (or put the repository on their PYTHONPATH)") from None
        other = {w: i["version"] for w, i in info.items() if i["version"] != __version__}
        if other:
            print(f"dsmc-pin: warning: workers run other dsmc_pin versions than {__version__}: {other}",
                  file=sys.stderr)
        self._ac = as_completed()

    def submit(self, chunk: Chunk) -> None:
        fut = self.client.submit(self.task, chunk.payload(), key=f"dsmc-pin-{self.token}-{chunk.id}-{chunk.attempts}",
                                 retries=self.retries, pure=False)
        self._in_flight[fut.key] = (fut, chunk)
        self._ac.add(fut)

    def busy(self) -> int:
        return len(self._in_flight)

    def wait(self) -> list[Finished]:
        fut = next(self._ac)
        _, chunk = self._in_flight.pop(fut.key)
        try:
            done = Finished(chunk, result=fut.result())
        except Exception as exc:  # noqa: BLE001 - KilledWorker, or raised `retries` times
            done = Finished(chunk, error=exc)
        fut.release()
        return [done]

    def abort(self) -> None:
        self.client.cancel([f for f, _ in self._in_flight.values()])
        self._in_flight.clear()

    def close(self) -> None:
        if self.owns_client:
            self.client.close()


class ChunkExecutor:
    """Runs chunks on a backend and commits each finished one; the failure rules:

    * A chunk that *raised* (on Dask: ``retries`` times, or ``KilledWorker``) is split
      into single scenarios; a single scenario that raises is recorded as ``error``.
    * A chunk that was *lost* with its worker (a local pool breaks as a whole, so every
      chunk in flight is lost and none can be blamed) becomes a suspect.  On a fresh
      pool the suspects run one at a time, which finds the culprit without blaming the
      others.  A chunk lost while alone is retried up to ``max_attempts`` times, then
      split into single scenarios; a single scenario that still kills its worker is
      recorded as ``error``.
    """

    def __init__(self, backend: Backend, *, max_attempts: int = 3):
        self.backend = backend
        self.max_attempts = max_attempts
        self.restarts = 0

    def describe(self) -> str:
        return self.backend.describe()

    def execute(self, chunks: Sequence[Chunk], commit: Commit) -> None:
        backend = self.backend
        queue, suspects = list(chunks), list[Chunk]()
        alone: Chunk | None = None
        backend.start()
        try:
            while queue or suspects or backend.busy():
                if suspects:
                    if not backend.busy():
                        alone = suspects.pop(0)
                        backend.submit(alone)
                else:
                    while queue and backend.busy() < backend.capacity:
                        backend.submit(queue.pop(0))
                for f in backend.wait():
                    was_alone = f.chunk is alone
                    if was_alone:
                        alone = None
                    if f.result is not None:
                        commit(f.chunk, f.result)
                    elif f.lost and not f.started:    # never ran: not a suspect, just not done
                        (suspects if was_alone else queue).insert(0, f.chunk)
                    elif f.lost:
                        if was_alone:
                            self._blame(f.chunk, suspects, commit)
                        else:
                            suspects.append(f.chunk)
                    else:
                        self._raised(f.chunk, f.error, queue, commit)
                if backend.broken:
                    suspects.sort(key=lambda c: c.items[0].index)
                    self.restarts += 1
                    print(f"dsmc-pin: a worker process died; restarting the pool and re-running the "
                          f"{sum(len(c) for c in suspects)} scenarios that were in flight, one chunk at a time",
                          file=sys.stderr, flush=True)
                    backend.start()
        except BaseException:
            backend.abort()
            raise
        finally:
            backend.close()

    @staticmethod
    def _raised(chunk: Chunk, exc: BaseException | None, queue: list[Chunk], commit: Commit) -> None:
        if len(chunk) > 1:
            queue[0:0] = chunk.split()
            return
        p = chunk.items[0]
        commit(chunk, {"id": chunk.id, "worker": "?", "rows": [_error_row(p.index, p.key, exc or "task failed")]})

    def _blame(self, culprit: Chunk, suspects: list[Chunk], commit: Commit) -> None:
        culprit.attempts += 1
        if culprit.attempts < self.max_attempts:
            suspects.insert(0, culprit)
        elif len(culprit) > 1:
            suspects[0:0] = culprit.split()
        else:
            p = culprit.items[0]
            commit(culprit, {"id": culprit.id, "worker": "?", "rows": [_error_row(
                p.index, p.key, f"worker process died {culprit.attempts} times while running this scenario alone")]})


def require_dask():
    """``distributed.Client``, or a :class:`~dsmc_pin.errors.DsmcError` naming the extra to
    install (Dask is not a dependency of the package: ``pip install "dsmc-pin[cluster]"``)."""
    try:
        from distributed import Client
    except ImportError as exc:
        raise DsmcError(f"running on a Dask cluster needs Dask's distributed package ({exc}); install it with "
                        "`pip install \"dsmc-pin[cluster]\"` (or run locally: leave out --scheduler)") from None
    return Client


def check_workers(workers: int | None) -> None:
    """``workers`` is None (all cores), 0 (this process) or a number of processes >= 1."""
    if workers is None:
        return
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ParameterError(f"workers must be an integer >= 0 (0 runs in this process, N >= 1 starts N local "
                             f"worker processes) or None (all cores), got {workers!r}")


def make_executor(workers: int | None = None, scheduler: str | None = None, client: Any = None, *,
                  max_attempts: int = 3, task: Task | None = None) -> ChunkExecutor:
    """The executor for ``workers`` local processes (0: this process), or a Dask
    ``scheduler`` address / ``client``.  ``task`` stands in for :func:`run_chunk` (tests)."""
    check_workers(workers)
    backend: Backend
    if client is not None or scheduler is not None:
        backend = DaskBackend(client if client is not None else scheduler, task=task)
    elif workers == 0:
        backend = InlineBackend(task)
    else:
        backend = ProcessPoolBackend(workers, task)
    return ChunkExecutor(backend, max_attempts=max_attempts)


# ---------------------------------------------------------------------------- the campaign loop
@dataclass
class CampaignRun:
    """What :func:`run_campaign` returns."""

    out_dir: Path
    total: int
    done: int
    counts: dict                      # outcome -> number of scenarios
    table: Path | None = None         # results.csv (results.parquet beside it)
    summary: Any = None               # summary.Summary (when complete)
    elapsed_s: float = 0.0
    ran: int = 0                      # scenarios simulated by this call
    executor: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return self.done == self.total

    @property
    def rate(self) -> float:
        """Scenarios per second simulated by this call (wall clock, after validation)."""
        return self.ran / self.elapsed_s if self.elapsed_s > 0 else float("nan")


def _progress_bar(total: int, start: int, enabled: bool, stream):
    """A tqdm bar on ``stream``: done / total, rate, ETA, and failures as its postfix.
    On a terminal it redraws up to 10 times a second; in a log, every 10 s."""
    from tqdm import tqdm  # type: ignore[import-untyped, unused-ignore]

    tty = bool(getattr(stream, "isatty", lambda: False)())
    return tqdm(total=total, initial=start, file=stream, disable=not enabled, unit="scenario",
                mininterval=0.1 if tty else 10.0, dynamic_ncols=tty, ascii=not tty, smoothing=0.1,
                desc="scenarios")


def run_campaign(campaign: Campaign, out_dir: str | os.PathLike, *, workers: int | None = None,
                 scheduler: str | None = None, client: Any = None, restart: bool = False,
                 progress: bool = True, summary: bool = True, source_text: str | None = None,
                 stdout=None, stderr=None) -> CampaignRun:
    """Run (or resume) ``campaign`` into ``out_dir``.

    ``workers``: local processes (default all cores; 0 runs in this process; a negative
    number is refused).  ``scheduler`` (an address) or ``client`` (a
    ``distributed.Client``): run on Dask (``pip install "dsmc-pin[cluster]"``).
    ``restart``: discard the results already in ``out_dir``.  Otherwise finished
    scenarios are kept and only the others run; a directory holding results of a
    different campaign is refused (:class:`~.store.CampaignChangedError`), and so is a
    directory another run is writing, or one that cannot be written
    (:class:`~dsmc_pin.errors.OutputError`).
    """
    from .store import ResultStore, require_pandas

    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    check_workers(workers)    # before any work, like every dependency below
    require_pandas()          # the tables
    if scheduler is not None and client is None:
        require_dask()
    t0 = time.perf_counter()
    print(f"campaign {campaign.name!r}: {campaign.describe()}", file=stdout, flush=True)
    planned = campaign.scenarios()
    print(f"validated {len(planned)} scenarios in {time.perf_counter() - t0:.2f} s", file=stdout, flush=True)
    store = ResultStore(out_dir)
    store.lock()
    for w in campaign.startup_warnings():
        print(f"dsmc-pin: warning: {w}", file=stderr, flush=True)
    try:
        return _run_locked(campaign, planned, store, workers, scheduler, client, restart, progress, summary,
                           source_text, stdout, stderr)
    finally:
        store.close()
        store.unlock()


def _run_locked(campaign, planned, store, workers, scheduler, client, restart, progress, summary, source_text,
                stdout, stderr) -> CampaignRun:
    from .store import PARQUET_HINT, have_pyarrow, read_results

    done = store.prepare(campaign, restart=restart, source_text=source_text)
    by_key = {p.key: p for p in planned}
    done = {k: r for k, r in done.items() if k in by_key}
    chunks = make_chunks(planned, campaign.chunk_size, campaign.base_dir)
    todo = [c for c in chunks if any(p.key not in done for p in c.items)]
    remaining = sum(1 for p in planned if p.key not in done)

    counts = {"ok": 0, "diverged": 0, "error": 0}
    for r in done.values():
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    where = ""
    ran = 0
    t_run = time.perf_counter()
    if todo:
        executor = make_executor(workers, scheduler, client)
        where = executor.describe()
        print(f"{len(done)} already done, {remaining} to run in {len(todo)} chunks on {where}",
              file=stdout, flush=True)
        bar = _progress_bar(len(planned), len(done), progress, stderr)
        bar.set_postfix(diverged=counts["diverged"], error=counts["error"], refresh=False)
        warned: set[str] = set()

        def commit(chunk: Chunk, result: dict) -> None:
            nonlocal ran
            new = []
            for r in result["rows"]:
                p = by_key.get(r["key"])
                if p is None or r["key"] in done:
                    continue  # re-run of a partly finished chunk, or a duplicate after a retry
                new.append({**r, "index": p.index, "key": p.key, "seed": p.seed, "params": p.params,
                            "chunk": chunk.id, "worker": result.get("worker")})
            store.append(new)          # durable (fsync) before the rows count as done
            for row in new:
                done[row["key"]] = row
                counts[row["outcome"]] = counts.get(row["outcome"], 0) + 1
            ran += len(new)
            for row in new:     # [diagnosis] asked for, but the controller gives no residual: say so once
                said = (row.get("metrics") or {}).get("diagnosis")
                if isinstance(said, str) and said.startswith("not run: ") and said not in warned:
                    warned.add(said)
                    bar.write(f"dsmc-pin: warning: [diagnosis] is enabled, but {said.removeprefix('not run: ')}: "
                              "those scenarios run without fault diagnosis and accommodation (their metrics say "
                              "diagnosis: not run)", file=stderr)
            bar.set_postfix(diverged=counts["diverged"], error=counts["error"], refresh=False)
            bar.update(len(new))

        try:
            executor.execute(todo, commit)
        except BaseException as exc:
            bar.close()
            # From the file, not from `done`: the interrupt may have landed between a
            # durable append and the bookkeeping that follows it.
            saved = {k: r for k, r in read_results(store.dir).items() if k in by_key}
            try:
                store.write_table(campaign, planned, saved)
            except DsmcError as table_exc:    # e.g. the disk is full: the log still holds every row
                print(f"dsmc-pin: {table_exc}", file=stderr, flush=True)
            what = "interrupted" if isinstance(exc, KeyboardInterrupt) else f"stopped by {type(exc).__name__}"
            print(f"\n{what}: {len(saved)} of {len(planned)} scenarios are saved in {store.dir}; run the "
                  "same command again to resume", file=stderr, flush=True)
            raise
        bar.close()
    else:
        print(f"all {len(planned)} scenarios already done in {store.dir}", file=stdout, flush=True)
    store.close()
    elapsed = time.perf_counter() - t_run
    table = store.write_table(campaign, planned, done)
    run = CampaignRun(store.dir, len(planned), len(done), counts, table, None, elapsed, ran, where)
    if ran:
        print(f"ran {ran} scenarios in {elapsed:.1f} s ({run.rate:.2f} scenarios/s) on {run.executor}",
              file=stdout, flush=True)
    if have_pyarrow():
        print(f"wrote {table} and {table.with_suffix('.parquet').name}", file=stdout, flush=True)
    else:
        print(f"wrote {table} (results.parquet needs pyarrow: {PARQUET_HINT})", file=stdout, flush=True)
    if summary and run.complete:
        from .summary import summarize

        run.summary = summarize(campaign, planned, done, store.dir, stream=stdout)
    return run
