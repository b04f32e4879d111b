"""The compiled kernels of the built-in baselines against their plain-numpy references.

Every built-in baseline (ctc-pd, ctc-pid, tde, adrc, smc-sign, smc-sat, paper-printed)
computes its per-period arithmetic in numba kernels; ``tests/reference/baselines_numpy.py``
holds the numpy implementations, written from the same equations with whole-array
operations.  Three checks:

1. the same ~200 measurements (a short closed-loop run of the paper arm) fed to both,
   B = 1 and B = 3 with different gains and measurements per scenario: torque and every
   diagnostic agree to 1e-9, and a step never changes the arrays of the state it is given;
2. a 0.5 s closed-loop simulate() of the paper-fault scenario (a fault moved into the
   window) with either: the trajectories agree to 1e-9;
3. a batch of three scenarios through the kernels equals the three single runs, to 1e-12.
"""

import dataclasses

import numpy as np
import pytest
from reference.baselines_numpy import reference_for

from dsmc_pin.controllers import make_controller
from dsmc_pin.controllers.base import ControllerParams
from dsmc_pin.controllers.baselines import clip_scalar, sat_scalar, sign_scalar
from dsmc_pin.faults import LossOfEffectiveness
from dsmc_pin.scenarios import builtin_scenario
from dsmc_pin.simulation import simulate, simulate_batch

TOL = 1e-9
NAMES = ["ctc-pd", "ctc-pid", "tde", "adrc", "smc-sign", "smc-sat", "paper-printed"]

#: Three gain sets per controller (a batch of three scenarios).  They reach the branches
#: of each law: the anti-windup clamp (i_max = 5) and K_i = 0 of ctc-pid, the low-pass
#: of tde, the d̂ clamp of adrc (d_max = 1), a wide and a narrow boundary layer.
GAINS = {
    "ctc-pd": [{}, {"kp": 100.0, "kd": 20.0}, {"kp": 36.0, "kd": 12.0}],
    "ctc-pid": [{}, {"ki": 0.0}, {"kp": 300.0, "kd": 30.0, "ki": 900.0, "i_max": 5.0}],
    "tde": [{}, {"kp": 100.0, "kd": 20.0, "estimate_bandwidth": 60.0}, {"estimate_bandwidth": 300.0}],
    "adrc": [{}, {"omega_o": 120.0, "d_max": 1.0}, {"kp": 36.0, "kd": 12.0, "omega_o": 30.0, "d_max": np.inf}],
    "smc-sign": [{}, {"lam": 4.0, "k": 40.0}, {"k_lin": 0.0, "k": 5.0}],
    "smc-sat": [{}, {"delta": 0.5}, {"delta": 5.0, "lam": 12.0}],
    "paper-printed": [{}, {"gamma": 3.0, "eta": 0.2, "delta": 0.01}, {"rho1": 1.0, "rho2": 0.0, "P": 2.0}],
}

#: Single-scenario variants outside the batch (fields a batch must share, optional gains).
SINGLE_VARIANTS = [
    ("ctc-pid", {"bumpless": False}),
    ("tde", {"m_bar": [0.4, 0.05]}),
    ("paper-printed", {"adapt": False, "k_hat0": 0.7, "d_hat0": 0.3}),
]


def _close(a, b, tol=TOL, what=""):
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol, err_msg=what)


@pytest.fixture(scope="module")
def scenario():
    return builtin_scenario("paper-fault").build()


@pytest.fixture(scope="module")
def measurements(scenario):
    """(t, q, v, (q_d, q̇_d, q̈_d)) of a 0.2 s closed-loop run of the paper arm: 200 periods.

    The run uses ``ctc-pid`` (not the scenario's DSMC) so that these tests depend only on
    the baselines; the sequence is input data, the same for kernel and reference."""
    plant, case, _ = scenario
    r = simulate(plant, make_controller("ctc-pid", case.controller.arm), case.reference, case.q0, case.v0,
                 disturbance=case.disturbance, duration=0.2, dt=1e-3)
    refs = [tuple(np.asarray(x, dtype=float) for x in case.reference.sample(t)) for t in r.t]
    return r.t, r.q, r.v, refs


def _rows(x, B):
    """B different measurements from one: row b is offset by b·(0.01, −0.02) rad or rad/s."""
    return x[None, :] + np.arange(B)[:, None] * np.array([0.01, -0.02])


def _controller(arm, name, gains_list):
    """The controller ``name`` with one gain set per scenario (stacked when several)."""
    ctrls = [make_controller(name, arm, **g) for g in gains_list]
    params = ControllerParams.stack([c.params for c in ctrls])
    return type(ctrls[0])(arm, params)


def _arrays(state):
    return [np.array(x, copy=True) for x in state if isinstance(x, np.ndarray)]


def _feed(ctrl, t, Q, V, refs, B, check_state=False):
    """Step ``ctrl`` through the sequence (rows from :func:`_rows`); the torques and
    diagnostics of every period.  The reference is a read-only (B, n) broadcast, as the
    simulator passes it."""
    st = ctrl.initial_state(_rows(Q[0], B), _rows(V[0], B), 1e-3)
    taus, diags = [], []
    for k in range(len(t)):
        q, v = _rows(Q[k], B), _rows(V[k], B)
        ref = tuple(np.broadcast_to(x, (B, x.shape[-1])) for x in refs[k])
        before = _arrays(st) if check_state else None
        out = ctrl.step(st, t[k], q, v, ref)
        if check_state:
            for a, b in zip(before, _arrays(st), strict=True):
                np.testing.assert_array_equal(a, b, err_msg="step changed the state it was given")
        assert out.tau.shape == (B, 2)
        taus.append(np.array(out.tau))
        diags.append({key: np.array(val) for key, val in out.diagnostics.items()})
        st = out.state
    return np.array(taus), diags


def _compare_feeds(a, b, tol=TOL):
    (tau_a, diag_a), (tau_b, diag_b) = a, b
    _close(tau_a, tau_b, tol, "tau")
    for k, (da, db) in enumerate(zip(diag_a, diag_b, strict=True)):
        assert set(da) == set(db), (k, sorted(da), sorted(db))
        for key in da:
            _close(da[key], db[key], tol, f"diagnostic {key!r} at period {k}")


# ------------------------------------------------------------------ 1. kernels against numpy
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("B", [1, 3])
def test_kernel_matches_numpy_reference_on_a_measurement_sequence(scenario, measurements, name, B):
    arm = scenario[1].controller.arm
    ctrl = _controller(arm, name, GAINS[name][:B])
    ref_ctrl = reference_for(ctrl)
    assert type(ref_ctrl).__module__ != type(ctrl).__module__
    t, Q, V, refs = measurements
    assert len(t) >= 200
    got = _feed(ctrl, t, Q, V, refs, B, check_state=True)
    want = _feed(ref_ctrl, t, Q, V, refs, B)
    _compare_feeds(got, want)
    assert np.all(np.isfinite(got[0])) and np.ptp(got[0], axis=0).min() > 1e-3   # the torque moves
    assert set(ctrl.estimate_keys) <= set(got[1][0])


@pytest.mark.parametrize(("name", "gains"), SINGLE_VARIANTS)
def test_kernel_matches_numpy_reference_for_the_single_scenario_variants(scenario, measurements, name, gains):
    arm = scenario[1].controller.arm
    ctrl = make_controller(name, arm, **gains)
    t, Q, V, refs = measurements
    _compare_feeds(_feed(ctrl, t, Q, V, refs, 1), _feed(reference_for(ctrl), t, Q, V, refs, 1))


def test_the_branches_the_gains_are_meant_to_reach_are_reached(scenario, measurements):
    """The batch gains are not idle: the PID clamp and the ADRC clamp hold at some period."""
    arm = scenario[1].controller.arm
    t, Q, V, refs = measurements
    _, diag = _feed(_controller(arm, "ctc-pid", GAINS["ctc-pid"]), t, Q, V, refs, 3)
    assert any(np.isclose(abs(d["z"][2]), 5.0, rtol=1e-12).any() for d in diag)
    _, diag = _feed(_controller(arm, "adrc", GAINS["adrc"]), t, Q, V, refs, 3)
    assert any(np.isclose(abs(d["d_hat"][1]), 1.0, rtol=1e-12).any() for d in diag)


@pytest.mark.parametrize("name", NAMES)
def test_a_joint_vector_reference_is_broadcast_over_the_batch(scenario, measurements, name):
    """A reference given as (n,) arrays (Reference.sample) acts as the same (B, n) reference."""
    arm = scenario[1].controller.arm
    ctrl = _controller(arm, name, GAINS[name])
    t, Q, V, refs = measurements
    q, v = _rows(Q[50], 3), _rows(V[50], 3)
    st = ctrl.initial_state(q, v, 1e-3)
    a = ctrl.step(st, t[50], q, v, refs[50])
    b = ctrl.step(st, t[50], q, v, tuple(np.tile(x, (3, 1)) for x in refs[50]))
    np.testing.assert_array_equal(a.tau, b.tau)
    for key in a.diagnostics:
        np.testing.assert_array_equal(a.diagnostics[key], b.diagnostics[key])


def test_scalar_switching_functions_follow_numpy_including_nan_and_inf():
    x = np.array([-np.inf, -3.0, -1.0, -0.2, -0.0, 0.0, 0.2, 1.0, 3.0, np.inf, np.nan])
    np.testing.assert_array_equal([sign_scalar(v) for v in x], np.sign(x))
    np.testing.assert_array_equal([sat_scalar(v, 0.5) for v in x], np.clip(x / 0.5, -1.0, 1.0))
    for lo, hi in [(-1.0, 2.0), (-np.inf, np.inf), (np.nan, 1.0), (-1.0, np.nan)]:
        np.testing.assert_array_equal([clip_scalar(v, lo, hi) for v in x], np.minimum(np.maximum(x, lo), hi))


# ------------------------------------------------------------------ 2. closed loop against numpy
def _fault_case(scenario, controller):
    """The paper-fault case with ``controller`` and its second fault moved into a 0.5 s run."""
    _, case, _ = scenario
    return dataclasses.replace(case, controller=controller, faults=[LossOfEffectiveness(1, 0.2, factor=0.5)],
                               meta={})


def _run(scenario, cases):
    plant, _, opts = scenario
    return simulate_batch(plant, cases, dataclasses.replace(opts, duration=0.5))


def _compare_results(a, b, tol):
    for field in ("t", "q", "v", "tau_cmd", "tau_applied"):
        _close(getattr(a, field), getattr(b, field), tol, field)
    for group in ("estimates", "sliding"):
        ga, gb = getattr(a, group), getattr(b, group)
        assert set(ga) == set(gb), (group, sorted(ga), sorted(gb))
        for key in ga:
            _close(ga[key], gb[key], tol, f"{group}[{key!r}]")


@pytest.mark.parametrize("name", NAMES)
def test_closed_loop_run_matches_the_numpy_reference(scenario, name):
    arm = scenario[1].controller.arm
    ctrl = make_controller(name, arm)
    (a,) = _run(scenario, [_fault_case(scenario, ctrl)])
    (b,) = _run(scenario, [_fault_case(scenario, reference_for(ctrl))])
    assert not a.diverged and not b.diverged
    assert len(a.result.t) >= 500
    _compare_results(a.result, b.result, TOL)


# ------------------------------------------------------------------ 3. batched equals single
@pytest.mark.parametrize("name", NAMES)
def test_batch_of_three_equals_three_single_runs(scenario, name):
    arm = scenario[1].controller.arm
    ctrls = [make_controller(name, arm, **g) for g in GAINS[name]]
    batch = _run(scenario, [_fault_case(scenario, c) for c in ctrls])
    assert len(batch) == 3
    for c, out in zip(ctrls, batch, strict=True):
        (single,) = _run(scenario, [_fault_case(scenario, c)])
        _compare_results(out.result, single.result, 1e-12)
    # the three scenarios differ (the gains reach the batch)
    assert not np.allclose(batch[0].result.tau_cmd, batch[1].result.tau_cmd)
