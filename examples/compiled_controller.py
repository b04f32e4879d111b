"""Writing a compiled controller: computed-torque PD whose arithmetic is a numba kernel.

The law, per joint, with e = q − q_d (rad) and poles (−20, −20) rad/s by default:

    a = q̈_d − K_d ė − K_p e   (rad/s², the kernel),     u = M(q) a + C(q, q̇) q̇ + G(q)   (N·m, RNEA)

The per-period arithmetic is a ``@kernel`` function (``dsmc_pin.jit``: numba, cached on
disk, IEEE arithmetic) with explicit loops over the (B, n) arrays, B scenarios of a batch
(B = 1 for one run) and n joints; the dynamics stay Pinocchio's (``self.arm.rnea_batch``).
The class is what ``examples/my_controller.py`` shows for a plain-numpy controller:
importing this file (as ``compiled_controller``) registers the name "compiled-ctc-pd",
usable wherever a controller is named.  The first call compiles the kernel (about a
second) and caches it; later runs and processes load it from the cache.

    python examples/compiled_controller.py --duration 4

runs it on the paper arm (paper reference and disturbance, q(0) = (0.5, 0) rad) and
prints the final tracking error.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

if __name__ == "__main__":
    # numba's disk cache ties a compiled kernel to the name of its module (it imports that
    # module again when it loads the kernel), so a file that is run as a script
    # ("__main__") and also imported by name must compile its kernels under one name: run
    # as a script, this file imports itself as ``compiled_controller`` and runs that.
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from compiled_controller import main

    main(sys.argv[1:])
    sys.exit(0)

import numpy as np  # noqa: E402

from dsmc_pin.controllers import Controller, ControllerParams, StepOutput, gain, register_controller  # noqa: E402
from dsmc_pin.controllers.base import joint_constant  # noqa: E402
from dsmc_pin.jit import kernel  # noqa: E402


@kernel
def pd_acceleration(q, v, qd, vd, ad, kp, kd):
    """(a, e): a = q̈_d − K_d (q̇ − q̇_d) − K_p e and e = q − q_d, all (B, n)."""
    a, e = np.empty_like(q), np.empty_like(q)
    for i in range(q.shape[0]):
        for j in range(q.shape[1]):
            e[i, j] = q[i, j] - qd[i, j]
            a[i, j] = ad[i, j] - kd[i, j] * (v[i, j] - vd[i, j]) - kp[i, j] * e[i, j]
    return a, e


@dataclass(frozen=True)
class CompiledPDParams(ControllerParams):
    kp: float = gain(400.0, ">0")   # K_p, 1/s²   (s² + K_d s + K_p = (s + 20)²)
    kd: float = gain(40.0, ">0")    # K_d, 1/s


@register_controller
class CompiledPD(Controller):
    name = "compiled-ctc-pd"
    Params = CompiledPDParams

    def initial_state(self, q0, v0, period):    # per-run constants: the gains as (B, n) arrays
        B = q0.shape[0]
        return joint_constant(self.params.kp, B, self.n), joint_constant(self.params.kd, B, self.n)

    def step(self, state, t, q, v, ref):        # q, v and ref = (q_d, q̇_d, q̈_d): (B, n)
        a, e = pd_acceleration(q, v, *ref, *state)
        return StepOutput(self.arm.rnea_batch(q, v, a), state, {"e": e})


def main(argv: list[str] | None = None) -> dict:
    from dsmc_pin import Arm
    from dsmc_pin.disturbances import paper_disturbance
    from dsmc_pin.references import paper_reference
    from dsmc_pin.simulation import simulate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0, help="simulated time, s (default 4)")
    args = parser.parse_args(argv)
    arm = Arm.paper()
    ctrl = CompiledPD(arm)
    w = time.perf_counter()
    r = simulate(arm, ctrl, paper_reference(), q0=[0.5, 0.0], disturbance=paper_disturbance(),
                 duration=args.duration, dt=1e-3)
    wall = time.perf_counter() - w
    e = np.abs(r.error)
    last = float(e[r.t >= r.t[-1] - 1.0].max())
    print(f"compiled-ctc-pd on the paper arm, {args.duration:g} s: final |e| = {e[-1].max():.3e} rad, "
          f"max |e| over the last second = {last:.3e} rad, diverged = {r.diverged}, "
          f"wall {wall:.2f} s (first call: includes compiling or loading the kernel)")
    return {"result": r, "final_error": float(e[-1].max()), "last_second_error": last}
