"""The fair baselines (ctc-pid, tde, adrc): closed-loop poles against closed forms,
tracking bounds derived from each design, and bad gains.

Every bound below is computed from the design (poles, observer bandwidth, M̄) and from
quantities of the arm and the reference that the test evaluates itself (Pinocchio's
M(q), inverse dynamics along the reference), never from an earlier run's output.  The
runs are short (<= 3 s, dt = T = 1 ms unless said) on the paper arm, with the paper
reference q_d = (cos πt, sin πt), q(0) = (0.5, 0) rad, q̇(0) = 0, so e(0) = (−0.5, 0) rad
and ė(0) = (0, −π) rad/s.
"""

import numpy as np
import pytest

from dsmc_pin.controllers import CONTROLLERS, PIDParams, make_controller
from dsmc_pin.controllers.adrc import ADRCParams, observer_gains
from dsmc_pin.controllers.pid import DEFAULT_POLES, gains_from_poles, slow_factor
from dsmc_pin.controllers.tde import TDEParams, default_m_bar, mass_matrix_batch
from dsmc_pin.disturbances import paper_disturbance
from dsmc_pin.errors import ParameterError, UnknownNameError
from dsmc_pin.references import paper_reference
from dsmc_pin.simulation import simulate

Q0 = np.array([0.5, 0.0])
E0 = np.array([-0.5, 0.0])            # q(0) − q_d(0)
ED0 = np.array([0.0, -np.pi])         # q̇(0) − q̇_d(0)
T = 1e-3
WINDOW = 1.5                          # s: the bounds are checked on [WINDOW, 3] s, after the start-up
JERK_REF = np.pi ** 3                 # sup |q⃛_d|, rad/s³


def run(arm, name, duration=3.0, dt=T, disturbance=None, **gains):
    return simulate(arm, make_controller(name, arm, **gains), paper_reference(), Q0, duration=duration, dt=dt,
                    disturbance=disturbance)


def pd_response(t):
    """e(t) of ë + 16ė + 64e = 0 (double pole −8) from (E0, ED0): (e0 + (ė0 + 8e0) t) e^{−8t}."""
    t = np.asarray(t)[:, None]
    return (E0 + (ED0 + 8 * E0) * t) * np.exp(-8 * t)


def pid_response(t, p=(-8.0, -8.0, -30.0)):
    """e(t) of the textbook PID loop (ξ(0) = 0): c1 e^{p3 t} + (c2 + c3 t) e^{p1 t}, p1 = p2.

    ë(0) = −K_d ė0 − K_p e0 with K_p, K_d from the poles' elementary symmetric polynomials.
    """
    p1, _, p3 = p
    kd = -sum(p)
    kp = p[0] * p[1] + p[0] * p[2] + p[1] * p[2]
    edd0 = -kd * ED0 - kp * E0
    # e = c1 e^{p3 t} + c2 e^{p1 t} + c3 t e^{p1 t}: e(0), ė(0), ë(0)
    A = np.array([[1.0, 1.0, 0.0], [p3, p1, 1.0], [p3 ** 2, p1 ** 2, 2 * p1]])
    c = np.linalg.solve(A, np.vstack([E0, ED0, edd0]))
    t = np.asarray(t)[:, None]
    return c[0] * np.exp(p3 * t) + (c[1] + c[2] * t) * np.exp(p1 * t)


def l1_norm(num, den, horizon=4.0, h=1e-4):
    """∫|h(t)| dt of the impulse response of num(s)/den(s) (strictly proper), by the exact
    transition matrix of a fine RK4 step on the controllable canonical form."""
    den = np.asarray(den, dtype=float) / den[0]
    num = np.concatenate([np.zeros(len(den) - 1 - len(num)), np.asarray(num, dtype=float)]) / 1.0
    m = len(den) - 1
    A = np.zeros((m, m))
    A[:-1, 1:] = np.eye(m - 1)
    A[-1] = -den[:0:-1]
    C = num[::-1]
    Ah = A * h
    Phi = np.eye(m) + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
    x = np.zeros(m)
    x[-1] = 1.0
    total = 0.0
    for _ in range(int(horizon / h)):
        y0 = C @ x
        x = Phi @ x
        total += 0.5 * (abs(y0) + abs(C @ x)) * h
    return total


def sup_minv_rows(arm):
    """max over q2 of Σ_j |M⁻¹(q)_ij| per joint i (M of this planar arm depends on q2 only)."""
    best = np.zeros(2)
    for q2 in np.linspace(-np.pi, np.pi, 361):
        best = np.maximum(best, np.abs(np.linalg.inv(arm.mass_matrix([0.0, q2]))).sum(axis=1))
    return best


def window(r):
    return r.t >= WINDOW


# ------------------------------------------------------------------ ctc-pid
def test_pid_default_gains_place_the_poles_of_the_corrected_dsmc():
    p = PIDParams()
    np.testing.assert_allclose([1.0, p.kd, p.kp, p.ki], np.poly([-8.0, -8.0, -30.0]), rtol=1e-14)
    assert (p.kd, p.kp, p.ki) == (46.0, 544.0, 1920.0)
    # the DSMC's own gains give the same polynomial: (s + Λ)(s + λ)(s + ρ1)
    from dsmc_pin.controllers import DSMCParams

    d = DSMCParams()
    np.testing.assert_allclose(np.poly([-float(d.lam_e), -float(d.lam_s), -float(d.rho1)]),
                               [1.0, p.kd, p.kp, p.ki], rtol=1e-14)
    q = PIDParams(poles=[-3.0, -5.0, -40.0])
    np.testing.assert_allclose([1.0, q.kd, q.kp, q.ki], np.poly([-3.0, -5.0, -40.0]), rtol=1e-14)
    # the slow factor: s³ + kd s² + kp s + ki = (s + 30)(s² + 16 s + 64)
    b, c = slow_factor(p.kp, p.kd, p.ki)
    np.testing.assert_allclose([b, c], [16.0, 64.0], rtol=1e-9)
    b, c = slow_factor(q.kp, q.kd, q.ki)
    np.testing.assert_allclose(np.polymul([1.0, 40.0], [1.0, b, c]), [1.0, q.kd, q.kp, q.ki], rtol=1e-9)
    # per-joint poles
    _, kd, ki = gains_from_poles([[-8, -8, -60], [-2, -3, -4]])
    np.testing.assert_allclose(kd, [76.0, 9.0])
    np.testing.assert_allclose(ki, [3840.0, 24.0])


@pytest.mark.slow
@pytest.mark.parametrize("bumpless", [False, True])
def test_pid_closed_loop_converges_to_the_analytic_response_as_the_period_shrinks(paper_arm, bumpless):
    """Exact model, no disturbance: the error of the sampled loop tends to the analytic
    response of its poles, first order in T (the zero-order hold is a T/2 delay).

    bumpless=False: the third-order response with ξ(0) = 0 (poles −8, −8, −30);
    bumpless=True: z(0) = 0 keeps the fast pole unexcited: the PD response of (−8, −8).
    """
    exact = pd_response if bumpless else pid_response
    dev = []
    for dt in (1e-3, 5e-4, 2.5e-4):
        # i_max = inf: with ξ(0) = 0 the start needs |z| = 480 rad/s², which the default clamp would cut
        r = run(paper_arm, "ctc-pid", duration=1.0, dt=dt, bumpless=bumpless, i_max=np.inf)
        dev.append(np.abs(r.error - exact(r.t)).max())
    # first-order convergence: halving T halves the deviation (within 25 %)
    assert 1.6 < dev[0] / dev[1] < 2.5 and 1.6 < dev[1] / dev[2] < 2.5, dev
    # and the deviation is O(T) small against the 0.5 rad initial error
    assert dev[2] < 2e-3 * 0.5, dev
    # wrong poles would not converge: the response of (−8, −8, −40) is far away
    if not bumpless:
        r = run(paper_arm, "ctc-pid", duration=1.0, dt=2.5e-4, bumpless=False, i_max=np.inf)
        assert np.abs(r.error - pid_response(r.t, (-8.0, -8.0, -40.0))).max() > 10 * dev[2]


def test_pid_tracks_the_paper_reference_within_its_disturbance_bound(paper_arm):
    """(s + 8)²(s + 30) E = s W: |e_i| <= |e_nom,i| + ||h||₁ sup|W_i| on [1.5, 3] s.

    W = M⁻¹ u_d + w_T: the paper disturbance (|u_d,j| <= 0.5 N·m) through M⁻¹, and the
    sampled-data error of the zero-order hold, |w_T| <= (T/2)(|q⃛_d| + |q⃛|) <= T π³
    after the start-up (q follows q_d).  h is the impulse response of s/((s+8)²(s+30)).
    """
    r = run(paper_arm, "ctc-pid", disturbance=paper_disturbance())
    assert not r.diverged
    h1 = l1_norm([1.0, 0.0], np.poly(list(DEFAULT_POLES)))
    W = 0.5 * sup_minv_rows(paper_arm) + T * JERK_REF
    w = window(r)
    bound = np.abs(pd_response(r.t[w])).max(axis=0) + h1 * W
    peak = np.abs(r.error[w]).max(axis=0)
    assert np.all(peak <= bound), (peak, bound)
    assert np.all(peak > 0.05 * bound), (peak, bound)        # the bound is not vacuous
    # the start-up is bumpless: the first torque is the PD(−8, −8) torque, not 3.1 kN·m
    assert np.abs(r.tau_cmd[0]).max() < 300.0


def test_pid_anti_windup_bounds_the_integral_term(paper_arm):
    ctrl = make_controller("ctc-pid", paper_arm, i_max=5.0)
    st = ctrl.initial_state(Q0[None], np.zeros((1, 2)), T)
    q, v = np.array([[1.5, 0.0]]), np.zeros((1, 2))
    qd = np.array([[0.0, 0.0]])
    zeros = np.zeros((1, 2))
    for k in range(2000):           # a constant 1.5 rad error held for 2 s would wind ξ up to 3 rad·s
        out = ctrl.step(st, k * T, q, v, (qd, zeros, zeros))
        st = out.state
        assert np.all(np.abs(out.diagnostics["z"]) <= 5.0 + 1e-12)
    assert np.abs(out.diagnostics["z"][0, 0]) == pytest.approx(5.0)     # the clamp is what held it


def test_pid_bad_gains_are_refused_by_name():
    with pytest.raises(ParameterError, match="kp must be > 0"):
        PIDParams(kp=-1.0)
    with pytest.raises(ParameterError, match="ki must be >= 0"):
        PIDParams(ki=-1.0)
    with pytest.raises(ParameterError, match=r"kd·kp must be > ki"):
        PIDParams(kp=1.0, kd=1.0, ki=5.0)
    with pytest.raises(ParameterError, match="poles must be finite and < 0"):
        PIDParams(poles=[-1.0, 2.0, -3.0])
    with pytest.raises(ParameterError, match="poles must be three"):
        PIDParams(poles=[-1.0, -2.0])
    with pytest.raises(ParameterError, match="either poles or kp"):
        PIDParams(poles=[-1.0, -2.0, -3.0], kp=5.0)
    with pytest.raises(ParameterError, match="i_max must be > 0"):
        PIDParams(i_max=0.0)
    with pytest.raises(UnknownNameError, match="valid"):
        PIDParams.from_dict({"kpp": 1.0})
    assert PIDParams.from_dict({"poles": [-1.0, -2.0, -3.0]}).ki == 6.0


# ------------------------------------------------------------------ tde
def test_tde_default_inertia_meets_hsias_condition_along_the_reference(paper_arm):
    """M̄ = α diag M(q0) with α = 1/λ_max(M(q0)⁻¹ diag M(q0)); the spectral radius of
    I − M(q)⁻¹M̄ stays < 1 along the reference, while the plain diagonal violates it."""
    M0 = paper_arm.mass_matrix(Q0)
    D = np.diag(np.diag(M0))
    alpha = 1.0 / np.max(np.linalg.eigvals(np.linalg.solve(M0, D)).real)
    m_bar = default_m_bar(paper_arm, Q0[None])[0]
    np.testing.assert_allclose(m_bar, alpha * np.diag(M0), rtol=1e-10)
    np.testing.assert_allclose(mass_matrix_batch(paper_arm, Q0[None])[0], M0, atol=1e-12)
    for t in np.linspace(0.0, 2.0, 81):
        qd = np.array([np.cos(np.pi * t), np.sin(np.pi * t)])
        rho = np.max(np.abs(np.linalg.eigvals(np.eye(2) - np.linalg.solve(paper_arm.mass_matrix(qd), np.diag(m_bar)))))
        assert rho < 1.0, (t, rho)
    rho_plain = np.max(np.abs(np.linalg.eigvals(np.eye(2) - np.linalg.solve(M0, D))))
    assert rho_plain > 1.0


def test_tde_with_the_plain_diagonal_inertia_diverges(paper_arm):
    r = run(paper_arm, "tde", duration=1.0, m_bar=np.diag(paper_arm.mass_matrix(Q0)).tolist())
    assert r.diverged


def test_tde_tracks_the_paper_reference_within_its_estimation_bound(paper_arm):
    """ë + 16ė + 64e = ε with, for a required torque u*(t) that varies slowly against the
    estimation loop, ε ≈ −T M̄⁻¹ u̇* (the estimate lags by one period; the geometric sum of
    (I − M̄M⁻¹)^j is (M̄M⁻¹)⁻¹).  So |e_i| <= |e_nom,i| + (T sup|u̇*_i|/m̄_i + T π³)/64 on
    [1.5, 3] s (1/64 = ∫ t e^{−8t} dt; T π³ the zero-order hold's error), with a factor
    1.25 for what the quasi-static sum neglects (T² ü* terms, q ≠ q_d: a few %).
    u* = RNEA(q_d, q̇_d, q̈_d) − u_d is evaluated along the reference by central differences.
    """
    dist = paper_disturbance()
    r = run(paper_arm, "tde", disturbance=dist)
    assert not r.diverged
    m_bar = default_m_bar(paper_arm, Q0[None])[0]
    ts = np.arange(WINDOW - 0.05, 3.0, 1e-3)
    h = 1e-5

    def u_star(t):
        qd = np.array([np.cos(np.pi * t), np.sin(np.pi * t)])
        vd = np.pi * np.array([-np.sin(np.pi * t), np.cos(np.pi * t)])
        return paper_arm.inverse_dynamics(qd, vd, -np.pi ** 2 * qd) - np.broadcast_to(dist.value(t), (2,))

    du = np.array([(u_star(t + h) - u_star(t - h)) / (2 * h) for t in ts])
    eps = T * np.abs(du).max(axis=0) / m_bar + T * JERK_REF
    w = window(r)
    bound = np.abs(pd_response(r.t[w])).max(axis=0) + 1.25 * eps / 64.0
    peak = np.abs(r.error[w]).max(axis=0)
    assert np.all(peak <= bound), (peak, bound)
    assert np.all(peak > 0.3 * bound), (peak, bound)          # the estimate of ε is the right size


def test_tde_bad_gains_are_refused_by_name():
    with pytest.raises(ParameterError, match="m_bar must be > 0"):
        TDEParams(m_bar=[1.0, -1.0])
    with pytest.raises(ParameterError, match="estimate_bandwidth must be > 0"):
        TDEParams(estimate_bandwidth=0.0)
    with pytest.raises(ParameterError, match="kd must be a number"):
        TDEParams(kd="fast")
    assert TDEParams(estimate_bandwidth=np.inf).estimate_bandwidth == np.inf


def test_tde_low_pass_keeps_rejecting_a_constant_offset(paper_arm):
    """With Ĥ filtered (ω_f = 200 rad/s) the estimate is still unbiased: the error of a
    constant torque offset at a constant reference goes to zero."""
    from dsmc_pin.disturbances import ConstantDisturbance
    from dsmc_pin.references import ConstantReference

    r = simulate(paper_arm, make_controller("tde", paper_arm, estimate_bandwidth=200.0), ConstantReference(Q0),
                 Q0, duration=2.0, disturbance=ConstantDisturbance([5.0, 2.0]))
    assert not r.diverged
    assert np.abs(r.error[r.t < 0.25]).max() > 1e-3          # the offset did act
    assert np.abs(r.error[r.t >= 1.75]).max() < 1e-5


# ------------------------------------------------------------------ adrc
def test_adrc_observer_gains_place_the_discrete_double_pole():
    for w in (10.0, 60.0, 300.0):
        L1, L2 = observer_gains(w, T)
        # error dynamics of (q̇ − z1, d − z2): [[1 − L1, T(1 − L1)], [−L2, 1 − L2 T]]
        A = np.array([[1 - L1, T * (1 - L1)], [-L2, 1 - L2 * T]])
        np.testing.assert_allclose(np.linalg.eigvals(A), [np.exp(-w * T)] * 2, rtol=1e-6)


def test_adrc_estimates_a_constant_disturbance_as_acceleration(paper_arm):
    """d = M(q)⁻¹ f: a constant 3 N·m, 1 N·m held at q = q0 is estimated exactly and the
    error returns to 0."""
    from dsmc_pin.disturbances import ConstantDisturbance
    from dsmc_pin.references import ConstantReference

    f = np.array([3.0, 1.0])
    r = simulate(paper_arm, make_controller("adrc", paper_arm), ConstantReference(Q0), Q0, duration=1.0,
                 disturbance=ConstantDisturbance(f))
    np.testing.assert_allclose(r.estimates["d_hat"][-1], np.linalg.solve(paper_arm.mass_matrix(r.q[-1]), f),
                               rtol=1e-5)
    assert np.abs(r.error[-1]).max() < 1e-5


def test_adrc_tracks_the_paper_reference_within_its_observer_bound(paper_arm):
    """(s² + 16s + 64) E = (1 − F) D + w_ref, F = ω²/(s+ω)² (ω = 60 rad/s), where D is the
    plant-model discrepancy in acceleration (M⁻¹u_d, |·| <= 0.5 Σ_j|M⁻¹_ij|, plus the hold's
    intra-period error (T/2)|q⃛|) and w_ref the sampled reference, |w_ref| <= (T/2)π³, which
    the observer cannot see (it is not a plant effect).  The observer's one-period delay
    adds T sup|Ḋ| <= T π · 0.5 Σ_j|M⁻¹_ij| through 1/(s+8)².  Checked on [1.5, 3] s."""
    r = run(paper_arm, "adrc", disturbance=paper_disturbance())
    assert not r.diverged
    h1 = l1_norm(np.polymul([1.0, 0.0], [1.0, 120.0]), np.polymul(np.poly([-8.0, -8.0]), np.poly([-60.0, -60.0])))
    Wd = 0.5 * sup_minv_rows(paper_arm)
    D = Wd + 0.5 * T * JERK_REF
    w = window(r)
    bound = np.abs(pd_response(r.t[w])).max(axis=0) + h1 * D + (0.5 * T * JERK_REF + T * np.pi * Wd) / 64.0
    peak = np.abs(r.error[w]).max(axis=0)
    assert np.all(peak <= bound), (peak, bound)
    assert np.all(peak > 0.05 * bound), (peak, bound)


def test_adrc_bad_gains_are_refused_by_name():
    with pytest.raises(ParameterError, match="omega_o must be > 0"):
        ADRCParams(omega_o=-60.0)
    with pytest.raises(ParameterError, match="omega_o must be finite"):
        ADRCParams(omega_o=np.inf)
    with pytest.raises(ParameterError, match="d_max must be > 0"):
        ADRCParams(d_max=0.0)


# ------------------------------------------------------------------ all three
@pytest.mark.parametrize("name", ["ctc-pid", "tde", "adrc"])
def test_baselines_are_registered_and_batch_like_single_runs(paper_arm, name):
    """Registered by name; a batch of two gain sets gives, per scenario, the single runs' numbers."""
    from dsmc_pin.simulation import Case, SimOptions, simulate_batch

    assert name in CONTROLLERS
    gains = {"ctc-pid": [{}, {"poles": [-6.0, -6.0, -40.0]}], "tde": [{}, {"kp": 36.0, "kd": 12.0}],
             "adrc": [{}, {"omega_o": 40.0}]}[name]
    ctrls = [make_controller(name, paper_arm, **g) for g in gains]
    opts = SimOptions(duration=0.3)
    batch = simulate_batch(paper_arm, [Case(c, paper_reference(), Q0) for c in ctrls], opts)
    for c, out in zip(ctrls, batch, strict=True):
        single = simulate(paper_arm, c, paper_reference(), Q0, duration=0.3)
        np.testing.assert_allclose(out.result.q, single.q, rtol=0, atol=1e-12)
        assert out.result.meta["controller"]["name"] == name


@pytest.mark.parametrize("name,estimate", [("tde", "h_hat"), ("adrc", "d_hat"), ("ctc-pid", None)])
def test_estimates_are_recorded_as_estimates(paper_arm, name, estimate):
    r = run(paper_arm, name, duration=0.05)
    assert r.meta["controller"]["estimate_keys"] == ([estimate] if estimate else [])
    if estimate:
        assert estimate in r.estimates and estimate not in r.sliding
    assert "s" in r.sliding


@pytest.mark.parametrize("name", ["ctc-pid", "tde", "adrc"])
def test_baselines_work_on_any_urdf_arm(ur5_arm, name):
    """Smoke test on UR5 (6 joints, M̄ of tde from its own M(q0)): starting on the
    reference, the error stays below 1 mrad (the paper-arm tests above derive the bounds)."""
    from dsmc_pin.references import SinusoidReference

    q0 = np.array([0.0, -1.0, 1.0, 0.0, 1.0, 0.0])
    ref = SinusoidReference.make([0.3] * 6, np.pi / 2, 0.0, q0)
    v0 = np.full(6, 0.3 * np.pi / 2)                      # q̇_d(0): the start is on the reference
    r = simulate(ur5_arm, make_controller(name, ur5_arm), ref, q0, v0, duration=1.0)
    assert not r.diverged
    assert np.abs(r.error).max() < 1e-3
