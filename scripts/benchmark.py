#!/usr/bin/env python
"""Speed of the dsmc-pin engine, measured on the machine it runs on (issue 21's targets).

    python scripts/benchmark.py            # full run, about fifteen minutes
    python scripts/benchmark.py --quick    # smoke run, a few minutes (targets not assessed)

Every target is a ratio of two times measured in this process (or, for batches, in one
child process), so that a slower or busier machine moves both sides:

(a) the paper run (40 s, dt = 1 ms, RK4) of every built-in controller through the
    engine, interleaved with the bare Pinocchio loop (4 ``pin.aba`` per RK4 step from
    Python, nothing else) and the same experiment on MuJoCo (``mj_step`` RK4 with a numpy
    computed-torque PID, scripts/mujoco_loop.py; the ``bench`` extra), best of three;
    targets: dsmc <= 0.45x the bare loop, every other built-in controller <= 0.5x;
(b) whole processes, interleaved, best of three: ``dsmc-pin simulate paper-fault
    --no-plots`` (warm caches: numba's and the package's bytecode) against ``python
    scripts/mujoco_loop.py`` (the same 40 s run); target <= 0.8x;
(c) the first run after install: a child with an empty numba cache (NUMBA_CACHE_DIR),
    its time and whether it said it was compiling;
(d) batches of B = 1024 on 2 threads, dsmc (RK4 and Euler) and ctc-pid, each in a fresh
    child that also measures the floor of the Pinocchio calls the controller makes
    (``abaInParallel`` / ``rneaInParallel`` on 2 threads: dsmc 4 ABA + 3 RNEA per RK4
    step, 1 + 3 Euler, ctc-pid 4 + 1); target >= 0.9x that floor;
(e) the diagnosis stage: µs per scenario-period, from a batch with and without it;
    target <= 5 µs;
(f) a realistic campaign as a user runs it (``dsmc-pin campaign FILE``, default chunking
    and workers): 512 headline-like scenarios x 10 s (random fault types, the
    paper-realistic sensors and limits, dsmc), with and without the diagnosis, against
    the time its scenario-steps imply at (d)'s floor; target <= 1.3x; and where its time
    goes (expansion and validation, the workers' batches, the rest);
(g) the code: simulate_batch's length, the largest parameter count, import circles.

Wall time is what the targets are about; CPU time is printed beside it because on a
shared virtual machine the hypervisor can take ("steal") a share of the cores.  No test
ever fails on time: this script reports "met" or "MISSED" with the measured figure.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from dsmc_pin import Arm  # noqa: E402
from dsmc_pin.scenarios import builtin_scenario  # noqa: E402
from dsmc_pin.simulation import SimOptions, simulate_batch  # noqa: E402

TARGET_DSMC_VS_BARE = 0.45
TARGET_OTHERS_VS_BARE = 0.5
TARGET_PROCESS_VS_MUJOCO = 0.8
TARGET_VS_FLOOR = 0.9
TARGET_DIAGNOSIS_US = 5.0
TARGET_CAMPAIGN_VS_FLOOR = 1.3
BUILT_IN = ("dsmc", "dsmc-noadapt", "ctc-pid", "ctc-pd", "tde", "adrc", "smc-sign", "smc-sat", "paper-printed")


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
    """(result, wall s, CPU s of this process)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, time.perf_counter() - w, time.process_time() - c


def machine() -> str:
    model = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as fh:
            model = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), model)
    except OSError:
        pass
    import numba

    from dsmc_pin import native

    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    return "\n".join([
        f"CPU       : {model}, {os.cpu_count()} logical cores",
        f"python    : {platform.python_version()}   pinocchio {pin.__version__}   numpy {np.__version__}   "
        f"numba {numba.__version__}",
        f"load avg  : {' '.join(f'{x:.2f}' for x in load)} (1, 5, 15 min) at start",
        f"native    : {native.STATUS}",
    ])


def header(title: str) -> None:
    print(f"\n{title}\n{'-' * len(title)}", flush=True)


def verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def _env() -> dict:
    """A child's environment: this checkout's package first (a source tree or an installed one)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


# ------------------------------------------------------------------ (a) single runs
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


def _mujoco_loop():
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return None
    sys.path.insert(0, str(ROOT / "scripts"))
    from mujoco_loop import mujoco_ctc_pid_loop
    return mujoco_ctc_pid_loop


def section_single(duration: float, reps: int) -> dict:
    header(f"(a) the paper run ({duration:g} s, RK4, 1 ms) of every built-in controller, interleaved with the bare "
           f"Pinocchio loop and the MuJoCo loop in this process, best of {reps}")
    from dsmc_pin.urdf import paper_urdf_path

    arm = Arm.paper()
    runs = {"bare Pinocchio loop (4 aba per step)": lambda: bare_pinocchio_loop(arm, duration)}
    mj = _mujoco_loop()
    if mj is not None:
        runs["MuJoCo mj_step RK4 + numpy ctc-pid"] = lambda: mj(paper_urdf_path(), duration)
    built = {}
    for name in BUILT_IN:
        plant, case, opts = builtin_scenario("paper-fault", controller={"name": name}, duration=duration).build()
        built[name] = (plant, case, opts)
        # compiled or loaded (the faults left out: their onsets lie past the short run)
        simulate_batch(plant, [dataclasses.replace(case, faults=[])], SimOptions(duration=0.05))
        runs[name] = (lambda p=plant, c=case, o=opts: simulate_batch(p, [c], o))
    if mj is not None:
        mj(paper_urdf_path(), 0.05)
    best = {k: (math.inf, math.inf) for k in runs}
    for _ in range(reps):
        for k, f in runs.items():
            _, w, c = timed(f)
            best[k] = (min(best[k][0], w), min(best[k][1], c))
    bare = best["bare Pinocchio loop (4 aba per step)"][0]
    res = {"bare": bare, "runs": {k: v[0] for k, v in best.items()}}
    for k, (w, c) in best.items():
        target = TARGET_DSMC_VS_BARE if k == "dsmc" else TARGET_OTHERS_VS_BARE if k in BUILT_IN else None
        tail = f"   target <= {target}: {verdict(w / bare <= target)}" if target else ""
        print(f"  {k:40s} wall {w:6.3f} s ({w / bare:5.2f}x bare, {w / (duration * 1000) * 1e6:5.1f} us/period)"
              f"   CPU {c:6.3f} s{tail}")
    return res


# ------------------------------------------------------------------ (b) whole processes
def section_process(reps: int, out_dir: Path) -> dict:
    header(f"(b) whole processes, interleaved, best of {reps}: dsmc-pin simulate paper-fault --no-plots (warm cache) "
           "and python scripts/mujoco_loop.py (the same 40 s run)")
    exe = shutil.which("dsmc-pin") or str(Path(sys.executable).parent / "dsmc-pin")
    cmds = {"dsmc-pin simulate paper-fault --no-plots": [exe, "simulate", "paper-fault", "--no-plots", "--out",
                                                          str(out_dir / "simulate")],
            "python scripts/mujoco_loop.py": [sys.executable, str(ROOT / "scripts" / "mujoco_loop.py")]}
    if _mujoco_loop() is None:
        del cmds["python scripts/mujoco_loop.py"]
    best = dict.fromkeys(cmds, math.inf)
    # warm the two caches a user's second run finds: Python's bytecode of the package (pip
    # writes it at install, an editable install at the first import; where
    # PYTHONDONTWRITEBYTECODE is set no run writes it, and every process compiles the
    # package's sources again, both commands here) and numba's (the first run)
    import compileall

    compileall.compile_dir(str(ROOT / "dsmc_pin"), quiet=1)
    if os.environ.get("PYTHONDONTWRITEBYTECODE"):
        print("  PYTHONDONTWRITEBYTECODE is set here: dsmc_pin's bytecode was compiled first (compileall), "
              "as an install does")
    subprocess.run(cmds["dsmc-pin simulate paper-fault --no-plots"], capture_output=True, env=_env())   # warm
    for _ in range(reps):
        for k, cmd in cmds.items():
            t = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=out_dir)
            w = time.perf_counter() - t
            if proc.returncode:
                print(f"  {k}: FAILED (exit {proc.returncode})\n{proc.stderr[-1500:]}")
                return {}
            best[k] = min(best[k], w)
    for k, w in best.items():
        print(f"  {k:45s} {w:6.2f} s")
    if len(best) == 2:
        r = best["dsmc-pin simulate paper-fault --no-plots"] / best["python scripts/mujoco_loop.py"]
        print(f"  target: <= {TARGET_PROCESS_VS_MUJOCO}x the MuJoCo script: {verdict(r <= TARGET_PROCESS_VS_MUJOCO)} "
              f"(measured {r:.2f}x)")
    else:
        print("  MuJoCo script: skipped (pip install '.[bench]')")
    # where the simulate process's time goes: python -X importtime, the run itself
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", "import dsmc_pin.cli"], capture_output=True,
                          text=True, env=_env())
    rows = []
    for ln in proc.stderr.splitlines():
        parts = ln.split("|")
        if len(parts) == 3 and parts[1].strip().isdigit():
            rows.append((int(parts[1]), parts[2].rstrip()))
    top = [r for r in rows if r[1].strip() in ("numpy", "pinocchio", "numba", "dsmc_pin", "matplotlib", "msgspec",
                                               "pandas", "tqdm", "yourdfpy")]
    print("  imports of the CLI (cumulative, ms): " + ", ".join(f"{n.strip()} {us / 1000:.0f}" for us, n in top))
    # the run's result file, written as the CLI writes it (stored) and deflated, best of 3 each
    from dsmc_pin.results import load_result

    res = load_result(out_dir / "simulate" / "result.npz")
    saves = {}
    for compress in (False, True):
        path = out_dir / f"save-{int(compress)}.npz"
        saves[compress] = (min(timed(res.save, path, compress=compress)[1] for _ in range(3)), path.stat().st_size)
    (ws, ss), (wd, sd) = saves[False], saves[True]
    print(f"  writing its result.npz: stored {ws:.3f} s, {ss / 1e6:.1f} MB; deflated (compress=True) {wd:.3f} s, "
          f"{sd / 1e6:.1f} MB: stored {ws / wd:.2f}x the time, {ss / sd:.2f}x the size")
    return best


# ------------------------------------------------------------------ (c) the first run
def section_compile() -> dict:
    header("(c) the first run after install: a child with an empty numba cache, then the same with it")
    code = ("import time; t0 = time.perf_counter(); from dsmc_pin.scenarios import builtin_scenario; "
            "sc = builtin_scenario('paper-realistic', duration=0.1, faults=[]); t1 = time.perf_counter(); sc.run(); "
            "print(t1 - t0, time.perf_counter() - t1)")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**_env(), "NUMBA_CACHE_DIR": cache}
        env.pop("DSMC_PIN_QUIET", None)
        for label in ("empty cache", "warm cache"):
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
            if proc.returncode:
                print(f"  {label}: FAILED\n{proc.stderr[-1500:]}")
                return out
            imp, first = (float(x) for x in proc.stdout.split())
            said = "compiling the simulation kernels" in proc.stderr
            out[label] = first
            print(f"  {label:11s}: import {imp:5.2f} s, a 0.1 s paper-realistic run {first:6.2f} s"
                  f"   message on stderr: {'yes' if said else 'no'}")
    return out


# ------------------------------------------------------------------ (d) batches, in a child each
def _floor(arm: Arm, B: int, threads: int, steps: int, n_aba: int, n_rnea_free: int, n_rnea: int) -> float:
    """Seconds per step of Pinocchio's parallel calls on B states (best of three)."""
    pool = pin.ModelPool(arm.model, threads)
    free = pin.Model(arm.model)
    free.gravity = pin.Motion.Zero()
    fpool = pin.ModelPool(free, threads)
    rng = np.random.default_rng(0)
    Q, V, U = (np.asfortranarray(rng.normal(size=(arm.n, B))) for _ in range(3))
    out = np.empty((arm.n, B), order="F")
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(steps):
            for _ in range(n_aba):
                pin.abaInParallel(threads, pool, Q, V, U, out)
            for _ in range(n_rnea_free):
                pin.rneaInParallel(threads, fpool, Q, V, U, out)
            for _ in range(n_rnea):
                pin.rneaInParallel(threads, pool, Q, V, U, out)
        best = min(best, time.perf_counter() - t0)
    return best / steps


#: Pinocchio calls per plant step (ABA, gravity-free RNEA, RNEA) by controller and integrator.
CALLS = {("dsmc", "rk4"): (4, 2, 1), ("dsmc", "euler"): (1, 2, 1), ("ctc-pid", "rk4"): (4, 0, 1)}


def child_batch(B: int, threads: int, duration: float, controller: str, integrator: str, diagnosis: bool) -> dict:
    """In a fresh process: one batch (the paper scenario, fault factors over [0.2, 1],
    record_every = 0) and the floor of its Pinocchio calls, interleaved twice."""
    import dataclasses as dc

    from dsmc_pin.diagnosis import DiagnosisParams
    from dsmc_pin.faults import LossOfEffectiveness

    plant, case, _ = builtin_scenario("paper-fault", controller={"name": controller}).build()
    cases = [dc.replace(case, faults=[LossOfEffectiveness(1, 0.5 * duration, factor=0.2 + 0.8 * i / (B - 1))],
                        record=False, diagnosis=DiagnosisParams() if diagnosis else None) for i in range(B)]
    opts = SimOptions(duration=duration, dt=1e-3, integrator=integrator, record_every=0)
    simulate_batch(plant, [dc.replace(c, faults=[]) for c in cases[:4]], SimOptions(duration=0.01,
                   integrator=integrator), threads=threads)
    n = CALLS.get((controller, integrator), (4, 0, 1))
    steps = max(20, min(500, int(2e6 // (B * 7))))
    best_run, best_cpu, best_floor = math.inf, math.inf, math.inf
    for _ in range(2):
        _, w, c = timed(simulate_batch, plant, cases, opts, threads=threads)
        if w < best_run:
            best_run, best_cpu = w, c
        best_floor = min(best_floor, _floor(plant, B, threads, steps, *n))
    return {"B": B, "threads": threads, "controller": controller, "integrator": integrator, "diagnosis": diagnosis,
            "wall": best_run, "cpu": best_cpu, "steps": opts.periods, "floor_step": best_floor, "calls": n}


def _child(args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child-batch", *args],
                          capture_output=True, text=True, env=_env())
    if proc.returncode:
        raise RuntimeError(proc.stderr[-2000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def section_batches(B: int, duration: float) -> dict:
    header(f"(d) batches: B = {B}, 2 threads, {duration:g} s runs, record_every = 0, one fresh process each; floor = "
           "the Pinocchio calls the controller makes, on 2 threads (abaInParallel, rneaInParallel)")
    out = {}
    for ctrl, integ in (("dsmc", "rk4"), ("dsmc", "euler"), ("ctc-pid", "rk4")):
        row = _child([str(B), "2", str(duration), ctrl, integ, "0"])
        rate, floor = B * row["steps"] / row["wall"], B / row["floor_step"]
        out[(ctrl, integ)] = {"rate": rate, "floor": floor}
        a, rf, r = row["calls"]
        print(f"  {ctrl:8s} {integ:5s}: {rate:11,.0f} scenario-steps/s; floor ({a} ABA + {rf + r} RNEA per step) "
              f"{floor:11,.0f}: {rate / floor:4.2f}x   target >= {TARGET_VS_FLOOR}: "
              f"{verdict(rate / floor >= TARGET_VS_FLOOR)}", flush=True)
    return out


# ------------------------------------------------------------------ (e) the diagnosis stage
def section_diagnosis(B: int, duration: float) -> float:
    header(f"(e) the diagnosis stage: B = {B}, 2 threads, {duration:g} s, dsmc, with and without it")
    on = _child([str(B), "2", str(duration), "dsmc", "rk4", "1"])
    off = _child([str(B), "2", str(duration), "dsmc", "rk4", "0"])
    # the stage's cost per scenario-period: the wall time it adds (what a batch's user
    # waits; the diagnosis is numpy on the Python thread, so the other core mostly idles
    # meanwhile) and the process CPU time it adds (measured, not assumed from the threads)
    per = (on["wall"] - off["wall"]) / (B * on["steps"]) * 1e6
    cpu = (on["cpu"] - off["cpu"]) / (B * on["steps"]) * 1e6
    print(f"  {off['wall']:.2f} s without, {on['wall']:.2f} s with (CPU {off['cpu']:.2f} s and {on['cpu']:.2f} s): "
          f"{per:.2f} µs of wall time and {cpu:.2f} µs of CPU per scenario-period "
          f"(target <= {TARGET_DIAGNOSIS_US}, on the larger: {verdict(max(per, cpu) <= TARGET_DIAGNOSIS_US)})")
    return max(per, cpu)


# ------------------------------------------------------------------ (f) a realistic campaign
CAMPAIGN = """
name = "bench-realistic"
description = "headline-like: random fault types, paper-realistic sensors and limits, 10 s, dsmc"
mode = "random"
samples = {samples}
seed = 7

[base]
scenario = "paper-realistic"
duration = {duration}
faults = []
controller = {{name = "dsmc"}}
{diagnosis}

[fault]
type = {{choice = ["loss", "locked", "stuck", "bias", "intermittent", "drift"]}}
joint = [0, 1]
onset = {{uniform = [0.4, 0.7]}}
factor = {{choice = [0.0, 0.3, 0.6]}}
torque = {{uniform = [-30.0, 30.0]}}
bias = {{uniform = [-5.0, 5.0]}}
period = {{uniform = [0.2, 2.0]}}
rate = {{uniform = [0.05, 0.5]}}

[vary]
"controller_arm.mass_scale" = {{choice = [[0.9, 0.9], [1.0, 1.0], [1.1, 1.1]]}}
"""


def section_campaign(samples: int, duration: float, floor_rate: float | None, work: Path) -> dict:
    header(f"(f) a realistic campaign as a user runs it: dsmc-pin campaign FILE ({samples} x {duration:g} s, "
           "default chunking and workers), with and without the diagnosis")
    exe = shutil.which("dsmc-pin") or str(Path(sys.executable).parent / "dsmc-pin")
    out = {}
    for diag in (False, True):
        path = work / f"campaign_{int(diag)}.toml"
        path.write_text(CAMPAIGN.format(samples=samples, duration=duration,
                                        diagnosis="[base.diagnosis]\nenabled = true" if diag else "")
                        .replace("onset = {uniform = [0.4, 0.7]}",
                                 f"onset = {{uniform = [{0.4 * duration}, {0.7 * duration}]}}"))
        dest = work / f"out_{int(diag)}"
        t = time.perf_counter()
        dry = subprocess.run([exe, "campaign", str(path), "--dry-run"], capture_output=True, text=True, env=_env())
        t_dry = time.perf_counter() - t
        with Steal() as st:
            t = time.perf_counter()
            proc = subprocess.run([exe, "campaign", str(path), "--out", str(dest), "--no-progress"],
                                  capture_output=True, text=True, env=_env())
            wall = time.perf_counter() - t
        if proc.returncode or dry.returncode:
            print(f"  diagnosis {diag}: FAILED\n{(proc.stderr or dry.stderr)[-2000:]}")
            continue
        rows = [json.loads(ln) for ln in (dest / "results.jsonl").read_text().splitlines() if ln.strip()]
        sim = sum(float(r.get("wall_time_s") or 0.0) for r in rows)   # each run's share of its batch
        steps = samples * int(round(duration * 1000))
        implied = steps / floor_rate if floor_rate else math.nan
        out[diag] = wall / implied if floor_rate else math.nan
        print(f"  diagnosis {'on ' if diag else 'off'}: {wall:6.1f} s wall (steal {st.text()}); of it: expansion "
              f"and validation (the --dry-run) {t_dry:5.1f} s, the batches' own time {sim:5.1f} s (summed over "
              f"workers); floor-implied {implied:5.1f} s ({steps:,} scenario-steps): {wall / implied:4.2f}x   "
              f"target <= {TARGET_CAMPAIGN_VS_FLOOR}: {verdict(wall / implied <= TARGET_CAMPAIGN_VS_FLOOR)}",
              flush=True)
    return out


# ------------------------------------------------------------------ (g) the code
def section_code() -> None:
    header("(g) the code")
    import inspect

    from dsmc_pin import simulation

    src = inspect.getsource(inspect.unwrap(simulation.simulate_batch))
    tree = ast.parse(textwrap.dedent(src))
    branches = sum(isinstance(n, (ast.If, ast.For, ast.While, ast.BoolOp, ast.IfExp, ast.Try, ast.With,
                                  ast.comprehension)) for n in ast.walk(tree))
    print(f"  simulate_batch: {len(src.splitlines())} lines, cyclomatic complexity about {1 + branches} "
          "(ruff C901 holds every function to <= 15)")
    most = (0, "")
    for path in sorted((ROOT / "dsmc_pin").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                count = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg)
                most = max(most, (count, f"{path.relative_to(ROOT)}:{node.name}"))
    print(f"  most parameters of any function: {most[0]} ({most[1]})")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           str(ROOT / "tests" / "test_structure.py")], capture_output=True, text=True, env=_env(),
                          cwd=ROOT)
    print(f"  tests/test_structure.py (no import circles, no private imports, <= 20 parameters): "
          f"{proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr[-300:]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    ap.add_argument("--only", default="abcdefg", help="the sections to run (letters; default all)")
    ap.add_argument("--child-batch", nargs=6, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_batch:
        B, th, dur, ctrl, integ, diag = args.child_batch
        print(json.dumps(child_batch(int(B), int(th), float(dur), ctrl, integ, diag == "1")))
        return 0
    quick = args.quick
    print("dsmc-pin engine benchmark" + (" (--quick: shortened runs, targets not assessed)" if quick else ""))
    print(machine())
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if "a" in args.only:
            section_single(4.0 if quick else 40.0, 1 if quick else 3)
        if "b" in args.only:
            section_process(1 if quick else 3, work)
        if "c" in args.only:
            section_compile()
        batches = {}
        if "d" in args.only:
            batches = section_batches(256 if quick else 1024, 0.2 if quick else 2.0)
        if "e" in args.only:
            section_diagnosis(64 if quick else 256, 0.2 if quick else 2.0)
        if "f" in args.only:
            floor = batches.get(("dsmc", "rk4"), {}).get("floor")
            section_campaign(32 if quick else 512, 2.0 if quick else 10.0, floor, work)
        if "g" in args.only:
            section_code()
    print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
