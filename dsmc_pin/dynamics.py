"""An arm's dynamics as the compiled kernels see it: Pinocchio called from inside a kernel.

The closed loop runs in compiled kernels (:mod:`dsmc_pin.loop`), and so must every
inverse or forward dynamics a controller or the plant asks for.  :class:`ArmKernel`
(built by :func:`arm_kernel`) holds what a kernel needs to call Pinocchio on one arm:
the addresses of its ``pinocchio.Model`` and of a gravity-free copy, one
``pinocchio.Data`` per worker (a batch runs on several threads, each on its own data),
and the arm's joint friction.  The kernel functions below take it with the worker's
index ``c``:

* :func:`rnea` τ = M(q) q̈ + h(q, q̇) + F(q̇);  :func:`aba` q̈ = M⁻¹(τ − F − h);
* :func:`mass_product` M(q) x = RNEA₀(q, 0, x) of the gravity-free copy (one call);
* :func:`minv` M(q)⁻¹ x = ABA(q, 0, x) − ABA(q, 0, 0);  :func:`crba` M(q);
* the plant's full state: :func:`forward` (free-flyer ABA with zero base wrench, no
  friction: the plant stage treats friction implicitly), :func:`integrate` Q ⊕ U and
  :func:`tangent_rate` U̇ = (∂(Q ⊕ U)/∂U)⁻¹ V.

On a fixed base these are one Pinocchio call each (plus the friction, eq. 1's F(q̇)).
On a free-floating base (:mod:`dsmc_pin.floating`) the joint-space functions are the
reduced dynamics of eq. (3) there: H* = H_mm − H_mb H_bb⁻¹ H_bm and h* at zero total
momentum, from CRBA and RNEA of the full model and a 6 × 6 solve, written here once.

Pinocchio is reached through the native bridge's C functions (:mod:`dsmc_pin.native`);
when the bridge is off (no compiler at install, ``DSMC_PIN_NATIVE=0``) the same symbols
are Python functions calling the bindings, which return the same numbers bit for bit
(the bridge's self-check): the kernels are the same compiled code on both paths.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin

from . import native
from .jit import kernel
from .native import aba as _n_aba
from .native import crba as _n_crba
from .native import dintegrate as _n_dintegrate
from .native import integrate as _n_integrate
from .native import rnea as _n_rnea

__all__ = ["ArmKernel", "arm_kernel", "rnea", "aba", "mass_product", "minv", "crba", "crba_full", "forward",
           "integrate", "tangent_rate", "solve", "friction_torque", "friction_slope"]

#: Pinocchio's ABA convention everywhere (the one abaInParallel uses).
_WORLD = pin.Convention.WORLD

# Rows of ArmKernel.work[c] (scratch vectors, max(nq, nv, 6) wide, per worker), each
# written by one function only (the kernels allocate nothing: dsmc_pin.jit):
_Z = 0                      # zeros (never written)
_MINV_G, _ABA_T, _FRIC, _MP_G = 1, 2, 3, 4
_QF, _RHS, _VB, _VF, _AF, _RF, _AB = 5, 6, 7, 8, 9, 10, 11      # the floating base's reduced dynamics
_CRBA_COL, _CRBA_X, _FWD_TF, _SOLVE_Y = 12, 13, 14, 15
_NWORK = 16
# Matrices of ArmKernel.mat[c] (nv x nv): the full CRBA, dIntegrate, solve's copy.
_M_H, _M_J, _M_SOLVE = 0, 1, 2
_NMAT = 3


class ArmKernel(NamedTuple):
    """What a kernel needs to evaluate one arm's dynamics (see the module doc)."""

    native: bool               # Pinocchio through the bridge (else through Python)
    floating: bool             # a free-floating base: joint-space = reduced dynamics
    model: int                 # address of the C++ model (bridge), 0 without it
    data: np.ndarray           # (C,) int64 addresses of one Data per worker
    free_model: int            # the gravity-free copy's model ...
    free_data: np.ndarray      # ... and data per worker
    n: int                     # actuated joints
    nq: int                    # configuration size of the full model
    nv: int                    # velocity size of the full model
    friction: bool             # any joint friction
    viscous: np.ndarray        # (n,) N·m·s/rad
    coulomb: np.ndarray        # (n,) N·m
    coulomb_velocity: float    # rad/s
    q_base: np.ndarray         # (7,) the neutral base pose (floating base), else (0,)
    work: np.ndarray           # (C, 16, max(nq, nv, 6)) scratch vectors per worker
    mat: np.ndarray            # (C, 3, nv, nv) scratch matrices per worker


def arm_kernel(arm, workers: int = 1) -> ArmKernel:
    """The :class:`ArmKernel` of ``arm`` for ``workers`` threads (one Data each).

    Built once per run (a few µs per worker); the handles (which own the Data objects)
    are kept with it until :func:`release` or the end of the process's use of it."""
    model = arm.model
    free = arm.gravity_free()[0]
    n, nq, nv = arm.n, int(model.nq), int(model.nv)
    floating = bool(getattr(arm, "floating", False))
    fr = arm.friction
    handles = [(native.handle(model), native.handle(free)) for _ in range(workers)]
    data = np.array([h[0].data for h in handles], dtype=np.int64)
    fdata = np.array([h[1].data for h in handles], dtype=np.int64)
    q_base = np.array(pin.neutral(model)[:7]) if floating else np.zeros(0)
    ak = ArmKernel(native.AVAILABLE, floating, int(handles[0][0].model), data, int(handles[0][1].model), fdata,
                   n, nq, nv, not fr.is_zero, np.asarray(fr.viscous, dtype=float).copy(),
                   np.asarray(fr.coulomb, dtype=float).copy(), float(fr.coulomb_velocity), q_base,
                   np.zeros((workers, _NWORK, max(nq, nv, 6))), np.zeros((workers, _NMAT, nv, nv)))
    _KEEP[id(ak.data)] = (handles, arm)
    return ak


#: Keeps the handles (which own the Data objects) alive while their addresses are in use.
_KEEP: dict[int, tuple] = {}


def release(ak: ArmKernel) -> None:
    """Free what :func:`arm_kernel` made for a run (its Data objects)."""
    _KEEP.pop(id(ak.data), None)


# ---------------------------------------------------------------------------- Pinocchio calls
@kernel
def _pin(A, c, op, q, v, x, out):
    """One Pinocchio call on 1-D contiguous arrays: op 0 RNEA, 1 ABA (WORLD), 2 RNEA of
    the gravity-free model, 3 CRBA (both triangles), 4 integrate, 5 dIntegrate (ARG1)."""
    if op == 0:
        _n_rnea(A.model, A.data[c], q.ctypes.data, v.ctypes.data, x.ctypes.data, out.ctypes.data)
    elif op == 1:
        _n_aba(A.model, A.data[c], q.ctypes.data, v.ctypes.data, x.ctypes.data, out.ctypes.data)
    elif op == 2:
        _n_rnea(A.free_model, A.free_data[c], q.ctypes.data, v.ctypes.data, x.ctypes.data, out.ctypes.data)
    elif op == 3:
        _n_crba(A.model, A.data[c], q.ctypes.data, out.ctypes.data)
    elif op == 4:
        _n_integrate(A.model, q.ctypes.data, v.ctypes.data, out.ctypes.data)
    else:
        _n_dintegrate(A.model, q.ctypes.data, v.ctypes.data, out.ctypes.data)


# ---------------------------------------------------------------------------- small linear algebra
@kernel
def solve(M, x, out, Aw, yw):
    """out = M⁻¹ x by Gaussian elimination with partial pivoting, for the small systems
    of the dynamics (a 6 × 6 base block, a lock's joints, the friction step); M (m, m)
    and x (m,) are not modified: Aw (>= m, >= m) and yw (>= m,) are scratch."""
    m = x.shape[0]
    for r in range(m):
        yw[r] = x[r]
        for j in range(m):
            Aw[r, j] = M[r, j]
    for k in range(m):
        p = k
        best = abs(Aw[k, k])
        for r in range(k + 1, m):
            if abs(Aw[r, k]) > best:
                best, p = abs(Aw[r, k]), r
        if p != k:
            for j in range(m):
                Aw[k, j], Aw[p, j] = Aw[p, j], Aw[k, j]
            yw[k], yw[p] = yw[p], yw[k]
        piv = Aw[k, k]
        for r in range(k + 1, m):
            f = Aw[r, k] / piv
            if f != 0.0:
                for j in range(k, m):
                    Aw[r, j] -= f * Aw[k, j]
                yw[r] -= f * yw[k]
    for k in range(m - 1, -1, -1):
        s = yw[k]
        for j in range(k + 1, m):
            s -= Aw[k, j] * out[j]
        out[k] = s / Aw[k, k]


@kernel
def _solve(A, c, M, x, out):
    """:func:`solve` with this worker's scratch."""
    solve(M, x, out, A.mat[c, _M_SOLVE], A.work[c, _SOLVE_Y])


@kernel
def friction_torque(A, v, out):
    """out = F(q̇) = viscous q̇ + coulomb tanh(q̇ / coulomb_velocity) (N·m), the arm's
    joint friction (eq. 1's F; :class:`~dsmc_pin.friction.JointFriction`)."""
    for i in range(A.n):
        out[i] = A.viscous[i] * v[i] + A.coulomb[i] * np.tanh(v[i] / A.coulomb_velocity)


@kernel
def friction_slope(A, v, out):
    """out = ∂F/∂q̇ (diagonal), N·m·s/rad."""
    for i in range(A.n):
        ch = np.cosh(v[i] / A.coulomb_velocity)
        out[i] = A.viscous[i] + A.coulomb[i] / (A.coulomb_velocity * ch * ch)


# ---------------------------------------------------------------------------- joint space
@kernel
def _full_q(A, q, out):
    for i in range(7):
        out[i] = A.q_base[i]
    for i in range(A.n):
        out[7 + i] = q[i]


@kernel
def _base_velocity(A, c, q, v, Qf, H, Vf):
    """Qf = the full configuration at the neutral base pose, H = its CRBA, and Vf the full
    velocity whose base part gives zero total momentum, v_b = −H_bb⁻¹ H_bm q̇ (eq. 2)."""
    nv, n = A.nv, A.n
    w = A.work[c]
    _full_q(A, q, Qf)
    _pin(A, c, 3, Qf, w[_Z], w[_Z], H.reshape(-1))
    rhs, vb = w[_RHS, :6], w[_VB, :6]
    for r in range(6):
        s = 0.0
        for j in range(n):
            s += H[r, 6 + j] * v[j]
        rhs[r] = s
    _solve(A, c, H[:6, :6], rhs, vb)
    for r in range(6):
        Vf[r] = -vb[r]
    for j in range(n):
        Vf[6 + j] = v[j]
    return nv


@kernel
def _reduced(A, c, q, v, a, out):
    """τ_m of eq. (3) without friction (floating base), as ``FloatingBaseArm._reduced_rnea``:
    the full RNEA at the zero-momentum velocity, the base acceleration solved from the
    base rows."""
    nv, n = A.nv, A.n
    w = A.work[c]
    H = A.mat[c, _M_H]
    Qf, Vf, Af, r_full, ab = w[_QF, :A.nq], w[_VF, :nv], w[_AF, :nv], w[_RF, :nv], w[_AB, :6]
    _base_velocity(A, c, q, v, Qf, H, Vf)
    for r in range(6):
        Af[r] = 0.0
    for j in range(n):
        Af[6 + j] = a[j]
    _pin(A, c, 0, Qf, Vf, Af, r_full)
    _solve(A, c, H[:6, :6], r_full[:6], ab)
    for j in range(n):
        s = 0.0
        for r in range(6):
            s += H[6 + j, r] * ab[r]
        out[j] = r_full[6 + j] - s


@kernel
def rnea(A, c, q, v, a, out):
    """τ = M(q) a + h(q, q̇) + F(q̇), N·m (joint space; eq. 3 on a floating base)."""
    if A.floating:
        _reduced(A, c, q, v, a, out)
    else:
        _pin(A, c, 0, q, v, a, out)
    if A.friction:
        f = A.work[c, _FRIC, :A.n]
        friction_torque(A, v, f)
        for i in range(A.n):
            out[i] += f[i]


@kernel
def mass_product(A, c, q, x, out):
    """M(q) x, N·m: RNEA₀(q, 0, x) of the gravity-free copy (eq. 3's H* on a floating
    base: RNEA*(q, 0, x) − RNEA*(q, 0, 0))."""
    z = A.work[c, _Z, :A.n]
    if A.floating:
        g = A.work[c, _MP_G, :A.n]
        _reduced(A, c, q, z, x, out)
        _reduced(A, c, q, z, z, g)
        for i in range(A.n):
            out[i] -= g[i]
    else:
        _pin(A, c, 2, q, z, x, out)


@kernel
def _aba_joint(A, c, q, v, tau, out):
    """q̈ = ABA(q, q̇, τ) without friction; on a floating base the full ABA at the
    zero-momentum velocity with zero base wrench (joint rows)."""
    if not A.floating:
        _pin(A, c, 1, q, v, tau, out)
        return
    nv, n = A.nv, A.n
    w = A.work[c]
    H = A.mat[c, _M_H]
    Qf, Vf, Tf, af = w[_QF, :A.nq], w[_VF, :nv], w[_AF, :nv], w[_RF, :nv]
    _base_velocity(A, c, q, v, Qf, H, Vf)
    for r in range(6):
        Tf[r] = 0.0
    for j in range(n):
        Tf[6 + j] = tau[j]
    _pin(A, c, 1, Qf, Vf, Tf, af)
    for j in range(n):
        out[j] = af[6 + j]


@kernel
def aba(A, c, q, v, tau, out):
    """q̈ = M(q)⁻¹ (τ − F(q̇) − h(q, q̇)), rad/s² (joint space)."""
    if A.friction:
        t = A.work[c, _ABA_T, :A.n]
        friction_torque(A, v, t)
        for i in range(A.n):
            t[i] = tau[i] - t[i]
        _aba_joint(A, c, q, v, t, out)
    else:
        _aba_joint(A, c, q, v, tau, out)


@kernel
def minv(A, c, q, x, out):
    """M(q)⁻¹ x = ABA(q, 0, x) − ABA(q, 0, 0) (gravity cancels), rad/s² per N·m."""
    z = A.work[c, _Z, :A.n]
    g = A.work[c, _MINV_G, :A.n]
    _aba_joint(A, c, q, z, x, out)
    _aba_joint(A, c, q, z, z, g)
    for i in range(A.n):
        out[i] -= g[i]


@kernel
def crba(A, c, q, out):
    """M(q) (n, n), kg·m² (both triangles; H* on a floating base)."""
    if not A.floating:
        _pin(A, c, 3, q, q, q, out.reshape(-1))
        return
    n = A.n
    w = A.work[c]
    H = A.mat[c, _M_H]
    Qf, col, x = w[_QF, :A.nq], w[_CRBA_COL, :6], w[_CRBA_X, :6]
    _full_q(A, q, Qf)
    _pin(A, c, 3, Qf, Qf, Qf, H.reshape(-1))
    for j in range(n):
        for r in range(6):
            col[r] = H[r, 6 + j]
        _solve(A, c, H[:6, :6], col, x)
        for i in range(n):
            s = 0.0
            for r in range(6):
                s += H[6 + i, r] * x[r]
            out[i, j] = H[6 + i, 6 + j] - s


# ---------------------------------------------------------------------------- the plant's full state
@kernel
def crba_full(A, c, Q, out):
    """H(Q) (nv, nv) of the full model (both triangles), kg·m² (and kg, kg·m on a
    floating base's rows)."""
    _pin(A, c, 3, Q, Q, Q, out.reshape(-1))


@kernel
def forward(A, c, Q, V, tau, out):
    """V̇ = FD(Q, V, τ) of the full state (nv,), rad/s² (and the base's spatial
    acceleration on a floating base: the free-flyer ABA with zero base wrench), without
    friction (the plant stage adds it implicitly)."""
    if not A.floating:
        _pin(A, c, 1, Q, V, tau, out)
        return
    Tf = A.work[c, _FWD_TF, :A.nv]
    for r in range(6):
        Tf[r] = 0.0
    for j in range(A.n):
        Tf[6 + j] = tau[j]
    _pin(A, c, 1, Q, V, Tf, out)


@kernel
def integrate(A, c, Q0, U, out):
    """out = Q0 ⊕ U (nq,) (Q0 + U on a fixed base; Pinocchio's ``integrate``: SE(3) × Rⁿ)."""
    if not A.floating:
        for i in range(A.nq):
            out[i] = Q0[i] + U[i]
    else:
        _pin(A, c, 4, Q0, U, U, out)


@kernel
def tangent_rate(A, c, Q0, U, V, out):
    """out = U̇ = (∂(Q0 ⊕ U)/∂U)⁻¹ V (nv,): the rate of the chart coordinate U of a
    state moving with velocity V (V itself on a fixed base)."""
    if not A.floating:
        for i in range(A.nv):
            out[i] = V[i]
        return
    J = A.mat[c, _M_J]
    _pin(A, c, 5, Q0, U, U, J.reshape(-1))
    _solve(A, c, J, V, out)
