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

from .errors import UnknownNameError

__all__ = ["Stepper", "get_stepper", "STEPPERS", "Chart", "VECTOR_CHART"]


class Chart(NamedTuple):
    """``point(Q0, U)`` = Q0 ⊕ U and ``rate(Q0, U, V)`` = U̇ of the chart coordinate U."""

    point: Callable
    rate: Callable


#: The chart of a vector space (a fixed-base arm's joint angles).
VECTOR_CHART = Chart(lambda Q0, U: Q0 + U, lambda Q0, U, V: V)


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
    u1, u2, u4 = inputs           # at t, t + dt/2 (stages 2 and 3) and t + dt
    h2 = 0.5 * dt
    point, rate = chart
    k1u, k1v = rate(Q, 0.0 * V, V), fd(Q, V, u1)
    U, W = h2 * k1u, V + h2 * k1v
    k2u, k2v = rate(Q, U, W), fd(point(Q, U), W, u2)
    U, W = h2 * k2u, V + h2 * k2v
    k3u, k3v = rate(Q, U, W), fd(point(Q, U), W, u2)
    U, W = dt * k3u, V + dt * k3v
    k4u, k4v = rate(Q, U, W), fd(point(Q, U), W, u4)
    h6 = dt / 6.0
    return point(Q, h6 * (k1u + 2.0 * k2u + 2.0 * k3u + k4u)), V + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)


def _euler_step(fd, chart: Chart, Q, V, inputs, dt):
    V1 = V + dt * fd(Q, V, inputs[0])
    return chart.point(Q, dt * V1), V1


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
