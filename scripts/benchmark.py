#!/usr/bin/env python
"""Throughput of the dsmc-pin engine, measured on the machine it runs on (issue 6).

    python scripts/benchmark.py            # full run, a few minutes
    python scripts/benchmark.py --quick    # smoke run, well under a minute

Sections:

(a) the paper experiment (40 s, dt = 1 ms, 40 000 steps, corrected controller
    ``dsmc``) through the single-scenario path, RK4 and semi-implicit Euler: wall time,
    CPU time and real-time factor;
(b) baselines timed in the same run: the bare Pinocchio loop (4 ``pin.aba`` per RK4
    step, nothing else) and computed-torque PD written as a plain numpy/Pinocchio loop,
    against the engine running the same ``ctc-pd`` (they agree to round-off): the
    engine's loop overhead as a ratio, and every time as a ratio to the bare loop;
(c) batched throughput (scenario-steps per second) for B = 1, 16, 256, 1024 on 1 and 2
    OpenMP threads, each in a fresh process so that its peak memory (ru_maxrss) is its own;
(d) a 1000-scenario, 40 s campaign end to end through ``simulate_batch`` in chunks with
    ``record=False`` on worker processes (one thread each), with peak memory, and a
    cProfile summary of batch steps: where the time goes.

Each figure is printed with the target it is measured against.  Wall time is what the
targets are about; CPU time is printed beside it because on a shared virtual machine
the hypervisor can take ("steal") a large share of the cores, which wall time includes.
The steal share measured during each measurement is printed too.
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

TARGET_PAPER_WALL = 0.4          # s for the 40 s paper run (>= 100x real time)
TARGET_THROUGHPUT = 1_000_000    # scenario-steps per second, batched
TARGET_CAMPAIGN_WALL = 60.0      # s for 1000 scenarios x 40 s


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
def child_batch(B: int, threads: int, duration: float) -> dict:
    """(c) in a fresh process: one batch, its time and memory (ru_maxrss of the process,
    and the peak of what the run itself allocates, by tracemalloc on a second run)."""
    plant, cases = varied_cases(B, duration)
    opts = SimOptions(duration=duration, dt=1e-3)
    warm = [dataclasses.replace(c, faults=[]) for c in cases[:16]]     # the thread pool, caches
    simulate_batch(plant, warm, SimOptions(duration=0.01, dt=1e-3), threads=threads)
    before = rss_mib()
    outs, wall, cpu, st = timed(simulate_batch, plant, cases, opts, threads=threads)
    assert not any(o.diverged for o in outs) and all(o.result is None for o in outs)
    peak = rss_mib()
    # The same run again under tracemalloc (slower, not timed): the peak of the memory
    # it allocates (numpy arrays included), independent of what the imports left behind.
    tracemalloc.start()
    simulate_batch(plant, cases, opts, threads=threads)
    traced = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return {"B": B, "threads": threads, "wall": wall, "cpu": cpu, "steal": st.share,
            "steps": opts.periods, "rss_before": before, "rss_peak": peak, "traced_peak": traced}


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
    if duration >= 40.0:
        w = res["rk4"]["wall"]
        print(f"  target: 40 s run in < {TARGET_PAPER_WALL} s wall (>= 100x real time): "
              f"{verdict(w < TARGET_PAPER_WALL)}"
              f" (measured {w:.2f} s, {40.0 / w:.1f}x; CPU {res['rk4']['cpu']:.2f} s)")
    return res


def section_naive(duration: float, engine: dict) -> float:
    header(f"(b) baselines in the same process ({duration:g} s, RK4): the bare Pinocchio loop, and "
           "computed-torque PD written plainly against the engine running ctc-pd")
    arm = Arm.paper()
    bare_pinocchio_loop(arm, 0.05)
    plain_ctc_pd_loop(arm, 0.05)
    reps = 2 if duration >= 20 else 3
    bare = min(timed(bare_pinocchio_loop, arm, duration)[1] for _ in range(reps))
    best = None
    for _ in range(reps):
        (lq, lu), wall, cpu, st = timed(plain_ctc_pd_loop, arm, duration)
        if best is None or wall < best[0]:
            best = (wall, lq, lu)
    plain, lq, lu = best
    plant, case, opts = paper_case(duration)
    from dsmc_pin.controllers import make_controller

    case = dataclasses.replace(case, controller=make_controller("ctc-pd", plant))
    simulate_batch(plant, [dataclasses.replace(case, faults=[])], SimOptions(duration=0.05))
    eng = None
    for _ in range(reps):
        out, wall, cpu, st = timed(simulate_batch, plant, [dataclasses.replace(case)], opts)
        if eng is None or wall < eng[0]:
            eng = (wall, out[0].result)
    r = eng[1]
    dq = float(np.abs(r.q - lq).max())
    w_dsmc = engine["rk4"]["wall"]
    print(f"  bare Pinocchio loop (4 aba per step, no controller): {bare:6.3f} s  "
          f"({bare / opts.periods * 1e6:5.1f} us/step)")
    print(f"  plain ctc-pd loop: {plain:6.3f} s;  engine ctc-pd: {eng[0]:6.3f} s (agree to {dq:.1e} rad); "
          f"engine / plain = {eng[0] / plain:.2f}")
    print(f"  ratios to the bare loop: plain ctc-pd {plain / bare:.2f}, engine ctc-pd {eng[0] / bare:.2f}, "
          f"engine dsmc {w_dsmc / bare:.2f}")
    return eng[0] / plain


def section_batches(sizes, duration: float, threads_list) -> list[dict]:
    header(f"(c) batched throughput: paper scenario, varied fault factors, {duration:g} s runs, record=False "
           "(one fresh process per line)")
    rows = []
    for B in sizes:
        for th in threads_list:
            if B == 1 and th > 1:
                continue   # a single scenario never uses the OpenMP routines
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child-batch", str(B), str(th), str(duration)]
            proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
            if proc.returncode:
                print(f"  B={B} threads={th}: FAILED\n{proc.stderr[-2000:]}")
                continue
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            rate, rate_cpu = B * row["steps"] / row["wall"], B * row["steps"] / row["cpu"]
            row.update(rate=rate, rate_cpu=rate_cpu)
            rows.append(row)
            steal = "n/a" if row["steal"] is None else f"{100 * row['steal']:.0f} %"
            print(f"  B={B:5d} threads={th}: {rate:10,.0f} scenario-steps/s wall ({row['wall']:6.2f} s)"
                  f"   {rate_cpu:10,.0f} per CPU-second   steal {steal:>4s}"
                  f"   peak RSS {row['rss_peak']:4.0f} MiB, run allocations peak {row['traced_peak']:5.1f} MiB",
                  flush=True)
    if rows:
        best = max(rows, key=lambda r: r["rate"])
        print(f"  target: >= {TARGET_THROUGHPUT:,} scenario-steps/s: {verdict(best['rate'] >= TARGET_THROUGHPUT)}"
              f" (best {best['rate']:,.0f} at B={best['B']}, {best['threads']} thread(s))")
    return rows


def section_campaign(n: int, duration: float, workers: int, chunk: int) -> float:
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
    if n >= 1000 and duration >= 40.0:
        print(f"  target: 1000 x 40 s in < {TARGET_CAMPAIGN_WALL:.0f} s: {verdict(wall < TARGET_CAMPAIGN_WALL)}"
              f" (measured {wall:.1f} s)")
    return wall


_GROUPS = {"Pinocchio ABA (plant, RK4: 4 per step)": ("arm.py", ("aba_batch", "<lambda>")),
           "Pinocchio RNEA (controller: 2 per step)": ("arm.py", ("rnea_batch",)),
           "controller arithmetic (numpy)": ("controllers", None),
           "integrator arithmetic (numpy)": ("integrators.py", None),
           "metrics": ("metrics.py", None),
           "signal tables (references, disturbance)": (("signals.py", "references.py", "disturbances.py"), None),
           "faults": ("faults.py", None),
           "engine loop, recording, setup": ("simulation.py", None)}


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
    header(f"where the time goes on the single-scenario path (paper run, {duration:g} s, RK4)")
    from dsmc_pin.integrators import VECTOR_CHART, get_stepper

    plant, case, opts = paper_case(duration)
    simulate_batch(plant, [dataclasses.replace(case, faults=[])], SimOptions(duration=0.05))
    out, wall, _, _ = timed(simulate_batch, plant, [dataclasses.replace(case)], opts)
    per_step = wall / opts.periods * 1e6
    # The parts of one control period, timed in isolation (CPU time, best of 5).
    ctrl, n = case.controller, plant.n
    Q, V = np.array([[0.5, 0.1]]), np.array([[0.1, 0.2]])
    ref = tuple(np.asarray(x)[None] for x in case.reference.sample(0.3))
    st = ctrl.step(ctrl.initial_state(Q, V, 1e-3), 0.0, Q, V, ref).state
    fd1 = plant._forward_dynamics_kernel(1)
    rk4 = get_stepper("rk4")
    u = np.array([[1.0, 2.0]])

    def fd(Qs, Vs, U):
        return fd1(Qs[0], Vs[0], U[0])[None]

    def cost(fn, reps=4000):
        best = math.inf
        for _ in range(5):
            c = time.process_time()
            for _ in range(reps):
                fn()
            best = min(best, time.process_time() - c)
        return best / reps * 1e6

    a = cost(lambda: ctrl.step(st, 0.001, Q, V, ref))
    r = cost(lambda: plant.rnea_batch(Q, V, V))
    i = cost(lambda: rk4.step(fd, VECTOR_CHART, Q, V, (u, u, u), 1e-3))
    f = cost(lambda: fd1(Q[0], V[0], u[0]))
    x, y = Q + V, Q * V
    e = cost(lambda: x + y, 20000)
    print(f"  engine, whole period            {per_step:6.1f} us  (this run)")
    print(f"  controller.step ('dsmc')        {a:6.1f} us  (6 RNEA at {r:.1f} us through rnea_batch; the rest is"
          f" numpy operations on (1, {n}) arrays: observer, Kalman filter, latency)")
    print(f"  RK4 step                        {i:6.1f} us  (4 ABA at {f:.1f} us; ~30 numpy operations)")
    print(f"  rest of the engine's period     {per_step - a - i:6.1f} us  (faults, disturbance inputs, recording"
          " 12 signals, metric buffers, divergence test)")
    print(f"  one numpy operation, 2 elements {e:6.2f} us  <- the unit everything above is made of")
    prof = cProfile.Profile()
    prof.enable()
    simulate_batch(plant, [dataclasses.replace(case)], opts)
    prof.disable()
    print("  cProfile of the same run (profiling overhead inflates the Python-level parts):")
    _report_profile(prof, 8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (smoke test, < 1 min)")
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                    else (os.cpu_count() or 1), help="worker processes for the campaign (default: all cores)")
    ap.add_argument("--child-batch", nargs=3, metavar=("B", "THREADS", "DURATION"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_batch:
        B, th, dur = int(args.child_batch[0]), int(args.child_batch[1]), float(args.child_batch[2])
        print(json.dumps(child_batch(B, th, dur)))
        return 0

    quick = args.quick
    print("dsmc-pin engine benchmark" + (" (--quick: shortened runs, targets not assessed)" if quick else ""))
    print(machine())
    t0 = time.perf_counter()
    paper_dur = 4.0 if quick else 40.0
    engine = section_paper(paper_dur)
    section_naive(paper_dur, engine)
    rows = section_batches((1, 16, 256, 1024), 0.2 if quick else 2.0, (1, 2))
    n, dur = (100, 4.0) if quick else (1000, 40.0)
    chunk = max(1, min(512, math.ceil(n / max(args.workers, 1))))
    section_campaign(n, dur, args.workers, chunk)
    section_profile(256 if quick else 1024, 100 if quick else 200)
    section_single(1.0 if quick else 4.0)

    header("summary")
    w = engine["rk4"]["wall"] * (40.0 / paper_dur)
    print(f"  paper run (40 s, RK4): {'~' if quick else ''}{w:.2f} s wall"
          f"{' (extrapolated from ' + str(paper_dur) + ' s)' if quick else ''}; target {TARGET_PAPER_WALL} s")
    if rows:
        print("  batched scenario-steps/s: " + ", ".join(
            f"B={r['B']}/{r['threads']}t {r['rate']:,.0f}" for r in rows))
    print(f"  benchmark wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
