"""Closed-loop behaviour of the controllers, the simulator's guarantees, and bad input.

Short runs (a few seconds, dt = 1 ms unless said) keep the suite fast; the 40 s paper
experiment is scripts/reproduce_paper.py's job.
"""

import numpy as np
import pytest

from dsmc_pin.controllers import CONTROLLERS, Controller, ControllerParams, StepOutput, make_controller
from dsmc_pin.controllers.base import sat
from dsmc_pin.disturbances import CallableDisturbance, RandomDisturbance, SensorNoise, paper_disturbance
from dsmc_pin.errors import DimensionError, ParameterError, SimulationDiverged, UnknownNameError
from dsmc_pin.faults import LossOfEffectiveness
from dsmc_pin.metrics import metrics_from_result
from dsmc_pin.references import ConstantReference, SinusoidReference, paper_reference
from dsmc_pin.simulation import simulate

Q0 = [0.5, 0.0]


def run(arm, name="dsmc", duration=3.0, faults=(), disturbance="paper", dt=1e-3, gains=None, **kw):
    ctrl = make_controller(name, arm, **(gains or {}))
    dist = paper_disturbance() if disturbance == "paper" else disturbance
    return simulate(arm, ctrl, paper_reference(), Q0, faults=list(faults), disturbance=dist,
                    duration=duration, dt=dt, **kw)


def k_settle(result, joint, onset, tol=0.02):
    """Seconds after onset from which |k̂ − k|/k stays <= tol (None if never)."""
    from dsmc_pin.plotting import true_effectiveness

    K = true_effectiveness(result)
    w = result.t >= onset
    rel = np.abs(result.estimates["k_hat"][w, joint] - K[w, joint]) / K[w, joint]
    bad = np.flatnonzero(rel > tol)
    if bad.size == 0:
        return 0.0
    if bad[-1] == rel.size - 1:
        return None
    return float(result.t[w][bad[-1] + 1] - onset)


# --------------------------------------------------------------------------- the corrected DSMC
@pytest.fixture(scope="module")
def faulted_run(paper_arm):
    """Fault on joint 2 (k = 0.5) at 3 s, the paper's disturbance, 7 s."""
    return run(paper_arm, duration=7.0, faults=[LossOfEffectiveness(1, 3.0, factor=0.5)])


@pytest.mark.slow
def test_dsmc_tracks_before_the_fault(faulted_run):
    m = faulted_run.metrics
    assert max(m["steady_max_error"]) <= 5e-3, m["steady_max_error"]
    assert not m["diverged"]


def test_dsmc_recovers_from_the_fault(faulted_run):
    f = faulted_run.metrics["faults"][0]
    assert f["peak_error"] <= 0.05, f
    assert f["recovery_time"] is not None and f["recovery_time"] <= 1.0, f


def test_dsmc_fault_estimate_converges(faulted_run):
    """The project's estimator target: k̂ within 5 % of k no later than 0.5 s after the
    onset and for the rest of the run; within 2 % of 1 before it and on the healthy joint."""
    kh = faulted_run.estimates["k_hat"]
    pre = (faulted_run.t > 0.5) & (faulted_run.t < 3.0)
    assert np.abs(kh[pre] - 1.0).max() <= 0.02, np.abs(kh[pre] - 1.0).max()
    settle = k_settle(faulted_run, 1, 3.0, tol=0.05)
    assert settle is not None and settle <= 0.5, settle
    assert faulted_run.metrics["faults"][0]["k_hat_settle_time"] == pytest.approx(settle, abs=2e-3)
    assert np.abs(kh[faulted_run.t > 6.0, 0] - 1.0).max() <= 0.02   # the healthy joint stays healthy


def test_metrics_online_equal_recomputed(faulted_run):
    online, offline = faulted_run.metrics, metrics_from_result(faulted_run)
    for key in ("rms_error", "max_abs_torque", "steady_max_error", "torque_total_variation", "k_hat_final",
                "k_hat_steady_min", "k_hat_steady_max"):
        np.testing.assert_allclose(online[key], offline[key], rtol=1e-12, err_msg=key)
    for a, b in zip(online["faults"], offline["faults"], strict=True):
        assert a["peak_error"] == pytest.approx(b["peak_error"], rel=1e-12)
        assert (a["recovery_time"] is None) == (b["recovery_time"] is None)


@pytest.mark.slow
def test_dsmc_torque_is_continuous_vs_sign_smc(paper_arm, faulted_run):
    smc = run(paper_arm, "smc-sign", duration=7.0, faults=[LossOfEffectiveness(1, 3.0, factor=0.5)])
    tv_dsmc = np.array(faulted_run.metrics["torque_total_variation"])
    tv_smc = np.array(smc.metrics["torque_total_variation"])
    assert np.all(tv_smc >= 10 * tv_dsmc), (tv_smc, tv_dsmc)
    # the largest torque step of the DSMC is small compared with the sign law's
    assert np.abs(np.diff(faulted_run.tau_cmd[1000:], axis=0)).max() \
        < 0.1 * np.abs(np.diff(smc.tau_cmd[1000:], axis=0)).max()


@pytest.mark.slow
def test_dsmc_without_adaptation_keeps_estimates_fixed(paper_arm):
    faults = [LossOfEffectiveness(1, 2.0, factor=0.5)]
    r = run(paper_arm, "dsmc-noadapt", duration=3.5, faults=faults)
    np.testing.assert_array_equal(r.estimates["k_hat"], 1.0)
    np.testing.assert_array_equal(r.estimates["d_hat"], 0.0)
    assert not r.diverged
    # what the estimator buys on the same fault: a peak at least 5 times smaller
    adaptive = run(paper_arm, duration=3.5, faults=faults)
    assert r.metrics["faults"][0]["peak_error"] > 5 * adaptive.metrics["faults"][0]["peak_error"]


@pytest.mark.slow
def test_total_loss_of_one_joint_is_recorded_not_hidden(paper_arm):
    # k = 0: the joint swings freely; k̂ is projected onto [k_min, 1] and cannot follow.
    r = run(paper_arm, duration=3.0, faults=[LossOfEffectiveness(1, 1.0, factor=0.0)])
    assert np.all(r.estimates["k_hat"] >= make_controller("dsmc", paper_arm).params.k_min - 1e-15)
    assert np.all(np.isfinite(r.q))
    np.testing.assert_array_equal(r.tau_applied[r.t >= 1.0, 1], 0.0)


@pytest.mark.slow
def test_ur5_runs_the_same_controller(ur5_arm):
    q0 = np.array([0.0, -1.2, 1.2, -1.5, -1.5, 0.0])
    ref = SinusoidReference.make([0.3, 0.3, 0.3, 0.3, 0.3, 0.3], [1.0, 1.2, 1.4, 1.6, 1.8, 2.0], 0.0, q0)
    ctrl = make_controller("dsmc", ur5_arm)
    r = simulate(ur5_arm, ctrl, ref, q0, faults=[LossOfEffectiveness(1, 1.0, factor=0.5),
                                                 LossOfEffectiveness("elbow_joint", 1.5, factor=0.6)],
                 duration=3.0, dt=1e-3)
    assert r.n == 6 and not r.diverged
    assert np.abs(r.error[r.t > 1.0]).max() < 0.01
    assert abs(r.estimates["k_hat"][-1, 1] - 0.5) < 0.05


@pytest.mark.slow
def test_model_mismatch_still_tracks(paper_arm):
    heavy = paper_arm.with_scaled_masses([1.05, 0.95])
    ctrl = make_controller("dsmc", heavy)
    r = simulate(paper_arm, ctrl, paper_reference(), Q0, disturbance=paper_disturbance(), duration=3.0)
    assert max(r.metrics["steady_max_error"]) < 5e-3
    assert r.meta["controller_arm"]["mass_scale"] == [1.05, 0.95]


# --------------------------------------------------------------------------- the printed law
def test_printed_law_does_not_track_even_with_perfect_knowledge(paper_arm):
    """AUDIT.md's finding, pinned: no fault, no disturbance, K̂ = K exactly, no adaptation."""
    ctrl = make_controller("paper-printed", paper_arm, adapt=False)
    r = simulate(paper_arm, ctrl, paper_reference(), Q0, duration=8.0, dt=2e-3)
    e = np.abs(r.error)
    assert e[r.t > 6.0].max() > 1.0, e.max()          # the arm does not follow q_d: radians off
    # The reason: the law does drive its own surface s = Lė + Pu towards zero, but on
    # s = 0 the torque is a pure velocity-error feedback u = −P⁻¹Lė with no position
    # term and no gravity compensation, so s → 0 does not imply e → 0.
    s = r.sliding["s"][1:]
    p = ctrl.params
    u = r.tau_cmd[:-1]                      # the torque held while s was measured
    ed = (r.v - r.v_ref)[1:]
    np.testing.assert_allclose(s, p.L * ed + p.P * u, atol=1e-9)     # eq. (4)
    late = r.t[1:] > 2.0
    assert np.abs(s[late]).mean() < 0.1 * np.abs(p.P * u[late]).mean()   # held near s = 0 ...


@pytest.mark.slow
def test_printed_law_with_faults_and_adaptation_diverges_and_says_when(paper_arm):
    ctrl = make_controller("paper-printed", paper_arm)
    r = simulate(paper_arm, ctrl, paper_reference(), Q0, disturbance=paper_disturbance(), duration=20.0,
                 dt=2e-3, q_max=100.0)
    assert r.diverged
    assert 0 < r.meta["diverged_time"] < 20.0
    assert "q_max" in r.meta["diverged_reason"]
    assert np.all(np.isfinite(r.q)) and r.t[-1] < r.meta["diverged_time"]
    with pytest.raises(SimulationDiverged, match="diverged at t ="):
        simulate(paper_arm, ctrl, paper_reference(), Q0, disturbance=paper_disturbance(), duration=20.0,
                 dt=2e-3, q_max=100.0, raise_on_divergence=True)


def test_printed_law_adaptive_laws_are_the_lyapunov_ones(paper_arm):
    """k̂̇ = Γ diag(u) M⁻¹ L s and û̇_d = η M⁻¹ L s, checked against an explicit M⁻¹."""
    ctrl = make_controller("paper-printed", paper_arm, gamma=2.0, eta=0.5)
    q = np.array([[0.3, -0.2]])
    v = np.array([[0.1, 0.4]])
    st = ctrl.initial_state(q, v, 1e-3)
    st.bound.S.u[:] = [[3.0, -1.0]]
    out = ctrl.step(st, 0.0, q, v, paper_reference().sample(0.0))
    s = out.diagnostics["s"][0]
    g_ls = np.linalg.inv(paper_arm.mass_matrix(q[0])) @ (-1.0 * s)
    new = out.state.bound.S
    np.testing.assert_allclose(new.k_hat[0], 1.0 + 1e-3 * 2.0 * np.array([3.0, -1.0]) * g_ls, atol=1e-14)
    np.testing.assert_allclose(new.d_hat[0], 1e-3 * 0.5 * g_ls, atol=1e-14)


# --------------------------------------------------------------------------- simulator properties
@pytest.mark.slow
def test_healthy_fault_changes_nothing(paper_arm):
    a = run(paper_arm, duration=1.5)
    b = run(paper_arm, duration=1.5, faults=[LossOfEffectiveness(0, 0.5, factor=1.0)])
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.tau_cmd, b.tau_cmd)


class _ZeroTorque(Controller):
    name = "zero"
    Params = ControllerParams

    def initial_state(self, q0, v0, period):
        return None

    def step(self, state, t, q, v, ref):
        return StepOutput(np.zeros_like(q), state, {})


@pytest.mark.parametrize("integrator,order", [("euler", 1), ("rk4", 4)])
def test_integrators_converge_at_their_order(paper_arm, integrator, order):
    """Manufactured solution q*(t): the torque RNEA(q*, q̇*, q̈*) is fed as u_d(t)."""
    def qs(t):
        return (np.array([0.4 * np.sin(2 * t), 0.3 * np.cos(3 * t)]),
                np.array([0.8 * np.cos(2 * t), -0.9 * np.sin(3 * t)]),
                np.array([-1.6 * np.sin(2 * t), -2.7 * np.cos(3 * t)]))

    dist = CallableDisturbance(lambda t: paper_arm.inverse_dynamics(*qs(t)), 2)
    errs = []
    for dt in (0.02, 0.01, 0.005):
        r = simulate(paper_arm, _ZeroTorque(paper_arm), ConstantReference([0.0, 0.0]), qs(0.0)[0], qs(0.0)[1],
                     disturbance=dist, duration=1.0, dt=dt, integrator=integrator, record_every=1)
        # r holds samples at k·dt for k < N; compare the last one
        errs.append(np.abs(r.q[-1] - qs(r.t[-1])[0]).max())
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(rates - order) < 0.35), (errs, rates)


def test_control_period_holds_the_torque(paper_arm):
    r = run(paper_arm, duration=0.5, dt=1e-3, control_dt=5e-3)
    assert r.t[1] - r.t[0] == pytest.approx(5e-3)
    assert r.meta["control_dt"] == 5e-3 and r.metrics["steps"] == 500


@pytest.mark.slow
def test_same_seed_same_numbers(paper_arm):
    def go(seed):
        ctrl = make_controller("dsmc", paper_arm)
        return simulate(paper_arm, ctrl, paper_reference(), Q0, disturbance=RandomDisturbance([0.5, 0.5], seed),
                        sensor_noise=SensorNoise([1e-5, 1e-5], [1e-4, 1e-4], seed + 1), duration=1.0)
    a, b, c = go(4), go(4), go(5)
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.array_equal(a.q, c.q)


def test_result_file_readable_by_numpy_alone(tmp_path, faulted_run):
    p = faulted_run.save(tmp_path / "r.npz")
    with np.load(p, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["q"], faulted_run.q)
        assert "est_k_hat" in z.files and "sl_sigma" in z.files
        import json

        assert json.loads(str(z["meta"]))["metrics"]["faults"][0]["onset"] == 3.0
    from dsmc_pin.results import load_result

    back = load_result(p)
    np.testing.assert_array_equal(back.tau_applied, faulted_run.tau_applied)
    assert back.fault_labels == faulted_run.fault_labels


def test_truncated_or_non_finite_result_files_are_refused(tmp_path, faulted_run):
    from dsmc_pin.errors import ResultFileError
    from dsmc_pin.results import load_result

    p = faulted_run.save(tmp_path / "r.npz")
    data = p.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ResultFileError, match="truncated or corrupt"):
        load_result(tmp_path / "cut.npz")
    bad = faulted_run.q.copy()
    bad[10, 0] = np.nan
    faulted_run.q, orig = bad, faulted_run.q
    try:
        faulted_run.save(tmp_path / "nan.npz")
    finally:
        faulted_run.q = orig
    with pytest.raises(ResultFileError, match="non-finite"):
        load_result(tmp_path / "nan.npz")


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kwargs,exc,match", [
    (dict(dt=0.0), ParameterError, "dt must be"),
    (dict(dt=float("nan")), ParameterError, "dt must be"),
    (dict(duration=-1.0), ParameterError, "duration must be"),
    (dict(control_dt=1.5e-3), ParameterError, "integer multiple"),
    (dict(integrator="leapfrog"), UnknownNameError, "valid integrators"),
    (dict(faults=[LossOfEffectiveness(0, 5.0, factor=0.5)]), ParameterError, "outside the run"),
    (dict(faults=[LossOfEffectiveness(3, 0.5, factor=0.5)]), UnknownNameError, "joints 0..1"),
])
def test_bad_simulation_input(paper_arm, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        run(paper_arm, duration=kwargs.pop("duration", 1.0), **kwargs)


def test_bad_initial_state_and_gains(paper_arm):
    ctrl = make_controller("dsmc", paper_arm)
    with pytest.raises(DimensionError, match=r"q0 must have shape \(2,\)"):
        simulate(paper_arm, ctrl, paper_reference(), [0.0, 0.0, 0.0], duration=0.1)
    with pytest.raises(ParameterError, match="rho1 must be > 0"):
        make_controller("dsmc", paper_arm, rho1=-1.0)
    with pytest.raises(ParameterError, match="lam_e must be finite"):
        make_controller("dsmc", paper_arm, lam_e=float("inf"))
    with pytest.raises(DimensionError, match="2 entries"):
        make_controller("dsmc", paper_arm, lam_e=[1.0, 2.0, 3.0])
    with pytest.raises(ParameterError, match="L must be < 0"):
        make_controller("paper-printed", paper_arm, L=1.0)
    with pytest.raises(UnknownNameError, match="valid controllers"):
        make_controller("pid", paper_arm)
    with pytest.raises(UnknownNameError, match="valid"):
        make_controller("dsmc", paper_arm, gain_typo=1.0)


def test_every_controller_runs(paper_arm):
    for name in CONTROLLERS:
        r = run(paper_arm, name, duration=0.3)
        assert r.metrics["steps"] == 300 or r.diverged, name


def test_bad_types_get_package_errors(paper_arm):
    from dsmc_pin.faults import BiasFault, IntermittentFault

    with pytest.raises(ParameterError, match="factor must be a number"):
        LossOfEffectiveness(0, 1.0, factor="abc")
    with pytest.raises(ParameterError, match="bias must be a number"):
        BiasFault(0, 1.0, bias=None)
    with pytest.raises(ParameterError, match="period must be a number"):
        IntermittentFault(0, 1.0, period="x")
    with pytest.raises(ParameterError, match="adapt must be true or false"):
        make_controller("dsmc", paper_arm, adapt="no")
    with pytest.raises(ParameterError, match="lam_e must be a number"):
        make_controller("dsmc", paper_arm, lam_e="x")
    with pytest.raises(ParameterError, match="q0 and v0 must be"):
        simulate(paper_arm, make_controller("dsmc", paper_arm), paper_reference(), ["a", 0.0], duration=0.1)
    with pytest.raises(ParameterError, match="integer multiple of the control"):
        run(paper_arm, duration=0.0105)
    with pytest.raises(ParameterError, match="record_every"):
        run(paper_arm, duration=0.1, record_every=-3)


def test_steady_error_is_null_when_its_window_is_empty(paper_arm):
    assert run(paper_arm, duration=0.5).metrics["steady_max_error"] is None


def test_sat_is_eq_14():
    np.testing.assert_allclose(sat(np.array([-3.0, -0.05, 0.0, 0.02, 9.0]), 0.1), [-1.0, -0.5, 0.0, 0.2, 1.0])
