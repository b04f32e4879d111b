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

from . import dynamics as _dyn
from .errors import UnknownNameError
from .jit import kernel
from .plant import LAM_ROW, accel_row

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


# Rows of an integrator workspace (:class:`Workspace`), each of B·nv floats.
_X0, _V0, _XS, _VS, _KU, _KV, _KU_IN = 0, 1, 2, 3, 4, 8, 12


@kernel
def _rk4_stage(i, A, ws, dt, vec):
    """RK4 after the stage-i rate A = fd(...) (i = 1, 2, 3): store the stage's rates and
    write the next stage's point ws[XS] = x0 + h·KU and rate ws[VS] = v0 + h·A (h = dt/2,
    dt/2, dt).  KU is the stage's velocity on a vector space (``vec``: x0 = Q0, so XS is
    the point) and ws[KU_IN] on a manifold (x0 = 0: XS is the chart coordinate U)."""
    a = A.reshape(-1)
    h = 0.5 * dt if i < 3 else dt
    ku_row = (_V0 if i == 1 else _VS) if vec else _KU_IN
    for j in range(a.size):
        ku = ws[ku_row, j]
        ws[_KU + i - 1, j], ws[_KV + i - 1, j] = ku, a[j]
        ws[_XS, j] = ws[_X0, j] + h * ku
        ws[_VS, j] = ws[_V0, j] + h * a[j]


@kernel
def _rk4_first(Q, V, A, ws, dt, vec):
    """Load the step's start (x0 = Q on a vector space, 0 on a manifold; v0 = V) into the
    workspace, then stage 1 (:func:`_rk4_stage`)."""
    q, v = Q.reshape(-1), V.reshape(-1)
    for j in range(v.size):
        ws[_X0, j] = q[j] if vec else 0.0
        ws[_V0, j] = v[j]
    _rk4_stage(1, A, ws, dt, vec)


@kernel
def _rk4_last(A, ws, dt, vec, Xn, Vn):
    """The step: Xn = x0 + dt/6 (KU1 + 2 KU2 + 2 KU3 + KU4), Vn = v0 + dt/6 (KV1 + ... + A)."""
    a, xn, vn = A.reshape(-1), Xn.reshape(-1), Vn.reshape(-1)
    ku_row = _VS if vec else _KU_IN
    h6 = dt / 6.0
    for j in range(a.size):
        xn[j] = ws[_X0, j] + h6 * (ws[_KU, j] + 2.0 * ws[_KU + 1, j] + 2.0 * ws[_KU + 2, j] + ws[ku_row, j])
        vn[j] = ws[_V0, j] + h6 * (ws[_KV, j] + 2.0 * ws[_KV + 1, j] + 2.0 * ws[_KV + 2, j] + a[j])


@kernel
def _euler_kernel(Q, V, A, dt, vec, Xn, Vn):
    """Semi-implicit Euler: Vn = V + dt·A, Xn = x0 + dt·Vn (x0 = Q on a vector space, 0 on
    a manifold)."""
    q, v, a, xn, vn = Q.reshape(-1), V.reshape(-1), A.reshape(-1), Xn.reshape(-1), Vn.reshape(-1)
    for j in range(v.size):
        vn[j] = v[j] + dt * a[j]
        xn[j] = (q[j] if vec else 0.0) + dt * vn[j]


class Workspace:
    """Preallocated arrays of a step for B states of nv rates: the stage point and rate
    as (B, nv) views (or 1-D for ``rows``: one state given as its 1-D row)."""

    def __init__(self, B: int, nv: int, rows: bool = False):
        self.ws = np.zeros((14, B * nv))
        shape = (B * nv,) if rows else (B, nv)
        self.xs, self.vs = self.ws[_XS].reshape(shape), self.ws[_VS].reshape(shape)
        self.ku_in = self.ws[_KU_IN].reshape((B, nv))




def _rk4_step(fd, chart: Chart, Q, V, inputs, dt, work: Workspace | None = None):
    """Classical RK4 on x = (U, v) in the chart around Q (module doc); the arithmetic is
    :func:`_rk4_first`, :func:`_rk4_stage`, :func:`_rk4_last`, the dynamics ``fd`` and,
    on a manifold, the chart's maps.  ``work``: a :class:`Workspace` reused between
    steps (None: one is made)."""
    u1, u2, u4 = inputs           # at t, t + dt/2 (stages 2 and 3) and t + dt
    w = work or Workspace(V.shape[0] if V.ndim == 2 else 1, V.shape[-1], V.ndim == 1)
    ws, xs, vs = w.ws, w.xs, w.vs
    if chart.vector:
        _rk4_first(Q, V, fd(Q, V, u1), ws, dt, True)
        _rk4_stage(2, fd(xs, vs, u2), ws, dt, True)
        _rk4_stage(3, fd(xs, vs, u2), ws, dt, True)
        Qn, Vn = np.empty_like(Q), np.empty_like(V)
        _rk4_last(fd(xs, vs, u4), ws, dt, True, Qn, Vn)
        return Qn, Vn
    point, rate = chart.point, chart.rate
    w.ku_in[...] = rate(Q, np.zeros_like(V), V)
    _rk4_first(V, V, fd(Q, V, u1), ws, dt, False)
    for i, u in ((2, u2), (3, u2)):
        w.ku_in[...] = rate(Q, xs, vs)
        _rk4_stage(i, fd(point(Q, xs), vs, u), ws, dt, False)
    w.ku_in[...] = rate(Q, xs, vs)
    Un, Vn = np.empty_like(V), np.empty_like(V)
    _rk4_last(fd(point(Q, xs), vs, u4), ws, dt, False, Un, Vn)
    return point(Q, Un), Vn


def _euler_step(fd, chart: Chart, Q, V, inputs, dt, work: Workspace | None = None):
    """Semi-implicit Euler: v⁺ = v + dt·a(t, q, v), q⁺ = Q ⊕ dt·v⁺ (:func:`_euler_kernel`)."""
    A = fd(Q, V, inputs[0])
    Vn = np.empty_like(V)
    if chart.vector:
        Qn = np.empty_like(Q)
        _euler_kernel(Q, V, A, dt, True, Qn, Vn)
        return Qn, Vn
    Un = np.empty_like(V)
    _euler_kernel(V, V, A, dt, False, Un, Vn)
    return chart.point(Q, Un), Vn




# ============================================================================ row kernels of the loop
# The loop's plant step for scenario b (dsmc_pin.plant.PlantArgs P, worker c), on the
# rows of P.Q, P.V, with the stage inputs P.U[s, b] and the dynamics
# dsmc_pin.plant.accel_row (the plant's forward dynamics, a lock's constraint).  The
# arithmetic is that of the kernels above (_rk4_first, _rk4_stage, _rk4_last,
# _euler_kernel), in the same order; on a floating base the chart Q0 ⊕ U of the module
# doc, with dynamics.integrate and dynamics.tangent_rate.
# Workspace rows of P.ws[c] (nv wide; _W_PT is nq wide):
_W_X0, _W_V0, _W_XS, _W_VS, _W_KU, _W_KV, _W_KIN, _W_A, _W_UN, _W_VN, _W_PT = 0, 1, 2, 3, 4, 7, 10, 11, 12, 13, 14
#: Rows of a plant workspace (dsmc_pin.plant.PlantArgs.ws).
WORK_ROWS = 15


@kernel
def _rk4_stage_row(i, A, ws, dt, vec):
    """:func:`_rk4_stage` on workspace rows: after the stage-i rate A, store the stage's
    rates and write the next stage's point XS and rate VS."""
    h = 0.5 * dt if i < 3 else dt
    ku_row = (_W_V0 if i == 1 else _W_VS) if vec else _W_KIN
    for j in range(A.shape[0]):
        ku = ws[ku_row, j]
        ws[_W_KU + i - 1, j], ws[_W_KV + i - 1, j] = ku, A[j]
        ws[_W_XS, j] = ws[_W_X0, j] + h * ku
        ws[_W_VS, j] = ws[_W_V0, j] + h * A[j]


@kernel
def _rk4_last_row(A, ws, dt, vec, Xn, Vn):
    ku_row = _W_VS if vec else _W_KIN
    h6 = dt / 6.0
    for j in range(A.shape[0]):
        Xn[j] = ws[_W_X0, j] + h6 * (ws[_W_KU, j] + 2.0 * ws[_W_KU + 1, j] + 2.0 * ws[_W_KU + 2, j] + ws[ku_row, j])
        Vn[j] = ws[_W_V0, j] + h6 * (ws[_W_KV, j] + 2.0 * ws[_W_KV + 1, j] + 2.0 * ws[_W_KV + 2, j] + A[j])


@kernel
def rk4_row(P, c, b, lock, locked, lam):
    """One classical RK4 step of scenario b (module doc; the plant stage's state rows
    P.Q[b], P.V[b], inputs P.U[:, b]); λ of the first stage into ``lam`` when locked."""
    A, ws, dt = P.A, P.ws[c], P.dt
    nv = A.nv
    Q, V = P.Q[b], P.V[b]
    a = ws[_W_A, :nv]
    scratch = P.w[c, LAM_ROW, :lock.shape[0]]
    vec = not A.floating
    if vec:
        for j in range(nv):
            ws[_W_X0, j], ws[_W_V0, j] = Q[j], V[j]
        accel_row(P, c, Q, V, P.U[0, b], lock, locked, a, lam)
        _rk4_stage_row(1, a, ws, dt, True)
        accel_row(P, c, ws[_W_XS, :nv], ws[_W_VS, :nv], P.U[1, b], lock, locked, a, scratch)
        _rk4_stage_row(2, a, ws, dt, True)
        accel_row(P, c, ws[_W_XS, :nv], ws[_W_VS, :nv], P.U[1, b], lock, locked, a, scratch)
        _rk4_stage_row(3, a, ws, dt, True)
        accel_row(P, c, ws[_W_XS, :nv], ws[_W_VS, :nv], P.U[2, b], lock, locked, a, scratch)
        _rk4_last_row(a, ws, dt, True, Q, V)
    else:
        pt = ws[_W_PT, :A.nq]
        for j in range(nv):
            ws[_W_X0, j], ws[_W_V0, j] = 0.0, V[j]
            ws[_W_UN, j] = 0.0
        _dyn.tangent_rate(A, c, Q, ws[_W_UN, :nv], V, ws[_W_KIN, :nv])
        accel_row(P, c, Q, V, P.U[0, b], lock, locked, a, lam)
        _rk4_stage_row(1, a, ws, dt, False)
        for i in range(2, 4):
            _dyn.tangent_rate(A, c, Q, ws[_W_XS, :nv], ws[_W_VS, :nv], ws[_W_KIN, :nv])
            _dyn.integrate(A, c, Q, ws[_W_XS, :nv], pt)
            accel_row(P, c, pt, ws[_W_VS, :nv], P.U[1, b], lock, locked, a, scratch)
            _rk4_stage_row(i, a, ws, dt, False)
        _dyn.tangent_rate(A, c, Q, ws[_W_XS, :nv], ws[_W_VS, :nv], ws[_W_KIN, :nv])
        _dyn.integrate(A, c, Q, ws[_W_XS, :nv], pt)
        accel_row(P, c, pt, ws[_W_VS, :nv], P.U[2, b], lock, locked, a, scratch)
        _rk4_last_row(a, ws, dt, False, ws[_W_UN, :nv], V)
        _dyn.integrate(A, c, Q, ws[_W_UN, :nv], pt)
        for j in range(A.nq):
            Q[j] = pt[j]
    if locked:
        for j in range(lock.shape[0]):
            if lock[j]:
                V[nv - lock.shape[0] + j] = 0.0


@kernel
def euler_row(P, c, b, lock, locked, lam):
    """One semi-implicit Euler step of scenario b: v⁺ = v + dt·a, q⁺ = q ⊕ dt·v⁺."""
    A, ws, dt = P.A, P.ws[c], P.dt
    nv = A.nv
    Q, V = P.Q[b], P.V[b]
    a = ws[_W_A, :nv]
    accel_row(P, c, Q, V, P.U[0, b], lock, locked, a, lam)
    if not A.floating:
        for j in range(nv):
            V[j] = V[j] + dt * a[j]
            Q[j] = Q[j] + dt * V[j]
    else:
        un = ws[_W_UN, :nv]
        for j in range(nv):
            V[j] = V[j] + dt * a[j]
            un[j] = 0.0 + dt * V[j]
        pt = ws[_W_PT, :A.nq]
        _dyn.integrate(A, c, Q, un, pt)
        for j in range(A.nq):
            Q[j] = pt[j]
    if locked:
        for j in range(lock.shape[0]):
            if lock[j]:
                V[nv - lock.shape[0] + j] = 0.0


# ============================================================================ the table
class Stepper(NamedTuple):
    """An integrator: its order, the distinct stage-time offsets and its steps.

    ``offsets(dt)`` are the stage-time offsets (s); ``row`` is the loop's plant step of
    one scenario (a kernel ``row(P, c, b, lock, locked, lam)``, see :func:`rk4_row`);
    ``step(fd, chart, Q, V, inputs, dt)`` is the same step from Python on (B, ·) arrays
    with a dynamics callable (for the arms' own utilities).
    """

    name: str
    order: int
    offsets: Callable[[float], tuple[float, ...]]
    row: Callable
    step: Callable


#: The integrators, by name: the one table the loop and the options read (a new one is
#: one entry here and its row kernel).
STEPPERS = {"rk4": Stepper("rk4", 4, lambda dt: (0.0, 0.5 * dt, dt), rk4_row, _rk4_step),
            "euler": Stepper("euler", 1, lambda dt: (0.0,), euler_row, _euler_step)}
#: Integrator names, as accepted by ``SimOptions(integrator=...)``.
INTEGRATORS = tuple(STEPPERS)


def get_stepper(name: str) -> Stepper:
    """The integrator called ``name``, or an error listing the valid names."""
    if not isinstance(name, str) or name not in STEPPERS:
        raise UnknownNameError(f"unknown integrator {name!r}; valid integrators: {sorted(STEPPERS)}")
    return STEPPERS[name]


def get_integrator(name: str) -> Stepper:
    """Alias of :func:`get_stepper` (validates an integrator name)."""
    return get_stepper(name)
