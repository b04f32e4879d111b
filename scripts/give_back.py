"""A free swing that ends, given back (issue 19, docs/diagnosis.md "Probe, and give back").

The paper arm, paper-realistic sensors (17-bit encoder, 1e-5 rad noise, one period of
latency, differentiated velocity), URDF limits, the paper's reference and disturbance,
the diagnosis and accommodation on; k = 0 on joint2 from 2 s to each end time.  Prints
when joint2 is given back after the end, and joint1's largest error during the fault and
after its end (the issue: no transient larger than during the fault).  The same set-up
as ``tests/test_do_no_harm.py``.

    python scripts/give_back.py [END ...]        (default: 4.0 4.13 4.31)
"""

from __future__ import annotations

import sys

import numpy as np

from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.diagnosis import CODE_OF, DiagnosisParams
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.faults import LossOfEffectiveness
from dsmc_pin.references import paper_reference
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import simulate

LOST = [CODE_OF[c] for c in ("free_swing", "stuck", "locked")]


def main(ends: list[float]) -> int:
    arm = Arm.paper()
    print("| fault end (s) | given back after the end (s) | joint1's peak error during the fault (rad) "
          "| joint1's peak error after its end (rad) | final second, both joints (rad) |")
    print("|---|---|---|---|---|")
    for end in ends:
        r = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0],
                     faults=[LossOfEffectiveness(1, 2.0, factor=0.0, end=end)], disturbance=paper_disturbance(),
                     duration=7.0, diagnosis=DiagnosisParams(),
                     sensors=Sensors(counts_per_rev=2 ** 17, q_std=1e-5, latency=1, velocity="differentiated", seed=1),
                     actuators=Actuators(limit="urdf"))
        codes = r.sliding["fdi_code"][:, 1]
        after = np.flatnonzero(~np.isin(codes, LOST) & (r.t > end))
        back = f"{r.t[after[0]] - end:.3f}" if after.size else "never"
        e = np.abs(r.q - r.q_ref)
        during, later = e[(r.t > 2.0) & (r.t < end), 0].max(), e[r.t > end, 0].max()
        final = e[r.t >= r.t[-1] - 1.0].max(axis=0)
        print(f"| {end:g} | {back} | {during:.3g} | {later:.3g} | {final[0]:.2g} / {final[1]:.2g} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main([float(x) for x in sys.argv[1:]] or [4.0, 4.13, 4.31]))
