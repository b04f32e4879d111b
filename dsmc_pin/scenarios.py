"""Scenarios: everything one simulation needs, as a plain dict (TOML file) or built in.

A scenario is validated completely when it is created (unknown keys, wrong types,
impossible values are refused with the key path named), so a bad file fails before
any simulation starts.  The file format is the typed tables of :mod:`dsmc_pin.config`
(msgspec Structs: each key's type, default, rules and meaning); the README reference
("Scenario files", :func:`schema_markdown`) and the editors' JSON Schema
(``schemas/scenario.schema.json``) are generated from them, so neither can drift from
the checks.  What needs several values at once (array lengths against the arm's
joints, ``control_dt`` against ``dt``, joint names) is checked here and by the engine.
An example:

.. code-block:: toml

    name = "my-run"            # optional
    duration = 40.0            # s
    dt = 0.001                 # plant step, s
    control_dt = 0.001         # controller period, s (multiple of dt; default dt)
    integrator = "rk4"         # or "euler"
    q0 = [0.5, 0.0]            # rad (default: zeros)
    seed = 0                   # seeds random disturbances and sensor noise

    [arm]
    kind = "paper"             # "paper" | "urdf" | "example-robot-data"

    [controller]
    name = "dsmc"
    gains = { lam_e = 8.0 }

    [reference]                # the selector key is `type`
    type = "paper"

    [disturbance]
    type = "paper"
    scale = 1.0

    [[faults]]
    type = "loss"
    joint = "joint2"           # URDF joint name, or 0-based index (1 here)
    onset = 25.0
    factor = 0.5

Joints: wherever a joint is given (``[[faults]] joint``), it is a URDF joint name or
a 0-based index into the arm's joints.

To add a table (say ``[sensors]``): write its Struct in :mod:`dsmc_pin.config` and add
it as a field of :class:`~dsmc_pin.config.ScenarioFile`; the checks, the README
reference and the JSON Schema follow (regenerate the last two).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from . import paper
from .actuators import Actuators
from .arm import Arm, ArmSource
from .cases import prepare_cases
from .config import (
    ActuatorsTable,
    ArmTable,
    ConstantDisturbanceTable,
    ConstantReferenceTable,
    DiagnosisTable,
    DisturbanceTable,
    FrictionTable,
    NoDisturbanceTable,
    PaperDisturbanceTable,
    PaperReferenceTable,
    RandomDisturbanceTable,
    ReferenceTable,
    ScenarioFile,
    SensorsTable,
    SinusoidDisturbanceTable,
    check_finite,
    decode,
    inline_preset,
    schema_markdown,
)
from .controllers import CONTROLLERS, make_controller
from .disturbances import (
    ConstantDisturbance,
    NoDisturbance,
    RandomDisturbance,
    SinusoidDisturbance,
    paper_disturbance,
)
from .errors import DsmcError, ScenarioError, UnknownNameError
from .faults import fault_from_dict, paper_faults
from .metrics import MetricsConfig
from .references import ConstantReference, SinusoidReference, paper_reference
from .sensors import SensorNoise, Sensors
from .simulation import Case, SimOptions, simulate_batch

__all__ = ["Scenario", "BUILTIN_SCENARIOS", "builtin_scenario", "load_scenario", "load_toml", "build_arm",
           "canonical_json", "content_key", "schema_markdown", "MEMORY_FRACTION"]


#: The largest share of the machine's available memory that a run's recorded arrays may take.
MEMORY_FRACTION = 0.5


def canonical_json(obj: Any) -> str:
    """``obj`` (a scenario spec, a campaign identity) as canonical JSON: keys sorted, no
    spaces, numpy scalars as floats.  The one text that scenario and campaign keys hash."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=float)


def content_key(obj: Any) -> str:
    """A stable 16-hex-digit key of ``obj``'s content: SHA-256 of :func:`canonical_json`."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()[:16]


def load_toml(path: str | os.PathLike) -> dict:
    """Parse a TOML file into a dict; errors name the file and line.

    Refuses a file that is not UTF-8 (TOML files are), that nests arrays or tables
    too deeply to parse, or that holds no key at all.
    """
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # Python 3.10
        import tomli as tomllib
    from .paths import check_input_file

    p = check_input_file(path, "file", ScenarioError, "a TOML file")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"cannot read {str(p)!r}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ScenarioError(f"{p.name} is not UTF-8 text (TOML files are): undecodable byte "
                            f"0x{raw[exc.start]:02x} on line {line}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p.name} is not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{p.name}: arrays or tables are nested too deeply to parse") from None
    if not data:
        raise ScenarioError(f"{p.name} holds no keys (an empty file); give at least the keys that differ "
                            f"from the defaults, or use a built-in scenario ({sorted(BUILTIN_SCENARIOS)})")
    return data


@functools.lru_cache(maxsize=256)
def _controller_cached(name: str, arm: Arm, gains_json: str):
    """make_controller(name, arm, **gains), shared by the scenarios that name the same
    controller on the same (cached) arm: a controller never changes once built, and a
    campaign's scenarios mostly share theirs (validating each anew cost 3 ms)."""
    return make_controller(name, arm, **json.loads(gains_json))


@functools.lru_cache(maxsize=256)
def _arm_cached(source_json: str, contents: str) -> Arm:
    """The arm of a source, cached per process by the source and the contents of its URDF
    file (``contents``: their digest), so that an edited file is read again."""
    return Arm.from_source(json.loads(source_json))


def _urdf_digest(source: ArmSource) -> str:
    """SHA-256 of the URDF file a source names ("" when it names none or it is missing:
    building the arm then says what is wrong)."""
    path = source.name if source.kind == "urdf" else None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else ""
    except OSError:
        return ""


def build_arm(spec: Mapping, base_dir: Path | None = None, where: str = "arm") -> Arm:
    """Build (and cache per process) the arm of an ``[arm]`` table (a dict, checked as
    :class:`~dsmc_pin.config.ArmTable`; ``where`` names it in errors)."""
    return _build_arm(decode(spec, ArmTable, where), base_dir)


def _build_arm(table: ArmTable, base_dir: Path | None) -> Arm:
    source = _arm_source(table, base_dir)
    arm = _arm_cached(json.dumps(source.to_dict(), sort_keys=True), _urdf_digest(source))
    if table.mass_error > 0.0:
        arm = arm.with_scaled_masses(mass_errors(arm.n, table.mass_error, table.mass_error_seed).tolist())
    return arm


def mass_errors(n: int, spread: float, seed: int) -> np.ndarray:
    """The ``[arm] mass_error`` factors: n independent draws, uniform in [1 − spread,
    1 + spread], from ``seed`` (the first n of one stream, so joint j's factor does not
    depend on how many joints the arm has)."""
    return np.random.default_rng([int(seed), 0x6D617373]).uniform(1.0 - spread, 1.0 + spread, n)


def _arm_source(a: ArmTable, base_dir: Path | None) -> ArmSource:
    name = a.name
    if a.kind != "paper" and not name:
        raise ScenarioError(f"arm.name is required for arm.kind = {a.kind!r} (a robot name or URDF path)")
    if a.kind == "urdf" and base_dir is not None and not os.path.isabs(name):
        name = str((base_dir / name).resolve())
    pkg = [x if base_dir is None or os.path.isabs(x) else str((base_dir / x).resolve()) for x in a.package_dirs]
    locked = a.locked_joints
    friction = None
    if a.friction is not None and a.friction != FrictionTable():   # an empty table: no friction
        fr = a.friction
        visc, coul = np.atleast_1d(fr.viscous).astype(float), np.atleast_1d(fr.coulomb).astype(float)
        if a.friction_scale is not None:
            scale = np.atleast_1d(a.friction_scale).astype(float)
            if not (np.all(np.isfinite(scale)) and np.all(scale >= 0)):
                raise ScenarioError(f"arm.friction_scale must be finite and >= 0, got {scale.tolist()}")
            try:
                visc, coul = visc * scale, coul * scale
            except ValueError:
                raise ScenarioError(f"arm.friction_scale has {scale.size} entries, the friction "
                                    f"{max(visc.size, coul.size)}: give one number or one per joint") from None
        friction = (tuple(visc.tolist()), tuple(coul.tolist()), float(fr.coulomb_velocity))
    ms = a.mass_scale
    return ArmSource(kind=a.kind, name=name, package_dirs=tuple(pkg),
                     locked_joints=tuple((locked if isinstance(locked, dict) else {k: None for k in locked}).items())
                     if locked else (),
                     gravity=None if a.gravity is None else tuple(float(x) for x in a.gravity),
                     mass_scale=None if ms is None else tuple(np.atleast_1d(ms).astype(float).tolist()),
                     friction=friction, **_base_fields(a))


def _base_fields(a: ArmTable) -> dict:
    """The floating-base keys of an ``[arm]`` table as ArmSource fields (checked by the arm)."""
    extra = [k for k in ("base_mass", "base_inertia", "base_com") if getattr(a, k) is not None]
    if a.base == "fixed":
        if extra:
            raise ScenarioError(f"arm.{extra[0]} is for a floating base: set arm.base = 'free-floating'")
        return {}
    out: dict = {"base": a.base}
    if a.base_mass is not None:
        out["base_mass"] = float(a.base_mass)
    if a.base_inertia is not None:
        try:
            arr = np.asarray(a.base_inertia, dtype=float)
        except ValueError:      # ragged rows
            arr = np.empty(0)
        if arr.shape not in ((3,), (3, 3)):
            raise ScenarioError(f"arm.base_inertia must be 3 numbers or a 3×3 array, got shape {arr.shape}")
        out["base_inertia"] = tuple(arr.tolist()) if arr.ndim == 1 else tuple(tuple(r) for r in arr.tolist())
    if a.base_com is not None:
        arr = np.asarray(a.base_com, dtype=float)
        if arr.shape != (3,):
            raise ScenarioError(f"arm.base_com must be 3 numbers (m), got shape {arr.shape}")
        out["base_com"] = tuple(arr.tolist())
    return out


def _per_joint(where: str, value, n: int) -> np.ndarray:
    """A TOML number or per-joint array as an (n,) array, or a ScenarioError naming ``where``."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ScenarioError(f"{where} has {arr.size} values; this arm has {n} joints: give one number "
                            f"or {n} (one per joint)")
    return arr


def _format_bytes(b: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if b < 1024 or unit == "EiB":
            return f"{b:.3g} {unit}"
        b /= 1024
    return f"{b:.3g} EiB"


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


class Scenario:
    """A validated scenario.  ``spec`` is the plain dict (what a TOML file holds; its
    canonical JSON is the scenario's key), ``config`` the same as typed tables
    (:class:`~dsmc_pin.config.ScenarioFile`, defaults filled in)."""

    config: ScenarioFile
    _controller_arm: ArmTable

    def __init__(self, spec: Mapping, base_dir: str | os.PathLike | None = None):
        self.base_dir = Path(base_dir) if base_dir is not None else None
        # a controller preset's gains are inlined: the spec (and key) holds the gains, not the path
        self.spec = inline_preset(copy.deepcopy(dict(spec)), self.base_dir)
        self._validate()

    # ---------------------------------------------------------------- identity
    @property
    def name(self) -> str:
        return self.spec.get("name", "scenario")

    def canonical_json(self) -> str:
        return canonical_json(self.spec)

    def key(self) -> str:
        """A stable hash of the scenario (used to resume campaigns): :func:`content_key` of the spec."""
        return content_key(self.spec)

    def with_changes(self, changes: Mapping[str, Any]) -> Scenario:
        """A copy with dotted keys replaced, e.g. ``{"controller.gains.rho1": 30}``."""
        spec = copy.deepcopy(self.spec)
        for dotted, value in changes.items():
            node = spec
            parts = dotted.split(".")
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = value
        return Scenario(spec, self.base_dir)

    # ---------------------------------------------------------------- validation
    def _validate(self) -> None:
        s = self.spec
        check_finite(s)
        self.config = c = decode(s, ScenarioFile)      # every key's type and bounds, unknown keys
        # The controller's arm: the keys of [controller_arm] over those of [arm].
        self._controller_arm = c.arm if c.controller_arm is None else \
            decode({**s.get("arm", {}), **s["controller_arm"]}, ArmTable, "controller_arm")
        if c.controller.name not in CONTROLLERS:
            raise ScenarioError(f"controller.name {c.controller.name!r} is unknown; valid: {sorted(CONTROLLERS)}")
        if c.sensors is not None and c.sensor_noise is not None:
            raise ScenarioError("give [sensors] or [sensor_noise], not both ([sensors] has q_std and v_std too)")
        try:
            self.options()          # time steps, durations (and the simulator's bound on plant steps)
        except DsmcError as exc:
            raise ScenarioError(f"scenario {self.name!r}: {exc}") from None
        # Each part is built on its own first, so that an error names the table it comes from.
        parts: list[tuple[str, Callable[[], object]]] = [("[arm]", self.plant),
                                                         ("[controller_arm]", self.controller_arm)]
        parts += [(f"faults[{i}]", functools.partial(lambda f: fault_from_dict(f).resolve(self.plant().joint_names), f))
                  for i, f in enumerate(s.get("faults", []))]
        parts.append(("", self.build))   # the controller, signals and the engine's checks: every value
        for where, make in parts:
            try:
                make()
            except ScenarioError:
                raise
            except (DsmcError, TypeError, ValueError) as exc:
                raise ScenarioError(f"scenario {self.name!r}: {where + ': ' if where else ''}{exc}") from None

    # ---------------------------------------------------------------- resources
    def recorded_bytes(self) -> int:
        """The memory the recorded arrays of one run take, bytes (the simulator's estimate,
        :meth:`~dsmc_pin.simulation.SimOptions.record_bytes`; 0 with record_every = 0)."""
        return int(self.options().record_bytes(self.plant().n, 1))

    def check_resources(self, available: int | None = None) -> None:
        """Refuse a run whose recorded arrays cannot fit in memory, before it starts.

        ``available`` (bytes) defaults to the machine's available memory; the run may
        use at most :data:`MEMORY_FRACTION` of it.  Raises :class:`ScenarioError`
        with the estimate and what to change.
        """
        need = self.recorded_bytes()
        avail = available_memory() if available is None else available
        if avail is None or need <= MEMORY_FRACTION * avail:
            return
        opts = self.options()
        T = -(-opts.periods // opts.record_every)
        raise ScenarioError(
            f"scenario {self.name!r}: recording {T:.3g} samples (duration {opts.duration:g} s / control_dt "
            f"{opts.control_dt:g} s / record_every {opts.record_every}) needs about {_format_bytes(need)}, more "
            f"than {MEMORY_FRACTION:.0%} of the {_format_bytes(avail)} of memory available; raise record_every "
            f"(0 records nothing), raise dt or shorten the run")

    # ---------------------------------------------------------------- building
    def options(self) -> SimOptions:
        c = self.config
        return SimOptions(duration=c.duration, dt=c.dt, control_dt=c.control_dt, integrator=c.integrator,
                          record_every=c.record_every, q_max=c.bounds.q_max, v_max=c.bounds.v_max,
                          metrics=MetricsConfig(steady_from=c.metrics.steady_from, threshold=c.metrics.threshold,
                                                dwell=c.metrics.dwell))

    def plant(self) -> Arm:
        return _build_arm(self.config.arm, self.base_dir)

    def controller_arm(self) -> Arm:
        return _build_arm(self._controller_arm, self.base_dir)

    def build(self, record: bool = True) -> tuple[Arm, Case, SimOptions]:
        """The plant arm, the engine case and the options of this scenario."""
        c = self.config
        plant = self.plant()
        n = plant.n
        controller = _controller_cached(c.controller.name, self.controller_arm(),
                                        canonical_json(c.controller.gains))
        q0 = np.zeros(n) if c.q0 is None else np.asarray(c.q0, dtype=float)
        v0 = np.zeros(n) if c.v0 is None else np.asarray(c.v0, dtype=float)
        ref = self._reference(c.reference, n)
        dist = self._disturbance(c.disturbance, n, c.seed)
        noise = None
        if c.sensor_noise is not None:
            ns = c.sensor_noise
            noise = SensorNoise(_per_joint("sensor_noise.q_std", ns.q_std, n),
                                _per_joint("sensor_noise.v_std", ns.v_std, n),
                                c.seed + 1 if ns.seed is None else ns.seed)
        sensors = None if c.sensors is None else self._sensors(c.sensors, n, c.seed)
        actuators = None if c.actuators is None else self._actuators(c.actuators, n)
        faults = [fault_from_dict(f) for f in self.spec.get("faults", [])]   # the fault classes check values
        opts = self.options()
        diagnosis, accommodate = self._diagnosis(c.diagnosis)
        case = Case(controller, ref, q0, v0, faults, dist, noise, record,
                    {"scenario": self.spec, "scenario_key": self.key(), "scenario_name": self.name},
                    sensors=sensors, actuators=actuators, diagnosis=diagnosis, accommodate=accommodate)
        return plant, prepare_cases(plant, [case], opts)[0], opts

    @staticmethod
    def _sensors(t: SensorsTable, n: int, seed: int) -> Sensors:
        """The ``[sensors]`` table as a :class:`~dsmc_pin.sensors.Sensors` (checked there, keys named);
        a key not given keeps the Sensors default."""
        kw: dict[str, Any] = {k: _per_joint(f"sensors.{k}", getattr(t, k), n)
                              for k in ("q_std", "v_std", "q_bias", "v_bias") if getattr(t, k) is not None}
        if t.counts_per_rev is not None:
            cpr = t.counts_per_rev
            kw["counts_per_rev"] = cpr if isinstance(cpr, int) else list(cpr)
        for k in ("latency", "velocity", "velocity_bandwidth"):
            if getattr(t, k) is not None:
                kw[k] = getattr(t, k)
        return Sensors(seed=seed + 1 if t.seed is None else t.seed, **kw)

    @staticmethod
    def _diagnosis(t: DiagnosisTable | None):
        """The ``[diagnosis]`` table as (DiagnosisParams or None, accommodate)."""
        if t is None or not t.enabled:
            return None, True
        from .diagnosis import DiagnosisParams

        names = {f.name for f in dataclasses.fields(DiagnosisParams)}
        unknown = sorted(set(t.params) - names)
        if unknown:
            raise ScenarioError(f"unknown key(s) {['diagnosis.params.' + k for k in unknown]}; "
                                f"allowed: {sorted(names)}")
        return DiagnosisParams(**t.params), t.accommodate

    @staticmethod
    def _actuators(t: ActuatorsTable, n: int) -> Actuators:
        """The ``[actuators]`` table as an :class:`~dsmc_pin.actuators.Actuators`."""
        lim = t.limit
        return Actuators(limit=lim if lim is None or isinstance(lim, str) else _per_joint("actuators.limit", lim, n),
                         rate_limit=None if t.rate_limit is None else
                         _per_joint("actuators.rate_limit", t.rate_limit, n),
                         bandwidth=None if t.bandwidth is None else _per_joint("actuators.bandwidth", t.bandwidth, n))

    @staticmethod
    def _reference(r: ReferenceTable, n: int):
        if isinstance(r, PaperReferenceTable):
            if n != 2:
                raise ScenarioError(f"reference.type 'paper' is for 2 joints; this arm has {n}: use 'sinusoid'")
            return paper_reference()
        if isinstance(r, ConstantReferenceTable):
            return ConstantReference(_per_joint("reference.q", r.q, n))
        amplitude, frequency, phase, offset = (_per_joint(f"reference.{k}", getattr(r, k), n)
                                               for k in ("amplitude", "frequency", "phase", "offset"))
        return SinusoidReference.make(amplitude, frequency, phase, offset, n=n)

    @staticmethod
    def _disturbance(d: DisturbanceTable, n: int, seed: int):
        if isinstance(d, NoDisturbanceTable):
            return NoDisturbance(n)
        out: SinusoidDisturbance | ConstantDisturbance | RandomDisturbance
        if isinstance(d, PaperDisturbanceTable):
            if n != 2:
                raise ScenarioError(f"disturbance.type 'paper' is for 2 joints; this arm has {n}")
            out = paper_disturbance()
        elif isinstance(d, SinusoidDisturbanceTable):
            amplitude, frequency, phase, offset = (_per_joint(f"disturbance.{k}", getattr(d, k), n)
                                                   for k in ("amplitude", "frequency", "phase", "offset"))
            out = SinusoidDisturbance.make(amplitude, frequency, phase, offset, n=n)
        elif isinstance(d, ConstantDisturbanceTable):
            out = ConstantDisturbance(_per_joint("disturbance.torque", d.torque, n))
        else:
            assert isinstance(d, RandomDisturbanceTable)
            out = RandomDisturbance(_per_joint("disturbance.std", d.std, n), seed if d.seed is None else d.seed,
                                    float(d.hold))
        return out if d.scale == 1.0 else out.scaled(d.scale)

    def run_outcome(self, progress=None):
        """Simulate this scenario; returns the engine's
        :class:`~dsmc_pin.simulation.CaseOutcome` (metrics, divergence, result).

        Checks first that the recorded arrays fit in memory (:meth:`check_resources`).
        ``progress(k, N)``, if given, is called by the simulator with the control
        periods done and in all (see :func:`dsmc_pin.simulation.simulate_batch`).
        """
        self.check_resources()
        plant, case, opts = self.build()
        return simulate_batch(plant, [case], opts, progress=progress)[0]

    def run(self, raise_on_divergence: bool = False):
        """Simulate this scenario; returns its :class:`~dsmc_pin.results.SimulationResult`.

        With ``record_every = 0`` the result holds no samples, only the metrics
        (``result.metrics``) and the outcome.
        """
        from .errors import SimulationDiverged

        out = self.run_outcome()
        if out.diverged and raise_on_divergence:
            raise SimulationDiverged(out.diverged_time, out.diverged_reason)
        return out.result


def _paper_spec(name: str, faulty: bool, controller: str = "dsmc") -> dict:
    spec = {
        "name": name, "duration": paper.DURATION, "dt": paper.DT, "q0": paper.Q0.tolist(),
        "arm": {"kind": "paper"}, "controller": {"name": controller},
        "reference": {"type": "paper"}, "disturbance": {"type": "paper"},
    }
    if faulty:
        spec["faults"] = [f.to_dict() for f in paper_faults()]
    return spec


#: The sensors and actuators of ``paper-realistic``: a 17-bit encoder (2^17 counts per
#: revolution) with 1e-5 rad of white noise, velocity by filtered differentiation in the
#: drive, one control period of latency, and saturation at the URDF's effort limits.
REALISTIC_SENSORS = {"counts_per_rev": 2 ** 17, "q_std": 1e-5, "velocity": "differentiated",
                     "velocity_bandwidth": 200.0, "latency": 1}
REALISTIC_ACTUATORS = {"limit": "urdf"}
#: The ``space-*`` arms: the paper's two-link arm on a 50 kg base, a uniform 1 m cube.
SPACE_BASE = {"kind": "paper", "base": "free-floating", "base_mass": 50.0, "base_inertia": [50.0 / 6.0] * 3}


def _realistic(spec: dict, name: str) -> dict:
    return {**spec, "name": name, "sensors": dict(REALISTIC_SENSORS), "actuators": dict(REALISTIC_ACTUATORS)}


def _diagnosed(spec: dict, faults: list) -> dict:
    return {**spec, "faults": faults, "diagnosis": {"enabled": True, "accommodate": True}}


def _space(spec: dict, name: str) -> dict:
    return {**spec, "name": name, "arm": dict(SPACE_BASE)}


#: Built-in scenarios by name (the paper's experiment ideal and under real conditions,
#: on a fixed and on a free-floating base, and a 6-joint UR5 example).
BUILTIN_SCENARIOS = {
    "paper-fault-free": lambda: _paper_spec("paper-fault-free", False),
    "paper-fault": lambda: _paper_spec("paper-fault", True),
    "paper-realistic": lambda: _realistic(_paper_spec("paper-realistic", True), "paper-realistic"),
    "paper-free-swing": lambda: _diagnosed(_realistic(_paper_spec("paper-free-swing", False), "paper-free-swing"),
                                           [{"type": "loss", "joint": "joint2", "onset": 10.0, "factor": 0.0}]),
    "paper-locked": lambda: _diagnosed(_realistic(_paper_spec("paper-locked", False), "paper-locked"),
                                       [{"type": "locked", "joint": "joint1", "onset": 20.0}]),
    "paper-stuck": lambda: _diagnosed(_realistic(_paper_spec("paper-stuck", False), "paper-stuck"),
                                      [{"type": "stuck", "joint": "joint1", "onset": 20.0, "torque": 30.0}]),
    "space-paper-fault": lambda: _space(_paper_spec("space-paper-fault", True), "space-paper-fault"),
    "space-paper-realistic": lambda: _realistic(_space(_paper_spec("space-paper-realistic", True),
                                                       "space-paper-realistic"), "space-paper-realistic"),
    "ur5-fault": lambda: {
        "name": "ur5-fault", "duration": 10.0, "dt": 1e-3,
        "q0": [0.0, -1.2, 1.2, -1.5, -1.5, 0.0],
        "arm": {"kind": "example-robot-data", "name": "ur5"}, "controller": {"name": "dsmc"},
        "reference": {"type": "sinusoid", "amplitude": [0.4, 0.3, 0.3, 0.4, 0.4, 0.5],
                      "frequency": [1.0, 1.2, 1.4, 1.6, 1.8, 2.0], "phase": 0.0,
                      "offset": [0.0, -1.2, 1.2, -1.5, -1.5, 0.0]},
        "disturbance": {"type": "sinusoid", "amplitude": 0.5, "frequency": 3.141592653589793, "phase": 0.0},
        "faults": [{"type": "loss", "joint": 1, "onset": 4.0, "factor": 0.5},
                   {"type": "loss", "joint": 2, "onset": 6.0, "factor": 0.6},
                   {"type": "bias", "joint": 4, "onset": 7.0, "bias": 2.0}],
    },
}

#: One line about each built-in scenario (``dsmc-pin list`` adds its arm, sensors and faults).
BUILTIN_DESCRIPTIONS = {
    "paper-fault-free": "the paper's Section 4 experiment without faults",
    "paper-fault": "the paper's Section 4 experiment: two losses of effectiveness under its disturbance",
    "paper-realistic": "paper-fault under real conditions (quantising, noisy, late encoder; torque limits)",
    "paper-free-swing": "a free-swinging joint (k = 0) under real conditions",
    "paper-locked": "a locked joint under real conditions",
    "paper-stuck": "an actuator stuck at a constant torque under real conditions",
    "space-paper-fault": "paper-fault with the arm on a free-floating base (a space manipulator)",
    "space-paper-realistic": "paper-realistic on the free-floating base",
    "ur5-fault": "example-robot-data's 6-joint UR5: two losses and a bias",
}


def builtin_scenario(name: str, **changes) -> Scenario:
    """A built-in scenario by name, with optional dotted-key changes."""
    if name not in BUILTIN_SCENARIOS:
        raise UnknownNameError(f"unknown scenario {name!r}; built-in scenarios: {sorted(BUILTIN_SCENARIOS)}")
    sc = Scenario(BUILTIN_SCENARIOS[name]())
    return sc.with_changes(changes) if changes else sc


def load_scenario(name_or_path: str | os.PathLike) -> Scenario:
    """A built-in scenario name or a TOML scenario file."""
    s = str(name_or_path)
    if s in BUILTIN_SCENARIOS:
        return builtin_scenario(s)
    from .paths import check_path_length

    p = check_path_length(s, "scenario", ScenarioError)
    if p.suffix == ".toml" or p.exists():
        spec = load_toml(p)
        spec.setdefault("name", p.stem)
        return Scenario(spec, base_dir=p.parent)
    raise UnknownNameError(f"unknown scenario {s!r}: not a built-in ({sorted(BUILTIN_SCENARIOS)}) "
                           "and not a .toml file")
