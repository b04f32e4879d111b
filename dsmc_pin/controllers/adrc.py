"""Model-based active disturbance rejection (``adrc``): computed torque plus an
extended-state observer of the lumped disturbance.

The plant with every unknown lumped into f (N·m: disturbance, fault, model error),

    M(q) q̈ + h(q, q̇) = u + f,

is, in the controller model's acceleration coordinates,

    q̈ = ABA(q, q̇, u) + d,        d = M(q)⁻¹ f      (rad/s²),

one double integrator per joint with a known input ABA(q, q̇, u) (the model's coupled
dynamics) and an unknown extended state d.  Per joint, an extended-state observer on the
measured velocity y = q̇ estimates (q̇, d) as (z1, z2), with d modelled as constant
(ḋ = 0 between updates):

    ż1 = ABA(q, q̇, u) + z2 + l1 (y − z1),     ż2 = l2 (y − z1),
    l1 = 2 ω_o,  l2 = ω_o²          (observer poles at −ω_o, −ω_o),

so that d̂ = z2 = ω_o² / (s + ω_o)² · d.  Like the generalized-momentum observer of
De Luca, it never differentiates a measurement: d enters through the integrated
velocity residual.  The control cancels the estimate and imposes the tracking poles:

    u = RNEA(q, q̇, q̈_d − K_d ė − K_p e − d̂),

giving, with an exact estimate, ë + K_d ė + K_p e = 0 and, in general,

    (s² + K_d s + K_p) E = (1 − d̂/d) D = s (s + 2 ω_o) / (s + ω_o)² · D.

Defaults: K_d = 16 s⁻¹, K_p = 64 s⁻² (the double pole at −8 rad/s shared with the
corrected DSMC and ``ctc-pd``) and ω_o = 60 rad/s (the DSMC's third pole): closed-loop
poles (−8, −8, −60, −60).  At low frequency E/D ≈ 2s/(K_p ω_o), twice ``ctc-pid``'s
s/(64·60); ω_o = 120 rad/s matches it.

Discrete form (period T, measurements at t_k): predict with the acceleration the model
expected over the last period, a_{k−1} + z2 (a_{k−1} = q̈_d − K_d ė − K_p e − d̂ at k−1,
which is ABA(q, q̇, u_{k−1}) exactly), then correct with the velocity innovation:

    z1⁻ = z1 + T (a_{k−1} + z2),   ν = q̇_k − z1⁻,   z1 ← z1⁻ + L1 ν,   z2 ← z2 + L2 ν,
    L1 = 1 − β²,  L2 = (1 − β)² / T,  β = exp(−ω_o T)

(the error (q̇ − z1, d − z2) then has the double discrete pole β, the image of −ω_o).
|d̂| is clamped to d_max (anti-windup: on a dead actuator d̂ would otherwise grow
without bound, and with it the coupling torques reaching the healthy joints).

The whole period (errors, the observer's prediction and correction, the clamp, the
commanded acceleration and Pinocchio's RNEA turning it into torque) is one compiled row
kernel, :func:`adrc_step`, run inside the compiled closed loop.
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
from .baselines import clip_scalar
from .registry import register_controller

__all__ = ["ADRCConstants", "ADRCParams", "ADRCState", "ModelADRC", "adrc_step", "observer_gains"]


def observer_gains(omega_o, T: float) -> tuple[np.ndarray, np.ndarray]:
    """(L1, L2) placing the discrete observer's double pole at exp(−ω_o T)."""
    beta = np.exp(-np.asarray(omega_o, dtype=float) * T)
    return 1.0 - beta ** 2, (1.0 - beta) ** 2 / T


@dataclass(frozen=True)
class ADRCParams(ControllerParams):
    """Gains of :class:`ModelADRC` (per joint).

    kp : K_p, 1/s², > 0.   kd : K_d, 1/s, > 0 (defaults: double pole at −8 rad/s).
    omega_o : observer bandwidth ω_o, rad/s, > 0 (double pole at −ω_o).
    d_max : bound on |d̂|, rad/s², > 0 (inf: none).
    """

    kp: Any = gain(64.0, ">0", tune=(25.0, 1e4))
    kd: Any = gain(16.0, ">0", tune=(2.0, 400.0))
    omega_o: Any = gain(60.0, ">0", tune=(10.0, 500.0))
    d_max: Any = gain(200.0, ">0", finite=False, tune=False)


class ADRCConstants(NamedTuple):
    """Per-run constants of :class:`ModelADRC`: ``K`` (6, B, n) stacks K_p, K_d, L1, L2
    (1/s), d_max (rad/s²) and K_p/K_d, in that order."""

    K: np.ndarray
    T: float                 # control period, s


class ADRCState(NamedTuple):
    """Evolving state of :class:`ModelADRC` (rows written in place)."""

    started: np.ndarray      # (B,) bool: False before the first measurement
    z1: np.ndarray           # (B, n) velocity estimate, rad/s
    z2: np.ndarray           # (B, n) d̂, rad/s²
    a_prev: np.ndarray       # (B, n) model acceleration commanded over the last period, rad/s²


@kernel
def adrc_step(b, c, t, P, St, D, bus, codes, dyn):
    """One period of the model-based ADRC for scenario b (module doc): the observer
    z1 (rad/s), d̂ = z2 (rad/s², |d̂| <= d_max) predicted and corrected, then
    τ = RNEA(q, q̇, q̈_d − K_d ė − K_p e − d̂) into bus row TAU; D[0] = s = ė + (K_p/K_d) e
    (rad/s), D[1] = d̂.  Before the first measurement z1 = q̇ and z2 is kept."""
    n = bus.shape[2]
    K = P.K
    T = P.T
    for i in range(n):
        v = bus[S.VM, b, i]
        e = bus[S.QM, b, i] - bus[S.QD, b, i]
        ed = v - bus[S.VD, b, i]
        if St.started[b]:
            y1 = St.z1[b, i] + T * (St.a_prev[b, i] + St.z2[b, i])      # predict
            nu = v - y1                                                 # velocity innovation
            y1 = y1 + K[2, b, i] * nu
            d_max = K[4, b, i]
            y2 = clip_scalar(St.z2[b, i] + K[3, b, i] * nu, -d_max, d_max)
        else:
            y1, y2 = v, St.z2[b, i]
        St.z1[b, i], St.z2[b, i] = y1, y2
        St.a_prev[b, i] = bus[S.AD, b, i] - K[1, b, i] * ed - K[0, b, i] * e - y2
        D[0, b, i] = ed + K[5, b, i] * e
        D[1, b, i] = y2
    St.started[b] = True
    rnea(dyn, c, bus[S.QM, b], bus[S.VM, b], St.a_prev[b], bus[S.TAU, b])


@register_controller
class ModelADRC(CompiledController):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e − d̂), d̂ from an extended-state observer (module doc)."""

    name = "adrc"
    Params = ADRCParams
    params: ADRCParams
    estimate_keys = ("d_hat",)
    diagnostics = ("s", "d_hat")
    kernel = adrc_step

    def bind(self, q0, v0, period):
        B, p, T = q0.shape[0], self.params, float(period)
        j = partial(joint_constant, B=B, n=self.n)
        L1, L2 = observer_gains(p.omega_o, T)
        K = np.stack([j(p.kp), j(p.kd), j(L1), j(L2), j(p.d_max), j(np.asarray(p.kp) / np.asarray(p.kd))])
        z = np.zeros((B, self.n))
        return Bound(ADRCConstants(K, T), ADRCState(np.zeros(B, dtype=np.bool_), z.copy(), z.copy(), z.copy()),
                     np.zeros((2, B, self.n)))
