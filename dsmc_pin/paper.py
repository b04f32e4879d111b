"""The paper's numbers in one place: the closed-form model of Section 4 and the experiment.

Closed forms (Section 4, Liu Jinkun's two-link arm), p = [2.90, 0.76, 0.87, 3.04, 0.87]:

    M(q) = [[p1 + p2 + 2 p3 cos q2, p2 + p3 cos q2], [p2 + p3 cos q2, p2]]
    C(q, q̇) = [[−p3 q̇2 sin q2, −p3 (q̇1 + q̇2) sin q2], [p3 q̇1 sin q2, 0]]
    G(q) = [p4 g cos q1 + p5 g cos(q1 + q2), p5 g cos(q1 + q2)],   g = 9.8 m/s²

These are an *independent* reference for the Pinocchio model of ``urdf/two_link.urdf``
(the tests compare the two); the simulator never uses them.

Experiment (Section 4): q(0) = [0.5, 0], q̇(0) = 0, q_d = [cos πt, sin πt],
u_d = [0.5 cos πt, 0.5 sin πt], K = diag(0.6, 0.5) with u2 faulty from 25 s and u1 from
30 s, printed-law gains L = −I, P = 5I, ρ1 = ρ2 = 3.  The run length is not given; we
use 40 s, which covers both faults, and dt = 1 ms.
"""

from __future__ import annotations

import numpy as np

__all__ = ["P", "G_PAPER", "mass_matrix", "coriolis_matrix", "gravity_vector",
           "Q0", "DURATION", "DT", "PRINTED_GAINS"]

#: p1..p5 of the closed-form model.
P = np.array([2.90, 0.76, 0.87, 3.04, 0.87])
#: The paper's gravitational acceleration, m/s².
G_PAPER = 9.8

Q0 = np.array([0.5, 0.0])
DURATION = 40.0
DT = 1e-3
#: Section 4's gains for the printed law (eqs. 4, 8).
PRINTED_GAINS = {"L": -1.0, "P": 5.0, "rho1": 3.0, "rho2": 3.0}


def mass_matrix(q) -> np.ndarray:
    """M(q) of Section 4."""
    p1, p2, p3 = P[:3]
    c2 = np.cos(q[1])
    return np.array([[p1 + p2 + 2 * p3 * c2, p2 + p3 * c2], [p2 + p3 * c2, p2]])


def coriolis_matrix(q, dq) -> np.ndarray:
    """C(q, q̇) of Section 4."""
    p3 = P[2]
    s2 = np.sin(q[1])
    return np.array([[-p3 * dq[1] * s2, -p3 * (dq[0] + dq[1]) * s2], [p3 * dq[0] * s2, 0.0]])


def gravity_vector(q, g: float = G_PAPER) -> np.ndarray:
    """G(q) of Section 4."""
    p4, p5 = P[3], P[4]
    c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
    return np.array([p4 * g * c1 + p5 * g * c12, p5 * g * c12])
