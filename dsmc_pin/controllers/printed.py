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
from functools import partial
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError
from .base import Controller, ControllerParams, StepOutput, gain, joint_constant, sat
from .registry import register_controller

__all__ = ["PaperPrintedDSMC", "PrintedParams", "PrintedState"]


@dataclass(frozen=True)
class PrintedParams(ControllerParams):
    """Section 4's gains: L = −I, P = 5I, ρ1 = ρ2 = 3 (per joint).

    delta (δ of eq. 14, rad/s), gamma (Γ) and eta (η) are not given in the paper; the
    defaults δ = 0.1, Γ = η = 1 are our choice.  ``adapt=False`` freezes K̂ and û_d at
    ``k_hat0`` and ``d_hat0`` (N·m) (e.g. to give the law perfect knowledge of K and u_d).
    """

    L: float | np.ndarray = gain(-1.0, "<0")
    P: float | np.ndarray = gain(5.0, ">0")
    rho1: float | np.ndarray = gain(3.0, ">0")
    rho2: float | np.ndarray = gain(3.0, ">=0")
    delta: float | np.ndarray = gain(0.1, ">0")
    gamma: float | np.ndarray = gain(1.0, ">0")
    eta: float | np.ndarray = gain(1.0, ">0")
    k_hat0: float | np.ndarray = gain(1.0, ">=0")
    d_hat0: float | np.ndarray = gain(0.0, "finite")
    adapt: bool = True

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.adapt, (bool, np.bool_)):
            raise ParameterError(f"PrintedParams.adapt must be true or false, got {self.adapt!r}")


class PrintedState(NamedTuple):
    """Evolving state of :class:`PaperPrintedDSMC` and its per-run constants; arrays (B, n)."""

    u: np.ndarray        # integrated torque of (15), N·m
    k_hat: np.ndarray
    d_hat: np.ndarray    # N·m
    # constants
    T: float             # control period, s
    L: np.ndarray
    P: np.ndarray
    rho1: np.ndarray
    rho2: np.ndarray
    delta: np.ndarray
    T_gamma: np.ndarray  # T · Γ
    T_eta: np.ndarray    # T · η
    adapt: bool


@register_controller
class PaperPrintedDSMC(Controller):
    """The paper's adaptive dynamic sliding-mode law, as printed (it does not track)."""

    name = "paper-printed"
    Params = PrintedParams
    params: PrintedParams
    estimate_keys = ("k_hat", "d_hat")

    def initial_state(self, q0, v0, period):
        B, p, T = q0.shape[0], self.params, float(period)
        j = partial(joint_constant, B=B, n=self.n)
        return PrintedState(np.zeros((B, self.n)), j(p.k_hat0), j(p.d_hat0), T, j(p.L), j(p.P), j(p.rho1),
                            j(p.rho2), j(p.delta), j(T * np.asarray(p.gamma)), j(T * np.asarray(p.eta)),
                            bool(p.adapt))

    def step(self, state: PrintedState, t, q, v, ref):
        c = state
        _, vd, ad = ref
        u, k_hat, d_hat = state.u, state.k_hat, state.d_hat
        ed = v - vd
        s = c.L * ed + c.P * u                                        # eq. (4)
        acc_model = self.arm.aba_batch(q, v, k_hat * u + d_hat)       # f(x) + g(x)(K̂u + û_d)
        u_dot = (-c.rho1 * s - c.rho2 * sat(s, c.delta) - c.L * acc_model + c.L * ad) / c.P   # (8), (14)
        if c.adapt:
            g_ls = self.arm.minv_batch(q, c.L * s)                    # gᵀ Lᵀ s (g = M⁻¹ symmetric)
            k_hat = k_hat + c.T_gamma * u * g_ls                     # k̂̇ = Γ diag(u) gᵀLᵀs
            d_hat = d_hat + c.T_eta * g_ls                           # û̇_d = η gᵀLᵀs
        u_new = u + c.T * u_dot                                       # (15): u = ∫ u̇
        return StepOutput(u_new, state._replace(u=u_new, k_hat=k_hat, d_hat=d_hat),
                          {"s": s, "k_hat": k_hat, "d_hat": d_hat})
