"""The fixed-step closed loop: one scenario (:func:`simulate`) or many in lockstep
(:func:`simulate_batch`), by one plain loop over the stages of a control system::

    reference -> sensors -> controller -> actuators (limits, lag) -> faults -> + u_d -> plant

Every stage works on (B, n) arrays (B = 1 for one scenario) and is written once:

* reference (:mod:`~dsmc_pin.references`), disturbance (:mod:`~dsmc_pin.disturbances`),
  sensor noise and faults (:mod:`~dsmc_pin.faults`) are pure functions of time, so they
  are tabulated for a block of control periods before the block runs;
* sensors (:mod:`~dsmc_pin.sensors`): quantisation, noise, bias, latency, velocity;
* the controller runs once per control period ``control_dt`` at t = k · control_dt from
  what the sensors output, and its command is held for the period;
* actuators (:mod:`~dsmc_pin.actuators`): saturation and rate limit once per period, the
  lag once per plant step; then the faults act on what the actuator delivers, then the
  disturbance is added at the integrator's stage times;
* the plant (:mod:`~dsmc_pin.plant`) is integrated with step ``dt`` (``"rk4"`` or
  semi-implicit ``"euler"``), an integer number of steps per control period.

Time is always ``k · dt`` or ``k · control_dt``, never an accumulated sum.  A scenario
whose state turns non-finite or leaves the bounds (|q| <= q_max, |q̇| <= v_max), or whose
sensor or actuator stage produces non-finite values, is retired at that period with an
explicit reason; the others carry on.  A controller that returns the wrong shape is a
programming error and raises :class:`~dsmc_pin.errors.DimensionError` naming it.
Nothing is drawn or slept inside the loop: plot and replay the returned
:class:`~dsmc_pin.results.SimulationResult`.

One scenario of a frictionless fixed-base arm, with the native bridge on
(:mod:`dsmc_pin.native`), takes two shortcuts that change no number: the faults' effect
and the plant step are one kernel calling Pinocchio's ABA directly, and with the DSMC
and no diagnosis whole blocks of periods run in one compiled loop over the same stage
kernels (:mod:`dsmc_pin.compiled_loop`).
"""

from __future__ import annotations

import dataclasses
import functools
import time as _time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from . import native
from .actuators import ActuatorBank, Actuators, ActuatorState
from .controllers.base import Controller, ControllerParams, SlotDiagnostics, StepOutput
from .disturbances import NoDisturbance, disturbance_table, stack_disturbances
from .errors import DimensionError, ParameterError, SimulationDiverged
from .faults import Fault, FaultBank, fault_effect
from .integrators import _euler_native, _rk4_native, get_stepper
from .jit import kernel
from .metrics import MetricsAccumulator, MetricsConfig
from .plant import Plant
from .recording import Recorder
from .references import reference_table, stack_references
from .results import SimulationResult
from .sensors import SensorBank, Sensors, SensorState

__all__ = ["SimOptions", "Case", "CaseOutcome", "simulate", "simulate_batch", "prepare_cases",
           "MAX_PLANT_STEPS", "MAX_RECORD_BYTES"]

#: Largest run accepted, in plant steps (at ~20 µs per step this is over 5 hours).
MAX_PLANT_STEPS = 10 ** 9
#: Largest recorded history accepted, bytes (refused before the run starts).
MAX_RECORD_BYTES = 8 * 2 ** 30
#: Floats of tabulated signals per block of control periods (2**20 floats = 8 MiB).
_TABLE_BUDGET = 1 << 20
#: The default metrics settings of :func:`simulate` (a frozen dataclass, shared).
_DEFAULT_METRICS = MetricsConfig()


def _number(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v) \
            or v <= 0:
        raise ParameterError(f"{name} must be a finite number > 0, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class SimOptions:
    """Time steps and bounds of a run.

    duration : s, > 0.   dt : plant step, s, > 0.
    control_dt : controller period, s (default dt); must be an integer multiple of dt.
    integrator : ``"rk4"`` or ``"euler"`` (semi-implicit).
    record_every : record one sample per this many control periods (0: record nothing,
        the result then holds no samples but its metrics).
    q_max, v_max : divergence bounds on |q| (rad) and |q̇| (rad/s) of the arm joints.
    """

    duration: float
    dt: float = 1e-3
    control_dt: float | None = None
    integrator: str = "rk4"
    record_every: int = 1
    q_max: float = 1e3
    v_max: float = 1e4
    metrics: MetricsConfig = field(default_factory=MetricsConfig)

    def __post_init__(self):
        for name in ("duration", "dt", "q_max", "v_max"):
            _number(name, getattr(self, name))
        cdt = _number("control_dt", self.dt if self.control_dt is None else self.control_dt)
        ratio = cdt / self.dt
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ParameterError(f"control_dt ({cdt!r} s) must be an integer multiple of dt ({self.dt!r} s); "
                                 f"their ratio is {ratio!r}")
        object.__setattr__(self, "control_dt", cdt)
        get_stepper(self.integrator)
        if isinstance(self.record_every, bool) or not isinstance(self.record_every, (int, np.integer)) \
                or self.record_every < 0:
            raise ParameterError(f"record_every must be an integer >= 0, got {self.record_every!r}")
        if cdt > self.duration:
            raise ParameterError(f"control_dt ({cdt} s) is longer than the run ({self.duration} s)")
        steps = self.duration / self.dt
        if steps > MAX_PLANT_STEPS:
            raise ParameterError(f"duration / dt = {steps:.3g} plant steps; at most {MAX_PLANT_STEPS:.0e} are "
                                 f"accepted (about {steps * 2e-5 / 3600:.3g} h of computing at 20 µs per step)")
        periods = self.duration / cdt
        if abs(periods - round(periods)) > 1e-9 * max(1.0, periods):
            raise ParameterError(f"duration ({self.duration!r} s) must be an integer multiple of the control "
                                 f"period ({cdt!r} s); their ratio is {periods!r}")
        if not isinstance(self.metrics, MetricsConfig):
            raise ParameterError(f"metrics must be a MetricsConfig, got {type(self.metrics).__name__}")

    @property
    def substeps(self) -> int:
        assert self.control_dt is not None          # set by __post_init__
        return int(round(self.control_dt / self.dt))

    @property
    def periods(self) -> int:
        """Number of control periods: the run covers [0, periods · control_dt)."""
        assert self.control_dt is not None          # set by __post_init__
        return int(round(self.duration / self.control_dt))

    def record_bytes(self, n: int, recorded: int, n_diag: int = 6) -> int:
        """Bytes of the recorded histories of ``recorded`` scenarios of n joints."""
        if not self.record_every or not recorded:
            return 0
        samples = -(-self.periods // self.record_every)
        return samples * recorded * n * (11 + n_diag) * 8


@dataclass
class Case:
    """One scenario's inputs to the engine.

    ``sensors`` and ``actuators`` default to ideal; ``sensor_noise`` is the older name
    for white-noise-only sensors (``Sensors(q_std=..., v_std=..., seed=...)``).
    ``diagnosis`` (a :class:`~dsmc_pin.diagnosis.DiagnosisParams`) adds the fault
    diagnosis stage after the controller; with ``accommodate`` a controller that has an
    ``accommodate(state, codes)`` method is reconfigured on its decisions.
    """

    controller: Controller
    reference: object
    q0: np.ndarray
    v0: np.ndarray | None = None
    faults: Sequence[Fault] = ()
    disturbance: object | None = None
    sensor_noise: Sensors | None = None
    record: bool = True
    meta: dict = field(default_factory=dict)
    sensors: Sensors | None = None
    actuators: Actuators | None = None
    diagnosis: object | None = None      # a dsmc_pin.diagnosis.DiagnosisParams: run the diagnosis stage
    accommodate: bool = True             # let the controller reconfigure on a diagnosis (if it can)


@dataclass
class CaseOutcome:
    """What the engine returns per scenario."""

    metrics: dict
    diverged: bool
    diverged_time: float | None
    diverged_reason: str | None
    result: SimulationResult | None


def simulate(plant, controller: Controller, reference, q0, v0=None, *, faults: Sequence[Fault] = (),
             disturbance=None, sensors: Sensors | None = None, actuators: Actuators | None = None,
             sensor_noise: Sensors | None = None, duration: float = 10.0, dt: float = 1e-3,
             control_dt: float | None = None, integrator: str = "rk4", record_every: int = 1,
             q_max: float = 1e3, v_max: float = 1e4, metrics: MetricsConfig = _DEFAULT_METRICS,
             raise_on_divergence: bool = False, meta: dict | None = None,
             progress: Callable[[int, int], None] | None = None, diagnosis=None,
             accommodate: bool = True) -> SimulationResult:
    """Simulate one scenario and return its recorded result.

    ``plant`` is the :class:`~dsmc_pin.arm.Arm` that is integrated; ``controller`` may
    hold a different arm (model mismatch).  A diverging run returns a result with
    ``diverged=True`` and the time and reason in ``meta`` (samples up to the last
    finite state), or raises :class:`SimulationDiverged` if ``raise_on_divergence``.
    ``progress(k, N)`` is called every 1000 control periods and at the end.
    """
    opts = SimOptions(duration=duration, dt=dt, control_dt=control_dt, integrator=integrator,
                      record_every=record_every, q_max=q_max, v_max=v_max, metrics=metrics)
    case = Case(controller, reference, q0, v0, faults, disturbance, sensor_noise, True, dict(meta or {}),
                sensors=sensors, actuators=actuators, diagnosis=diagnosis, accommodate=accommodate)
    out = simulate_batch(plant, [case], opts, progress=progress)[0]
    if out.diverged and raise_on_divergence:
        assert out.diverged_time is not None and out.diverged_reason is not None   # set when diverged
        raise SimulationDiverged(out.diverged_time, out.diverged_reason)
    assert out.result is not None
    return out.result


def prepare_cases(plant, cases: Sequence[Case], opts: SimOptions) -> list[Case]:
    """Validate and complete the cases in place (shapes, faults resolved to joint
    indices, sensors and actuators resolved against the plant, controllers told the
    actuator limits); raises a :class:`~dsmc_pin.errors.DsmcError` naming the problem."""
    n = plant.n
    if not cases:
        raise ParameterError("simulate_batch needs at least one scenario")
    ctrl_type = type(cases[0].controller)
    for i, c in enumerate(cases):
        where = f"scenario {i}: " if len(cases) > 1 else ""
        _prepare_case(plant, c, opts, where, ctrl_type, cases[0])
    arms = {id(c.controller.arm) for c in cases}
    if len(arms) != 1 or len({type(c.controller) for c in cases}) != 1:
        raise ParameterError("a batch must share one controller type and one controller arm")
    need = opts.record_bytes(n, sum(1 for c in cases if c.record))
    if need > MAX_RECORD_BYTES:
        raise ParameterError(f"recording this run needs about {need / 2 ** 30:.3g} GiB (> "
                             f"{MAX_RECORD_BYTES / 2 ** 30:.0f} GiB); raise record_every or set it to 0")
    return list(cases)


def _check_sensors(sensors, n: int, opts: SimOptions, where: str) -> None:
    if not isinstance(sensors, Sensors):
        raise ParameterError(f"{where}sensors must be a dsmc_pin.sensors.Sensors, got {type(sensors).__name__}")
    if sensors.n not in (None, n):
        raise DimensionError(f"{where}sensor model has {sensors.n} joints, plant has {n}")
    if sensors.latency >= opts.periods:
        raise ParameterError(f"{where}sensors.latency = {sensors.latency} periods is not shorter than the "
                             f"run ({opts.periods} control periods)")


def _prepare_case(plant, c: Case, opts: SimOptions, where: str, ctrl_type: type, first: Case) -> None:
    """Validate and complete one case in place (see :func:`prepare_cases`); ``where``
    prefixes the messages, ``ctrl_type`` and ``first`` (the batch's first case) give the
    controller type and arm every case must share."""
    n = plant.n
    if not isinstance(c.controller, Controller):
        raise ParameterError(f"{where}controller must be a dsmc_pin Controller, got {type(c.controller).__name__}")
    if type(c.controller) is not ctrl_type or c.controller.arm is not first.controller.arm:
        raise ParameterError(f"{where}a batch must share one controller type and one controller arm")
    if c.controller.n != n:
        raise DimensionError(f"{where}controller arm has {c.controller.n} joints, plant has {n}")
    c.q0, c.v0 = _case_initial_state(c, n, where)
    ref_n = getattr(c.reference, "n", n)
    if ref_n != n:
        raise DimensionError(f"{where}reference has {ref_n} joints, plant has {n}")
    if c.disturbance is None:
        c.disturbance = NoDisturbance(n)
    dist_n = getattr(c.disturbance, "n", n)
    if dist_n != n:
        raise DimensionError(f"{where}disturbance has {dist_n} joints, plant has {n}")
    if c.sensor_noise is not None:
        if c.sensors is not None:
            raise ParameterError(f"{where}give sensors or sensor_noise, not both")
        c.sensors, c.sensor_noise = c.sensor_noise, None
    if c.sensors is not None:
        _check_sensors(c.sensors, n, opts, where)
    if c.actuators is not None:
        if not isinstance(c.actuators, Actuators):
            raise ParameterError(f"{where}actuators must be a dsmc_pin.actuators.Actuators, "
                                 f"got {type(c.actuators).__name__}")
        c.actuators = c.actuators.resolve(plant.effort_limits)
    c.controller = _told_hardware(c.controller, c.sensors, c.actuators)
    if c.diagnosis is not None:
        c.diagnosis = _diagnosis_for(c.diagnosis, c.controller)
    c.faults = _resolved_faults(plant, c.faults, opts, where)


def _case_initial_state(c: Case, n: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The case's q0 and v0 (zeros if None) as finite float arrays (n,)."""
    try:
        q0 = np.asarray(c.q0, dtype=float)
        v0 = np.zeros(n) if c.v0 is None else np.asarray(c.v0, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}q0 and v0 must be {n} numbers each, got {c.q0!r}, {c.v0!r}") from None
    for name, x in (("q0", q0), ("v0", v0)):
        if x.shape != (n,):
            raise DimensionError(f"{where}{name} must have shape ({n},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise DimensionError(f"{where}{name} must be finite, got {x.tolist()}")
    return q0, v0


def _resolved_faults(plant, faults: Sequence[Fault], opts: SimOptions, where: str) -> list[Fault]:
    """The faults with joint names resolved to indices, each starting inside the run."""
    resolved = []
    for f in faults:
        if not isinstance(f, Fault):
            raise ParameterError(f"{where}faults must be dsmc_pin Fault objects, got {type(f).__name__}")
        f = f.resolve(plant.joint_names)
        if f.onset >= opts.duration:
            raise ParameterError(f"{where}fault onset {f.onset} s is outside the run [0, {opts.duration}) s")
        resolved.append(f)
    return resolved


def _told_hardware(controller: Controller, sensors: Sensors | None, act: Actuators | None) -> Controller:
    """The controller, told what a control engineer reads off the datasheets.

    A controller whose parameters have these fields, left at their "unknown" defaults,
    gets them from the stages: ``u_max`` (inf) from the actuator limit; ``q_noise`` and
    ``v_noise`` (both 0) from the sensors' noise and quantisation (q: √(σ_q² + Δ²/12);
    q̇: σ_v for a measured velocity, inf for one differentiated from the positions);
    ``latency`` (0) from the sensors' latency.  Never the faults or the disturbance.
    """
    params = controller.params
    changes: dict = {}
    if act is not None and act.limit is not None and hasattr(params, "u_max") \
            and not np.all(np.isfinite(np.asarray(params.u_max, dtype=float))):
        changes["u_max"] = np.asarray(act.limit, dtype=float)
    if sensors is not None and not sensors.ideal:
        if hasattr(params, "q_noise") and hasattr(params, "v_noise") \
                and not np.any(np.asarray(params.q_noise)) and not np.any(np.asarray(params.v_noise)):
            step2 = 0.0 if sensors.counts_per_rev is None else (2.0 * np.pi / np.asarray(sensors.counts_per_rev)) ** 2
            q_noise = np.sqrt(np.asarray(sensors.q_std) ** 2 + step2 / 12.0)
            if sensors.velocity == "differentiated":
                v_noise = np.inf
            else:
                v_noise = np.maximum(np.asarray(sensors.v_std, dtype=float), 1e-9)
            if np.any(q_noise > 0) or np.any(np.asarray(sensors.v_std) > 0):
                changes["q_noise"] = np.maximum(q_noise, 1e-9)
                changes["v_noise"] = v_noise
        if hasattr(params, "latency") and not np.any(np.asarray(params.latency)) and sensors.latency > 0:
            changes["latency"] = float(sensors.latency)
    if not changes:
        return controller
    return type(controller)(controller.arm, dataclasses.replace(params, **changes))


def _diagnosis_for(params, controller):
    """The diagnosis parameters with the controller's observer gain and latency (the
    diagnosis reads the controller's residual, so it must use the same filter)."""
    from .diagnosis import DiagnosisParams

    if not isinstance(params, DiagnosisParams):
        raise ParameterError(f"diagnosis must be a dsmc_pin.diagnosis.DiagnosisParams, got {type(params).__name__}")
    cp = controller.params
    changes: dict = {}
    if hasattr(cp, "observer_gain") and cp.observer_gain != params.observer_gain:
        changes["observer_gain"] = float(cp.observer_gain)
    if hasattr(cp, "latency"):
        lat = int(np.max(np.asarray(cp.latency)))
        if lat != params.latency:
            changes["latency"] = lat
    return dataclasses.replace(params, **changes) if changes else params


def _validate_cases(plant, cases: Sequence[Case], opts: SimOptions) -> list[Case]:
    """Deprecated name of :func:`prepare_cases`."""
    return prepare_cases(plant, cases, opts)


class _Tables:
    """The pure-time signals of one block of control periods [k0, k1)."""

    def __init__(self, k0, k1, reference, disturbance, sensors: SensorBank, bank: FaultBank,
                 offsets, Tc, dt, m, B):
        tk = np.arange(k0, k1) * Tc                      # k · Tc, as in the loop
        ref = reference_table(reference, tk)
        self.ref = tuple(np.broadcast_to(x[:, None] if x.ndim == 2 else x, (k1 - k0, B, x.shape[-1])) for x in ref)
        self.noise = sensors.noise_table(k0, k1)
        tj = np.arange(k0 * m, k1 * m) * dt              # (k · m + j) · dt
        self.faults = None if bank.empty else bank.table(tj)
        if type(disturbance) is NoDisturbance:          # nothing to add at the stage times
            self.dist = None
            self.dist_k = np.zeros((k1 - k0, B, disturbance.n))
        else:
            self.dist = [_batch(disturbance_table(disturbance, tj if off == 0.0 else tj + off), B) for off in offsets]
            self.dist_k = self.dist[0][::m] if offsets[0] == 0.0 else _batch(disturbance_table(disturbance, tk), B)
        self.k0 = k0
        # What _plant_inputs reads: the faults' effect tables (an empty one without faults)
        # and one disturbance table per stage offset.
        f = self.faults
        self.locked = None if f is None else f.locked
        #: The first period of the block in which a joint is locked (None: none is).
        self.first_locked: int | None = None
        if self.locked is not None:
            hit = np.flatnonzero(self.locked.reshape(self.locked.shape[0], -1).any(axis=1))
            self.first_locked = None if not hit.size else k0 + int(hit[0]) // m
        self.effect = (np.ones((0, B, 1)), np.zeros((0, B, 1)), None, np.zeros((0, B, 1))) if f is None else \
            (f.gain, f.bias, f.stuck, f.stuck_torque)
        d = self.dist if self.dist is not None else [np.zeros((1, B, 1))]
        self.dist3 = (d[0], d[min(1, len(d) - 1)], d[min(2, len(d) - 1)])
        self.n_dist = 0 if self.dist is None else len(d)


@kernel
def _plant_inputs(jj, u, gain, bias, stuck, stuck_torque, d0, d1, d2, n_dist, u_f, U):
    """The plant's input torques of step jj of the block: u_f = the faults' effect on the
    actuator torque u (:func:`~dsmc_pin.faults.fault_effect`; no table rows: no faults)
    and U[s] = u_f + u_d at the step's stage offset s (d_s: the disturbance tables)."""
    B, n = u.shape
    if gain.shape[0]:
        e = fault_effect(gain, bias, stuck, stuck_torque, jj, u)
        for b in range(B):
            for i in range(n):
                u_f[b, i] = e[b, i]
    else:
        for b in range(B):
            for i in range(n):
                u_f[b, i] = u[b, i]
    for s in range(U.shape[0]):
        d = d0 if s == 0 else (d1 if s == 1 else d2)
        for b in range(B):
            for i in range(n):
                U[s, b, i] = u_f[b, i] + d[jj, b, i] if s < n_dist else u_f[b, i]


@kernel
def _plant_step_native(jj, u, gain, bias, stuck, stuck_torque, d0, d1, d2, n_dist, u_f, U, stepper, model, data,
                       Q, V, ws, dt, A, Qn, Vn):
    """:func:`_plant_inputs` then the plant's step through the native bridge (``stepper``
    0: RK4, 1: semi-implicit Euler; :mod:`dsmc_pin.integrators`), in one call: what one
    plant step of one scenario on a fixed base costs, without Python in between."""
    _plant_inputs(jj, u, gain, bias, stuck, stuck_torque, d0, d1, d2, n_dist, u_f, U)
    if stepper == 0:
        _rk4_native(model, data, Q, V, U, ws, dt, A, Qn, Vn)
    else:
        _euler_native(model, data, Q, V, U, ws, dt, A, Qn, Vn)


def _batch(x: np.ndarray, B: int) -> np.ndarray:
    """A table (K, n) or (K, B, n) as (K, B, n) (a view)."""
    return np.broadcast_to(x[:, None] if x.ndim == 2 else x, (x.shape[0], B, x.shape[-1]))


def _caused_by_interrupt(exc: BaseException) -> bool:
    seen = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _interrupt_is_interrupt(fn):
    """A Ctrl-C that lands while a compiled kernel boxes its result reaches Python as
    numba's SystemError ("returned a result with an exception set") with the
    KeyboardInterrupt as its cause: re-raise it as the KeyboardInterrupt it is (the CLI
    and the campaigns treat an interrupt as one)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SystemError as e:
            if _caused_by_interrupt(e):
                raise KeyboardInterrupt from e
            raise
    return wrapper


@_interrupt_is_interrupt
def simulate_batch(plant, cases: Sequence[Case], opts: SimOptions, threads: int | None = None,
                   progress: Callable[[int, int], None] | None = None) -> list[CaseOutcome]:
    """Simulate B scenarios of one plant arm in lockstep (see the module doc).

    All cases share the controller type and controller arm; gains, references, faults,
    disturbances, sensors, actuators and initial states may differ.  Dynamics of the
    whole batch go through Pinocchio's OpenMP routines on ``threads`` threads (all cores
    by default, or ``DSMC_PIN_THREADS``), the controllers' inverse dynamics included.
    Scenarios with ``record=False`` keep only their metrics.
    """
    cases = prepare_cases(plant, list(cases), opts)
    t_wall = _time.perf_counter()
    B, n = len(cases), plant.n
    Tc, dt, m, N = opts.control_dt, opts.dt, opts.substeps, opts.periods
    assert Tc is not None                                   # set by SimOptions.__post_init__

    c0 = cases[0].controller
    params = ControllerParams.stack([c.controller.params for c in cases])
    controller = c0 if params is c0.params else type(c0)(c0.arm, params)
    reference = stack_references([c.reference for c in cases])
    disturbance = stack_disturbances([c.disturbance for c in cases])
    sensors = SensorBank([c.sensors for c in cases], n, Tc)
    actuators = ActuatorBank([c.actuators for c in cases], n, Tc, dt)
    bank = FaultBank([c.faults for c in cases], n, horizon=opts.duration)
    pl = Plant(plant, opts.integrator, dt, B, threads)
    metrics = MetricsAccumulator(B, n, [c.faults for c in cases], Tc, opts.metrics,
                                 final_from=max(0.0, N * Tc - 1.0))
    rec_idx = [b for b, c in enumerate(cases) if c.record] if opts.record_every else []
    rec = Recorder(rec_idx, N, opts.record_every, n, len(bank.flat), B, base=pl.floating)

    q0 = np.stack([c.q0 for c in cases])
    Q, V = pl.initial_state(q0, np.stack(cast("list[np.ndarray]", [c.v0 for c in cases])))  # set by prepare_cases
    Q_park, V_park = Q.copy(), V.copy()
    active = np.ones(B, dtype=bool)
    div_time = np.full(B, np.nan)
    div_reason: list[str | None] = [None] * B
    k_hat_key = "k_hat" if "k_hat" in controller.estimate_keys else None
    codes_buf = np.zeros(B, dtype=np.int64)

    per_period = B * n * (3 + 2 + m * (4 + len(pl.offsets)) + 1)
    Kblk = max(1, min(N, _TABLE_BUDGET // max(per_period, 1)))
    tab = _Tables(0, Kblk, reference, disturbance, sensors, bank, pl.offsets, Tc, dt, m, B)
    buf = metrics.buffer(Kblk)
    diagnoser, d_state, codes, code_log = _diagnosis_stage(cases, n, B, Tc)
    threshold = opts.metrics.threshold
    accommodate = [c.accommodate for c in cases]
    can_accommodate = diagnoser is not None and hasattr(controller, "accommodate") and any(accommodate)

    # Per-run constants of the loop (attribute lookups taken once).
    floating, ideal_sensors, ideal_actuators = pl.floating, sensors.ideal, actuators.ideal
    step, shape = controller.step, (B, n)
    native_kind = 0 if opts.integrator == "rk4" else 1
    # One scenario through the native bridge, the package's own stages, no diagnosis:
    # blocks of periods may run as one compiled loop (dsmc_pin.compiled_loop; the same
    # kernels, the same numbers).
    compiled = _compiled_for(pl, diagnoser, sensors, actuators, controller)
    rec_on, rec_every = rec.on, max(rec.every, 1)
    # Every scenario recorded at every period: the metrics read the recorded block (no buffer).
    direct = rec_on and rec.all and rec.every == 1
    ref_q, ref_v, ref_a = tab.ref
    with plant.batch_threads(threads), controller.arm.batch_threads(threads), np.errstate(all="ignore"):
        q, v = pl.joints(Q, V)
        s_state, qm, vm = sensors.initial_state(q, v, None if tab.noise is None else (tab.noise[0][0], tab.noise[1][0]))
        c_state = controller.initial_state(qm, vm, Tc)
        a_state = actuators.initial_state()
        k, stop = 0, False
        while k < N and not stop:
            kk = k - tab.k0
            if kk == Kblk:                                            # next block of tables
                _flush_metrics(metrics, buf, active, rec if direct else None, tab, k_hat_key, m)
                tab = _Tables(k, min(N, k + Kblk), reference, disturbance, sensors, bank, pl.offsets, Tc, dt, m, B)
                ref_q, ref_v, ref_a = tab.ref
                kk = 0
            if compiled is not None and k > 0 and (tab.first_locked is None or k < tab.first_locked):
                # the rest of the block in one compiled loop (dsmc_pin.compiled_loop), when it can
                ran = _compiled_block(compiled, controller, k, tab, Kblk, N, progress, opts, pl, sensors, actuators,
                                      c_state, s_state, a_state, Q, V, rec, buf, direct, codes_buf, active, div_time,
                                      div_reason)
                if ran is not None:
                    k, stop, Q, V, s_state, c_state, a_state = ran
                    continue
            t = k * Tc
            ref = (ref_q[kk], ref_v[kk], ref_a[kk])
            # sensors (Q_k, V_k: the state at the period's start, recorded with it)
            Q_k, V_k = Q, V
            q, v = (Q[:, 7:], V[:, 6:]) if floating else (Q, V)
            if ideal_sensors:                                         # an identity stage
                qm, vm = q, v
            elif k > 0:
                noise = None if tab.noise is None else (tab.noise[0][kk], tab.noise[1][kk])
                qm, vm, s_state = sensors.measure(s_state, q, v, noise)
            # controller
            tau, c_state, diag = _checked(controller, step(c_state, t, qm, vm, ref), shape)
            # actuators, faults, disturbance, plant
            u_sat, a_state = (tau, a_state) if ideal_actuators else actuators.command(a_state, tau)
            # diagnosis beside the controller (on what the controller has: its command after
            # saturation, the measured velocity, its residual), and accommodation next period
            if diagnoser is not None and k == 0 and "residual" not in diag:
                diagnoser = None             # this controller has no residual to diagnose from: said in
                code_log = False             # the metrics ("diagnosis": "not run ...")
            if diagnoser is not None:
                d_state, codes, c_state, diag = _diagnose(diagnoser, d_state, codes, code_log, controller, c_state,
                                                          t, u_sat, vm, diag, accommodate, can_accommodate)
            Q, V, a_state, u_applied, lock_torque = _plant_period(pl, tab, kk, m, dt, native_kind, Q, V, u_sat,
                                                                  actuators, a_state, shape)
            # record, measure, watch
            if not direct:
                buf.store(kk, t, q, ref[0], tau, u_applied, diag[k_hat_key] if k_hat_key else None,
                          None if tab.faults is None else tab.faults.gain[kk * m], None)
            if rec_on and k % rec_every == 0:
                rec.store(k, Q_k, V_k, q, v, qm, vm, ref, tau, u_sat, u_applied, tab.dist_k[kk],
                          None if tab.faults is None else tab.faults.flags[kk * m], diag, lock_torque)
            bad = _check_state(pl, Q, V, qm, vm, tau, u_applied, opts, codes_buf)
            if bad is not None:
                _retire_all(bad, k, kk, Tc, active, div_time, div_reason, rec, buf)
                if not active.any():
                    buf.count = kk + 1
                    break
                dead = ~active
                Q[dead], V[dead] = Q_park[dead], V_park[dead]
            if progress is not None and (k + 1) % 1000 == 0:
                progress(k + 1, N)
            buf.count = kk + 1
            k += 1
        _flush_metrics(metrics, buf, active, rec if direct else None, tab, k_hat_key, m)
    if progress is not None:
        progress(N, N)
    wall = _time.perf_counter() - t_wall
    return _outcomes(plant, cases, opts, metrics, rec, bank, div_time, div_reason, wall,
                     code_log, accommodate, can_accommodate, threshold)


def _plant_period(pl: Plant, tab: _Tables, kk: int, m: int, dt: float, native_kind: int, Q, V, u_sat,
                  actuators: ActuatorBank, a_state, shape):
    """The m plant steps of period kk of the block: the actuators' delivery, the faults'
    effect and the disturbance at the stage times, the step.  Returns (Q, V, actuator
    state, the torque applied over the first step, the locks' reaction then)."""
    gain, bias, stuck, stuck_torque = tab.effect
    d0, d1, d2 = tab.dist3
    native, ideal = pl.native, actuators.ideal
    u_applied = lock_torque = None
    for j in range(m):
        u_act, a_state = (u_sat, a_state) if ideal else actuators.deliver(a_state, u_sat)
        jj = kk * m + j
        u_f = np.empty(shape)
        if native is not None and (tab.locked is None or not tab.locked[jj].any()):
            # one scenario, fixed base, no lock: inputs and step in one kernel
            Qn, Vn = np.empty_like(Q), np.empty_like(V)
            _plant_step_native(jj, u_act, gain, bias, stuck, stuck_torque, d0, d1, d2, tab.n_dist, u_f, pl.inputs,
                               native_kind, native.model, native.data, Q, V, pl.workspace, dt, native.acc, Qn, Vn)
            Q, V = Qn, Vn
            pl.reaction = None
        else:
            _plant_inputs(jj, u_act, gain, bias, stuck, stuck_torque, d0, d1, d2, tab.n_dist, u_f, pl.inputs)
            Q, V = pl.step(Q, V, None, None if tab.locked is None else tab.locked[jj])
        if j == 0:
            u_applied, lock_torque = u_f, pl.reaction
    return Q, V, a_state, u_applied, lock_torque


def _compiled_for(pl: Plant, diagnoser, sensors, actuators, controller):
    """The module :mod:`dsmc_pin.compiled_loop` if this run may use it (one scenario
    through the bridge, the package's own stages, no diagnosis, a controller it
    accepts), else None."""
    if pl.native is None or diagnoser is not None or type(sensors) is not _OWN_STAGES[0] \
            or type(actuators) is not _OWN_STAGES[1]:
        return None
    from . import compiled_loop

    return compiled_loop if compiled_loop.accepts(controller) else None


def _compiled_block(compiled, controller, k, tab: _Tables, Kblk: int, N: int, progress, opts: SimOptions, pl: Plant,
                    sensors: SensorBank, actuators: ActuatorBank, c_state, s_state, a_state, Q, V, rec: Recorder, buf,
                    direct: bool, codes_buf, active, div_time, div_reason):
    """Periods k, ... of one scenario through :func:`~dsmc_pin.compiled_loop.run_periods`
    (``compiled``: that module),
    up to the end of the tables' block or the next progress report, with the loop's own
    bookkeeping after it (recorder and metrics counts, progress, and for a bad period the
    same retirement as the loop's).  Returns (next period, stop, Q, V, sensor, controller
    and actuator states)."""
    arrays = compiled.compiled_arrays(controller, c_state)
    if arrays is None or (rec.on and rec._slots is None):
        return None
    B, n = Q.shape
    m, Tc = opts.substeps, opts.control_dt
    k1 = min(N, tab.k0 + Kblk)
    if tab.first_locked is not None:          # a lock's constrained plant: the Python loop from then on
        if k >= tab.first_locked:
            return None
        k1 = min(k1, tab.first_locked)
    if progress is not None:
        k1 = min(k1, (k // 1000 + 1) * 1000)
    observe, adapt, G, S, W, Nw, P = arrays
    noise = tab.noise
    zeros = np.zeros((1, B, n))
    f = tab.faults
    gain, bias, stuck, stuck_torque = tab.effect
    d0, d1, d2 = tab.dist3
    ideal_act = actuators.ideal
    slots = rec._slots if rec.on else None
    buffered = not direct
    if buffered:
        buf.has_k_hat = True
        buf.has_k_true = buf.has_k_true or f is not None
    last = np.zeros((5, B, n))
    assert pl.native is not None                 # the caller's condition
    model, data, acc = pl.native
    k_next, bad, line, s_k, X, H, a_usat, a_y, Q, V = compiled.run_periods(
        k, k1, tab.k0, Tc, opts.dt, m, 0 if opts.integrator == "rk4" else 1, model, data, opts.q_max, opts.v_max,
        tab.ref[0], tab.ref[1], tab.ref[2], zeros if noise is None else noise[0], zeros if noise is None else noise[1],
        noise is not None, gain, bias, stuck, stuck_torque, d0, d1, d2, tab.n_dist, tab.dist_k,
        np.zeros((1, 0), dtype=bool) if f is None else f.flags, zeros if f is None else f.gain,
        not sensors.ideal, sensors._joint, sensors.diff, sensors.alpha, sensors.latency, s_state.line, s_state.k,
        observe, adapt, c_state.X, c_state.H, G, S, W, Nw, P,
        not ideal_act and (actuators.saturates or actuators.rate_limited), actuators.limit, actuators.max_step,
        not ideal_act and actuators.lagged, actuators.lag, actuators.beta, a_state.u_sat, a_state.y,
        Q, V, pl.inputs, pl.workspace, acc,
        rec.every if rec.on else 0, rec.signals, rec.idx, zeros[None] if slots is None else slots[1],
        np.zeros(0, dtype=np.int64) if slots is None else slots[0], rec.flags, f is not None,
        buffered, f is not None, buf.t, buf.E, buf.TAU, buf.TAU_A, buf.K_HAT, buf.K_TRUE,
        codes_buf, last)
    pl.reaction = None
    if not sensors.ideal:
        s_state = SensorState(line, s_k)
    if not ideal_act:
        a_state = ActuatorState(a_usat, a_y)
    c_state = c_state._replace(X=X, H=H)
    if rec.on:
        rec.stored = -(-k_next // rec.every)
    kk = k_next - 1 - tab.k0
    buf.count = kk + 1
    if bad:
        found = _check_state(pl, Q, V, last[0], last[1], last[2], last[4], opts, codes_buf)
        assert found is not None                     # the kernel stopped on it
        _retire_all(found, k_next - 1, kk, Tc, active, div_time, div_reason, rec, buf)
        return k_next, True, Q, V, s_state, c_state, a_state      # one scenario: all retired
    if progress is not None and k_next % 1000 == 0:
        progress(k_next, N)
    return k_next, False, Q, V, s_state, c_state, a_state


def _flush_metrics(metrics: MetricsAccumulator, buf, active, rec: Recorder | None, tab: _Tables, k_hat_key, m):
    """Hand the block's ``buf.count`` samples to the metrics: from the buffer, or with
    ``rec`` from the recorded histories of the block (the same numbers); then reset."""
    c = buf.count
    if rec is None or not c:
        metrics.update_buffer(buf, active)
        return
    i0 = tab.k0
    sig = rec.signals[i0:i0 + c]
    k_hat = rec.diag[k_hat_key][i0:i0 + c] if k_hat_key and k_hat_key in rec.diag else None
    act = buf.ACTIVE[:c]
    metrics.update_block(np.arange(i0, i0 + c) * metrics.T, sig[:, 0] - sig[:, 4], sig[:, 6],
                         None if act.all() else act, k_hat, tau_applied=sig[:, 8],
                         k_true=None if tab.faults is None else tab.faults.gain[0:c * m:m])
    buf.count = 0
    buf.ACTIVE[:] = active[None, :]


def _retire_all(bad, k, kk, Tc, active, div_time, div_reason, rec, buf) -> None:
    """Retire the scenarios of ``bad`` (:func:`_check_state`) at period k (row kk of the
    metrics buffer): the period's sample still counts for them, the block's later ones not."""
    for mask, reason, after_step in bad:
        _retire(mask, (k + 1) * Tc if after_step else k * Tc, reason, not after_step, k, active, div_time,
                div_reason, rec)
    buf.ACTIVE[kk + 1:] = active


def _retire(mask, t, reason, drop_current, k, active, div_time, div_reason, rec) -> None:
    """Retire the active scenarios of ``mask`` (B,) at time t with ``reason``, at period k.

    A stage that produced non-finite values at this period: its sample is not kept
    (results never hold NaN); a state that left its bounds after the step: the
    period's sample (taken before the step) is still valid.
    """
    for b in np.flatnonzero(mask & active):
        div_time[b], div_reason[b] = t, reason
        rec.freeze(int(b), drop_last=drop_current and rec.due(k))
    active[mask] = False


def _diagnose(diagnoser, d_state, codes, code_log, controller, c_state, t, u_sat, vm, diag, accommodate,
              can_accommodate):
    """One period of the diagnosis stage, on what the controller has (its command after
    saturation ``u_sat``, the measured velocity ``vm``, its residual in ``diag``).

    Returns (diagnoser state, codes (B, n), controller state, diagnostics with
    ``fdi_code``); a change of codes is logged in ``code_log`` and, with
    ``can_accommodate``, reconfigures the controller (``controller.accommodate``) on the
    scenarios whose ``accommodate`` flag is set.
    """
    d_state, new_codes = diagnoser.step(d_state, t, u_sat, vm, diag)
    changed = (new_codes != codes).any(axis=1)
    if changed.any():
        for b in np.flatnonzero(changed):
            code_log[b].append((t, new_codes[b].copy()))
        codes = new_codes
    # re-decided at every period while an alarm is pending (the controller may act on how
    # long an alarmed joint has been saturated, not only on a change of class)
    if can_accommodate and (changed.any() or codes.any()):
        if all(accommodate):
            c_state = controller.accommodate(c_state, codes)
        else:
            c_state = controller.accommodate(c_state, np.where(np.array(accommodate)[:, None], codes, 0))
    return d_state, codes, c_state, {**diag, "fdi_code": codes.astype(float)}


def _outcomes(plant, cases: list[Case], opts: SimOptions, metrics: MetricsAccumulator, rec: Recorder,
              bank: FaultBank, div_time: np.ndarray, div_reason: list[str | None], wall: float,
              code_log: list | bool | None, accommodate: list[bool], can_accommodate: bool,
              threshold: float) -> list[CaseOutcome]:
    """What the run returns per scenario: metrics (with the diagnosis's, when
    ``code_log`` is given), divergence, and the recorded result of the recorded ones."""
    B, n = len(cases), plant.n
    Tc, dt, N = opts.control_dt, opts.dt, opts.periods
    assert Tc is not None                                   # set by SimOptions.__post_init__
    outcomes = []
    for b, c in enumerate(cases):
        diverged = not np.isnan(div_time[b])
        run_time = float(div_time[b]) if diverged else N * Tc
        mt = metrics.finish(b, run_time, plant.joint_names)
        mt.update(diverged=diverged, diverged_time=None if not diverged else float(div_time[b]),
                  diverged_reason=div_reason[b], wall_time_s=wall / B, steps=int(round(run_time / dt)))
        if isinstance(code_log, list):
            _diagnosis_metrics(mt, code_log[b], c.faults, run_time, n, plant.joint_names)
        elif code_log is False:
            mt["diagnosis"] = (f"not run: controller {c.controller.name!r} gives no momentum residual "
                               "(diagnostics key 'residual')")
        mt.update(_outcome(mt, plant.joint_names, isinstance(code_log, list) and can_accommodate and accommodate[b],
                           threshold))
        result = None
        if c.record:
            meta = _meta(plant, c, opts, mt, run_time, wall / B)
            result = rec.result(b, bank, meta, Tc, plant.joint_names)
        outcomes.append(CaseOutcome(mt, diverged, mt["diverged_time"], div_reason[b], result))
    return outcomes


def _diagnosis_stage(cases, n, B, Tc):
    """(Diagnoser, its state, the current codes (B, n), a change log per scenario), or
    Nones when no scenario asks for a diagnosis."""
    if all(c.diagnosis is None for c in cases):
        return None, None, None, None
    from .diagnosis import Diagnoser

    params = [c.diagnosis for c in cases]
    first = next(p for p in params if p is not None)
    if any(p is not None and p != first for p in params) or any(p is None for p in params):
        raise ParameterError("a batch must share one diagnosis setting (all scenarios with the same "
                             "DiagnosisParams, or none)")
    d = Diagnoser(first, n, B, Tc)
    return d, d.initial_state(), np.zeros((B, n), dtype=np.int64), [[] for _ in range(B)]


def _diagnosis_metrics(mt: dict, log, faults, run_time: float, n: int, joint_names) -> None:
    """Per fault ``detected_at``, ``isolated_joint`` (+ ``_name``), ``classified_as``,
    ``detection_delay``; per run ``false_alarms``, ``diagnosis_events`` and the
    ``lost_joints`` (classified free swing, stuck or locked at the end)."""
    from .diagnosis import CODES, attribute, events

    times = [0.0] + [t for t, _ in log] + [run_time]
    rows = [np.zeros(n, dtype=np.int64)] + [c for _, c in log] + [log[-1][1] if log else np.zeros(n, np.int64)]
    evs = events(np.array(times), np.stack(rows), joint_names)
    att = attribute(evs, faults, joint_names)
    for f, a in zip(mt["faults"], att["faults"], strict=True):   # both: one per fault of the run
        f.update(detected_at=a["detected_at"], isolated_joint=a["isolated_joint"],
                 isolated_joint_name=a["isolated_joint_name"], classified_as=a["classified_as"],
                 classified_at=a["classified_at"], detection_delay=a["delay"])
    mt["false_alarms"] = att["false_alarms"]
    mt["false_alarm_times"] = att["false_alarm_times"]
    mt["diagnosis_events"] = evs
    final = rows[-1]
    mt["lost_joints"] = [str(joint_names[j]) for j in range(n)
                         if CODES[int(final[j])] in ("free_swing", "stuck", "locked")]


def _outcome(mt: dict, joint_names, accommodated: bool, threshold: float) -> dict:
    """The run's ``outcome``, the one place it is decided: ``"diverged"``; ``"degraded"``
    (joints diagnosed lost and the controller reconfigured on them) with
    ``degraded_bounded`` (every joint still controlled within the metrics threshold over
    the run's last second); ``"lost"`` (diagnosed, nothing reconfigured: accommodation
    off or a controller without it); else ``"ok"``."""
    if mt.get("diverged"):
        return {"outcome": "diverged"}
    lost = mt.get("lost_joints") or []
    if not lost:
        return {"outcome": "ok"}
    if not accommodated:
        return {"outcome": "lost", "degraded_bounded": False}
    fin = mt.get("final_max_error")
    keep = [j for j, name in enumerate(joint_names) if str(name) not in lost]
    return {"outcome": "degraded",
            "degraded_bounded": bool(fin is not None and keep and all(fin[j] <= threshold for j in keep))}


#: The stage classes whose kernels the compiled loop calls (a replaced stage takes the Python loop).
_OWN_STAGES = (SensorBank, ActuatorBank)
_DIAG_TYPES = (dict, SlotDiagnostics)
_F64 = np.dtype(np.float64)


def _checked(controller, out, shape):
    """The controller's output at the boundary (:func:`_step_output`, :func:`_check_torque`),
    the common case first."""
    tau = out[0] if out.__class__ is StepOutput else None
    if tau is not None and tau.__class__ is np.ndarray and tau.shape == shape and tau.dtype is _F64 \
            and out[2].__class__ in _DIAG_TYPES:
        return out
    out = _step_output(controller, out)
    tau = _check_torque(controller, out[0], *shape)
    return StepOutput(tau, out[1], out[2])


def _step_output(controller, out):
    """The controller's (tau, state, diagnostics), or a named error if ``step`` returned
    something else (it must return a StepOutput)."""
    if not isinstance(out, tuple) or len(out) != 3 or not isinstance(out[2], Mapping):
        raise DimensionError(f"controller {controller.name!r}: step() must return StepOutput(tau, state, "
                             f"diagnostics dict), got {type(out).__name__}"
                             f"{' of length ' + str(len(out)) if isinstance(out, tuple) else ''}")
    return out


def _check_torque(controller, tau, B, n) -> np.ndarray:
    """The controller's output at the boundary: an array of shape (B, n) of real numbers,
    returned as float64 (what the kernels downstream take)."""
    if not isinstance(tau, np.ndarray) or tau.shape != (B, n):
        shape = getattr(tau, "shape", type(tau).__name__)
        raise DimensionError(f"controller {controller.name!r} returned a torque of shape {shape}; "
                             f"it must return shape (B, n) = ({B}, {n}), one row per scenario, even for one run")
    if tau.dtype.kind not in "fiu" or tau.dtype.itemsize > 8:
        raise DimensionError(f"controller {controller.name!r} returned a torque of dtype {tau.dtype}; it must "
                             "be real numbers (float64, or an integer or float type converted to it)")
    return tau if tau.dtype is _F64 else tau.astype(np.float64)


#: Why a scenario is retired, by the code :func:`_state_codes` gives it, and whether the
#: period's step had been taken (the state after it is bad) or not (a stage's output is).
_REASONS = {1: ("sensor stage produced non-finite values", False),
            2: ("controller produced a non-finite torque", False),
            3: ("actuator or fault stage produced a non-finite torque", False),
            4: ("non-finite state", True), 5: ("|q| exceeded q_max = {q_max:g} rad", True),
            6: ("|dq| exceeded v_max = {v_max:g} rad/s", True)}


@kernel
def _all_finite(x, b):
    for j in range(x.shape[1]):
        if not np.isfinite(x[b, j]):
            return False
    return True


@kernel
def _row_code(Q, V, n, qm, vm, tau, u, q_max, v_max, b):
    """The first reason of :data:`_REASONS` that applies to scenario b, 0 if none."""
    if not (_all_finite(qm, b) and _all_finite(vm, b)):
        return 1
    if not _all_finite(tau, b):
        return 2
    if not _all_finite(u, b):
        return 3
    if not (_all_finite(Q, b) and _all_finite(V, b)):
        return 4
    nq, nv = Q.shape[1], V.shape[1]
    for j in range(n):
        if abs(Q[b, nq - n + j]) > q_max:
            return 5
    for j in range(n):
        if abs(V[b, nv - n + j]) > v_max:
            return 6
    return 0


@kernel
def _state_codes(Q, V, n, qm, vm, tau, u, q_max, v_max, codes):
    """codes[b] = the first reason (see _REASONS) that applies to scenario b, 0 if none;
    returns whether any applies.  The joints are the last n columns of Q and V."""
    bad = False
    for b in range(Q.shape[0]):
        codes[b] = _row_code(Q, V, n, qm, vm, tau, u, q_max, v_max, b)
        if codes[b]:
            bad = True
    return bad


def _check_state(pl: Plant, Q, V, qm, vm, tau, u, opts: SimOptions, codes: np.ndarray):
    """None while every scenario is fine, else [(mask (B,), reason, after_step), ...] in
    the order of :data:`_REASONS`: a stage that produced non-finite values is named
    before the state it then corrupted (the first reason of a scenario is recorded)."""
    if not _state_codes(Q, V, pl.n, qm, vm, tau, u, opts.q_max, opts.v_max, codes):
        return None
    return [(codes == c, text.format(q_max=opts.q_max, v_max=opts.v_max), after)
            for c, (text, after) in _REASONS.items() if (codes == c).any()]


def _meta(plant, case: Case, opts: SimOptions, metrics: dict, run_time: float, wall: float) -> dict:
    ctrl = case.controller
    assert case.v0 is not None                              # set by prepare_cases
    return {
        **case.meta,
        "arm": plant.source.to_dict(),
        "arm_name": plant.name,
        "joint_names": list(plant.joint_names),
        "controller": ctrl.describe(),
        "controller_arm": ctrl.arm.source.to_dict(),
        "reference": case.reference.to_dict() if hasattr(case.reference, "to_dict") else repr(case.reference),
        "disturbance": case.disturbance.to_dict() if hasattr(case.disturbance, "to_dict") else repr(case.disturbance),
        "sensors": None if case.sensors is None else case.sensors.to_dict(),
        "actuators": None if case.actuators is None else case.actuators.to_dict(),
        "faults": [f.to_dict() for f in case.faults],
        "q0": case.q0.tolist(), "v0": case.v0.tolist(),
        "duration": opts.duration, "duration_run": run_time, "dt": opts.dt, "control_dt": opts.control_dt,
        "integrator": opts.integrator, "record_every": opts.record_every,
        "metrics_threshold": opts.metrics.threshold,
        "diverged": metrics["diverged"], "diverged_time": metrics["diverged_time"],
        "diverged_reason": metrics["diverged_reason"], "wall_time_s": wall,
        "native_bridge": native.STATUS,          # what wall_time_s depends on (dsmc_pin.native)
        "metrics": metrics,
    }
