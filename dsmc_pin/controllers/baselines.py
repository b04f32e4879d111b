"""Model-based baselines without estimation: computed-torque PD and classical SMC.

* :class:`ComputedTorquePD` (``ctc-pd``): u = M(q)(q̈_d − K_d ė − K_p e) + h(q, q̇) + F(q̇).
* :class:`ClassicalSMC` (``smc-sign``): first-order sliding mode on s = ė + Λe,
  u = M(q)(q̈_d − Λ ė − k_lin s − k · sw(s)) + h + F with sw = sign (chattering) or
  sat(s/δ) (boundary layer); the preset ``smc-sat`` (:data:`SaturatedSMC`) is the same
  class with ``switching = "sat"``.

Neither estimates faults: they show what the fault costs without fault tolerance.  The
baselines with integral action or estimation (``ctc-pid``, ``tde``, ``eso``) live in
their own modules.

Each law's whole period (errors, the sliding variable, the switching term, the
commanded acceleration and Pinocchio's RNEA turning it into torque) is one compiled row
kernel (:func:`ctc_pd_step`, :func:`smc_step`), run inside the compiled closed loop.  The
scalar functions :func:`clip_scalar`, :func:`sat_scalar` and :func:`sign_scalar` are the
ones every baseline kernel calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from .. import bus as S
from ..dynamics import rnea
from ..errors import ParameterError
from ..jit import kernel
from .base import Bound, CompiledController, ControllerParams, gain, joint_constant
from .registry import register_controller, register_preset

__all__ = ["CTCParams", "CTCState", "ClassicalSMC", "ComputedTorquePD", "SMCParams", "SMCState", "SaturatedSMC",
           "clip_scalar", "ctc_pd_step", "sat_scalar", "sign_scalar", "smc_step"]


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

    kp: float | np.ndarray = gain(64.0, ">0", tune=(25.0, 1e4))
    kd: float | np.ndarray = gain(16.0, ">0", tune=(2.0, 400.0))


class CTCState(NamedTuple):
    """Per-run constants of :class:`ComputedTorquePD` (it has no evolving state): ``K``
    (3, B, n) stacks K_p (1/s²), K_d (1/s) and K_p/K_d (s = ė + (K_p/K_d) e is reported
    as the sliding variable), in that order; ``acc`` (B, n) is the kernel's scratch."""

    K: np.ndarray
    acc: np.ndarray


@kernel
def ctc_pd_step(b, c, t, P, St, D, bus, codes, dyn):
    """Computed-torque PD for scenario b: τ = RNEA(q, q̇, q̈_d − K_d ė − K_p e) into bus row
    TAU (N·m), e = q − q_d; D[0] = s = ė + (K_p/K_d) e (rad/s)."""
    n = bus.shape[2]
    K = P.K
    for i in range(n):
        e = bus[S.QM, b, i] - bus[S.QD, b, i]
        ed = bus[S.VM, b, i] - bus[S.VD, b, i]
        P.acc[b, i] = bus[S.AD, b, i] - K[1, b, i] * ed - K[0, b, i] * e
        D[0, b, i] = ed + K[2, b, i] * e
    rnea(dyn, c, bus[S.QM, b], bus[S.VM, b], P.acc[b], bus[S.TAU, b])


@register_controller
class ComputedTorquePD(CompiledController):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e), e = q − q_d (N·m)."""

    name = "ctc-pd"
    Params = CTCParams
    params: CTCParams
    diagnostics = ("s",)
    kernel = ctc_pd_step

    def bind(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        K = np.stack([j(p.kp), j(p.kd), j(np.asarray(p.kp) / np.asarray(p.kd))])
        return Bound(CTCState(K, np.zeros((B, self.n))), (), np.zeros((1, B, self.n)))


# ----------------------------------------------------------------------------- smc
@dataclass(frozen=True)
class SMCParams(ControllerParams):
    """lam (Λ, 1/s) > 0, k (switching gain, rad/s²) > 0, k_lin (1/s) >= 0,
    switching ``"sign"`` or ``"sat"`` with boundary layer delta (rad/s) > 0."""

    lam: float | np.ndarray = gain(8.0, ">0", tune=(1.0, 50.0))
    k: float | np.ndarray = gain(20.0, ">0", tune=(1.0, 500.0))
    k_lin: float | np.ndarray = gain(8.0, ">=0", tune=(0.0, 100.0))
    delta: float | np.ndarray = gain(0.05, ">0", tune=(0.005, 1.0))
    switching: str = "sign"

    def __post_init__(self):
        super().__post_init__()
        if self.switching not in ("sign", "sat"):
            raise ParameterError(f"SMCParams.switching must be 'sign' or 'sat', got {self.switching!r}")


class SMCState(NamedTuple):
    """Per-run constants of :class:`ClassicalSMC` (it has no evolving state): ``K``
    (4, B, n) stacks Λ (1/s), k (rad/s²), k_lin (1/s) and δ (rad/s), in that order;
    ``sign``: sign switching (else the boundary layer sat(s/δ)); ``acc``: scratch."""

    K: np.ndarray
    sign: bool
    acc: np.ndarray


@kernel
def smc_step(b, c, t, P, St, D, bus, codes, dyn):
    """Classical SMC for scenario b: τ = RNEA(q, q̇, q̈_d − Λ ė − k_lin s − k sw(s)) into
    bus row TAU (N·m), s = ė + Λ e, sw = sign (``sign``) or sat(s/δ); D[0] = s (rad/s)."""
    n = bus.shape[2]
    K = P.K
    for i in range(n):
        e = bus[S.QM, b, i] - bus[S.QD, b, i]
        ed = bus[S.VM, b, i] - bus[S.VD, b, i]
        lam = K[0, b, i]
        s = ed + lam * e
        sw = sign_scalar(s) if P.sign else sat_scalar(s, K[3, b, i])
        P.acc[b, i] = bus[S.AD, b, i] - lam * ed - K[2, b, i] * s - K[1, b, i] * sw
        D[0, b, i] = s
    rnea(dyn, c, bus[S.QM, b], bus[S.VM, b], P.acc[b], bus[S.TAU, b])


@register_controller
class ClassicalSMC(CompiledController):
    """u = RNEA(q, q̇, q̈_d − Λė − k_lin s − k sw(s)), s = ė + Λe (see the module doc)."""

    name = "smc-sign"
    Params = SMCParams
    params: SMCParams
    diagnostics = ("s",)
    kernel = smc_step

    def bind(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        K = np.stack([j(p.lam), j(p.k), j(p.k_lin), j(p.delta)])
        return Bound(SMCState(K, p.switching == "sign", np.zeros((B, self.n))), (), np.zeros((1, B, self.n)))


#: :class:`ClassicalSMC` with the boundary layer sat(s/δ): a named parameter set, not a subclass.
SaturatedSMC = register_preset("smc-sat", ClassicalSMC, switching="sat",
                               doc="ClassicalSMC with the boundary layer sat(s/δ) instead of sign(s)")
