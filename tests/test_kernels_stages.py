"""The compiled sensor, actuator and fault stages against their plain-numpy references.

Each stage's kernel (through its bank's calls: ``SensorBank.initial_state`` /
``measure``, ``ActuatorBank.command`` / ``deliver``, ``FaultBank.apply_effect``) is run
for 100 periods on random inputs, alone (B = 1) and in mixed batches (B = 5), and
compared with the numpy implementations the package had before
(tests/reference/stages_numpy.py) to 1e-12.  A short closed-loop run with every stage
on then gives the same trajectory with the references patched in as with the kernels,
to 1e-9.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from reference.stages_numpy import RefActuatorBank, RefSensorBank, ref_apply_effect

from dsmc_pin import simulation
from dsmc_pin.actuators import ActuatorBank, Actuators
from dsmc_pin.faults import (
    BiasFault,
    DriftFault,
    FaultBank,
    IntermittentFault,
    LockedJoint,
    LossOfEffectiveness,
    StuckActuator,
)
from dsmc_pin.scenarios import builtin_scenario
from dsmc_pin.sensors import SensorBank, Sensors

T, N, M = 1e-3, 100, 3          # control period, periods per test, plant steps per period


def _close(actual, desired, err_msg=""):
    """Equal to 1e-12 (absolute)."""
    np.testing.assert_allclose(actual, desired, rtol=0, atol=1e-12, err_msg=err_msg)


# --------------------------------------------------------------------------- sensors
SENSORS = {
    "ideal": None,
    "quantised, noisy, differentiated, 3 periods late": Sensors(
        counts_per_rev=4096, q_std=1e-3, v_std=1e-2, latency=3, velocity="differentiated",
        velocity_bandwidth=150.0, seed=3),
    "biased, 1 period late, measured": Sensors(q_bias=[0.01, -0.02, 0.0], v_bias=0.5, latency=1),
    "raw difference, no latency": Sensors(velocity="differentiated", velocity_bandwidth=np.inf),
    "per-joint encoders, noisy velocity, 2 late": Sensors(counts_per_rev=[1024, 2 ** 14, 360], v_std=2e-2,
                                                          q_bias=1e-3, latency=2, seed=7),
    "noise only": Sensors(q_std=[1e-4, 0.0, 2e-4], v_std=1e-3, seed=11),
    "quantised, differentiated, no latency": Sensors(counts_per_rev=2 ** 12, velocity="differentiated",
                                                     velocity_bandwidth=300.0),
}


def _true_states(rng, B, n):
    """N periods of a wandering true state (B, n), rad and rad/s."""
    q = 0.5 * rng.standard_normal((1, B, n)) + np.cumsum(0.01 * rng.standard_normal((N, B, n)), axis=0)
    v = rng.standard_normal((N, B, n))
    return q, v


def _run_sensors(bank, q, v):
    """Every period's measurement (N, B, n) x 2 and state, and a check that no state
    handed in was modified."""
    tab = bank.noise_table(0, N)
    noise = [None if tab is None else (tab[0][k], tab[1][k]) for k in range(N)]
    st, qm, vm = bank.initial_state(q[0], v[0], noise[0])
    out_q, out_v, states = [qm], [vm], [st]
    for k in range(1, N):
        frozen = [np.array(x, copy=True) for x in st if isinstance(x, np.ndarray)]
        qm, vm, st_new = bank.measure(st, q[k], v[k], noise[k])
        for before, now in zip(frozen, [x for x in st if isinstance(x, np.ndarray)], strict=True):
            np.testing.assert_array_equal(before, now, err_msg="measure modified the state it was given")
        st = st_new
        out_q.append(qm)
        out_v.append(vm)
        states.append(st)
    return np.array(out_q), np.array(out_v), states


def _check_sensors(models, seed):
    n = 3
    rng = np.random.default_rng(seed)
    q, v = _true_states(rng, len(models), n)
    kq, kv, kst = _run_sensors(SensorBank(models, n, T), q, v)
    rq, rv, rst = _run_sensors(RefSensorBank(models, n, T), q, v)
    _close(kq, rq)
    _close(kv, rv)
    diff = np.array([m is not None and m.velocity == "differentiated" for m in models])
    for ks, rs in zip(kst, rst, strict=True):
        assert ks.k == rs.k
        _close(ks.q_prev, rs.q_prev)
        _close(ks.v_filt[diff], rs.v_filt[diff])    # the filter's memory
    # each scenario of the batch measures what it measures alone
    for b, m in enumerate(models):
        aq, av, _ = _run_sensors(RefSensorBank([m], n, T), q[:, b:b + 1], v[:, b:b + 1])
        _close(kq[:, b:b + 1], aq)
        _close(kv[:, b:b + 1], av)
    return kq, kv


@pytest.mark.parametrize("name", list(SENSORS))
def test_sensor_kernel_equals_the_numpy_reference_alone(name):
    kq, kv = _check_sensors([SENSORS[name]], seed=1)
    assert np.all(np.isfinite(kq)) and np.all(np.isfinite(kv))


@pytest.mark.parametrize("seed", range(4))
def test_sensor_kernel_equals_the_numpy_reference_in_mixed_batches(seed):
    names = list(SENSORS)
    pick = np.random.default_rng(100 + seed).choice(len(names), size=5, replace=False)
    _check_sensors([SENSORS[names[i]] for i in pick], seed=seed)


def test_sensor_kernel_quantises_and_delays_what_the_equations_say():
    """Closed form, beside the reference: Δ·round(q/Δ) + b, L periods late."""
    counts, L, bias = 2048, 2, 0.003
    step = 2 * np.pi / counts
    q, v = _true_states(np.random.default_rng(5), 1, 3)
    kq, kv, _ = _run_sensors(SensorBank([Sensors(counts_per_rev=counts, q_bias=bias, latency=L)], 3, T), q, v)
    src = np.maximum(np.arange(N) - L, 0)
    _close(kq, step * np.round(q[src] / step) + bias)
    _close(kv, v[src])


# --------------------------------------------------------------------------- actuators
ACTUATORS = {
    "ideal": None,
    "saturation": Actuators(limit=[150.0, 30.0, 80.0]),
    "saturation and rate limit": Actuators(limit=100.0, rate_limit=[2e4, 5e4, 1e5]),
    "rate limit only": Actuators(rate_limit=3e4),
    "lag only": Actuators(bandwidth=[100.0, 300.0, 50.0]),
    "everything": Actuators(limit=[120.0, 60.0, 90.0], rate_limit=4e4, bandwidth=250.0),
    "per-joint limits, a fast lag": Actuators(limit=[1e9, 10.0, 200.0], bandwidth=1e4),
}


def _run_actuators(bank, u):
    """Per period: the held command; per plant step: the delivered torque."""
    st = bank.initial_state()
    held, delivered = [], []
    for k in range(N):
        frozen = [x.copy() for x in st]
        u_sat, st_new = bank.command(st, u[k])
        for before, now in zip(frozen, st, strict=True):
            np.testing.assert_array_equal(before, now, err_msg="command modified the state it was given")
        st = st_new
        held.append(u_sat)
        for _ in range(M):
            frozen = [x.copy() for x in st]
            y, st_new = bank.deliver(st, u_sat)
            for before, now in zip(frozen, st, strict=True):
                np.testing.assert_array_equal(before, now, err_msg="deliver modified the state it was given")
            st = st_new
            delivered.append(y)
    return np.array(held), np.array(delivered)


def _check_actuators(models, seed):
    n = 3
    u = 150.0 * np.random.default_rng(seed).standard_normal((N, len(models), n))
    k_held, k_del = _run_actuators(ActuatorBank(models, n, T, T / M), u)
    ref = RefActuatorBank(models, n, T, T / M)
    lag = np.stack([np.broadcast_to(m is not None and m.bandwidth is not None, (n,)) for m in models])
    if lag.all() or not lag.any():     # the old numpy stage lagged every joint of a partly lagged batch
        r_held, r_del = _run_actuators(ref, u)
        np.testing.assert_allclose(k_held, r_held, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(k_del, r_del, rtol=1e-12, atol=1e-12)
    # each scenario of the batch gets what it gets alone
    for b, m in enumerate(models):
        a_held, a_del = _run_actuators(RefActuatorBank([m], n, T, T / M), u[:, b:b + 1])
        np.testing.assert_allclose(k_held[:, b:b + 1], a_held, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(k_del[:, b:b + 1], a_del, rtol=1e-12, atol=1e-12)
    return k_held, k_del


@pytest.mark.parametrize("name", list(ACTUATORS))
def test_actuator_kernels_equal_the_numpy_reference_alone(name):
    held, _ = _check_actuators([ACTUATORS[name]], seed=2)
    m = ACTUATORS[name]
    if m is not None and m.limit is not None:           # the test reaches the limits
        assert np.any(np.isclose(np.abs(held), np.broadcast_to(m.limit, held.shape), rtol=0, atol=1e-9))


@pytest.mark.parametrize("seed", range(4))
def test_actuator_kernels_equal_the_numpy_reference_in_mixed_batches(seed):
    names = list(ACTUATORS)
    pick = np.random.default_rng(200 + seed).choice(len(names), size=5, replace=False)
    _check_actuators([ACTUATORS[names[i]] for i in pick], seed=seed)


def test_a_lag_free_actuator_in_a_lagged_batch_holds_its_command():
    """The one intended change from the old numpy stage: per joint, not per batch."""
    bank = ActuatorBank([None, Actuators(bandwidth=100.0)], 1, T, T)
    st = bank.initial_state()
    y, st = bank.deliver(st, np.array([[5.0], [5.0]]))
    np.testing.assert_array_equal(y, [[5.0], [0.0]])
    y, st = bank.deliver(st, np.array([[5.0], [5.0]]))
    np.testing.assert_allclose(y, [[5.0], [5.0 * (1 - np.exp(-100.0 * T))]], rtol=1e-15)


def test_a_nan_command_stays_nan_through_saturation_and_rate_limit():
    bank = ActuatorBank([Actuators(limit=10.0, rate_limit=1e3)], 2, T, T)
    u, _ = bank.command(bank.initial_state(), np.array([[np.nan, 50.0]]))
    assert np.isnan(u[0, 0]) and u[0, 1] == pytest.approx(1.0)


# --------------------------------------------------------------------------- faults
FAULTS = {
    "healthy": [],
    "paper": [LossOfEffectiveness(1, 0.025, factor=0.5), LossOfEffectiveness(0, 0.03, factor=0.6)],
    "free swing": [LossOfEffectiveness(2, 0.01, factor=0.0)],
    "stuck, then stuck again": [StuckActuator(0, 0.02, end=0.05, torque=3.0), StuckActuator(0, 0.04, torque=-7.0)],
    "bias and drift": [BiasFault(1, 0.0, bias=2.5), DriftFault(1, 0.01, rate=20.0, floor=0.2),
                       BiasFault(2, 0.05, end=0.08, bias=-1.0)],
    "intermittent": [IntermittentFault(0, 0.005, factor=0.3, period=0.02, duty=0.4)],
    "locked, with torque faults": [LockedJoint(1, 0.03), LossOfEffectiveness(1, 0.0, factor=0.7),
                                   StuckActuator(2, 0.06, torque=1.5)],
    "everything": [LossOfEffectiveness(0, 0.01, factor=0.4), StuckActuator(1, 0.03, end=0.07, torque=4.0),
                   BiasFault(2, 0.02, bias=0.5), IntermittentFault(2, 0.0, factor=0.5, period=0.01),
                   DriftFault(0, 0.05, rate=5.0), LockedJoint(2, 0.09)],
}


def _check_faults(faults, seed):
    n = 3
    bank = FaultBank(faults, n)
    if bank.empty:                          # the loop skips the stage: nothing to compare
        return None
    tab = bank.table(np.arange(N * M) * (T / M))
    u = 100.0 * np.random.default_rng(seed).standard_normal((N * M, len(faults), n))
    out = np.array([FaultBank.apply_effect(tab, jj, u[jj]) for jj in range(N * M)])
    ref = np.array([ref_apply_effect(tab, jj, u[jj]) for jj in range(N * M)])
    _close(out, ref)
    for jj in (0, N * M // 2, N * M - 1):  # the single-time call is the same rule
        _close(bank.apply(jj * T / M, u[jj]), out[jj])
    return tab, u, out


@pytest.mark.parametrize("name", list(FAULTS))
def test_fault_kernel_equals_the_numpy_reference_alone(name):
    got = _check_faults([FAULTS[name]], seed=3)
    if got is None:
        assert name == "healthy"
        return
    tab, u, out = got
    if name == "stuck, then stuck again":  # the later override wins while both act
        jj = int(round(0.045 / (T / M)))
        assert out[jj, 0, 0] == -7.0
    if name == "free swing":
        assert np.all(out[-1, 0, 2] == 0.0)
    if name.startswith("locked"):          # the lock is the plant's; the torque rule is unchanged
        assert tab.locked is not None and tab.locked[-1, 0, 1]
        _close(out[-1, 0, 1], 0.7 * u[-1, 0, 1])


@pytest.mark.parametrize("seed", range(4))
def test_fault_kernel_equals_the_numpy_reference_in_mixed_batches(seed):
    names = list(FAULTS)
    pick = np.random.default_rng(300 + seed).choice(len(names), size=5, replace=False)
    _check_faults([FAULTS[names[i]] for i in pick], seed=seed)


# --------------------------------------------------------------------------- the closed loop
def _realistic_cases(B):
    """paper-realistic (its sensors, actuator limits, controller) shortened to 0.3 s,
    with a rate limit and lag, and faults of every torque type inside the run."""
    plant, case, opts = builtin_scenario("paper-realistic").build()
    opts = dataclasses.replace(opts, duration=0.3)
    cases = []
    assert case.sensors is not None
    for b in range(B):
        sens = dataclasses.replace(case.sensors, latency=b % 3, seed=1 + b,
                                   velocity="differentiated" if b != 1 else "measured")
        faults = [LossOfEffectiveness(1, 0.1, factor=0.5 - 0.1 * b), BiasFault(0, 0.05, bias=2.0),
                  StuckActuator(0, 0.2, end=0.25, torque=3.0), DriftFault(1, 0.15, rate=2.0, floor=0.3),
                  IntermittentFault(0, 0.02, factor=0.6, period=0.03)]
        cases.append(dataclasses.replace(case, sensors=sens, faults=faults,
                                         actuators=Actuators(limit=[150.0, 100.0], rate_limit=5e4,
                                                             bandwidth=300.0 + 50 * b)))
    return plant, cases, opts


@pytest.mark.parametrize("B", [1, 3])
def test_closed_loop_stages_equal_the_numpy_stages_fed_the_recorded_signals(B):
    """Inside the closed loop, the stages do what their numpy references do: fed the
    recorded true states (every period recorded, one plant step per period), the
    reference sensors give the recorded measurements; fed the recorded commands, the
    reference actuators give the recorded saturated commands and, with the reference
    fault rule, the recorded applied torques.  Every stage acted (quantised, delayed,
    saturated, lagged, faulty), so the comparison is not vacuous."""
    plant, cases, opts = _realistic_cases(B)
    out = simulation.simulate_batch(plant, cases, opts)
    res = [o.result for o in out]
    assert all(r is not None and not r.diverged for r in res)
    T = opts.control_dt
    q, v = np.stack([r.q for r in res], axis=1), np.stack([r.v for r in res], axis=1)        # (N, B, n)
    tau = np.stack([r.tau_cmd for r in res], axis=1)
    N = q.shape[0]
    sens = RefSensorBank([c.sensors for c in cases], plant.n, T)
    noise = sens.noise_table(0, N)
    st, qm, vm = sens.initial_state(q[0], v[0], None if noise is None else (noise[0][0], noise[1][0]))
    meas_q, meas_v = [qm], [vm]
    for k in range(1, N):
        qm, vm, st = sens.measure(st, q[k], v[k], None if noise is None else (noise[0][k], noise[1][k]))
        meas_q.append(qm)
        meas_v.append(vm)
    act = RefActuatorBank([c.actuators.resolve(plant.effort_limits) for c in cases], plant.n, T, opts.dt)
    bank = FaultBank([c.faults for c in cases], plant.n)
    effect = bank.table(np.arange(N) * opts.dt)
    a_state = act.initial_state()
    sat, applied = [], []
    for k in range(N):
        u_sat, a_state = act.command(a_state, tau[k])
        held, a_state = act.deliver(a_state, u_sat)
        sat.append(u_sat)
        applied.append(ref_apply_effect(effect, k, held))
    for b, r in enumerate(res):
        np.testing.assert_allclose(r.signals["q_meas"], np.array(meas_q)[:, b], rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.signals["v_meas"], np.array(meas_v)[:, b], rtol=0, atol=1e-9)
        np.testing.assert_allclose(r.signals["tau_sat"], np.array(sat)[:, b], rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.tau_applied, np.array(applied)[:, b], rtol=0, atol=1e-12)
        assert np.any(r.signals["tau_sat"] != r.tau_cmd)
        assert np.any(np.abs(r.tau_applied - r.signals["tau_sat"]) > 1e-6)
        assert np.any(r.signals["q_meas"] != r.q)
