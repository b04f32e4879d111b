"""Test reference (plain numpy, the package's implementation before the compiled kernel):
the corrected adaptive dynamic sliding-mode fault-tolerant controller (the default).

The law, the momentum residual and the Kalman estimator it implements are derived in
the package's module doc (dsmc_pin/controllers/dsmc.py) and docs/corrections.md; this
file restates them in whole-array numpy, independently of the kernels, so that the
tests can compare the two on closed loops.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from dsmc_pin.controllers.base import Controller, StepOutput, joint_constant, sat
from dsmc_pin.controllers.dsmc import AdaptiveDSMC, DSMCParams, _observer_gains  # set-up, not a per-period rule
from dsmc_pin.errors import ParameterError
from reference import check_rows

__all__ = ["ReferenceDSMC"]


class _Constants(NamedTuple):
    """Per-run constants, computed once in :meth:`AdaptiveDSMC.initial_state`."""

    T: float
    lam_sum: np.ndarray       # Λ + λ, (B, n)
    lam_prod: np.ndarray      # λΛ
    lam_e: np.ndarray
    rho1: np.ndarray
    rho2: np.ndarray
    delta: np.ndarray
    i_gain: np.ndarray        # ρ1 λΛ
    u_max: np.ndarray
    a: float                  # observer pole 1 − K_O T
    F: np.ndarray             # (3, 3) KF transition
    Qn: np.ndarray            # (3, 3) process noise
    r_var: float
    lat: np.ndarray           # (B, 1) latency of each scenario, periods (int)
    Ko: np.ndarray            # (B, n, 2, 2) steady-state gain of the kinematic observer
    observe: bool             # False: no scenario has an observer
    observed: np.ndarray      # (B, n) bool: the joints whose measurements are filtered
    n_c: float                # long-run variance factor of the residual's noise, (1 + a)/(1 − a)


class DSMCState(NamedTuple):
    """Evolving state of :class:`AdaptiveDSMC`; arrays are (B, n) unless said otherwise."""

    c: _Constants
    started: bool
    e0: np.ndarray            # e(0), ė(0): z(0) = 0
    ed0: np.ndarray
    I: np.ndarray             # integral part of z, rad/s²
    z: np.ndarray             # sliding integrator, rad/s²
    Sigma_prev: np.ndarray    # ∫σ at the last period (for σ̂ in sat)
    q_hat: np.ndarray         # kinematic observer: position and velocity fed back
    v_hat: np.ndarray
    a_hist: np.ndarray        # (L + 1, B, n) accelerations a_r + z commanded, newest last
    u_hist: np.ndarray        # (L + 1, B, n) commands after saturation, N·m, newest last
    p_prev: np.ndarray        # generalized momentum at the last period, N·m·s
    beta_prev: np.ndarray     # Ṁq̇ − h at the last period, N·m
    r: np.ndarray             # momentum residual, N·m
    phi: np.ndarray           # filtered regressor F[u_c], N·m
    x: tuple                  # Kalman state (k, b, ḃ), each (B, n)
    P: tuple                  # its covariance, entries (p00, p01, p02, p11, p12, p22), each (B, n)
    cusum: np.ndarray         # CUSUM statistic
    hold: np.ndarray          # periods left of the post-alarm re-learning window
    r_var: np.ndarray         # innovation-based estimate of the residual's noise variance
    armed: np.ndarray         # (B, 1) bool: the start-up transient is over, the estimator runs
    phi_mean: np.ndarray      # running mean and variance of φ over excitation_time (excitation)
    phi_var: np.ndarray
    passive: np.ndarray       # (B, n) bool: joints accommodated as passive (free swing, stuck)
    locked: np.ndarray        # (B, n) bool: joints accommodated as locked
    k_law: np.ndarray         # the gain the law uses (follows x[0] while confident, slew-limited)
    held: np.ndarray          # 0: k̂ estimated; 1: held, low excitation (or not armed); 2: held, not confident
    b_law: np.ndarray         # the b̂ the law uses (follows x[1] except while held for confidence, slew-limited)
    probe: np.ndarray | None = None   # (B, n) the diagnosis's probe, commanded to passive and locked joints
    jumped: np.ndarray | None = None  # (B, n) bool: the observer restarted at a jumped reading last period


class ReferenceDSMC(Controller):
    """Corrected adaptive dynamic sliding-mode fault-tolerant controller (see module doc)."""

    name = "dsmc-numpy-reference"
    Params = DSMCParams
    params: DSMCParams
    estimate_keys = ("k_hat", "d_hat", "k_var", "k_est", "k_held", "d_est")
    accommodates = True

    def informed(self, hardware):
        """Told the hardware as the package's DSMC is (the same parameters filled in)."""
        told = AdaptiveDSMC(self.arm, self.params).informed(hardware)
        return self if told.params is self.params else type(self)(self.arm, told.params)

    def residual_filter(self):
        return AdaptiveDSMC(self.arm, self.params).residual_filter()

    def initial_state(self, q0, v0, period):
        p, B, n, T = self.params, q0.shape[0], self.n, float(period)
        if p.observer_gain * T >= 1.0:
            raise ParameterError(f"DSMCParams.observer_gain · control period = {p.observer_gain * T:g} must be < 1 "
                                 f"(observer_gain < {1.0 / T:g} 1/s at T = {T:g} s)")
        j = lambda x: joint_constant(x, B, n)  # noqa: E731
        a = 1.0 - p.observer_gain * T
        F = np.array([[1.0, 0.0, 0.0],
                      [0.0, 1.0, T],
                      [0.0, 0.0, 1.0]])
        Qn = np.diag([p.k_rate ** 2 * T, 0.0, p.b_jerk ** 2 * T])
        c = _Constants(T, j(p.lam_e + p.lam_s), j(p.lam_s * p.lam_e), j(p.lam_e), j(p.rho1), j(p.rho2), j(p.delta),
                       j(p.rho1 * p.lam_s * p.lam_e), j(p.u_max), a, F, Qn, p.sigma_r ** 2,
                       j(p.latency)[:, :1].astype(np.intp),
                       *_observer_gains(j(p.q_noise), j(p.v_noise), p.observer_bandwidth, T),
                       p.noise_correlation if p.noise_correlation > 0 else (1.0 + a) / (1.0 - a))
        zeros = np.zeros((B, n))
        x = (np.ones((B, n)), zeros, zeros)
        # covariance entries (p00, p01, p02, p11, p12, p22): k certain-ish, b a few N·m
        P = (np.full((B, n), p.p_k0), zeros, zeros, np.full((B, n), 4.0), zeros, np.full((B, n), 4.0))
        p0, beta0 = self._momentum_terms(q0, v0, np.zeros_like(q0))
        hist = np.zeros((int(np.max(p.latency)) + 1, B, n))
        return DSMCState(c, False, zeros, zeros, zeros, zeros, zeros, q0.copy(), v0.copy(), hist, hist, p0, beta0,
                         zeros, zeros, x, P, zeros, zeros, np.full((B, n), p.sigma_r ** 2),
                         np.zeros((B, 1), dtype=bool), zeros, zeros,
                         np.zeros((B, n), dtype=bool), np.zeros((B, n), dtype=bool), np.ones((B, n)), np.ones((B, n)),
                         np.zeros((B, n)))

    def _momentum_terms(self, q, v, a):
        """p = M(q) q̇ and β = Ṁ q̇ − h(q, q̇) by a central difference along the motion
        (q ± ε q̇, q̇ ± ε a): M(q±) q̇± from RNEA(q±, 0, q̇±) − RNEA(q±, 0, 0) of the full model."""
        arm, eps = self.arm, 1e-5
        zero = np.zeros_like(q)
        qp, qm, vp, vm = q + eps * v, q - eps * v, v + eps * a, v - eps * a
        Rp = arm.rnea_batch(qp, zero, vp) - arm.rnea_batch(qp, zero, zero)
        Rm = arm.rnea_batch(qm, zero, vm) - arm.rnea_batch(qm, zero, zero)
        return 0.5 * (Rp + Rm), (Rp - Rm) / (2.0 * eps) - arm.rnea_batch(q, v, a)

    def step(self, state: DSMCState, t, q, v, ref):
        check_rows(q.shape[0], self.n, q, v, *np.broadcast_arrays(*ref, q)[:3])
        c, prm = state.c, self.params
        qd, vd, ad = ref
        T = c.T
        # The measurement (q, v) is of time t − L T; u_del is the command of its period.
        # The histories hold the last Lmax + 1 periods, newest last; a scenario with
        # latency L reads entry Lmax − L (the same numbers alone and in a batch).
        a_hist, u_hist = state.a_hist, state.u_hist
        Lmax = a_hist.shape[0] - 1
        first = Lmax - c.lat                                   # (B, 1)
        rows = np.arange(q.shape[0])[:, None]
        u_del = u_hist[first, rows, np.arange(self.n)[None, :]] if Lmax else u_hist[0]
        if state.started and c.observe:
            # Kinematic observer at the measurement's time: predict with the acceleration
            # commanded then, correct with the measured position and velocity.
            a_del = a_hist[first, rows, np.arange(self.n)[None, :]] if Lmax else a_hist[0]
            qp = state.q_hat + T * state.v_hat + (0.5 * T * T) * a_del
            vp = state.v_hat + T * a_del
            iq, iv = q - qp, np.where(np.isfinite(v), v - vp, 0.0)
            # A reading that jumped beyond any motion the model could have missed restarts
            # the observer at it (the velocity: measured, else the prediction).
            measured_v = c.Ko[..., 1, 1] > 0.0
            jump = c.observed & ((np.abs(iq) > prm.observer_reset)
                                 | (measured_v & (np.abs(iv) > prm.observer_reset * prm.observer_bandwidth)))
            # Joints with ideal sensors are fed back exactly as measured (alone or batched).
            q_hat = np.where(c.observed, np.where(jump, q, qp + c.Ko[..., 0, 0] * iq + c.Ko[..., 0, 1] * iv), q)
            # (the second period of a restart without a measured velocity: the readings' difference)
            jumped = state.jumped if state.jumped is not None else np.zeros_like(q, dtype=bool)
            v_restart = np.where(measured_v, v, np.where(jumped, (q - state.q_hat) / T, vp))
            v_hat = np.where(c.observed, np.where(jump, v_restart,
                                                  vp + c.Ko[..., 1, 0] * iq + c.Ko[..., 1, 1] * iv), v)
            reset_row = jump.any(axis=1, keepdims=True)
            v_hat = np.clip(v_hat, -prm.velocity_cap, prm.velocity_cap)     # the observer's velocity cap
        else:
            q_hat, v_hat = q, v
            jump = np.zeros_like(q, dtype=bool)
            reset_row = np.zeros((q.shape[0], 1), dtype=bool)
        # ... and forward over the latency with the accelerations commanded since.
        q_now, v_now = q_hat, v_hat
        for i in range(1, Lmax + 1):
            late = i > first                                   # this step is within the row's latency
            q_now = np.where(late, q_now + T * v_now + (0.5 * T * T) * a_hist[i], q_now)
            v_now = np.where(late, np.clip(v_now + T * a_hist[i], -prm.velocity_cap, prm.velocity_cap), v_now)
        e, ed = q_now - qd, v_now - vd
        if not state.started:
            e0, ed0 = e, ed
        else:
            e0, ed0 = state.e0, state.ed0
        a_r = ad - c.lam_sum * ed - c.lam_prod * e
        s = ed + c.lam_e * e
        # ∫σ dt up to its initial value: ė + (Λ + λ) e + λΛ ∫e (the last term is in I).
        Sigma_pd = (ed - ed0) + c.lam_sum * (e - e0)
        x, P, cusum, r, phi, hold, r_var = (state.x, state.P, state.cusum, state.r, state.phi, state.hold,
                                            state.r_var)
        armed = state.armed
        k_law, held, b_law = state.k_law, state.held, state.b_law
        phi_mean, phi_var = state.phi_mean, state.phi_var
        I = state.I
        if state.started:
            sigma_hat = (Sigma_pd - state.Sigma_prev) / c.T + c.lam_prod * e
            # Anti-windup: integrate only where the last command was not saturated, or
            # where integrating moves the command back from the limit.
            dI = c.T * (c.i_gain * e + c.rho2 * sat(sigma_hat, c.delta))
            u_last = u_hist[-1]
            pushing = (np.abs(u_last) >= c.u_max) & (np.sign(dI) == -np.sign(u_last))
            I = np.where(pushing, I, I + dI)
            if prm.adapt:
                # The momentum is taken of the observer's (q̂, q̂̇) at the measurement's time:
                # with raw sensors (ideal, or no observer) these are the measurements; along
                # the commanded acceleration a_r + z (z does not depend on the estimates).
                z_a = -c.rho1 * Sigma_pd - I
                z_a = np.minimum(np.maximum(z_a, -prm.z_max), prm.z_max)
                pk, beta = self._momentum_terms(q_hat, v_hat, a_r + z_a)
                rho = (pk - state.p_prev) / c.T - u_del - 0.5 * (beta + state.beta_prev)
                r = c.a * r + (1.0 - c.a) * rho
                phi = c.a * phi + (1.0 - c.a) * u_del
                w_ex = c.T / prm.excitation_time
                phi_mean = phi_mean + w_ex * (phi - phi_mean)
                phi_var = (1.0 - w_ex) * phi_var + w_ex * (phi - phi_mean) ** 2
                armed = state.armed | (np.abs(e) < prm.arm_error).all(axis=1, keepdims=True)
                if armed.any():
                    xn, Pn, cn, hn, rn = self._kalman(x, P, cusum, hold, r_var, phi, r + phi, c, prm,
                                                      phi_var > prm.u_gate ** 2)
                    if armed.all():
                        x, P, cusum, hold, r_var = xn, Pn, cn, hn, rn
                    else:
                        x = tuple(np.where(armed, a, b) for a, b in zip(xn, x, strict=True))
                        P = tuple(np.where(armed, a, b) for a, b in zip(Pn, P, strict=True))
                        cusum, hold, r_var = (np.where(armed, a, b) for a, b in ((cn, cusum), (hn, hold),
                                                                                  (rn, r_var)))
                # The law's gain follows the estimate only while it is excited and confident,
                # at most k_slew in ln k per second; otherwise it holds (1 before any estimate).
                excited = phi_var > prm.u_gate ** 2
                held = np.where(~armed | ~excited, 1.0, np.where(P[0] > prm.k_confident ** 2, 2.0, 0.0))
                step = np.exp(prm.k_slew * c.T)
                k_t = np.minimum(np.maximum(x[0], prm.k_min), prm.k_max)
                k_t = np.where(np.abs(k_t - 1.0) < prm.k_deadband, 1.0, k_t)   # the dead band around 1
                # after an alarm (hold > 0: the gain changed) and until confident: the
                # estimate where it moves the gain towards 1, else held
                towards = (hold > 0) & ((x[0] - k_law) * (1.0 - k_law) > 0.0)
                k_e = np.where(k_law < 1.0, np.minimum(x[0], 1.0), np.maximum(x[0], 1.0))   # not past 1
                k_t = np.where(held == 0.0, k_t, np.where(towards, k_e, k_law))
                k_law = np.minimum(np.maximum(k_t, k_law / step), k_law * step)
                # the law's b̂: the filter's, except while k is held for confidence (then it
                # holds), rejoining at most b_slew T per period
                db = np.clip(x[1] - b_law, -prm.b_slew * c.T, prm.b_slew * c.T)
                b_law = np.where(held != 2.0, b_law + db, b_law)
                if reset_row.any():
                    # the observer restarted at a jumped reading: the momentum is re-anchored
                    # and nothing is learnt this period (the law's k̂ and b̂ hold)
                    old = (state.r, state.phi, state.phi_mean, state.phi_var, state.armed, state.cusum,
                           state.hold, state.r_var, state.k_law, state.held, state.b_law)
                    (r, phi, phi_mean, phi_var, armed, cusum, hold, r_var, k_law, held, b_law) = (
                        np.where(reset_row, o, nw) for o, nw in zip(old, (r, phi, phi_mean, phi_var, armed, cusum,
                                                                          hold, r_var, k_law, held, b_law),
                                                                    strict=True))
                    x = tuple(np.where(reset_row, o, nw) for o, nw in zip(state.x, x, strict=True))
                    P = tuple(np.where(reset_row, o, nw) for o, nw in zip(state.P, P, strict=True))
            else:
                pk, beta = state.p_prev, state.beta_prev
        else:
            sigma_hat = np.zeros_like(q)
            pk, beta = state.p_prev, state.beta_prev
        z = -c.rho1 * Sigma_pd - I
        # Anti-windup on |z| <= z_max: the integral part absorbs the clamp.
        z_cl = np.minimum(np.maximum(z, -prm.z_max), prm.z_max)
        I = I + (z - z_cl)
        z = z_cl
        k_hat = k_law if prm.adapt else np.ones_like(q)
        b_hat = b_law if prm.adapt else np.zeros_like(q)
        if state.passive.any() or state.locked.any():
            tau, a_acc = self._accommodated(state, q_now, v_now, a_r + z, k_hat, b_hat, r + phi)
        else:
            tau, a_acc = (self.arm.rnea_batch(q_now, v_now, a_r + z) - b_hat) / k_hat, None
        u_c = np.minimum(np.maximum(tau, -c.u_max), c.u_max)
        # The observer predicts with the acceleration the *saturated* command gives in the
        # model: a_r + z + M⁻¹ k̂ (u_c − τ) (= a_r + z while nothing saturates).
        a_pred = a_r + z if a_acc is None else a_acc
        if c.observe and np.any(u_c != tau):
            a_pred = a_pred + np.where(c.observed, self.arm.minv_batch(q_now, k_hat * (u_c - tau)), 0.0)
        a_hist = np.concatenate([a_hist[1:], a_pred[None]])
        u_hist = np.concatenate([u_hist[1:], u_c[None]])
        new = DSMCState(c, True, e0, ed0, I, z, Sigma_pd, q_hat, v_hat, a_hist, u_hist, pk, beta, r, phi, x, P,
                        cusum, hold, r_var, armed, phi_mean, phi_var, state.passive, state.locked, k_law, held,
                        b_law, jumped=jump)
        return StepOutput(tau, new, {"s": s, "sigma": sigma_hat, "z": z, "k_hat": k_hat, "d_hat": b_hat,
                                     "k_var": P[0], "residual": r, "k_est": x[0], "k_held": held,
                                     "d_est": x[1]})

    # ------------------------------------------------------------------ accommodation
    #: Diagnosis codes (dsmc_pin.diagnosis.Diagnoser.CODES) that make a joint passive or locked.
    PASSIVE_CODES = (2, 4)      # free swing, stuck actuator
    LOCKED_CODES = (3,)         # locked joint

    def accommodate(self, state: DSMCState, codes: np.ndarray, probe: np.ndarray | None = None) -> DSMCState:
        """Reconfigure on a diagnosis (codes (B, n), see :mod:`dsmc_pin.diagnosis`).

        A free-swinging or stuck joint becomes *passive*: its command is 0 and the other
        joints are controlled by collocated partial feedback linearisation on the full
        coupled dynamics; a locked joint is held in the model (q̇ = q̈ = 0) and the others
        keep tracking on the reduced dynamics.  Partial losses and biases need no
        reconfiguration (the estimator handles them).  At least one joint must stay
        active per scenario; otherwise nothing is changed (there is nothing to control).
        A lost joint is commanded ``probe`` (the diagnosis's bounded probe; 0 if None).
        """
        passive = np.isin(codes, self.PASSIVE_CODES)
        locked = np.isin(codes, self.LOCKED_CODES)
        lost = passive | locked
        keep = lost.all(axis=1, keepdims=True)         # no joint left: do not reconfigure
        passive, locked = passive & ~keep, locked & ~keep
        return state._replace(passive=passive, locked=locked,
                              probe=None if probe is None else np.where(passive | locked, probe, 0.0))

    # The accommodated law, in numpy (the package's is the kernel dsmc._accommodated_row):
    # the accommodation's physics is checked in tests/test_accommodation.py.
    def _accommodated(self, state: DSMCState, q, v, a_des, k_hat, b_hat, delivered):
        """Torques with passive and locked joints (see :meth:`accommodate`).

        Partition the joints into active A, passive P (delivering τ_P, estimated as the
        residual plus the filtered command, ``delivered``) and locked L (q̇_L = q̈_L = 0):

            q̈_P = M_PP⁻¹ (τ_P − h_P − M_PA a_A),    τ_A = M_AA a_A + M_AP q̈_P + h_A,

        with a_A the desired accelerations of the active joints and h = RNEA(q, q̇_L=0, 0).
        Returns the commands u (passive and locked joints 0) and the accelerations the
        model then predicts (for the kinematic observer).  A rare path (after a
        diagnosis), in numpy: per scenario, a few small solves.
        """
        B, n = q.shape
        v = np.where(state.locked, 0.0, v)
        a_cmd = np.where(state.locked, 0.0, a_des)
        tau = (self.arm.rnea_batch(q, v, a_cmd) - b_hat) / k_hat
        acc = a_cmd.copy()
        rows = np.flatnonzero(state.passive.any(axis=1))
        if rows.size:
            h = self.arm.rnea_batch(q[rows], v[rows], np.zeros((rows.size, n)))
            for r_i, b in enumerate(rows):
                P = np.flatnonzero(state.passive[b])
                A = np.flatnonzero(~state.passive[b] & ~state.locked[b])
                M = self.arm.mass_matrix(q[b])
                aA = a_cmd[b, A]
                aP = np.linalg.solve(M[np.ix_(P, P)], delivered[b, P] - h[r_i, P] - M[np.ix_(P, A)] @ aA)
                tA = M[np.ix_(A, A)] @ aA + M[np.ix_(A, P)] @ aP + h[r_i, A]
                tau[b, A] = (tA - b_hat[b, A]) / k_hat[b, A]
                acc[b, P] = aP
        tau = np.where(state.passive | state.locked, 0.0 if state.probe is None else state.probe, tau)
        return tau, acc

    @staticmethod
    def _kalman(x, P, cusum, hold, r_var, phi, y, c: _Constants, prm: DSMCParams, excited):
        """One predict/update of the per-joint filter on y = k φ + b (module doc).

        Written out entry by entry on (B, n) arrays, with F = [[1, 0, 0], [0, 1, T],
        [0, 0, 1]] and H = [φ, 1, 0]: elementwise arithmetic gives every scenario the same
        numbers alone and in any batch (a stacked matmul need not).
        """
        T = c.T
        k, b, bd = x
        p00, p01, p02, p11, p12, p22 = P
        # predict
        b = b + T * bd
        p00 = p00 + c.Qn[0, 0]
        p01 = p01 + T * p02
        p11 = p11 + 2.0 * T * p12 + T * T * p22
        p12 = p12 + T * p22
        p22 = p22 + c.Qn[2, 2]
        relearn = hold > 0
        if relearn.any():
            p00 = p00 + np.where(relearn, prm.k_rate_alarm ** 2 * T, 0.0)
            hold = np.maximum(hold - 1.0, 0.0)
        # update; k is not updated while it is not excited (φ too steady): H[0] = 0
        h0 = np.where(excited, phi, 0.0)
        ph0, ph1, ph2 = p00 * h0 + p01, p01 * h0 + p11, p02 * h0 + p12
        # the residual's noise is correlated: n_c samples carry about one sample's evidence
        R = c.n_c * np.maximum(r_var, c.r_var)
        S = h0 * ph0 + ph1 + R
        innov = y - (k * phi + b)
        g0, g1, g2 = ph0 / S, ph1 / S, ph2 / S
        k, b, bd = k + g0 * innov, b + g1 * innov, bd + g2 * innov
        p00, p01, p02 = p00 - g0 * ph0, p01 - g0 * ph1, p02 - g0 * ph2
        p11, p12, p22 = p11 - g1 * ph1, p12 - g1 * ph2, p22 - g2 * ph2
        # CUSUM on the normalised innovation: a fault makes the residual stop fitting;
        # then k's variance is inflated so that k̂ re-converges quickly.
        # a correct update keeps the innovation variance positive and the covariance's
        # diagonal non-negative (round-off aside)
        assert np.all(S > 0.0) and min(p00.min(), p11.min(), p22.min()) > -1e-12, (S.min(), p00.min())
        zn = np.abs(innov) / np.sqrt(S)
        cusum = np.maximum(0.0, cusum + zn - prm.cusum_drift)
        # The noise estimate learns from innovations that fit (|z| < 3), not from faults.
        w = T / prm.r_tau
        r_var = np.where(zn < 3.0, (1.0 - w) * r_var + w * np.maximum(innov * innov - (S - R), 0.0), r_var)
        alarm = (cusum > prm.cusum_threshold) & excited
        if alarm.any():
            p00 = np.where(alarm, p00 + prm.p_k_jump, p00)
            p11 = np.where(alarm, p11 + prm.p_b_jump, p11)
            cusum = np.where(alarm, 0.0, cusum)
            hold = np.where(alarm, np.round(prm.alarm_hold / T), hold)
        k = np.minimum(np.maximum(k, prm.k_min), prm.k_max)
        return (k, b, bd), (p00, p01, p02, p11, p12, p22), cusum, hold, r_var
