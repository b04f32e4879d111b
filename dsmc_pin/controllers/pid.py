"""Computed-torque PID (``ctc-pid``): the corrected DSMC's closed loop without the estimator.

With e = q − q_d and ξ = ∫ e dt (rad·s), per joint,

    u = RNEA(q, q̇, q̈_d − K_d ė − K_p e − K_i ξ) = M(q)(q̈_d − K_d ė − K_p e − K_i ξ) + h(q, q̇) + F(q̇).

With an exact model the error obeys, per joint,

    e⃛ + K_d ë + K_p ė + K_i e = 0,    characteristic polynomial  s³ + K_d s² + K_p s + K_i,

and a model error or disturbance M⁻¹Δ enters as  (s³ + K_d s² + K_p s + K_i) E = s W,
W = M⁻¹Δ: constant torque offsets are rejected.  The default gains put the poles at
(−8, −8, −30) rad/s, those of the corrected DSMC inside its boundary layer with its
default gains Λ = λ = 8, ρ1 = 30 (there σ = ë + (Λ + λ)ė + λΛe and ż = −ρ1 σ make
u = RNEA(q, q̇, q̈_d − 46 ė − 544 e − 1920 ∫e) plus the estimator), hence K_d = 46 s⁻¹,
K_p = 544 s⁻², K_i = 1920 s⁻³:

    (s + 8)²(s + 30) = s³ + 46 s² + 544 s + 1920.

The gains may be given instead as ``poles = [p1, p2, p3]`` (real, < 0, rad/s; one triple
for all joints or one per joint): K_d = −Σp, K_p = p1p2 + p1p3 + p2p3, K_i = −p1p2p3.

Start and anti-windup.  Factor the polynomial as (s − p_f)(s² + b s + c), p_f its real
root of largest magnitude (the fast pole, −30 by default; b = 16, c = 64).  Write the
command as

    q̈_d − b ė − c e + z,      z = −(K_d − b) ė − (K_p − c) e − K_i ξ       (rad/s²),

z being the part the fast pole adds to the slow PD law.  ``bumpless`` (default) starts
the integral at ξ(0) = −((K_d − b) ė(0) + (K_p − c) e(0)) / K_i, so z(0) = 0: the fast
mode is not excited and, with an exact model, e(t) follows the slow PD solution
ë + b ė + c e = 0 from the first instant, exactly as the corrected DSMC does (its
integrator z starts at 0).  With ξ(0) = 0 instead (the textbook PID) the paper's start,
e(0) = (−0.5, 0) rad, ė(0) = (0, −π) rad/s, needs 3.1 kN·m at once.  The anti-windup
keeps |z| <= i_max (rad/s², by clamping ξ), the DSMC's |z| <= z_max: a joint that cannot
follow (a dead actuator) must not wind up an integral whose coupling torques reach the
other joints.  Discrete form, period T: ξ_{k+1} = ξ_k + T e_k (the clamped ξ_k is used at
step k).

The whole period (errors, bumpless start, anti-windup clamp, integral, the law's
combination and Pinocchio's RNEA turning its acceleration into torque) is one compiled
row kernel, :func:`pid_step`, run inside the compiled closed loop.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import numpy as np

from .. import bus as S
from ..dynamics import rnea
from ..errors import ParameterError
from ..jit import kernel
from .base import Bound, CompiledController, ControllerParams, gain, joint_constant
from .baselines import clip_scalar
from .registry import register_controller

__all__ = ["ComputedTorquePID", "PIDConstants", "PIDParams", "PIDState", "gains_from_poles", "pid_step",
           "slow_factor"]

#: The closed-loop poles of the defaults, rad/s.
DEFAULT_POLES = (-8.0, -8.0, -30.0)


def gains_from_poles(poles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K_p, K_d, K_i) for which s³ + K_d s² + K_p s + K_i = Π (s − p_i).

    ``poles``: three real poles < 0 (rad/s), shape (3,) or (n, 3) (one triple per joint).
    """
    try:
        if isinstance(poles, (str, bytes)):
            raise TypeError
        p = np.asarray(poles, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"PIDParams.poles must be three real numbers < 0 (rad/s), got {poles!r}") from None
    if p.ndim not in (1, 2) or p.shape[-1] != 3:
        raise ParameterError(f"PIDParams.poles must be three real numbers < 0 (rad/s), or one triple per joint; "
                             f"got shape {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(p >= 0):
        raise ParameterError(f"PIDParams.poles must be finite and < 0 (rad/s), got {np.asarray(poles).tolist()}")
    p1, p2, p3 = p[..., 0], p[..., 1], p[..., 2]
    return p1 * p2 + p1 * p3 + p2 * p3, -(p1 + p2 + p3), -(p1 * p2 * p3)


@dataclass(frozen=True)
class PIDParams(ControllerParams):
    """Gains of :class:`ComputedTorquePID` (per joint).

    kp : K_p, 1/s², > 0.   kd : K_d, 1/s, > 0.   ki : K_i, 1/s³, >= 0 (0: computed-torque PD).
    i_max : bound on |z|, the integral part beyond the slow PD law, rad/s², > 0 (inf: none).
    bumpless : start ξ so that z(0) = 0 (True), or at ξ(0) = 0 (False, textbook PID).
    poles : init-only alternative to kp, kd, ki: three real poles < 0, rad/s.

    Refused: K_d K_p <= K_i (Routh–Hurwitz: the loop would be unstable), and ``poles``
    together with gains that differ from the defaults.
    """

    kp: Any = gain(544.0, ">0", tune=(25.0, 1e4))
    kd: Any = gain(46.0, ">0", tune=(2.0, 400.0))
    ki: Any = gain(1920.0, ">=0", tune=(1.0, 1e5))
    i_max: Any = gain(200.0, ">0", finite=False, tune=False)
    bumpless: bool = True
    poles: dataclasses.InitVar[Any] = None

    def __post_init__(self, poles):
        if poles is not None:
            defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in ("kp", "kd", "ki")}
            changed = [k for k, d in defaults.items() if not _equal(getattr(self, k), d)]
            if changed:
                raise ParameterError(f"PIDParams: give either poles or {'/'.join(changed)}, not both "
                                     f"(poles={poles!r}, " + ", ".join(f"{k}={getattr(self, k)!r}" for k in changed)
                                     + ")")
            kp, kd, ki = gains_from_poles(poles)
            for k, val in (("kp", kp), ("kd", kd), ("ki", ki)):
                object.__setattr__(self, k, val if np.ndim(val) else float(val))
        super().__post_init__()
        kp, kd, ki = (np.asarray(getattr(self, k), dtype=float) for k in ("kp", "kd", "ki"))
        try:
            unstable = np.any(kd * kp <= ki)
        except ValueError:
            raise ParameterError(f"PIDParams: kp, kd, ki must have matching shapes, got {kp.shape}, {kd.shape}, "
                                 f"{ki.shape}") from None
        if unstable:
            raise ParameterError(f"PIDParams: kd·kp must be > ki for a stable loop (Routh–Hurwitz on "
                                 f"s³ + kd s² + kp s + ki); got kd={self.kd!r}, kp={self.kp!r}, ki={self.ki!r}")
        if not isinstance(self.bumpless, (bool, np.bool_)):
            raise ParameterError(f"PIDParams.bumpless must be true or false, got {self.bumpless!r}")


def slow_factor(kp, kd, ki) -> tuple[np.ndarray, np.ndarray]:
    """(b, c) with s³ + kd s² + kp s + ki = (s − p_f)(s² + b s + c), p_f the real root of
    largest magnitude; elementwise over arrays of gains.  ki = 0 gives (kd, kp)."""
    kp, kd, ki = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (kp, kd, ki)))
    b, c = kd.copy(), kp.copy()
    for i in np.ndindex(kp.shape):
        if ki[i] == 0:
            continue
        roots = np.roots([1.0, kd[i], kp[i], ki[i]])
        real = roots[np.abs(roots.imag) <= 1e-9 * np.abs(roots).max()].real
        pf = real[np.argmax(np.abs(real))]
        b[i], c[i] = kd[i] + pf, -ki[i] / pf
    return b, c


def _equal(a, b) -> bool:
    return bool(np.all(np.asarray(a, dtype=float) == np.asarray(b, dtype=float)))


class PIDConstants(NamedTuple):
    """Per-run constants of :class:`ComputedTorquePID`: ``K`` (7, B, n) stacks K_p, K_d,
    K_i, the slow factor's b and c (module doc), i_max (bound on |z|, rad/s²) and K_p/K_d
    (s = ė + (K_p/K_d) e is reported as the sliding variable), in that order."""

    K: np.ndarray
    T: float                 # control period, s
    bumpless: bool


class PIDState(NamedTuple):
    """Evolving state of :class:`ComputedTorquePID` (rows written in place by the kernel)."""

    started: np.ndarray      # (B,) bool: False before the first measurement
    xi: np.ndarray           # (B, n) ξ = ∫ e dt, rad·s
    acc: np.ndarray          # (B, n) scratch: the commanded acceleration, rad/s²


@kernel
def pid_step(b, c, t, P, St, D, bus, codes, dyn):
    """One period of the computed-torque PID for scenario b (module doc):

    the commanded acceleration  q̈_d − b ė − c e + z  (rad/s²) through RNEA into bus row
    TAU (N·m); ξ_{k+1} = ξ_k + T e_k (rad·s, from the clamped ξ_k); diagnostics
    D[0] = s = ė + (K_p/K_d) e (rad/s), D[1] = z = −(K_d − b) ė − (K_p − c) e − K_i ξ_k
    (rad/s², |z| <= i_max).

    The bumpless start (first period, ``bumpless``): ξ_k = −((K_d − b) ė + (K_p − c) e)/K_i
    (z = 0; ξ = 0 where K_i = 0).  The anti-windup clamps ξ_k to (−pd_extra ± i_max)/K_i
    where K_i > 0.
    """
    n = bus.shape[2]
    K = P.K
    init = P.bumpless and not St.started[b]
    for i in range(n):
        e = bus[S.QM, b, i] - bus[S.QD, b, i]
        ed = bus[S.VM, b, i] - bus[S.VD, b, i]
        kp, kd, ki, sb, sc, i_max = K[0, b, i], K[1, b, i], K[2, b, i], K[3, b, i], K[4, b, i], K[5, b, i]
        pd_extra = (kd - sb) * ed + (kp - sc) * e                   # z = −pd_extra − K_i ξ
        x = St.xi[b, i]
        if ki > 0.0:
            if init:                                                # bumpless start: z(0) = 0
                x = -pd_extra / ki
            # anti-windup: |z| <= i_max  <=>  ξ within (−pd_extra ± i_max) / K_i
            x = clip_scalar(x, (-pd_extra - i_max) / ki, (-pd_extra + i_max) / ki)
        elif init:
            x = 0.0
        z = -pd_extra - ki * x
        St.acc[b, i] = bus[S.AD, b, i] - sb * ed - sc * e + z
        St.xi[b, i] = x + P.T * e
        D[0, b, i] = ed + K[6, b, i] * e
        D[1, b, i] = z
    St.started[b] = True
    rnea(dyn, c, bus[S.QM, b], bus[S.VM, b], St.acc[b], bus[S.TAU, b])


@register_controller
class ComputedTorquePID(CompiledController):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e − K_i ∫e), poles (−8, −8, −30) by default (see module doc)."""

    name = "ctc-pid"
    Params = PIDParams
    params: PIDParams
    diagnostics = ("s", "z")
    kernel = pid_step

    def bind(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        b, c = slow_factor(p.kp, p.kd, p.ki)
        K = np.stack([j(p.kp), j(p.kd), j(p.ki), j(b), j(c), j(p.i_max), j(np.asarray(p.kp) / np.asarray(p.kd))])
        # with ``bumpless`` the first step sets ξ(0) from e(0), ė(0) (not known before it)
        return Bound(PIDConstants(K, float(period), bool(p.bumpless)),
                     PIDState(np.zeros(B, dtype=np.bool_), np.zeros((B, self.n)), np.zeros((B, self.n))),
                     np.zeros((2, B, self.n)))
