#!/usr/bin/env python
"""Speed of the dsmc-pin engine, measured on the machine it runs on (issues 6 and 14).

    python scripts/benchmark.py            # full run, about ten minutes
    python scripts/benchmark.py --quick    # smoke run, about a minute

Every target is a ratio of two times measured in this process (or, for batches, in one
child process), so that a slower or busier machine moves both sides:

(a) the paper experiment (40 s, dt = 1 ms, 40 000 steps, ``dsmc``) through the engine,
    RK4 and semi-implicit Euler, and the first-call compilation of the kernels (a fresh
    numba cache in a child process, then the same run with that cache warm);
(b) in the same process, interleaved, best of a few: the bare Pinocchio loop (4 ``pin.aba``
    per RK4 step, nothing else), the same experiment written on MuJoCo (``mj_step`` RK4
    with a numpy computed-torque PID, scripts/mujoco_loop.py; needs the ``bench`` extra)
    and the engine (``dsmc``, and ``ctc-pid``, the MuJoCo loop's law: they agree);
    targets: engine dsmc <= 1.5x the bare loop and <= 0.8x the MuJoCo loop;
(c) batched throughput (scenario-steps per second) for B = 1, 16, 256, 1024 on 1 and 2
    threads, each in a fresh process (its own peak memory), with Pinocchio's parallel
    floor measured in the same process: 4 ``abaInParallel`` + 2 ``rneaInParallel`` per
    RK4 step (1 + 2 for Euler), the issue's floor; and the floor of the calls the
    engine's dsmc makes (4 + 3: its momentum pair is one call on 2B rows, its law one);
    target: >= 0.9x the issue's floor at B = 1024 on 2 threads, both integrators;
(d) a 1000-scenario, 40 s campaign through ``simulate_batch`` chunks with
    ``record=False`` on worker processes; target: within 1.2x the time the floor of (c)
    implies (40 M scenario-steps at the B = 1024, 2-thread floor rate);
(e) where the time goes: a cProfile of batch steps and the single path's parts.

Wall time is what the targets are about; CPU time is printed beside it because on a
shared virtual machine the hypervisor can take ("steal") a share of the cores.  No test
ever fails on time: this script reports "met" or "MISSED" with the measured figure.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import cProfile
import dataclasses
import io
import json
import math
import multiprocessing as mp
import os
import platform
import pstats
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from dsmc_pin import Arm  # noqa: E402
from dsmc_pin.faults import LossOfEffectiveness  # noqa: E402
from dsmc_pin.scenarios import builtin_scenario  # noqa: E402
from dsmc_pin.simulation import SimOptions, simulate_batch  # noqa: E402

TARGET_VS_BARE = 1.5             # paper run / bare Pinocchio loop (issue 14)
TARGET_VS_MUJOCO = 0.8           # paper run / MuJoCo + numpy computed-torque PID loop
TARGET_VS_FLOOR = 0.9            # batched throughput / Pinocchio's parallel floor, B = 1024, 2 threads
TARGET_CAMPAIGN_VS_FLOOR = 1.2   # 1000 x 40 s campaign / the time the floor implies


# ------------------------------------------------------------------ measuring
class Steal:
    """Share of the machine's CPU time taken by the hypervisor (Linux /proc/stat)."""

    @staticmethod
    def _read():
        try:
            with open("/proc/stat") as fh:
                f = [int(x) for x in fh.readline().split()[1:]]
            return sum(f[:8]), f[7]
        except (OSError, ValueError, IndexError):
            return None

    def __enter__(self):
        self.start = self._read()
        return self

    def __exit__(self, *exc):
        end = self._read()
        self.share = None
        if self.start and end and end[0] > self.start[0]:
            self.share = (end[1] - self.start[1]) / (end[0] - self.start[0])

    def text(self) -> str:
        return "n/a" if self.share is None else f"{100 * self.share:.0f} %"


def timed(fn, *args, **kw):
    """(result, wall s, CPU s of this process, steal share during the call)."""
    with Steal() as st:
        w, c = time.perf_counter(), time.process_time()
        out = fn(*args, **kw)
        wall, cpu = time.perf_counter() - w, time.process_time() - c
    return out, wall, cpu, st


def rss_mib() -> float:
    """Peak resident set of this process so far (ru_maxrss), MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _native_status() -> str:
    from dsmc_pin import native

    return native.STATUS


def machine() -> str:
    model = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    avail = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    return "\n".join([
        f"CPU       : {model}",
        f"cores     : {os.cpu_count()} logical, {avail} available to this process",
        f"python    : {platform.python_version()} ({platform.python_implementation()})",
        f"pinocchio : {pin.__version__}    numpy: {np.__version__}    platform: {platform.platform()}",
        f"load avg  : {' '.join(f'{x:.2f}' for x in load)} (1, 5, 15 min) at start",
        f"native    : {_native_status()} (dsmc_pin.native: single runs call Pinocchio from compiled kernels)",
        f"threads   : DSMC_PIN_THREADS={os.environ.get('DSMC_PIN_THREADS', '(unset)')}, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '(unset)')}",
    ])


def header(title: str) -> None:
    print(f"\n{title}\n{'-' * len(title)}", flush=True)


def verdict(ok: bool) -> str:
    return "MET" if ok else "MISSED"


# ------------------------------------------------------------------ scenarios
def paper_case(duration: float, integrator: str = "rk4"):
    """The paper experiment (builtin 'paper-fault'); for runs shorter than 40 s the
    faults move to 0.5·duration (joint 2) and 0.75·duration (joint 1)."""
    changes = {"duration": duration, "integrator": integrator}
    if duration < 30.0:
        changes["faults"] = [{"type": "loss", "joint": 1, "onset": 0.5 * duration, "factor": 0.5},
                             {"type": "loss", "joint": 0, "onset": 0.75 * duration, "factor": 0.6}]
    plant, case, opts = builtin_scenario("paper-fault", **changes).build()
    return plant, case, opts


def varied_cases(B: int, duration: float, record: bool = False, offset: int = 0, total: int | None = None):
    """B copies of the paper scenario whose joint-2 fault factor runs over [0.2, 1]
    (onset at 0.5·duration) and, every other scenario, a joint-1 loss at 0.75·duration."""
    plant, case, _ = paper_case(duration)
    total = total or B
    cases = []
    for i in range(offset, offset + B):
        k2 = 0.2 + 0.8 * i / max(total - 1, 1)
        faults = [LossOfEffectiveness(1, 0.5 * duration, factor=k2)]
        if i % 2:
            faults.append(LossOfEffectiveness(0, 0.75 * duration, factor=0.6))
        cases.append(dataclasses.replace(case, faults=faults, record=record, meta={"i": i}))
    return plant, cases


# ------------------------------------------------------------------ (b) baselines in the same process
def bare_pinocchio_loop(arm: Arm, duration: float, dt: float = 1e-3) -> np.ndarray:
    """The floor of any Python loop on Pinocchio: RK4 with 4 × ``pin.aba`` per step on 1-D
    arrays, a constant torque, no controller, no recording beyond q."""
    model, data = arm.model, arm.data
    N = int(round(duration / dt))
    q, v, tau = np.array([0.5, 0.0]), np.zeros(2), np.array([30.0, 5.0])
    log = np.empty((N, 2))
    h = 0.5 * dt
    for k in range(N):
        a1 = pin.aba(model, data, q, v, tau)
        q2, v2 = q + h * v, v + h * a1
        a2 = pin.aba(model, data, q2, v2, tau)
        q3, v3 = q + h * v2, v + h * a2
        a3 = pin.aba(model, data, q3, v3, tau)
        q4, v4 = q + dt * v3, v + dt * a3
        a4 = pin.aba(model, data, q4, v4, tau)
        q = q + (dt / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4)
        v = v + (dt / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        log[k] = q
    return log


def plain_ctc_pd_loop(arm: Arm, duration: float, dt: float = 1e-3):
    """The paper run with computed-torque PD written plainly (the loop a researcher would
    write: numpy on 1-D arrays, ``pin.rnea`` for the control, RK4 with ``pin.aba``, the
    paper's faults and disturbance, q and u logged).  The same mathematics as the
    engine's ``ctc-pd`` on the same scenario, so the two can be compared number for number."""
    from dsmc_pin.controllers.baselines import CTCParams

    p = CTCParams()
    kp, kd = float(np.atleast_1d(p.kp)[0]), float(np.atleast_1d(p.kd)[0])
    model, data = arm.model, arm.data
    N = int(round(duration / dt))
    on2, on1 = (25.0, 30.0) if duration >= 30.0 else (0.5 * duration, 0.75 * duration)
    A, W, PH = np.array([1.0, 1.0]), np.array([np.pi, np.pi]), np.array([np.pi / 2, 0.0])
    DA = np.array([0.5, 0.5])
    q, v = np.array([0.5, 0.0]), np.zeros(2)
    log_q, log_u = np.empty((N, 2)), np.empty((N, 2))
    h = 0.5 * dt
    for k in range(N):
        t = k * dt
        arg = W * t + PH
        qd, vd, ad = A * np.sin(arg), A * W * np.cos(arg), -A * W * W * np.sin(arg)
        u = pin.rnea(model, data, q, v, ad - kd * (v - vd) - kp * (q - qd))
        log_q[k], log_u[k] = q, u
        K = np.array([0.6 if t >= on1 else 1.0, 0.5 if t >= on2 else 1.0])
        uf = K * u
        d1, dm, d4 = DA * np.sin(W * t + PH), DA * np.sin(W * (t + h) + PH), DA * np.sin(W * (t + dt) + PH)
        a1 = pin.aba(model, data, q, v, uf + d1)
        q2, v2 = q + h * v, v + h * a1
        a2 = pin.aba(model, data, q2, v2, uf + dm)
        q3, v3 = q + h * v2, v + h * a2
        a3 = pin.aba(model, data, q3, v3, uf + dm)
        q4, v4 = q + dt * v3, v + dt * a3
        a4 = pin.aba(model, data, q4, v4, uf + d4)
        q = q + (dt / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4)
        v = v + (dt / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return log_q, log_u


# ------------------------------------------------------------------ children
def parallel_floor(plant: Arm, B: int, threads: int, steps: int, n_aba: int, n_rnea: int) -> float:
    """Seconds per step of ``n_aba`` abaInParallel + ``n_rnea`` rneaInParallel on B states
    (best of three runs of ``steps`` steps): Pinocchio's own floor for a batch."""
    pool = pin.ModelPool(plant.model, threads)
    rng = np.random.default_rng(0)
    Q, V, U = (np.asfortranarray(rng.normal(size=(plant.n, B))) for _ in range(3))
    out = np.empty((plant.n, B), order="F")
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(steps):
            for _ in range(n_aba):
                pin.abaInParallel(threads, pool, Q, V, U, out)
            for _ in range(n_rnea):
                pin.rneaInParallel(threads, pool, Q, V, U, out)
        best = min(best, time.perf_counter() - t0)
    return best / steps


def child_batch(B: int, threads: int, duration: float, integrator: str = "rk4") -> dict:
    """(c) in a fresh process: one batch, its time and memory (ru_maxrss of the process,
    and the peak of what the run itself allocates, by tracemalloc on a second run), and
    Pinocchio's parallel floors measured in the same process."""
    plant, cases = varied_cases(B, duration)
    opts = SimOptions(duration=duration, dt=1e-3, integrator=integrator)
    warm = [dataclasses.replace(c, faults=[]) for c in cases[:16]]     # the thread pool, caches
    simulate_batch(plant, warm, SimOptions(duration=0.01, dt=1e-3, integrator=integrator), threads=threads)
    before = rss_mib()
    outs, wall, cpu, st = timed(simulate_batch, plant, cases, opts, threads=threads)
    assert not any(o.diverged for o in outs) and all(o.result is None for o in outs)
    peak = rss_mib()
    n_aba = 4 if integrator == "rk4" else 1
    floor = issue = own = None
    if B >= 8:           # smaller batches run the single-state calls, not the OpenMP ones
        steps = max(20, min(2000, int(2e6 // (B * 6))))
        floor = parallel_floor(plant, B, threads, steps, n_aba, 2)
        own = parallel_floor(plant, B, threads, steps, n_aba, 3)
        issue = floor
    # The same run again under tracemalloc (slower, not timed): the peak of the memory
    # it allocates (numpy arrays included), independent of what the imports left behind.
    tracemalloc.start()
    simulate_batch(plant, cases, opts, threads=threads)
    traced = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return {"B": B, "threads": threads, "integrator": integrator, "wall": wall, "cpu": cpu, "steal": st.share,
            "steps": opts.periods, "rss_before": before, "rss_peak": peak, "traced_peak": traced,
            "floor_step": issue, "own_floor_step": own}


def campaign_chunk(args) -> dict:
    """(d) one chunk of the campaign, in a worker process."""
    lo, hi, total, duration, threads = args
    plant, cases = varied_cases(hi - lo, duration, offset=lo, total=total)
    opts = SimOptions(duration=duration, dt=1e-3)
    w, c = time.perf_counter(), time.process_time()
    outs = simulate_batch(plant, cases, opts, threads=threads)
    return {"n": len(outs), "wall": time.perf_counter() - w, "cpu": time.process_time() - c,
            "diverged": sum(o.diverged for o in outs), "rss_peak": rss_mib(),
            "rms_max": max(max(o.metrics["rms_error"]) for o in outs)}


# ------------------------------------------------------------------ sections
def section_paper(duration: float) -> dict:
    header(f"(a) the paper experiment through the engine: {duration:g} s, dt = 1 ms, "
           f"{int(round(duration * 1000))} steps, controller 'dsmc'")
    res = {}
    for integ in ("rk4", "euler"):
        plant, case, opts = paper_case(duration, integ)
        simulate_batch(plant, [dataclasses.replace(case, faults=[])], SimOptions(duration=0.05, integrator=integ))
        best = None
        for _ in range(2 if duration >= 20 else 3):
            out, wall, cpu, st = timed(simulate_batch, plant, [dataclasses.replace(case)], opts)
            if best is None or wall < best[0]:
                best = (wall, cpu, st, out[0])
        wall, cpu, st, o = best
        steps = opts.periods
        res[integ] = {"wall": wall, "cpu": cpu, "result": o.result}
        print(f"  {integ:5s}: wall {wall:7.3f} s  ({wall / steps * 1e6:6.1f} us/step, "
              f"{duration / wall:6.1f}x real time)"
              f"   CPU {cpu:7.3f} s ({cpu / steps * 1e6:6.1f} us/step, {duration / cpu:6.1f}x)   "
              f"steal {st.text()}"
              f"   rms error {max(o.metrics['rms_error']):.2e} rad")
    return res


def _mujoco_loop():
    """scripts/mujoco_loop.py's loop, or None when mujoco is not installed."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return None
    sys.path.insert(0, str(ROOT / "scripts"))
    from mujoco_loop import mujoco_ctc_pid_loop
    return mujoco_ctc_pid_loop


def section_compare(duration: float, reps: int) -> dict:
    header(f"(b) in one process, interleaved, best of {reps}: the bare Pinocchio loop, the MuJoCo loop and the "
           f"engine ({duration:g} s, RK4, 1 ms)")
    from dsmc_pin.controllers import make_controller
    from dsmc_pin.urdf import paper_urdf_path

    arm = Arm.paper()
    mj = _mujoco_loop()
    plant, case, opts = paper_case(duration)
    pid_case = dataclasses.replace(case, controller=make_controller("ctc-pid", plant))
    runs = {"bare Pinocchio loop (4 aba per step, no controller)": lambda: bare_pinocchio_loop(arm, duration),
            "engine, dsmc (the paper run)": lambda: simulate_batch(plant, [dataclasses.replace(case)], opts),
            "engine, ctc-pid (the MuJoCo loop's law)":
                lambda: simulate_batch(plant, [dataclasses.replace(pid_case)], opts)}
    if mj is not None:
        runs["MuJoCo mj_step RK4 + numpy computed-torque PID"] = lambda: mj(paper_urdf_path(), duration)
    simulate_batch(plant, [dataclasses.replace(case, faults=[])], SimOptions(duration=0.05))
    simulate_batch(plant, [dataclasses.replace(pid_case, faults=[])], SimOptions(duration=0.05))
    if mj is not None:
        mj(paper_urdf_path(), 0.05)
    best = {k: (math.inf, math.inf) for k in runs}
    outs = {}
    for _ in range(reps):
        for k, f in runs.items():
            out, wall, cpu, _ = timed(f)
            outs[k] = out
            best[k] = (min(best[k][0], wall), min(best[k][1], cpu))
    bare_key = next(iter(runs))
    bw, bc = best[bare_key]
    for k, (w, c) in best.items():
        print(f"  {k:52s} wall {w:6.3f} s ({w / bw:5.2f}x bare)   CPU {c:6.3f} s ({c / bc:5.2f}x bare)")
    res = {"bare": best[bare_key], "dsmc": best["engine, dsmc (the paper run)"]}
    dw, dc = res["dsmc"]
    print(f"  target: paper run <= {TARGET_VS_BARE}x the bare Pinocchio loop: {verdict(dw / bw <= TARGET_VS_BARE)}"
          f" (wall {dw / bw:.2f}x, CPU {dc / bc:.2f}x)")
    if mj is None:
        print("  MuJoCo loop: skipped (pip install '.[bench]')")
        return res
    mkey = "MuJoCo mj_step RK4 + numpy computed-torque PID"
    mw, mc = best[mkey]
    res["mujoco"] = best[mkey]
    lq, _ = outs[mkey]
    rq = outs["engine, ctc-pid (the MuJoCo loop's law)"][0].result.q
    print(f"  MuJoCo loop and engine ctc-pid agree to {float(np.abs(lq - rq).max()):.1e} rad (the engine samples "
          "u_d at the RK4 stage times, MuJoCo holds it over the step)")
    print(f"  target: paper run <= {TARGET_VS_MUJOCO}x the MuJoCo loop: {verdict(dw / mw <= TARGET_VS_MUJOCO)}"
          f" (wall {dw / mw:.2f}x, CPU {dc / mc:.2f}x; the MuJoCo loop itself is {mw / bw:.2f}x the bare loop)")
    return res


def section_compile() -> dict:
    header("(a') first-call compilation of the kernels: a child process with an empty numba cache, then "
           "the same with that cache")
    import tempfile

    code = ("import time; t0 = time.perf_counter(); import dataclasses; "
            "from dsmc_pin.scenarios import builtin_scenario; from dsmc_pin.simulation import simulate_batch, "
            "SimOptions; p, c, o = builtin_scenario('paper-realistic').build(); "
            "t1 = time.perf_counter(); simulate_batch(p, [dataclasses.replace(c, faults=[])], "
            "SimOptions(duration=0.01)); t2 = time.perf_counter(); print(t1 - t0, t2 - t1)")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(ROOT)}
        for label in ("cold cache", "warm cache"):
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
            if proc.returncode:
                print(f"  {label}: FAILED\n{proc.stderr[-1500:]}")
                return out
            imp, first = (float(x) for x in proc.stdout.split())
            out[label] = first
            print(f"  {label}: import {imp:5.2f} s, first 10 ms run (compiling or loading the kernels) {first:6.2f} s")
    return out


def section_batches(sizes, duration: float, threads_list) -> list[dict]:
    header(f"(c) batched throughput: paper scenario, varied fault factors, {duration:g} s runs, record=False "
           "(one fresh process per line); floor = 4 abaInParallel + 2 rneaInParallel per RK4 step (1 + 2 Euler), "
           "dsmc's calls = 4 (1) + 3")
    rows = []
    jobs = [(B, th, "rk4") for B in sizes for th in threads_list if not (B == 1 and th > 1)]
    jobs.append((max(sizes), max(threads_list), "euler"))
    for B, th, integ in jobs:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child-batch", str(B), str(th), str(duration), integ]
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if proc.returncode:
            print(f"  B={B} threads={th} {integ}: FAILED\n{proc.stderr[-2000:]}")
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        rate, rate_cpu = B * row["steps"] / row["wall"], B * row["steps"] / row["cpu"]
        row.update(rate=rate, rate_cpu=rate_cpu)
        rows.append(row)
        steal = "n/a" if row["steal"] is None else f"{100 * row['steal']:.0f} %"
        fl = ""
        if row["floor_step"]:
            floor_rate, own_rate = B / row["floor_step"], B / row["own_floor_step"]
            row.update(floor_rate=floor_rate, own_rate=own_rate)
            fl = f"   floor {floor_rate:10,.0f} ({rate / floor_rate:4.2f}x), dsmc's calls {own_rate:10,.0f} " \
                 f"({rate / own_rate:4.2f}x)"
        print(f"  B={B:5d} threads={th} {integ:5s}: {rate:10,.0f} scenario-steps/s wall ({row['wall']:6.2f} s)"
              f"   {rate_cpu:10,.0f} per CPU-second   steal {steal:>4s}{fl}"
              f"   peak RSS {row['rss_peak']:4.0f} MiB, run allocations peak {row['traced_peak']:5.1f} MiB",
              flush=True)
    for r in rows:
        if r["B"] == max(sizes) and r["threads"] == max(threads_list) and "floor_rate" in r:
            q = r["rate"] / r["floor_rate"]
            print(f"  target: B = {r['B']}, {r['threads']} threads, {r['integrator']}: >= {TARGET_VS_FLOOR}x the "
                  f"floor: {verdict(q >= TARGET_VS_FLOOR)} (measured {q:.2f}x; {r['rate'] / r['own_rate']:.2f}x the "
                  f"floor of the calls dsmc makes)")
    return rows


def section_campaign(n: int, duration: float, workers: int, chunk: int, floor_rate: float | None) -> float:
    header(f"(d) campaign: {n} scenarios x {duration:g} s (dt = 1 ms) through simulate_batch chunks of "
           f"{chunk}, record=False, {workers} worker process(es) x 1 thread")
    jobs = [(lo, min(n, lo + chunk), n, duration, 1) for lo in range(0, n, chunk)]
    with Steal() as st:
        w = time.perf_counter()
        if workers <= 1:
            rows = [campaign_chunk(j) for j in jobs]
        else:
            with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
                rows = list(ex.map(campaign_chunk, jobs))
        wall = time.perf_counter() - w
    done = sum(r["n"] for r in rows)
    steps = done * int(round(duration * 1000))
    print(f"  {done} scenarios in {wall:.1f} s wall: {done / wall:.1f} scenarios/s, "
          f"{steps / wall:,.0f} scenario-steps/s"
          f"   (worker CPU {sum(r['cpu'] for r in rows):.1f} s, steal {st.text()})")
    print(f"  diverged: {sum(r['diverged'] for r in rows)}; worst rms error {max(r['rms_max'] for r in rows):.3e} rad;"
          f" peak RSS per worker {max(r['rss_peak'] for r in rows):.0f} MiB, parent {rss_mib():.0f} MiB")
    if floor_rate:
        implied = steps / floor_rate
        print(f"  target: within {TARGET_CAMPAIGN_VS_FLOOR}x of the time the floor implies ({steps:,} scenario-steps "
              f"at {floor_rate:,.0f}/s = {implied:.1f} s): {verdict(wall <= TARGET_CAMPAIGN_VS_FLOOR * implied)} "
              f"(measured {wall / implied:.2f}x)")
    return wall


_GROUPS = {"Pinocchio ABA (plant, RK4: 4 per step)": ("arm.py", ("aba_batch", "_pinocchio_batch", "<lambda>")),
           "Pinocchio RNEA (controller: 3 per period)": ("arm.py", ("rnea_batch", "mass_product_batch", "pair")),
           "controller (its kernels and the Python around them)": ("controllers", None),
           "integrator (kernels)": ("integrators.py", None),
           "metrics": ("metrics.py", None),
           "signal tables (references, disturbance)": (("signals.py", "references.py", "disturbances.py"), None),
           "faults": ("faults.py", None),
           "engine loop, recording, setup": (("simulation.py", "recording.py", "plant.py"), None)}


def _report_profile(prof: cProfile.Profile, top: int = 10) -> None:
    """Own time by part of the code (Pinocchio's C++ is counted in the arm methods that
    call it), then the top functions."""
    stats = pstats.Stats(prof)
    total = sum(v[2] for v in stats.stats.values())
    sums = dict.fromkeys(_GROUPS, 0.0)
    other = 0.0
    for (fname, _, func), (_, _, tt, _, _) in stats.stats.items():
        for g, (files, funcs) in _GROUPS.items():
            files = files if isinstance(files, tuple) else (files,)
            if any(f in fname for f in files) and (funcs is None or func in funcs):
                sums[g] += tt
                break
        else:
            other += tt
    for g, tt in sums.items():
        print(f"  {100 * tt / total:5.1f} %  {g}")
    print(f"  {100 * other / total:5.1f} %  other (numpy internals, validation, Python builtins)")
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(top)
    lines = [ln for ln in s.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if "ncalls" in ln)
    print("\n".join("  " + ln for ln in lines[start:start + top + 1]))


def section_profile(B: int, steps: int) -> None:
    header(f"where the time goes: cProfile of {steps} batch steps, B = {B}, 1 thread (RK4, 'dsmc', record=False)")
    plant, cases = varied_cases(B, steps * 1e-3)    # faults act from half-way
    opts = SimOptions(duration=steps * 1e-3, dt=1e-3)
    simulate_batch(plant, [dataclasses.replace(c, faults=[]) for c in cases], SimOptions(duration=0.01), threads=1)
    prof = cProfile.Profile()
    prof.enable()
    simulate_batch(plant, cases, opts, threads=1)
    prof.disable()
    _report_profile(prof)


def section_single(duration: float) -> None:
    header(f"where the time goes on the single-scenario path (paper run, {duration:g} s, RK4, best of 3)")
    from dsmc_pin import native
    from dsmc_pin.controllers import make_controller

    plant, case, opts = paper_case(duration)
    pid_case = dataclasses.replace(case, controller=make_controller("ctc-pid", plant))
    simulate_batch(plant, [dataclasses.replace(case, faults=[])], SimOptions(duration=0.05))
    simulate_batch(plant, [dataclasses.replace(pid_case, faults=[])], SimOptions(duration=0.05))

    def best(c):
        return min(timed(simulate_batch, plant, [dataclasses.replace(c)], opts)[1] for _ in range(3)) \
            / opts.periods * 1e6
    paths = {"dsmc, compiled loop (whole blocks in one kernel)": best(case),
             "ctc-pid, Python loop, native plant step": best(pid_case)}
    was = native.AVAILABLE
    try:
        native.AVAILABLE = False          # Pinocchio's Python bindings, the staged loop
        paths["dsmc, Python loop, Pinocchio's bindings (DSMC_PIN_NATIVE=0)"] = best(case)
        paths["ctc-pid, Python loop, Pinocchio's bindings"] = best(pid_case)
    finally:
        native.AVAILABLE = was
    for k, us in paths.items():
        print(f"  {k:62s} {us:6.1f} us per period")
    x, y = np.array([[0.5, 0.1]]), np.array([[0.1, 0.2]])
    t = time.process_time()
    for _ in range(20000):
        x + y
    op = (time.process_time() - t) / 2e4 * 1e6
    print(f"  {'one numpy operation on 2 elements':62s} {op:6.2f} us  <- what the Python loop's stages are made of")
    prof = cProfile.Profile()
    prof.enable()
    simulate_batch(plant, [dataclasses.replace(pid_case)], opts)
    prof.disable()
    print("  cProfile of the ctc-pid run (the Python loop; profiling overhead inflates the Python-level parts):")
    _report_profile(prof, 8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (smoke test, < 1 min)")
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                    else (os.cpu_count() or 1), help="worker processes for the campaign (default: all cores)")
    ap.add_argument("--child-batch", nargs=4, metavar=("B", "THREADS", "DURATION", "INTEGRATOR"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_batch:
        B, th, dur = int(args.child_batch[0]), int(args.child_batch[1]), float(args.child_batch[2])
        print(json.dumps(child_batch(B, th, dur, args.child_batch[3])))
        return 0

    quick = args.quick
    print("dsmc-pin engine benchmark" + (" (--quick: shortened runs, targets not assessed)" if quick else ""))
    print(machine())
    t0 = time.perf_counter()
    paper_dur = 4.0 if quick else 40.0
    engine = section_paper(paper_dur)
    compile_times = section_compile()
    cmp = section_compare(paper_dur, 2 if quick else 3)
    rows = section_batches((1, 16, 256, 1024), 0.2 if quick else 2.0, (1, 2))
    big = [r for r in rows if r["B"] == 1024 and r["threads"] == 2 and r["integrator"] == "rk4" and "floor_rate" in r]
    n, dur = (100, 4.0) if quick else (1000, 40.0)
    chunk = max(1, min(512, math.ceil(n / max(args.workers, 1))))
    camp = section_campaign(n, dur, args.workers, chunk, big[0]["floor_rate"] if big else None)
    section_profile(256 if quick else 1024, 100 if quick else 200)
    section_single(1.0 if quick else 4.0)

    header("summary (ratios measured in this run" + ("; --quick: shortened runs" if quick else "") + ")")
    w = engine["rk4"]["wall"]
    print(f"  paper run ({paper_dur:g} s, RK4): {w:.2f} s wall; first-call compilation "
          f"{compile_times.get('cold cache', math.nan):.1f} s with an empty cache, "
          f"{compile_times.get('warm cache', math.nan):.2f} s with it")
    bw = cmp["bare"][0]
    print(f"  paper run / bare Pinocchio loop {cmp['dsmc'][0] / bw:.2f} (target <= {TARGET_VS_BARE})"
          + (f"; / MuJoCo loop {cmp['dsmc'][0] / cmp['mujoco'][0]:.2f} (target <= {TARGET_VS_MUJOCO})"
             if "mujoco" in cmp else ""))
    for r in rows:
        if "floor_rate" in r and r["B"] == 1024 and r["threads"] == 2:
            print(f"  B = 1024, 2 threads, {r['integrator']}: {r['rate']:,.0f} scenario-steps/s = "
                  f"{r['rate'] / r['floor_rate']:.2f}x the floor (target >= {TARGET_VS_FLOOR})")
    print(f"  campaign {n} x {dur:g} s: {camp:.1f} s wall")
    print(f"  benchmark wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
