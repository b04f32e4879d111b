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
  (fsync) before it counts as done.  A local worker that dies breaks the process pool:
  the pool is restarted and the chunks that were in flight re-run one at a time, so the
  one that kills its worker is found (see :class:`LocalExecutor`).  On Dask, the
  scheduler reschedules the tasks of a lost worker itself; ``retries`` re-runs tasks
  that raised.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import sys
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from ..errors import DsmcError
from .spec import Campaign, PlannedScenario

__all__ = ["Chunk", "make_chunks", "run_chunk", "run_campaign", "CampaignRun",
           "InlineExecutor", "LocalExecutor", "DaskExecutor"]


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

    def split(self) -> list["Chunk"]:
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
    env = os.environ.get("DSMC_PIN_THREADS")
    return max(1, int(env)) if env else 1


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
    return [_outcome_row(i, k, o) for (i, k, *_), o in zip(built, outs)]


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


def _probe() -> dict:
    from .. import __version__

    return {"version": __version__, "threads": _threads(), "pid": os.getpid()}


# ---------------------------------------------------------------------------- executors
Commit = Callable[[Chunk, dict], None]


class InlineExecutor:
    """Runs chunks one after another in this process (``workers=0``: debugging, tests)."""

    def describe(self) -> str:
        return "this process (inline)"

    def execute(self, chunks: list[Chunk], commit: Commit) -> None:
        for c in chunks:
            commit(c, run_chunk(c.payload()))


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent_pid:   # the campaign process died (SIGKILL): do not linger
            os._exit(1)


def _init_local_worker(parent_pid: int) -> None:
    os.environ["DSMC_PIN_THREADS"] = "1"
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _kill_pool(pool: ProcessPoolExecutor) -> None:
    # ProcessPoolExecutor.shutdown() waits for running tasks; on Ctrl-C or after a
    # crash we want the workers gone now.  Python >= 3.14 has kill_workers().
    kill = getattr(pool, "kill_workers", None)
    if kill is not None:
        try:
            kill()
        except Exception:  # noqa: BLE001
            pass
    else:
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            try:
                proc.kill()
            except Exception:  # noqa: BLE001
                pass
    pool.shutdown(wait=False, cancel_futures=True)


class LocalExecutor:
    """A pool of ``workers`` local processes (default: all cores).

    A worker that dies breaks the whole pool (Python cannot tell which task killed
    it), so the chunks that were in flight are *suspects*: on a fresh pool they are
    re-run one at a time, which finds the culprit without blaming the others.  A chunk
    that breaks the pool ``max_attempts`` times on its own is split into single
    scenarios, and a single scenario that does is recorded as ``error``.
    """

    def __init__(self, workers: int | None = None, *, max_attempts: int = 3, task: Callable | None = None):
        if workers is None:
            workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        self.workers = max(1, int(workers))
        self.max_attempts = max_attempts
        self.task = task or run_chunk      # a stand-in for run_chunk (tests)
        self.restarts = 0

    def describe(self) -> str:
        return f"{self.workers} local worker process{'es' if self.workers != 1 else ''}"

    def _pool(self, n: int) -> ProcessPoolExecutor:
        import multiprocessing as mp

        return ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"),  # clean interpreters
                                   initializer=_init_local_worker, initargs=(os.getpid(),))

    def _result(self, c: Chunk, fut) -> dict:
        try:
            return fut.result()
        except BrokenProcessPool:
            raise
        except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result: recorded, not fatal
            return {"id": c.id, "worker": "?", "rows": [_error_row(p.index, p.key, exc) for p in c.items]}

    def _parallel(self, pool, queue: list[Chunk], commit: Commit) -> list[Chunk] | None:
        """Run ``queue`` on all workers; on a pool failure return the unfinished chunks."""
        in_flight: dict = {}
        while queue or in_flight:
            while queue and len(in_flight) < self.workers + 1:
                try:
                    fut = pool.submit(self.task, queue[0].payload())
                except BrokenProcessPool:   # it broke before any of its futures said so
                    return self._harvest(in_flight, commit)
                in_flight[fut] = queue.pop(0)
            done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for fut in done:
                if isinstance(fut.exception(), BrokenProcessPool):
                    return self._harvest(in_flight, commit)
                c = in_flight.pop(fut)
                commit(c, self._result(c, fut))
        return None

    def _harvest(self, in_flight: dict, commit: Commit) -> list[Chunk]:
        unfinished = []
        for fut, c in in_flight.items():
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                commit(c, fut.result())
            else:
                unfinished.append(c)
        return sorted(unfinished, key=lambda c: c.items[0].index)

    def _isolate(self, pool, suspects: list[Chunk], commit: Commit) -> Chunk | None:
        """Run suspects one at a time; return the one that broke the pool, if any."""
        while suspects:
            c = suspects[0]
            try:
                fut = pool.submit(self.task, c.payload())
                wait([fut])
                result = self._result(c, fut)
            except BrokenProcessPool:
                return suspects.pop(0)
            suspects.pop(0)
            commit(c, result)
        return None

    def execute(self, chunks: list[Chunk], commit: Commit) -> None:
        queue, suspects = list(chunks), []
        while queue or suspects:
            pool = self._pool(1 if suspects else min(self.workers, len(queue)))
            try:
                if suspects:
                    culprit = self._isolate(pool, suspects, commit)
                    broke = culprit is not None
                    if broke:
                        self._blame(culprit, suspects, commit)
                else:
                    unfinished = self._parallel(pool, queue, commit)
                    broke = unfinished is not None
                    suspects = unfinished or []
            except BaseException:
                _kill_pool(pool)
                raise
            if not broke:
                pool.shutdown(wait=True)
                continue
            _kill_pool(pool)
            self.restarts += 1
            print(f"dsmc-pin: a worker process died; restarting the pool and re-running the "
                  f"{sum(len(c) for c in suspects)} scenarios that were in flight, one chunk at a time",
                  file=sys.stderr, flush=True)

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


class DaskExecutor:
    """Chunks as tasks on a Dask cluster: a ``distributed.Client`` or a scheduler address.

    Workers must be able to import ``dsmc_pin`` (pip-installed, or on ``PYTHONPATH``)
    and should run with ``DSMC_PIN_THREADS=1`` and one thread per core (``--nthreads 1``).
    """

    def __init__(self, client: Any, retries: int = 3, connect_timeout: float = 30.0,
                 worker_timeout: float = 120.0):
        from distributed import Client

        self.owns_client = not isinstance(client, Client)
        if self.owns_client:
            try:
                client = Client(client, timeout=connect_timeout)
            except (OSError, TimeoutError) as exc:
                raise DsmcError(f"cannot reach the Dask scheduler at {client!r}: {exc}") from None
        self.client = client
        self.retries = retries
        self.worker_timeout = worker_timeout
        self.token = uuid.uuid4().hex[:8]

    def describe(self) -> str:
        info = self.client.scheduler_info()
        workers = info.get("workers", {})
        threads = sum(w.get("nthreads", 0) for w in workers.values())
        return f"Dask cluster {info.get('address', '?')} ({len(workers)} workers, {threads} threads)"

    def check_workers(self) -> None:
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

    def execute(self, chunks: list[Chunk], commit: Commit) -> None:
        from distributed import as_completed

        self.check_workers()
        futures: dict = {}

        def submit(c: Chunk):
            fut = self.client.submit(run_chunk, c.payload(), key=f"dsmc-pin-{self.token}-{c.id}-{c.attempts}",
                                     retries=self.retries, pure=False)
            futures[fut.key] = (fut, c)
            return fut

        ac = as_completed([submit(c) for c in chunks])
        try:
            for fut in ac:
                _, c = futures.pop(fut.key)
                try:
                    result = fut.result()
                except Exception as exc:  # noqa: BLE001 - KilledWorker, or raised `retries` times
                    if len(c) > 1:
                        for single in c.split():
                            ac.add(submit(single))
                        fut.release()
                        continue
                    p = c.items[0]
                    result = {"id": c.id, "worker": "?", "rows": [_error_row(p.index, p.key, exc)]}
                commit(c, result)
                fut.release()
        except BaseException:
            self.client.cancel([f for f, _ in futures.values()])
            raise
        finally:
            if self.owns_client:
                self.client.close()


# ---------------------------------------------------------------------------- the campaign loop
@dataclass
class CampaignRun:
    """What :func:`run_campaign` returns."""

    out_dir: Path
    total: int
    done: int
    counts: dict                      # outcome -> number of scenarios
    table: Path | None = None         # results.csv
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


def _executor(client, scheduler, workers):
    if client is not None or scheduler is not None:
        return DaskExecutor(client if client is not None else scheduler)
    if workers == 0:
        return InlineExecutor()
    return LocalExecutor(workers)


def run_campaign(campaign: Campaign, out_dir: str | os.PathLike, *, workers: int | None = None,
                 scheduler: str | None = None, client: Any = None, restart: bool = False,
                 progress: bool = True, summary: bool = True, source_text: str | None = None,
                 stdout=None, stderr=None) -> CampaignRun:
    """Run (or resume) ``campaign`` into ``out_dir``.

    ``workers``: local processes (default all cores; 0 runs in this process).
    ``scheduler`` (an address) or ``client`` (a ``distributed.Client``): run on Dask.
    ``restart``: discard the results already in ``out_dir``.  Otherwise finished
    scenarios are kept and only the others run; a directory holding results of a
    different campaign is refused (:class:`~.store.CampaignChangedError`).
    """
    from .progress import Progress
    from .store import ResultStore, read_results

    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    t0 = time.perf_counter()
    print(f"campaign {campaign.name!r}: {campaign.describe()}", file=stdout, flush=True)
    planned = campaign.scenarios()
    print(f"validated {len(planned)} scenarios in {time.perf_counter() - t0:.2f} s", file=stdout, flush=True)

    store = ResultStore(out_dir)
    done = store.prepare(campaign, restart=restart, source_text=source_text)
    by_key = {p.key: p for p in planned}
    done = {k: r for k, r in done.items() if k in by_key}
    chunks = make_chunks(planned, campaign.chunk_size, campaign.base_dir)
    todo = [c for c in chunks if any(p.key not in done for p in c.items)]
    remaining = sum(1 for p in planned if p.key not in done)

    counts = {"ok": 0, "diverged": 0, "error": 0}
    for r in done.values():
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    executor = None
    where = ""
    ran = 0
    t_run = time.perf_counter()
    if todo:
        executor = _executor(client, scheduler, workers)
        where = executor.describe()
        print(f"{len(done)} already done, {remaining} to run in {len(todo)} chunks on {where}",
              file=stdout, flush=True)
        bar = Progress(len(planned), len(done), counts, enabled=progress, stream=stderr)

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
            bar.update(len(new))

        try:
            executor.execute(todo, commit)
        except BaseException as exc:
            bar.close()
            # From the file, not from `done`: the interrupt may have landed between a
            # durable append and the bookkeeping that follows it.
            saved = {k: r for k, r in read_results(store.dir).items() if k in by_key}
            store.write_table(campaign, planned, saved)
            what = "interrupted" if isinstance(exc, KeyboardInterrupt) else f"stopped by {type(exc).__name__}"
            print(f"\n{what}: {len(saved)} of {len(planned)} scenarios are saved in {store.dir}; run the "
                  "same command again to resume", file=stderr, flush=True)
            raise
        finally:
            store.close()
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
    print(f"wrote {table}", file=stdout, flush=True)
    if summary and run.complete:
        from .summary import summarize

        run.summary = summarize(campaign, planned, done, store.dir, stream=stdout)
    return run
