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
observation RNEA(q, q̇, q̈̂) = K u + u_d (q̈̂ from the measured velocity), by a per-joint
recursive least-squares fit of y_i = k_i u_i + b_i with exponential forgetting and
projection of k̂_i onto [k_min, 1], plus a first-order disturbance observer
û̇_d = ω_d (y − K̂ u − û_d).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError
from .base import Controller, ControllerParams, StepOutput, sat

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
    memory : time constant of the RLS forgetting, s, > 0.
    disturbance_bandwidth : ω_d of the disturbance observer, rad/s, > 0.
    accel_bandwidth : low-pass on the acceleration estimate, rad/s (inf: raw backward difference).
    p0 : initial RLS covariance for (k, b), > 0.
    p_max : bound on the trace of the RLS covariance (anti wind-up), > 0.
    """

    lam_e: float | np.ndarray = 8.0
    lam_s: float | np.ndarray = 8.0
    rho1: float | np.ndarray = 60.0
    rho2: float | np.ndarray = 2.0
    delta: float | np.ndarray = 1.0
    adapt: bool = True
    k_min: float = 0.05
    memory: float = 0.5
    disturbance_bandwidth: float = 30.0
    accel_bandwidth: float = np.inf
    p0: tuple[float, float] = (1e-3, 1.0)
    p_max: float = 10.0

    _positive = ("lam_e", "lam_s", "rho1", "delta")
    _nonnegative = ("rho2",)

    def __post_init__(self):
        super().__post_init__()
        if not (0 < self.k_min <= 1):
            raise ParameterError(f"DSMCParams.k_min must be in (0, 1], got {self.k_min!r}")
        for name in ("memory", "disturbance_bandwidth", "p_max"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ParameterError(f"DSMCParams.{name} must be finite and > 0, got {v!r}")
        if not (self.accel_bandwidth > 0):
            raise ParameterError(f"DSMCParams.accel_bandwidth must be > 0 (inf = no filter), got {self.accel_bandwidth!r}")
        if len(self.p0) != 2 or not all(np.isfinite(x) and x > 0 for x in self.p0):
            raise ParameterError(f"DSMCParams.p0 must be two positive numbers, got {self.p0!r}")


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
    b_hat: np.ndarray    # RLS intercept (window mean of the disturbance), N·m
    d_hat: np.ndarray    # disturbance estimate used by the control law, N·m
    p11: np.ndarray      # RLS covariance entries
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
        p0k, p0b = self.params.p0
        return DSMCState(float(period), False, zeros, q0.copy(), v0.copy(), zeros, zeros, zeros,
                         np.ones((B, self.n)), zeros, zeros,
                         np.full((B, self.n), p0k), zeros, np.full((B, self.n), p0b))

    def step(self, state: DSMCState, t, q, v, ref):
        p, T = self.params, state.period
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        a_r = ad - (p.lam_e + p.lam_s) * ed - (p.lam_s * p.lam_e) * e
        s = ed + p.lam_e * e
        z, k_hat, b_hat, d_hat = state.z, state.k_hat, state.b_hat, state.d_hat
        p11, p12, p22, a_est = state.p11, state.p12, state.p22, state.a_est
        if state.started:
            a_raw = (v - state.v_prev) / T
            if np.isfinite(p.accel_bandwidth):
                alpha = 1.0 - np.exp(-p.accel_bandwidth * T)
                a_est = a_est + alpha * (a_raw - a_est)
            else:
                a_est = a_raw
            # a_est is the mean acceleration over the last period: compare it with the
            # mid-period a_r, and evaluate inverse dynamics at the mid-period state.
            sigma = a_est - 0.5 * (a_r + state.a_r_prev)
            if p.adapt:
                y = self.arm.rnea_batch(0.5 * (q + state.q_prev), 0.5 * (v + state.v_prev), a_est)
                k_hat, b_hat, d_hat, p11, p12, p22 = self._estimate(state, y, T)
            z = z + T * (-p.rho1 * sigma - p.rho2 * sat(sigma, p.delta))
        else:
            sigma = np.zeros_like(q)
        tau = (self.arm.rnea_batch(q, v, a_r + z) - d_hat) / k_hat
        new = DSMCState(T, True, z, q, v, a_est, a_r, tau, k_hat, b_hat, d_hat, p11, p12, p22)
        return StepOutput(tau, new, {"s": s, "sigma": sigma, "z": z, "k_hat": k_hat, "d_hat": d_hat})

    def _estimate(self, st: DSMCState, y, T):
        """RLS on y = k u + b per joint, forgetting factor exp(−T/memory), k̂ projected."""
        p = self.params
        lam = np.exp(-T / p.memory)
        u = st.u_prev
        err = y - (st.k_hat * u + st.b_hat)
        pu1 = st.p11 * u + st.p12
        pu2 = st.p12 * u + st.p22
        den = lam + u * pu1 + pu2
        g1, g2 = pu1 / den, pu2 / den
        k_hat = np.clip(st.k_hat + g1 * err, p.k_min, 1.0)
        b_hat = st.b_hat + g2 * err
        p11 = (st.p11 - g1 * pu1) / lam
        p12 = (st.p12 - g1 * pu2) / lam
        p22 = (st.p22 - g2 * pu2) / lam
        tr = p11 + p22
        scale = np.where(tr > p.p_max, p.p_max / tr, 1.0)
        p11, p12, p22 = p11 * scale, p12 * scale, p22 * scale
        alpha = 1.0 - np.exp(-p.disturbance_bandwidth * T)
        d_hat = st.d_hat + alpha * (y - k_hat * u - st.d_hat)
        return k_hat, b_hat, d_hat, p11, p12, p22


class NonAdaptiveDSMC(AdaptiveDSMC):
    """The corrected DSMC with adaptation off (K̂ = I, û_d = 0): a baseline."""

    name = "dsmc-noadapt"

    def __init__(self, arm, params: DSMCParams | None = None, **overrides):
        overrides.setdefault("adapt", False)
        super().__init__(arm, params, **overrides)
