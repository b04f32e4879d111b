"""The plant stage: the true arm, integrated with a fixed step under joint torques.

The plant's state (Q, V) is the arm's full configuration and velocity, shape (B, nq)
and (B, nv): the joint angles and rates for a fixed-base arm (nq = nv = n); for an arm
on a free-floating base, the base pose (position, unit quaternion) and twist first, then
the joints (nq = 7 + n, nv = 6 + n).  Only the n arm joints are actuated; sensors see
the joint part.

A plant step of scenario b is the integrator's (:data:`~dsmc_pin.integrators.INTEGRATORS`)
on the rigid-body dynamics :func:`accel_row`, then the joint friction over the step,
implicitly (:func:`friction_row`).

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

from . import dynamics as _dyn
from .jit import kernel

__all__ = ["PlantArgs", "plant_args", "accel_row", "lock_impulse_row", "friction_row", "LAM_ROW"]

# Rows of PlantArgs.w[c] (per worker, max(nq, nv) wide) and of its matrices and indices.
_E, _COL, _MU, _RHS, _SOL = 0, 1, 2, 3, 4          # locks
#: The row of PlantArgs.w the integrators use for λ of a step's later stages.
LAM_ROW = 5
_F, _D, _FRHS, _FD, _DV, _STEP, _QN, _FY = 6, 7, 8, 9, 10, 11, 12, 13   # friction
_NW = 14
_M_SL, _M_SLW, _M_H, _M_HM, _M_HW = 0, 1, 2, 3, 4
_NM = 5


class PlantArgs(NamedTuple):
    """The plant stage's kernel arguments for a run (state rows written in place)."""

    A: _dyn.ArmKernel         # the true arm's dynamics
    Q: np.ndarray             # (B, nq) configuration
    V: np.ndarray             # (B, nv) velocity
    U: np.ndarray             # (S, B, n) joint torque at the step's stage offsets (written by the period), N·m
    ws: np.ndarray            # (C, WORK_ROWS, max(nq, nv)) integrator workspace per worker
    dt: float                 # plant step, s
    friction: bool            # the arm has joint friction (treated implicitly, :func:`friction_row`)
    w: np.ndarray             # (C, 14, max(nq, nv)) scratch vectors per worker
    mats: np.ndarray          # (C, 5, nv, nv) scratch matrices per worker
    idx: np.ndarray           # (C, nv) int64 scratch


def plant_args(arm, Q: np.ndarray, V: np.ndarray, stages: int, dt: float, workers: int, work_rows: int) -> PlantArgs:
    """The plant stage of a run: ``arm``'s dynamics for ``workers`` threads, the state
    (B, nq), (B, nv) (the arrays are used, not copied) and its scratch."""
    A = _dyn.arm_kernel(arm, workers)
    B, n, W = Q.shape[0], A.n, max(A.nq, A.nv)
    return PlantArgs(A, Q, V, np.zeros((stages, B, n)), np.zeros((workers, work_rows, W)), float(dt),
                     not arm.friction.is_zero, np.zeros((workers, _NW, W)), np.zeros((workers, _NM, A.nv, A.nv)),
                     np.zeros((workers, A.nv), dtype=np.int64))


@kernel
def _lock_columns(P, c, q, lock, S):
    """S[:, j] = M(q)⁻¹ e_j for every locked joint j (ABA differences, dynamics.minv)."""
    n = lock.shape[0]
    w = P.w[c]
    e, col = w[_E, :n], w[_COL, :n]
    for j in range(n):
        e[j] = 0.0
    for j in range(n):
        if lock[j]:
            e[j] = 1.0
            _dyn.minv(P.A, c, q, e, col)
            e[j] = 0.0
            for i in range(n):
                S[i, j] = col[i]


@kernel
def _solve_locked(P, c, S, x, lock, mu):
    """mu (n,) with (S mu)_L = −x_L, zero off the locked set L (module doc)."""
    n = lock.shape[0]
    w, idx = P.w[c], P.idx[c]
    m = 0
    for j in range(n):
        mu[j] = 0.0
        if lock[j]:
            idx[m] = j
            m += 1
    SL = P.mats[c, _M_SL, :m, :m]
    rhs, sol = w[_RHS, :m], w[_SOL, :m]
    for a in range(m):
        rhs[a] = -x[idx[a]]
        for bb in range(m):
            SL[a, bb] = S[idx[a], idx[bb]]
    _dyn.solve(SL, rhs, sol, P.mats[c, _M_SLW], w[_FY])
    for a in range(m):
        mu[idx[a]] = sol[a]


@kernel
def accel_row(P, c, Qs, Vs, u, lock, locked, out, lam):
    """The plant's acceleration at (Qs, Vs) under joint torques u: the forward dynamics
    (dynamics.forward, no friction), and with locked joints (``locked``: any in ``lock``
    (n,)) the constrained dynamics of the module doc, λ (the lock's reaction, N·m) into
    ``lam``."""
    _dyn.forward(P.A, c, Qs, Vs, u, out)
    if locked:
        n = lock.shape[0]
        S = P.mats[c, _M_H, :n, :n]
        _lock_columns(P, c, Qs, lock, S)
        _solve_locked(P, c, S, out, lock, lam)
        for i in range(n):
            s = 0.0
            for j in range(n):
                if lock[j]:
                    s += S[i, j] * lam[j]
            out[i] = 0.0 if lock[i] else out[i] + s


@kernel
def lock_impulse_row(P, c, b, lock):
    """At a lock's onset: q̇⁺ = q̇ + S μ, μ = −(S_LL)⁻¹ q̇_L (the module doc's impulse), so
    that q̇_L = 0; nothing when the locked joints are at rest."""
    n = lock.shape[0]
    V = P.V[b]
    moving = False
    for j in range(n):
        if lock[j] and V[j] != 0.0:
            moving = True
    if not moving:
        return
    S = P.mats[c, _M_H, :n, :n]
    _lock_columns(P, c, P.Q[b], lock, S)
    mu = P.w[c, _MU, :n]
    _solve_locked(P, c, S, V, lock, mu)
    for i in range(n):
        s = 0.0
        for j in range(n):
            if lock[j]:
                s += S[i, j] * mu[j]
        V[i] = 0.0 if lock[i] else V[i] + s


@kernel
def friction_row(P, c, b, lock):
    """Joint friction F(q̇) (eq. 1) over one plant step, implicitly: after the rigid-body
    step, v⁺ = v* + δ with (H + dt D) δ = −dt F(v*), D = ∂F/∂q̇ (linearised backward
    Euler, unconditionally stable: a light link's viscous pole b/I may be far beyond what
    an explicit step at dt can follow), then q⁺ = q* ⊕ dt δ.  The dofs of locked joints
    are left out (they stay at rest).  First order in the friction (Lie splitting), like
    MuJoCo's implicit damping."""
    A = P.A
    n, nv = A.n, A.nv
    base = nv - n
    Q, V = P.Q[b], P.V[b]
    w, idx = P.w[c], P.idx[c]
    v = V[base:]
    F, D = w[_F, :n], w[_D, :n]
    _dyn.friction_torque(A, v, F)
    _dyn.friction_slope(A, v, D)
    H = P.mats[c, _M_H]
    _dyn.crba_full(A, c, Q, H)
    m = 0
    for i in range(nv):
        if i < base or not lock[i - base]:
            idx[m] = i
            m += 1
    Hm = P.mats[c, _M_HM, :m, :m]
    rhs, d = w[_FRHS, :m], w[_FD, :m]
    for a in range(m):
        ia = idx[a]
        for bb in range(m):
            Hm[a, bb] = H[ia, idx[bb]]
        rhs[a] = 0.0
        if ia >= base:
            Hm[a, a] += P.dt * D[ia - base]
            rhs[a] = -P.dt * F[ia - base]
    _dyn.solve(Hm, rhs, d, P.mats[c, _M_HW], w[_FY])
    dv = w[_DV, :nv]
    for i in range(nv):
        dv[i] = 0.0
    for a in range(m):
        dv[idx[a]] = d[a]
        V[idx[a]] += d[a]
    if A.floating:
        step, Qn = w[_STEP, :nv], w[_QN, :A.nq]
        for i in range(nv):
            step[i] = P.dt * dv[i]
        _dyn.integrate(A, c, Q, step, Qn)
        for i in range(A.nq):
            Q[i] = Qn[i]
    else:
        for i in range(nv):
            Q[i] += P.dt * dv[i]
