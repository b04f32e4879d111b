"""Which of the generalisation benchmark's sensor faults one period's evidence can show.

Issue 19 asks ``dsmc+diag`` to classify >= 90 % of the sensor faults as sensor faults.
The benchmark draws their sizes freely, and some are below what the sensor check
(``dsmc_pin/sensor_check.py``) can tell from an actuator fault or from the encoder itself:

* **encoder bias** (a step of the reading by b): told from a torque by a jump of the
  observer's innovation beyond what any torque can do in one period, a_max T² (a_max:
  the largest acceleration a change of the delivered torques of at most two joints can
  cause, ``dsmc_pin.engine.sensor_facts``; T the control period).  A step below it is,
  in that period, what a fault of the actuators could also have done;
* **noise burst** (white noise of std s added to the reading): under an encoder count Δ
  larger than s the quantiser returns mostly the same counts, and the burst is hardly
  in the reading; taken here as visible when s > Δ;
* **frozen encoder**: told from a locked joint (which also reads a constant) only when
  a constant reading is implausible: the encoder's own white noise >= Δ/4, or a measured
  velocity that says the joint moves.

For each sensor-fault sample of a finished campaign folder it rebuilds the scenario
from the campaign file (joined on the scenario key), computes that criterion, and
prints, per type, the share classified among the visible and among the others, by two
counts: the first class of an event (``scripts/generalisation.py``'s count, the one in
the targets table) and any class an event took (its later reclassifications and final
class included).

    python scripts/sensor_faults.py campaigns/generalisation-diag.toml results/generalisation-diag
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from generalisation import SENSOR_FAULTS, classified_sensor  # noqa: E402

from dsmc_pin.campaigns.spec import load_campaign  # noqa: E402
from dsmc_pin.campaigns.store import read_results  # noqa: E402
from dsmc_pin.cases import prepare_cases  # noqa: E402
from dsmc_pin.controllers.base import joint_constant  # noqa: E402
from dsmc_pin.engine import sensor_facts  # noqa: E402

A_DIAG = "dsmc+diag"
SENSOR_CLASSES = ("encoder", "velocity", "sensor_suspect")


def any_class_sensor(m: dict) -> bool:
    """A sensor-fault class among any class an event took (first, later, final)."""
    for ev in m.get("diagnosis_events") or []:
        names = [ev.get("classified_as"), ev.get("final_class")] + [c for _, c in ev.get("reclassified") or []]
        if any(str(c).startswith(SENSOR_CLASSES) for c in names if c):
            return True
    return False


def visible(planned, kind: str) -> tuple[bool, str]:
    """Whether one period's evidence can show this sensor fault (module doc), and why."""
    plant, case, opts = planned.scenario.build()
    case = prepare_cases(plant, [case], opts)[0]      # as the engine sees it (the controller told the limits)
    fault = next(f for f in case.faults if f.kind == kind)
    j = fault.joint if isinstance(fault.joint, int) else plant.joint_names.index(fault.joint)
    s = case.sensors
    count = 2.0 * np.pi / float(np.broadcast_to(np.asarray(s.counts_per_rev, dtype=float), (plant.n,))[j]) \
        if s.counts_per_rev is not None else 0.0
    if kind == "encoder_bias":
        u_max = joint_constant(getattr(case.controller.params, "u_max", np.inf), 1, plant.n)
        T = opts.control_dt or opts.dt
        bound = float(sensor_facts([case], plant.n, u_max)["a_max"][0, j]) * T * T
        return abs(fault.offset) > bound, f"step {abs(fault.offset):.3g} vs a_max T² {bound:.3g} rad"
    if kind == "encoder_noise":
        return fault.std > count, f"s {fault.std:.2g} vs Δ {count:.2g} rad"
    q_white = float(np.broadcast_to(np.asarray(s.q_std, dtype=float), (plant.n,))[j])
    ok = s.velocity == "measured" or q_white >= 0.25 * count
    return ok, f"σ {q_white:.2g} vs Δ/4 {0.25 * count:.2g} rad, velocity {s.velocity}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    campaign, store = load_campaign(argv[0]), Path(argv[1])
    runs = read_results(store)
    planned = {p.key: p for p in campaign.scenarios() if p.params.get("controller") == A_DIAG
               and p.params.get("fault.type") in SENSOR_FAULTS}
    missing = [k for k in planned if k not in runs]
    if missing:
        print(f"{len(missing)} of the campaign's {len(planned)} diagnosed sensor-fault scenarios are not in {store} "
              "(another campaign file, or not finished)", file=sys.stderr)
        return 2
    table: dict = {}
    lines = []
    for key, p in sorted(planned.items(), key=lambda kv: kv[1].sample):
        kind = p.params["fault.type"]
        m = runs[key].get("metrics") or {}
        seen, why = visible(p, kind)
        first, anyc = classified_sensor(m), any_class_sensor(m)
        cell = table.setdefault((kind, seen), [0, 0, 0])
        cell[0] += 1
        cell[1] += first
        cell[2] += anyc
        lines.append(f"| {p.sample} | {p.params.get('arm')} | {kind} | {why} | {'yes' if seen else 'no'} | "
                     f"{'yes' if first else 'no'} | {'yes' if anyc else 'no'} |")
    print(f"Sensor faults of `{store.name}` (dsmc+diag), by whether one period's evidence can show them "
          "(scripts/sensor_faults.py):\n")
    print("| fault | visible | samples | classified (first class) | classified (any class) |")
    print("|---|---|---|---|---|")
    for kind in SENSOR_FAULTS:
        for seen in (True, False):
            if (kind, seen) in table:
                n, a, b = table[(kind, seen)]
                print(f"| {kind} | {'yes' if seen else 'no'} | {n} | {a}/{n} | {b}/{n} |")
    tot = [sum(c[i] for (_, s), c in table.items() if s) for i in range(3)]
    print(f"| all visible | yes | {tot[0]} | {tot[1]}/{tot[0]} | {tot[2]}/{tot[0]} |")
    print("\n| sample | arm | fault | criterion | visible | first class | any class |\n|---|---|---|---|---|---|---|")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
