"""Fixed-step integrators for the plant q̈ = a(t, q, q̇), batched over a leading axis.

``acc(t, Q, V) -> A`` with arrays of shape (B, n).  The simulator calls one step per
plant time step dt at t = k · dt (never an accumulated sum).
"""

from __future__ import annotations

from .errors import UnknownNameError

__all__ = ["INTEGRATORS", "semi_implicit_euler", "rk4", "get_integrator"]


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
