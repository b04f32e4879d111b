"""Baselines a control engineer compares against.

* :class:`ComputedTorquePD`: u = M(q)(q̈_d − K_d ė − K_p e) + h(q, q̇) + F(q̇).
* :class:`ClassicalSMC`: first-order sliding mode on s = ė + Λe,
  u = M(q)(q̈_d − Λ ė − k_lin s − k · sw(s)) + h + F with sw = sign (chattering)
  or sat(s/δ) (boundary layer).

Neither estimates faults: they show what the fault costs without fault tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError
from .base import Controller, ControllerParams, StepOutput, joint_constant, sat

__all__ = ["ComputedTorquePD", "CTCParams", "ClassicalSMC", "SaturatedSMC", "SMCParams"]


class _Stateless(NamedTuple):
    period: float


@dataclass(frozen=True)
class CTCParams(ControllerParams):
    """kp (1/s²) and kd (1/s), > 0: closed-loop poles of ë + kd ė + kp e = 0.

    The defaults (a double pole at −8 rad/s) match the corrected DSMC's Λ = λ = 8, so
    the comparison is between designs of the same bandwidth."""

    kp: float | np.ndarray = 64.0
    kd: float | np.ndarray = 16.0
    _positive = ("kp", "kd")


class ComputedTorquePD(Controller):
    name = "ctc-pd"
    Params = CTCParams

    def initial_state(self, q0, v0, period):
        return _Stateless(float(period))

    def step(self, state, t, q, v, ref):
        kp, kd, kp_kd = self._constants(state.period, q.shape[0], _ctc_constants)
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        tau = self.arm.rnea_batch(q, v, ad - kd * ed - kp * e)
        return StepOutput(tau, state, {"s": ed + kp_kd * e})


@dataclass(frozen=True)
class SMCParams(ControllerParams):
    """lam (Λ, 1/s) > 0, k (switching gain, rad/s²) > 0, k_lin (1/s) >= 0,
    switching ``"sign"`` or ``"sat"`` with boundary layer delta (rad/s) > 0."""

    lam: float | np.ndarray = 8.0
    k: float | np.ndarray = 20.0
    k_lin: float | np.ndarray = 8.0
    delta: float | np.ndarray = 0.05
    switching: str = "sign"
    _positive = ("lam", "k", "delta")
    _nonnegative = ("k_lin",)

    def __post_init__(self):
        super().__post_init__()
        if self.switching not in ("sign", "sat"):
            raise ParameterError(f"SMCParams.switching must be 'sign' or 'sat', got {self.switching!r}")


class ClassicalSMC(Controller):
    name = "smc-sign"
    Params = SMCParams

    def initial_state(self, q0, v0, period):
        return _Stateless(float(period))

    def step(self, state, t, q, v, ref):
        lam, k, k_lin, delta, sign = self._constants(state.period, q.shape[0], _smc_constants)
        qd, vd, ad = ref
        e, ed = q - qd, v - vd
        s = ed + lam * e
        sw = np.sign(s) if sign else sat(s, delta)
        tau = self.arm.rnea_batch(q, v, ad - lam * ed - k_lin * s - k * sw)
        return StepOutput(tau, state, {"s": s})

    def describe(self) -> dict:
        # the name follows the switching function actually used (sign or sat)
        return {"name": "smc-sat" if self.params.switching == "sat" else "smc-sign", "params": self.params.to_dict()}


class SaturatedSMC(ClassicalSMC):
    """:class:`ClassicalSMC` with the boundary layer sat(s/δ)."""

    name = "smc-sat"

    def __init__(self, arm, params=None, **overrides):
        overrides.setdefault("switching", "sat")
        super().__init__(arm, params, **overrides)


# Per-run constants (see ``Controller._constants``): the gains as (B, n) arrays.
def _ctc_constants(p: CTCParams, T, B, n):
    return joint_constant(p.kp, B, n), joint_constant(p.kd, B, n), joint_constant(p.kp / p.kd, B, n)


def _smc_constants(p: SMCParams, T, B, n):
    return (joint_constant(p.lam, B, n), joint_constant(p.k, B, n), joint_constant(p.k_lin, B, n),
            joint_constant(p.delta, B, n), p.switching == "sign")
