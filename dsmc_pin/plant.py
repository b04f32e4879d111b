"""The plant stage: the true arm, integrated with a fixed step under joint torques.

The plant's state (Q, V) is the arm's full configuration and velocity, shape (B, nq)
and (B, nv): the joint angles and rates for a fixed-base arm (nq = nv = n); for an arm
on a free-floating base, the base pose (position, unit quaternion) and twist first, then
the joints (nq = 7 + n, nv = 6 + n).  Only the n arm joints are actuated; sensors see
the joint part (:meth:`Plant.joints`).
"""

from __future__ import annotations

import numpy as np

from .integrators import VECTOR_CHART, Chart, get_stepper

__all__ = ["Plant"]


class Plant:
    """``arm`` integrated by ``integrator`` at step ``dt`` for a batch of B scenarios."""

    def __init__(self, arm, integrator: str, dt: float, B: int, threads: int | None = None):
        self.arm, self.dt, self.B = arm, float(dt), B
        self.stepper = get_stepper(integrator)
        self.offsets = self.stepper.offsets(self.dt)
        self.n = arm.n
        self.floating = getattr(arm, "floating", False)
        if self.floating:
            self.nq, self.nv = arm.nq, arm.nv
            self._fd = lambda Q, V, U: arm.forward_dynamics_full_batch(Q, V, U, threads)
            self._chart = Chart(arm.integrate_batch, arm.tangent_rate_batch)
        else:
            self.nq = self.nv = arm.n
            self._fd = arm._forward_dynamics_kernel(B, threads) if B != 1 else _single_fd(arm)
            self._chart = VECTOR_CHART

    def initial_state(self, q0: np.ndarray, v0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Full state (B, nq), (B, nv) from the joints' initial angles and rates (B, n)."""
        if self.floating:
            pairs = [self.arm.full_state(q, v) for q, v in zip(q0, v0)]
            return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        return q0.copy(), v0.copy()

    def joints(self, Q: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The arm joints' angles and rates (B, n) (views)."""
        if self.floating:
            return Q[:, 7:], V[:, 6:]
        return Q, V

    def step(self, Q: np.ndarray, V: np.ndarray, inputs) -> tuple[np.ndarray, np.ndarray]:
        """One plant step; ``inputs`` are the joint torques (B, n) at the stage offsets."""
        return self.stepper.step(self._fd, self._chart, Q, V, inputs, self.dt)


def _single_fd(arm):
    """ABA on the one row of (1, n) arrays, with no batch bookkeeping."""
    fd1 = arm._forward_dynamics_kernel(1)
    return lambda Q, V, U: fd1(Q[0], V[0], U[0])[None]
