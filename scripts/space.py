"""A true space manipulator: the paper's arm on a free-floating base, measured.

* ``space-paper-fault``: the two-link arm on a 50 kg base (a uniform 1 m cube), zero
  gravity, the paper's reference, disturbance and faults, 40 s at 1 ms, the default
  controller acting on the reduced (generalized-inertia) joint dynamics;
* ``space-paper-realistic``: the same with the ``paper-realistic`` sensors and limits;
* physics over the closed loop: the system's linear and angular momentum (zero at the
  start) and its centre of mass, and the base quaternion's norm;
* the base's attitude excursion for base masses 5, 50 and 500 kg;
* a UR5 on a floating base (100 kg, 0.6 m cube) through a faulted task.

The joint torques are internal: the plant's only external force is the disturbance
u_d, a pair of equal and opposite torques at each joint, so momentum must stay zero.

    python scripts/space.py --out results/space
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from dsmc_pin.atomic import atomic_write_text
from dsmc_pin.scenarios import builtin_scenario

TRACKING = dict(steady=5e-3, peak=0.05, recovery=1.0)
REALISTIC = dict(steady=1e-3, peak=0.015, recovery=1.0, k_settle=0.5)


def physics(result, arm) -> dict:
    """Momentum, COM drift and quaternion norm along a recorded floating-base run."""
    bp, bt = result.signals["base_pose"], result.signals["base_twist"]
    Qf = np.concatenate([bp, result.q], axis=1)
    Vf = np.concatenate([bt, result.v], axis=1)
    every = max(1, len(result.t) // 4000)
    mom = arm.momentum(Qf[::every], Vf[::every])
    com = arm.com(Qf[::every])
    quat = np.abs(np.linalg.norm(bp[:, 3:], axis=1) - 1.0)
    att = arm.base_attitude_angle(Qf[::every], bp[0])
    return {"max_linear_momentum": float(np.abs(mom[:, :3]).max()),
            "max_angular_momentum": float(np.abs(mom[:, 3:]).max()),
            "max_com_drift": float(np.abs(com - com[0]).max()),
            "max_quaternion_norm_error": float(quat.max()),
            "max_base_rotation_rad": float(np.max(att)),
            "max_base_travel_m": float(np.abs(bp[:, :3] - bp[0, :3]).max()),
            "samples_checked": int(len(mom))}


def tracking(m: dict) -> dict:
    faults = m["faults"]
    return {"steady": max(m["steady_max_error"]) if m["steady_max_error"] else None,
            "peak": [f["peak_error"] for f in faults], "recovery": [f["recovery_time"] for f in faults],
            "recovery_relative": [f["recovery_time_relative"] for f in faults],
            "k_settle": [f["k_hat_settle_time"] for f in faults], "diverged": m["diverged"],
            "tv": m["torque_total_variation"]}


def check(t: dict, bounds: dict, rec_key: str) -> list[str]:
    missed = []
    if t["diverged"]:
        missed.append("diverged")
    if t["steady"] is None or t["steady"] > bounds["steady"]:
        missed.append(f"steady {t['steady']}")
    missed += [f"peak {p:.3g}" for p in t["peak"] if p is None or p > bounds["peak"]]
    missed += [f"recovery {r}" for r in t[rec_key] if r is None or r > bounds["recovery"]]
    if "k_settle" in bounds:
        missed += [f"k-hat settle {k}" for k in t["k_settle"] if k is None or k > bounds["k_settle"]]
    return missed


def _changes(duration: float) -> dict:
    """The run's length; shorter runs (for a quick look) move the faults to 5/8 and 3/4 of it."""
    ch: dict = {"duration": duration}
    if duration < 40.0:
        ch["faults"] = [{"type": "loss", "joint": 1, "onset": 0.625 * duration, "factor": 0.5},
                        {"type": "loss", "joint": 0, "onset": 0.75 * duration, "factor": 0.6}]
    return ch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/space", help="folder for space.md / space.json")
    ap.add_argument("--duration", type=float, default=40.0, help="s (default 40)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    out: dict = {}
    lines = []
    for name, bounds, rec in (("space-paper-fault", TRACKING, "recovery"),
                              ("space-paper-realistic", REALISTIC, "recovery_relative")):
        sc = builtin_scenario(name, **_changes(a.duration))
        plant, _, _ = sc.build()
        r = sc.run()
        t, ph = tracking(r.metrics), physics(r, plant)
        missed = check(t, bounds, rec)
        out[name] = {"tracking": t, "physics": ph, "missed": missed}
        lines.append(f"{name}: steady max |e| {t['steady']:.2e} rad, fault peaks "
                     f"{' / '.join(f'{p:.2e}' for p in t['peak'])} rad, back ({rec.replace('_', ' ')}) "
                     f"{' / '.join('never' if x is None else f'{x:.2f}' for x in t[rec])} s, k-hat within 5 % "
                     f"{' / '.join('never' if x is None else f'{x:.2f}' for x in t['k_settle'])} s, TV "
                     f"{t['tv'][0]:.1f} / {t['tv'][1]:.1f} N·m/s: targets "
                     f"{'met' if not missed else 'MISSED: ' + '; '.join(missed)}")
        lines.append(f"  physics: |L| <= {ph['max_linear_momentum']:.1e} N·s, |K| <= {ph['max_angular_momentum']:.1e} "
                     f"N·m·s, COM drift <= {ph['max_com_drift']:.1e} m, | |quat| - 1 | <= "
                     f"{ph['max_quaternion_norm_error']:.1e}; base turned up to {ph['max_base_rotation_rad']:.3f} rad "
                     f"and moved {ph['max_base_travel_m']:.3f} m ({ph['samples_checked']} samples)")
        ok = ph["max_linear_momentum"] <= 1e-8 and ph["max_angular_momentum"] <= 1e-8 \
            and ph["max_com_drift"] <= 1e-8 and ph["max_quaternion_norm_error"] <= 1e-12
        lines.append(f"  physics targets (1e-8 N·s, N·m·s, m; 1e-12): {'met' if ok else 'MISSED'}")
        print("\n".join(lines[-3:]), flush=True)
    lines.append("")
    lines.append("| base mass (kg) | largest base rotation (rad) | base travel (m) | steady max \\|e\\| (rad) | "
                 "fault peaks (rad) |")
    lines.append("|---|---|---|---|---|")
    for mass in (5.0, 50.0, 500.0):
        sc = builtin_scenario("space-paper-fault", **_changes(a.duration), **{"arm.base_mass": mass,
                                                                                "arm.base_inertia": [mass / 6.0] * 3})
        plant, _, _ = sc.build()
        r = sc.run()
        ph, t = physics(r, plant), tracking(r.metrics)
        out[f"mass {mass:g}"] = {"tracking": t, "physics": ph}
        lines.append(f"| {mass:g} | {ph['max_base_rotation_rad']:.3f} | {ph['max_base_travel_m']:.3f} | "
                     f"{'–' if t['steady'] is None else format(t['steady'], '.2e')} | "
                     f"{' / '.join(f'{p:.2e}' for p in t['peak'])} |")
        print(lines[-1], flush=True)
    # a UR5 on a floating base through a faulted task
    ur5 = builtin_scenario("ur5-fault")
    spec = dict(ur5.spec, name="ur5-space-fault")
    spec["arm"] = {**spec["arm"], "base": "free-floating", "base_mass": 100.0, "base_inertia": [100 * 0.36 / 6] * 3}
    from dsmc_pin.scenarios import Scenario

    sc = Scenario(spec)
    plant, _, _ = sc.build()
    r = sc.run()
    t, ph = tracking(r.metrics), physics(r, plant)
    out["ur5-space-fault"] = {"tracking": t, "physics": ph}
    lines.append("")
    lines.append(f"ur5-space-fault (UR5 on a 100 kg base, 10 s, losses on shoulder_lift and elbow, a wrist bias): "
                 f"steady {t['steady']:.2e} rad, peaks {' / '.join(f'{p:.2e}' for p in t['peak'])} rad, "
                 f"|L| <= {ph['max_linear_momentum']:.1e}, |K| <= {ph['max_angular_momentum']:.1e}, "
                 f"COM drift {ph['max_com_drift']:.1e} m, base turned {ph['max_base_rotation_rad']:.3f} rad, "
                 f"diverged {t['diverged']}")
    print(lines[-1])
    lines.append(f"\ncomputed in {time.perf_counter() - t0:.0f} s")
    text = "\n".join(lines) + "\n"
    atomic_write_text(Path(a.out) / "space.md", text)
    atomic_write_text(Path(a.out) / "space.json", json.dumps(out, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
