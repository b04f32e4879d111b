"""Time-delay estimation control (``tde``), after Hsia and Youcef-Toumi (1990).

The plant M(q) q̈ + N(q, q̇, t) = u (N lumps C q̇, G, F, disturbances, faults) is
rewritten with a constant diagonal inertia estimate M̄:

    M̄ q̈ + H = u,        H = (M(q) − M̄) q̈ + N         (N·m)

and H, unknown, is estimated by its value one control period ago, from the torque that
was applied and the acceleration it produced:

    Ĥ_k = u_{k−1} − M̄ q̈̂_{k−1},      q̈̂_{k−1} = (q̇_k − q̇_{k−1}) / T,

q̈̂_{k−1} being the mean acceleration over the last period (during which u_{k−1} acted).
The control is then

    u_k = M̄ (q̈_d − K_d ė − K_p e) + Ĥ_k,

so that, while Ĥ ≈ H, the error obeys ë + K_d ė + K_p e = ε with ε = M̄⁻¹(H_k − Ĥ_k) the
time-delay estimation error.  Gains: K_d = 16 s⁻¹, K_p = 64 s⁻² (the double pole at
−8 rad/s of the corrected DSMC and of ``ctc-pd``).  TDE has no integral pole: its
estimation loop plays that role, much faster (one period).  An optional first-order
low-pass of bandwidth ω_f on Ĥ (``estimate_bandwidth``) trades speed for noise (the
velocity difference amplifies sensor noise by 1/T).  Only in the limit M̄ = M does it give
``ctc-pid``'s disturbance transfer, (s + 8)²(s + ω_f) E = s W (W = M⁻¹Δ); with a diagonal
M̄ on a coupled arm the filter sits in series with the slow estimation mode below: on the
paper arm ω_f = 60 rad/s leaves a mode of about 0.5 s, so the default is no filter
(``inf``).  The filter acts on Ĥ, not on q̈̂ alone: filtering only q̈̂ at 60 rad/s with
T = 1 ms leaves, even for M̄ = M, a lightly damped pair near −30 ± 243j rad/s.

Stability of the estimation loop (Hsia's condition): with M and N frozen over a few
periods, Ĥ_{k+1} − H = (I − M⁻¹M̄)(Ĥ_k − H), so the spectral radius of I − M(q)⁻¹M̄ must
stay below 1 along the motion (0 < eig(M⁻¹M̄) < 2).  The plain diagonal of M(q0) fails
it on strongly coupled arms: on the paper arm at q2 = 0, eig(M⁻¹ diag M) = (0.55, 5.12)
and the loop diverges.  The default M̄ is therefore the diagonal of the controller arm's
M(q0) scaled so that the largest eigenvalue of M(q0)⁻¹M̄ is 1:

    M̄ = α diag M(q0),   α = 1 / λ_max(M(q0)⁻¹ diag M(q0))   (per scenario of a batch),

which makes the fastest estimation mode dead-beat at q0 and leaves a factor-2 margin for
configurations of larger inertia ratio.  A user value (``m_bar``, kg·m²) overrides it.
Until the first velocity difference exists (the first period), Ĥ_0 = h(q0, q̇0) =
RNEA(q0, q̇0, 0) of the controller's model (a warm start: with Ĥ_0 = 0, UR5's shoulder
sags by 4 mrad while the slow estimation mode absorbs its 50 N·m of gravity); TDE uses
no model afterwards.

The whole period (errors, Ĥ and its low-pass, the law) is one compiled row kernel,
:func:`tde_step`, run inside the compiled closed loop; only the warm start calls
Pinocchio.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import numpy as np

from .. import bus as S
from ..dynamics import rnea
from ..jit import kernel
from .base import Bound, CompiledController, ControllerParams, gain, joint_constant
from .registry import register_controller

__all__ = ["TDEConstants", "TDEParams", "TDEState", "TimeDelayEstimation", "default_m_bar", "mass_matrix_batch",
           "tde_step"]


@dataclass(frozen=True)
class TDEParams(ControllerParams):
    """Gains of :class:`TimeDelayEstimation` (per joint).

    kp : K_p, 1/s², > 0.   kd : K_d, 1/s, > 0 (defaults: double pole at −8 rad/s).
    m_bar : M̄, the constant diagonal inertia, kg·m², > 0; None: α diag M(q0) (module doc).
    estimate_bandwidth : ω_f of the low-pass on Ĥ, rad/s, > 0 (inf: no filter, classic TDE).
    """

    kp: Any = gain(64.0, ">0", tune=(25.0, 1e4))
    kd: Any = gain(16.0, ">0", tune=(2.0, 400.0))
    m_bar: Any = gain(None, ">0", optional=True, tune=False)
    estimate_bandwidth: Any = gain(np.inf, ">0", finite=False, tune=False)


class TDEConstants(NamedTuple):
    """Per-run constants of :class:`TimeDelayEstimation`: ``K`` (5, B, n) stacks K_p, K_d,
    M̄ (kg·m²), α = 1 − exp(−ω_f T) (1 without the filter) and K_p/K_d, in that order."""

    K: np.ndarray
    T: float                 # control period, s


class TDEState(NamedTuple):
    """Evolving state of :class:`TimeDelayEstimation` (rows written in place)."""

    started: np.ndarray      # (B,) bool: False before the first period (warm start of Ĥ)
    v_prev: np.ndarray       # (B, n) q̇ measured one period ago, rad/s
    u_prev: np.ndarray       # (B, n) torque commanded over the last period, N·m
    h_hat: np.ndarray        # (B, n) Ĥ, N·m
    zero: np.ndarray         # (B, n) zeros (scratch of the warm start)


@kernel
def tde_step(b, c, t, P, St, D, bus, codes, dyn):
    """One period of TDE for scenario b (module doc):

    u_k = M̄ (q̈_d − K_d ė − K_p e) + Ĥ_k into bus row TAU (N·m), with
    Ĥ_k = Ĥ_{k−1} + α (u_{k−1} − M̄ (q̇_k − q̇_{k−1})/T − Ĥ_{k−1}) (N·m); D[0] = s =
    ė + (K_p/K_d) e (rad/s), D[1] = Ĥ_k.  The first period: Ĥ_k = h(q, q̇) of the
    controller's model (RNEA with zero acceleration), with no velocity difference.
    """
    n = bus.shape[2]
    K = P.K
    warm = not St.started[b]
    if warm:
        rnea(dyn, c, bus[S.QM, b], bus[S.VM, b], St.zero[b], St.h_hat[b])
    for i in range(n):
        e = bus[S.QM, b, i] - bus[S.QD, b, i]
        ed = bus[S.VM, b, i] - bus[S.VD, b, i]
        m_bar = K[2, b, i]
        hh = St.h_hat[b, i]
        if not warm:
            h_raw = St.u_prev[b, i] - m_bar * ((bus[S.VM, b, i] - St.v_prev[b, i]) / P.T)   # u_{k−1} − M̄ q̈̂_{k−1}
            hh = hh + K[3, b, i] * (h_raw - hh)        # low-pass from the warm start (α = 1: none)
        u = m_bar * (bus[S.AD, b, i] - K[1, b, i] * ed - K[0, b, i] * e) + hh
        bus[S.TAU, b, i] = u
        St.u_prev[b, i], St.h_hat[b, i], St.v_prev[b, i] = u, hh, bus[S.VM, b, i]
        D[0, b, i] = ed + K[4, b, i] * e
        D[1, b, i] = hh
    St.started[b] = True


def mass_matrix_batch(arm, q: np.ndarray) -> np.ndarray:
    """M(q) for q of shape (B, n): (B, n, n), kg·m², column j = RNEA(q, 0, e_j) − G(q)."""
    B, n = q.shape
    z = np.zeros((B, n))
    g = arm.rnea_batch(q, z, z)
    M = np.empty((B, n, n))
    for j in range(n):
        a = np.zeros((B, n))
        a[:, j] = 1.0
        M[:, :, j] = arm.rnea_batch(q, z, a) - g
    return 0.5 * (M + np.swapaxes(M, 1, 2))


def default_m_bar(arm, q0: np.ndarray) -> np.ndarray:
    """α diag M(q0), α = 1/λ_max(M(q0)⁻¹ diag M(q0)), per row of q0 (B, n) -> (B, n)."""
    M = mass_matrix_batch(arm, q0)
    d = np.diagonal(M, axis1=1, axis2=2)
    r = 1.0 / np.sqrt(d)
    # eig(M⁻¹D) = eig(D^½ M⁻¹ D^½) = 1 / eig(D^-½ M D^-½): symmetric, positive.
    lam_min = np.linalg.eigvalsh(r[:, :, None] * M * r[:, None, :])[:, 0]
    return lam_min[:, None] * d


@register_controller
class TimeDelayEstimation(CompiledController):
    """u_k = M̄(q̈_d − K_d ė − K_p e) + u_{k−1} − M̄ q̈̂_{k−1} (see the module doc)."""

    name = "tde"
    Params = TDEParams
    params: TDEParams
    estimate_keys = ("h_hat",)
    diagnostics = ("s", "h_hat")
    kernel = tde_step

    def bind(self, q0, v0, period):
        B, p, T = q0.shape[0], self.params, float(period)
        j = partial(joint_constant, B=B, n=self.n)
        m_bar = default_m_bar(self.arm, np.asarray(q0, dtype=float)) if p.m_bar is None else j(p.m_bar)
        w = np.asarray(p.estimate_bandwidth, dtype=float)
        alpha = j(np.where(np.isfinite(w), -np.expm1(-np.where(np.isfinite(w), w, 0.0) * T), 1.0))
        K = np.ascontiguousarray(np.stack([j(p.kp), j(p.kd), m_bar, alpha, j(np.asarray(p.kp) / np.asarray(p.kd))]))
        z = np.zeros((B, self.n))
        return Bound(TDEConstants(K, T),
                     TDEState(np.zeros(B, dtype=np.bool_), np.array(v0, dtype=float), z.copy(), z.copy(), z.copy()),
                     np.zeros((2, B, self.n)))
