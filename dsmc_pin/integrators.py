"""Fixed-step integrators for the plant, batched over a leading axis, on a manifold.

The plant is v̇ = FD(q, v, u(t)) with the input torque u known at the stage times in
advance (the held, faulty actuator torque plus the disturbance), so a step is handed
its stage inputs; ``fd(Q, V, U) -> A`` is the forward dynamics only.

Positions live on a manifold and are handled through a :class:`Chart` around the
step's start Q0: a point Q0 ⊕ U (``point``) and the rate U̇ of the chart coordinate
(``rate``).  For a fixed-base arm Q0 ⊕ U = Q0 + U and U̇ = v; for a floating base
Q0 ⊕ U is Pinocchio's ``integrate`` and U̇ = dexp⁻¹(U)·v (the arm's
``tangent_rate_batch``), so a quaternion is never advanced by q + v·dt and RK4 keeps
its fourth order on SE(3) (docs/floating_base.md).

* ``"euler"``: semi-implicit (symplectic) Euler, order 1:
  v⁺ = v + dt·a(t, q, v), q⁺ = Q0 ⊕ dt·v⁺.
* ``"rk4"``: classical fourth-order Runge–Kutta on x = (U, v) in the chart; on a
  vector space this is textbook RK4 on (q, v).

The simulator calls one step per plant time step dt at t = k · dt (never an
accumulated sum); stage i of a step is evaluated at ``t + offsets[i]``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .errors import UnknownNameError
from .jit import kernel

__all__ = ["Stepper", "get_stepper", "STEPPERS", "Chart", "VECTOR_CHART"]


class Chart(NamedTuple):
    """``point(Q0, U)`` = Q0 ⊕ U and ``rate(Q0, U, V)`` = U̇ of the chart coordinate U;
    ``vector``: the chart of a vector space (Q0 ⊕ U = Q0 + U, U̇ = V), whose steps need
    neither (the kernels add to Q0 directly)."""

    point: Callable
    rate: Callable
    vector: bool = False


#: The chart of a vector space (a fixed-base arm's joint angles).
VECTOR_CHART = Chart(lambda Q0, U: Q0 + U, lambda Q0, U, V: V, True)


@kernel
def _rk4_kernel(i, base, V, KU, KV, dt, work, Xs, Vs):
    """Stage i = 1, 2, 3 of RK4: store the stage's rates (KU, KV) and write the next
    stage's point Xs = base + h·KU and rate Vs = V + h·KV (h = dt/2, dt/2, dt); i = 4:
    the step, Xs = base + dt/6 (KU1 + 2 KU2 + 2 KU3 + KU4), Vs = V + dt/6 (KV1 + ...).

    ``base`` is Q0 on a vector space (Xs is then the point) and 0 on a manifold (Xs is
    the chart coordinate U).  Any shapes, C-contiguous; elementwise, so Xs and Vs may be
    the arrays KU and KV themselves.  ``work`` (2, 4, size) holds the rates.
    """
    x0, v0, ku, kv = base.reshape(-1), V.reshape(-1), KU.reshape(-1), KV.reshape(-1)
    xs, vs = Xs.reshape(-1), Vs.reshape(-1)
    if i < 4:
        h = 0.5 * dt if i < 3 else dt
        for j in range(x0.size):
            work[0, i - 1, j], work[1, i - 1, j] = ku[j], kv[j]
            xs[j] = x0[j] + h * ku[j]
            vs[j] = v0[j] + h * kv[j]
    else:
        h6 = dt / 6.0
        for j in range(x0.size):
            xs[j] = x0[j] + h6 * (work[0, 0, j] + 2.0 * work[0, 1, j] + 2.0 * work[0, 2, j] + ku[j])
            vs[j] = v0[j] + h6 * (work[1, 0, j] + 2.0 * work[1, 1, j] + 2.0 * work[1, 2, j] + kv[j])


@kernel
def _euler_kernel(base, V, A, dt, Xs, Vs):
    """Semi-implicit Euler: Vs = V + dt·A, Xs = base + dt·Vs (base as in _rk4_kernel)."""
    x0, v0, a, xs, vs = base.reshape(-1), V.reshape(-1), A.reshape(-1), Xs.reshape(-1), Vs.reshape(-1)
    for j in range(x0.size):
        vs[j] = v0[j] + dt * a[j]
        xs[j] = x0[j] + dt * vs[j]


class Stepper(NamedTuple):
    """An integrator: the distinct stage-time offsets and one step.

    ``offsets(dt)`` are the stage-time offsets (s); ``step(fd, chart, Q, V, inputs, dt)``
    advances one step given the input torque at each of those offsets.
    """

    name: str
    order: int
    offsets: Callable[[float], tuple[float, ...]]
    step: Callable


def _rk4_step(fd, chart: Chart, Q, V, inputs, dt):
    """Classical RK4 on x = (U, v) in the chart around Q (module doc); the arithmetic is
    :func:`_rk4_kernel`, the dynamics ``fd`` and, on a manifold, the chart's maps."""
    u1, u2, u4 = inputs           # at t, t + dt/2 (stages 2 and 3) and t + dt
    work = np.empty((2, 4, V.size))
    Xs, Vs = np.empty_like(V), np.empty_like(V)
    if chart.vector:
        A = fd(Q, V, u1)
        _rk4_kernel(1, Q, V, V, A, dt, work, Xs, Vs)
        A = fd(Xs, Vs, u2)
        _rk4_kernel(2, Q, V, Vs, A, dt, work, Xs, Vs)
        A = fd(Xs, Vs, u2)
        _rk4_kernel(3, Q, V, Vs, A, dt, work, Xs, Vs)
        A = fd(Xs, Vs, u4)
        Qn, Vn = np.empty_like(Q), np.empty_like(V)
        _rk4_kernel(4, Q, V, Vs, A, dt, work, Qn, Vn)
        return Qn, Vn
    point, rate = chart.point, chart.rate
    zero = np.zeros_like(V)
    KU, A = rate(Q, zero, V), fd(Q, V, u1)
    _rk4_kernel(1, zero, V, KU, A, dt, work, Xs, Vs)
    KU, A = rate(Q, Xs, Vs), fd(point(Q, Xs), Vs, u2)
    _rk4_kernel(2, zero, V, KU, A, dt, work, Xs, Vs)
    KU, A = rate(Q, Xs, Vs), fd(point(Q, Xs), Vs, u2)
    _rk4_kernel(3, zero, V, KU, A, dt, work, Xs, Vs)
    KU, A = rate(Q, Xs, Vs), fd(point(Q, Xs), Vs, u4)
    Un, Vn = np.empty_like(V), np.empty_like(V)
    _rk4_kernel(4, zero, V, KU, A, dt, work, Un, Vn)
    return point(Q, Un), Vn


def _euler_step(fd, chart: Chart, Q, V, inputs, dt):
    """Semi-implicit Euler: v⁺ = v + dt·a(t, q, v), q⁺ = Q ⊕ dt·v⁺ (:func:`_euler_kernel`)."""
    A = fd(Q, V, inputs[0])
    Vn = np.empty_like(V)
    if chart.vector:
        Qn = np.empty_like(Q)
        _euler_kernel(Q, V, A, dt, Qn, Vn)
        return Qn, Vn
    Un = np.empty_like(V)
    _euler_kernel(np.zeros_like(V), V, A, dt, Un, Vn)
    return chart.point(Q, Un), Vn


STEPPERS = {"rk4": Stepper("rk4", 4, lambda dt: (0.0, 0.5 * dt, dt), _rk4_step),
            "euler": Stepper("euler", 1, lambda dt: (0.0,), _euler_step)}
#: Integrator names, as accepted by ``SimOptions(integrator=...)``.
INTEGRATORS = tuple(STEPPERS)


def get_stepper(name: str) -> Stepper:
    if name not in STEPPERS:
        raise UnknownNameError(f"unknown integrator {name!r}; valid integrators: {sorted(STEPPERS)}")
    return STEPPERS[name]


def get_integrator(name: str) -> Stepper:
    """Alias of :func:`get_stepper` (validates an integrator name)."""
    return get_stepper(name)
