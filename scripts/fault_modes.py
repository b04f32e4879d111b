"""The paper's three fault modes, diagnosed and accommodated, against the project's
targets, with the ``paper-realistic`` sensors and limits (40 s, dt = 1 ms, RK4, the
paper's reference and disturbance, the diagnosis stage and the accommodation on).

* total loss (free swing) on joint2 at 10 s  (built-in ``paper-free-swing``)
* joint1 locked at 20 s                      (``paper-locked``)
* joint1 stuck at 30 N·m at 20 s             (``paper-stuck``)
* the paper's partial losses                 (``paper-realistic`` + diagnosis)
* false alarms: 20 seeded fault-free runs, and the same with the controller's model
  10 % heavier and 10 % lighter (60 runs, three batches)

    python scripts/fault_modes.py --out results/fault_modes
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
from dsmc_pin.simulation import simulate_batch


def at_limit(r, joint: int, limit: float) -> np.ndarray:
    """Samples at which the joint's command is at its limit (plain, no hold)."""
    return np.abs(r.tau_cmd[:, joint]) >= limit - 1e-9


def after_limit(sat: np.ndarray, dt: float, hold: float = 0.5) -> np.ndarray:
    """Samples within ``hold`` s after the command was last at its limit.

    The hold reads the error the limit leaves behind: after a saturated stretch the
    joint is off its reference and takes a while to return, at full authority. It is
    reported beside the plain shares, never in place of them (issue 22 item 22)."""
    w = max(1, int(round(hold / dt)))
    return np.convolve(sat.astype(float), np.ones(w), mode="full")[:len(sat)] > 0


def fmt(x, spec=".3g"):
    return "never" if x is None else format(x, spec)


def free_swing(lines, out):
    r = builtin_scenario("paper-free-swing").run()
    m, f = r.metrics, r.metrics["faults"][0]
    e1 = np.abs(r.q[:, 0] - r.q_ref[:, 0])
    onset = f["onset"]
    win = (r.t >= onset) & (r.t < onset + 3.0)
    after = r.t >= onset + 3.0
    sat = at_limit(r, 0, 150.0)
    held = after_limit(sat, r.t[1] - r.t[0])
    ok = e1 <= 5e-3
    share_ok = float(np.mean(ok[after]))
    res = {"detected_after": None if f["detected_at"] is None else f["detected_at"] - onset,
           "classified_after": None if f["classified_at"] is None else f["classified_at"] - onset,
           "isolated": f["isolated_joint_name"], "classified_as": f["classified_as"],
           "peak_e1_3s": float(e1[win].max()), "share_within_5e-3": share_ok,
           # plain shares, each sample counted once
           "share_at_limit": float(np.mean(sat[after])),
           "share_beyond_at_limit": float(np.mean((~ok & sat)[after])),
           "share_beyond_not_at_limit": float(np.mean((~ok & ~sat)[after])),
           # of the last: within 0.5 s after the command left its limit
           "share_beyond_within_0.5s_after_limit": float(np.mean((~ok & ~sat & held)[after])),
           "max_applied_u1": float(np.abs(r.tau_applied[after, 0]).max()),
           "max_v2": float(np.abs(r.v[:, 1]).max()), "outcome": m["outcome"], "diverged": m["diverged"]}
    met = (res["detected_after"] is not None and res["detected_after"] <= 0.3 and res["isolated"] == "joint2"
           and res["peak_e1_3s"] <= 0.05 and share_ok >= 0.8 and res["max_applied_u1"] <= 150.0 + 1e-9
           and not m["diverged"])
    lines.append(f"| total loss on joint2 at 10 s | detected {fmt(res['detected_after'])} s, classified "
                 f"{res['classified_as']} after {fmt(res['classified_after'])} s, isolated {res['isolated']}; "
                 f"joint1 peak {res['peak_e1_3s']:.3g} rad in the 3 s after; afterwards |e1| <= 5e-3 rad "
                 f"{100 * share_ok:.1f} % of the time; the command at its limit "
                 f"{100 * res['share_at_limit']:.1f} %; beyond 5e-3 at the limit "
                 f"{100 * res['share_beyond_at_limit']:.1f} % and not at it "
                 f"{100 * res['share_beyond_not_at_limit']:.1f} % (of which "
                 f"{100 * res['share_beyond_within_0.5s_after_limit']:.1f} % within 0.5 s after the limit); "
                 f"max applied |u1| {res['max_applied_u1']:.1f} N·m; "
                 f"passive link up to {res['max_v2']:.1f} rad/s; outcome {res['outcome']} | "
                 f"{'met' if met else 'missed'} |")
    out["free_swing"] = res


def locked(lines, out):
    r = builtin_scenario("paper-locked").run()
    m, f = r.metrics, r.metrics["faults"][0]
    e2 = np.abs(r.q[:, 1] - r.q_ref[:, 1])
    onset = f["onset"]
    late = r.t >= onset + 3.0
    res = {"detected_after": None if f["detected_at"] is None else f["detected_at"] - onset,
           "classified_as": f["classified_as"], "classified_after": None if f["classified_at"] is None
           else f["classified_at"] - onset, "e2_from_3s": float(e2[late].max()),
           "peak_e2": float(e2[r.t >= onset].max()), "outcome": m["outcome"]}
    met = res["detected_after"] is not None and res["detected_after"] <= 0.3 and res["e2_from_3s"] <= 5e-3
    lines.append(f"| joint1 locked at 20 s | detected {fmt(res['detected_after'])} s, classified "
                 f"{res['classified_as']} after {fmt(res['classified_after'])} s; joint2 peak {res['peak_e2']:.3g} "
                 f"rad, max {res['e2_from_3s']:.2e} rad from 3 s after the onset; outcome {res['outcome']} | "
                 f"{'met' if met else 'missed'} |")
    out["locked"] = res


def stuck(lines, out):
    r = builtin_scenario("paper-stuck").run()
    m, f = r.metrics, r.metrics["faults"][0]
    onset = f["onset"]
    det = f["detected_at"]
    e2 = np.abs(r.q[:, 1] - r.q_ref[:, 1])
    w = (r.t >= onset) & (r.t < (det if det is not None else onset) + 2.0)
    ev = [e for e in m.get("diagnosis_events", []) if e["joint"] == f["joint"] and e["detected_at"] == det]
    res = {"detected_after": None if det is None else det - onset, "classified_as": f["classified_as"],
           "classified_after": None if f["classified_at"] is None else f["classified_at"] - onset,
           "final_class": ev[0]["final_class"] if ev else None,
           "reclassified": ev[0]["reclassified"] if ev else None,
           "e2_2s_after_detection": float(e2[w].max()) if w.any() else None,
           "outcome": m["outcome"], "diverged": m["diverged"], "diverged_time": m["diverged_time"],
           "diverged_reason": m["diverged_reason"], "max_q1": float(np.abs(r.q[:, 0]).max()),
           "nan_in_results": bool(not np.all(np.isfinite(r.q)))}
    classified = (res["classified_as"] == "stuck" and res["classified_after"] is not None
                  and res["classified_after"] <= 0.3 and res["final_class"] == "stuck")
    met = (res["detected_after"] is not None and res["detected_after"] <= 0.3 and classified
           and res["e2_2s_after_detection"] is not None and res["e2_2s_after_detection"] <= 0.05
           and not res["nan_in_results"])
    when = ('after ' + fmt(res['classified_after']) + ' s, kept to the end' if classified
            else 'after ' + fmt(res['classified_after']) + ' s, final class ' + str(res['final_class'])
            if res['classified_after'] is not None
            else 'not decided: the command sits at its limit, so a stuck torque and a loss look alike')
    then = ('a runaway: ' + str(res['diverged_reason']) + ' at ' + fmt(res['diverged_time']) + ' s'
            if res['diverged'] else 'outcome ' + res['outcome'])
    lines.append(f"| joint1 stuck at 30 N·m at 20 s | detected {fmt(res['detected_after'])} s, classified "
                 f"{res['classified_as']} ({when}); "
                 f"joint2 max {fmt(res['e2_2s_after_detection'])} rad for 2 s after detection; then "
                 f"{then} "
                 f"(30 N·m exceeds gravity past q1 ≈ 0.77 rad: no controller of joint2 can hold it; a brake would "
                 f"make it the locked case); no NaN in the results | {'met' if met else 'missed'} |")
    out["stuck"] = res


def partial(lines, out):
    sc = builtin_scenario("paper-realistic", **{"diagnosis": {"enabled": True, "accommodate": True}})
    r = sc.run()
    m = r.metrics
    cls = [f["classified_as"] for f in m["faults"]]
    res = {"classified_as": cls, "lost_joints": m["lost_joints"], "false_alarms": m["false_alarms"],
           "steady": max(m["steady_max_error"]), "peaks": [f["peak_error"] for f in m["faults"]],
           "k_settle": [f["k_hat_settle_time"] for f in m["faults"]],
           "detected_after": [None if f["detected_at"] is None else f["detected_at"] - f["onset"]
                              for f in m["faults"]]}
    met = (cls == ["partial_loss", "partial_loss"] and not m["lost_joints"] and res["steady"] <= 1e-3
           and max(res["peaks"]) <= 0.015 and all(k is not None and k <= 0.5 for k in res["k_settle"]))
    lines.append(f"| paper-fault partial losses | classified {' / '.join(map(str, cls))}, detected after "
                 f"{' / '.join(fmt(d) for d in res['detected_after'])} s, no reconfiguration "
                 f"(lost joints {res['lost_joints']}), false alarms {res['false_alarms']}; steady "
                 f"{res['steady']:.2e} rad, peaks {' / '.join(f'{p:.3g}' for p in res['peaks'])} rad, k̂ within 5 % "
                 f"after {' / '.join(fmt(k, '.2f') for k in res['k_settle'])} s | {'met' if met else 'missed'} |")
    out["partial"] = res


def false_alarms(lines, out, n_seeds: int):
    counts = {}
    for label, scale in (("no mass error", None), ("model +10 % mass", 1.1), ("model -10 % mass", 0.9)):
        changes = {"diagnosis": {"enabled": True}, "faults": []}
        if scale is not None:
            changes["controller_arm"] = {"mass_scale": scale}
        cases, plant = [], None
        for s in range(n_seeds):
            plant, case, opts = builtin_scenario("paper-realistic", seed=s, **changes).build(record=False)
            cases.append(case)
        outs = simulate_batch(plant, cases, opts)
        counts[label] = {"runs": n_seeds, "false_alarms": int(sum(o.metrics["false_alarms"] for o in outs)),
                         "diverged": int(sum(o.diverged for o in outs)),
                         "times": [t for o in outs for t in o.metrics["false_alarm_times"]][:10]}
    total = sum(c["false_alarms"] for c in counts.values())
    lines.append(f"| {n_seeds} seeded fault-free runs each: no mass error / model +10 % / −10 % | false alarms "
                 f"{' / '.join(str(c['false_alarms']) for c in counts.values())} | "
                 f"{'met' if total == 0 else 'missed'} |")
    out["false_alarms"] = counts


CASES = {"free_swing": free_swing, "locked": locked, "stuck": stuck, "partial": partial, "false_alarms": None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/fault_modes", help="folder for fault_modes.md / .json")
    ap.add_argument("--seeds", type=int, default=20, help="fault-free runs per mass case (default 20)")
    ap.add_argument("--cases", default=",".join(CASES),
                    help=f"comma-separated subset of {', '.join(CASES)} (default: all)")
    a = ap.parse_args(argv)
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    bad = sorted(set(cases) - set(CASES))
    if bad or not cases:
        ap.error(f"--cases: unknown {bad or cases!r}; allowed: {', '.join(CASES)}")
    if a.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {a.seeds}")
    t0 = time.perf_counter()
    lines = ["| fault | measured | targets |", "|---|---|---|"]
    out: dict = {}
    for name in cases:
        if name == "false_alarms":
            false_alarms(lines, out, a.seeds)
        else:
            CASES[name](lines, out)
        print(lines[-1], flush=True)
    # markdown: a | inside a cell's text (|e1|) must be escaped
    lines = [ln if i < 2 else " | ".join([ln.split(" | ")[0], *(c.replace("|", "\\|") for c in ln.split(" | ")[1:-1]),
                                          ln.split(" | ")[-1]]) for i, ln in enumerate(lines)]
    text = "\n".join(lines) + f"\n\nComputed in {time.perf_counter() - t0:.0f} s.\n"
    atomic_write_text(Path(a.out) / "fault_modes.md", text)
    atomic_write_text(Path(a.out) / "fault_modes.json", json.dumps(out, indent=1, default=float) + "\n")
    print("\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
