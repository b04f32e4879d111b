"""Issue 19, "every layer of fault tolerance does no harm", in the closed loop: the paper
arm, the paper-realistic sensors and limits, the paper's reference and disturbance, the
diagnosis and accommodation on.  Each case failed before the diagnosis's part of the
issue (the numbers measured then are in the docstrings)."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin import JointFriction
from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.diagnosis import CODE_OF, DiagnosisParams
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.faults import BiasFault, EncoderBias, LossOfEffectiveness, VelocitySensorFault
from dsmc_pin.references import paper_reference
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import simulate

LOST = [CODE_OF[c] for c in ("free_swing", "stuck", "locked")]


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def run(arm, faults=(), duration=6.0, plant=None, seed=1):
    return simulate(plant or arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0], faults=list(faults),
                    disturbance=paper_disturbance(), duration=duration, diagnosis=DiagnosisParams(),
                    sensors=Sensors(counts_per_rev=2 ** 17, q_std=1e-5, latency=1, velocity="differentiated",
                                    seed=seed),
                    actuators=Actuators(limit="urdf"))


def err(r):
    return np.abs(r.q - r.q_ref)


@pytest.mark.slow
def test_unknown_friction_raises_no_alarm(arm):
    """Coulomb 1 N·m and viscous 0.5 N·m·s/rad on the plant, not in the controller's
    model, fault free: no alarm, both joints tracking (before: alarms from 0.6 s on and a
    healthy joint made passive)."""
    plant = arm.with_friction(JointFriction([0.5, 0.5], [1.0, 1.0]))
    r = run(arm, plant=plant)
    assert r.metrics["diagnosis_events"] == [], r.metrics["diagnosis_events"]
    assert not np.isin(r.sliding["fdi_code"], LOST).any()
    assert err(r)[r.t >= 2.0].max() <= 0.01, err(r)[r.t >= 2.0].max(axis=0)


@pytest.mark.slow
def test_a_bias_leaves_the_other_joint_alone(arm):
    """+5 N·m on joint1 at 4 s: joint2 (healthy) is never alarmed nor made passive, k̂
    stays inside its bounds, both joints track at the end."""
    r = run(arm, [BiasFault(0, 4.0, bias=5.0)], duration=7.0)
    codes = r.sliding["fdi_code"]
    assert not np.isin(codes, LOST).any() and not (codes[:, 1] > 0).any()
    k = r.estimates["k_hat"][r.t >= 2.0]
    assert (k > 0.05).all() and (k < 1.5).all(), (k.min(axis=0), k.max(axis=0))
    assert err(r)[r.t >= 6.0].max() <= 2e-3, err(r)[r.t >= 6.0].max(axis=0)


@pytest.mark.slow
def test_a_free_swing_that_ends_is_given_back(arm):
    """k = 0 on joint2 from 2 s to 4 s: classified lost during the fault (made passive,
    commanded only the bounded probe), given back within a review window after the end,
    and both joints track again (before: passive for good, joint2 many rad off)."""
    p = DiagnosisParams()
    r = run(arm, [LossOfEffectiveness(1, 2.0, factor=0.0, end=4.0)])
    codes = r.sliding["fdi_code"][:, 1]
    assert np.isin(codes[(r.t > 2.3) & (r.t < 4.0)], LOST).all()
    # passive: the command is the probe, |u| <= min(5 N·m, 25 % of the limit), not 0
    lost = np.flatnonzero(np.isin(codes, LOST) & (r.t < 4.0))
    acting = lost[lost > lost[0] + int(round((p.confirm_window + 0.01) / 1e-3))]
    u = r.tau_cmd[acting, 1]
    assert 0.0 < np.abs(u).max() <= p.probe_torque + 1e-9, np.abs(u).max()
    back = r.t[np.flatnonzero(~np.isin(codes, LOST) & (r.t > 4.0))[0]]
    assert 4.0 < back <= 4.0 + p.review_window + 0.1, back
    assert err(r)[r.t >= 5.5].max() <= 0.01, err(r)[r.t >= 5.5].max(axis=0)
    assert r.metrics["lost_joints"] == []


@pytest.mark.slow
@pytest.mark.parametrize("end", [4.0, 4.31])
def test_a_free_swing_that_ends_is_given_back_within_a_probe_period(arm, end):
    """A fault that ends, at any phase of the review window: the passive joint is given
    back once one probe period says its probe is delivered (κ − 2 se(κ) ≥ k_back), not
    at the window's end, and the other joint's error after the end stays below its peak
    during the fault.  Before (the give-back only at a review's end), ending at 4.31 s:
    given back 0.351 s after the end, joint1 0.604 rad off after it (0.111 during the
    fault)."""
    p = DiagnosisParams()
    r = run(arm, [LossOfEffectiveness(1, 2.0, factor=0.0, end=end)], duration=7.0)
    codes = r.sliding["fdi_code"][:, 1]
    back = r.t[np.flatnonzero(~np.isin(codes, LOST) & (r.t > end))[0]]
    assert back - end <= p.probe_period + 0.05, back - end
    e1 = err(r)[:, 0]
    assert e1[r.t > end].max() <= e1[(r.t > 2.0) & (r.t < end)].max(), (e1[r.t > end].max(),
                                                                         e1[(r.t > 2.0) & (r.t < end)].max())
    assert err(r)[r.t >= 6.0].max() <= 0.01, err(r)[r.t >= 6.0].max(axis=0)


SENSOR = [CODE_OF[c] for c in ("encoder_bias", "encoder_frozen", "encoder_noise", "sensor_suspect")]


@pytest.mark.slow
def test_an_encoder_bias_step_is_a_sensor_fault_and_is_compensated(arm):
    """+0.05 rad on joint2's encoder from 3 s: classified a sensor fault at once, never an
    actuator accommodation, and the *true* joint keeps tracking (without the sensor
    check the controller tracks the biased reading, 0.05 rad off, and the diagnosis
    reads actuator faults)."""
    r = run(arm, [EncoderBias(1, 3.0, offset=0.05)])
    codes = r.sliding["fdi_code"]
    k3 = int(np.searchsorted(r.t, 3.0))
    assert codes[k3 + 2, 1] in SENSOR and codes[-1, 1] == CODE_OF["encoder_bias"], np.unique(codes[:, 1])
    assert not np.isin(codes, LOST).any() and not (codes[:, 0] > 0).any(), np.unique(codes[:, 0])
    assert r.metrics["lost_joints"] == []
    assert err(r)[r.t >= 3.0].max() <= 5e-3, err(r)[r.t >= 3.0].max(axis=0)


def run_plain(arm, faults=(), duration=6.0):
    """The same run without the diagnosis (what the do-no-harm rule compares with)."""
    return simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0], faults=list(faults),
                    disturbance=paper_disturbance(), duration=duration,
                    sensors=Sensors(counts_per_rev=2 ** 17, q_std=1e-5, latency=1, velocity="differentiated",
                                    seed=1),
                    actuators=Actuators(limit="urdf"))


def _no_harm(a, b):
    """The benchmark's rule: every joint's final-second error within max(1.5×, 0.01 rad)."""
    ea, eb = (np.abs(r.q - r.q_ref)[r.t >= r.t[-1] - 1.0].max() for r in (a, b))
    return ea <= max(1.5 * eb, 0.01), (ea, eb)


@pytest.mark.slow
@pytest.mark.parametrize("joint", [0, 1])
def test_a_frozen_encoder_is_never_an_actuator_accommodation(arm, joint):
    """Joint's encoder frozen from 3 s to 4.5 s (differentiated velocity: the velocity reads
    0 too).  A frozen reading is what a locked joint reads, so the residuals alarm at once
    (joint1: 'locked' 59 ms after the onset); the joint is never made passive or locked
    (its encoder shows no life: the class is not confirmed) and the sensor check calls it
    frozen once the constant run is improbable for the encoder's noise (σ = 0.21 Δ: 1.19 s).
    No harm against the same DSMC without the diagnosis.  Before: sample 45 of the
    generalisation benchmark, a frozen encoder classified locked and the joint abandoned
    (32 rad off at the end)."""
    from dsmc_pin.faults import FrozenEncoder

    r = run(arm, [FrozenEncoder(joint, 3.0, end=4.5)])
    assert r.metrics["passive_joints"] == [], r.metrics["passive_joints"]
    ok, errs = _no_harm(r, run_plain(arm, [FrozenEncoder(joint, 3.0, end=4.5)]))
    assert ok, errs
    classes = {e["final_class"] for e in r.metrics["diagnosis_events"] if e["joint"] == joint}
    assert "encoder_frozen" in classes, r.metrics["diagnosis_events"]


@pytest.mark.slow
def test_coulomb_friction_at_a_reversal_raises_no_alarm():
    """Sample 126 of campaigns/generalisation-diag.toml, fault free: a Panda with Coulomb
    2 N·m and viscous 1 N·m·s/rad the model lacks (scaled per joint), the benchmark's
    sensors.  At 3.4 s panda_joint3's velocity reverses and the joint sticks for 40 ms
    while its command ramps from 3.8 to 8.6 N·m: before the envelope's stiction term an
    alarm at 3.468 s (rule 4's envelope took the fitted friction's smooth tanh(v/v_c)
    transition for the truth)."""
    from dsmc_pin.scenarios import Scenario

    q0 = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    spec = {
        "name": "panda-stiction", "duration": 4.5, "dt": 0.001, "control_dt": 0.001, "seed": 575343981, "q0": q0,
        "faults": [],
        "arm": {"kind": "example-robot-data", "name": "panda",
                "locked_joints": ["panda_finger_joint1", "panda_finger_joint2"],
                "friction_scale": [0.7, 1.0, 1.0, 1.0, 0.057, 0.071, 0.0088],
                "friction": {"viscous": 1.0, "coulomb": 2.0}},
        "controller": {"name": "dsmc"},
        "reference": {"type": "sinusoid", "amplitude": 0.3, "frequency": [1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2],
                      "phase": 0.0, "offset": q0},
        "disturbance": {"type": "sinusoid", "amplitude": [0.5, 0.5, 0.5, 0.5, 0.043, 0.054, 0.0067],
                        "frequency": float(np.pi), "phase": 0.0},
        "sensors": {"counts_per_rev": 65536, "q_std": 1.1372967221685897e-05, "velocity": "measured",
                    "velocity_bandwidth": 200.0, "latency": 1, "v_std": 0.004841290775517929},
        "actuators": {"limit": "urdf"},
        "controller_arm": {"mass_error": 0.15, "mass_error_seed": 1, "friction": {}},
        "diagnosis": {"enabled": True, "accommodate": True},
    }
    r = Scenario(spec).run()
    assert r.metrics["diagnosis_events"] == [], r.metrics["diagnosis_events"]


@pytest.mark.slow
def test_a_frozen_tachometer_is_a_velocity_fault_and_the_arm_keeps_tracking(arm):
    """A measured velocity (1e-3 rad/s of noise) frozen on joint2 at 0.3 s: classified a
    velocity fault within frozen_time, never an actuator class on joint2, and both joints
    track (before the constancy rule on the velocity channel: actuator alarms on both
    joints, then sensor_suspect cycles and an encoder_noise class, and the arm ended 1.6
    and 4.8 rad off; fault free, the same run ends within 1.5e-3 and 2.2e-3 rad)."""
    r = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0],
                 faults=[VelocitySensorFault("joint2", 0.3, frozen=True)], disturbance=paper_disturbance(),
                 duration=1.5, diagnosis=DiagnosisParams(),
                 sensors=Sensors(counts_per_rev=2 ** 17, q_std=1e-5, v_std=1e-3, latency=1, velocity="measured",
                                 seed=2),
                 actuators=Actuators(limit="urdf"))
    codes = r.sliding["fdi_code"][:, 1]
    vel = np.flatnonzero(codes == CODE_OF["velocity_fault"])
    assert vel.size and r.t[vel[0]] <= 0.3 + DiagnosisParams().frozen_time + 0.005, r.t[vel[:1]]
    assert (codes[r.t >= r.t[vel[0]]] == CODE_OF["velocity_fault"]).all()
    assert not np.isin(codes, LOST + [CODE_OF["partial_loss"], CODE_OF["bias"]]).any()
    assert err(r)[r.t >= 1.0].max() <= 0.01, err(r)[r.t >= 1.0].max(axis=0)
