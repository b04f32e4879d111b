"""A replay: a short faulty run of the paper's arm exported as one self-contained HTML file.

Simulate first, look afterwards: the run is finished and saved before the replay is
built.  The page (``replay.html``) opens from disk in any WebGL browser, offline: the
arm at the recorded q(t), a translucent ghost at the reference q_d(t), both
end-effector paths, and the faulted link turning red while its fault is active
(docs/replay.md).  ``export_html`` also takes the saved ``result.npz`` (the arm is
rebuilt from what the result records), or a list of results to show side by side.
The live variant, ``dsmc_pin.viz.replay_live(result)``, serves the same scene on
127.0.0.1.

    python examples/replay_html.py --out out/replay
"""

from __future__ import annotations

import argparse
import sys

from dsmc_pin import Arm
from dsmc_pin.atomic import check_output_dir
from dsmc_pin.controllers import make_controller
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.faults import LossOfEffectiveness
from dsmc_pin.metrics import MetricsConfig
from dsmc_pin.references import paper_reference
from dsmc_pin.simulation import simulate
from dsmc_pin.viz import export_html


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/replay", help="output folder (default out/replay)")
    parser.add_argument("--fps", type=float, default=30.0, help="replay frames per simulated second (default 30)")
    args = parser.parse_args(argv)
    out = check_output_dir(args.out)

    arm = Arm.paper()
    result = simulate(arm, make_controller("dsmc", arm), paper_reference(), q0=[0.5, 0.0],
                      faults=[LossOfEffectiveness(1, 1.0, factor=0.5)],     # joint2 keeps half from 1 s
                      disturbance=paper_disturbance(), duration=2.0, dt=1e-3,
                      metrics=MetricsConfig(steady_from=0.5))
    saved = result.save(out / "result.npz")
    page = export_html(saved, out / "replay.html", fps=args.fps,
                       title="adaptive DSMC, paper arm: joint2 at k = 0.5 from 1 s")
    print(f"{saved} ({saved.stat().st_size / 1e3:.0f} kB) -> {page} ({page.stat().st_size / 1e6:.2f} MB, "
          f"{args.fps:g} frames per simulated second); open it in a browser")
    return {"result": result, "npz": saved, "html": page}


if __name__ == "__main__":
    main(sys.argv[1:])
