"""Scenarios: everything one simulation needs, as a plain dict (TOML file) or built in.

A scenario is validated completely when it is created (unknown keys, wrong types,
impossible values are refused with the key named), so a bad file fails before any
simulation starts.  The schema (README, "Scenario files"):

.. code-block:: toml

    name = "my-run"            # optional
    duration = 40.0            # s
    dt = 0.001                 # plant step, s
    control_dt = 0.001         # controller period, s (multiple of dt; default dt)
    integrator = "rk4"         # or "euler"
    q0 = [0.5, 0.0]            # rad (default: zeros)
    v0 = [0.0, 0.0]            # rad/s (default: zeros)
    seed = 0                   # seeds random disturbances and sensor noise

    [arm]                      # the plant
    kind = "paper"             # "paper" | "urdf" | "example-robot-data"
    name = "ur5"               # robot name, or URDF path (relative to the file)
    locked_joints = ["panda_finger_joint1"]   # or a table {name = value}
    gravity = [0, 0, -9.8]
    mass_scale = 1.0           # or one factor per joint
    friction = { viscous = [0.1, 0.1], coulomb = [0.0, 0.0] }

    [controller_arm]           # optional, the controller's model (model mismatch); same keys
    mass_scale = 1.05          # keys not given are taken from [arm]

    [controller]
    name = "dsmc"              # see dsmc_pin.controllers.CONTROLLERS
    gains = { lam_e = 8.0 }    # overrides of the controller's defaults

    [reference]                # "paper" | "sinusoid" | "constant"
    type = "sinusoid"
    amplitude = [1.0, 1.0]     # rad
    frequency = 3.141592653589793   # rad/s
    phase = [1.5707963267948966, 0.0]
    offset = [0.0, 0.0]

    [disturbance]              # "none" | "paper" | "sinusoid" | "constant" | "random"
    type = "paper"
    scale = 1.0                # amplitude multiplier
    # sinusoid: amplitude, frequency, phase, offset;  constant: torque;  random: std, hold

    [sensor_noise]             # optional
    q_std = 1e-4               # rad
    v_std = 1e-3               # rad/s

    [[faults]]                 # any number; types: loss, stuck, bias, intermittent, drift
    type = "loss"
    joint = 1                  # index or joint name
    onset = 25.0
    factor = 0.5

    [bounds]
    q_max = 1000.0
    v_max = 10000.0

    [metrics]
    steady_from = 2.0
    threshold = 0.01
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from . import paper
from .arm import Arm, ArmSource
from .controllers import CONTROLLERS, make_controller
from .disturbances import (ConstantDisturbance, NoDisturbance, RandomDisturbance, SensorNoise,
                           SinusoidDisturbance, paper_disturbance)
from .errors import DsmcError, ScenarioError, UnknownNameError
from .faults import FAULT_TYPES, fault_from_dict, paper_faults
from .friction import JointFriction
from .metrics import MetricsConfig
from .references import ConstantReference, SinusoidReference, paper_reference
from .simulation import Case, SimOptions, simulate_batch

__all__ = ["Scenario", "BUILTIN_SCENARIOS", "builtin_scenario", "load_scenario", "load_toml", "build_arm"]

_NUM = (int, float)
_TOP = {"name": str, "duration": _NUM, "dt": _NUM, "control_dt": _NUM, "integrator": str, "q0": list,
        "v0": list, "seed": int, "arm": dict, "controller_arm": dict, "controller": dict, "reference": dict,
        "disturbance": dict, "sensor_noise": dict, "faults": list, "bounds": dict, "metrics": dict,
        "record_every": int}
_ARM = {"kind": str, "name": str, "package_dirs": list, "locked_joints": (list, dict), "gravity": list,
        "mass_scale": (int, float, list), "friction": dict}
_FRICTION = {"viscous": (int, float, list), "coulomb": (int, float, list), "coulomb_velocity": _NUM}
_CONTROLLER = {"name": str, "gains": dict}
_REFERENCE = {"paper": {}, "sinusoid": {"amplitude": (int, float, list), "frequency": (int, float, list),
                                         "phase": (int, float, list), "offset": (int, float, list)},
              "constant": {"q": list}}
_DISTURBANCE = {"none": {}, "paper": {"scale": _NUM},
                "sinusoid": {"amplitude": (int, float, list), "frequency": (int, float, list),
                             "phase": (int, float, list), "offset": (int, float, list), "scale": _NUM},
                "constant": {"torque": list, "scale": _NUM},
                "random": {"std": (int, float, list), "hold": _NUM, "seed": int, "scale": _NUM}}
_NOISE = {"q_std": (int, float, list), "v_std": (int, float, list), "seed": int}
_BOUNDS = {"q_max": _NUM, "v_max": _NUM}
_METRICS = {"steady_from": _NUM, "threshold": _NUM}


def _tname(t) -> str:
    ts = t if isinstance(t, tuple) else (t,)
    names = {int: "an integer", float: "a number", str: "a string", list: "an array", dict: "a table",
             bool: "a boolean"}
    return " or ".join(dict.fromkeys(names.get(x, x.__name__) for x in ts))


def check_table(where: str, table: Any, schema: Mapping[str, Any], numeric_lists: bool = True) -> None:
    """Check a TOML table against ``{key: type or tuple of types}``.

    Unknown keys, wrong types, booleans where numbers are expected and non-finite
    numbers raise :class:`ScenarioError` naming the dotted key.  With
    ``numeric_lists``, arrays must hold finite numbers (except the keys that hold
    tables or names).  Used by scenario and campaign files alike.
    """
    _check_table(where, table, schema, numeric_lists)


def _check_table(where: str, table: Any, schema: Mapping[str, Any], numeric_lists: bool = True) -> None:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where} must be a table, got {type(table).__name__}")
    for key, value in table.items():
        if key not in schema:
            name = f"{where}.{key}" if where else key
            raise ScenarioError(f"unknown key {name!r}; allowed keys here: {sorted(schema)}")
        expected = schema[key]
        if isinstance(value, bool) and expected is not bool:
            raise ScenarioError(f"{where + '.' if where else ''}{key} must be {_tname(expected)}, got a boolean")
        if not isinstance(value, expected):
            raise ScenarioError(f"{where + '.' if where else ''}{key} must be {_tname(expected)}, "
                                f"got {type(value).__name__} {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ScenarioError(f"{where + '.' if where else ''}{key} must be finite, got {value!r}")
        if numeric_lists and isinstance(value, list) and key not in ("faults", "locked_joints", "package_dirs"):
            for x in value:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise ScenarioError(f"{where + '.' if where else ''}{key} must hold finite numbers, got {x!r}")


def load_toml(path: str | os.PathLike) -> dict:
    """Parse a TOML file into a dict; errors name the file and line."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"file not found: {str(p)!r}")
    try:
        with open(p, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p.name} is not valid TOML: {exc}") from None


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
    locked = spec.get("locked_joints") or {}
    fr = spec.get("friction")
    friction = None
    if fr:
        _check_table("arm.friction", fr, _FRICTION)
        friction = (tuple(np.atleast_1d(fr.get("viscous", 0.0)).tolist()),
                    tuple(np.atleast_1d(fr.get("coulomb", 0.0)).tolist()), float(fr.get("coulomb_velocity", 1e-2)))
    ms = spec.get("mass_scale")
    return ArmSource(kind=kind, name=name, package_dirs=tuple(spec.get("package_dirs", ())),
                     locked_joints=tuple((locked if isinstance(locked, dict) else {k: None for k in locked}).items())
                     if locked else (),
                     gravity=None if spec.get("gravity") is None else tuple(float(x) for x in spec["gravity"]),
                     mass_scale=None if ms is None else tuple(np.atleast_1d(ms).astype(float).tolist()),
                     friction=friction)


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

    def with_changes(self, changes: Mapping[str, Any]) -> "Scenario":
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
        try:
            self.options()
        except DsmcError as exc:
            raise ScenarioError(f"scenario {self.name!r}: {exc}") from None
        arm_spec = s.get("arm", {"kind": "paper"})
        _check_table("arm", arm_spec, _ARM)
        if "controller_arm" in s:
            _check_table("controller_arm", s["controller_arm"], _ARM)
        ctrl = s.get("controller", {})
        _check_table("controller", ctrl, _CONTROLLER)
        if ctrl.get("name", "dsmc") not in CONTROLLERS:
            raise ScenarioError(f"controller.name {ctrl.get('name')!r} is unknown; valid: {sorted(CONTROLLERS)}")
        ref = s.get("reference", {"type": "paper"})
        self._check_typed("reference", ref, _REFERENCE)
        dist = s.get("disturbance", {"type": "none"})
        self._check_typed("disturbance", dist, _DISTURBANCE)
        if "sensor_noise" in s:
            _check_table("sensor_noise", s["sensor_noise"], _NOISE)
        for k in ("bounds", "metrics"):
            if k in s:
                _check_table(k, s[k], _BOUNDS if k == "bounds" else _METRICS)
        for i, f in enumerate(s.get("faults", [])):
            if not isinstance(f, dict):
                raise ScenarioError(f"faults[{i}] must be a table, got {type(f).__name__}")
            if f.get("type") not in FAULT_TYPES:
                raise ScenarioError(f"faults[{i}].type {f.get('type')!r} is unknown; valid: {sorted(FAULT_TYPES)}")
        try:
            self.build()  # builds the arm (cached), controller, faults: every value checked
        except ScenarioError:
            raise
        except DsmcError as exc:
            raise ScenarioError(f"scenario {self.name!r}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"scenario {self.name!r}: {exc}") from None

    @staticmethod
    def _check_typed(where, table, schemas):
        if not isinstance(table, dict):
            raise ScenarioError(f"{where} must be a table, got {type(table).__name__}")
        kind = table.get("type")
        if kind not in schemas:
            raise ScenarioError(f"{where}.type {kind!r} is unknown; valid: {sorted(schemas)}")
        _check_table(where, {k: v for k, v in table.items() if k != "type"}, schemas[kind])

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
            noise = SensorNoise(np.broadcast_to(ns.get("q_std", 0.0), (n,)), np.broadcast_to(ns.get("v_std", 0.0), (n,)),
                                int(ns.get("seed", seed + 1)))
        faults = [fault_from_dict(f) for f in s.get("faults", [])]
        opts = self.options()
        case = Case(controller, ref, q0, v0, faults, dist, noise, record,
                    {"scenario": self.spec, "scenario_key": self.key(), "scenario_name": self.name})
        from .simulation import _validate_cases

        _validate_cases(plant, [case], opts)
        return plant, case, opts

    @staticmethod
    def _reference(r, n):
        kind = r.get("type", "paper")
        if kind == "paper":
            if n != 2:
                raise ScenarioError(f"reference.type 'paper' is for 2 joints; this arm has {n}: use 'sinusoid'")
            return paper_reference()
        if kind == "constant":
            return ConstantReference(np.asarray(r["q"], dtype=float))
        return SinusoidReference.make(r.get("amplitude", 0.0), r.get("frequency", 0.0), r.get("phase", 0.0),
                                      r.get("offset", 0.0), n=n)

    @staticmethod
    def _disturbance(d, n, seed):
        kind = d.get("type", "none")
        scale = float(d.get("scale", 1.0))
        if kind == "none":
            return NoDisturbance(n)
        if kind == "paper":
            if n != 2:
                raise ScenarioError(f"disturbance.type 'paper' is for 2 joints; this arm has {n}")
            out = paper_disturbance()
        elif kind == "sinusoid":
            out = SinusoidDisturbance.make(d.get("amplitude", 0.0), d.get("frequency", 0.0), d.get("phase", 0.0),
                                           d.get("offset", 0.0), n=n)
        elif kind == "constant":
            out = ConstantDisturbance(np.asarray(d["torque"], dtype=float))
        else:
            out = RandomDisturbance(np.broadcast_to(d.get("std", 0.0), (n,)), int(d.get("seed", seed)),
                                    float(d.get("hold", 1e-3)))
        return out if scale == 1.0 else out.scaled(scale)

    def run(self, raise_on_divergence: bool = False):
        """Simulate this scenario; returns its :class:`~dsmc_pin.results.SimulationResult`."""
        from .errors import SimulationDiverged

        plant, case, opts = self.build()
        out = simulate_batch(plant, [case], opts)[0]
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


#: Built-in scenarios by name (the paper's experiment, and a 6-joint UR5 example).
BUILTIN_SCENARIOS = {
    "paper-fault-free": lambda: _paper_spec("paper-fault-free", False),
    "paper-fault": lambda: _paper_spec("paper-fault", True),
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
