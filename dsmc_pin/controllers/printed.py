"""The paper's control law exactly as printed: eqs. (4), (8), (14), (15) and the
adaptive laws that the Lyapunov function (11) implies.

It does not track, and that is the point of keeping it: on the surface s = 0 of
eq. (4), s = L ė + P u gives u = −P⁻¹ L ė, a pure velocity-error feedback with no
position term and no gravity compensation, so driving s to zero cannot make e
converge (docs/corrections.md, "Why the printed law does not track").

* surface (4):              s = L ė + P u,   L = diag(l_i) < 0,  P = diag(p_i) > 0
* control (8) with (14):    u̇ = P⁻¹ { −ρ1 s − ρ2 sat(s/δ) − L [f(x) + g(x)(K̂ u + û_d)] + L q̈_d }
* integral form (15):       u = ∫ u̇ dt (the printed "u̇ = P⁻¹ ∫ ..." is read as u = P⁻¹ ∫ ...;
                            both integrate (8)), forward Euler at the control period
* adaptive laws from (11):  k̂̇ = Γ diag(u) gᵀ Lᵀ s,   û̇_d = η gᵀ Lᵀ s
  (the printed (9)–(10) are garbled: λ_i is never defined; these are the laws for which
  the cross terms of V̇ in (12) cancel, re-derived in docs/corrections.md)

f(x) = −M⁻¹(C q̇ + G + F) and g(x) = M⁻¹ come from Pinocchio (eq. 3):
f + g τ = ABA(q, q̇, τ).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .base import Controller, ControllerParams, StepOutput, joint_constant, sat

__all__ = ["PaperPrintedDSMC", "PrintedParams", "PrintedState"]


@dataclass(frozen=True)
class PrintedParams(ControllerParams):
    """Section 4's gains: L = −I, P = 5I, ρ1 = ρ2 = 3.

    delta (δ of eq. 14), gamma (Γ) and eta (η) are not given in the paper; the
    defaults δ = 0.1, Γ = η = 1 are our choice.  ``adapt=False`` freezes K̂ and û_d at
    ``k_hat0`` and ``d_hat0`` (e.g. to give the law perfect knowledge of K and u_d).
    """

    L: float | np.ndarray = -1.0
    P: float | np.ndarray = 5.0
    rho1: float | np.ndarray = 3.0
    rho2: float | np.ndarray = 3.0
    delta: float | np.ndarray = 0.1
    gamma: float | np.ndarray = 1.0
    eta: float | np.ndarray = 1.0
    k_hat0: float | np.ndarray = 1.0
    d_hat0: float | np.ndarray = 0.0
    adapt: bool = True

    _positive = ("P", "rho1", "delta", "gamma", "eta")
    _nonnegative = ("rho2", "k_hat0")
    _negative = ("L",)

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.adapt, (bool, np.bool_)):
            from ..errors import ParameterError

            raise ParameterError(f"PrintedParams.adapt must be true or false, got {self.adapt!r}")

    def for_joints(self, n):
        out = super().for_joints(n)
        from ..signals import as_joint_array

        import dataclasses

        return dataclasses.replace(out, d_hat0=as_joint_array("PrintedParams.d_hat0", self.d_hat0, n))


class PrintedState(NamedTuple):
    period: float
    u: np.ndarray        # integrated torque of (15), N·m
    k_hat: np.ndarray
    d_hat: np.ndarray


class PaperPrintedDSMC(Controller):
    """The paper's adaptive dynamic sliding-mode law, as printed (it does not track)."""

    name = "paper-printed"
    Params = PrintedParams
    estimate_keys = ("k_hat", "d_hat")

    def initial_state(self, q0, v0, period):
        B = q0.shape[0]
        p = self.params
        return PrintedState(float(period), np.zeros((B, self.n)),
                            np.broadcast_to(p.k_hat0, (B, self.n)).astype(float),
                            np.broadcast_to(p.d_hat0, (B, self.n)).astype(float))

    def step(self, state: PrintedState, t, q, v, ref):
        T = state.period
        c = self._constants(T, q.shape[0], _PrintedConstants.make)   # the gains as (B, n) arrays
        qd, vd, ad = ref
        u, k_hat, d_hat = state.u, state.k_hat, state.d_hat
        ed = v - vd
        s = c.L * ed + c.P * u                                        # eq. (4)
        acc_model = self.arm.aba_batch(q, v, k_hat * u + d_hat)       # f(x) + g(x)(K̂u + û_d)
        u_dot = (c.neg_rho1 * s - c.rho2 * sat(s, c.delta) - c.L * acc_model + c.L * ad) / c.P   # (8), (14)
        if c.adapt:
            g_ls = self.arm.minv_batch(q, c.L * s)                    # gᵀ Lᵀ s (g = M⁻¹ symmetric)
            k_hat = k_hat + c.T_gamma * u * g_ls                     # k̂̇ = Γ diag(u) gᵀLᵀs
            d_hat = d_hat + c.T_eta * g_ls                           # û̇_d = η gᵀLᵀs
        u_new = u + c.T * u_dot                                       # (15): u = ∫ u̇
        return StepOutput(u_new, PrintedState(T, u_new, k_hat, d_hat),
                          {"s": s, "k_hat": k_hat, "d_hat": d_hat})


class _PrintedConstants(NamedTuple):
    """Per-run constants of :class:`PaperPrintedDSMC` (see ``Controller._constants``)."""

    T: np.ndarray
    L: np.ndarray
    P: np.ndarray
    neg_rho1: np.ndarray
    rho2: np.ndarray
    delta: np.ndarray
    T_gamma: np.ndarray      # T · Γ
    T_eta: np.ndarray        # T · η
    adapt: bool

    @staticmethod
    def make(p: PrintedParams, T: float, B: int, n: int) -> "_PrintedConstants":
        j = lambda x: joint_constant(x, B, n)  # noqa: E731
        return _PrintedConstants(np.array(T), j(p.L), j(p.P), j(-p.rho1), j(p.rho2), j(p.delta),
                                 j(T * p.gamma), j(T * p.eta), bool(p.adapt))
