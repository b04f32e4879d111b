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

The per-period arithmetic is two compiled kernels on (B, n) arrays around the Pinocchio
calls (ABA for f + g(K̂u + û_d), two ABAs for gᵀLᵀs): :func:`printed_surface_kernel`
(s, K̂u + û_d, L s) before them and :func:`printed_update_kernel` (u̇, the adaptive laws,
the integral (15)) after.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError
from ..jit import kernel
from .base import Controller, ControllerParams, StepOutput, gain, joint_constant
from .baselines import sat_scalar
from .registry import register_controller

__all__ = ["PaperPrintedDSMC", "PrintedParams", "PrintedState", "printed_surface_kernel", "printed_update_kernel"]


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
    """Evolving state of :class:`PaperPrintedDSMC` and its per-run constants; arrays (B, n).

    ``K`` (7, B, n) stacks L, P, ρ1, ρ2, δ, T·Γ and T·η, in that order; the properties
    name its rows.
    """

    u: np.ndarray        # integrated torque of (15), N·m
    k_hat: np.ndarray
    d_hat: np.ndarray    # N·m
    # constants
    T: float             # control period, s
    K: np.ndarray
    adapt: bool

    @property
    def L(self) -> np.ndarray:
        return self.K[0]

    @property
    def P(self) -> np.ndarray:
        return self.K[1]

    @property
    def rho1(self) -> np.ndarray:
        return self.K[2]

    @property
    def rho2(self) -> np.ndarray:
        return self.K[3]

    @property
    def delta(self) -> np.ndarray:
        return self.K[4]

    @property
    def T_gamma(self) -> np.ndarray:
        return self.K[5]

    @property
    def T_eta(self) -> np.ndarray:
        return self.K[6]


@kernel
def printed_surface_kernel(v, vd, u, k_hat, d_hat, K):
    """Before the dynamics, for (B, n) arrays: returns (3, B, n),

    [0] s = L ė + P u  (eq. 4),   [1] K̂ u + û_d  (N·m, the torque ABA is asked about),
    [2] L s  (what gᵀ Lᵀ s multiplies: g = M⁻¹ is symmetric and L diagonal).

    ``K``: the rows of :class:`PrintedState`; q̇_d may be (n,) or (B, n).
    """
    B, n = v.shape
    vd = np.broadcast_to(vd, (B, n))
    out = np.empty((3, B, n))
    for b in range(B):
        for i in range(n):
            L = K[0, b, i]
            s = L * (v[b, i] - vd[b, i]) + K[1, b, i] * u[b, i]
            out[0, b, i] = s
            out[1, b, i] = k_hat[b, i] * u[b, i] + d_hat[b, i]
            out[2, b, i] = L * s
    return out


@kernel
def printed_update_kernel(s, u, k_hat, d_hat, acc_model, g_ls, ad, K, T, adapt):
    """After the dynamics, for (B, n) arrays: returns (3, B, n),

    [0] u + T u̇,  u̇ = (−ρ1 s − ρ2 sat(s/δ) − L acc_model + L q̈_d) / P   (eqs. 8, 14, 15),
    [1] k̂ + T Γ u g_ls,   [2] û_d + T η g_ls   (the adaptive laws; kept if not ``adapt``),

    acc_model = f(x) + g(x)(K̂u + û_d) (rad/s²) and g_ls = gᵀ Lᵀ s from Pinocchio
    (g_ls is not read when ``adapt`` is false).  ``K``: the rows of :class:`PrintedState`.
    """
    B, n = s.shape
    ad = np.broadcast_to(ad, (B, n))
    out = np.empty((3, B, n))
    for b in range(B):
        for i in range(n):
            L, sb = K[0, b, i], s[b, i]
            u_dot = (-K[2, b, i] * sb - K[3, b, i] * sat_scalar(sb, K[4, b, i]) - L * acc_model[b, i]
                     + L * ad[b, i]) / K[1, b, i]                                   # (8), (14)
            out[0, b, i] = u[b, i] + T * u_dot                                      # (15): u = ∫ u̇
            if adapt:
                out[1, b, i] = k_hat[b, i] + K[5, b, i] * u[b, i] * g_ls[b, i]      # k̂̇ = Γ diag(u) gᵀLᵀs
                out[2, b, i] = d_hat[b, i] + K[6, b, i] * g_ls[b, i]                # û̇_d = η gᵀLᵀs
            else:
                out[1, b, i] = k_hat[b, i]
                out[2, b, i] = d_hat[b, i]
    return out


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
        K = np.stack([j(p.L), j(p.P), j(p.rho1), j(p.rho2), j(p.delta), j(T * np.asarray(p.gamma)),
                      j(T * np.asarray(p.eta))])
        return PrintedState(np.zeros((B, self.n)), j(p.k_hat0), j(p.d_hat0), T, K, bool(p.adapt))

    def step(self, state: PrintedState, t, q, v, ref):
        c = state
        pre = printed_surface_kernel(v, ref[1], c.u, c.k_hat, c.d_hat, c.K)
        acc_model = self.arm.aba_batch(q, v, pre[1])                  # f(x) + g(x)(K̂u + û_d)
        g_ls = self.arm.minv_batch(q, pre[2]) if c.adapt else acc_model   # gᵀ Lᵀ s (g = M⁻¹ symmetric)
        post = printed_update_kernel(pre[0], c.u, c.k_hat, c.d_hat, acc_model, g_ls, ref[2], c.K, c.T, c.adapt)
        return StepOutput(post[0], PrintedState(post[0], post[1], post[2], c.T, c.K, c.adapt),
                          {"s": pre[0], "k_hat": post[1], "d_hat": post[2]})
