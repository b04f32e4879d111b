"""The corrected adaptive dynamic sliding-mode fault-tolerant controller (the default).

Derivation, stability argument and the differences from the paper: docs/corrections.md
(section "The corrected controller").  In short, for the plant (2)

    M(q) q̈ + C q̇ + G + F = K u + u_d,

with e = q − q_d:

* first-order surface      s = ė + Λ e                                  (replaces eq. 4)
* dynamic sliding variable σ = ṡ + λ s = q̈ − a_r,
                            a_r = q̈_d − (Λ + λ) ė − λ Λ e
* reaching law             σ̇ = −ρ1 σ − ρ2 sat(σ/δ)                      (eqs. 6, 14)
* control, integral form   u = K̂⁻¹ [ M(q)(a_r + z) + h(q, q̇) + F(q̇) − û_d ],
                            ż = −ρ1 σ̂ − ρ2 sat(σ̂/δ)                      (cf. eqs. 8, 15)

With exact estimates the torque makes q̈ = a_r + z, so σ = z and z obeys the reaching
law exactly; with estimation errors Δ = M⁻¹(K̃ u + ũ_d), σ = z + Δ and the integrator
z converges to −Δ, so σ is driven into a ball of radius ~|Δ̇|/ρ1: the dynamic sliding
mode rejects matched uncertainty through its *derivative*, not its size.  z is an
integral and a_r, K̂, û_d are continuous, so the torque u is continuous (u̇ is the
designed quantity; u is its integral, computed in closed form as the paper's
Remark 3.3 intends).

The fault factors and the disturbance are estimated from inverse dynamics, the
observation y = RNEA(q, q̇, q̈̂) = K u + u_d (q̈̂ from the measured velocity), by a
per-joint two-state Kalman filter on y_i = k_i u_i + b_i: k_i a random walk projected
onto [k_min, 1], b_i = û_d,i a bounded (Ornstein–Uhlenbeck) disturbance.  The bound on
b is what tells a fault (a persistent change of the gain on u) from a disturbance.
z is clamped to |z| <= z_max (anti-windup: a joint that cannot follow, e.g. a stuck
actuator, must not wind up the integrator whose coupling torques reach the others).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError
from .base import Controller, ControllerParams, StepOutput, joint_constant, sat

__all__ = ["AdaptiveDSMC", "DSMCParams", "DSMCState", "NonAdaptiveDSMC"]


@dataclass(frozen=True)
class DSMCParams(ControllerParams):
    """Gains of :class:`AdaptiveDSMC` (per joint unless said otherwise).

    lam_e : Λ, 1/s, > 0. Bandwidth of s = ė + Λe.
    lam_s : λ, 1/s, > 0. Bandwidth of σ = ṡ + λs.
    rho1, rho2 : reaching-law gains, 1/s and rad/s³, rho1 > 0, rho2 >= 0.
    delta : boundary-layer width δ of sat(σ/δ), rad/s², > 0.
    adapt : estimate K and u_d online (False: K̂ = I, û_d = 0, only the sliding integrator acts).
    k_min : lower bound of the projection of k̂ (0 < k_min <= 1).
    z_max : bound on |z|, rad/s², > 0 (anti-windup).
    k_rate : random-walk intensity of k in the Kalman filter, 1/√s, > 0 (how fast k may change).
    sigma_b : prior standard deviation of the disturbance b, N·m, > 0.
    tau_b : correlation time of the disturbance b, s, > 0.
    sigma_y : standard deviation of the torque observation, N·m, > 0.
    p_k0, p_k_max : initial and largest variance of k̂, > 0.
    accel_bandwidth : low-pass on the acceleration estimate, rad/s (inf: raw backward difference).
    """

    lam_e: float | np.ndarray = 8.0
    lam_s: float | np.ndarray = 8.0
    rho1: float | np.ndarray = 60.0
    rho2: float | np.ndarray = 2.0
    delta: float | np.ndarray = 1.0
    adapt: bool = True
    k_min: float = 0.05
    z_max: float = 200.0
    k_rate: float = 0.05
    sigma_b: float = 2.0
    tau_b: float = 0.05
    sigma_y: float = 0.05
    p_k0: float = 0.01
    p_k_max: float = 0.25
    accel_bandwidth: float = np.inf

    _positive = ("lam_e", "lam_s", "rho1", "delta")
    _nonnegative = ("rho2",)

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.adapt, (bool, np.bool_)):
            raise ParameterError(f"DSMCParams.adapt must be true or false, got {self.adapt!r}")
        if isinstance(self.k_min, bool) or not isinstance(self.k_min, (int, float, np.number)) \
                or not (0 < self.k_min <= 1):
            raise ParameterError(f"DSMCParams.k_min must be in (0, 1], got {self.k_min!r}")
        for name in ("z_max", "k_rate", "sigma_b", "tau_b", "sigma_y", "p_k0", "p_k_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not (np.isfinite(v) and v > 0):
                raise ParameterError(f"DSMCParams.{name} must be finite and > 0, got {v!r}")
        if not (self.accel_bandwidth > 0):
            raise ParameterError(f"DSMCParams.accel_bandwidth must be > 0 (inf = no filter), got {self.accel_bandwidth!r}")


class DSMCState(NamedTuple):
    """Evolving state of :class:`AdaptiveDSMC`; every array is (B, n)."""

    period: float        # control period T, s
    started: bool        # False before the first measurement
    z: np.ndarray        # sliding integrator, rad/s²
    q_prev: np.ndarray
    v_prev: np.ndarray
    a_est: np.ndarray    # filtered acceleration estimate, rad/s²
    a_r_prev: np.ndarray
    u_prev: np.ndarray   # torque commanded over the last period, N·m
    k_hat: np.ndarray    # fault-factor estimate
    b_hat: np.ndarray    # Kalman estimate of the disturbance b, N·m
    d_hat: np.ndarray    # disturbance estimate used by the control law (= b̂), N·m
    p11: np.ndarray      # Kalman covariance of (k, b)
    p12: np.ndarray
    p22: np.ndarray


class AdaptiveDSMC(Controller):
    """Corrected adaptive dynamic sliding-mode fault-tolerant controller (see module doc)."""

    name = "dsmc"
    Params = DSMCParams
    estimate_keys = ("k_hat", "d_hat")

    def initial_state(self, q0, v0, period):
        B = q0.shape[0]
        zeros = np.zeros((B, self.n))
        p0k, p0b = self.params.p_k0, self.params.sigma_b ** 2
        return DSMCState(float(period), False, zeros, q0.copy(), v0.copy(), zeros, zeros, zeros,
                         np.ones((B, self.n)), zeros, zeros,
                         np.full((B, self.n), p0k), zeros, np.full((B, self.n), p0b))

    def step(self, state: DSMCState, t, q, v, ref):
        T = state.period
        c = self._constants(T, q.shape[0], _DSMCConstants.make)
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        a_r = ad - c.lam_sum * ed - c.lam_prod * e        # a_r = q̈_d − (Λ + λ) ė − λΛ e
        s = ed + c.lam_e * e
        z, k_hat, b_hat, d_hat = state.z, state.k_hat, state.b_hat, state.d_hat
        p11, p12, p22, a_est = state.p11, state.p12, state.p22, state.a_est
        if state.started:
            a_raw = (v - state.v_prev) / c.T
            if c.alpha_acc is not None:
                a_est = a_est + c.alpha_acc * (a_raw - a_est)
            else:
                a_est = a_raw
            # a_est is the mean acceleration over the last period: compare it with the
            # mid-period a_r, and evaluate inverse dynamics at the mid-period state.
            sigma = a_est - c.half * (a_r + state.a_r_prev)
            if c.adapt:
                y = self.arm.rnea_batch(c.half * (q + state.q_prev), c.half * (v + state.v_prev), a_est)
                k_hat, b_hat, d_hat, p11, p12, p22 = self._estimate(state, y, T, c)
            z = z + c.T * (c.neg_rho1 * sigma - c.rho2 * sat(sigma, c.delta))
            z = np.minimum(np.maximum(z, c.neg_z_max), c.z_max)          # anti-windup
        else:
            sigma = np.zeros_like(q)
        tau = (self.arm.rnea_batch(q, v, a_r + z) - d_hat) / k_hat
        new = DSMCState(T, True, z, q, v, a_est, a_r, tau, k_hat, b_hat, d_hat, p11, p12, p22)
        return StepOutput(tau, new, {"s": s, "sigma": sigma, "z": z, "k_hat": k_hat, "d_hat": d_hat})

    def _estimate(self, st: DSMCState, y, T, c=None):
        """One Kalman step per joint on y = k u + b (see the module doc).

        Predict: k random walk (variance + k_rate² T, capped), b ← ρ b with
        ρ = exp(−T/τ_b) and variance ρ² P_bb + σ_b²(1 − ρ²).  Update with H = [u, 1]
        and observation variance σ_y²; project k̂ onto [k_min, 1].
        """
        if c is None:
            c = self._constants(T, y.shape[0], _DSMCConstants.make)
        u = st.u_prev
        b = c.rho_b * st.b_hat
        p11 = np.minimum(st.p11 + c.q_k, c.p_k_max)
        p12 = c.rho_b * st.p12
        p22 = c.rho_b2 * st.p22 + c.q_b
        err = y - (st.k_hat * u + b)
        pu1 = p11 * u + p12
        pu2 = p12 * u + p22
        den = c.r_y + u * pu1 + pu2
        g1, g2 = pu1 / den, pu2 / den
        k_hat = np.minimum(np.maximum(st.k_hat + g1 * err, c.k_min), c.one)   # projection onto [k_min, 1]
        b_hat = b + g2 * err
        p11, p12, p22 = p11 - g1 * pu1, p12 - g1 * pu2, p22 - g2 * pu2
        return k_hat, b_hat, b_hat, p11, p12, p22


class _DSMCConstants(NamedTuple):
    """Per-run constants of :class:`AdaptiveDSMC` (see ``Controller._constants``)."""

    T: np.ndarray            # 0-d arrays: numpy multiplies them faster than Python floats
    half: np.ndarray
    one: np.ndarray
    lam_e: np.ndarray        # (B, n) gains and their combinations
    lam_sum: np.ndarray      # Λ + λ
    lam_prod: np.ndarray     # λ Λ
    neg_rho1: np.ndarray
    rho2: np.ndarray
    delta: np.ndarray
    alpha_acc: np.ndarray | None   # 1 − exp(−ω_a T), None without the filter
    z_max: np.ndarray
    neg_z_max: np.ndarray
    rho_b: np.ndarray        # exp(−T / τ_b)
    rho_b2: np.ndarray
    q_b: np.ndarray          # σ_b² (1 − ρ_b²)
    q_k: np.ndarray          # k_rate² T
    r_y: np.ndarray          # σ_y²
    k_min: np.ndarray
    p_k_max: np.ndarray
    adapt: bool

    @staticmethod
    def make(p: DSMCParams, T: float, B: int, n: int) -> "_DSMCConstants":
        j = lambda x: joint_constant(x, B, n)  # noqa: E731
        return _DSMCConstants(
            T=np.array(T), half=np.array(0.5), one=np.array(1.0),
            lam_e=j(p.lam_e), lam_sum=j(p.lam_e + p.lam_s), lam_prod=j(p.lam_s * p.lam_e),
            neg_rho1=j(-p.rho1), rho2=j(p.rho2), delta=j(p.delta),
            alpha_acc=np.array(1.0 - np.exp(-p.accel_bandwidth * T)) if np.isfinite(p.accel_bandwidth) else None,
            z_max=np.array(p.z_max), neg_z_max=np.array(-p.z_max),
            rho_b=np.array(np.exp(-T / p.tau_b)), rho_b2=np.array(np.exp(-2.0 * T / p.tau_b)),
            q_b=np.array(p.sigma_b ** 2 * (1.0 - np.exp(-2.0 * T / p.tau_b))),
            q_k=np.array(p.k_rate ** 2 * T), r_y=np.array(p.sigma_y ** 2),
            k_min=np.array(p.k_min), p_k_max=np.array(p.p_k_max), adapt=bool(p.adapt))


class NonAdaptiveDSMC(AdaptiveDSMC):
    """The corrected DSMC with adaptation off (K̂ = I, û_d = 0): a baseline."""

    name = "dsmc-noadapt"

    def __init__(self, arm, params: DSMCParams | None = None, **overrides):
        overrides.setdefault("adapt", False)
        super().__init__(arm, params, **overrides)
