"""Model-based baselines without estimation: computed-torque PD and classical SMC.

* :class:`ComputedTorquePD` (``ctc-pd``): u = M(q)(q̈_d − K_d ė − K_p e) + h(q, q̇) + F(q̇).
* :class:`ClassicalSMC` (``smc-sign``): first-order sliding mode on s = ė + Λe,
  u = M(q)(q̈_d − Λ ė − k_lin s − k · sw(s)) + h + F with sw = sign (chattering) or
  sat(s/δ) (boundary layer); the preset ``smc-sat`` (:data:`SaturatedSMC`) is the same
  class with ``switching = "sat"``.

Neither estimates faults: they show what the fault costs without fault tolerance.  The
baselines with integral action or estimation (``ctc-pid``, ``tde``, ``eso``) live in
their own modules.

Each law's per-period arithmetic (errors, the sliding variable, the switching term and
the commanded acceleration) is one compiled kernel (:func:`~dsmc_pin.jit.kernel`) on
(B, n) arrays; Pinocchio's RNEA then turns the acceleration into torque.  The scalar
functions :func:`clip_scalar`, :func:`sat_scalar` and :func:`sign_scalar` are the ones
every baseline kernel calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError
from ..jit import kernel
from .base import Controller, ControllerParams, StepOutput, gain, joint_constant
from .registry import register_controller, register_preset

__all__ = ["CTCParams", "CTCState", "ClassicalSMC", "ComputedTorquePD", "SMCParams", "SMCState", "SaturatedSMC",
           "clip_scalar", "ctc_pd_kernel", "sat_scalar", "sign_scalar", "smc_kernel"]


# ----------------------------------------------------------------------------- switching functions
@kernel
def clip_scalar(x: float, lo: float, hi: float) -> float:
    """min(max(x, lo), hi) for one value, as ``np.minimum(np.maximum(x, lo), hi)``: NaN
    in any argument gives NaN (a diverging scenario stays visible, never clamped finite)."""
    if x != x or lo != lo or hi != hi:
        return np.nan
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@kernel
def sat_scalar(x: float, width: float) -> float:
    """The saturation function of eq. (14) for one value: x/δ inside |x| <= δ, sign(x)
    outside; NaN stays NaN."""
    return clip_scalar(x / width, -1.0, 1.0)


@kernel
def sign_scalar(x: float) -> float:
    """sign(x) as ``np.sign``: ±1, 0 at 0, NaN at NaN."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x * 0.0          # 0 (of x's sign) at ±0, NaN at NaN


# ----------------------------------------------------------------------------- ctc-pd
@dataclass(frozen=True)
class CTCParams(ControllerParams):
    """kp (1/s²) and kd (1/s), > 0: closed-loop poles of ë + kd ė + kp e = 0.

    The defaults (a double pole at −8 rad/s) match the corrected DSMC's Λ = λ = 8; it
    has no integral pole (``ctc-pid`` adds the DSMC's third pole, −60 rad/s)."""

    kp: float | np.ndarray = gain(64.0, ">0")
    kd: float | np.ndarray = gain(16.0, ">0")


class CTCState(NamedTuple):
    """Per-run constants of :class:`ComputedTorquePD` (it has no evolving state).

    ``K`` (3, B, n) stacks K_p (1/s²), K_d (1/s) and K_p/K_d (s = ė + (K_p/K_d) e is
    reported as the sliding variable), in that order; the properties name its rows.
    """

    period: float
    K: np.ndarray

    @property
    def kp(self) -> np.ndarray:
        return self.K[0]

    @property
    def kd(self) -> np.ndarray:
        return self.K[1]

    @property
    def s_gain(self) -> np.ndarray:
        return self.K[2]


@kernel
def ctc_pd_kernel(q, v, qd, vd, ad, K):
    """Computed-torque PD for (B, n) arrays: returns (2, B, n),

    [0] the commanded acceleration  q̈_d − K_d ė − K_p e  (rad/s²),  e = q − q_d,
    [1] s = ė + (K_p/K_d) e  (rad/s).

    ``K``: the rows of :class:`CTCState`.  The reference (q_d, q̇_d, q̈_d) may be (n,) or (B, n).
    """
    B, n = q.shape
    qd, vd, ad = np.broadcast_to(qd, (B, n)), np.broadcast_to(vd, (B, n)), np.broadcast_to(ad, (B, n))
    out = np.empty((2, B, n))
    for b in range(B):
        for i in range(n):
            e = q[b, i] - qd[b, i]
            ed = v[b, i] - vd[b, i]
            out[0, b, i] = ad[b, i] - K[1, b, i] * ed - K[0, b, i] * e
            out[1, b, i] = ed + K[2, b, i] * e
    return out


@register_controller
class ComputedTorquePD(Controller):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e), e = q − q_d (N·m)."""

    name = "ctc-pd"
    Params = CTCParams
    params: CTCParams

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        return CTCState(float(period), np.stack([j(p.kp), j(p.kd), j(np.asarray(p.kp) / np.asarray(p.kd))]))

    def step(self, state: CTCState, t, q, v, ref):
        out = ctc_pd_kernel(q, v, ref[0], ref[1], ref[2], state.K)
        return StepOutput(self.arm.rnea_batch(q, v, out[0]), state, {"s": out[1]})


# ----------------------------------------------------------------------------- smc
@dataclass(frozen=True)
class SMCParams(ControllerParams):
    """lam (Λ, 1/s) > 0, k (switching gain, rad/s²) > 0, k_lin (1/s) >= 0,
    switching ``"sign"`` or ``"sat"`` with boundary layer delta (rad/s) > 0."""

    lam: float | np.ndarray = gain(8.0, ">0")
    k: float | np.ndarray = gain(20.0, ">0")
    k_lin: float | np.ndarray = gain(8.0, ">=0")
    delta: float | np.ndarray = gain(0.05, ">0")
    switching: str = "sign"

    def __post_init__(self):
        super().__post_init__()
        if self.switching not in ("sign", "sat"):
            raise ParameterError(f"SMCParams.switching must be 'sign' or 'sat', got {self.switching!r}")


class SMCState(NamedTuple):
    """Per-run constants of :class:`ClassicalSMC` (it has no evolving state).

    ``K`` (4, B, n) stacks Λ (1/s), k (rad/s²), k_lin (1/s) and δ (rad/s), in that order.
    """

    period: float
    K: np.ndarray
    sign: bool               # sign switching (else the boundary layer sat(s/δ))

    @property
    def lam(self) -> np.ndarray:
        return self.K[0]

    @property
    def k(self) -> np.ndarray:
        return self.K[1]

    @property
    def k_lin(self) -> np.ndarray:
        return self.K[2]

    @property
    def delta(self) -> np.ndarray:
        return self.K[3]


@kernel
def smc_kernel(q, v, qd, vd, ad, K, sign):
    """Classical SMC for (B, n) arrays: returns (2, B, n),

    [0] the commanded acceleration  q̈_d − Λ ė − k_lin s − k sw(s)  (rad/s²),
    [1] s = ė + Λ e  (rad/s),

    sw = sign (``sign`` true) or sat(s/δ).  ``K``: the rows of :class:`SMCState`.
    """
    B, n = q.shape
    qd, vd, ad = np.broadcast_to(qd, (B, n)), np.broadcast_to(vd, (B, n)), np.broadcast_to(ad, (B, n))
    out = np.empty((2, B, n))
    for b in range(B):
        for i in range(n):
            e = q[b, i] - qd[b, i]
            ed = v[b, i] - vd[b, i]
            lam = K[0, b, i]
            s = ed + lam * e
            sw = sign_scalar(s) if sign else sat_scalar(s, K[3, b, i])
            out[0, b, i] = ad[b, i] - lam * ed - K[2, b, i] * s - K[1, b, i] * sw
            out[1, b, i] = s
    return out


@register_controller
class ClassicalSMC(Controller):
    """u = RNEA(q, q̇, q̈_d − Λė − k_lin s − k sw(s)), s = ė + Λe (see the module doc)."""

    name = "smc-sign"
    Params = SMCParams
    params: SMCParams

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        return SMCState(float(period), np.stack([j(p.lam), j(p.k), j(p.k_lin), j(p.delta)]),
                        p.switching == "sign")

    def step(self, state: SMCState, t, q, v, ref):
        out = smc_kernel(q, v, ref[0], ref[1], ref[2], state.K, state.sign)
        return StepOutput(self.arm.rnea_batch(q, v, out[0]), state, {"s": out[1]})


#: :class:`ClassicalSMC` with the boundary layer sat(s/δ): a named parameter set, not a subclass.
SaturatedSMC = register_preset("smc-sat", ClassicalSMC, switching="sat",
                               doc="ClassicalSMC with the boundary layer sat(s/δ) instead of sign(s)")
