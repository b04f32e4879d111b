"""The plant stage: the true arm, integrated with a fixed step under joint torques.

The plant's state (Q, V) is the arm's full configuration and velocity, shape (B, nq)
and (B, nv): the joint angles and rates for a fixed-base arm (nq = nv = n); for an arm
on a free-floating base, the base pose (position, unit quaternion) and twist first, then
the joints (nq = 7 + n, nv = 6 + n).  Only the n arm joints are actuated; sensors see
the joint part (:meth:`Plant.joints`).

Locked joints (position faults, :class:`~dsmc_pin.faults.LockedJoint`) constrain the
plant: with L the set of locked joints and S = M(q)⁻¹ restricted to its columns L,

    q̈ = a_free + S λ,   λ = −(S_LL)⁻¹ a_free,L        (so q̈_L = 0; λ: the lock's reaction)
    at the onset: q̇⁺ = q̇ + S μ,  μ = −(S_LL)⁻¹ q̇_L      (the lock's impulse: q̇_L = 0)

with a_free = ABA(q, q̇, τ) the unconstrained acceleration.  This is the dynamics of the
model reduced by fixing those joints (Pinocchio's ``buildReducedModel``; a test checks
the two agree), written on the full model so that locks may come and go.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .integrators import VECTOR_CHART, Chart, Workspace, get_stepper

__all__ = ["Plant", "NativeStep"]


class NativeStep(NamedTuple):
    """What a plant step through the native bridge needs: the model's and its data's
    addresses (:class:`~dsmc_pin.native.Handle`) and a scratch row for q̈ (n,)."""

    model: int
    data: int
    acc: np.ndarray


class Plant:
    """``arm`` integrated by ``integrator`` at step ``dt`` for a batch of B scenarios."""

    def __init__(self, arm, integrator: str, dt: float, B: int, threads: int | None = None):
        self.arm, self.dt, self.B = arm, float(dt), B
        self.reaction: np.ndarray | None = None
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
        # One scenario on a fixed base: the step runs on the 1-D rows (ABA takes them as they are).
        self._fd1 = arm._forward_dynamics_kernel(1) if B == 1 and not self.floating else None
        #: The input torques at the stage offsets, (stages, B, n), N·m: the loop writes them,
        #: :meth:`step` reads them (``inputs=None``).
        self.inputs = np.zeros((len(self.offsets), B, self.n))
        self._rows = [self.inputs[s, 0] for s in range(len(self.offsets))]
        self._work = Workspace(B, self.nv, rows=self._fd1 is not None)
        # One scenario on a frictionless fixed base: the simulator's step is one kernel calling
        # ABA through the native bridge (dsmc_pin.native), when it is on
        # (simulation._plant_step_native, with the faults' effect; step() stays the Python path).
        handles = arm.native_handles() if self._fd1 is not None else None
        #: The plant model's addresses and a scratch row for that kernel, or None.
        self.native = None if handles is None else NativeStep(handles[0].model, handles[0].data, np.empty(self.n))
        self.workspace = self._work.ws

    def initial_state(self, q0: np.ndarray, v0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Full state (B, nq), (B, nv) from the joints' initial angles and rates (B, n)."""
        if self.floating:
            pairs = [self.arm.full_state(q, v) for q, v in zip(q0, v0, strict=False)]
            return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
        return q0.copy(), v0.copy()

    def joints(self, Q: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The arm joints' angles and rates (B, n) (views)."""
        if self.floating:
            return Q[:, 7:], V[:, 6:]
        return Q, V

    def step(self, Q: np.ndarray, V: np.ndarray, inputs=None, locked: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """One plant step; ``inputs`` are the joint torques (B, n) at the stage offsets
        (None: :attr:`inputs`);
        ``locked`` (B, n) bool marks joints held by a position fault (None: none).

        After a step with locks, :attr:`reaction` holds the locks' reaction torques at the
        step's start (B, n), N·m (0 where nothing is locked).
        """
        if locked is None or not locked.any():
            self.reaction = None
            if self._fd1 is not None:
                rows = self._rows if inputs is None else [u[0] for u in inputs]
                q, v = self.stepper.step(self._fd1, self._chart, Q[0], V[0], rows, self.dt, self._work)
                return q[None], v[None]
            return self.stepper.step(self._fd, self._chart, Q, V, self.inputs if inputs is None else inputs,
                                     self.dt, self._work)
        if inputs is None:
            inputs = self.inputs
        if self.floating:
            from .errors import ParameterError

            raise ParameterError("locked-joint faults are not modelled on a free-floating base")
        V = self._lock_impulse(Q, V, locked)
        self.reaction = None
        first: list[np.ndarray] = []

        def fd(Qs, Vs, U):
            a, lam = self._constrained(Qs, Vs, U, locked)
            if not first:
                first.append(lam)
            return a
        Qn, Vn = self.stepper.step(fd, self._chart, Q, V, inputs, self.dt)
        Vn = np.where(locked, 0.0, Vn)
        self.reaction = first[0]
        return Qn, Vn

    def _minv_columns(self, Q, locked):
        """S[b] = M(q_b)⁻¹ e_j for every locked joint j: (B, n, n) with unused columns zero."""
        B, n = locked.shape
        S = np.zeros((B, n, n))
        for j in np.flatnonzero(locked.any(axis=0)):
            X = np.zeros((B, n))
            X[:, j] = 1.0
            S[:, :, j] = np.where(locked[:, j:j + 1], self.arm.minv_batch(Q, X), 0.0)
        return S

    @staticmethod
    def _solve_locked(S, x, locked):
        """μ with (S μ)_L = −x_L and μ zero off L, per scenario (one small solve each)."""
        B, n = locked.shape
        mu = np.zeros((B, n))
        for b in np.flatnonzero(locked.any(axis=1)):
            L = np.flatnonzero(locked[b])
            mu[b, L] = np.linalg.solve(S[b][np.ix_(L, L)], -x[b, L])
        return mu

    def _lock_impulse(self, Q, V, locked):
        moving = locked & (V != 0.0)
        if not moving.any():
            return V
        S = self._minv_columns(Q, locked)
        mu = self._solve_locked(S, np.where(locked, V, 0.0), locked)
        Vn = V + np.einsum("bij,bj->bi", S, mu)
        return np.where(locked, 0.0, Vn)

    def _constrained(self, Q, V, U, locked):
        a_free = self._fd(Q, V, U)
        S = self._minv_columns(Q, locked)
        lam = self._solve_locked(S, np.where(locked, a_free, 0.0), locked)
        a = a_free + np.einsum("bij,bj->bi", S, lam)
        return np.where(locked, 0.0, a), lam


def _single_fd(arm):
    """ABA on the one row of (1, n) arrays, with no batch bookkeeping."""
    fd1 = arm._forward_dynamics_kernel(1)
    return lambda Q, V, U: fd1(Q[0], V[0], U[0])[None]
