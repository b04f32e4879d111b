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

The per-period arithmetic (errors, bumpless start, anti-windup clamp, integral and the
law's combination) is one compiled kernel, :func:`pid_kernel`, on (B, n) arrays;
Pinocchio's RNEA then turns its acceleration into torque.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import numpy as np

from ..errors import ParameterError
from ..jit import kernel
from .base import Controller, ControllerParams, StepOutput, gain, joint_constant
from .baselines import clip_scalar
from .registry import register_controller

__all__ = ["ComputedTorquePID", "PIDParams", "PIDState", "gains_from_poles", "pid_kernel", "slow_factor"]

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

    kp: Any = gain(544.0, ">0")
    kd: Any = gain(46.0, ">0")
    ki: Any = gain(1920.0, ">=0")
    i_max: Any = gain(200.0, ">0", finite=False)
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


class PIDState(NamedTuple):
    """State of :class:`ComputedTorquePID` (arrays (B, n)) and its per-run constants.

    ``K`` (7, B, n) stacks K_p, K_d, K_i, the slow factor's b and c (module doc), i_max
    (bound on |z|, rad/s²) and K_p/K_d (s = ė + (K_p/K_d) e is reported as the sliding
    variable), in that order; the properties name its rows.
    """

    started: bool            # False before the first measurement
    xi: np.ndarray           # ξ = ∫ e dt, rad·s
    T: float                 # control period, s
    K: np.ndarray

    @property
    def kp(self) -> np.ndarray:
        return self.K[0]

    @property
    def kd(self) -> np.ndarray:
        return self.K[1]

    @property
    def ki(self) -> np.ndarray:
        return self.K[2]

    @property
    def b(self) -> np.ndarray:
        return self.K[3]

    @property
    def c(self) -> np.ndarray:
        return self.K[4]

    @property
    def i_max(self) -> np.ndarray:
        return self.K[5]

    @property
    def s_gain(self) -> np.ndarray:
        return self.K[6]


@kernel
def pid_kernel(q, v, qd, vd, ad, xi, K, T, init):
    """One period of the computed-torque PID for (B, n) arrays (module doc): returns (4, B, n),

    [0] the commanded acceleration  q̈_d − b ė − c e + z  (rad/s²),
    [1] ξ_{k+1} = ξ_k + T e_k  (rad·s, from the clamped ξ_k),
    [2] s = ė + (K_p/K_d) e  (rad/s),
    [3] z = −(K_d − b) ė − (K_p − c) e − K_i ξ_k  (rad/s²), |z| <= i_max.

    ``init``: the bumpless start, ξ_k = −((K_d − b) ė + (K_p − c) e)/K_i (z = 0; ξ = 0
    where K_i = 0).  The anti-windup clamps ξ_k to (−pd_extra ± i_max)/K_i where K_i > 0.
    ``K``: the rows of :class:`PIDState`; the reference may be (n,) or (B, n).
    """
    B, n = q.shape
    qd, vd, ad = np.broadcast_to(qd, (B, n)), np.broadcast_to(vd, (B, n)), np.broadcast_to(ad, (B, n))
    out = np.empty((4, B, n))
    for b in range(B):
        for i in range(n):
            e = q[b, i] - qd[b, i]
            ed = v[b, i] - vd[b, i]
            kp, kd, ki, sb, sc, i_max = K[0, b, i], K[1, b, i], K[2, b, i], K[3, b, i], K[4, b, i], K[5, b, i]
            pd_extra = (kd - sb) * ed + (kp - sc) * e                   # z = −pd_extra − K_i ξ
            x = xi[b, i]
            if ki > 0.0:
                if init:                                                # bumpless start: z(0) = 0
                    x = -pd_extra / ki
                # anti-windup: |z| <= i_max  <=>  ξ within (−pd_extra ± i_max) / K_i
                x = clip_scalar(x, (-pd_extra - i_max) / ki, (-pd_extra + i_max) / ki)
            elif init:
                x = 0.0
            z = -pd_extra - ki * x
            out[0, b, i] = ad[b, i] - sb * ed - sc * e + z
            out[1, b, i] = x + T * e
            out[2, b, i] = ed + K[6, b, i] * e
            out[3, b, i] = z
    return out


@register_controller
class ComputedTorquePID(Controller):
    """u = RNEA(q, q̇, q̈_d − K_d ė − K_p e − K_i ∫e), poles (−8, −8, −30) by default (see module doc)."""

    name = "ctc-pid"
    Params = PIDParams
    params: PIDParams

    def initial_state(self, q0, v0, period):
        B, p = q0.shape[0], self.params
        j = partial(joint_constant, B=B, n=self.n)
        b, c = slow_factor(p.kp, p.kd, p.ki)
        K = np.stack([j(p.kp), j(p.kd), j(p.ki), j(b), j(c), j(p.i_max), j(np.asarray(p.kp) / np.asarray(p.kd))])
        # with ``bumpless`` the first step sets ξ(0) from e(0), ė(0) (not known before it)
        return PIDState(False, np.zeros((B, self.n)), float(period), K)

    def step(self, state: PIDState, t, q, v, ref):
        st = state
        out = pid_kernel(q, v, ref[0], ref[1], ref[2], st.xi, st.K, st.T, not st.started and self.params.bumpless)
        tau = self.arm.rnea_batch(q, v, out[0])
        return StepOutput(tau, PIDState(True, out[1], st.T, st.K), {"s": out[2], "z": out[3]})
