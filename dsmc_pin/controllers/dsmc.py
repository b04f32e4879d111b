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
so k̂ re-converges in tens of milliseconds.  k̂ is projected onto [k_min, k_max].

Two rules keep the estimator from doing harm (issue 19; docs/corrections.md):

* the residual's noise is correlated (it is seen through F, pole a): its long-run
  variance is n_c = (1 + a)/(1 − a) ≈ 12 times its per-period variance σ², so the
  filter's measurement variance is n_c σ² (σ² learnt online), not σ².  Counting each
  period as independent evidence made k̂ follow the noise (±10 % in 10 ms with a 14-bit
  encoder), re-learn on noise (the CUSUM fired every 0.3 s) and, at a zero crossing of
  the command, swing between its bounds with both actuators saturating;
* the gain the law uses, k̂_law, follows the filter's estimate only while it is
  *excited* (std of φ over ``excitation_time`` > u_gate) and *confident* (posterior
  std of k below ``k_confident``), and at most at the rate ``k_slew`` in ln k̂ per
  second; otherwise it holds, and it starts at the model's value 1.  After an alarm
  of the CUSUM (the residual stopped fitting: k changed) and until the estimate is
  confident again, it follows the estimate where that moves it towards 1 and holds
  where it would move it away: towards the plain law is the safe direction when the old
  estimate is known to be stale (a fault that ends).  So where the data
  do not support an estimate the law is the fixed-gain one, and a change of k̂ never
  steps the command by more than a factor exp(k_slew T) per period.  A confident
  estimate within ``k_deadband`` (0.5 %) of 1 is used as 1: on an arm with large, alike
  commands the error of so small an estimate is not harmless.  ``k_held`` says
  which: 0 estimated, 1 held (low excitation, or before the estimator starts), 2 held
  (excited but not confident: noise or a k/b confusion too large for the data);
  ``k_est`` is the filter's own estimate.

The kinematic observer restarts at a reading that jumps beyond ``observer_reset`` (a
frozen encoder that resumes), and its velocity is kept within ±``velocity_cap``; both
rules and their measured cases are in docs/corrections.md ("The kinematic observer").

k̂ is the actuator gain *relative to the controller's model*: a plant whose masses are
all 10 % heavier than the model reads k̂ ≈ 1/1.1 (documented, not hidden).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import bus as SIG
from ..dynamics import crba, mass_product, minv, rnea, solve
from ..errors import ParameterError
from ..jit import kernel
from .base import Bound, CompiledController, ControllerParams, gain, joint_constant
from .registry import register_controller, register_preset

__all__ = ["AdaptiveDSMC", "DSMCConstants", "DSMCParams", "DSMCState", "NonAdaptiveDSMC", "dsmc_step"]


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
    k_confident : the filter's posterior standard deviation of k below which the law uses
        its estimate, > 0 (0.05: half the 10 % a partial loss must differ by to be told
        from model error).  Otherwise the law *holds* the gain it used last, and starts
        from the model's value 1: where the data cannot support an estimate the law is the
        fixed-gain one (docs/corrections.md, issue 19).
    k_slew : the largest rate of ln k̂ in the law, 1/s, > 0 (100: k̂ = 1 → 0.5 in 7 ms; the
        command changes by at most a factor exp(k_slew T) per period from the estimate,
        10 % at T = 1 ms).
    k_deadband : a confident estimate within this of 1 is used as 1, the model's value,
        >= 0 (0.005).  Where the commands are large and alike across joints a tiny k̂
        error is not harmless: on a 60-joint planar chain (|τ| ~ 2e4 N·m, cond M =
        8.7e6) the residual's O(T²) discretisation error moved k̂ by 1.9e-4, which
        through M⁻¹ made the loop diverge at T = 2 ms (issue 22 item 14); any band from
        1e-3 keeps it stable.  A band of 2 % also held the paper's healthy arm at k̂ = 1
        where its estimate reads 0.986-1.0 and tripled its steady error (2.3e-4 against
        7.7e-5 rad): 0.005 lies between the two measured effects.
    b_slew : the law's b̂ follows the filter's b except while k is held for too little
        confidence (then k and b trade off and the filter's b drifts with its k); it then
        holds and rejoins at most at this rate, N·m/s, > 0 (200: 0.2 N·m per period at 1
        ms, so the rejoining is no torque step).
    noise_correlation : periods over which the residual's noise stays correlated, >= 0
        (0: (1 + a)/(1 − a) with a = 1 − K_O T, the long-run variance factor of white noise
        seen through the residual's filter F, 12.3 at K_O = 150/s, T = 1 ms); the filter's
        measurement variance is this times the per-period variance it learns, so that
        correlated samples are not counted as independent evidence.
    q_noise, v_noise : the sensors' noise the controller assumes (datasheet values), rad
        and rad/s, >= 0; v_noise = inf: the measured velocity is not used (it is itself
        made from the positions).  Both 0: the measurements are fed back as they are.
        The simulator fills them in from the sensor stage when both are left at 0.
    observer_bandwidth : ω_o, rad/s, > 0: bandwidth of the kinematic observer's velocity
        (a steady-state Kalman filter whose acceleration noise σ_a is chosen for it:
        σ_a = ω_o² σ_q from positions alone, ω_o σ_v with a measured velocity).  The
        default, 5 × ρ1, keeps its lag out of the loop's bandwidth.
    observer_reset : rad, > 0: a position innovation of the kinematic observer beyond this
        (or, with a measured velocity, a velocity innovation beyond observer_reset ×
        observer_bandwidth) is no motion the model could have missed: the reading jumped
        (a frozen encoder that resumes, an encoder step).  The observer then restarts at
        the measurement (q̂ = q; q̂̇ = the measured q̇, else its prediction and on the
        second period the readings' difference) instead of turning the jump into a
        velocity, and the momentum residual skips that period (its p would step).  0.05
        rad is what 4000 rad/s² of unmodelled acceleration moves a joint in one 5 ms
        period (0.01 rad was reached by the unmodelled friction of a light wrist at 5 ms);
        a resumed frozen encoder jumps by what the joint moved meanwhile (docs/corrections.md).
    velocity_cap : rad/s, > 0: the observer's velocity (and its prediction over the
        latency) is kept within ±velocity_cap.  Where the estimate is wrong and the
        command saturates, the prediction with the acceleration the saturated command gives
        in the model, M⁻¹(k̂ u_c − h(q̂, q̂̇) + b̂), feeds itself through h ∝ q̂̇² (on a Panda
        whose shoulder swung free, at 5 ms and 3 periods of latency, the command went from
        1e3 to 1e290 N·m in 40 ms); 1000 rad/s is beyond any joint's, so only a run already
        lost meets it, and it then stays finite (docs/corrections.md).
    latency : the sensors' latency in control periods (integer >= 0) that the
        controller compensates: the observer estimates the state at the measurement's
        time and predicts it forward with the accelerations it commanded since, and the
        estimator pairs each measurement with the command of its own time.  Filled in
        from the sensor stage by the simulator when left at 0.
    """

    lam_e: float = gain(8.0, ">0", tune=(1.0, 50.0))
    lam_s: float = gain(8.0, ">0", tune=(1.0, 50.0))
    rho1: float = gain(30.0, ">0", tune=(1.0, 300.0))
    rho2: float = gain(2.0, ">=0", tune=(0.0, 20.0))
    delta: float = gain(1.0, ">0", tune=(0.05, 10.0))
    u_max: float = gain(np.inf, ">0", finite=False, tune=False)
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
    k_confident: float = 0.05
    k_slew: float = 100.0
    k_deadband: float = 0.005
    b_slew: float = 200.0
    noise_correlation: float = 0.0
    q_noise: float = gain(0.0, ">=0", tune=False)
    v_noise: float = gain(0.0, ">=0", finite=False, tune=False)
    observer_bandwidth: float = 150.0
    observer_reset: float = 0.05
    velocity_cap: float = 1000.0
    latency: float = gain(0, ">=0", tune=False)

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
                  "r_tau": ">0", "arm_error": ">0", "excitation_time": ">0", "k_confident": ">0", "k_slew": ">0",
                  "noise_correlation": ">=0", "k_deadband": ">=0", "b_slew": ">0", "observer_reset": ">0",
                  "velocity_cap": ">0"}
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


# Slots of the state array X (S, B, n) of AdaptiveDSMC (one array, rows written in place).
_E0, _ED0, _I, _Z, _SIG, _QH, _VH, _P, _BETA, _R, _PHI = range(11)
_K, _B, _BD, _P00, _P01, _P02, _P11, _P12, _P22, _CUS, _HOLD, _RVAR = range(11, 23)
_PMEAN, _PVAR, _ARMED, _S, _SIGMA, _KHAT, _HELD, _BLAW, _RESET = range(23, 32)
_NX = 32
#: Diagnostics of AdaptiveDSMC, in the order of its D rows, and the slot of X each copies.
_DIAG = {"s": _S, "sigma": _SIGMA, "z": _Z, "k_hat": _KHAT, "d_hat": _BLAW, "k_var": _P00, "residual": _R,
         "k_est": _K, "k_held": _HELD, "d_est": _B}
_DIAG_SLOTS = np.array(list(_DIAG.values()), dtype=np.int64)
# Rows of the work array W (9, B, n) (scratch, rewritten every period): q_now, q̇_now,
# a_cmd, e; rows 4-5 and 6-7 the momentum's q± and q̇±; 8 the accommodated a_pred.
_QN, _VN, _ACMD, _EE, _PQ, _PV, _APRED = 0, 1, 2, 3, 4, 6, 8
# Rows of N (10, B, n) (scratch): R+, R−, law, law at q̂, x, two ABA, the accommodation's
# velocity, a solve's scratch and right-hand side.
_NRP, _NRM, _NLAW, _NLAWH, _NX_, _NM1, _NM0, _NZERO, _NY, _NRHS = range(10)
# Rows of G (14, B, n) past the gains: the kinematic observer's gain (00, 01, 10, 11),
# whether a joint is observed (1/0), the latency in periods.
_KO, _OBS, _LAT = 8, 12, 13
#: ε of the momentum's central difference along the commanded motion, s.
_EPS = 1e-5
#: Diagnosis codes (dsmc_pin.diagnosis.CODES) that make a joint passive or locked.
PASSIVE_CODES = (2, 4)      # free swing, stuck actuator
LOCKED_CODES = (3,)         # locked joint


class DSMCConstants(NamedTuple):
    """Per-run constants of :class:`AdaptiveDSMC`, computed once in :meth:`AdaptiveDSMC.bind`."""

    G: np.ndarray             # (14, B, n) gains Λ+λ, λΛ, Λ, ρ1, ρ2, δ, ρ1λΛ, u_max; observer (see _KO)
    S: np.ndarray             # (28,) scalar settings of the kernels (see _settings)
    observe: bool             # False: no scenario has an observer
    adapt: bool               # estimate K and b
    diag_slots: np.ndarray    # (9,) the slots of X the diagnostics copy


class DSMCState(NamedTuple):
    """Evolving state of :class:`AdaptiveDSMC` (rows written in place by :func:`dsmc_step`).

    ``X`` (30, B, n) holds, per joint: e(0), ė(0) (z(0) = 0); the integral part I of z and
    z (rad/s²); ∫σ at the last period; the kinematic observer's q̂, q̂̇; the generalized
    momentum p and β = Ṁq̇ − h at the last period; the residual r and the filtered
    regressor φ (N·m); the Kalman state (k, b, ḃ) and covariance (p00, p01, p02, p11,
    p12, p22); the CUSUM statistic, the periods left of the re-learning window, the
    residual's noise variance; the running mean and variance of φ (excitation); whether
    the estimator runs (armed); and the diagnostics s, σ̂, k̂ (the law's gain) and whether
    it is held (0 estimated, 1 held for low excitation, 2 held, not confident).  ``H`` (L + 1, 2, B, n)
    holds the last L + 1 accelerations a_r + z commanded and commands after saturation,
    newest last.  ``W``, ``N``, ``M`` and ``idx`` are the kernel's scratch.  ``probe`` is
    what a joint the diagnosis made passive or locked is commanded (0 unless the engine
    writes the diagnosis's bounded probe there before the period,
    :meth:`dsmc_pin.diagnosis.Diagnoser.probe`).
    """

    started: np.ndarray       # (B,) bool
    X: np.ndarray
    H: np.ndarray
    W: np.ndarray             # (9, B, n)
    N: np.ndarray             # (10, B, n)
    M: np.ndarray             # (B, n, n) scratch: the mass matrix of an accommodated row
    Mw: np.ndarray            # (B, n, n) scratch: its passive block
    Ms: np.ndarray            # (B, n, n) scratch of the solve
    idx: np.ndarray           # (B, 2, n) int64 scratch: passive and active joints
    probe: np.ndarray         # (B, n) the command of a passive or locked joint, N·m (the diagnosis's probe)


def _settings(p: DSMCParams, T: float) -> np.ndarray:
    """The scalar settings the kernels read, in the order _estimate unpacks them."""
    a = 1.0 - p.observer_gain * T
    n_c = p.noise_correlation if p.noise_correlation > 0 else (1.0 + a) / (1.0 - a)
    return np.array([T, p.z_max, a, float(p.adapt), p.k_min, p.k_max,
                     T / p.excitation_time, p.arm_error, p.u_gate ** 2, p.k_rate ** 2 * T, p.b_jerk ** 2 * T,
                     p.k_rate_alarm ** 2 * T, float(np.round(p.alarm_hold / T)), p.sigma_r ** 2, p.cusum_drift,
                     p.cusum_threshold, T / p.r_tau, p.p_k_jump, p.p_b_jump, _EPS, n_c, p.k_confident ** 2,
                     p.k_slew * T, p.k_deadband, p.b_slew * T, p.observer_reset,
                     p.observer_reset * p.observer_bandwidth, p.velocity_cap])


@register_controller
class AdaptiveDSMC(CompiledController):
    """Corrected adaptive dynamic sliding-mode fault-tolerant controller (see module doc)."""

    name = "dsmc"
    Params = DSMCParams
    params: DSMCParams
    estimate_keys = ("k_hat", "d_hat", "k_var", "k_est", "k_held", "d_est")
    diagnostics = tuple(_DIAG)
    accommodates = True

    def informed(self, hardware) -> AdaptiveDSMC:
        """Told the datasheets (:class:`~dsmc_pin.sensors.Hardware`): ``u_max`` (left at inf)
        from the actuators' limits; ``q_noise`` and ``v_noise`` (both left at 0) from the
        sensors' noise and quantisation (q: √(σ_q² + Δ²/12); q̇: σ_v for a measured
        velocity, inf for one differentiated from the positions); ``latency`` (left at 0)
        from the sensors' latency.  Never the faults or the disturbance."""
        p, hw = self.params, hardware
        changes: dict = {}
        if hw.u_max is not None and np.any(np.isfinite(hw.u_max)) \
                and not np.all(np.isfinite(np.asarray(p.u_max, dtype=float))):
            changes["u_max"] = np.asarray(hw.u_max, dtype=float)
        if not hw.ideal:
            if not np.any(np.asarray(p.q_noise)) and not np.any(np.asarray(p.v_noise)) \
                    and (np.any(hw.q_noise > 0) or np.any(hw.v_std > 0)):
                changes["q_noise"] = np.maximum(hw.q_noise, 1e-9)
                changes["v_noise"] = np.inf if hw.differentiated else np.maximum(hw.v_std, 1e-9)
            if not np.any(np.asarray(p.latency)) and hw.latency > 0:
                changes["latency"] = float(hw.latency)
        if not changes:
            return self
        return type(self)(self.arm, dataclasses.replace(p, **changes))

    def residual_filter(self) -> tuple[float, int]:
        """The momentum residual's observer gain K_O and the latency it pairs with."""
        return float(self.params.observer_gain), int(np.max(np.asarray(self.params.latency)))

    def bind(self, q0, v0, period):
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
        X = np.zeros((_NX, B, n))
        X[_QH], X[_VH] = q0, v0
        X[_K] = X[_KHAT] = X[_HELD] = 1.0
        # covariance: k certain-ish, b and ḃ a few N·m
        X[_P00], X[_P11], X[_P22] = p.p_k0, 4.0, 4.0
        X[_RVAR] = p.sigma_r ** 2
        X[_P], X[_BETA] = self._momentum(np.asarray(q0, dtype=float), np.asarray(v0, dtype=float))
        H = np.zeros((Lmax + 1, 2, B, n))
        St = DSMCState(np.zeros(B, dtype=np.bool_), X, H, np.zeros((9, B, n)), np.zeros((10, B, n)),
                       np.zeros((B, n, n)), np.zeros((B, n, n)), np.zeros((B, n, n)),
                       np.zeros((B, 2, n), dtype=np.int64), np.zeros((B, n)))
        P = DSMCConstants(np.ascontiguousarray(G), _settings(p, T), bool(observe), bool(p.adapt), _DIAG_SLOTS)
        return Bound(P, St, np.zeros((len(_DIAG), B, n)))

    def _momentum(self, q, v):
        """p = M(q) q̇ and β = Ṁ q̇ − h(q, q̇) at the first measurement, from three RNEA
        evaluations (the kernel's rule at a = 0).

        Along the motion (q, q̇, q̈ = a): with q± = q ± ε q̇ and q̇± = q̇ ± ε a,
        R± = M(q±) q̇± = p(t ± ε) + O(ε²), so (R+ + R−)/2 = M q̇ + O(ε²) and
        (R+ − R−)/(2ε) = ṗ = Ṁ q̇ + M a + O(ε²); with RNEA(q, q̇, a) = M a + h,
        β = (R+ − R−)/(2ε) − RNEA(q, q̇, a) for any a.  R± are RNEA(q±, 0, q̇±) of the
        gravity-free model.
        """
        B = q.shape[0]
        eps = _EPS
        a = np.zeros_like(q)
        PQ = np.concatenate([q + eps * v, q - eps * v])
        PV = np.concatenate([v + eps * a, v - eps * a])
        R = self.arm.mass_product_batch(PQ, PV)
        law = self.arm.rnea_batch(q, v, a)
        return 0.5 * (R[:B] + R[B:]), (R[:B] - R[B:]) / (2.0 * eps) - law

    PASSIVE_CODES = PASSIVE_CODES
    LOCKED_CODES = LOCKED_CODES

    def predictions(self, P: DSMCConstants, St: DSMCState) -> tuple[np.ndarray, np.ndarray]:
        """The kinematic observer's prediction (B, n) of the next period's measurement,
        after a period: q̂ + T q̂̇ + ½T² a and q̂̇ + T a, a the acceleration commanded for
        the measurement's time (H's entry Lmax − L), as :func:`_observe_row` will predict
        it.  What the diagnosis's sensor check compares the next reading with (its
        innovation is the observer's own)."""
        T = float(P.S[0])
        Lmax = St.H.shape[0] - 1
        first = Lmax - P.G[_LAT, :, 0].astype(np.int64)
        a = St.H[first, 0, np.arange(St.H.shape[2])]
        X = St.X
        return X[_QH] + T * X[_VH] + (0.5 * T * T) * a, X[_VH] + T * a

    def give_back(self, P: DSMCConstants, St: DSMCState, joints: np.ndarray) -> None:
        """Joints (B, n) bool that were passive or locked and are active again (the
        diagnosis gave them back): their estimator restarts from the model's value, as
        at t = 0 (k = k̂ = 1, b = ḃ = 0, k uncertain by ``p_k_jump``, CUSUM 0, the
        re-learning window ``alarm_hold`` open, so that the law uses k̂ = 1 until the
        filter is confident again; the law's b̂ restarts at 0), since what it learnt while the joint was lost is of
        a dead actuator; and their sliding surface restarts where the joint is (e(0) =
        e, ė(0) = ė, I = 0, z(0) = 0: no wound-up integral).  Written into St.X between
        periods (the Python-driven loop with a diagnosis)."""
        joints = np.asarray(joints, dtype=bool)
        if not joints.any():
            return
        p, X, W = self.params, St.X, St.W
        T = float(P.S[0])
        for slot, value in ((_K, 1.0), (_KHAT, 1.0), (_B, 0.0), (_BD, 0.0), (_P00, p.p_k_jump), (_P01, 0.0),
                            (_P02, 0.0), (_P11, 4.0), (_P12, 0.0), (_P22, 4.0), (_CUS, 0.0),
                            (_HOLD, float(np.round(p.alarm_hold / T))), (_HELD, 1.0), (_BLAW, 0.0), (_I, 0.0),
                            (_SIG, 0.0)):
            X[slot] = np.where(joints, value, X[slot])
        # e and ė of the period just run: W keeps e; ė from the diagnostic s = ė + Λ e
        lam_e = P.G[2]
        X[_E0] = np.where(joints, W[_EE], X[_E0])
        X[_ED0] = np.where(joints, X[_S] - lam_e * W[_EE], X[_ED0])


@kernel
def _observe_row(b, started, observe, X, H, bus, G, S_, W):  # noqa: C901
    """The first half of a period for scenario b, per joint i (writes X's e0, ė0, I, z,
    ∫σ, q̂, q̂̇, s, σ̂ and W's q_now, q̇_now, a_cmd, e; and the momentum's q±, q̇±).

    The measurement (q, q̇) is of time t − L T; the histories H hold the last Lmax + 1
    periods, newest last, and a scenario with latency L reads entry Lmax − L (the same
    numbers alone and in a batch).  The kinematic observer estimates the state at the
    measurement's time (predict with the acceleration commanded then, correct with the
    measured q, q̇; joints with ideal sensors are fed back as measured); the state is
    then carried forward over the latency with the accelerations commanded since.
    """
    T, z_max, eps, q_reset, v_reset, v_cap = S_[0], S_[1], S_[19], S_[25], S_[26], S_[27]
    Lmax = H.shape[0] - 1
    n = bus.shape[2]
    first = Lmax - int(G[_LAT, b, 0])
    for i in range(n):
        q, v = bus[SIG.QM, b, i], bus[SIG.VM, b, i]
        reset = 0.0
        if started and observe and G[_OBS, b, i] > 0.0:
            a_del = H[first, 0, b, i]
            qp = X[_QH, b, i] + T * X[_VH, b, i] + (0.5 * T * T) * a_del
            vp = X[_VH, b, i] + T * a_del
            iq = q - qp
            iv = v - vp if np.isfinite(v) else 0.0
            measured_v = G[_KO + 3, b, i] > 0.0
            if abs(iq) > q_reset or (measured_v and abs(iv) > v_reset):
                # the reading jumped: restart at it, no velocity made of the jump; without a
                # measured velocity, the second period of a restart takes the readings'
                # difference (the reading before was kept as q̂)
                if measured_v:
                    vh = v
                elif X[_RESET, b, i] > 0.0:
                    vh = (q - X[_QH, b, i]) / T
                else:
                    vh = vp
                qh = q
                reset = 1.0
            else:
                qh = qp + G[_KO, b, i] * iq + G[_KO + 1, b, i] * iv
                vh = vp + G[_KO + 2, b, i] * iq + G[_KO + 3, b, i] * iv
            vh = min(max(vh, -v_cap), v_cap)
        else:
            qh, vh = q, v
        X[_RESET, b, i] = reset
        X[_QH, b, i], X[_VH, b, i] = qh, vh
        qn, vn = qh, vh
        for k in range(1, Lmax + 1):
            if k > first:
                qn, vn = qn + T * vn + (0.5 * T * T) * H[k, 0, b, i], vn + T * H[k, 0, b, i]
                vn = min(max(vn, -v_cap), v_cap)
        e, ed = qn - bus[SIG.QD, b, i], vn - bus[SIG.VD, b, i]
        if started:
            e0, ed0 = X[_E0, b, i], X[_ED0, b, i]
        else:
            e0, ed0 = e, ed
        lam_sum, lam_prod, lam_e = G[0, b, i], G[1, b, i], G[2, b, i]
        rho2, delta, i_gain, u_max = G[4, b, i], G[5, b, i], G[6, b, i], G[7, b, i]
        rho1 = G[3, b, i]
        a_r = bus[SIG.AD, b, i] - lam_sum * ed - lam_prod * e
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
        X[_E0, b, i], X[_ED0, b, i], X[_I, b, i], X[_Z, b, i] = e0, ed0, I, z_cl
        X[_SIG, b, i], X[_S, b, i], X[_SIGMA, b, i] = sig_pd, ed + lam_e * e, sigma_hat
        W[_QN, b, i], W[_VN, b, i], W[_ACMD, b, i], W[_EE, b, i] = qn, vn, a_cmd, e
        W[_PQ, b, i], W[_PQ + 1, b, i] = qh + eps * vh, qh - eps * vh
        W[_PV, b, i], W[_PV + 1, b, i] = vh + eps * a_cmd, vh - eps * a_cmd


@kernel
def _estimate_row(b, mode, X, H, W, N, law_row, G, S_, tau):  # noqa: C901
    """The second half of a period for scenario b.  ``mode`` bits: 1 — the estimator
    (momentum residual, excitation, start gate, Kalman filter, CUSUM; otherwise its slots
    are carried over); 2 — the command τ = (law − b̂)/k̂ from the inverse dynamics
    N[law_row], 4 — the command given in N[law_row] (an accommodated one); with 2 or 4,
    the command after saturation and ``a_pred`` enter the histories (module doc for the
    filter).  N rows R+, R−, the law at q̂.  Returns whether any command saturated."""
    T, a, adapt, k_min, k_max = S_[0], S_[2], S_[3] > 0.0, S_[4], S_[5]
    w_ex, arm_error, gate2, q_k, q_bd = S_[6], S_[7], S_[8], S_[9], S_[10]
    q_alarm, hold_n, r_var0, drift, threshold, w_r, pk_jump, pb_jump, eps = (S_[11], S_[12], S_[13], S_[14],
                                                                           S_[15], S_[16], S_[17], S_[18], S_[19])
    n_c, conf2, slew, deadband, b_slew = S_[20], S_[21], S_[22], S_[23], S_[24]
    Lmax = H.shape[0] - 1
    n = W.shape[2]
    saturated = False
    a_row = _APRED if mode & 4 else _ACMD      # what the observer predicts with
    first = Lmax - int(G[_LAT, b, 0])
    armed = False
    reset_row = False
    if mode & 1:
        for i in range(n):
            if X[_RESET, b, i] > 0.0:
                reset_row = True
        armed = X[_ARMED, b, 0] > 0.0
        if not armed:
            armed = True
            for i in range(n):
                if not abs(W[_EE, b, i]) < arm_error:
                    armed = False
    for i in range(n):
        if mode & 1:
            u_del = H[first, 1, b, i]
            rp, rm = N[_NRP, b, i], N[_NRM, b, i]
            pk = 0.5 * (rp + rm)
            beta = (rp - rm) / (2.0 * eps) - N[_NLAWH, b, i]
            if reset_row:
                # the observer restarted at a reading that jumped: re-anchor the momentum
                # (p would step) and learn nothing this period; the law's k̂, b̂ hold
                X[_P, b, i], X[_BETA, b, i] = pk, beta
            else:
                rho = (pk - X[_P, b, i]) / T - u_del - 0.5 * (beta + X[_BETA, b, i])
                r = a * X[_R, b, i] + (1.0 - a) * rho
                phi = a * X[_PHI, b, i] + (1.0 - a) * u_del
                phi_mean = X[_PMEAN, b, i] + w_ex * (phi - X[_PMEAN, b, i])
                phi_var = (1.0 - w_ex) * X[_PVAR, b, i] + w_ex * (phi - phi_mean) ** 2
                X[_P, b, i], X[_BETA, b, i], X[_R, b, i], X[_PHI, b, i] = pk, beta, r, phi
                X[_PMEAN, b, i], X[_PVAR, b, i], X[_ARMED, b, i] = phi_mean, phi_var, 1.0 if armed else 0.0
                excited = phi_var > gate2
                if armed:
                    _kalman(X, b, i, phi, r + phi, excited, T, q_k, q_bd, q_alarm, hold_n, r_var0, drift,
                            threshold, w_r, pk_jump, pb_jump, k_min, k_max, n_c)
                # The gain the law uses follows the filter's estimate only while that is excited
                # and confident, at most at the rate k_slew of ln k̂; else it holds (1 = the
                # model's value until a first confident estimate), except after an alarm (the
                # residual stopped fitting: the gain changed, e.g. a fault began or ended):
                # then, until confident again, it follows the estimate where that moves it
                # towards the model's value 1, the plain law's, never away from it (a held
                # k̂ = 0.5 after a fault ended doubled the command; a return to 1 on a second
                # alarm during a fault doubled its error).
                if not armed or not excited:
                    held = 1.0
                elif X[_P00, b, i] > conf2:
                    held = 2.0
                else:
                    held = 0.0
                k_law = X[_KHAT, b, i]
                if held == 0.0:
                    k_t = min(max(X[_K, b, i], k_min), k_max)
                    if abs(k_t - 1.0) < deadband:
                        k_t = 1.0
                elif X[_HOLD, b, i] > 0.0 and (X[_K, b, i] - k_law) * (1.0 - k_law) > 0.0:
                    k_t = min(X[_K, b, i], 1.0) if k_law < 1.0 else max(X[_K, b, i], 1.0)   # towards 1, not past
                else:
                    k_t = k_law
                X[_KHAT, b, i] = min(max(k_t, k_law * np.exp(-slew)), k_law * np.exp(slew))
                X[_HELD, b, i] = held
                # The law's b̂ is the filter's except while k is not confident (k and b then
                # trade off: a b̂ that drifts with a wrong k_est is not the torque the joint
                # lacks); it then holds, and rejoins the filter's at most b_slew T per period.
                if held != 2.0:
                    db = X[_B, b, i] - X[_BLAW, b, i]
                    X[_BLAW, b, i] += min(max(db, -b_slew), b_slew)
        k_hat = X[_KHAT, b, i] if adapt else 1.0
        X[_KHAT, b, i] = k_hat
        if mode & 6:
            b_hat = X[_BLAW, b, i] if adapt else 0.0
            u = (N[law_row, b, i] - b_hat) / k_hat if mode & 2 else N[law_row, b, i]
            tau[i] = u
            u_max = G[7, b, i]
            u_c = min(max(u, -u_max), u_max)
            if u_c != u:
                saturated = True
            for k in range(Lmax):
                H[k, 0, b, i], H[k, 1, b, i] = H[k + 1, 0, b, i], H[k + 1, 1, b, i]
            H[Lmax, 0, b, i], H[Lmax, 1, b, i] = W[a_row, b, i], u_c
    return saturated


@kernel
def _kalman(X, b, i, phi, y, excited, T, q_k, q_bd, q_alarm, hold_n, r_var0, drift, threshold, w_r, pk_jump,
            pb_jump, k_min, k_max, n_c):
    """One predict/update of joint i's filter on y = k φ + b (module doc), with
    F = [[1, 0, 0], [0, 1, T], [0, 0, 1]] and H = [φ, 1, 0]; k is not updated while φ
    is not excited (H[0] = 0).  The measurement variance is n_c times the per-period
    variance learnt (``r_var``): the residual's noise is correlated over n_c periods, so
    n_c samples carry the information of about one.  Reads and writes X at (b, i)."""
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
    R = n_c * max(r_var, r_var0)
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
    X[_K, b, i], X[_B, b, i], X[_BD, b, i] = k, bb, bd
    X[_P00, b, i], X[_P01, b, i], X[_P02, b, i] = p00, p01, p02
    X[_P11, b, i], X[_P12, b, i], X[_P22, b, i] = p11, p12, p22
    X[_CUS, b, i], X[_HOLD, b, i], X[_RVAR, b, i] = cusum, hold, r_var


@kernel
def _lost(codes, b, n):
    """(joints lost, any of them passive) of scenario b's codes: free swing (2) and stuck
    (4) make a joint passive, locked (3) holds it."""
    lost, passive = 0, False
    for i in range(n):
        cd = codes[b, i]
        if cd == 2 or cd == 4 or cd == 3:
            lost += 1
            if cd != 3:
                passive = True
    return lost, passive


@kernel
def _passive_law(b, c, St, codes, dyn, q, v, a_cmd, out):
    """The torques of the active joints A with the passive joints P delivering τ_P (the
    residual plus the filtered command), by collocated partial feedback linearisation
    (see :func:`_accommodated_row`); a_cmd's passive entries get q̈_P."""
    X, N = St.X, St.N
    n = X.shape[2]
    h, zero = N[_NM1, b], N[_NM0, b]
    for i in range(n):
        zero[i] = 0.0
    rnea(dyn, c, q, v, zero, h)
    M = St.M[b]
    crba(dyn, c, q, M)
    Pi, Ai = St.idx[b, 0], St.idx[b, 1]
    npas, nact = 0, 0
    for i in range(n):
        cd = codes[b, i]
        if cd == 2 or cd == 4:
            Pi[npas] = i
            npas += 1
        elif cd != 3:
            Ai[nact] = i
            nact += 1
    MPP = St.Mw[b, :npas, :npas]
    rhs = N[_NRHS, b, :npas]
    for r in range(npas):
        pr = Pi[r]
        dot = 0.0
        for k in range(nact):
            dot += M[pr, Ai[k]] * a_cmd[Ai[k]]
        rhs[r] = (X[_R, b, pr] + X[_PHI, b, pr] - h[pr]) - dot
        for k in range(npas):
            MPP[r, k] = M[pr, Pi[k]]
    sol = N[_NLAWH, b, :npas]
    solve(MPP, rhs, sol, St.Ms[b], N[_NY, b])
    for r in range(nact):
        ai = Ai[r]
        s1 = 0.0
        for k in range(nact):
            s1 += M[ai, Ai[k]] * a_cmd[Ai[k]]
        s2 = 0.0
        for k in range(npas):
            s2 += M[ai, Pi[k]] * sol[k]
        out[ai] = ((s1 + s2 + h[ai]) - X[_BLAW, b, ai]) / X[_KHAT, b, ai]
    for k in range(npas):
        a_cmd[Pi[k]] = sol[k]


@kernel
def _accommodated_row(b, c, St, codes, dyn, out):
    """The accommodated command of scenario b (see :meth:`AdaptiveDSMC.accommodate`):
    returns False (nothing accommodated: the plain law applies) or writes into ``out``
    the torques with passive and locked joints and into W[_APRED] the accelerations the
    model then predicts, and returns True.

    Partition the joints into active A, passive P (delivering τ_P, estimated as the
    residual plus the filtered command) and locked L (q̇_L = q̈_L = 0):

        q̈_P = M_PP⁻¹ (τ_P − h_P − M_PA a_A),    τ_A = M_AA a_A + M_AP q̈_P + h_A,

    with a_A the desired accelerations of the active joints and h = RNEA(q, q̇_L=0, 0).
    The lost joints are commanded St.probe (0 unless the diagnosis probes them).  At
    least one joint must stay active; otherwise nothing is changed."""
    X, W, N = St.X, St.W, St.N
    n = X.shape[2]
    lost, passive_any = _lost(codes, b, n)
    if lost == 0 or lost == n:
        return False
    q, v, a_cmd = W[_QN, b], N[_NZERO, b], W[_APRED, b]
    for i in range(n):
        lk = codes[b, i] == 3
        v[i] = 0.0 if lk else W[_VN, b, i]
        a_cmd[i] = 0.0 if lk else W[_ACMD, b, i]
    law = N[_NLAW, b]
    rnea(dyn, c, q, v, a_cmd, law)
    for i in range(n):
        out[i] = (law[i] - X[_BLAW, b, i]) / X[_KHAT, b, i]
    if passive_any:
        _passive_law(b, c, St, codes, dyn, q, v, a_cmd, out)
    for i in range(n):
        cd = codes[b, i]
        if cd == 2 or cd == 4 or cd == 3:
            out[i] = St.probe[b, i]        # 0, or the diagnosis's bounded probe
    return True


@kernel
def dsmc_step(b, c, t, P, St, D, bus, codes, dyn):
    """A whole period of :class:`AdaptiveDSMC` for scenario b (module doc):
    :func:`_observe_row`; the momentum pair R± = RNEA₀(q±, 0, q̇±), the law
    RNEA(q_now, q̇_now, a_cmd) and, with a latency, the inverse dynamics at the observer's
    state; :func:`_estimate_row` (the command into bus row TAU); with a diagnosis that
    lost joints (``codes``), the accommodated command (:func:`_accommodated_row`); when a
    command saturated, the observer's correction M⁻¹ k̂ (u_c − τ) = ABA(q, 0, x) −
    ABA(q, 0, 0).  D gets the diagnostics (s, σ̂, z, k̂, b̂, k's variance, the residual)."""
    X, H, W, N = St.X, St.H, St.W, St.N
    n = bus.shape[2]
    Lmax = H.shape[0] - 1
    started = St.started[b]
    _observe_row(b, started, P.observe, X, H, bus, P.G, P.S, W)
    estimate = started and P.adapt
    if estimate:
        mass_product(dyn, c, W[_PQ, b], W[_PV, b], N[_NRP, b])
        mass_product(dyn, c, W[_PQ + 1, b], W[_PV + 1, b], N[_NRM, b])
    rnea(dyn, c, W[_QN, b], W[_VN, b], W[_ACMD, b], N[_NLAW, b])
    law_h = _NLAW
    if Lmax > 0 and estimate:
        rnea(dyn, c, X[_QH, b], X[_VH, b], W[_ACMD, b], N[_NLAWH, b])
        law_h = _NLAWH
    if law_h == _NLAW:
        for i in range(n):
            N[_NLAWH, b, i] = N[_NLAW, b, i]
    tau = bus[SIG.TAU, b]
    _estimate_row(b, 1 if estimate else 0, X, H, W, N, _NLAW, P.G, P.S, tau)
    if _accommodated_row(b, c, St, codes, dyn, N[_NX_, b]):
        saturated = _estimate_row(b, 4, X, H, W, N, _NX_, P.G, P.S, tau)
    else:
        saturated = _estimate_row(b, 2, X, H, W, N, _NLAW, P.G, P.S, tau)
    if saturated and P.observe:
        x, m1 = N[_NX_, b], N[_NM1, b]
        for i in range(n):
            x[i] = X[_KHAT, b, i] * (H[Lmax, 1, b, i] - tau[i])
        minv(dyn, c, W[_QN, b], x, m1)
        for i in range(n):
            H[Lmax, 0, b, i] += m1[i] if P.G[_OBS, b, i] > 0.0 else 0.0
    St.started[b] = True
    for s in range(D.shape[0]):
        for i in range(n):
            D[s, b, i] = X[P.diag_slots[s], b, i]


AdaptiveDSMC.kernel = dsmc_step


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
