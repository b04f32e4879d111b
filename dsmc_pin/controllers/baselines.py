"""Model-based baselines without estimation: computed-torque PD and classical SMC.

* :class:`ComputedTorquePD` (``ctc-pd``): u = M(q)(q̈_d − K_d ė − K_p e) + h(q, q̇) + F(q̇).
* :class:`ClassicalSMC` (``smc-sign``): first-order sliding mode on s = ė + Λe,
  u = M(q)(q̈_d − Λ ė − k_lin s − k · sw(s)) + h + F with sw = sign (chattering) or
  sat(s/δ) (boundary layer); the preset ``smc-sat`` (:data:`SaturatedSMC`) is the same
  class with ``switching = "sat"``.

Neither estimates faults: they show what the fault costs without fault tolerance.  The
baselines with integral action or estimation (``ctc-pid``, ``tde``, ``eso``) live in
their own modules.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError
from .base import Controller, ControllerParams, StepOutput, gain, joint_constant, sat
from .registry import register_controller, register_preset

__all__ = ["CTCParams", "CTCState", "ClassicalSMC", "ComputedTorquePD", "SMCParams", "SMCState", "SaturatedSMC"]


@dataclass(frozen=True)
class CTCParams(ControllerParams):
    """kp (1/s²) and kd (1/s), > 0: closed-loop poles of ë + kd ė + kp e = 0.

    The defaults (a double pole at −8 rad/s) match the corrected DSMC's Λ = λ = 8; it
    has no integral pole (``ctc-pid`` adds the DSMC's third pole, −60 rad/s)."""

    kp: float | np.ndarray = gain(64.0, ">0")
    kd: float | np.ndarray = gain(16.0, ">0")


class CTCState(NamedTuple):
    """Per-run constants of :class:`ComputedTorquePD` (it has no evolving state)."""

    period: float
    kp: np.ndarray           # (B, n), 1/s²
    kd: np.ndarray           # (B, n), 1/s
    s_gain: np.ndarray       # kp / kd: s = ė + (kp/kd) e is reported as the sliding variable


@register_controller
class ComputedTorquePD(Controller):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e), e = q − q_d (N·m)."""

    name = "ctc-pd"
    Params = CTCParams
    params: CTCParams

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        return CTCState(float(period), j(p.kp), j(p.kd), j(np.asarray(p.kp) / np.asarray(p.kd)))

    def step(self, state: CTCState, t, q, v, ref):
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        tau = self.arm.rnea_batch(q, v, ad - state.kd * ed - state.kp * e)
        return StepOutput(tau, state, {"s": ed + state.s_gain * e})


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
    """Per-run constants of :class:`ClassicalSMC` (it has no evolving state)."""

    period: float
    lam: np.ndarray
    k: np.ndarray
    k_lin: np.ndarray
    delta: np.ndarray
    sign: bool               # sign switching (else the boundary layer sat(s/δ))


@register_controller
class ClassicalSMC(Controller):
    """u = RNEA(q, q̇, q̈_d − Λė − k_lin s − k sw(s)), s = ė + Λe (see the module doc)."""

    name = "smc-sign"
    Params = SMCParams
    params: SMCParams

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        return SMCState(float(period), j(p.lam), j(p.k), j(p.k_lin), j(p.delta), p.switching == "sign")

    def step(self, state: SMCState, t, q, v, ref):
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        s = ed + state.lam * e
        sw = np.sign(s) if state.sign else sat(s, state.delta)
        tau = self.arm.rnea_batch(q, v, ad - state.lam * ed - state.k_lin * s - state.k * sw)
        return StepOutput(tau, state, {"s": s})


#: :class:`ClassicalSMC` with the boundary layer sat(s/δ): a named parameter set, not a subclass.
SaturatedSMC = register_preset("smc-sat", ClassicalSMC, switching="sat",
                               doc="ClassicalSMC with the boundary layer sat(s/δ) instead of sign(s)")
