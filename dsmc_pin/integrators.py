"""Fixed-step integrators for the plant q̈ = a(t, q, q̇), batched over a leading axis.

Two forms of each integrator, computing the same numbers bit for bit:

* ``rk4(acc, t, Q, V, dt)`` / ``semi_implicit_euler(...)``: the textbook form, with
  ``acc(t, Q, V) -> A`` (arrays of shape (B, n));
* :class:`Stepper` (``get_stepper(name)``): the simulator's hot-loop form.  The plant
  is q̈ = FD(q, q̇, u(t)) with an input torque u that is known in advance at the stage
  times (the held, faulty controller torque plus the disturbance), so the simulator
  evaluates the inputs for many steps at once and hands each step its stage inputs;
  ``fd(Q, V, U) -> A`` is the forward dynamics only.

The simulator calls one step per plant time step dt at t = k · dt (never an
accumulated sum); stage k of a step is evaluated at ``t + offset_k`` with the offsets
of :attr:`Stepper.offsets`.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from .errors import UnknownNameError

__all__ = ["INTEGRATORS", "semi_implicit_euler", "rk4", "get_integrator", "Stepper", "get_stepper"]


def semi_implicit_euler(acc, t, Q, V, dt):
    """Symplectic (semi-implicit) Euler, order 1: v⁺ = v + dt·a(t, q, v), q⁺ = q + dt·v⁺."""
    V1 = V + dt * acc(t, Q, V)
    return Q + dt * V1, V1


def rk4(acc, t, Q, V, dt):
    """Classical fourth-order Runge–Kutta on x = (q, q̇)."""
    h2 = 0.5 * dt
    a1 = acc(t, Q, V)
    q2, v2 = Q + h2 * V, V + h2 * a1
    a2 = acc(t + h2, q2, v2)
    q3, v3 = Q + h2 * v2, V + h2 * a2
    a3 = acc(t + h2, q3, v3)
    q4, v4 = Q + dt * v3, V + dt * a3
    a4 = acc(t + dt, q4, v4)
    Qn = Q + (dt / 6.0) * (V + 2.0 * v2 + 2.0 * v3 + v4)
    Vn = V + (dt / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return Qn, Vn


INTEGRATORS = {"euler": semi_implicit_euler, "rk4": rk4}


def get_integrator(name: str):
    if name not in INTEGRATORS:
        raise UnknownNameError(f"unknown integrator {name!r}; valid integrators: {sorted(INTEGRATORS)}")
    return INTEGRATORS[name]


class Stepper(NamedTuple):
    """An integrator in the simulator's form (see module doc).

    ``offsets(dt)`` are the distinct stage-time offsets (s); ``step(fd, Q, V, inputs)``
    advances one step given the input torque at each of those times; ``make(dt)``
    returns a ``step`` with the step's constants bound (0-d arrays: numpy multiplies a
    0-d array faster than a Python float, with the same result).
    """

    name: str
    offsets: Callable[[float], tuple[float, ...]]
    make: Callable[[float], Callable]


def _rk4_offsets(dt: float) -> tuple[float, ...]:
    # rk4() evaluates at t, t + 0.5·dt (twice) and t + dt: the same float sums here.
    return (0.0, 0.5 * dt, dt)


def _make_rk4(dt: float):
    h2, h, h6, two = (np.array(x) for x in (0.5 * dt, dt, dt / 6.0, 2.0))

    def step(fd, Q, V, inputs):
        u1, u2, u4 = inputs
        a1 = fd(Q, V, u1)
        v2 = V + h2 * a1
        a2 = fd(Q + h2 * V, v2, u2)
        v3 = V + h2 * a2
        a3 = fd(Q + h2 * v2, v3, u2)
        v4 = V + h * a3
        a4 = fd(Q + h * v3, v4, u4)
        Qn = Q + h6 * (V + two * v2 + two * v3 + v4)
        Vn = V + h6 * (a1 + two * a2 + two * a3 + a4)
        return Qn, Vn

    return step


def _make_euler(dt: float):
    h = np.array(dt)

    def step(fd, Q, V, inputs):
        V1 = V + h * fd(Q, V, inputs[0])
        return Q + h * V1, V1

    return step


STEPPERS = {"rk4": Stepper("rk4", _rk4_offsets, _make_rk4),
            "euler": Stepper("euler", lambda dt: (0.0,), _make_euler)}


def get_stepper(name: str) -> Stepper:
    if name not in STEPPERS:
        raise UnknownNameError(f"unknown integrator {name!r}; valid integrators: {sorted(STEPPERS)}")
    return STEPPERS[name]
