#!/usr/bin/env python
"""Reproduce the paper's Section 4 experiment with every controller.

Runs the built-in scenarios ``paper-fault-free`` and ``paper-fault`` (40 s, dt = 1 ms)
for each controller on all local cores, writes each result (``.npz``), its
``metrics.json``, the paper's Figures 2–5 and error / torque / k̂ plots, and prints the
comparison table that the README quotes (also saved as ``table.md``).  It says what it
does before each slow step (loading the package, which compiles its kernels on the first
run after an install; the runs, with a progress bar; the extras; the figures).

    python scripts/reproduce_paper.py --out results/paper
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

CONTROLLERS = ["dsmc", "dsmc-noadapt", "ctc-pid", "tde", "adrc", "paper-printed", "ctc-pd", "smc-sign", "smc-sat"]
SCENARIOS = ["paper-fault-free", "paper-fault"]


def _say(text: str) -> None:
    print(text, flush=True)


def _positive_int(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def _run_all(jobs, workers: int) -> list:
    """Run ``jobs`` on ``workers`` processes with a progress bar (stderr); results in job order."""
    from tqdm import tqdm

    with ProcessPoolExecutor(max_workers=workers) as pool, \
            tqdm(total=len(jobs), desc="simulations", unit="run", file=sys.stderr) as bar:
        futures = [pool.submit(_run, job) for job in jobs]
        for fut in as_completed(futures):
            scenario, controller, _ = fut.result()
            bar.set_postfix_str(f"{scenario} / {controller}", refresh=False)
            bar.update(1)
        return [f.result() for f in futures]


def _run(job):
    scenario, controller, out, duration = job
    os.environ.setdefault("DSMC_PIN_THREADS", "1")
    from dsmc_pin.scenarios import BUILTIN_SCENARIOS, Scenario

    spec = BUILTIN_SCENARIOS[scenario]()
    spec["controller"] = {"name": controller}
    if duration is not None:
        spec["duration"] = duration
        spec["faults"] = [f for f in spec.get("faults", []) if f["onset"] < duration]
    from dsmc_pin.results import write_metrics_json

    result = Scenario(spec).run()
    d = Path(out) / scenario / controller
    result.save(d / "result.npz")
    write_metrics_json(d / "metrics.json", result.metrics, result.joint_names)
    return scenario, controller, str(d / "result.npz")


def k_hat_settling(result, tol=0.05):
    """Per fault: seconds after onset from which |k̂ − k|/k stays <= tol (None: never),
    and the largest pre-fault |k̂ − 1| from 0 s to the first onset."""
    from dsmc_pin.plotting import true_effectiveness

    if "k_hat" not in result.estimates:
        return None, None
    K = true_effectiveness(result)
    kh, t = result.estimates["k_hat"], result.t
    onsets = sorted({f["onset"] for f in result.meta["faults"]})
    first = onsets[0] if onsets else np.inf
    pre = float(np.abs(kh[t < first] - 1.0).max()) if np.any(t < first) else None
    out = []
    for f in result.meta["faults"]:
        j, on = f["joint"], f["onset"]
        nxt = min([o for o in onsets if o > on], default=np.inf)
        w = (t >= on) & (t < nxt)
        rel = np.abs(kh[w, j] - K[w, j]) / np.maximum(K[w, j], 1e-12)
        bad = np.flatnonzero(rel > tol)
        if not w.any():
            out.append("n/a")           # the run ended (diverged) before this onset
        elif bad.size == 0:
            out.append(0.0)
        elif bad[-1] == rel.size - 1:
            out.append(None)
        else:
            out.append(float(t[w][bad[-1] + 1] - on))
    return pre, out


def _fmt(x, spec=".2e"):
    if x is None:
        return "never"
    if isinstance(x, str):
        return x
    if isinstance(x, (list, tuple)):
        return " / ".join(_fmt(v, spec) for v in x)
    return format(x, spec)


def extras(out: Path) -> None:
    """The numbers the README quotes beyond the table."""
    from dsmc_pin import Arm
    from dsmc_pin.controllers import make_controller
    from dsmc_pin.references import paper_reference
    from dsmc_pin.scenarios import builtin_scenario
    from dsmc_pin.simulation import simulate

    print()
    _say("extras: the printed law with perfect knowledge (10 s), the ur5-fault run (10 s), the HTML replay ...")
    arm = Arm.paper()
    ctrl = make_controller("paper-printed", arm, adapt=False)       # K̂ = K = I, û_d = u_d = 0: perfect knowledge
    r = simulate(arm, ctrl, paper_reference(), [0.5, 0.0], duration=10.0, dt=1e-3)
    e_end = np.abs(r.error[-1])
    s_mean = np.abs(r.sliding["s"][r.t > 2.0]).mean(axis=0)
    print(f"printed law, perfect knowledge, no fault, no disturbance: |e| at t = {r.t[-1]:.3f} s = "
          f"{_fmt(e_end.tolist(), '.3g')} rad, mean |s| after 2 s = {_fmt(s_mean.tolist(), '.3g')}")
    print(f"dsmc initial transient: see max |u| above; |u1| > 150 N·m until "
          f"t = {results_time_over(out, 150.0):.3f} s (paper-fault run)")
    ur5 = builtin_scenario("ur5-fault").run()
    m = ur5.metrics
    names = ur5.joint_names
    print("ur5-fault (dsmc, 6 joints, 10 s): fault peaks " +
          ", ".join(f"{f['type']} on {names[f['joint']]} at {f['onset']:g} s: {f['peak_error']:.3g} rad"
                    for f in m["faults"]) +
          f"; k_hat final {_fmt(m['k_hat_final'], '.3f')}; diverged {m['diverged']}")
    try:
        from dsmc_pin import viz
        from dsmc_pin.results import load_result

        path = viz.export_html(load_result(out / "paper-fault" / "dsmc" / "result.npz"), out / "replay_dsmc_fault.html")
        print(f"HTML replay of the dsmc paper-fault run: {path} ({path.stat().st_size / 1e6:.2f} MB, 30 fps)")
    except Exception as exc:  # the viewer is optional for the table
        print(f"HTML replay skipped: {exc}")


def results_time_over(out: Path, limit: float) -> float:
    from dsmc_pin.results import load_result

    r = load_result(out / "paper-fault" / "dsmc" / "result.npz")
    over = np.flatnonzero(np.abs(r.tau_cmd[:, 0]) > limit)
    return float(r.t[over[-1]]) if over.size else 0.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--out", default="results/paper")
    ap.add_argument("--controllers", nargs="*", default=CONTROLLERS)
    ap.add_argument("--workers", type=_positive_int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    ap.add_argument("--duration", type=float, default=None, help="shorter runs (faults after it are dropped)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--no-extras", action="store_true",
                    help="skip the printed law with perfect knowledge, the UR5 run and the HTML replay")
    args = ap.parse_args(argv)

    # The first line comes before the first import: on the first run after an install,
    # loading the package compiles its kernels (numba; cached on disk afterwards).
    _say("loading dsmc-pin (the first run after an install compiles its kernels, about a minute; later runs "
         "load them from the cache) ...")
    t_load = time.perf_counter()
    from dsmc_pin.atomic import atomic_write_text, check_output_dir
    from dsmc_pin.results import json_safe, load_result

    out = Path(args.out)
    check_output_dir(out)
    _say(f"loaded in {time.perf_counter() - t_load:.1f} s")
    jobs = [(s, c, str(out), args.duration) for s in SCENARIOS for c in args.controllers]
    _say(f"running {len(jobs)} simulations ({len(SCENARIOS)} scenarios x {len(args.controllers)} controllers) "
         f"on {args.workers} processes (each process compiles or loads the kernels first) ...")
    t0 = time.perf_counter()
    done = _run_all(jobs, args.workers)
    wall = time.perf_counter() - t0
    results = {(s, c): load_result(p) for s, c, p in done}

    rows = []
    header = ("| controller | scenario | steady max \\|e\\| (rad) | fault peak \\|e\\| (rad) | recovery < 0.01 rad (s) "
              "| k̂ settle ±5 % (s) | pre-fault max \\|k̂−1\\| | torque TV (N·m/s) | max \\|u\\| (N·m) | outcome |")
    rows.append(header)
    rows.append("|" + "---|" * 10)
    summary = {}
    for (s, c), r in results.items():
        m = r.metrics
        pre, settle = k_hat_settling(r)
        # peak_error is None when the run ended (diverged) before the onset
        peaks = [f["peak_error"] if f["peak_error"] is not None else "n/a" for f in m["faults"]]
        recs = [f["recovery_time"] if f["peak_error"] is not None else "n/a" for f in m["faults"]]
        outcome = "ok" if not m["diverged"] else f"diverged at {m['diverged_time']:.3g} s"
        rows.append(f"| {c} | {s} | {_fmt(m['steady_max_error'])} | {_fmt(peaks) if peaks else '–'} | "
                    f"{_fmt(recs, '.3f') if recs else '–'} | {_fmt(settle, '.2f') if settle else '–'} | "
                    f"{_fmt(pre, '.4f') if pre is not None else '–'} | {_fmt(m['torque_total_variation'], '.3g')} | "
                    f"{_fmt(m['max_abs_torque'], '.3g')} | {outcome} |")
        summary[f"{s}/{c}"] = {**m, "k_hat_pre_fault_max_dev": pre, "k_hat_settle_5pct": settle}
    table = "\n".join(rows)
    # The README's table: the faulty run, one row per controller.
    readme = ["| controller | steady max \\|e\\|, 2 s → 25 s (rad) | fault peak \\|e\\| (rad) "
              "| back under 0.01 rad (s) "
              "| back within 2× the pre-fault band (s) | k̂ within 5 % after (s) | pre-fault max \\|k̂ − 1\\| "
              "| torque TV (N·m/s) | largest torque step (N·m) | outcome |",
              "|" + "---|" * 10]
    for c in args.controllers:
        r = results[("paper-fault", c)]
        m = r.metrics
        pre, settle = k_hat_settling(r) if r.meta["controller"]["params"].get("adapt", True) else (None, None)
        peaks = [f["peak_error"] if f["peak_error"] is not None else "n/a" for f in m["faults"]]
        recs = [f["recovery_time"] if f["peak_error"] is not None else "n/a" for f in m["faults"]]
        outcome = "ok" if not m["diverged"] else f"diverged at {m['diverged_time']:.3g} s"
        steady = m["steady_max_error"]
        rel = [f["recovery_time_relative"] if f["peak_error"] is not None else "n/a" for f in m["faults"]]
        readme.append(f"| {c} | {_fmt(steady) if steady else 'n/a'} | {_fmt(peaks)} | {_fmt(recs, '.3f')} | "
                      f"{_fmt(rel, '.2f')} | "
                      f"{_fmt(settle, '.2f') if settle else '–'} | {_fmt(pre, '.4f') if pre is not None else '–'} | "
                      f"{_fmt(m['torque_total_variation'], '.3g')} | {_fmt(m['max_torque_step'], '.3g')} | {outcome} |")
    atomic_write_text(out / "readme_table.md", "\n".join(readme) + "\n")
    atomic_write_text(out / "table.md", table + "\n")
    atomic_write_text(out / "summary.json", json.dumps(json_safe(summary), indent=2, allow_nan=False))
    print(table)
    names = results[("paper-fault", args.controllers[0])].joint_names
    order = ", ".join(f"{names[f['joint']]} at {f['onset']:g} s"
                      for f in results[("paper-fault", args.controllers[0])].meta["faults"])
    print(f"(per-joint values are {' / '.join(names)}; faults in onset order as listed in the scenario: {order})")

    if "dsmc" in args.controllers:
        for s in SCENARIOS:
            tv_d = np.array(results[(s, "dsmc")].metrics["torque_total_variation"])
            others = {c: np.array(results[(s, c)].metrics["torque_total_variation"]) for c in args.controllers
                      if c not in ("dsmc", "paper-printed") and not results[(s, c)].metrics["diverged"]}
            if others:
                smooth = min(others, key=lambda c: others[c].sum())
                print(f"{s}: torque total variation, dsmc / smoothest baseline ({smooth}) = "
                      f"{_fmt((tv_d / others[smooth]).tolist(), '.2f')}; dsmc / smc-sign = "
                      f"{_fmt((tv_d / others['smc-sign']).tolist(), '.2g') if 'smc-sign' in others else 'n/a'}")
    print(f"wall time {wall:.1f} s for {len(jobs)} runs of {results[jobs[0][0], jobs[0][1]].meta['duration']:g} s")
    print()
    print("README table (paper-fault; also in readme_table.md):")
    print("\n".join(readme))
    if not args.no_extras:
        extras(out)

    if not args.no_plots:
        _say(f"plotting the figures into {out / 'figures'} ...")
        from dsmc_pin.plotting import plot_paper_figures

        ff = {c: results[("paper-fault-free", c)] for c in args.controllers}
        fa = {c: results[("paper-fault", c)] for c in args.controllers}
        paths = plot_paper_figures(ff, fa, out / "figures")
        results[("paper-fault", "dsmc")].plot(out / "figures", prefix="dsmc_fault_")
        print(f"wrote {len(paths)} comparison figures and the dsmc run's plots to {out / 'figures'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
