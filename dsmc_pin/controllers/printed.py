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

The whole period is one compiled row kernel, :func:`printed_step`, run inside the
compiled closed loop: s, K̂u + û_d and L s, then the Pinocchio calls (ABA for
f + g(K̂u + û_d), two ABAs for gᵀLᵀs), then u̇, the adaptive laws and the integral (15).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from .. import bus as S
from ..dynamics import aba, minv
from ..errors import ParameterError
from ..jit import kernel
from .base import Bound, CompiledController, ControllerParams, gain, joint_constant
from .baselines import sat_scalar
from .registry import register_controller

__all__ = ["PaperPrintedDSMC", "PrintedConstants", "PrintedParams", "PrintedState", "printed_step"]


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
    k_hat0: float | np.ndarray = gain(1.0, ">=0", tune=False)
    d_hat0: float | np.ndarray = gain(0.0, "finite", tune=False)
    adapt: bool = True

    def __post_init__(self):
        super().__post_init__()
        if not isinstance(self.adapt, (bool, np.bool_)):
            raise ParameterError(f"PrintedParams.adapt must be true or false, got {self.adapt!r}")


class PrintedConstants(NamedTuple):
    """Per-run constants of :class:`PaperPrintedDSMC`: ``K`` (7, B, n) stacks L, P, ρ1,
    ρ2, δ, T·Γ and T·η, in that order."""

    K: np.ndarray
    T: float                 # control period, s
    adapt: bool


class PrintedState(NamedTuple):
    """Evolving state of :class:`PaperPrintedDSMC` (rows written in place) and its scratch."""

    u: np.ndarray            # (B, n) integrated torque of (15), N·m
    k_hat: np.ndarray        # (B, n)
    d_hat: np.ndarray        # (B, n) N·m
    w: np.ndarray            # (4, B, n) scratch: K̂u + û_d, L s, f + g(K̂u + û_d), gᵀLᵀs


@kernel
def printed_step(b, c, t, P, St, D, bus, codes, dyn):
    """One period of the printed law for scenario b (module doc; eqs. 4, 8, 14, 15):

    s = L ė + P u (4);  acc = f(x) + g(x)(K̂u + û_d) = ABA(q, q̇, K̂u + û_d);
    g_ls = gᵀLᵀs = M⁻¹ (L s) (g = M⁻¹ symmetric, L diagonal);
    u̇ = (−ρ1 s − ρ2 sat(s/δ) − L acc + L q̈_d) / P  (8, 14),  u ← u + T u̇ (15) -> bus row TAU;
    k̂ ← k̂ + T Γ u g_ls,  û_d ← û_d + T η g_ls (the adaptive laws; kept if not ``adapt``).
    D[0] = s (rad/s), D[1] = k̂, D[2] = û_d (N·m).
    """
    n = bus.shape[2]
    K = P.K
    pre, ls, acc, g_ls = St.w[0, b], St.w[1, b], St.w[2, b], St.w[3, b]
    for i in range(n):
        L = K[0, b, i]
        s = L * (bus[S.VM, b, i] - bus[S.VD, b, i]) + K[1, b, i] * St.u[b, i]
        D[0, b, i] = s
        pre[i] = St.k_hat[b, i] * St.u[b, i] + St.d_hat[b, i]
        ls[i] = L * s
    aba(dyn, c, bus[S.QM, b], bus[S.VM, b], pre, acc)
    if P.adapt:
        minv(dyn, c, bus[S.QM, b], ls, g_ls)
    for i in range(n):
        L, sb, u = K[0, b, i], D[0, b, i], St.u[b, i]
        u_dot = (-K[2, b, i] * sb - K[3, b, i] * sat_scalar(sb, K[4, b, i]) - L * acc[i]
                 + L * bus[S.AD, b, i]) / K[1, b, i]                                  # (8), (14)
        St.u[b, i] = u + P.T * u_dot                                                  # (15): u = ∫ u̇
        if P.adapt:
            St.k_hat[b, i] = St.k_hat[b, i] + K[5, b, i] * u * g_ls[i]                # k̂̇ = Γ diag(u) gᵀLᵀs
            St.d_hat[b, i] = St.d_hat[b, i] + K[6, b, i] * g_ls[i]                    # û̇_d = η gᵀLᵀs
        bus[S.TAU, b, i] = St.u[b, i]
        D[1, b, i], D[2, b, i] = St.k_hat[b, i], St.d_hat[b, i]


@register_controller
class PaperPrintedDSMC(CompiledController):
    """The paper's adaptive dynamic sliding-mode law, as printed (it does not track)."""

    name = "paper-printed"
    Params = PrintedParams
    params: PrintedParams
    estimate_keys = ("k_hat", "d_hat")
    diagnostics = ("s", "k_hat", "d_hat")
    kernel = printed_step

    def bind(self, q0, v0, period):
        B, p, T = q0.shape[0], self.params, float(period)
        j = partial(joint_constant, B=B, n=self.n)
        K = np.stack([j(p.L), j(p.P), j(p.rho1), j(p.rho2), j(p.delta), j(T * np.asarray(p.gamma)),
                      j(T * np.asarray(p.eta))])
        return Bound(PrintedConstants(K, T, bool(p.adapt)),
                     PrintedState(np.zeros((B, self.n)), j(p.k_hat0), j(p.d_hat0), np.zeros((4, B, self.n))),
                     np.zeros((3, B, self.n)))
