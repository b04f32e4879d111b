"""Fault models, disturbances, references and sensor noise: unit behaviour and bad input."""

import numpy as np
import pytest

from dsmc_pin.disturbances import (
    ConstantDisturbance,
    RandomDisturbance,
    SensorNoise,
    SumDisturbance,
    paper_disturbance,
    stack_disturbances,
)
from dsmc_pin.errors import ParameterError, UnknownNameError
from dsmc_pin.faults import (
    BiasFault,
    DriftFault,
    FaultBank,
    IntermittentFault,
    LossOfEffectiveness,
    StuckActuator,
    fault_from_dict,
    paper_faults,
)
from dsmc_pin.references import SinusoidReference, paper_reference, stack_references


def test_paper_reference_and_disturbance_values():
    for t in (0.0, 0.3, 1.7, 12.25):
        q, v, a = paper_reference().sample(t)
        np.testing.assert_allclose(q, [np.cos(np.pi * t), np.sin(np.pi * t)], atol=1e-14)
        np.testing.assert_allclose(v, [-np.pi * np.sin(np.pi * t), np.pi * np.cos(np.pi * t)], atol=1e-13)
        np.testing.assert_allclose(a, [-np.pi ** 2 * np.cos(np.pi * t), -np.pi ** 2 * np.sin(np.pi * t)], atol=1e-12)
        np.testing.assert_allclose(paper_disturbance().value(t), [0.5 * np.cos(np.pi * t), 0.5 * np.sin(np.pi * t)],
                                   atol=1e-14)


def test_paper_faults_match_section_4():
    bank = FaultBank([paper_faults()], 2)
    u = np.array([[10.0, 10.0]])
    np.testing.assert_allclose(bank.apply(24.999, u), u)
    np.testing.assert_allclose(bank.apply(25.0, u), [[10.0, 5.0]])
    np.testing.assert_allclose(bank.apply(30.0, u), [[6.0, 5.0]])
    assert bank.flags(27.0).tolist() == [True, False]


def test_each_fault_type_and_composition_order():
    u = np.array([[4.0, -2.0, 1.0]])
    faults = [
        BiasFault(0, 1.0, bias=0.5),
        LossOfEffectiveness(0, 1.0, factor=0.5),           # listed after the bias: still applied first
        StuckActuator(1, 2.0, torque=3.0),
        LossOfEffectiveness(1, 0.0, factor=0.1),           # stuck overrides everything on joint 1
        IntermittentFault(2, 1.0, factor=0.0, period=1.0, duty=0.25),
        DriftFault(2, 5.0, rate=0.1, floor=0.6),
    ]
    bank = FaultBank([faults], 3)
    np.testing.assert_allclose(bank.apply(0.5, u), [[4.0, -0.2, 1.0]])
    np.testing.assert_allclose(bank.apply(1.1, u), [[4.0 * 0.5 + 0.5, -0.2, 0.0]])     # intermittent on
    np.testing.assert_allclose(bank.apply(1.3, u), [[2.5, -0.2, 1.0]])                 # intermittent off
    np.testing.assert_allclose(bank.apply(2.5, u), [[2.5, 3.0, 1.0]])                  # stuck
    np.testing.assert_allclose(bank.apply(7.3, u), [[2.5, 3.0, 1.0 - 0.1 * 2.3]])      # drifting, off-phase
    np.testing.assert_allclose(bank.apply(9.8, u), [[2.5, 3.0, 0.6]])                  # drift floor
    np.testing.assert_allclose(bank.apply(10.1, u), [[2.5, 3.0, 0.0]])                 # intermittent wins
    f = IntermittentFault(0, 1.0, factor=0.5, period=2.0, duty=0.5)   # on in [1, 2), [3, 4), ...
    assert f.active(1.5) and f.active(3.2) and not f.active(2.1) and not f.active(2.9) and not f.active(0.5)


def test_fault_end_time_and_flags():
    f = LossOfEffectiveness(0, 1.0, factor=0.0, end=2.0)
    assert not f.active(0.99) and f.active(1.0) and f.active(1.99) and not f.active(2.0)
    bank = FaultBank([[f]], 1)
    np.testing.assert_allclose(bank.apply(2.5, np.array([[3.0]])), [[3.0]])


@pytest.mark.parametrize("kwargs,match", [
    (dict(joint=0, onset=1.0, factor=1.5), r"\[0, 1\]"),
    (dict(joint=0, onset=1.0, factor=-0.1), r"\[0, 1\]"),
    (dict(joint=0, onset=-1.0, factor=0.5), ">= 0"),
    (dict(joint=0, onset=float("nan"), factor=0.5), "finite"),
    (dict(joint=0, onset=2.0, factor=0.5, end=1.0), "after its onset"),
])
def test_bad_fault_parameters(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        LossOfEffectiveness(**kwargs)


def test_fault_on_unknown_joint():
    with pytest.raises(UnknownNameError, match="valid joints"):
        LossOfEffectiveness("elbow", 1.0, factor=0.5).resolve(["joint1", "joint2"])
    with pytest.raises(UnknownNameError, match="0..1"):
        LossOfEffectiveness(2, 1.0, factor=0.5).resolve(["joint1", "joint2"])
    assert LossOfEffectiveness("joint2", 1.0, factor=0.5).resolve(["joint1", "joint2"]).joint == 1


def test_fault_from_dict_rejects_unknown_keys_and_types():
    with pytest.raises(UnknownNameError, match="valid types"):
        fault_from_dict({"type": "melt", "joint": 0, "onset": 1})
    with pytest.raises(UnknownNameError, match="valid keys"):
        fault_from_dict({"type": "loss", "joint": 0, "onset": 1, "factr": 0.5})
    f = fault_from_dict({"type": "stuck", "joint": 1, "onset": 2.0, "torque": -4.0})
    assert isinstance(f, StuckActuator) and fault_from_dict(f.to_dict()) == f


def test_random_disturbance_seeded_and_independent_of_batching():
    a = RandomDisturbance([0.3, 0.1], seed=11)
    b = RandomDisturbance([0.3, 0.1], seed=11)
    c = RandomDisturbance([0.3, 0.1], seed=12)
    times = [k * 1e-3 for k in range(0, 5000, 7)]
    xa = np.array([a.value(t) for t in times])
    xb = np.array([b.value(t) for t in reversed(times)])[::-1]       # other order, same numbers
    np.testing.assert_array_equal(xa, xb)
    assert not np.allclose(xa, [c.value(t) for t in times])
    stacked = stack_disturbances([c, a])
    np.testing.assert_array_equal(np.array([stacked.value(t)[1] for t in times]), xa)
    assert abs(xa[:, 0].std() - 0.3) < 0.05


def test_sum_and_scaled_disturbances():
    d = SumDisturbance([paper_disturbance(), ConstantDisturbance([1.0, -1.0])]).scaled(2.0)
    np.testing.assert_allclose(d.value(0.0), [2 * (0.5 + 1.0), 2 * (0.0 - 1.0)])


def test_stacked_references_equal_individual():
    refs = [SinusoidReference.make([1, 0.5], [1.0, 2.0], [0.1, 0.2]), paper_reference()]
    st = stack_references(refs)
    for t in (0.0, 0.7):
        for i, r in enumerate(refs):
            for x, y in zip(st.sample(t), r.sample(t), strict=True):
                np.testing.assert_allclose(x[i], y, atol=1e-15)


def test_sensor_noise_is_seeded_per_scenario():
    from dsmc_pin.sensors import SensorBank

    s1 = SensorBank([SensorNoise(1e-3, 1e-2, seed=3)], 2, 1e-3).noise_table(0, 600)
    s2 = SensorBank([None, SensorNoise(1e-3, 1e-2, seed=3)], 2, 1e-3).noise_table(0, 600)
    np.testing.assert_array_equal(s1[0][:, 0], s2[0][:, 1])
    np.testing.assert_array_equal(s1[1][:, 0], s2[1][:, 1])
    np.testing.assert_array_equal(s2[0][:, 0], 0.0)
    assert SensorBank([None, None], 2, 1e-3).noise_table(0, 10) is None
    other = SensorBank([SensorNoise(1e-3, 1e-2, seed=4)], 2, 1e-3).noise_table(0, 600)
    assert not np.array_equal(other[0], s1[0])
