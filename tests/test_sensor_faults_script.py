"""scripts/sensor_faults.py's criteria on hand-made scenarios of the paper arm (no
simulation): a bias visible above a_max T² (which scales with the control period), a
noise burst above one encoder count, a frozen encoder with a measured velocity or
enough noise; and the two classification counts on hand-made events."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from helpers import load_script

from dsmc_pin.actuators import Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.cases import Case, SimOptions, prepare_cases
from dsmc_pin.controllers import make_controller
from dsmc_pin.engine import sensor_facts
from dsmc_pin.faults import EncoderBias, EncoderNoise, FrozenEncoder
from dsmc_pin.references import paper_reference
from dsmc_pin.sensors import Sensors

sf = load_script("sensor_faults")
ARM = Arm.paper()


def _planned(fault, T=5e-3, bits=12, q_std=1e-5, velocity="differentiated"):
    case = Case(make_controller("dsmc", ARM), paper_reference(), np.array([0.5, 0.0]), faults=[fault],
                sensors=Sensors(counts_per_rev=2 ** bits, q_std=q_std, velocity=velocity),
                actuators=Actuators(limit="urdf"))
    opts = SimOptions(duration=1.0, dt=1e-3, control_dt=T)
    return SimpleNamespace(scenario=SimpleNamespace(build=lambda: (ARM, case, opts)), params={})


def _bound(T):
    case = Case(make_controller("dsmc", ARM), paper_reference(), np.array([0.5, 0.0]),
                actuators=Actuators(limit="urdf"))
    case = prepare_cases(ARM, [case], SimOptions(duration=1.0, dt=1e-3, control_dt=T))[0]
    u_max = np.broadcast_to(np.asarray(case.controller.params.u_max, dtype=float), (1, 2))
    return float(sensor_facts([case], 2, u_max)["a_max"][0, 1]) * T * T


@pytest.mark.parametrize("T", [1e-3, 5e-3])
def test_a_bias_is_visible_above_what_a_torque_can_do_in_a_period(T):
    bound = _bound(T)
    assert 0.0 < bound < 0.1
    assert sf.visible(_planned(EncoderBias(1, 0.5, offset=1.5 * bound), T=T), "encoder_bias")[0]
    assert not sf.visible(_planned(EncoderBias(1, 0.5, offset=-0.5 * bound), T=T), "encoder_bias")[0]


def test_the_bias_bound_grows_with_the_period_squared():
    assert _bound(5e-3) == pytest.approx(25.0 * _bound(1e-3), rel=1e-12)


def test_a_noise_burst_is_visible_above_one_count():
    count = 2.0 * np.pi / 2 ** 12
    assert sf.visible(_planned(EncoderNoise(1, 0.5, std=1.2 * count)), "encoder_noise")[0]
    assert not sf.visible(_planned(EncoderNoise(1, 0.5, std=0.8 * count)), "encoder_noise")[0]


def test_a_frozen_encoder_is_told_from_a_lock_by_noise_or_a_measured_velocity():
    count = 2.0 * np.pi / 2 ** 12
    assert sf.visible(_planned(FrozenEncoder(1, 0.5), q_std=0.3 * count), "frozen_encoder")[0]
    assert not sf.visible(_planned(FrozenEncoder(1, 0.5), q_std=0.2 * count), "frozen_encoder")[0]
    assert sf.visible(_planned(FrozenEncoder(1, 0.5), q_std=0.0, velocity="measured"), "frozen_encoder")[0]


def test_the_two_counts_of_a_classification():
    locked_then_frozen = {"diagnosis_events": [{"classified_as": "locked", "final_class": "encoder_frozen",
                                                "reclassified": [[3.7, "encoder_frozen"]]}]}
    assert not sf.classified_sensor(locked_then_frozen) and sf.any_class_sensor(locked_then_frozen)
    bias = {"diagnosis_events": [{"classified_as": "encoder_bias", "final_class": "encoder_bias", "reclassified": []}]}
    assert sf.classified_sensor(bias) and sf.any_class_sensor(bias)
    actuator = {"diagnosis_events": [{"classified_as": "partial_loss", "final_class": "partial_loss",
                                      "reclassified": [[4.0, "free_swing"]]}]}
    assert not sf.classified_sensor(actuator) and not sf.any_class_sensor(actuator)
    assert not sf.any_class_sensor({})
