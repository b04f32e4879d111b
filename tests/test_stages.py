"""The closed loop's stages, each against a closed form, and the loop's order of stages.

Sensors (quantisation step, bias, latency shift, filtered differentiation), actuators
(saturation, rate limit, first-order lag step response), the order
command -> saturation -> lag -> fault -> + disturbance -> plant, single runs equal
batched runs with every stage on, seeded reproducibility, the estimator under noise,
and the boundary errors.
"""

import dataclasses

import numpy as np
import pytest

from dsmc_pin.actuators import ActuatorBank, Actuators
from dsmc_pin.arm import Arm
from dsmc_pin.controllers import Controller, StepOutput, make_controller
from dsmc_pin.disturbances import ConstantDisturbance, paper_disturbance
from dsmc_pin.errors import DimensionError, ParameterError
from dsmc_pin.faults import LossOfEffectiveness
from dsmc_pin.references import ConstantReference, paper_reference
from dsmc_pin.sensors import SensorBank, Sensors
from dsmc_pin.simulation import Case, SimOptions, simulate, simulate_batch

T = 1e-3


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


# --------------------------------------------------------------------------- sensors
def test_quantisation_rounds_to_the_encoder_step():
    counts = 4096
    bank = SensorBank([Sensors(counts_per_rev=counts)], 2, T)
    step = 2 * np.pi / counts
    q = np.array([[0.3 * step + 5 * step, -2.6 * step]])
    st, qm, _ = bank.initial_state(q, np.zeros((1, 2)))
    np.testing.assert_allclose(qm, [[5 * step, -3 * step]], rtol=0, atol=1e-15)
    # every output is a whole number of steps, and within half a step of the input
    x = np.random.default_rng(0).uniform(-3, 3, size=(1, 2))
    qm2, _, _ = bank.measure(st, x, np.zeros((1, 2)))
    np.testing.assert_allclose(qm2 / step, np.round(qm2 / step), atol=1e-9)
    assert np.all(np.abs(qm2 - x) <= step / 2 + 1e-15)


def test_bias_and_latency_shift_the_measurement():
    L = 3
    bank = SensorBank([Sensors(q_bias=[0.01, -0.02], v_bias=0.5, latency=L)], 2, T)
    qs = [np.array([[0.1 * k, -0.1 * k]]) for k in range(8)]
    vs = [np.array([[1.0 * k, 2.0 * k]]) for k in range(8)]
    st, qm, vm = bank.initial_state(qs[0], vs[0])
    seen = [(qm, vm)]
    for k in range(1, 8):
        qm, vm, st = bank.measure(st, qs[k], vs[k])
        seen.append((qm, vm))
    for k in range(8):
        src = max(k - L, 0)               # before L periods: the first measurement
        np.testing.assert_allclose(seen[k][0], qs[src] + [[0.01, -0.02]], atol=1e-15)
        np.testing.assert_allclose(seen[k][1], vs[src] + 0.5, atol=1e-15)


def test_filtered_differentiation_is_a_first_order_low_pass_of_the_difference():
    w = 100.0
    bank = SensorBank([Sensors(velocity="differentiated", velocity_bandwidth=w)], 1, T)
    st, _, vm = bank.initial_state(np.zeros((1, 1)), np.zeros((1, 1)))
    a = np.exp(-w * T)
    # a ramp q = c·t: the filter's output rises as c (1 − a^k) toward the true rate c
    c = 2.0
    for k in range(1, 200):
        _, vm, st = bank.measure(st, np.array([[c * k * T]]), np.array([[np.nan]]))
        assert vm[0, 0] == pytest.approx(c * (1 - a ** k), rel=1e-10)


def test_noise_statistics_and_seeds():
    bank = SensorBank([Sensors(q_std=1e-3, v_std=2e-2, seed=5)], 2, T)
    nq, nv = bank.noise_table(0, 20000)
    assert np.std(nq) == pytest.approx(1e-3, rel=0.03) and abs(np.mean(nq)) < 5e-5
    assert np.std(nv) == pytest.approx(2e-2, rel=0.03)
    again = SensorBank([Sensors(q_std=1e-3, v_std=2e-2, seed=5)], 2, T).noise_table(0, 20000)
    np.testing.assert_array_equal(again[0], nq)


@pytest.mark.parametrize("kwargs,key", [
    (dict(counts_per_rev=0), "counts_per_rev"), (dict(counts_per_rev=-5), "counts_per_rev"),
    (dict(counts_per_rev=100.5), "counts_per_rev"), (dict(latency=1.5), "latency"), (dict(latency=-1), "latency"),
    (dict(q_std=-1e-3), "q_std"), (dict(v_std=[1e-3, -1.0]), "v_std"), (dict(velocity="guessed"), "velocity"),
    (dict(velocity_bandwidth=0.0), "velocity_bandwidth"), (dict(seed=-1), "seed"),
    (dict(q_std=float("nan")), "q_std"),
])
def test_bad_sensor_parameters_name_the_key(kwargs, key):
    with pytest.raises(ParameterError, match=key):
        Sensors(**kwargs)


# --------------------------------------------------------------------------- actuators
def test_saturation_and_rate_limit():
    bank = ActuatorBank([Actuators(limit=[10.0, 5.0], rate_limit=1000.0)], 2, T, T)
    st = bank.initial_state()
    u, st = bank.command(st, np.array([[50.0, -50.0]]))
    np.testing.assert_allclose(u, [[1.0, -1.0]])          # rate limit: 1000 N·m/s · 1 ms
    for _ in range(20):
        u, st = bank.command(st, np.array([[50.0, -50.0]]))
    np.testing.assert_allclose(u, [[10.0, -5.0]])         # then the saturation
    u, st = bank.command(st, np.array([[9.9995, -5.0]]))
    np.testing.assert_allclose(u, [[9.9995, -5.0]])


def test_first_order_lag_step_response_is_exact():
    w, dt = 50.0, 1e-4
    bank = ActuatorBank([Actuators(bandwidth=w)], 1, 10 * dt, dt)
    st = bank.initial_state()
    u = np.array([[3.0]])
    for j in range(300):
        y, st = bank.deliver(st, u)
        assert y[0, 0] == pytest.approx(3.0 * (1 - np.exp(-w * j * dt)), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("kwargs,key", [
    (dict(limit=0.0), "limit"), (dict(limit=[-1.0, 2.0]), "limit"), (dict(limit="max"), "limit"),
    (dict(rate_limit=0.0), "rate_limit"), (dict(bandwidth=-3.0), "bandwidth"),
    (dict(bandwidth=float("inf")), "bandwidth"),
])
def test_bad_actuator_parameters_name_the_key(kwargs, key):
    with pytest.raises(ParameterError, match=key):
        Actuators(**kwargs)


# --------------------------------------------------------------------------- the loop's order
class _Constant(Controller):
    """Commands a fixed torque (to watch what the stages do with it)."""

    name = "test-constant"

    def __init__(self, arm, tau):
        super().__init__(arm)
        self.tau = np.asarray(tau, dtype=float)

    def initial_state(self, q0, v0, period):
        return None

    def step(self, state, t, q, v, ref):
        return StepOutput(np.broadcast_to(self.tau, q.shape).copy(), state, {})


def test_order_command_saturation_lag_fault_disturbance(arm):
    """tau_applied = k · lag(sat(u)); the plant gets tau_applied + u_d."""
    ctrl = _Constant(arm, [200.0, -40.0])
    r = simulate(arm, ctrl, ConstantReference([0.0, 0.0]), [0.2, 0.1], duration=0.05,
                 faults=[LossOfEffectiveness(0, 0.0, factor=0.5)], disturbance=ConstantDisturbance([1.0, 2.0]),
                 actuators=Actuators(limit=[150.0, 30.0], bandwidth=100.0))
    np.testing.assert_array_equal(r.tau_cmd, np.broadcast_to([200.0, -40.0], r.tau_cmd.shape))
    np.testing.assert_array_equal(r.signals["tau_sat"], np.broadcast_to([150.0, -30.0], r.tau_cmd.shape))
    j = np.arange(len(r.t))
    lag = 1 - np.exp(-100.0 * j * 1e-3)
    np.testing.assert_allclose(r.tau_applied[:, 0], 0.5 * 150.0 * lag, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r.tau_applied[:, 1], -30.0 * lag, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(r.disturbance, np.broadcast_to([1.0, 2.0], r.tau_cmd.shape))
    # the plant moved under tau_applied + u_d: its acceleration at t = 0 is ABA(q0, 0, 0 + u_d)
    a0 = arm.forward_dynamics(np.array([0.2, 0.1]), np.zeros(2), np.array([1.0, 2.0]))
    assert r.v[1] == pytest.approx(a0 * 1e-3, rel=1e-6)


def test_the_controller_sees_only_the_sensor_output(arm):
    seen = []

    class Spy(_Constant):
        def step(self, state, t, q, v, ref):
            seen.append((t, q.copy(), v.copy()))
            return super().step(state, t, q, v, ref)

    counts = 1024
    r = simulate(arm, Spy(arm, [0.0, 0.0]), ConstantReference([0.0, 0.0]), [0.3, 0.0], duration=0.02,
                 sensors=Sensors(counts_per_rev=counts, latency=2, velocity="differentiated"))
    step = 2 * np.pi / counts
    qm = np.array([s[1][0] for s in seen])
    np.testing.assert_allclose(qm / step, np.round(qm / step), atol=1e-9)
    np.testing.assert_array_equal(qm, r.signals["q_meas"])
    # two periods late: the measurement at k is the quantised true angle at k − 2
    np.testing.assert_allclose(qm[5:], step * np.round(r.q[3:-2] / step), atol=1e-12)


def test_controller_output_of_wrong_shape_is_a_named_error(arm):
    class Flat(_Constant):
        def step(self, state, t, q, v, ref):
            return StepOutput(np.zeros(2), state, {})

    with pytest.raises(DimensionError, match=r"test-constant.*\(1, 2\)"):
        simulate(arm, Flat(arm, [0.0, 0.0]), ConstantReference([0.0, 0.0]), [0.0, 0.0], duration=0.01)


def test_non_finite_stage_output_ends_the_run_with_the_stage_named(arm):
    class Bad(_Constant):
        def step(self, state, t, q, v, ref):
            tau = super().step(state, t, q, v, ref).tau
            if t >= 0.01:
                tau[:] = np.nan
            return StepOutput(tau, state, {})

    r = simulate(arm, Bad(arm, [1.0, 1.0]), ConstantReference([0.0, 0.0]), [0.0, 0.0], duration=0.05)
    assert r.diverged and r.meta["diverged_reason"] == "controller produced a non-finite torque"
    assert r.meta["diverged_time"] == pytest.approx(0.01)
    assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.tau_cmd))


# --------------------------------------------------------------------------- batches, seeds, estimator
def _real_case(arm, b, controller):
    return Case(controller, paper_reference(), np.array([0.5, 0.0]), None,
                [LossOfEffectiveness(1, 0.3 + 0.05 * b, factor=0.4 + 0.1 * b)], paper_disturbance(),
                record=True, meta={"b": b},
                sensors=Sensors(counts_per_rev=2 ** 14 + b, q_std=1e-5 * (b + 1), latency=b % 2,
                                velocity="differentiated" if b % 2 else "measured", v_std=1e-3, seed=10 + b),
                actuators=Actuators(limit=[150.0 - 20 * b, 100.0], rate_limit=5e4, bandwidth=300.0 + 50 * b))


@pytest.mark.slow
def test_single_equals_batched_with_every_stage_on(arm):
    ctrl = make_controller("dsmc", arm)
    opts = SimOptions(duration=0.6, dt=5e-4, control_dt=1e-3)
    cases = [_real_case(arm, b, ctrl) for b in range(4)]
    batch = simulate_batch(arm, cases, opts)
    for b in range(4):
        alone = simulate_batch(arm, [_real_case(arm, b, ctrl)], opts)[0].result
        r = batch[b].result
        for name in ("q", "v", "tau_cmd", "tau_applied"):
            np.testing.assert_allclose(getattr(r, name), getattr(alone, name), rtol=0, atol=1e-9, err_msg=name)
        for name in ("q_meas", "v_meas", "tau_sat"):
            np.testing.assert_allclose(r.signals[name], alone.signals[name], rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.slow
def test_seeded_runs_reproduce_and_seeds_matter(arm):
    def go(seed):
        return simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0], duration=0.4,
                        disturbance=paper_disturbance(), sensors=Sensors(q_std=1e-4, v_std=1e-3, seed=seed))
    a, b, c = go(3), go(3), go(4)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.tau_cmd, b.tau_cmd)
    assert not np.array_equal(a.q, c.q)


@pytest.mark.slow
def test_estimator_finds_k_under_encoder_noise_and_saturation(arm):
    """A short paper-realistic run: 17-bit encoder, 1e-5 rad noise, differentiated
    velocity, one period of latency, URDF limits; k2 = 0.5 from 2 s."""
    r = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0], duration=3.0,
                 faults=[LossOfEffectiveness(1, 2.0, factor=0.5)], disturbance=paper_disturbance(),
                 sensors=Sensors(counts_per_rev=2 ** 17, q_std=1e-5, latency=1, velocity="differentiated", seed=2),
                 actuators=Actuators(limit="urdf"))
    f = r.metrics["faults"][0]
    assert f["k_hat_settle_time"] is not None and f["k_hat_settle_time"] <= 0.5, f
    kh = r.estimates["k_hat"]
    assert np.abs(kh[(r.t > 1.0) & (r.t < 2.0)] - 1.0).max() <= 0.05        # no false fault before
    assert f["peak_error"] <= 0.015, f
    assert np.all(r.estimates["k_var"] > 0)
    # the controller was told the limits and never asks the estimator to explain saturation
    assert r.meta["controller"]["params"]["u_max"] == [150.0, 100.0]
    assert np.abs(r.signals["tau_sat"]).max(axis=0).tolist() <= [150.0, 100.0]


@pytest.mark.slow
def test_a_lasting_bias_stays_a_disturbance(arm):
    """A constant 2 N·m offset on joint 1 is a disturbance, not a gain change."""
    from dsmc_pin.faults import BiasFault

    r = simulate(arm, make_controller("dsmc", arm), paper_reference(), [0.5, 0.0], duration=4.5,
                 faults=[BiasFault(0, 2.0, bias=2.0)], disturbance=paper_disturbance())
    kh, d = r.estimates["k_hat"], r.estimates["d_hat"]
    late = r.t > 3.5
    # the onset moves k̂ a little while b̂ catches up (the CUSUM re-learns k; measured 3.6 %
    # at its worst), then k̂ returns: within 1.5 % from 4.0 s (3.8 s before issue 19: the
    # filter now counts the residual's correlated noise, n_c = 12.3 periods, as the
    # evidence it is, so k and b separate about 0.2 s later)
    assert np.abs(kh[r.t > 2.0, 0] - 1.0).max() <= 0.06, np.abs(kh[r.t > 2.0, 0] - 1.0).max()
    assert np.abs(kh[r.t > 4.0, 0] - 1.0).max() <= 0.015, np.abs(kh[r.t > 4.0, 0] - 1.0).max()
    # the estimate explains the torque the joint really gets: k̂ u + b̂ against u + 2 + u_d
    # (on average over the last second: b̂ is seen through the observer's 7 ms lag)
    delivered = r.tau_applied[late, 0] + r.disturbance[late, 0]
    explained = kh[late, 0] * r.signals["tau_sat"][late, 0] + d[late, 0]
    assert np.mean(explained) == pytest.approx(np.mean(delivered), abs=0.1)
    assert np.mean(d[late, 0]) > 1.5          # most of the offset is in b̂, not in k̂


def test_sensor_and_actuator_keys_from_a_scenario_file(tmp_path):
    from dsmc_pin.errors import ScenarioError
    from dsmc_pin.scenarios import Scenario, builtin_scenario

    sc = builtin_scenario("paper-realistic")
    _, case, _ = sc.build()
    assert case.sensors.latency == 1 and case.sensors.velocity == "differentiated"
    assert case.actuators.limit.tolist() == [150.0, 100.0]
    for bad, key in (({"sensors": {"counts_per_rev": 0}}, "counts_per_rev"),
                     ({"sensors": {"latency": 0.5}}, "latency"),
                     ({"sensors": {"q_std": -1.0}}, "q_std"),
                     ({"actuators": {"limit": 0}}, "limit"),
                     ({"actuators": {"bandwidth": -1}}, "bandwidth"),
                     ({"sensors": {}, "sensor_noise": {}}, "not both"),
                     ({"sensors": {"jitter": 1}}, "sensors.jitter")):
        with pytest.raises(ScenarioError, match=key):
            Scenario({"duration": 0.1, **bad})
    assert dataclasses.is_dataclass(case.sensors)


# --------------------------------------------------------------------------- found in review
def test_a_step_that_does_not_return_a_step_output_is_a_named_error(arm):
    class Pair(_Constant):
        def step(self, state, t, q, v, ref):
            return np.zeros_like(q), state

    with pytest.raises(DimensionError, match="StepOutput"):
        simulate(arm, Pair(arm, [0.0, 0.0]), ConstantReference([0.0, 0.0]), [0.0, 0.0], duration=0.01)


def test_sensor_arrays_must_be_per_joint_and_latency_shorter_than_the_run(arm):
    with pytest.raises(ParameterError, match="q_std"):
        Sensors(q_std=[[1e-3, 2e-3]])
    with pytest.raises(ParameterError, match="q_std"):
        Sensors(q_std="a")
    with pytest.raises(ParameterError, match="latency"):
        simulate(arm, _Constant(arm, [0.0, 0.0]), ConstantReference([0.0, 0.0]), [0.0, 0.0], duration=0.01,
                 sensors=Sensors(latency=10))


def test_outcome_is_always_reported(arm):
    r = simulate(arm, _Constant(arm, [0.0, 0.0]), ConstantReference([0.0, 0.0]), [0.0, 0.0], duration=0.01)
    assert r.metrics["outcome"] == "ok"


def test_outputs_follow_the_umask(tmp_path):
    import os

    from dsmc_pin.atomic import atomic_write_text

    old = os.umask(0o022)
    try:
        p = atomic_write_text(tmp_path / "x.txt", "hello")
    finally:
        os.umask(old)
    assert (p.stat().st_mode & 0o777) == 0o644


def test_a_boolean_is_not_a_torque_limit():
    with pytest.raises(ParameterError, match="limit"):
        Actuators(limit=True)
