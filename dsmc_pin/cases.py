"""A run's inputs: the time steps and bounds (:class:`SimOptions`), the scenarios
(:class:`Case`) and their validation against the plant (:func:`prepare_cases`).

Validation happens here, at the boundary, once per run: shapes, finite initial states,
faults resolved to joint indices and inside the run, sensors and actuators resolved
against the plant, the controller told what the hardware's datasheets say
(:class:`~dsmc_pin.sensors.Hardware`), the diagnosis given the controller's filter.  A
bad value raises a :class:`~dsmc_pin.errors.DsmcError` that names it.  The caller's
cases are never modified: :func:`prepare_cases` returns new ones.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .actuators import Actuators
from .controllers.base import Controller
from .disturbances import NoDisturbance
from .errors import DimensionError, ParameterError
from .faults import Fault
from .integrators import get_stepper
from .metrics import MetricsConfig
from .results import SimulationResult
from .sensors import Hardware, Sensors

__all__ = ["SimOptions", "Case", "CaseOutcome", "prepare_cases", "MAX_PLANT_STEPS", "MAX_RECORD_BYTES"]

#: Largest run accepted, in plant steps (at ~20 µs per step this is over 5 hours).
MAX_PLANT_STEPS = 10 ** 9
#: Largest recorded history accepted, bytes (refused before the run starts).
MAX_RECORD_BYTES = 8 * 2 ** 30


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
    integrator : a name of :data:`~dsmc_pin.integrators.INTEGRATORS` (``"rk4"``,
        ``"euler"``: semi-implicit).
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
    diagnosis stage after the controller; with ``accommodate`` a controller that
    accommodates is reconfigured on its decisions.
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


def prepare_cases(plant, cases: Sequence[Case], opts: SimOptions) -> list[Case]:
    """The cases validated and completed against ``plant`` (new objects; the caller's
    are not modified): shapes, faults resolved to joint indices, sensors and actuators
    resolved against the plant, controllers told the hardware; raises a
    :class:`~dsmc_pin.errors.DsmcError` naming the problem."""
    if not cases:
        raise ParameterError("simulate_batch needs at least one scenario")
    first = cases[0]
    out = [_prepared(plant, c, opts, f"scenario {i}: " if len(cases) > 1 else "", first)
           for i, c in enumerate(cases)]
    if len({id(c.controller.arm) for c in out}) != 1 or len({type(c.controller) for c in out}) != 1:
        raise ParameterError("a batch must share one controller type and one controller arm")
    need = opts.record_bytes(plant.n, sum(1 for c in out if c.record))
    if need > MAX_RECORD_BYTES:
        raise ParameterError(f"recording this run needs about {need / 2 ** 30:.3g} GiB (> "
                             f"{MAX_RECORD_BYTES / 2 ** 30:.0f} GiB); raise record_every or set it to 0")
    return out


def _check_sensors(sensors, n: int, opts: SimOptions, where: str) -> None:
    if not isinstance(sensors, Sensors):
        raise ParameterError(f"{where}sensors must be a dsmc_pin.sensors.Sensors, got {type(sensors).__name__}")
    if sensors.n not in (None, n):
        raise DimensionError(f"{where}sensor model has {sensors.n} joints, plant has {n}")
    if sensors.latency >= opts.periods:
        raise ParameterError(f"{where}sensors.latency = {sensors.latency} periods is not shorter than the "
                             f"run ({opts.periods} control periods)")


def _prepared(plant, c: Case, opts: SimOptions, where: str, first: Case) -> Case:
    """One case validated and completed (see :func:`prepare_cases`); ``where`` prefixes
    the messages, ``first`` (the batch's first case) gives the controller type and arm
    every case must share."""
    n = plant.n
    if not isinstance(c.controller, Controller):
        raise ParameterError(f"{where}controller must be a dsmc_pin Controller, got {type(c.controller).__name__}")
    if type(c.controller) is not type(first.controller) or c.controller.arm is not first.controller.arm:
        raise ParameterError(f"{where}a batch must share one controller type and one controller arm")
    if c.controller.n != n:
        raise DimensionError(f"{where}controller arm has {c.controller.n} joints, plant has {n}")
    q0, v0 = _initial_state(c, n, where)
    ref_n = getattr(c.reference, "n", n)
    if ref_n != n:
        raise DimensionError(f"{where}reference has {ref_n} joints, plant has {n}")
    disturbance = NoDisturbance(n) if c.disturbance is None else c.disturbance
    dist_n = getattr(disturbance, "n", n)
    if dist_n != n:
        raise DimensionError(f"{where}disturbance has {dist_n} joints, plant has {n}")
    sensors = c.sensors
    if c.sensor_noise is not None:
        if sensors is not None:
            raise ParameterError(f"{where}give sensors or sensor_noise, not both")
        sensors = c.sensor_noise
    if sensors is not None:
        _check_sensors(sensors, n, opts, where)
    actuators = c.actuators
    if actuators is not None:
        if not isinstance(actuators, Actuators):
            raise ParameterError(f"{where}actuators must be a dsmc_pin.actuators.Actuators, "
                                 f"got {type(actuators).__name__}")
        actuators = actuators.resolve(plant.effort_limits)
    hardware = Hardware.of(sensors, None if actuators is None else actuators.limit, n)
    controller = _informed(c.controller, hardware.key())
    diagnosis = None if c.diagnosis is None else _diagnosis_for(c.diagnosis, controller, hardware)
    return dataclasses.replace(c, controller=controller, q0=q0, v0=v0, disturbance=disturbance, sensor_noise=None,
                               sensors=sensors, actuators=actuators, diagnosis=diagnosis, meta=dict(c.meta),
                               faults=_resolved_faults(plant, c.faults, opts, where))


@functools.lru_cache(maxsize=1024)
def _informed_cached(controller: Controller, key: tuple) -> Controller:
    return controller.informed(Hardware.from_key(key))


def _informed(controller: Controller, key: tuple) -> Controller:
    """``controller.informed(hardware)``, shared by the scenarios of a campaign with the
    same controller and hardware (controllers never change once built)."""
    try:
        return _informed_cached(controller, key)
    except TypeError:                   # an unhashable user controller: told anew
        return controller.informed(Hardware.from_key(key))


def _initial_state(c: Case, n: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """The case's q0 and v0 (zeros if None) as finite float arrays (n,)."""
    try:
        q0 = np.array(c.q0, dtype=float)
        v0 = np.zeros(n) if c.v0 is None else np.array(c.v0, dtype=float)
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
        if f.role == "lock" and getattr(plant, "floating", False):
            raise ParameterError(f"{where}locked-joint faults are not modelled on a free-floating base "
                                 f"({f.label(plant.joint_names)})")
        resolved.append(f)
    return resolved


def _diagnosis_for(params, controller, hardware: Hardware):
    """The diagnosis parameters with the controller's observer gain and the sensors'
    latency (the diagnosis reads the controller's residual, so it must use the same filter)."""
    from .diagnosis import DiagnosisParams

    if not isinstance(params, DiagnosisParams):
        raise ParameterError(f"diagnosis must be a dsmc_pin.diagnosis.DiagnosisParams, got {type(params).__name__}")
    return params.for_controller(controller, hardware)
