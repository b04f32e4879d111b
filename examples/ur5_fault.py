"""Another URDF arm: example-robot-data's UR5 under the corrected DSMC, with a fault.

The controller, faults, reference and simulator are the ones of the paper's two-link
arm; nothing changes but the arm.  Any URDF loads the same way::

    arm = Arm.from_urdf("my_arm.urdf", package_dirs=["meshes/"], locked_joints=["gripper_joint"])

Here the shoulder (``shoulder_lift_joint``) keeps half of its torque from t = 1.5 s
(loss of effectiveness, u_f = k u with k = 0.5) while all six joints track sinusoids
(0.3 rad, 1 rad/s) about a posture clear of singularities.  Writes ``result.npz`` and
``metrics.json`` into ``--out`` and prints the fault's metrics.

    python examples/ur5_fault.py --out out/ur5-fault
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from dsmc_pin import Arm
from dsmc_pin.atomic import check_output_dir
from dsmc_pin.controllers import make_controller
from dsmc_pin.faults import LossOfEffectiveness
from dsmc_pin.metrics import MetricsConfig
from dsmc_pin.references import SinusoidReference
from dsmc_pin.results import write_metrics_json
from dsmc_pin.simulation import simulate

#: Posture (rad) the reference oscillates about: shoulder lifted, elbow bent, wrist down.
POSE = np.array([0.0, -1.2, 1.2, -1.5, -1.5, 0.0])


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/ur5-fault", help="output folder (default out/ur5-fault)")
    parser.add_argument("--duration", type=float, default=3.0, help="simulated time, s (default 3)")
    args = parser.parse_args(argv)
    out = check_output_dir(args.out)

    arm = Arm.from_example_robot_data("ur5")          # 6 revolute joints, meshes from the package
    shoulder = arm.joint_names.index("shoulder_lift_joint")
    reference = SinusoidReference.make(amplitude=0.3, frequency=1.0, offset=POSE, n=arm.n)
    controller = make_controller("dsmc", arm)        # the same controller as on the paper's arm
    result = simulate(arm, controller, reference, q0=POSE,
                      faults=[LossOfEffectiveness(shoulder, 1.5, factor=0.5)],
                      duration=args.duration, dt=1e-3,
                      metrics=MetricsConfig(steady_from=0.5))   # a short run: steady window from 0.5 s

    result.save(out / "result.npz")
    write_metrics_json(out / "metrics.json", result.metrics, arm.joint_names)
    fault = result.metrics["faults"][0]
    print(f"{arm.name}: {arm.n} joints {list(arm.joint_names)}")
    print(f"fault on {arm.joint_names[shoulder]} (k = 0.5 from 1.5 s): peak |e| = {fault['peak_error']:.2e} rad, "
          f"recovery time = {fault['recovery_time']} s")
    if "k_hat" in result.estimates:
        print(f"the controller's estimate of k on {arm.joint_names[shoulder]} at the end: "
              f"{result.estimates['k_hat'][-1, shoulder]:.3f} (true 0.5)")
    print(f"max |e| over the run after 0.5 s: {np.abs(result.error[result.t >= 0.5]).max():.2e} rad; "
          f"written to {out}")
    return {"result": result, "out": out}


if __name__ == "__main__":
    main(sys.argv[1:])
