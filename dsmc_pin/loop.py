"""The closed loop's period, written once, and the two ways it is driven.

One control period of scenario b reads like the block diagram::

    t = k · T
    reference -> sensors                      head       (bus rows QD, VD, AD; QM, VM)
    controller                                CONTROL    (row TAU, its diagnostics D)
    actuators' command (saturation, rate)     command    (row USAT)
    diagnosis                                 DIAGNOSE   (the codes a controller may accommodate)
    m × [actuator lag -> faults -> transmission -> + u_d -> plant step (-> friction)]
    recorder, metrics, watch                  rest       (returns the watch's code)

Each stage is a row kernel of its own module (:mod:`~dsmc_pin.sensors`,
:mod:`~dsmc_pin.actuators`, :mod:`~dsmc_pin.faults`, :mod:`~dsmc_pin.plant`,
:mod:`~dsmc_pin.integrators`, :mod:`~dsmc_pin.recording`, :mod:`~dsmc_pin.metrics`,
:mod:`~dsmc_pin.watch`), acting on its own arguments (a NamedTuple of arrays it builds)
and on the signals of :mod:`~dsmc_pin.bus`.  The stages that vary from run to run are
named globals of the templates below, bound by :func:`~dsmc_pin.jit.bind` to the run's
choice: ``CONTROL`` (the controller's kernel), ``DIAGNOSE``, ``TRANSMIT`` (the stateful
transmission faults) and ``STEP`` (the integrator, from
:data:`~dsmc_pin.integrators.INTEGRATORS`).

Driven two ways, over blocks of periods whose pure-time signals (reference, noise,
faults, disturbance) are tabulated ahead (:class:`LoopArgs` per block):

* **compiled** (:func:`block_kernel`): every scenario runs the block's periods in one
  kernel call, the scenarios shared among worker threads (the kernels release the GIL),
  each worker on its own Pinocchio data; for a
  :class:`~dsmc_pin.controllers.base.CompiledController`;
* **from Python** (:func:`run_python_periods`): period by period, the same head, command
  and rest over all rows, with the controller's ``step`` (a user's numpy law) and a
  Python diagnosis called between them.

Both run the same row kernels in the same order, so a scenario gives the same numbers
bit for bit on either path, alone or in any batch, on any number of workers
(tests/test_loop_paths.py).  Which path, and how many workers, is decided in one place:
:func:`plan`.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np

from . import bus as S
from .actuators import ActuatorArgs, command_row, deliver_row
from .controllers.base import CompiledController, SlotDiagnostics, StepOutput
from .disturbances import DisturbanceArgs
from .errors import DimensionError, ParameterError
from .faults import FaultArgs, effect_row
from .jit import bind, kernel
from .metrics import MetricsArgs, metrics_row
from .plant import PlantArgs, friction_row, lock_impulse_row
from .recording import RecorderArgs, record_row
from .references import ReferenceArgs
from .sensors import SensorArgs, measure_row
from .watch import WatchArgs, finite_row, state_code

__all__ = ["Clock", "LoopArgs", "ControllerArgs", "Plan", "plan", "block_kernel", "run_python_periods",
           "head_rows", "checked_output"]


class Clock(NamedTuple):
    """Time steps of a run and the block's first period."""

    T: float                  # control period, s
    dt: float                 # plant step, s
    m: int                    # plant steps per period
    kb: int                   # the block's first period (row k − kb of its tables)


class LoopArgs(NamedTuple):
    """Every stage's kernel arguments for one block (the controller's apart)."""

    clock: Clock
    bus: np.ndarray           # (NSIG, B, n) the signals of the current period of each scenario
    ref: ReferenceArgs
    sens: SensorArgs
    act: ActuatorArgs
    faults: FaultArgs
    trans: Any                # the transmission stage's arguments (stateful faults), () if none
    dist: DisturbanceArgs
    plant: PlantArgs
    diag: Any                 # the diagnosis stage's arguments, () if none
    codes: np.ndarray         # (B, n) int64: decisions a controller accommodates
    fdi: np.ndarray           # (B, n) int64: the diagnosis's classification (recorded)
    rec: RecorderArgs
    met: MetricsArgs
    watch: WatchArgs
    park: np.ndarray          # (2, B, n) the first measurement (what a retired row shows a Python controller)
    scratch: np.ndarray       # (C, 3, n) per worker: held torque, u_f, λ
    workers: int              # C


class ControllerArgs(NamedTuple):
    """A compiled controller's kernel arguments: constants, state, diagnostics, dynamics."""

    P: Any
    S: Any
    D: np.ndarray
    dyn: Any


# The stages a template below names, bound per run by jit.bind (these placeholders are
# what the module itself holds; the templates are never compiled unbound).
CONTROL: Any = None
DIAGNOSE: Any = None
TRANSMIT: Any = None
STEP: Any = None
REST: Any = None
PERIOD: Any = None
RETIRE: Any = None


# ---------------------------------------------------------------------------- the period's stages
@kernel
def head(b, k, kk, L):
    """Reference and sensors of period k for scenario b; 1 if the sensors produced a
    non-finite value (the watch's code), else 0."""
    bus, P = L.bus, L.plant
    n = bus.shape[2]
    nq, nv = P.Q.shape[1], P.V.shape[1]
    for i in range(n):
        bus[S.Q, b, i], bus[S.V, b, i] = P.Q[b, nq - n + i], P.V[b, nv - n + i]
        bus[S.QD, b, i], bus[S.VD, b, i], bus[S.AD, b, i] = L.ref.q[kk, b, i], L.ref.v[kk, b, i], L.ref.a[kk, b, i]
        bus[S.DIST, b, i] = L.dist.at_period[kk, b, i]
    if L.rec.base.size:                      # the floating base's pose and twist at the period's start
        for j in range(13):
            L.rec.start[b, j] = P.Q[b, j] if j < 7 else P.V[b, j - 7]
    measure_row(b, k, kk, L.sens, bus)
    if not (finite_row(bus[S.QM, b]) and finite_row(bus[S.VM, b])):
        return 1
    return 0


@kernel
def check_control(b, bus, D):
    """2 for a non-finite command, 8 for non-finite diagnostics, else 0."""
    if not finite_row(bus[S.TAU, b]):
        return 2
    for s in range(D.shape[0]):
        if not finite_row(D[s, b]):
            return 8
    return 0


@kernel
def no_diagnosis(b, c, t, G, D, bus, codes):
    """The diagnosis stage of a run without one."""
    return


@kernel
def no_transmission(b, c, jj, X, u, P):
    """The transmission stage of a run without stateful transmission faults: u as it is."""
    return


def _rest(b, c, k, kk, L, D):
    """Period k of scenario b after the command: m plant steps (actuator lag, faults,
    transmission, disturbance, the integrator ``STEP``, friction), then recorder, metrics
    and the watch; returns the watch's code (0: carry on)."""
    bus, P, F = L.bus, L.plant, L.faults
    m = L.clock.m
    n = bus.shape[2]
    held, uf, lam = L.scratch[c, 0], L.scratch[c, 1], L.scratch[c, 2]
    for j in range(m):
        jj = kk * m + j
        deliver_row(b, L.act, bus, held)
        effect_row(b, jj, F, held, uf)
        TRANSMIT(b, c, jj, L.trans, uf, P)
        if not finite_row(uf):
            return 3
        for s in range(P.U.shape[0]):
            for i in range(n):
                P.U[s, b, i] = uf[i] + L.dist.at_stage[s, jj, b, i] if L.dist.any else uf[i]
            if not finite_row(P.U[s, b]):
                return 7
        locked = False
        lock = F.locked[jj if F.has_lock else 0, b]
        if F.has_lock:
            for i in range(n):
                if lock[i]:
                    locked = True
        for i in range(n):
            lam[i] = 0.0
        if locked:
            lock_impulse_row(P, c, b, lock)
        STEP(P, c, b, lock, locked, lam)
        if P.friction:
            friction_row(P, c, b, lock)
        if j == 0:
            for i in range(n):
                bus[S.UAPP, b, i] = uf[i]
                bus[S.KTRUE, b, i] = F.gain[jj if F.any else 0, b, i]
                bus[S.LOCK, b, i] = lam[i]
    record_row(b, k, kk * m, L.rec, bus, D, L.fdi, F.flags, F.first)
    metrics_row(b, kk, k * L.clock.T, L.met, bus, D)
    return state_code(L.watch, P.Q[b], P.V[b], n)


def _period(b, c, k, L, C):
    """One control period of scenario b on worker c (the module doc's diagram); the
    watch's code (0: carry on)."""
    kk = k - L.clock.kb
    code = head(b, k, kk, L)
    if code:
        return code
    CONTROL(b, c, k * L.clock.T, C.P, C.S, C.D, L.bus, L.codes, C.dyn)
    code = check_control(b, L.bus, C.D)
    if code:
        return code
    command_row(b, L.act, L.bus)
    DIAGNOSE(b, c, k * L.clock.T, L.diag, C.D, L.bus, L.codes)
    return REST(b, c, k, kk, L, C.D)


def _block(k0, k1, L, C, c, lo, hi):
    """Periods [k0, k1) of the live scenarios lo..hi − 1, on worker c (the engine runs
    one call per worker, each in its own thread: the kernel releases the GIL)."""
    W = L.watch
    for b in range(lo, hi):
        if not W.live[b]:
            continue
        for k in range(k0, k1):
            code = PERIOD(b, c, k, L, C)
            if code:
                RETIRE(W, b, code, k)
                break


# ---------------------------------------------------------------------------- rows, for the Python path
@kernel
def _head_rows(k, L):
    W = L.watch
    for b in range(L.bus.shape[1]):
        if W.live[b]:
            code = head(b, k, k - L.clock.kb, L)
            if code:
                _retire_k(W, b, code, k)
        else:                                   # a retired row shows a Python controller its first measurement
            for i in range(L.bus.shape[2]):
                L.bus[S.QM, b, i], L.bus[S.VM, b, i] = L.park[0, b, i], L.park[1, b, i]


@kernel
def _retire_k(W, b, code, k):
    W.live[b] = False
    W.code[b] = code
    W.period[b] = k


@kernel
def _check_command_rows(k, L, D):
    """After the controller, for every live row: the boundary check, then the command."""
    W = L.watch
    for b in range(L.bus.shape[1]):
        if W.live[b]:
            code = check_control(b, L.bus, D)
            if code:
                _retire_k(W, b, code, k)
            else:
                command_row(b, L.act, L.bus)


def _rest_rows(k, L, D):
    W = L.watch
    for b in range(L.bus.shape[1]):
        if W.live[b]:
            code = REST(b, 0, k, k - L.clock.kb, L, D)
            if code:
                RETIRE(W, b, code, k)


# ---------------------------------------------------------------------------- binding
_NAME = re.compile(r"[^A-Za-z0-9_]")


def _tag(*parts: Any) -> str:
    """A short identifier of a choice of stages (a cache entry's name)."""
    text = "|".join(f"{getattr(p, '__module__', '')}.{getattr(p, '__qualname__', p)}" for p in parts)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def _label(obj: Any) -> str:
    return _NAME.sub("_", getattr(obj, "__name__", str(obj)))[:24]


_BOUND: dict[tuple, Any] = {}


def _rest_kernel(step, transmit):
    key = ("rest", step, transmit)
    if key not in _BOUND:
        t = _tag(step, transmit)
        rest = bind(_rest, f"rest_{_label(step)}_{t}", inline=True, STEP=step, TRANSMIT=transmit)
        _BOUND[key] = (rest, bind(_rest_rows, f"rest_rows_{_label(step)}_{t}", REST=rest, RETIRE=_retire_k))
    return _BOUND[key]


def block_kernel(controller_cls: type[CompiledController], step, diagnose, transmit):
    """The compiled loop of a block (:func:`_block`) for this choice of stages."""
    key = ("block", controller_cls, step, diagnose, transmit)
    if key not in _BOUND:
        rest, _ = _rest_kernel(step, transmit)
        t = _tag(controller_cls, step, diagnose, transmit)
        period = bind(_period, f"period_{_label(controller_cls)}_{t}", inline=True, CONTROL=controller_cls.kernel,
                      DIAGNOSE=diagnose, REST=rest)
        _BOUND[key] = bind(_block, f"block_{_label(controller_cls)}_{t}", PERIOD=period, RETIRE=_retire_k)
    return _BOUND[key]


# ---------------------------------------------------------------------------- the plan
class Plan(NamedTuple):
    """How a run is driven (decided once, by :func:`plan`)."""

    compiled: bool            # the whole period in the compiled block kernel
    workers: int              # C: threads, each with its Pinocchio data (and scratch)


#: ``DSMC_PIN_LOOP=python`` drives every run from Python (the same kernels; for tests and
#: debugging: tests/test_loop_paths.py compares the two drivers).
LOOP_ENV = "DSMC_PIN_LOOP"


def plan(controller, B: int, threads: int, python_diagnosis: bool, native: bool) -> Plan:
    """The one decision of how a run is driven: compiled when the controller is a
    :class:`~dsmc_pin.controllers.base.CompiledController` and no stage runs in Python
    (unless ``DSMC_PIN_LOOP=python``); then on up to ``threads`` threads (each a share of
    the scenarios, at least two each) when Pinocchio is reached through the native bridge
    (without it every call takes the GIL).  A run driven from Python runs on one."""
    forced = os.environ.get(LOOP_ENV, "auto").strip().lower()
    if forced not in ("auto", "python"):
        raise ParameterError(f"{LOOP_ENV} must be 'auto' or 'python', got {forced!r}")
    # a subclass with its own Python ``step`` runs that step (from Python)
    compiled = isinstance(controller, CompiledController) and type(controller).step is CompiledController.step \
        and not python_diagnosis and forced == "auto"
    workers = max(1, min(threads, B // 2)) if compiled and native else 1
    return Plan(compiled, workers)


# ---------------------------------------------------------------------------- the Python-driven periods
_F64 = np.dtype(np.float64)
_DIAG_TYPES = (dict, SlotDiagnostics)


def checked_output(controller, out, shape) -> StepOutput:
    """A Python controller's output at the boundary: a StepOutput whose torque is a
    (B, n) array of real numbers (returned as float64), else a named error."""
    tau = out[0] if out.__class__ is StepOutput else None
    if tau is not None and tau.__class__ is np.ndarray and tau.shape == shape and tau.dtype is _F64 \
            and out[2].__class__ in _DIAG_TYPES:
        return out
    if not isinstance(out, tuple) or len(out) != 3 or not isinstance(out[2], Mapping):
        raise DimensionError(f"controller {controller.name!r}: step() must return StepOutput(tau, state, "
                             f"diagnostics dict), got {type(out).__name__}"
                             f"{' of length ' + str(len(out)) if isinstance(out, tuple) else ''}")
    tau = out[0]
    B, n = shape
    if not isinstance(tau, np.ndarray) or tau.shape != (B, n):
        got = getattr(tau, "shape", type(tau).__name__)
        raise DimensionError(f"controller {controller.name!r} returned a torque of shape {got}; "
                             f"it must return shape (B, n) = ({B}, {n}), one row per scenario, even for one run")
    if tau.dtype.kind not in "fiu" or tau.dtype.itemsize > 8:
        raise DimensionError(f"controller {controller.name!r} returned a torque of dtype {tau.dtype}; it must "
                             "be real numbers (float64, or an integer or float type converted to it)")
    for name, x in out[2].items():
        if np.shape(x) != (B, n):
            raise DimensionError(f"controller {controller.name!r}: diagnostics {name!r} has shape {np.shape(x)}; "
                                 f"every diagnostic must be (B, n) = ({B}, {n})")
    return StepOutput(tau if tau.dtype is _F64 else tau.astype(np.float64), out[1], out[2])


def head_rows(k: int, L: LoopArgs) -> None:
    """Reference and sensors of period k for every live row (Python path; also the first
    measurement before a controller is bound)."""
    _head_rows(k, L)


def run_python_periods(k0: int, k1: int, L: LoopArgs, step: Callable, rest_rows, diagnose: Callable | None,
                       D: np.ndarray) -> None:
    """Periods [k0, k1) driven from Python: for each, :func:`head` on every row, the
    controller's ``step`` (a callable (k, t, bus) writing bus row TAU and the
    diagnostics D), the command, the Python diagnosis ``diagnose(k, t)`` if any, and
    :func:`_rest` on every row."""
    T = L.clock.T
    for k in range(k0, k1):
        t = k * T
        _head_rows(k, L)
        step(k, t, L.bus)
        _check_command_rows(k, L, D)
        if diagnose is not None:
            diagnose(k, t)
        rest_rows(k, L, D)
        if not L.watch.live.any():
            return


def rest_rows_kernel(step, transmit):
    """The :func:`_rest` of every live row, for the Python path."""
    return _rest_kernel(step, transmit)[1]
