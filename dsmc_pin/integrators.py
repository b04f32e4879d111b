"""Fixed-step integrators for the plant, batched over a leading axis, on a manifold.

The plant is v̇ = FD(q, v, u(t)) with the input torque u known at the stage times in
advance (the held, faulty actuator torque plus the disturbance), so a step is handed
its stage inputs; ``fd(Q, V, U) -> A`` is the forward dynamics only.  Positions are
advanced with ``integrate(Q, dV)``: ``Q + dV`` for a fixed-base arm, Pinocchio's
``integrate`` (the exponential map of the free-flyer's SE(3) part) for a floating base,
so a quaternion is never advanced by q + v·dt.

* ``"euler"``: semi-implicit (symplectic) Euler, order 1:
  v⁺ = v + dt·a(t, q, v), q⁺ = integrate(q, dt·v⁺).
* ``"rk4"``: classical fourth-order Runge–Kutta on x = (q, v), its stages taken in the
  chart at the step's start, q_i = integrate(q, c_i dt · v_{i−1}).  On a vector space
  this is textbook RK4; on SE(3) it drops the dexp correction, an error of order
  dt²·|ω|·|Δv| per step that vanishes for a fixed base (docs/floating_base.md).

The simulator calls one step per plant time step dt at t = k · dt (never an
accumulated sum); stage i of a step is evaluated at ``t + offsets[i]``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from .errors import UnknownNameError

__all__ = ["Stepper", "get_stepper", "STEPPERS", "vector_integrate"]


def vector_integrate(Q: np.ndarray, dV: np.ndarray) -> np.ndarray:
    """q ⊕ dv on a vector space (a fixed-base arm): q + dv."""
    return Q + dV


class Stepper(NamedTuple):
    """An integrator: the distinct stage-time offsets and one step.

    ``offsets(dt)`` are the stage-time offsets (s); ``step(fd, integrate, Q, V, inputs, dt)``
    advances one step given the input torque at each of those offsets.
    """

    name: str
    order: int
    offsets: Callable[[float], tuple[float, ...]]
    step: Callable


def _rk4_step(fd, integrate, Q, V, inputs, dt):
    u1, u2, u4 = inputs           # at t, t + dt/2 (stages 2 and 3) and t + dt
    h2 = 0.5 * dt
    a1 = fd(Q, V, u1)
    v2 = V + h2 * a1
    a2 = fd(integrate(Q, h2 * V), v2, u2)
    v3 = V + h2 * a2
    a3 = fd(integrate(Q, h2 * v2), v3, u2)
    v4 = V + dt * a3
    a4 = fd(integrate(Q, dt * v3), v4, u4)
    h6 = dt / 6.0
    return integrate(Q, h6 * (V + 2.0 * v2 + 2.0 * v3 + v4)), V + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)


def _euler_step(fd, integrate, Q, V, inputs, dt):
    V1 = V + dt * fd(Q, V, inputs[0])
    return integrate(Q, dt * V1), V1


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
