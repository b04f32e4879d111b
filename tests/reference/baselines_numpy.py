"""Plain-numpy references of the built-in baseline controllers (ctc-pd, ctc-pid, tde,
adrc, smc-sign, smc-sat, paper-printed).

These are the numpy implementations the package used before its per-period arithmetic
became numba kernels (``git show b736606:dsmc_pin/controllers/<module>.py``), kept here
as independent references: whole-array numpy expressions of each module's equations,
sharing no per-period code with the kernels.  They reuse the package's parameter classes
(validation) and its per-run set-up helpers (``slow_factor``, ``observer_gains``,
``default_m_bar``: computed once in ``initial_state``, not per period), and call
Pinocchio through the same arm methods.

``reference_for(ctrl)`` builds the reference of a package controller (same arm, same
parameters).  The references are not registered: they are reached only from the tests.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import numpy as np

from dsmc_pin.controllers.adrc import ModelADRC, observer_gains
from dsmc_pin.controllers.base import Controller, StepOutput, joint_constant
from dsmc_pin.controllers.baselines import ClassicalSMC, ComputedTorquePD
from dsmc_pin.controllers.pid import ComputedTorquePID, slow_factor
from dsmc_pin.controllers.printed import PaperPrintedDSMC
from dsmc_pin.controllers.tde import TimeDelayEstimation, default_m_bar
from reference import check_rows

__all__ = ["REFERENCES", "RefADRC", "RefCTCPD", "RefPID", "RefPrinted", "RefSMC", "RefTDE", "reference_for", "sat"]


def sat(x: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Eq. (14): x/δ inside |x| <= δ, sign(x) outside."""
    assert np.all(width > 0.0), width                  # a boundary layer of width δ > 0
    return np.clip(x / width, -1.0, 1.0)


# ----------------------------------------------------------------------------- ctc-pd
class _CTCState(NamedTuple):
    period: float
    kp: np.ndarray
    kd: np.ndarray
    s_gain: np.ndarray


class RefCTCPD(Controller):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e)."""

    name = "ref-ctc-pd"
    Params = ComputedTorquePD.Params

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        return _CTCState(float(period), j(p.kp), j(p.kd), j(np.asarray(p.kp) / np.asarray(p.kd)))

    def step(self, state, t, q, v, ref):
        check_rows(q.shape[0], self.n, q, v, *np.broadcast_arrays(*ref, q)[:3])
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        tau = self.arm.rnea_batch(q, v, ad - state.kd * ed - state.kp * e)
        return StepOutput(tau, state, {"s": ed + state.s_gain * e})


# ----------------------------------------------------------------------------- smc
class _SMCState(NamedTuple):
    period: float
    lam: np.ndarray
    k: np.ndarray
    k_lin: np.ndarray
    delta: np.ndarray
    sign: bool


class RefSMC(Controller):
    """u = RNEA(q, q̇, q̈_d − Λė − k_lin s − k sw(s)), s = ė + Λe."""

    name = "ref-smc"
    Params = ClassicalSMC.Params

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        return _SMCState(float(period), j(p.lam), j(p.k), j(p.k_lin), j(p.delta), p.switching == "sign")

    def step(self, state, t, q, v, ref):
        check_rows(q.shape[0], self.n, q, v, *np.broadcast_arrays(*ref, q)[:3])
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        s = ed + state.lam * e
        sw = np.sign(s) if state.sign else sat(s, state.delta)
        tau = self.arm.rnea_batch(q, v, ad - state.lam * ed - state.k_lin * s - state.k * sw)
        return StepOutput(tau, state, {"s": s})


# ----------------------------------------------------------------------------- ctc-pid
class _PIDState(NamedTuple):
    started: bool
    xi: np.ndarray
    T: float
    kp: np.ndarray
    kd: np.ndarray
    ki: np.ndarray
    b: np.ndarray
    c: np.ndarray
    i_max: np.ndarray
    s_gain: np.ndarray


class RefPID(Controller):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e − K_i ξ), bumpless start, |z| <= i_max."""

    name = "ref-ctc-pid"
    Params = ComputedTorquePID.Params

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        b, c = (j(x) for x in slow_factor(p.kp, p.kd, p.ki))
        return _PIDState(False, np.zeros((B, self.n)), float(period), j(p.kp), j(p.kd), j(p.ki), b, c,
                         j(p.i_max), j(np.asarray(p.kp) / np.asarray(p.kd)))

    def step(self, state, t, q, v, ref):
        check_rows(q.shape[0], self.n, q, v, *np.broadcast_arrays(*ref, q)[:3])
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        st = state
        pd_extra = (st.kd - st.b) * ed + (st.kp - st.c) * e
        ki_safe = np.where(st.ki > 0, st.ki, 1.0)
        xi = st.xi
        if not st.started and self.params.bumpless:
            xi = np.where(st.ki > 0, -pd_extra / ki_safe, 0.0)
        lo, hi = (-pd_extra - st.i_max) / ki_safe, (-pd_extra + st.i_max) / ki_safe
        xi = np.where(st.ki > 0, np.minimum(np.maximum(xi, lo), hi), xi)
        z = -pd_extra - st.ki * xi
        # the anti-windup bound this reference implements: |z| <= i_max where there is an integrator
        assert np.all(np.where(st.ki > 0, np.abs(z) <= st.i_max * (1 + 1e-12) + 1e-12, True)), (z, st.i_max)
        tau = self.arm.rnea_batch(q, v, ad - st.b * ed - st.c * e + z)
        return StepOutput(tau, st._replace(started=True, xi=xi + st.T * e), {"s": ed + st.s_gain * e, "z": z})


# ----------------------------------------------------------------------------- tde
class _TDEState(NamedTuple):
    k: int
    v_prev: np.ndarray
    u_prev: np.ndarray
    h_hat: np.ndarray
    T: float
    kp: np.ndarray
    kd: np.ndarray
    m_bar: np.ndarray
    alpha: np.ndarray
    s_gain: np.ndarray


class RefTDE(Controller):
    """u_k = M̄(q̈_d − K_d ė − K_p e) + Ĥ_k, Ĥ_k low-passed u_{k−1} − M̄ (q̇_k − q̇_{k−1})/T."""

    name = "ref-tde"
    Params = TimeDelayEstimation.Params
    estimate_keys = ("h_hat",)

    def initial_state(self, q0, v0, period):
        B, p, T = q0.shape[0], self.params, float(period)
        j = partial(joint_constant, B=B, n=self.n)
        m_bar = default_m_bar(self.arm, np.asarray(q0, dtype=float)) if p.m_bar is None else j(p.m_bar)
        w = np.asarray(p.estimate_bandwidth, dtype=float)
        alpha = j(np.where(np.isfinite(w), -np.expm1(-np.where(np.isfinite(w), w, 0.0) * T), 1.0))
        zeros = np.zeros((B, self.n))
        return _TDEState(0, np.array(v0, dtype=float), zeros, zeros, T, j(p.kp), j(p.kd), m_bar, alpha,
                         j(np.asarray(p.kp) / np.asarray(p.kd)))

    def step(self, state, t, q, v, ref):
        check_rows(q.shape[0], self.n, q, v, *np.broadcast_arrays(*ref, q)[:3])
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        h = state.h_hat
        if state.k == 0:
            h = self.arm.rnea_batch(q, v, np.zeros_like(q))
        else:
            assert state.T > 0.0 and np.all(state.m_bar > 0.0), (state.T, state.m_bar)   # divides by T
            h_raw = state.u_prev - state.m_bar * ((v - state.v_prev) / state.T)
            h = h + state.alpha * (h_raw - h)
        tau = state.m_bar * (ad - state.kd * ed - state.kp * e) + h
        return StepOutput(tau, state._replace(k=state.k + 1, v_prev=np.array(v), u_prev=tau, h_hat=h),
                          {"s": ed + state.s_gain * e, "h_hat": h})


# ----------------------------------------------------------------------------- adrc
class _ADRCState(NamedTuple):
    started: bool
    z1: np.ndarray
    z2: np.ndarray
    a_prev: np.ndarray
    T: float
    kp: np.ndarray
    kd: np.ndarray
    L1: np.ndarray
    L2: np.ndarray
    d_max: np.ndarray
    s_gain: np.ndarray


class RefADRC(Controller):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e − d̂), d̂ from the discrete extended-state observer."""

    name = "ref-adrc"
    Params = ModelADRC.Params
    estimate_keys = ("d_hat",)

    def initial_state(self, q0, v0, period):
        B, p, T = q0.shape[0], self.params, float(period)
        j = partial(joint_constant, B=B, n=self.n)
        L1, L2 = observer_gains(p.omega_o, T)
        zeros = np.zeros((B, self.n))
        return _ADRCState(False, zeros, zeros, zeros, T, j(p.kp), j(p.kd), j(L1), j(L2), j(p.d_max),
                          j(np.asarray(p.kp) / np.asarray(p.kd)))

    def step(self, state, t, q, v, ref):
        check_rows(q.shape[0], self.n, q, v, *np.broadcast_arrays(*ref, q)[:3])
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        if state.started:
            z1 = state.z1 + state.T * (state.a_prev + state.z2)
            nu = v - z1
            z1 = z1 + state.L1 * nu
            z2 = np.minimum(np.maximum(state.z2 + state.L2 * nu, -state.d_max), state.d_max)
            assert np.all(np.abs(z2) <= state.d_max), (z2, state.d_max)     # the observer's clamp
        else:
            z1, z2 = np.array(v, dtype=float), state.z2
        a = ad - state.kd * ed - state.kp * e - z2
        tau = self.arm.rnea_batch(q, v, a)
        return StepOutput(tau, state._replace(started=True, z1=z1, z2=z2, a_prev=a),
                          {"s": ed + state.s_gain * e, "d_hat": z2})


# ----------------------------------------------------------------------------- paper-printed
class _PrintedState(NamedTuple):
    u: np.ndarray
    k_hat: np.ndarray
    d_hat: np.ndarray
    T: float
    L: np.ndarray
    P: np.ndarray
    rho1: np.ndarray
    rho2: np.ndarray
    delta: np.ndarray
    T_gamma: np.ndarray
    T_eta: np.ndarray
    adapt: bool


class RefPrinted(Controller):
    """Eqs. (4), (8), (14), (15) and the Lyapunov adaptive laws, forward Euler."""

    name = "ref-paper-printed"
    Params = PaperPrintedDSMC.Params
    estimate_keys = ("k_hat", "d_hat")

    def initial_state(self, q0, v0, period):
        B, p, T = q0.shape[0], self.params, float(period)
        j = partial(joint_constant, B=B, n=self.n)
        return _PrintedState(np.zeros((B, self.n)), j(p.k_hat0), j(p.d_hat0), T, j(p.L), j(p.P), j(p.rho1),
                             j(p.rho2), j(p.delta), j(T * np.asarray(p.gamma)), j(T * np.asarray(p.eta)),
                             bool(p.adapt))

    def step(self, state, t, q, v, ref):
        check_rows(q.shape[0], self.n, q, v, *np.broadcast_arrays(*ref, q)[:3])
        c = state
        _, vd, ad = ref
        u, k_hat, d_hat = state.u, state.k_hat, state.d_hat
        ed = v - vd
        s = c.L * ed + c.P * u
        acc_model = self.arm.aba_batch(q, v, k_hat * u + d_hat)
        assert np.all(c.P != 0.0), c.P                     # eq. (15) divides by P
        u_dot = (-c.rho1 * s - c.rho2 * sat(s, c.delta) - c.L * acc_model + c.L * ad) / c.P
        if c.adapt:
            g_ls = self.arm.minv_batch(q, c.L * s)
            k_hat = k_hat + c.T_gamma * u * g_ls
            d_hat = d_hat + c.T_eta * g_ls
        u_new = u + c.T * u_dot
        return StepOutput(u_new, state._replace(u=u_new, k_hat=k_hat, d_hat=d_hat),
                          {"s": s, "k_hat": k_hat, "d_hat": d_hat})


#: Package controller class -> its numpy reference class.
REFERENCES: dict[type[Controller], type[Controller]] = {
    ComputedTorquePD: RefCTCPD,
    ComputedTorquePID: RefPID,
    TimeDelayEstimation: RefTDE,
    ModelADRC: RefADRC,
    ClassicalSMC: RefSMC,
    PaperPrintedDSMC: RefPrinted,
}


def reference_for(ctrl: Controller) -> Controller:
    """The numpy reference of the package controller ``ctrl`` (same arm, same parameters)."""
    return REFERENCES[type(ctrl)](ctrl.arm, ctrl.params)
