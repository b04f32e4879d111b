"""Issue 19, "never diverges where ctc-pid does not", for readings that jump: a frozen
encoder that resumes steps the reading by what the joint moved meanwhile (13 rad on a
UR5 of the generalisation benchmark).  Before the observer restarted at such a reading
(DSMCParams.observer_reset), the kinematic observer turned the step into a velocity, the
model's velocity terms (h ∝ q̂̇²) into an acceleration through the saturation correction,
and the command grew from 1e3 to 1e290 N·m in 20 ms (non-finite at 6.71 s, ctc-pid
finite); on the paper's arm two of six frozen-encoder runs diverged.  The cases are
measured, not tuned: the ctc-pid figures are computed in the test."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.faults import FrozenEncoder
from dsmc_pin.references import paper_reference
from dsmc_pin.scenarios import load_scenario
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import simulate


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def _run(arm, controller, velocity, joint, onset, end, duration):
    s = Sensors(counts_per_rev=2 ** 17, q_std=1e-5, latency=2, velocity=velocity,
                v_std=1e-3 if velocity == "measured" else 0.0, seed=1)
    return simulate(arm, make_controller(controller, arm), paper_reference(), [0.5, 0.0],
                    faults=[FrozenEncoder(joint, onset, end=end)], disturbance=paper_disturbance(),
                    duration=duration, sensors=s, actuators=Actuators(limit="urdf"))


def _final(r, since):
    late = r.t >= since
    return float(np.abs(r.q - r.q_ref)[late].max())


@pytest.mark.parametrize("joint", ["joint1", "joint2"])
def test_a_long_freeze_that_resumes_does_not_diverge(arm, joint):
    """3 s frozen with a differentiated velocity (the controller drives the joint round
    while it reads still; both controllers fail, neither may diverge)."""
    r = _run(arm, "dsmc", "differentiated", joint, 3.0, 6.0, 8.0)
    assert not r.diverged
    assert np.isfinite(r.tau_cmd).all()


@pytest.mark.parametrize("velocity", ["differentiated", "measured"])
def test_a_short_freeze_recovers_as_ctc_pid_does(arm, velocity):
    """0.5 s frozen on joint1: after the reading resumes (a jump of about 3 rad) the final
    second is within the benchmark's do-no-harm rule, max(1.5x ctc-pid's, 0.01 rad).  A
    restart that kept the predicted velocity on every later period re-learnt nothing
    (11.5 rad with a differentiated velocity): the second period of a restart takes the
    readings' difference."""
    d = _final(_run(arm, "dsmc", velocity, "joint1", 3.0, 3.5, 5.0), 4.0)
    p = _final(_run(arm, "ctc-pid", velocity, "joint1", 3.0, 3.5, 5.0), 4.0)
    assert d <= max(1.5 * p, 0.01), (d, p)


UR5_CASE = """
duration = 10.0
dt = 0.001
control_dt = 0.001
actuators = {limit = "urdf"}
controller_arm = {friction = {}, mass_error = 0.15, mass_error_seed = 2}
arm = {kind = "example-robot-data", name = "ur5"}
q0 = [0.0, -1.2, 1.2, -1.5, -1.5, 0.0]
[reference]
type = "sinusoid"
amplitude = [0.4, 0.3, 0.3, 0.4, 0.4, 0.5]
frequency = [1.0, 1.2, 1.4, 1.6, 1.8, 2.0]
phase = 0.0
offset = [0.0, -1.2, 1.2, -1.5, -1.5, 0.0]
[disturbance]
type = "sinusoid"
amplitude = 0.5
frequency = 3.141592653589793
phase = 0.0
[sensors]
counts_per_rev = 262144
q_std = 6.941296499175191e-06
latency = 2
velocity = "measured"
v_std = 0.002258282764064078
[[faults]]
type = "frozen_encoder"
joint = 1
onset = 3.1358861928666437
end = 6.683230773677644
"""


@pytest.mark.slow
def test_the_benchmarks_ur5_frozen_encoder_does_no_harm(tmp_path):
    """Sample 883 of campaigns/generalisation.toml: the shoulder-lift encoder frozen for
    3.5 s while the joint turned 13 rad; the DSMC diverged 26 ms after the reading
    resumed, ctc-pid ended within 0.036 rad."""
    finals = {}
    for name in ("dsmc", "ctc-pid"):
        f = tmp_path / f"{name}.toml"
        f.write_text(UR5_CASE + f'\n[controller]\nname = "{name}"\n')
        r = load_scenario(f).run()
        assert not r.diverged, name
        finals[name] = _final(r, 9.0)
    assert finals["dsmc"] <= max(1.5 * finals["ctc-pid"], 0.01), finals
