"""The corrected adaptive dynamic sliding-mode fault-tolerant controller (the default).

Derivation, stability argument and every difference from the paper:
docs/corrections.md.  For the plant (2), M(q) q̈ + C q̇ + G + F = K u + u_d, with
e = q − q_d:

* first-order surface      s = ė + Λ e                                  (replaces eq. 4)
* dynamic sliding variable σ = ṡ + λ s = ë + (Λ + λ) ė + λΛ e
* reaching law             σ̇ = −ρ1 σ − ρ2 sat(σ/δ)                      (eqs. 6, 14)
* control, integral form   u = K̂⁻¹ [ M(q)(a_r + z) + h(q, q̇) − b̂ ],
                            a_r = q̈_d − (Λ + λ) ė − λΛ e,   z = ∫(−ρ1 σ − ρ2 sat(σ/δ)) dt

No acceleration is measured or differenced.  The ρ1 part of z is an exact integral,
    ∫σ dt = ė + (Λ + λ) e + λΛ ∫e dt,
so z = −ρ1 (ė − ė(0) + (Λ + λ)(e − e(0))) − I with the integral state
I = ∫(ρ1 λΛ e + ρ2 sat(σ̂/δ)) dt; σ̂ (inside sat only, a term bounded by ρ2) is the
change of ∫σ over one period.  Inside the boundary layer this is a computed-torque PID
with closed-loop poles −Λ, −λ, −ρ1 (docs/corrections.md says so plainly).

Estimation (K̂, b̂) rests on the generalized-momentum residual (De Luca and Mattone,
2003): with p = M(q) q̇ and ṗ = τ − h + Ṁ q̇ (from Ṁ = C + Cᵀ),

    r_k = (1 − K_O T) r_{k−1} + K_O T ρ_k,    ρ_k = (p_k − p_{k−1})/T − u_{k−1} − ½(β_k + β_{k−1}),
    β = Ṁ q̇ − h,

the discrete form of r = K_O (p − ∫(u + β + r)), a first-order filter (bandwidth K_O)
of the torque discrepancy (K − I) u + b; Ṁ q̇ is the derivative of the *model* M(q)
along q̇, not of the measurements: with a the commanded acceleration,
R± = M(q ± ε q̇)(q̇ ± ε a) gives p = (R+ + R−)/2 and β = (R+ − R−)/2ε − RNEA(q, q̇, a)
(three RNEA per period; :meth:`AdaptiveDSMC._momentum`, docs/corrections.md).
Both sides of y = k u + b pass through the observer's filter F (pole a = 1 − K_O T):
r = F[(k − 1) u_c] + F[b], so with the filtered regressor φ = F[u_c] (the same
recursion, φ_k = a φ_{k−1} + (1 − a) u_{k−1}), per joint

    r_k + φ_k = k φ_k + b_k + v_r,      k⁺ = k + w_k,   b⁺ = b + T ḃ,   ḃ⁺ = ḃ + w_b,

a 3-state Kalman filter on x = (k, b, ḃ) (b is the disturbance seen through F, a lag of
1/K_O).  u_c is the command after saturation (what the actuator was actually asked
for: the estimator does not read saturation as a fault).  b is an integrated random walk, so a
lasting offset stays a disturbance (a bias is not a gain change); k is updated only
while |u_c| > u_gate (otherwise K and b cannot be told apart); a CUSUM on the
normalised innovation inflates k's variance when the residual stops fitting (a fault),
so k̂ re-converges in tens of milliseconds.  k̂ is projected onto [k_min, 1].

k̂ is the actuator gain *relative to the controller's model*: a plant whose masses are
all 10 % heavier than the model reads k̂ ≈ 1/1.1 (documented, not hidden).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ..errors import ParameterError
from ..jit import kernel
from ..native import aba as _native_aba
from ..native import rnea as _native_rnea
from .base import Controller, ControllerParams, SlotDiagnostics, StepOutput, gain, joint_constant
from .registry import register_controller, register_preset

__all__ = ["AdaptiveDSMC", "DSMCParams", "DSMCState", "NonAdaptiveDSMC"]


@dataclass(frozen=True)
class DSMCParams(ControllerParams):
    """Gains of :class:`AdaptiveDSMC` (per joint unless said otherwise).

    lam_e, lam_s : Λ, λ, 1/s, > 0: bandwidths of s = ė + Λe and σ = ṡ + λs.
    rho1, rho2 : reaching-law gains, 1/s (> 0) and rad/s³ (>= 0).
    delta : boundary-layer width δ of sat(σ/δ), rad/s², > 0.
    adapt : estimate K and b online (False: K̂ = I, b̂ = 0).
    k_min, k_max : bounds of the projection of k̂, 0 < k_min <= 1 <= k_max.  k̂ is the
        gain relative to the controller's model, so it exceeds 1 when the model is heavier
        than the plant (a healthy arm whose model has 10 % more mass reads k̂ ≈ 1.1).
    z_max : bound on |z|, rad/s², > 0 (anti-windup).
    u_max : the actuator limits the controller knows, N·m (inf: none; the simulator
        fills it in from the actuator stage when left at inf).
    observer_gain : K_O, bandwidth of the momentum residual, 1/s, > 0 (K_O T < 1).
    sigma_r : smallest standard deviation of the residual's noise, N·m, > 0; the filter
        estimates the actual noise online from its innovations (time constant r_tau, s)
        and never assumes less than sigma_r.
    k_rate : random-walk intensity of k, 1/√s, > 0.
    b_jerk : random-walk intensity of ḃ, N·m/s^1.5, > 0 (how fast b may bend).
    u_gate : k is updated only while the command varies enough to tell k from b: the
        standard deviation of φ over the last ``excitation_time`` s exceeds u_gate, N·m,
        >= 0 (a constant command, however large, cannot separate k u from b).
    excitation_time : s, > 0.
    p_k0 : initial variance of k̂ (k = 1 assumed), > 0.
    p_k_jump : variance added to k̂'s when the CUSUM alarms, > 0.
    p_b_jump : variance added to b̂'s when the CUSUM alarms, N·m², >= 0 (a step of the
        disturbance is as plausible as a step of k: the filter decides which fits).
    cusum_drift, cusum_threshold : CUSUM of |innovation|/σ: drift (σ) and alarm level.
    arm_error : the estimator starts once every joint's |e| has fallen below this, rad
        (> 0): the start-up transient from a far initial state (large accelerations,
        saturation, an observer that is still converging) is not read as a fault.
    k_rate_alarm, alarm_hold : after an alarm, k's random-walk intensity is k_rate_alarm
        (1/√s) for alarm_hold seconds, so k̂ keeps re-converging while b̂ settles.
    q_noise, v_noise : the sensors' noise the controller assumes (datasheet values), rad
        and rad/s, >= 0; v_noise = inf: the measured velocity is not used (it is itself
        made from the positions).  Both 0: the measurements are fed back as they are.
        The simulator fills them in from the sensor stage when both are left at 0.
    observer_bandwidth : ω_o, rad/s, > 0: bandwidth of the kinematic observer's velocity
        (a steady-state Kalman filter whose acceleration noise σ_a is chosen for it:
        σ_a = ω_o² σ_q from positions alone, ω_o σ_v with a measured velocity).  The
        default, 5 × ρ1, keeps its lag out of the loop's bandwidth.
    latency : the sensors' latency in control periods (integer >= 0) that the
        controller compensates: the observer estimates the state at the measurement's
        time and predicts it forward with the accelerations it commanded since, and the
        estimator pairs each measurement with the command of its own time.  Filled in
        from the sensor stage by the simulator when left at 0.
    """

    lam_e: float = gain(8.0, ">0")
    lam_s: float = gain(8.0, ">0")
    rho1: float = gain(30.0, ">0")
    rho2: float = gain(2.0, ">=0")
    delta: float = gain(1.0, ">0")
    u_max: float = gain(np.inf, ">0", finite=False)
    adapt: bool = True
    k_min: float = 0.05
    k_max: float = 1.5
    z_max: float = 200.0
    observer_gain: float = 150.0
    sigma_r: float = 0.3
    k_rate: float = 0.02
    b_jerk: float = 3.0
    u_gate: float = 0.3
    excitation_time: float = 0.5
    p_k0: float = 1e-4
    p_k_jump: float = 0.1
    p_b_jump: float = 0.0
    cusum_drift: float = 2.0
    cusum_threshold: float = 12.0
    r_tau: float = 1.0
    arm_error: float = 0.02
    k_rate_alarm: float = 1.0  # noqa: E501
    alarm_hold: float = 0.3
    q_noise: float = gain(0.0, ">=0")
    v_noise: float = gain(0.0, ">=0", finite=False)
    observer_bandwidth: float = 150.0
    latency: float = gain(0, ">=0")

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.adapt, (bool, np.bool_)):
            raise ParameterError(f"DSMCParams.adapt must be true or false, got {self.adapt!r}")
        if not (isinstance(self.k_max, (int, float, np.number)) and not isinstance(self.k_max, bool)
                and np.isfinite(self.k_max) and self.k_max >= 1.0):
            raise ParameterError(f"DSMCParams.k_max must be finite and >= 1, got {self.k_max!r}")
        checks = {"k_min": "(0, 1]", "z_max": ">0", "observer_gain": ">0", "sigma_r": ">0", "k_rate": ">0",
                  "b_jerk": ">0", "u_gate": ">=0", "p_k0": ">0", "p_k_jump": ">0", "p_b_jump": ">=0",
                  "cusum_drift": ">=0", "cusum_threshold": ">0", "k_rate_alarm": ">0", "alarm_hold": ">=0",
                  "r_tau": ">0", "arm_error": ">0", "excitation_time": ">0"}
        for name, rule in checks.items():
            v = getattr(self, name)
            ok = not isinstance(v, bool) and isinstance(v, (int, float, np.number)) and np.isfinite(v)
            if ok:
                ok = (0 < v <= 1) if rule == "(0, 1]" else (v >= 0 if rule == ">=0" else v > 0)
            if not ok:
                raise ParameterError(f"DSMCParams.{name} must be finite and {rule}, got {v!r}")
        lat = np.asarray(self.latency, dtype=float)
        if np.any(lat != np.round(lat)) or (lat.ndim and np.any(lat != lat.reshape(-1, lat.shape[-1])[..., :1])):
            raise ParameterError(f"DSMCParams.latency must be a whole number of control periods >= 0, the same "
                                 f"for every joint, got {self.latency!r}")
        w = self.observer_bandwidth
        if isinstance(w, bool) or not isinstance(w, (int, float, np.number)) or not (np.isfinite(w) and w > 0):
            raise ParameterError(f"DSMCParams.observer_bandwidth must be finite and > 0 rad/s, got {w!r}")


# Slots of the state array X (S, B, n) of AdaptiveDSMC (one array: the kernels write a
# new one each period, and the diagnostics are views of it).
_E0, _ED0, _I, _Z, _SIG, _QH, _VH, _P, _BETA, _R, _PHI = range(11)
_K, _B, _BD, _P00, _P01, _P02, _P11, _P12, _P22, _CUS, _HOLD, _RVAR = range(11, 23)
_PMEAN, _PVAR, _ARMED, _S, _SIGMA, _KHAT = range(23, 29)
_NX = 29
#: Diagnostics of AdaptiveDSMC: name -> slot of X.
_DIAG = {"s": _S, "sigma": _SIGMA, "z": _Z, "k_hat": _KHAT, "d_hat": _B, "k_var": _P00, "residual": _R}
# Rows of the work array W (9, B, n) (scratch, rewritten every period): q_now, q̇_now,
# a_cmd, e; rows 4-5 and 6-7 are PQ and PV as (2B, n); 8 the accommodated a_pred.
_QN, _VN, _ACMD, _EE, _PQ, _PV, _APRED = 0, 1, 2, 3, 4, 6, 8
# Rows of G (14, B, n) past the gains: the kinematic observer's gain (00, 01, 10, 11),
# whether a joint is observed (1/0), the latency in periods.
_KO, _OBS, _LAT = 8, 12, 13
#: ε of the momentum's central difference along the commanded motion, s.
_EPS = 1e-5


class _Constants(NamedTuple):
    """Per-run constants, computed once in :meth:`AdaptiveDSMC.initial_state`."""

    T: float
    G: np.ndarray             # (14, B, n) gains Λ+λ, λΛ, Λ, ρ1, ρ2, δ, ρ1λΛ, u_max; observer (see _KO)
    S: np.ndarray             # (20,) scalar settings of the kernels (see _settings)
    observe: bool             # False: no scenario has an observer
    observed: np.ndarray      # (B, n) bool: the joints whose measurements are filtered
    Lmax: int                 # the largest latency, periods
    W: np.ndarray             # (9, B, n) scratch of the kernels (see _QN)
    PQ: np.ndarray            # (2B, n) the momentum's two configurations q̂ ± ε q̂̇ ...
    PV: np.ndarray            # (2B, n) ... and rates q̂̇ ± ε a_cmd (scratch)
    pair: Callable            # () -> (2B, n): M(q) q̇ at the rows of PQ, PV (Pinocchio)
    law: Callable             # () -> (B, n): RNEA(q_now, q̇_now, a_cmd) from the rows of W
    native: np.ndarray | None  # the native bridge's (model, data, gravity-free model, data) addresses
    N: np.ndarray             # (7, B, n) scratch of _period_native


class DSMCState(NamedTuple):
    """Evolving state of :class:`AdaptiveDSMC`.

    ``X`` (29, B, n) holds, per joint: e(0), ė(0) (z(0) = 0); the integral part I of z and
    z (rad/s²); ∫σ at the last period; the kinematic observer's q̂, q̂̇; the generalized
    momentum p and β = Ṁq̇ − h at the last period; the residual r and the filtered
    regressor φ (N·m); the Kalman state (k, b, ḃ) and covariance (p00, p01, p02, p11,
    p12, p22); the CUSUM statistic, the periods left of the re-learning window, the
    residual's noise variance; the running mean and variance of φ (excitation); whether
    the estimator runs (armed); and the diagnostics s, σ̂, k̂.  ``H`` (L + 1, 2, B, n)
    holds the last L + 1 accelerations a_r + z commanded and commands after saturation,
    newest last.  ``passive`` and ``locked`` (B, n) mark accommodated joints.
    """

    c: _Constants
    started: bool
    X: np.ndarray
    H: np.ndarray
    passive: np.ndarray
    locked: np.ndarray
    accommodated: bool = False        # any joint passive or locked


def _settings(p: DSMCParams, T: float) -> np.ndarray:
    """The scalar settings the kernels read, in the order _estimate unpacks them."""
    return np.array([T, p.z_max, 1.0 - p.observer_gain * T, float(p.adapt), p.k_min, p.k_max,
                     T / p.excitation_time, p.arm_error, p.u_gate ** 2, p.k_rate ** 2 * T, p.b_jerk ** 2 * T,
                     p.k_rate_alarm ** 2 * T, float(np.round(p.alarm_hold / T)), p.sigma_r ** 2, p.cusum_drift,
                     p.cusum_threshold, T / p.r_tau, p.p_k_jump, p.p_b_jump, _EPS])


@register_controller
class AdaptiveDSMC(Controller):
    """Corrected adaptive dynamic sliding-mode fault-tolerant controller (see module doc)."""

    name = "dsmc"
    Params = DSMCParams
    params: DSMCParams
    estimate_keys = ("k_hat", "d_hat", "k_var")

    def initial_state(self, q0, v0, period):
        p, B, n, T = self.params, q0.shape[0], self.n, float(period)
        if p.observer_gain * T >= 1.0:
            raise ParameterError(f"DSMCParams.observer_gain · control period = {p.observer_gain * T:g} must be < 1 "
                                 f"(observer_gain < {1.0 / T:g} 1/s at T = {T:g} s)")
        j = lambda x: joint_constant(x, B, n)  # noqa: E731
        lat = np.ascontiguousarray(j(p.latency)[:, 0].astype(np.int64))
        Ko, observe, observed = _observer_gains(j(p.q_noise), j(p.v_noise), p.observer_bandwidth, T)
        G = np.stack([j(p.lam_e + p.lam_s), j(p.lam_s * p.lam_e), j(p.lam_e), j(p.rho1), j(p.rho2), j(p.delta),
                      j(p.rho1 * p.lam_s * p.lam_e), j(p.u_max), Ko[..., 0, 0], Ko[..., 0, 1], Ko[..., 1, 0],
                      Ko[..., 1, 1], observed.astype(float), np.repeat(lat[:, None].astype(float), n, axis=1)])
        Lmax = int(lat.max())
        W = np.zeros((9, B, n))
        PQ, PV = W[_PQ:_PQ + 2].reshape(2 * B, n), W[_PV:_PV + 2].reshape(2 * B, n)
        handles = self.arm.native_handles() if B == 1 else None
        native = None if handles is None else np.array([handles[0].model, handles[0].data, handles[1].model,
                                                         handles[1].data], dtype=np.int64)
        pair, law = self._dynamics(W, PQ, PV)
        c = _Constants(T, G, _settings(p, T), observe, observed, Lmax, W, PQ, PV, pair, law, native,
                       np.zeros((7, B, n)))
        X = np.zeros((_NX, B, n))
        X[_QH], X[_VH] = q0, v0
        X[_K] = X[_KHAT] = 1.0
        # covariance: k certain-ish, b and ḃ a few N·m
        X[_P00], X[_P11], X[_P22] = p.p_k0, 4.0, 4.0
        X[_RVAR] = p.sigma_r ** 2
        X[_P], X[_BETA], _ = self._momentum(c, np.asarray(q0, dtype=float), np.asarray(v0, dtype=float),
                                            np.zeros((B, n)))
        H = np.zeros((Lmax + 1, 2, B, n))
        return DSMCState(c, False, X, H, np.zeros((B, n), dtype=bool), np.zeros((B, n), dtype=bool))

    def _dynamics(self, W, PQ, PV):
        """The two Pinocchio evaluations of a period, bound to the scratch arrays: the
        momentum pair M(q±) q̇± at the rows of PQ, PV and the law RNEA(q_now, q̇_now, a_cmd)
        at W's.  One state of a plain arm calls Pinocchio on the rows directly."""
        arm = self.arm
        gf = getattr(arm, "gravity_free", None)
        if W.shape[1] != 1 or gf is None or not arm.friction.is_zero or getattr(arm, "floating", False):
            return (lambda: arm.mass_product_batch(PQ, PV)), (lambda: arm.rnea_batch(W[_QN], W[_VN], W[_ACMD]))
        m0, d0 = gf()
        m, d, rnea, zero = arm.model, arm.data, pin.rnea, np.zeros(self.n)
        R = np.empty((2, self.n))
        pq0, pq1, pv0, pv1 = PQ[0], PQ[1], PV[0], PV[1]
        wq, wv, wa = W[_QN, 0], W[_VN, 0], W[_ACMD, 0]

        def pair():
            R[0], R[1] = rnea(m0, d0, pq0, zero, pv0), rnea(m0, d0, pq1, zero, pv1)
            return R
        return pair, (lambda: rnea(m, d, wq, wv, wa)[None])

    def _momentum(self, c: _Constants, q, v, a):
        """p = M(q) q̇, β = Ṁ q̇ − h(q, q̇) and RNEA(q, q̇, a), from three RNEA evaluations.

        Along the motion (q, q̇, q̈ = a): with q± = q ± ε q̇ and q̇± = q̇ ± ε a,
        R± = M(q±) q̇± = p(t ± ε) + O(ε²), so (R+ + R−)/2 = M q̇ + O(ε²) and
        (R+ − R−)/(2ε) = ṗ = Ṁ q̇ + M a + O(ε²); with RNEA(q, q̇, a) = M a + h,
        β = (R+ − R−)/(2ε) − RNEA(q, q̇, a) for any a.  R± are RNEA(q±, 0, q̇±) of the
        gravity-free model (one call for both, 2B rows).
        """
        B = q.shape[0]
        eps = _EPS
        c.PQ[:B], c.PQ[B:] = q + eps * v, q - eps * v
        c.PV[:B], c.PV[B:] = v + eps * a, v - eps * a
        R = self.arm.mass_product_batch(c.PQ, c.PV)
        law = self.arm.rnea_batch(q, v, a)
        return 0.5 * (R[:B] + R[B:]), (R[:B] - R[B:]) / (2.0 * eps) - law, law

    def step(self, state: DSMCState, t, q, v, ref):
        c, prm = state.c, self.params
        qd, vd, ad = ref
        B = q.shape[0]
        X, H, W = state.X, state.H, c.W
        Xn, Hn = np.empty_like(X), np.empty_like(H)
        if c.native is not None and not state.accommodated:      # the whole period in one kernel
            tau = np.empty((B, self.n))
            _period_native(state.started, c.observe, state.started and prm.adapt, X, H, q, v, qd, vd, ad, c.G, c.S,
                           Xn, Hn, W, c.N, c.native, tau)
            return StepOutput(tau, DSMCState(c, True, Xn, Hn, state.passive, state.locked, False),
                              SlotDiagnostics(Xn, _DIAG))
        _observe(state.started, c.observe, X, H, q, v, qd, vd, ad, c.G, c.S, Xn, W)
        # Dynamics (Pinocchio): the momentum pair and the inverse dynamics at the
        # observer's state (their difference is β), the law at the latency-compensated one.
        a_cmd = W[_ACMD]
        estimate = state.started and prm.adapt
        R = c.pair() if estimate else None
        law = c.law()
        if c.Lmax == 0 or not estimate:      # q_now = q̂: one inverse dynamics serves both
            law_hat = law
        else:
            law_hat = self.arm.rnea_batch(Xn[_QH], Xn[_VH], a_cmd)
        tau = np.empty((B, self.n))
        if R is None:
            R = c.PQ                        # not read (no estimate this period)
        if not state.accommodated:
            saturated = _estimate(3 if estimate else 2, X, H, Xn, Hn, W, R, law_hat, law, c.G, c.S, tau)
        else:
            _estimate(1 if estimate else 0, X, H, Xn, Hn, W, R, law_hat, law, c.G, c.S, tau)
            u_acc, a_acc = self._accommodated(state, W[_QN], W[_VN], a_cmd, Xn[_KHAT], Xn[_B], Xn[_R] + Xn[_PHI])
            W[_APRED] = a_acc
            saturated = _estimate(4, X, H, Xn, Hn, W, R, law_hat, u_acc, c.G, c.S, tau)
        if saturated and c.observe:
            # The observer predicts with the acceleration the *saturated* command gives in
            # the model: a_r + z + M⁻¹ k̂ (u_c − τ) (= a_r + z while nothing saturates).
            Hn[-1, 0] += np.where(c.observed, self.arm.minv_batch(W[_QN], Xn[_KHAT] * (Hn[-1, 1] - tau)), 0.0)
        new = DSMCState(c, True, Xn, Hn, state.passive, state.locked, state.accommodated)
        return StepOutput(tau, new, SlotDiagnostics(Xn, _DIAG))

    # ------------------------------------------------------------------ accommodation
    #: Diagnosis codes (dsmc_pin.diagnosis.Diagnoser.CODES) that make a joint passive or locked.
    PASSIVE_CODES = (2, 4)      # free swing, stuck actuator
    LOCKED_CODES = (3,)         # locked joint

    def accommodate(self, state: DSMCState, codes: np.ndarray) -> DSMCState:
        """Reconfigure on a diagnosis (codes (B, n), see :mod:`dsmc_pin.diagnosis`).

        A free-swinging or stuck joint becomes *passive*: its command is 0 and the other
        joints are controlled by collocated partial feedback linearisation on the full
        coupled dynamics; a locked joint is held in the model (q̇ = q̈ = 0) and the others
        keep tracking on the reduced dynamics.  Partial losses and biases need no
        reconfiguration (the estimator handles them).  At least one joint must stay
        active per scenario; otherwise nothing is changed (there is nothing to control).
        """
        passive = np.isin(codes, self.PASSIVE_CODES)
        locked = np.isin(codes, self.LOCKED_CODES)
        lost = passive | locked
        keep = lost.all(axis=1, keepdims=True)         # no joint left: do not reconfigure
        passive, locked = passive & ~keep, locked & ~keep
        if np.array_equal(passive, state.passive) and np.array_equal(locked, state.locked):
            return state
        return state._replace(passive=passive, locked=locked, accommodated=bool(passive.any() or locked.any()))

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
        tau = np.where(state.passive | state.locked, 0.0, tau)
        return tau, acc


@kernel
def _observe(started, observe, X, H, q, v, qd, vd, ad, G, S, Xn, W):  # noqa: C901
    """The first half of a period, per scenario b and joint i (writes Xn's e0, ė0, I, z,
    ∫σ, q̂, q̂̇, s, σ̂ and W's q_now, q̇_now, a_cmd, e; and the momentum's PQ, PV).

    The measurement (q, q̇) is of time t − L T; the histories H hold the last Lmax + 1
    periods, newest last, and a scenario with latency L reads entry Lmax − L (the same
    numbers alone and in a batch).  The kinematic observer estimates the state at the
    measurement's time (predict with the acceleration commanded then, correct with the
    measured q, q̇; joints with ideal sensors are fed back as measured); the state is
    then carried forward over the latency with the accelerations commanded since.
    """
    T, z_max, eps = S[0], S[1], S[19]
    Lmax = H.shape[0] - 1
    B, n = q.shape
    for b in range(B):
        first = Lmax - int(G[_LAT, b, 0])
        for i in range(n):
            if started and observe and G[_OBS, b, i] > 0.0:
                a_del = H[first, 0, b, i]
                qp = X[_QH, b, i] + T * X[_VH, b, i] + (0.5 * T * T) * a_del
                vp = X[_VH, b, i] + T * a_del
                iq = q[b, i] - qp
                iv = v[b, i] - vp if np.isfinite(v[b, i]) else 0.0
                qh = qp + G[_KO, b, i] * iq + G[_KO + 1, b, i] * iv
                vh = vp + G[_KO + 2, b, i] * iq + G[_KO + 3, b, i] * iv
            else:
                qh, vh = q[b, i], v[b, i]
            Xn[_QH, b, i], Xn[_VH, b, i] = qh, vh
            qn, vn = qh, vh
            for k in range(1, Lmax + 1):
                if k > first:
                    qn, vn = qn + T * vn + (0.5 * T * T) * H[k, 0, b, i], vn + T * H[k, 0, b, i]
            e, ed = qn - qd[b, i], vn - vd[b, i]
            if started:
                e0, ed0 = X[_E0, b, i], X[_ED0, b, i]
            else:
                e0, ed0 = e, ed
            lam_sum, lam_prod, lam_e = G[0, b, i], G[1, b, i], G[2, b, i]
            rho1, rho2, delta, i_gain, u_max = G[3, b, i], G[4, b, i], G[5, b, i], G[6, b, i], G[7, b, i]
            a_r = ad[b, i] - lam_sum * ed - lam_prod * e
            # ∫σ dt up to its initial value: ė + (Λ + λ) e + λΛ ∫e (the last term is in I).
            sig_pd = (ed - ed0) + lam_sum * (e - e0)
            I = X[_I, b, i]
            sigma_hat = 0.0
            if started:
                sigma_hat = (sig_pd - X[_SIG, b, i]) / T + lam_prod * e
                # Anti-windup: integrate only where the last command was not saturated, or
                # where integrating moves the command back from the limit.
                dI = T * (i_gain * e + rho2 * min(max(sigma_hat / delta, -1.0), 1.0))
                u_last = H[Lmax, 1, b, i]
                if not (abs(u_last) >= u_max and np.sign(dI) == -np.sign(u_last)):
                    I = I + dI
            z = -rho1 * sig_pd - I
            # Anti-windup on |z| <= z_max: the integral part absorbs the clamp.
            z_cl = min(max(z, -z_max), z_max)
            I = I + (z - z_cl)
            a_cmd = a_r + z_cl
            Xn[_E0, b, i], Xn[_ED0, b, i], Xn[_I, b, i], Xn[_Z, b, i] = e0, ed0, I, z_cl
            Xn[_SIG, b, i], Xn[_S, b, i], Xn[_SIGMA, b, i] = sig_pd, ed + lam_e * e, sigma_hat
            W[_QN, b, i], W[_VN, b, i], W[_ACMD, b, i], W[_EE, b, i] = qn, vn, a_cmd, e
            W[_PQ, b, i], W[_PQ + 1, b, i] = qh + eps * vh, qh - eps * vh
            W[_PV, b, i], W[_PV + 1, b, i] = vh + eps * a_cmd, vh - eps * a_cmd


@kernel
def _estimate(mode, X, H, Xn, Hn, W, R, law_hat, law, G, S, tau):  # noqa: C901
    """The second half of a period.  ``mode`` bits: 1 — the estimator (momentum
    residual, excitation, start gate, Kalman filter, CUSUM; otherwise its slots are
    carried over); 2 — the command τ = (law − b̂)/k̂ from the inverse dynamics ``law``,
    4 — the command given in ``law`` (an accommodated one); with 2 or 4, the command
    after saturation and ``a_pred`` enter the histories (module doc for the filter).
    ``R`` (2B, n): the momentum pair M(q±) q̇± (rows b and B + b).  Returns whether any
    command saturated.
    """
    T, a, adapt, k_min, k_max = S[0], S[2], S[3] > 0.0, S[4], S[5]
    w_ex, arm_error, gate2, q_k, q_bd = S[6], S[7], S[8], S[9], S[10]
    q_alarm, hold_n, r_var0, drift, threshold, w_r, pk_jump, pb_jump, eps = (S[11], S[12], S[13], S[14], S[15],
                                                                           S[16], S[17], S[18], S[19])
    Lmax = H.shape[0] - 1
    B, n = W.shape[1], W.shape[2]
    saturated = False
    a_row = _APRED if mode & 4 else _ACMD      # what the observer predicts with
    for b in range(B):
        first = Lmax - int(G[_LAT, b, 0])
        if mode & 1:
            armed = X[_ARMED, b, 0] > 0.0
            if not armed:
                armed = True
                for i in range(n):
                    if not abs(W[_EE, b, i]) < arm_error:
                        armed = False
        for i in range(n):
            if mode & 1:
                u_del = H[first, 1, b, i]
                rp, rm = R[b, i], R[B + b, i]
                pk = 0.5 * (rp + rm)
                beta = (rp - rm) / (2.0 * eps) - law_hat[b, i]
                rho = (pk - X[_P, b, i]) / T - u_del - 0.5 * (beta + X[_BETA, b, i])
                r = a * X[_R, b, i] + (1.0 - a) * rho
                phi = a * X[_PHI, b, i] + (1.0 - a) * u_del
                phi_mean = X[_PMEAN, b, i] + w_ex * (phi - X[_PMEAN, b, i])
                phi_var = (1.0 - w_ex) * X[_PVAR, b, i] + w_ex * (phi - phi_mean) ** 2
                Xn[_P, b, i], Xn[_BETA, b, i], Xn[_R, b, i], Xn[_PHI, b, i] = pk, beta, r, phi
                Xn[_PMEAN, b, i], Xn[_PVAR, b, i], Xn[_ARMED, b, i] = phi_mean, phi_var, 1.0 if armed else 0.0
                if armed:
                    _kalman(X, Xn, b, i, phi, r + phi, phi_var > gate2, T, q_k, q_bd, q_alarm, hold_n, r_var0, drift,
                            threshold, w_r, pk_jump, pb_jump, k_min, k_max)
                else:
                    for s in range(_K, _RVAR + 1):
                        Xn[s, b, i] = X[s, b, i]
            elif not (mode & 4):          # no estimate this period: carry its slots over
                for s in range(_P, _PHI + 1):
                    Xn[s, b, i] = X[s, b, i]
                for s in range(_K, _ARMED + 1):
                    Xn[s, b, i] = X[s, b, i]
            k_hat = min(max(Xn[_K, b, i], k_min), k_max) if adapt else 1.0
            Xn[_KHAT, b, i] = k_hat
            if mode & 6:
                b_hat = Xn[_B, b, i] if adapt else 0.0
                u = (law[b, i] - b_hat) / k_hat if mode & 2 else law[b, i]
                tau[b, i] = u
                u_max = G[7, b, i]
                u_c = min(max(u, -u_max), u_max)
                if u_c != u:
                    saturated = True
                for k in range(Lmax):
                    Hn[k, 0, b, i], Hn[k, 1, b, i] = H[k + 1, 0, b, i], H[k + 1, 1, b, i]
                Hn[Lmax, 0, b, i], Hn[Lmax, 1, b, i] = W[a_row, b, i], u_c
    return saturated


@kernel
def _period_native(started, observe, estimate, X, H, q, v, qd, vd, ad, G, S, Xn, Hn, W, N, P, tau):
    """A whole period of :meth:`AdaptiveDSMC.step` (not accommodated) in one kernel, its
    Pinocchio calls through the native bridge (:mod:`dsmc_pin.native`; P: the model's
    and the gravity-free model's (model, data) addresses): :func:`_observe`, the
    momentum pair R± = RNEA_0(q±, 0, q̇±), the law RNEA(q_now, q̇_now, a_cmd) and, with
    a latency, the inverse dynamics at the observer's state, then :func:`_estimate` and,
    when a command saturated, the observer's correction M⁻¹ k̂ (u_c − τ) =
    ABA(q, 0, x) − ABA(q, 0, 0).  The same calls, in the same order, as ``step`` makes
    from Python.  ``N`` (7, B, n): scratch (R± as rows 0-1, law, law at q̂, x, two ABA)."""
    _observe(started, observe, X, H, q, v, qd, vd, ad, G, S, Xn, W)
    B, n = q.shape
    Lmax = H.shape[0] - 1
    R = N[0:2].reshape((2 * B, n))
    law, law_hat, x, m1, m0 = N[2], N[3], N[4], N[5], N[6]
    zero = np.zeros(n)
    z = zero.ctypes.data
    hm, hd, gm, gd = P[0], P[1], P[2], P[3]
    for b in range(B):
        if estimate:
            _native_rnea(gm, gd, W[_PQ, b].ctypes.data, z, W[_PV, b].ctypes.data, R[b].ctypes.data)
            _native_rnea(gm, gd, W[_PQ + 1, b].ctypes.data, z, W[_PV + 1, b].ctypes.data, R[B + b].ctypes.data)
        _native_rnea(hm, hd, W[_QN, b].ctypes.data, W[_VN, b].ctypes.data, W[_ACMD, b].ctypes.data,
                     law[b].ctypes.data)
        if Lmax > 0 and estimate:
            _native_rnea(hm, hd, Xn[_QH, b].ctypes.data, Xn[_VH, b].ctypes.data, W[_ACMD, b].ctypes.data,
                         law_hat[b].ctypes.data)
    saturated = _estimate(3 if estimate else 2, X, H, Xn, Hn, W, R, law_hat if Lmax > 0 and estimate else law, law,
                          G, S, tau)
    if saturated and observe:
        for b in range(B):
            for i in range(n):
                x[b, i] = Xn[_KHAT, b, i] * (Hn[Lmax, 1, b, i] - tau[b, i])
            _native_aba(hm, hd, W[_QN, b].ctypes.data, z, x[b].ctypes.data, m1[b].ctypes.data)
            _native_aba(hm, hd, W[_QN, b].ctypes.data, z, z, m0[b].ctypes.data)
            for i in range(n):
                Hn[Lmax, 0, b, i] += m1[b, i] - m0[b, i] if G[_OBS, b, i] > 0.0 else 0.0


@kernel
def _kalman(X, Xn, b, i, phi, y, excited, T, q_k, q_bd, q_alarm, hold_n, r_var0, drift, threshold, w_r, pk_jump,
            pb_jump, k_min, k_max):
    """One predict/update of joint i's filter on y = k φ + b (module doc), with
    F = [[1, 0, 0], [0, 1, T], [0, 0, 1]] and H = [φ, 1, 0]; k is not updated while φ
    is not excited (H[0] = 0).  Reads X, writes Xn at (b, i)."""
    k, bb, bd = X[_K, b, i], X[_B, b, i], X[_BD, b, i]
    p00, p01, p02 = X[_P00, b, i], X[_P01, b, i], X[_P02, b, i]
    p11, p12, p22 = X[_P11, b, i], X[_P12, b, i], X[_P22, b, i]
    cusum, hold, r_var = X[_CUS, b, i], X[_HOLD, b, i], X[_RVAR, b, i]
    # predict
    bb = bb + T * bd
    p00 = p00 + q_k
    p01 = p01 + T * p02
    p11 = p11 + 2.0 * T * p12 + T * T * p22
    p12 = p12 + T * p22
    p22 = p22 + q_bd
    if hold > 0:
        p00 = p00 + q_alarm
        hold = max(hold - 1.0, 0.0)
    # update
    h0 = phi if excited else 0.0
    ph0, ph1, ph2 = p00 * h0 + p01, p01 * h0 + p11, p02 * h0 + p12
    R = max(r_var, r_var0)
    Sv = h0 * ph0 + ph1 + R
    innov = y - (k * phi + bb)
    g0, g1, g2 = ph0 / Sv, ph1 / Sv, ph2 / Sv
    k, bb, bd = k + g0 * innov, bb + g1 * innov, bd + g2 * innov
    p00, p01, p02 = p00 - g0 * ph0, p01 - g0 * ph1, p02 - g0 * ph2
    p11, p12, p22 = p11 - g1 * ph1, p12 - g1 * ph2, p22 - g2 * ph2
    # CUSUM on the normalised innovation: a fault makes the residual stop fitting; then
    # k's variance is inflated so that k̂ re-converges quickly.
    zn = abs(innov) / np.sqrt(Sv)
    cusum = max(0.0, cusum + zn - drift)
    # The noise estimate learns from innovations that fit (|z| < 3), not from faults.
    if zn < 3.0:
        r_var = (1.0 - w_r) * r_var + w_r * max(innov * innov - (Sv - R), 0.0)
    if cusum > threshold and excited:
        p00 = p00 + pk_jump
        p11 = p11 + pb_jump
        cusum = 0.0
        hold = hold_n
    k = min(max(k, k_min), k_max)
    Xn[_K, b, i], Xn[_B, b, i], Xn[_BD, b, i] = k, bb, bd
    Xn[_P00, b, i], Xn[_P01, b, i], Xn[_P02, b, i] = p00, p01, p02
    Xn[_P11, b, i], Xn[_P12, b, i], Xn[_P22, b, i] = p11, p12, p22
    Xn[_CUS, b, i], Xn[_HOLD, b, i], Xn[_RVAR, b, i] = cusum, hold, r_var


def _observer_gains(q_noise: np.ndarray, v_noise: np.ndarray, bandwidth: float, T: float):
    """Steady-state Kalman gain (B, n, 2, 2) of the per-joint kinematic observer.

    State (q, q̇), q⁺ = q + T q̇ + ½T²(a_cmd + w), q̇⁺ = q̇ + T (a_cmd + w), w ~ N(0, σ_a²) with
    σ_a = ω_o σ_v (velocity measured) or ω_o² σ_q (positions only), so that the velocity
    estimate's bandwidth is about ω_o whatever the sensors' noise;
    measured q (std q_noise) and q̇ (std v_noise; inf: not measured).  The Riccati
    recursion is iterated to its fixed point.  Returns (gain, observe); observe is False
    when every joint has q_noise = v_noise = 0 (ideal sensors: nothing to filter).
    """
    B, n = q_noise.shape
    observed = (q_noise > 0) | ((v_noise > 0) & np.isfinite(v_noise)) | np.isinf(v_noise)
    K = np.zeros((B, n, 2, 2))
    K[..., 0, 0] = K[..., 1, 1] = 1.0
    if not observed.any():
        return K, False, observed
    solved: dict[tuple[float, float], np.ndarray] = {}   # one Riccati solve per distinct noise pair
    for b in range(B):
        for i in range(n):
            if not observed[b, i]:
                continue
            key = (float(q_noise[b, i]), float(v_noise[b, i]))
            if key not in solved:
                solved[key] = _steady_gain(*key, bandwidth, T)
            K[b, i] = solved[key]
    return K, True, observed


def _steady_gain(q_noise: float, v_noise: float, bandwidth: float, T: float) -> np.ndarray:
    """The (2, 2) steady-state gain of :func:`_observer_gains` for one joint's noise."""
    A = np.array([[1.0, T], [0.0, 1.0]])
    G = np.array([0.5 * T * T, T])
    rq = max(q_noise, 1e-12) ** 2
    use_v = bool(np.isfinite(v_noise))
    sigma_a = bandwidth * max(v_noise, 1e-12) if use_v else bandwidth ** 2 * np.sqrt(rq)
    Qw = sigma_a ** 2 * np.outer(G, G)
    H = np.eye(2) if use_v else np.array([[1.0, 0.0]])
    R = np.diag([rq, max(v_noise, 1e-12) ** 2]) if use_v else np.array([[rq]])
    P = np.eye(2)
    for _ in range(5000):
        Pp = A @ P @ A.T + Qw
        S = H @ Pp @ H.T + R
        Kg = Pp @ H.T @ np.linalg.inv(S)
        P_new = (np.eye(2) - Kg @ H) @ Pp
        if np.allclose(P_new, P, rtol=1e-12, atol=0.0):
            break
        P = P_new
    K = np.zeros((2, 2))
    K[:, :Kg.shape[1]] = Kg
    return K


#: ``dsmc-noadapt``: the corrected DSMC with adaptation off (K̂ = I, b̂ = 0), a named
#: parameter set of :class:`AdaptiveDSMC`, not a subclass.
NonAdaptiveDSMC = register_preset("dsmc-noadapt", AdaptiveDSMC, adapt=False,
                                  doc="the corrected DSMC with adaptation off (K̂ = I, b̂ = 0)")
