"""Using the controller written in ``examples/my_controller.py`` (PD plus gravity compensation).

``my_controller.py`` is the 15-line example of *writing* a controller; this script
*uses* it.  Importing that module registers the name ``"pd-gravity"``; from then on the
name works wherever a controller is named: here in a scenario table (the same dict a
TOML file holds) and with :func:`~dsmc_pin.controllers.make_controller`.  The paper's
arm regulates from rest at q = 0 to a constant set-point q_d = (0.5, −0.3) rad with the
example's default gains and with stiffer ones, next to the built-in DSMC.  Writes
``comparison.json`` into ``--out``.

    python examples/use_my_controller.py --out out/my-controller

From the command line, the same file is named in the environment instead of imported:
``DSMC_PIN_CONTROLLER_MODULES=examples/my_controller.py dsmc-pin simulate paper-fault
--controller pd-gravity --out out/pd``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

# The example sits beside this file; a package of yours would be imported by name (or
# declared in the entry-point group "dsmc_pin.controllers").
sys.path.insert(0, str(Path(__file__).resolve().parent))
import my_controller  # noqa: E402  (registers "pd-gravity")

from dsmc_pin import Arm  # noqa: E402
from dsmc_pin.atomic import atomic_write_text, check_output_dir  # noqa: E402
from dsmc_pin.controllers import make_controller  # noqa: E402
from dsmc_pin.references import ConstantReference  # noqa: E402
from dsmc_pin.scenarios import Scenario  # noqa: E402
from dsmc_pin.simulation import simulate  # noqa: E402

SET_POINT = [0.5, -0.3]   # rad


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/my-controller", help="output folder (default out/my-controller)")
    parser.add_argument("--duration", type=float, default=2.0, help="simulated time, s (default 2)")
    args = parser.parse_args(argv)
    out = check_output_dir(args.out)

    # 1. By name, from a scenario table (what `[controller] name = "pd-gravity"` in TOML gives).
    base = {"duration": args.duration, "dt": 1e-3, "q0": [0.0, 0.0],
            "reference": {"type": "constant", "q": SET_POINT}}
    runs = {
        "pd-gravity": Scenario({**base, "controller": {"name": "pd-gravity"}}).run(),
        "pd-gravity stiff": Scenario({**base, "controller": {"name": "pd-gravity",
                                                             "gains": {"kp": 1600.0, "kd": 120.0}}}).run(),
        "dsmc": Scenario({**base, "controller": {"name": "dsmc"}}).run(),
    }
    # 2. The same class through make_controller and simulate (gains validated on construction).
    arm = Arm.paper()
    ctrl = make_controller("pd-gravity", arm, kp=400.0, kd=60.0)
    assert isinstance(ctrl, my_controller.PDGravity)
    runs["pd-gravity (make_controller)"] = simulate(arm, ctrl, ConstantReference(np.array(SET_POINT)),
                                                    q0=[0.0, 0.0], duration=args.duration, dt=1e-3)

    report = {}
    for name, r in runs.items():
        e = np.abs(r.error)
        report[name] = {"final_error": e[-1].tolist(), "max_error_last_0.5s": float(e[r.t >= r.t[-1] - 0.5].max()),
                        "max_abs_torque": float(np.abs(r.tau_cmd).max()), "diverged": r.diverged}
        print(f"{name:30s} final |e| = {e[-1].max():.2e} rad, max |u| = {np.abs(r.tau_cmd).max():6.1f} N·m")
    atomic_write_text(out / "comparison.json", json.dumps(report, indent=2) + "\n")
    return {"runs": runs, "report": report, "out": out}


if __name__ == "__main__":
    main(sys.argv[1:])
