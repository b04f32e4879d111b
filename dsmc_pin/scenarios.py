"""Scenarios: everything one simulation needs, as a plain dict (TOML file) or built in.

A scenario is validated completely when it is created (unknown keys, wrong types,
impossible values are refused with the key named), so a bad file fails before any
simulation starts.  The schema is the tables below (``_TOP``, ``_ARM``, ...); each key
carries its type and its meaning, and :func:`schema_markdown` renders them as the
reference in the README ("Scenario files"), so the documentation cannot drift from
the checks.  An example:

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

To add a table (say ``[sensors]``): describe its keys in a dict of :class:`Key`, add
it to ``_TOP`` and to ``_TABLES`` (checked by :func:`check_table`) and, if it has a
selector, to ``_TYPED``; the README reference follows from :func:`schema_markdown`.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from . import paper
from .actuators import Actuators
from .arm import Arm, ArmSource
from .controllers import CONTROLLERS, make_controller
from .disturbances import (
    ConstantDisturbance,
    NoDisturbance,
    RandomDisturbance,
    SinusoidDisturbance,
    paper_disturbance,
)
from .errors import DsmcError, ScenarioError, UnknownNameError
from .faults import FAULT_TYPES, fault_from_dict, paper_faults
from .metrics import MetricsConfig
from .references import ConstantReference, SinusoidReference, paper_reference
from .sensors import SensorNoise, Sensors
from .simulation import Case, SimOptions, simulate_batch

__all__ = ["Scenario", "BUILTIN_SCENARIOS", "builtin_scenario", "load_scenario", "load_toml", "build_arm",
           "check_table", "schema_markdown", "Key", "MEMORY_FRACTION"]


class Key(NamedTuple):
    """One key of a scenario table: the accepted TOML types and what it means (with units)."""

    types: Any
    doc: str = ""
    required: bool = False


_NUM = (int, float)
_NUMS = (int, float, list)      # a number for every joint, or one number per joint
_TOP = {
    "name": Key(str, "name of the run (default: the file name without `.toml`)"),
    "duration": Key(_NUM, "simulated time, s (default 40); an integer multiple of `control_dt`"),
    "dt": Key(_NUM, "plant integration step, s (default 0.001)"),
    "control_dt": Key(_NUM, "controller period, s, an integer multiple of `dt` (default `dt`)"),
    "integrator": Key(str, "`rk4` (default) or `euler` (semi-implicit)"),
    "q0": Key(list, "initial joint positions, rad, one per joint (default zeros)"),
    "v0": Key(list, "initial joint velocities, rad/s, one per joint (default zeros)"),
    "seed": Key(int, "integer >= 0 seeding random disturbances and sensor noise (default 0)"),
    "record_every": Key(int, "record one sample every this many control periods (default 1); "
                             "0 records nothing: only `metrics.json` is written"),
    "arm": Key(dict, "the plant (table below; default the paper's two-link arm)"),
    "controller_arm": Key(dict, "the controller's model of the arm (model mismatch): keys of `[arm]`; "
                                "keys not given are taken from `[arm]`"),
    "controller": Key(dict, "the control law and its gains"),
    "reference": Key(dict, "the desired trajectory q_d(t) (default `type = \"paper\"`)"),
    "disturbance": Key(dict, "the external torque u_d(t) (default `type = \"none\"`)"),
    "sensors": Key(dict, "the sensor stage: encoder, noise, bias, latency, velocity (default ideal)"),
    "actuators": Key(dict, "the actuator stage: saturation, rate limit, lag (default ideal)"),
    "diagnosis": Key(dict, "the fault diagnosis stage beside the controller and the accommodation "
                           "(default off; see `docs/diagnosis.md`)"),
    "sensor_noise": Key(dict, "white noise only on the measured q and q̇ (older form of `[sensors]`; "
                              "give one of the two)"),
    "faults": Key(list, "actuator faults, `[[faults]]`, any number"),
    "bounds": Key(dict, "divergence bounds"),
    "metrics": Key(dict, "metric settings"),
}
_ARM = {
    "kind": Key(str, "`paper` (default) | `urdf` | `example-robot-data`"),
    "name": Key(str, "robot name (`example-robot-data`, e.g. `ur5`) or URDF path relative to the "
                     "scenario file (`urdf`)"),
    "package_dirs": Key(list, "folders (strings) searched for `package://` meshes, relative to the scenario file"),
    "locked_joints": Key((list, dict), "joints fixed in place: a list of names (locked at the neutral "
                                       "position) or a table `{name = angle in rad}`"),
    "gravity": Key(list, "gravity vector, m/s² (default the model's, [0, 0, −9.8] for the paper's arm)"),
    "mass_scale": Key(_NUMS, "factor on every link's mass and inertia: one number, or one per joint"),
    "friction": Key(dict, "joint friction `{viscous, coulomb, coulomb_velocity}` (table below)"),
    "base": Key(str, "`fixed` (default) or `free-floating`: the arm on a floating spacecraft "
                     "(Pinocchio free-flyer root; gravity then defaults to zero)"),
    "base_mass": Key(_NUM, "floating base's mass, kg > 0 (default the URDF root link's)"),
    "base_inertia": Key(list, "floating base's inertia about its COM, kg·m²: 3 diagonal entries or a 3×3 "
                              "array (default the URDF root link's)"),
    "base_com": Key(list, "floating base's COM in the root link frame, m (default the URDF root link's)"),
}
_FRICTION = {
    "viscous": Key(_NUMS, "viscous coefficient, N·m·s/rad, one number or one per joint"),
    "coulomb": Key(_NUMS, "Coulomb torque, N·m, one number or one per joint"),
    "coulomb_velocity": Key(_NUM, "velocity below which Coulomb friction is smoothed (tanh), rad/s (default 0.01)"),
}
_CONTROLLER = {
    "name": Key(str, "a registered controller (`dsmc-pin list`; default `dsmc`)"),
    "gains": Key(dict, "overrides of the controller's default gains, `{name = value}`"),
}
_SIN = {
    "amplitude": Key(_NUMS, "amplitude a, one number or one per joint"),
    "frequency": Key(_NUMS, "angular frequency ω, rad/s"),
    "phase": Key(_NUMS, "phase φ, rad"),
    "offset": Key(_NUMS, "offset c"),
}
_SCALE = Key(_NUM, "amplitude multiplier >= 0 (default 1; 0 switches the disturbance off)")
#: Tables with a selector key ``type``: type -> that type's own keys.
_REFERENCE = {
    "paper": {},
    "sinusoid": {k: Key(v.types, v.doc.replace("offset c", "offset c, rad").replace("amplitude a", "amplitude a, rad"))
                 for k, v in _SIN.items()},
    "constant": {"q": Key(list, "the constant desired position, rad, one per joint", required=True)},
}
_DISTURBANCE = {
    "none": {},
    "paper": {"scale": _SCALE},
    "sinusoid": {**{k: Key(v.types, v.doc.replace("offset c", "offset c, N·m")
                           .replace("amplitude a", "amplitude a, N·m"))
                    for k, v in _SIN.items()}, "scale": _SCALE},
    "constant": {"torque": Key(list, "the constant torque, N·m, one per joint", required=True), "scale": _SCALE},
    "random": {"std": Key(_NUMS, "standard deviation, N·m, one number or one per joint"),
               "hold": Key(_NUM, "each sample is held this long, s (default 0.001)"),
               "seed": Key(int, "integer >= 0 (default the top-level `seed`)"), "scale": _SCALE},
}
_TYPED = {"reference": (_REFERENCE, "paper"), "disturbance": (_DISTURBANCE, "none")}
_TYPED_DOC = {
    "reference": {"paper": "the paper's q_d = [cos πt, sin πt] (two-joint arms only)",
                  "sinusoid": "q_d,i = c_i + a_i sin(ω_i t + φ_i)", "constant": "q_d = q"},
    "disturbance": {"none": "no disturbance", "paper": "the paper's u_d = [0.5 cos πt, 0.5 sin πt], N·m",
                    "sinusoid": "u_d,i = c_i + a_i sin(ω_i t + φ_i)", "constant": "u_d = torque",
                    "random": "seeded Gaussian torque noise"},
}
_NOISE = {
    "q_std": Key(_NUMS, "standard deviation on q, rad, one number or one per joint"),
    "v_std": Key(_NUMS, "standard deviation on q̇, rad/s, one number or one per joint"),
    "seed": Key(int, "integer >= 0 (default the top-level `seed` + 1)"),
}
_SENSORS = {
    "counts_per_rev": Key((int, list), "encoder counts per revolution, integer > 0, one or one per joint "
                                       "(default none: no quantisation)"),
    "q_std": Key(_NUMS, "white noise on q, rad, >= 0 (default 0)"),
    "v_std": Key(_NUMS, "white noise on a measured q̇, rad/s, >= 0 (default 0)"),
    "q_bias": Key(_NUMS, "constant offset on q, rad (default 0)"),
    "v_bias": Key(_NUMS, "constant offset on a measured q̇, rad/s (default 0)"),
    "latency": Key(int, "whole control periods between sampling and the controller, >= 0 (default 0)"),
    "velocity": Key(str, "`measured` (default: q̇ + noise) or `differentiated` (filtered backward "
                         "difference of the measured q, as a drive does)"),
    "velocity_bandwidth": Key(_NUM, "bandwidth of that differentiation filter, rad/s > 0 (default 200)"),
    "seed": Key(int, "integer >= 0 (default the top-level `seed` + 1)"),
}
_ACTUATORS = {
    "limit": Key((str, int, float, list), "saturation torque, N·m > 0, one or one per joint, or `\"urdf\"` "
                                          "for the URDF's effort limits (default none)"),
    "rate_limit": Key(_NUMS, "largest rate of the saturated command, N·m/s > 0 (default none)"),
    "bandwidth": Key(_NUMS, "first-order actuator lag, rad/s > 0 (default none: no lag)"),
}
_DIAGNOSIS = {
    "enabled": Key(bool, "run the diagnosis stage (default true when the table is given)"),
    "accommodate": Key(bool, "let the controller reconfigure on a diagnosed free swing, stuck or locked "
                             "joint (default true)"),
    "params": Key(dict, "overrides of `dsmc_pin.diagnosis.DiagnosisParams`, `{name = value}`"),
}
_BOUNDS = {
    "q_max": Key(_NUM, "the run is stopped as diverged when some |q_i| exceeds this, rad (default 1000)"),
    "v_max": Key(_NUM, "… or some |q̇_i| exceeds this, rad/s (default 10000)"),
}
_METRICS = {
    "steady_from": Key(_NUM, "start of the steady-state window, s, >= 0 (default 2)"),
    "threshold": Key(_NUM, "error band for `recovery_time`, rad, > 0 (default 0.01)"),
}
#: Plain (untyped) tables of the top level, checked by ``check_table``.
_TABLES = {"arm": _ARM, "controller_arm": _ARM, "controller": _CONTROLLER, "sensor_noise": _NOISE,
           "sensors": _SENSORS, "actuators": _ACTUATORS, "diagnosis": _DIAGNOSIS,
           "bounds": _BOUNDS, "metrics": _METRICS}
#: Meaning of the fault fields (dsmc_pin.faults), for the reference.
_FAULT_DOCS = {
    "joint": "URDF joint name (e.g. `\"joint2\"`) or 0-based joint index",
    "onset": "time the fault starts, s",
    "end": "time the fault ends, s (default: never)",
    "factor": "effectiveness k in [0, 1] (0 total loss, 1 healthy)",
    "torque": "the torque the stuck actuator delivers, N·m",
    "bias": "torque added to the command, N·m",
    "period": "period of the on/off cycle, s",
    "duty": "fraction of each period during which the loss acts, in (0, 1]",
    "rate": "decrease of k per second, 1/s",
    "floor": "k never drifts below this, in [0, 1]",
}
#: The largest share of the machine's available memory that a run's recorded arrays may take.
MEMORY_FRACTION = 0.5


def _types(expected):
    return expected.types if isinstance(expected, Key) else expected


def _tname(t) -> str:
    ts = _types(t)
    ts = ts if isinstance(ts, tuple) else (ts,)
    if int in ts and float in ts:       # integers are numbers
        ts = tuple(x for x in ts if x is not int)
    names = {int: "an integer", float: "a number", str: "a string", list: "an array", dict: "a table",
             bool: "a boolean"}
    return " or ".join(dict.fromkeys(names.get(x, x.__name__) for x in ts))


def check_table(where: str, table: Any, schema: Mapping[str, Any], numeric_lists: bool = True) -> None:
    """Check a TOML table against ``{key: type, tuple of types or Key}``.

    Unknown keys, wrong types, booleans where numbers are expected and non-finite
    numbers raise :class:`ScenarioError` naming the dotted key.  With
    ``numeric_lists``, arrays must hold finite numbers (except the keys that hold
    tables or names).  Used by scenario and campaign files alike.
    """
    _check_table(where, table, schema, numeric_lists)


def _check_table(where: str, table: Any, schema: Mapping[str, Any], numeric_lists: bool = True) -> None:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where} must be a table, got {type(table).__name__}")
    pre = f"{where}." if where else ""
    for key, value in table.items():
        if key not in schema:
            raise ScenarioError(f"unknown key {pre + key!r}; allowed keys here: {sorted(schema)}")
        expected = _types(schema[key])
        if isinstance(value, bool) and expected is not bool:
            raise ScenarioError(f"{pre}{key} must be {_tname(expected)}, got a boolean")
        if not isinstance(value, expected):
            raise ScenarioError(f"{pre}{key} must be {_tname(expected)}, got {type(value).__name__} {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ScenarioError(f"{pre}{key} must be finite, got {value!r}")
        if isinstance(value, list) and key in ("package_dirs", "locked_joints"):
            for x in value:
                if not isinstance(x, str):
                    what = "folder names" if key == "package_dirs" else "joint names"
                    raise ScenarioError(f"{pre}{key} must hold strings ({what}), got {x!r}")
        elif numeric_lists and isinstance(value, list) and key != "faults":
            for x in value:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise ScenarioError(f"{pre}{key} must hold finite numbers, got {x!r}")
    for key, expected in schema.items():
        if isinstance(expected, Key) and expected.required and key not in table:
            raise ScenarioError(f"{pre}{key} is required here ({expected.doc})")


def load_toml(path: str | os.PathLike) -> dict:
    """Parse a TOML file into a dict; errors name the file and line.

    Refuses a file that is not UTF-8 (TOML files are), that nests arrays or tables
    too deeply to parse, or that holds no key at all.
    """
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # Python 3.10
        import tomli as tomllib
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"file not found: {str(p)!r}")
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
def _arm_cached(source_json: str) -> Arm:
    return Arm.from_source(json.loads(source_json))


def build_arm(spec: Mapping, base_dir: Path | None = None) -> Arm:
    """Build (and cache per process) the arm of an ``[arm]`` table."""
    return _arm_cached(json.dumps(_arm_source(spec, base_dir).to_dict(), sort_keys=True))


def _arm_source(spec: Mapping, base_dir: Path | None) -> ArmSource:
    kind = spec.get("kind", "paper")
    if kind not in ("paper", "urdf", "example-robot-data"):
        raise ScenarioError(f"arm.kind must be 'paper', 'urdf' or 'example-robot-data', got {kind!r}")
    name = spec.get("name", "")
    if kind != "paper" and not name:
        raise ScenarioError(f"arm.name is required for arm.kind = {kind!r} (a robot name or URDF path)")
    if kind == "urdf" and base_dir is not None and not os.path.isabs(name):
        name = str((base_dir / name).resolve())
    pkg = [str(x) if base_dir is None or os.path.isabs(x) else str((base_dir / x).resolve())
           for x in spec.get("package_dirs", ())]
    locked = spec.get("locked_joints") or {}
    fr = spec.get("friction")
    friction = None
    if fr:
        _check_table("arm.friction", fr, _FRICTION)
        friction = (tuple(np.atleast_1d(fr.get("viscous", 0.0)).tolist()),
                    tuple(np.atleast_1d(fr.get("coulomb", 0.0)).tolist()), float(fr.get("coulomb_velocity", 1e-2)))
    ms = spec.get("mass_scale")
    return ArmSource(kind=kind, name=name, package_dirs=tuple(pkg),
                     locked_joints=tuple((locked if isinstance(locked, dict) else {k: None for k in locked}).items())
                     if locked else (),
                     gravity=None if spec.get("gravity") is None else tuple(float(x) for x in spec["gravity"]),
                     mass_scale=None if ms is None else tuple(np.atleast_1d(ms).astype(float).tolist()),
                     friction=friction, **_base_fields(spec))


def _base_fields(spec: Mapping) -> dict:
    """The floating-base keys of an ``[arm]`` table as ArmSource fields (checked by the arm)."""
    base = spec.get("base", "fixed")
    if base not in ("fixed", "free-floating"):
        raise ScenarioError(f"arm.base must be 'fixed' or 'free-floating', got {base!r}")
    extra = [k for k in ("base_mass", "base_inertia", "base_com") if k in spec]
    if base == "fixed":
        if extra:
            raise ScenarioError(f"arm.{extra[0]} is for a floating base: set arm.base = 'free-floating'")
        return {}
    out: dict = {"base": base}
    if "base_mass" in spec:
        out["base_mass"] = float(spec["base_mass"])
    if "base_inertia" in spec:
        arr = np.asarray(spec["base_inertia"], dtype=float)
        if arr.shape not in ((3,), (3, 3)):
            raise ScenarioError(f"arm.base_inertia must be 3 numbers or a 3×3 array, got shape {arr.shape}")
        out["base_inertia"] = tuple(arr.tolist()) if arr.ndim == 1 else tuple(tuple(r) for r in arr.tolist())
    if "base_com" in spec:
        arr = np.asarray(spec["base_com"], dtype=float)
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
    """A validated scenario.  ``spec`` is the plain dict (what a TOML file holds)."""

    def __init__(self, spec: Mapping, base_dir: str | os.PathLike | None = None):
        self.spec = copy.deepcopy(dict(spec))
        self.base_dir = Path(base_dir) if base_dir is not None else None
        self._validate()

    # ---------------------------------------------------------------- identity
    @property
    def name(self) -> str:
        return self.spec.get("name", "scenario")

    def canonical_json(self) -> str:
        return json.dumps(self.spec, sort_keys=True, separators=(",", ":"), default=float)

    def key(self) -> str:
        """A stable hash of the scenario (used to resume campaigns)."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]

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
        _check_table("", s, _TOP)
        for name, schema in _TABLES.items():
            if name in s:
                _check_table(name, s[name], schema)
        for name, (schemas, default) in _TYPED.items():
            self._check_typed(name, s.get(name, {"type": default}), schemas)
        ctrl = s.get("controller", {})
        if ctrl.get("name", "dsmc") not in CONTROLLERS:
            raise ScenarioError(f"controller.name {ctrl.get('name')!r} is unknown; valid: {sorted(CONTROLLERS)}")
        if "sensors" in s and "sensor_noise" in s:
            raise ScenarioError("give [sensors] or [sensor_noise], not both ([sensors] has q_std and v_std too)")
        self._check_values(s)
        try:
            self.options()          # time steps, durations (and the simulator's bound on plant steps)
        except DsmcError as exc:
            raise ScenarioError(f"scenario {self.name!r}: {exc}") from None
        for where in ("arm", "controller_arm"):
            locked = s.get(where, {}).get("locked_joints")
            for name, angle in (locked.items() if isinstance(locked, dict) else ()):
                if isinstance(angle, bool) or not isinstance(angle, (int, float)) or not math.isfinite(angle):
                    raise ScenarioError(f"{where}.locked_joints.{name} must be a finite angle in rad, got {angle!r}")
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

    @staticmethod
    def _check_values(s: dict) -> None:
        """The value rules of :meth:`_validate` that the table schemas do not express
        (seeds, metrics, the disturbance scale, fault tables and types)."""
        for where, table in (("", s), ("disturbance", s.get("disturbance", {})),
                             ("sensor_noise", s.get("sensor_noise", {})), ("sensors", s.get("sensors", {}))):
            if "seed" in table and table["seed"] < 0:
                raise ScenarioError(f"{where + '.' if where else ''}seed must be an integer >= 0, got {table['seed']}")
        m = s.get("metrics", {})
        if m.get("steady_from", 0.0) < 0:
            raise ScenarioError(f"metrics.steady_from must be >= 0 s, got {m['steady_from']!r}")
        if "threshold" in m and not m["threshold"] > 0:
            raise ScenarioError(f"metrics.threshold must be > 0 rad, got {m['threshold']!r}")
        scale = s.get("disturbance", {}).get("scale", 1.0)
        if scale < 0:
            raise ScenarioError(f"disturbance.scale must be >= 0 (an amplitude multiplier; flip a sign with "
                                f"the amplitude or phase), got {scale!r}")
        for i, f in enumerate(s.get("faults", [])):
            if not isinstance(f, dict):
                raise ScenarioError(f"faults[{i}] must be a table, got {type(f).__name__}")
            if f.get("type") not in FAULT_TYPES:
                raise ScenarioError(f"faults[{i}].type {f.get('type')!r} is unknown; valid: {sorted(FAULT_TYPES)}")

    @staticmethod
    def _check_typed(where, table, schemas):
        if not isinstance(table, dict):
            raise ScenarioError(f"{where} must be a table, got {type(table).__name__}")
        valid = " | ".join(repr(k) for k in schemas)
        if "type" not in table:
            if "kind" in table:
                raise ScenarioError(f"[{where}] has the key 'kind'; the selector key of [{where}] is 'type' "
                                    f"(type = {valid})")
            raise ScenarioError(f"[{where}] needs its selector key 'type' (type = {valid})")
        kind = table["type"]
        if kind not in schemas:
            raise ScenarioError(f"{where}.type {kind!r} is unknown; valid: {valid}")
        rest = {k: v for k, v in table.items() if k != "type"}
        allowed = schemas[kind]
        for k in rest:
            if k not in allowed:
                hint = " (the selector key is 'type', which is given)" if k == "kind" else ""
                raise ScenarioError(f"unknown key '{where}.{k}' for {where}.type = {kind!r}{hint}; "
                                    f"allowed keys: {['type', *sorted(allowed)]}")
        _check_table(where, rest, allowed)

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
        s = self.spec
        b, m = s.get("bounds", {}), s.get("metrics", {})
        return SimOptions(duration=s.get("duration", paper.DURATION), dt=s.get("dt", paper.DT),
                          control_dt=s.get("control_dt"), integrator=s.get("integrator", "rk4"),
                          record_every=s.get("record_every", 1),
                          q_max=b.get("q_max", 1e3), v_max=b.get("v_max", 1e4),
                          metrics=MetricsConfig(**{k: float(v) for k, v in m.items()}))

    def plant(self) -> Arm:
        return build_arm(self.spec.get("arm", {"kind": "paper"}), self.base_dir)

    def controller_arm(self) -> Arm:
        if "controller_arm" not in self.spec:
            return self.plant()
        merged = {**self.spec.get("arm", {"kind": "paper"}), **self.spec["controller_arm"]}
        return build_arm(merged, self.base_dir)

    def build(self, record: bool = True) -> tuple[Arm, Case, SimOptions]:
        """The plant arm, the engine case and the options of this scenario."""
        s = self.spec
        plant = self.plant()
        n = plant.n
        ctrl = s.get("controller", {})
        controller = make_controller(ctrl.get("name", "dsmc"), self.controller_arm(), **ctrl.get("gains", {}))
        seed = int(s.get("seed", 0))
        q0 = np.asarray(s.get("q0", np.zeros(n)), dtype=float)
        v0 = np.asarray(s.get("v0", np.zeros(n)), dtype=float)
        ref = self._reference(s.get("reference", {"type": "paper"}), n)
        dist = self._disturbance(s.get("disturbance", {"type": "none"}), n, seed)
        noise = None
        if "sensor_noise" in s:
            ns = s["sensor_noise"]
            noise = SensorNoise(_per_joint("sensor_noise.q_std", ns.get("q_std", 0.0), n),
                                _per_joint("sensor_noise.v_std", ns.get("v_std", 0.0), n),
                                int(ns.get("seed", seed + 1)))
        sensors = self._sensors(s["sensors"], n, seed) if "sensors" in s else None
        actuators = self._actuators(s["actuators"], n) if "actuators" in s else None
        faults = [fault_from_dict(f) for f in s.get("faults", [])]
        opts = self.options()
        diagnosis, accommodate = self._diagnosis(s.get("diagnosis"))
        case = Case(controller, ref, q0, v0, faults, dist, noise, record,
                    {"scenario": self.spec, "scenario_key": self.key(), "scenario_name": self.name},
                    sensors=sensors, actuators=actuators, diagnosis=diagnosis, accommodate=accommodate)
        from .simulation import prepare_cases

        prepare_cases(plant, [case], opts)
        return plant, case, opts

    @staticmethod
    def _sensors(t, n, seed) -> Sensors:
        """The ``[sensors]`` table as a :class:`~dsmc_pin.sensors.Sensors` (checked there, keys named)."""
        kw: dict[str, Any] = {k: _per_joint(f"sensors.{k}", t[k], n)
                              for k in ("q_std", "v_std", "q_bias", "v_bias") if k in t}
        if "counts_per_rev" in t:
            c = t["counts_per_rev"]
            kw["counts_per_rev"] = c if isinstance(c, int) else list(c)
        for k in ("latency", "velocity", "velocity_bandwidth"):
            if k in t:
                kw[k] = t[k]
        return Sensors(seed=int(t.get("seed", seed + 1)), **kw)

    @staticmethod
    def _diagnosis(t):
        """The ``[diagnosis]`` table as (DiagnosisParams or None, accommodate)."""
        if t is None or not t.get("enabled", True):
            return None, True
        from .diagnosis import DiagnosisParams

        params = dict(t.get("params", {}))
        names = {f.name for f in dataclasses.fields(DiagnosisParams)}
        unknown = sorted(set(params) - names)
        if unknown:
            raise ScenarioError(f"unknown key(s) {['diagnosis.params.' + k for k in unknown]}; "
                                f"allowed: {sorted(names)}")
        return DiagnosisParams(**params), bool(t.get("accommodate", True))

    @staticmethod
    def _actuators(t, n) -> Actuators:
        """The ``[actuators]`` table as an :class:`~dsmc_pin.actuators.Actuators`."""
        lim = t.get("limit")
        if lim is not None and not isinstance(lim, str):
            lim = _per_joint("actuators.limit", lim, n)
        return Actuators(limit=lim, rate_limit=None if "rate_limit" not in t else
                         _per_joint("actuators.rate_limit", t["rate_limit"], n),
                         bandwidth=None if "bandwidth" not in t else
                         _per_joint("actuators.bandwidth", t["bandwidth"], n))

    @staticmethod
    def _reference(r, n):
        kind = r.get("type", "paper")
        if kind == "paper":
            if n != 2:
                raise ScenarioError(f"reference.type 'paper' is for 2 joints; this arm has {n}: use 'sinusoid'")
            return paper_reference()
        if kind == "constant":
            return ConstantReference(_per_joint("reference.q", r["q"], n))
        amplitude, frequency, phase, offset = (_per_joint(f"reference.{k}", r.get(k, 0.0), n)
                                               for k in ("amplitude", "frequency", "phase", "offset"))
        return SinusoidReference.make(amplitude, frequency, phase, offset, n=n)

    @staticmethod
    def _disturbance(d, n, seed):
        kind = d.get("type", "none")
        scale = float(d.get("scale", 1.0))
        if kind == "none":
            return NoDisturbance(n)
        out: SinusoidDisturbance | ConstantDisturbance | RandomDisturbance
        if kind == "paper":
            if n != 2:
                raise ScenarioError(f"disturbance.type 'paper' is for 2 joints; this arm has {n}")
            out = paper_disturbance()
        elif kind == "sinusoid":
            amplitude, frequency, phase, offset = (_per_joint(f"disturbance.{k}", d.get(k, 0.0), n)
                                                   for k in ("amplitude", "frequency", "phase", "offset"))
            out = SinusoidDisturbance.make(amplitude, frequency, phase, offset, n=n)
        elif kind == "constant":
            out = ConstantDisturbance(_per_joint("disturbance.torque", d["torque"], n))
        else:
            out = RandomDisturbance(_per_joint("disturbance.std", d.get("std", 0.0), n), int(d.get("seed", seed)),
                                    float(d.get("hold", 1e-3)))
        return out if scale == 1.0 else out.scaled(scale)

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


# ----------------------------------------------------------------------------- reference
def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _key_rows(schema: Mapping[str, Key], prefix: str = "") -> list[str]:
    return [f"| `{prefix}{k}` | {_tname(v)} | {_cell(v.doc)}{' **(required)**' if v.required else ''} |"
            for k, v in schema.items()]


def _fault_field_rows(cls) -> list[str]:
    rows = []
    for f in dataclasses.fields(cls):
        if f.name in ("joint", "onset", "end"):
            continue
        default = "" if f.default is dataclasses.MISSING else f" (default {f.default!r})"
        rows.append(f"`{f.name}`: {_FAULT_DOCS.get(f.name, 'see `dsmc_pin.faults`')}{default}")
    return rows


def schema_markdown() -> str:
    """The scenario-file reference (markdown) rendered from the schema tables of this module.

    The README's "Scenario files" section holds exactly this text (a test checks it).
    """
    head = "| key | type | meaning |\n|---|---|---|"
    out = ["Top level:", "", head, *_key_rows(_TOP), ""]
    out += ["`[arm]` and `[controller_arm]`:", "", head, *_key_rows(_ARM), *_key_rows(_FRICTION, "friction."), ""]
    out += ["`[controller]`:", "", head, *_key_rows(_CONTROLLER), ""]
    for where, (schemas, default) in _TYPED.items():
        out += [f"`[{where}]`: the selector key is `type` (default `{default}`); the keys of each type:", "",
                "| `type` | meaning | keys |", "|---|---|---|"]
        for kind, keys in schemas.items():
            ks = "; ".join(f"`{k}`{' (required)' if v.required else ''}: {_cell(v.doc)}" for k, v in keys.items())
            out.append(f"| `{kind}` | {_cell(_TYPED_DOC[where][kind])} | {ks or '–'} |")
        out.append("")
    out += ["`[sensors]` (dsmc_pin/sensors.py: noise, then quantisation, then bias, then latency):", "", head,
            *_key_rows(_SENSORS), ""]
    out += ["`[actuators]` (dsmc_pin/actuators.py: saturation, then rate limit, then lag; faults act after):",
            "", head, *_key_rows(_ACTUATORS), ""]
    out += ["`[diagnosis]` (dsmc_pin/diagnosis.py; needs a controller with a momentum residual, e.g. `dsmc`):",
            "", head, *_key_rows(_DIAGNOSIS), ""]
    out += ["`[sensor_noise]`:", "", head, *_key_rows(_NOISE), ""]
    out += [("`[[faults]]` (any number; on one joint they combine as documented in `dsmc_pin/faults.py`): "
             "every fault has `type`, `joint`, `onset` (required) and `end`:"), "", head,
            f"| `type` | a string | {_cell(' | '.join(f'`{k}`' for k in FAULT_TYPES))} |",
            f"| `joint` | an integer or a string | {_FAULT_DOCS['joint']} **(required)** |",
            f"| `onset` | a number | {_FAULT_DOCS['onset']} **(required)** |",
            f"| `end` | a number | {_FAULT_DOCS['end']} |", "",
            "| `type` | model | its own keys |", "|---|---|---|"]
    for kind, cls in FAULT_TYPES.items():
        doc = " ".join(x.strip() for x in (cls.__doc__ or "").strip().split("\n\n")[0].splitlines())
        doc = doc.replace("``", "`")
        out.append(f"| `{kind}` | {_cell(doc)} | {_cell('; '.join(_fault_field_rows(cls))) or '–'} |")
    out += ["", "`[bounds]`:", "", head, *_key_rows(_BOUNDS), ""]
    out += ["`[metrics]`:", "", head, *_key_rows(_METRICS)]
    return "\n".join(out) + "\n"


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
    p = Path(s)
    if p.suffix == ".toml" or p.exists():
        spec = load_toml(p)
        spec.setdefault("name", p.stem)
        return Scenario(spec, base_dir=p.parent)
    raise UnknownNameError(f"unknown scenario {s!r}: not a built-in ({sorted(BUILTIN_SCENARIOS)}) "
                           "and not a .toml file")
