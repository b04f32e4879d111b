"""Fault tolerance under real conditions: the default controller against the project's
targets, on the paper's experiment (40 s, dt = 1 ms, RK4, faults k2 = 0.5 at 25 s and
k1 = 0.6 at 30 s, the paper's disturbance), with every number measured here.

Cases (each over 10 sensor-noise seeds, run as one batch per case):

* ``paper-realistic``: 17-bit encoder (2^17 counts/rev), 1e-5 rad white noise, velocity
  by filtered differentiation (200 rad/s), one control period of latency, saturation
  at the URDF's effort limits (150 / 100 N·m);
* ``noise``: paper-fault with white noise q_std = 1e-4 rad, v_std = 1e-3 rad/s;
* ``mass x1.1`` / ``mass x0.9``: the controller's model has every mass and inertia
  scaled by 1.1 / 0.9 (the plant is the paper's arm), with the same noise as ``noise``;
* ``ideal``: paper-fault as printed (exact measurements, no limits), the reference for
  the torque total variation (TV).

Beside the default ``dsmc`` the computed-torque baselines run on the same sensors:
``ctc-pid`` with the same closed-loop poles and ``ctc-pd``.  Prints a markdown table
(also written to ``<out>/robustness.md`` and ``<out>/robustness.json``) and exits 0;
a missed target is printed as missed, with its value.

    python scripts/robustness.py --out results/robustness [--seeds 10]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.atomic import atomic_write_text
from dsmc_pin.controllers import make_controller
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.faults import paper_faults
from dsmc_pin.references import paper_reference
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import Case, SimOptions, simulate_batch

#: Targets per case: steady max |e| (2 -> 25 s), peak |e| after each fault, back within
#: 2x the pre-fault band, k̂ within 5 % of k, TV relative to the ideal run.
TARGETS = {
    "paper-realistic": dict(steady=1e-3, peak=0.015, recovery=1.0, k_settle=0.5, tv=1.5),
    "noise": dict(steady=1e-3, peak=0.01, recovery=1.0, k_settle=0.5, tv=1.5),
    "mass x1.1": dict(steady=5e-3, peak=0.05, recovery=1.0, k_settle=None, tv=None),
    "mass x0.9": dict(steady=5e-3, peak=0.05, recovery=1.0, k_settle=None, tv=None),
}
#: The worst seed may exceed a case's bound by this factor.
SEED_FACTOR = 1.5


def sensors_of(case: str, seed: int) -> Sensors | None:
    if case == "paper-realistic":
        return Sensors(counts_per_rev=2 ** 17, q_std=1e-5, velocity="differentiated", velocity_bandwidth=200.0,
                       latency=1, seed=seed)
    if case == "ideal":
        return None
    return Sensors(q_std=1e-4, v_std=1e-3, seed=seed)


def run_case(case: str, controller: str, seeds, duration: float) -> list[dict]:
    plant = Arm.paper()
    model = plant.with_scaled_masses(1.1) if case == "mass x1.1" else \
        plant.with_scaled_masses(0.9) if case == "mass x0.9" else plant
    ctrl = make_controller(controller, model)
    act = Actuators(limit="urdf") if case == "paper-realistic" else None
    cases = [Case(ctrl, paper_reference(), np.array([0.5, 0.0]), None, paper_faults(), paper_disturbance(),
                  record=False, sensors=sensors_of(case, s), actuators=act, meta={"seed": s}) for s in seeds]
    outs = simulate_batch(plant, cases, SimOptions(duration=duration, dt=1e-3, integrator="rk4"))
    return [o.metrics for o in outs]


def summarise(ms: list[dict]) -> dict:
    """Worst over seeds of each measure (None -> never / not met)."""
    def worst(values):
        if any(v is None for v in values):
            return None
        return float(max(values))

    faults = list(zip(*[m["faults"] for m in ms], strict=False))   # per fault, over seeds
    out = {
        "diverged": sum(bool(m["diverged"]) for m in ms),
        "steady": worst([max(m["steady_max_error"]) if m["steady_max_error"] else None for m in ms]),
        "peak": [worst([f["peak_error"] for f in fs]) for fs in faults],
        "recovery": [worst([f["recovery_time_relative"] for f in fs]) for fs in faults],
        "k_settle": [worst([f["k_hat_settle_time"] for f in fs]) for fs in faults],
        "tv": [float(max(m["torque_total_variation"][j] for m in ms)) for j in range(2)],
        "step": [float(max(m["max_torque_step"][j] for m in ms)) for j in range(2)],
        "step_applied": [float(max(m["max_applied_torque_step"][j] for m in ms)) for j in range(2)],
        "k_hat_final": [[round(x, 4) for x in m["k_hat_final"]] for m in ms] if ms[0]["k_hat_final"] else None,
        "first_seed": ms[0],
    }
    return out


def fmt(x, spec=".2e"):
    return "never" if x is None else format(x, spec)


def verdict(value, bound, factor=1.0):
    if bound is None:
        return ""
    if value is None:
        return " ✗"
    return " ✓" if value <= bound * factor else " ✗"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/robustness", help="folder for robustness.md / .json")
    ap.add_argument("--seeds", type=int, default=10, help="noise seeds per case (default 10)")
    ap.add_argument("--duration", type=float, default=40.0, help="s (default 40: the paper run)")
    a = ap.parse_args(argv)
    if a.seeds < 1 or a.duration < 31.0:
        print("robustness: --seeds must be >= 1 and --duration >= 31 s (both faults inside the run)",
              file=sys.stderr)
        return 2
    seeds = list(range(1, a.seeds + 1))
    t0 = time.perf_counter()
    print(f"machine: {platform.machine()}, {platform.python_version()}, seeds {seeds[0]}..{seeds[-1]}, "
          f"{a.duration:g} s runs", flush=True)
    ideal = summarise(run_case("ideal", "dsmc", [0], a.duration))
    tv_ideal = ideal["tv"]
    rows, data = [], {"ideal": ideal}
    head = ("| case | controller | steady max \\|e\\|, 2→25 s (rad) | peak \\|e\\| after k2 / k1 fault (rad) | "
            "back within 2× pre-fault band (s) | k̂ within 5 % (s) | TV j1 / j2 (N·m/s) (× ideal) | "
            "largest torque step cmd / applied (N·m) | diverged |")
    rows.append(head)
    rows.append("|" + "---|" * 9)
    rows.append(f"| ideal | dsmc | {fmt(ideal['steady'])} | {fmt(ideal['peak'][0])} / {fmt(ideal['peak'][1])} | "
                f"{fmt(ideal['recovery'][0], '.2f')} / {fmt(ideal['recovery'][1], '.2f')} | "
                f"{fmt(ideal['k_settle'][0], '.2f')} / {fmt(ideal['k_settle'][1], '.2f')} | "
                f"{tv_ideal[0]:.1f} / {tv_ideal[1]:.1f} (1.00) | {max(ideal['step']):.1f} / "
                f"{max(ideal['step_applied']):.1f} | {ideal['diverged']} |")
    missed = []
    for case, tg in TARGETS.items():
        for controller in ("dsmc", "ctc-pid", "ctc-pd"):
            s = summarise(run_case(case, controller, seeds, a.duration))
            data[f"{case}/{controller}"] = s
            ratio = [s["tv"][j] / tv_ideal[j] for j in range(2)]
            f = SEED_FACTOR if len(seeds) > 1 else 1.0
            is_default = controller == "dsmc"

            def v(val, key, tg=tg, f=f, is_default=is_default):
                return verdict(val, tg[key], f) if is_default else ""
            cells = [
                case, controller,
                fmt(s["steady"]) + v(s["steady"], "steady"),
                " / ".join(fmt(x) + v(x, "peak") for x in s["peak"]),
                " / ".join(fmt(x, ".2f") + v(x, "recovery") for x in s["recovery"]),
                " / ".join(fmt(x, ".2f") + v(x, "k_settle") for x in s["k_settle"]) if s["k_hat_final"] else "–",
                f"{s['tv'][0]:.1f} / {s['tv'][1]:.1f} ({max(ratio):.2f})" + v(max(ratio), "tv"),
                f"{max(s['step']):.1f} / {max(s['step_applied']):.1f}", str(s["diverged"]),
            ]
            rows.append("| " + " | ".join(cells) + " |")
            if is_default:
                checks = [("steady", s["steady"]), *[("peak", x) for x in s["peak"]],
                          *[("recovery", x) for x in s["recovery"]], ("tv", max(ratio))]
                if tg["k_settle"] is not None:
                    checks += [("k_settle", x) for x in s["k_settle"]]
                for key, val in checks:
                    if tg[key] is not None and (val is None or val > tg[key] * f):
                        missed.append(f"{case}: {key} = {fmt(val, '.3g')} (bound {tg[key]:g} × {f:g})")
            print(rows[-1], flush=True)
    table = "\n".join(rows)
    wall = time.perf_counter() - t0
    notes = [
        "",
        f"Worst of {len(seeds)} seeds per cell; ✓/✗ against the bound × {SEED_FACTOR:g} (the worst seed may "
        "exceed a case's bound by that factor) for the default controller.  k̂ is the gain relative to the "
        "controller's model: with the model's masses ×1.1 / ×0.9 it settles at 1.1 k / 0.9 k (documented, "
        "so no 5 % target).",
        f"TV relative to the ideal run of dsmc ({tv_ideal[0]:.1f} / {tv_ideal[1]:.1f} N·m/s).  "
        f"Computed in {wall:.0f} s.",
    ]
    text = table + "\n" + "\n".join(notes) + "\n"
    print("\n" + text)
    print("targets missed: " + ("none" if not missed else "; ".join(missed)))
    out = Path(a.out)
    atomic_write_text(out / "robustness.md", text)
    atomic_write_text(out / "robustness.json", json.dumps(
        {k: {kk: vv for kk, vv in v.items() if kk != "first_seed"} for k, v in data.items()}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
