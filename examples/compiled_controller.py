"""Writing a compiled controller: computed-torque PD that runs inside the compiled loop.

The law, per joint, with e = q − q_d (rad) and poles (−20, −20) rad/s by default:

    a = q̈_d − K_d ė − K_p e   (rad/s²),     u = M(q) a + C(q, q̇) q̇ + G(q) = RNEA(q, q̇, a)   (N·m)

A :class:`~dsmc_pin.controllers.base.CompiledController` is a validated parameter set,
a ``bind`` that makes its constants and state (arrays with one row per scenario), and
one row kernel (``@kernel``, ``dsmc_pin.jit``: numba, cached on disk, IEEE arithmetic)
for scenario b of a batch: it reads the measurement and the reference from the loop's
bus (rows QM, VM, QD, VD, AD of :mod:`dsmc_pin.bus`), writes its torque into row TAU and
its diagnostics into D[:, b], and calls Pinocchio through :mod:`dsmc_pin.dynamics`
(``rnea(dyn, c, q, v, a, out)``).  The whole closed loop then runs compiled (no Python
between periods), alone or in a batch on several threads.  A kernel allocates nothing:
its scratch (here the acceleration) is a row of an array it was bound with.

Importing this file (as ``compiled_controller``) registers the name "compiled-ctc-pd",
usable wherever a controller is named.  The first run compiles the loop with it (some
seconds) and caches it; later runs and processes load it from the cache.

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

from typing import NamedTuple  # noqa: E402

import numpy as np  # noqa: E402

from dsmc_pin import bus  # noqa: E402
from dsmc_pin.controllers import ControllerParams, gain, register_controller  # noqa: E402
from dsmc_pin.controllers.base import Bound, CompiledController, joint_constant  # noqa: E402
from dsmc_pin.dynamics import rnea  # noqa: E402
from dsmc_pin.jit import kernel  # noqa: E402


@dataclass(frozen=True)
class CompiledPDParams(ControllerParams):
    kp: float = gain(400.0, ">0")   # K_p, 1/s²   (s² + K_d s + K_p = (s + 20)²)
    kd: float = gain(40.0, ">0")    # K_d, 1/s


class Gains(NamedTuple):            # per-run constants, (B, n), and the acceleration's scratch
    kp: np.ndarray
    kd: np.ndarray
    acc: np.ndarray


@kernel
def pd_step(b, c, t, P, S, D, buf, codes, dyn):
    for i in range(buf.shape[2]):
        e = buf[bus.QM, b, i] - buf[bus.QD, b, i]
        P.acc[b, i] = buf[bus.AD, b, i] - P.kd[b, i] * (buf[bus.VM, b, i] - buf[bus.VD, b, i]) - P.kp[b, i] * e
        D[0, b, i] = e
    rnea(dyn, c, buf[bus.QM, b], buf[bus.VM, b], P.acc[b], buf[bus.TAU, b])


@register_controller
class CompiledPD(CompiledController):
    name = "compiled-ctc-pd"
    Params = CompiledPDParams
    diagnostics = ("e",)
    kernel = pd_step

    def bind(self, q0, v0, period):     # q0, v0: (B, n), the first measurement
        B, n = q0.shape
        g = Gains(joint_constant(self.params.kp, B, n), joint_constant(self.params.kd, B, n), np.zeros((B, n)))
        return Bound(g, (), np.zeros((1, B, n)))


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
