"""The compiled DSMC, integrator and loop kernels against independent plain-numpy references.

* ``tests/reference/dsmc_numpy.py`` is the corrected DSMC written with whole-array numpy
  operations (the package's implementation before its kernels, with the momentum taken
  along the commanded motion and M(q±) q̇± from RNEA differences of the full model, not
  the gravity-free copy the package uses): closed-loop runs with ideal sensors, with the
  paper-realistic sensors and limits, with latency, and with a diagnosed free swing
  (the accommodated path) agree to 1e-9;
* RK4 and semi-implicit Euler against the textbook formulas written here with ``pin.aba``;
* the divergence test against a numpy statement of its rules;
* metrics read from the recorded histories equal those of the metrics buffer exactly.
"""

import dataclasses

import numba
import numpy as np
import pinocchio as pin
import pytest
from reference.dsmc_numpy import ReferenceDSMC

from dsmc_pin import Arm
from dsmc_pin.controllers import make_controller
from dsmc_pin.integrators import WORK_ROWS, get_stepper
from dsmc_pin.plant import plant_args
from dsmc_pin.scenarios import builtin_scenario
from dsmc_pin.sensors import Sensors
from dsmc_pin.simulation import SimOptions, simulate_batch
from dsmc_pin.watch import REASONS, WatchArgs, finite_row, state_code

TOL = 1e-9


def _short(name: str, D: float = 1.0, **changes):
    """A built-in scenario shortened to D s, its faults moved into the run."""
    faults = {"paper-fault": [{"type": "loss", "joint": 1, "onset": 0.5 * D, "factor": 0.5},
                              {"type": "loss", "joint": 0, "onset": 0.75 * D, "factor": 0.6}],
              "paper-realistic": [{"type": "loss", "joint": 1, "onset": 0.5 * D, "factor": 0.5},
                                  {"type": "loss", "joint": 0, "onset": 0.75 * D, "factor": 0.6}],
              "paper-free-swing": [{"type": "loss", "joint": 1, "onset": 0.4 * D, "factor": 0.0}]}[name]
    return builtin_scenario(name, duration=D, faults=faults, **changes).build()


def _compare(a, b, tol=TOL):
    for name in ("q", "v", "tau_cmd", "tau_applied"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.shape[0] > 0, name
        np.testing.assert_allclose(x, y, rtol=tol, atol=tol, err_msg=name)
    for k in a.estimates:
        np.testing.assert_allclose(a.estimates[k], b.estimates[k], rtol=tol, atol=tol, err_msg=k)
    for k in a.sliding:
        np.testing.assert_allclose(a.sliding[k], b.sliding[k], rtol=tol, atol=tol, err_msg=k)


def _run(plant, case, opts, controller=None):
    c = dataclasses.replace(case) if controller is None else dataclasses.replace(case, controller=controller)
    return simulate_batch(plant, [c], opts)[0]


@pytest.mark.parametrize("name", ["paper-fault", "paper-realistic",
                                  pytest.param("paper-free-swing", marks=pytest.mark.slow)])
def test_dsmc_kernel_equals_the_numpy_reference_in_closed_loop(name):
    plant, case, opts = _short(name)
    ctrl = case.controller
    ref = ReferenceDSMC(ctrl.arm, ctrl.params)
    a, b = _run(plant, case, opts), _run(plant, case, opts, ref)
    _compare(a.result, b.result)
    if name == "paper-free-swing":
        # the accommodated path ran: the joint was diagnosed and made passive
        assert a.metrics["lost_joints"] == b.metrics["lost_joints"] == ["joint2"]


@pytest.mark.slow
def test_dsmc_kernel_equals_the_reference_with_latency_and_a_batch():
    plant, case, opts = _short("paper-realistic")
    sens = [dataclasses.replace(case.sensors, latency=L, seed=3 + L) for L in (0, 2, 3)]
    cases = [dataclasses.replace(case, sensors=s) for s in sens]
    kern = simulate_batch(plant, [dataclasses.replace(c) for c in cases], opts)
    for c, k in zip(cases, kern, strict=True):
        ref = ReferenceDSMC(c.controller.arm, c.controller.params)
        r = _run(plant, c, opts, ref)
        _compare(k.result, r.result)
        alone = _run(plant, c, opts)       # one scenario alone = the same scenario in the batch
        _compare(alone.result, k.result, tol=1e-12)


@pytest.mark.parametrize("velocity", ["differentiated", "measured"])
def test_dsmc_kernel_equals_the_reference_when_the_observer_restarts(velocity):
    """A frozen encoder that resumes 0.5 s later: its reading jumps, the kinematic observer
    restarts at it and the estimator skips the period (DSMCParams.observer_reset); with a
    differentiated velocity the restart's second period takes the readings' difference.
    The kernel and the numpy reference agree, and the restart did run: with the gate out of
    reach (observer_reset = 1e3 rad) the run differs."""
    sensors = {"counts_per_rev": 2 ** 17, "q_std": 1e-5, "velocity": velocity, "latency": 2,
               **({"v_std": 1e-3} if velocity == "measured" else {})}
    plant, case, opts = builtin_scenario("paper-realistic", duration=1.5, sensors=sensors, faults=[
        {"type": "frozen_encoder", "joint": 1, "onset": 0.5, "end": 1.0}]).build()
    ctrl = case.controller
    a, b = _run(plant, case, opts), _run(plant, case, opts, ReferenceDSMC(ctrl.arm, ctrl.params))
    _compare(a.result, b.result)
    ungated = type(ctrl)(ctrl.arm, dataclasses.replace(ctrl.params, observer_reset=1e3))
    c = _run(plant, case, opts, ungated)
    assert np.abs(c.result.tau_cmd - a.result.tau_cmd).max() > 1.0


def _textbook_rk4(arm, q, v, us, dt):
    f = lambda q, v, u: pin.aba(arm.model, arm.data, q, v, u, pin.Convention.WORLD)  # noqa: E731
    a1 = f(q, v, us[0])
    q2, v2 = q + 0.5 * dt * v, v + 0.5 * dt * a1
    a2 = f(q2, v2, us[1])
    q3, v3 = q + 0.5 * dt * v2, v + 0.5 * dt * a2
    a3 = f(q3, v3, us[1])
    q4, v4 = q + dt * v3, v + dt * a3
    a4 = f(q4, v4, us[2])
    return q + dt / 6 * (v + 2 * v2 + 2 * v3 + v4), v + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)


def _stepper_rows(row):
    """The integrator's row kernel over every row (what the loop does per scenario)."""
    @numba.njit
    def rows(P, lock, lam):
        for b in range(P.Q.shape[0]):
            row(P, 0, b, lock, False, lam)
    return rows


@pytest.mark.parametrize("B", [1, 3, 40])
def test_integrator_kernels_equal_the_textbook_formulas(B):
    arm = Arm.paper()
    rng = np.random.default_rng(B)
    dt = 1e-3
    lock, lam = np.zeros(2, dtype=np.bool_), np.zeros(2)
    for integ in ("rk4", "euler"):
        stepper = get_stepper(integ)
        offsets = stepper.offsets(dt)
        Q, V = rng.normal(size=(B, 2)), rng.normal(size=(B, 2))
        P = plant_args(arm, Q.copy(), V.copy(), len(offsets), dt, 1, WORK_ROWS)
        rows = _stepper_rows(stepper.row)
        for _ in range(20):
            U = rng.normal(scale=20.0, size=(len(offsets), B, 2))
            P.U[:] = U
            rows(P, lock, lam)
            for b in range(B):
                if integ == "rk4":
                    qr, vr = _textbook_rk4(arm, Q[b], V[b], U[:, b], dt)
                else:
                    vr = V[b] + dt * pin.aba(arm.model, arm.data, Q[b], V[b], U[0, b], pin.Convention.WORLD)
                    qr = Q[b] + dt * vr
                np.testing.assert_allclose(P.Q[b], qr, rtol=0, atol=1e-13)
                np.testing.assert_allclose(P.V[b], vr, rtol=0, atol=1e-12)
            Q, V = P.Q.copy(), P.V.copy()


@numba.njit
def _codes(W, Q, V, qm, vm, tau, u, n, out):
    """The watch's rules in the order the period applies them: the sensors' output, the
    command, the torque after actuators and faults, then the state after the step."""
    for b in range(Q.shape[0]):
        if not (finite_row(qm[b]) and finite_row(vm[b])):
            out[b] = 1
        elif not finite_row(tau[b]):
            out[b] = 2
        elif not finite_row(u[b]):
            out[b] = 3
        else:
            out[b] = state_code(W, Q[b], V[b], n)


def test_the_divergence_codes_follow_their_rules():
    rng = np.random.default_rng(0)
    B, n = 200, 2
    arrs = [rng.normal(size=(B, n)) for _ in range(6)]
    for x in arrs:                       # sprinkle non-finite and large values
        x[rng.random((B, n)) < 0.05] = np.nan
        x[rng.random((B, n)) < 0.03] = np.inf
    Q, V, qm, vm, tau, u = arrs
    Q[rng.random((B, n)) < 0.05] = 5e3
    V[rng.random((B, n)) < 0.05] = -5e4
    codes = np.zeros(B, dtype=np.int64)
    W = WatchArgs(1e3, 1e4, np.ones(n, dtype=np.bool_), np.ones(B, dtype=np.bool_), np.zeros(B, np.int64),
                  np.zeros(B, np.int64))
    _codes(W, Q, V, qm, vm, tau, u, n, codes)
    fin = lambda x: np.isfinite(x).all(axis=1)  # noqa: E731
    rules = [~(fin(qm) & fin(vm)), ~fin(tau), ~fin(u), ~(fin(Q) & fin(V)),
             (np.abs(Q) > 1e3).any(axis=1), (np.abs(V) > 1e4).any(axis=1)]
    expect = np.zeros(B, dtype=np.int64)
    for c, r in reversed(list(enumerate(rules, start=1))):
        expect[r] = c                    # the first rule that applies wins
    np.testing.assert_array_equal(codes, expect)
    assert set(expect) >= {0, 1, 2, 3, 4} and set(REASONS) >= set(expect) - {0}
    # a continuous joint's angle has no bound
    W2 = W._replace(bounded=np.array([False, True]))
    big = np.array([5e3, 0.0])
    assert state_code(W, big, np.zeros(2), 2) == 5 and state_code(W2, big, np.zeros(2), 2) == 0


def test_metrics_from_the_recorded_block_equal_the_buffered_ones():
    plant, case, opts = _short("paper-realistic", 2.0)
    # blocks of tables are short at B = 64: several blocks, a scenario that diverges
    cases = [dataclasses.replace(case, sensors=dataclasses.replace(case.sensors, seed=s)) for s in range(3)]
    bad = dataclasses.replace(case, controller=make_controller("ctc-pd", plant), sensors=Sensors())
    rec = simulate_batch(plant, [dataclasses.replace(c) for c in cases], opts)
    norec = simulate_batch(plant, [dataclasses.replace(c, record=False) for c in cases], opts)
    for a, b in zip(rec, norec, strict=True):
        ma, mb = dict(a.metrics), dict(b.metrics)
        ma.pop("wall_time_s"), mb.pop("wall_time_s")
        assert ma == mb
    one = SimOptions(duration=2.0, dt=1e-3, q_max=0.9)      # the reference reaches 1 rad: retired
    d1 = simulate_batch(plant, [dataclasses.replace(bad)], one)[0]
    d2 = simulate_batch(plant, [dataclasses.replace(bad, record=False)], one)[0]
    assert d1.diverged and d2.diverged
    m1, m2 = dict(d1.metrics), dict(d2.metrics)
    m1.pop("wall_time_s"), m2.pop("wall_time_s")
    assert m1 == m2


def test_a_diagnosis_the_controller_cannot_feed_is_said_not_run():
    from dsmc_pin.diagnosis import DiagnosisParams

    plant, case, opts = _short("paper-fault")
    c = dataclasses.replace(case, controller=make_controller("ctc-pd", plant), diagnosis=DiagnosisParams())
    m = simulate_batch(plant, [c], opts)[0].metrics
    assert "no momentum residual" in m["diagnosis"] and "'ctc-pd'" in m["diagnosis"]
    assert "false_alarms" not in m and m["outcome"] == "ok"


def test_the_non_adaptive_preset_equals_the_reference():
    plant, case, opts = _short("paper-realistic")
    ctrl = make_controller("dsmc-noadapt", plant)
    c = dataclasses.replace(case, controller=ctrl)
    a = _run(plant, c, opts)
    b = _run(plant, c, opts, ReferenceDSMC(ctrl.arm, ctrl.params))
    _compare(a.result, b.result)
    assert np.all(a.result.estimates["k_hat"] == 1.0)


@pytest.mark.parametrize("dtype, ok", [(np.float32, True), (np.int64, True), (object, False), (complex, False)])
def test_a_controllers_torque_reaches_the_kernels_as_float64_or_is_refused(dtype, ok):
    from dsmc_pin.controllers.base import StepOutput
    from dsmc_pin.controllers.baselines import ComputedTorquePD
    from dsmc_pin.errors import DimensionError

    class Typed(ComputedTorquePD):
        name = "typed-ctc-pd"

        def step(self, state, t, q, v, ref):
            out = super().step(state, t, q, v, ref)
            return StepOutput(out.tau.astype(dtype), out.state, out.diagnostics)

    plant, case, _ = _short("paper-fault")
    c = dataclasses.replace(case, controller=Typed(plant), faults=[])
    opts = SimOptions(duration=0.05, dt=1e-3)
    if ok:
        r = simulate_batch(plant, [c], opts)[0]
        assert not r.diverged and r.result.tau_cmd.dtype == np.float64
    else:
        with pytest.raises(DimensionError, match="dtype"):
            simulate_batch(plant, [c], opts)
