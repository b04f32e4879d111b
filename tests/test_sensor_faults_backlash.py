"""Sensor faults (the sensor stage) and the backlash (the transmission stage), against
what their definitions say, in closed-loop runs that record every period."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dsmc_pin import Arm
from dsmc_pin.controllers import Controller, ControllerParams, StepOutput, make_controller
from dsmc_pin.errors import ParameterError
from dsmc_pin.faults import (
    FAULT_TYPES,
    Backlash,
    EncoderBias,
    EncoderNoise,
    FrozenEncoder,
    VelocitySensorFault,
    fault_from_dict,
)
from dsmc_pin.references import paper_reference
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import simulate


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def _run(arm, faults, sensors=None, duration=0.6, controller=None):
    ctrl = controller or make_controller("ctc-pid", arm)
    return simulate(arm, ctrl, paper_reference(), [0.5, 0.0], faults=faults, sensors=sensors, duration=duration)


def _window(r, on, off):
    return (r.t >= on - 1e-12) & (r.t < off - 1e-12)


def test_an_encoder_bias_adds_its_offset_in_its_window_only(arm):
    r = _run(arm, [EncoderBias("joint2", 0.2, end=0.4, offset=0.05)])
    inside = _window(r, 0.2, 0.4)
    d = r.signals["q_meas"][:, 1] - r.q[:, 1]
    np.testing.assert_allclose(d[inside], 0.05, rtol=0, atol=1e-15)
    assert np.all(d[~inside] == 0.0) and np.all(r.signals["q_meas"][:, 0] == r.q[:, 0])


def test_a_frozen_encoder_holds_its_last_reading(arm):
    """Held from the onset to the end: the reading of the period before the onset; after
    the end, the encoder reads the joint again."""
    r = _run(arm, [FrozenEncoder("joint1", 0.2, end=0.35)])
    inside = _window(r, 0.2, 0.35)
    k0 = int(np.argmax(inside))
    assert np.all(r.signals["q_meas"][inside, 0] == r.q[k0 - 1, 0])
    assert np.ptp(r.q[inside, 0]) > 1e-3                     # the joint moved meanwhile
    after = r.t >= 0.35 - 1e-12
    assert np.all(r.signals["q_meas"][after, 0] == r.q[after, 0])


def test_a_frozen_encoder_makes_a_differentiated_velocity_decay(arm):
    s = Sensors(velocity="differentiated", velocity_bandwidth=200.0)
    r = _run(arm, [FrozenEncoder("joint1", 0.2)], sensors=s)
    late = r.t >= 0.3
    assert np.abs(r.signals["v_meas"][late, 0]).max() < 1e-6 < np.abs(r.v[late, 0]).max()


def test_an_encoder_noise_burst_has_its_standard_deviation(arm):
    r = _run(arm, [EncoderNoise("joint2", 0.1, end=0.5, std=2e-3)], sensors=Sensors(seed=4))
    inside = _window(r, 0.1, 0.5)
    d = r.signals["q_meas"][:, 1] - r.q[:, 1]
    sd = d[inside].std()
    # 400 samples: the sample std is within 3 × 2e-3 / sqrt(2 × 400) of 2e-3
    assert abs(sd - 2e-3) < 3 * 2e-3 / math.sqrt(800) and np.all(d[~inside] == 0.0)
    again = _run(arm, [EncoderNoise("joint2", 0.1, end=0.5, std=2e-3)], sensors=Sensors(seed=4))
    assert np.array_equal(again.signals["q_meas"], r.signals["q_meas"])       # seeded


def test_a_velocity_sensor_fault_offsets_or_holds_a_measured_velocity(arm):
    off = _run(arm, [VelocitySensorFault("joint1", 0.2, end=0.3, offset=0.5)])
    inside = _window(off, 0.2, 0.3)
    np.testing.assert_allclose((off.signals["v_meas"] - off.v)[inside, 0], 0.5, rtol=0, atol=1e-15)
    held = _run(arm, [VelocitySensorFault("joint1", 0.2, end=0.3, frozen=True)])
    inside = _window(held, 0.2, 0.3)
    k0 = int(np.argmax(inside))
    assert np.all(held.signals["v_meas"][inside, 0] == held.v[k0 - 1, 0])
    with pytest.raises(ParameterError, match="measured velocities"):
        _run(arm, [VelocitySensorFault("joint1", 0.2, offset=0.5)], sensors=Sensors(velocity="differentiated"))
    with pytest.raises(ParameterError, match="offset"):
        VelocitySensorFault("joint1", 0.2)


class _Reversal(Controller):
    """An open-loop torque: +U on joint1 until T_REV, then −U (joint2 held by gravity comp.)."""

    name = "reversal"
    Params = ControllerParams
    U, T_REV = 5.0, 0.1

    def initial_state(self, q0, v0, period):
        return None

    def step(self, state, t, q, v, ref):
        tau = np.zeros_like(q)
        tau[:, 0] = self.U if t < self.T_REV else -self.U
        return StepOutput(tau, state, {})


def test_a_backlash_delivers_nothing_while_the_gap_is_crossed(arm):
    """After the torque reverses, the motor side (inertia J) crosses the gap g under the
    torque alone: nothing reaches the link for t_c = √(2 g J / |u|) (here 2.83 ms), then
    the full torque again."""
    g, J = 0.02, 1e-3
    r = _run(arm, [Backlash("joint1", 0.0, gap=g, motor_inertia=J)], controller=_Reversal(arm), duration=0.2)
    applied = r.tau_applied[:, 0]
    before = r.t < _Reversal.T_REV - 1e-12
    assert np.all(applied[before] == _Reversal.U)           # engaged on the torque's side from the onset
    zero = np.flatnonzero(applied == 0.0)
    t_c = math.sqrt(2 * g * J / _Reversal.U)
    assert zero.size and r.t[zero[0]] == pytest.approx(_Reversal.T_REV)
    # one plant step (1 ms) per period: the gap closes within the step that reaches it
    assert t_c - 1e-3 <= (zero[-1] + 1) * 1e-3 - _Reversal.T_REV <= t_c + 1e-3
    assert np.all(applied[zero[-1] + 1:] == -_Reversal.U)
    assert zero.size == np.ptp(zero) + 1                     # one gap crossing, no chatter


def test_the_new_faults_are_named_in_scenario_files():
    for kind in ("encoder_bias", "frozen_encoder", "encoder_noise", "velocity_sensor", "backlash"):
        assert kind in FAULT_TYPES
    f = fault_from_dict({"type": "backlash", "joint": 1, "onset": 0.5, "gap": 0.03})
    assert isinstance(f, Backlash) and f.gap == 0.03 and f.role == "transmission"
    assert fault_from_dict({"type": "encoder_bias", "joint": 0, "onset": 1.0, "offset": 0.1}).role == "sensor"


@pytest.mark.slow
def test_sensor_and_transmission_faults_run_as_a_campaign(tmp_path):
    """The campaign path (file, grid, batch, table) takes the sensor-stage and
    transmission-stage faults like the actuator ones: each row says its type and runs to
    the end with finite metrics."""
    from dsmc_pin.campaigns.store import read_table
    from dsmc_pin.cli import main

    spec = tmp_path / "sensor.toml"
    spec.write_text("""name = "sensor"
mode = "grid"
seed = 3
[base]
scenario = "paper-fault-free"
duration = 1.2
dt = 0.002
controller = { name = "ctc-pid" }
[fault]
type = ["encoder_bias", "frozen_encoder", "encoder_noise", "velocity_sensor", "backlash"]
joint = 1
onset = 0.6
offset = 0.02                 # encoder_bias (rad) and velocity_sensor (rad/s)
[run]
chunk_size = 5
[output]
plots = false
""", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out), "--workers", "0", "--no-progress"]) == 0
    rows = read_table(out / "results.csv")
    kinds = ("encoder_bias", "frozen_encoder", "encoder_noise", "velocity_sensor", "backlash")
    assert sorted(r["fault.type"] for r in rows) == sorted(kinds)
    assert {r["outcome"] for r in rows} == {"ok"}
    errors = {r["fault.type"]: float(r["rms_error_joint2"]) for r in rows}
    assert all(np.isfinite(v) for v in errors.values()), errors
