"""The file formats: scenario files and campaign files as typed msgspec Structs.

Every table of a scenario file (``[arm]``, ``[sensors]``, ``[[faults]]`` ...) and of a
campaign file is a :class:`msgspec.Struct` below, with each key's type, its default,
the numeric rules a type can state (``> 0``, ``>= 0``, integers) and its meaning
(``msgspec.Meta(description=...)``, with units).  From these one definition come:

* the checks: :func:`decode` converts a TOML dict into the Structs; unknown keys are
  refused (``forbid_unknown_fields``) with the allowed keys listed, and msgspec's
  error (``... - at `$.faults[1].onset```) is turned into a :class:`ScenarioError`
  naming the key path and what is allowed;
* the key reference of the README and ``docs/file_formats.md``
  (:func:`schema_markdown`, :func:`campaign_markdown`);
* the JSON Schemas ``schemas/scenario.schema.json`` and ``schemas/campaign.schema.json``
  for editors (:func:`json_schemas`; ``python -m dsmc_pin.config --write-schemas``
  rewrites them, ``--check`` fails when they are stale).

Rules that need several values (``control_dt`` a multiple of ``dt``, per-joint array
lengths, joint names) are checked where the values meet (``dsmc_pin.scenarios``,
the engine).  The fault tables are generated from the fault dataclasses
(:data:`dsmc_pin.faults.FAULT_TYPES`), so a fault's keys are written once.

A scenario value a Struct holds is what the file says; :class:`dsmc_pin.scenarios.Scenario`
keeps the plain dict too (its canonical JSON is the scenario's key).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import sys
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar, Union

import msgspec
from msgspec import Meta, Struct, field
from msgspec import inspect as mi

from . import paper
from .errors import ScenarioError
from .faults import FAULT_TYPES
from .metrics import MetricsConfig

__all__ = ["ScenarioFile", "ArmTable", "FrictionTable", "ControllerTable", "SensorsTable", "ActuatorsTable",
           "DiagnosisTable", "SensorNoiseTable", "BoundsTable", "MetricsTable", "PresetFile", "inline_preset",
           "REFERENCE_TYPES",
           "DISTURBANCE_TYPES", "FAULT_TABLES", "CampaignFile", "OutputTable", "RunTable", "WORST_BY", "MODES",
           "decode", "check_finite", "schema_markdown", "campaign_markdown", "json_schemas", "write_schemas",
           "stale_schemas", "write_references", "SCHEMA_DIR"]

T = TypeVar("T")

# ----------------------------------------------------------------------------- value types
Positive = Annotated[float, Meta(gt=0)]
NonNegative = Annotated[float, Meta(ge=0)]
#: A seed: the rule is spelled out in errors ("seed must be an integer >= 0").
Seed = Annotated[int, Meta(ge=0, extra={"rule": "an integer >= 0"})]
PerJoint = float | list[float]
NonNegativePerJoint = NonNegative | list[NonNegative]
PositivePerJoint = Positive | list[Positive]
Angle = Annotated[float, Meta(extra={"rule": "a finite angle in rad"})]


class _Table(Struct, forbid_unknown_fields=True, kw_only=True):
    """A TOML table: unknown keys are refused."""


# ----------------------------------------------------------------------------- scenario: [arm]
class FrictionTable(_Table):
    """Joint friction τ_f = viscous·q̇ + coulomb·tanh(q̇ / coulomb_velocity)."""

    viscous: Annotated[PerJoint, Meta(description="viscous coefficient, N·m·s/rad, one number or one per joint")] = 0.0
    coulomb: Annotated[PerJoint, Meta(description="Coulomb torque, N·m, one number or one per joint")] = 0.0
    coulomb_velocity: Annotated[float, Meta(description="velocity below which Coulomb friction is smoothed "
                                                        "(tanh), rad/s")] = 1e-2


class ArmTable(_Table):
    """``[arm]`` (the plant) and ``[controller_arm]`` (the controller's model of it)."""

    kind: Annotated[Literal["paper", "urdf", "example-robot-data"], Meta(
        description="`paper`: the paper's two-link arm; `urdf`: a URDF file; `example-robot-data`: a robot "
                    "of that package")] = "paper"
    name: Annotated[str, Meta(description="robot name (`example-robot-data`, e.g. `ur5`) or URDF path relative "
                                          "to the scenario file (`urdf`)")] = ""
    package_dirs: Annotated[list[str], Meta(description="folders searched for `package://` meshes, relative to "
                                                        "the scenario file")] = []
    locked_joints: Annotated[list[str] | dict[str, Angle | None], Meta(
        description="joints fixed in place: a list of names (locked at the neutral position) or a table "
                    "`{name = angle in rad}` (in Python, an angle None is the neutral position)")] = []
    gravity: Annotated[list[float] | None, Meta(
        description="gravity vector, m/s² (default the model's, [0, 0, −9.8] for the paper's arm)")] = None
    mass_scale: Annotated[PerJoint | None, Meta(
        description="factor on every link's mass and inertia: one number, or one per joint")] = None
    mass_error: Annotated[float, Meta(ge=0, lt=1, description=(
        "independent per-link mass errors: each moving link's mass and inertia times its own factor drawn "
        "uniformly from [1 − mass_error, 1 + mass_error] (seeded by `mass_error_seed`; after `mass_scale`)"))] = 0.0
    mass_error_seed: Annotated[int, Meta(ge=0, description="seed of the `mass_error` draws")] = 0
    friction: Annotated[FrictionTable | None, Meta(
        description="joint friction (keys `friction.*` below)")] = None
    friction_scale: Annotated[PerJoint | None, Meta(
        description="factor on both friction coefficients, one number or one per joint (>= 0): sizes one "
                    "friction level to an arm's light joints, e.g. in a campaign that draws the level")] = None
    base: Annotated[Literal["fixed", "free-floating"], Meta(
        description="`free-floating`: the arm on a floating spacecraft (Pinocchio free-flyer root; gravity "
                    "then defaults to zero)")] = "fixed"
    base_mass: Annotated[Positive | None, Meta(
        description="floating base's mass, kg (default the URDF root link's)")] = None
    base_inertia: Annotated[list[float | list[float]] | None, Meta(
        description="floating base's inertia about its COM, kg·m²: 3 diagonal entries or a 3×3 array (default "
                    "the URDF root link's)")] = None
    base_com: Annotated[list[float] | None, Meta(
        description="floating base's COM in the root link frame, m, 3 numbers (default the URDF root "
                    "link's)")] = None


class ControllerTable(_Table):
    """``[controller]``: the control law and its gains."""

    name: Annotated[str, Meta(description="a registered controller (`dsmc-pin list`); default the preset's "
                                          "controller with a `preset`, else `dsmc`")] = "dsmc"
    gains: Annotated[dict[str, Any], Meta(description="overrides of the controller's default gains, "
                                                      "`{name = value}` (and of the preset's)")] = {}
    preset: Annotated[str | None, Meta(
        description="a controller preset file (TOML, e.g. written by `dsmc-pin tune`), relative to the file "
                    "naming it: its `gains` are taken under this table's `gains`")] = None


class PresetFile(_Table):
    """A controller preset file: a named set of gains for one controller (``[controller]
    preset = "presets/dsmc-tuned.toml"`` takes them; ``dsmc-pin tune`` writes them)."""

    controller: Annotated[str, Meta(description="the registered controller these gains are for")]
    description: Annotated[str, Meta(description="free text")] = ""
    gains: Annotated[dict[str, Any], Meta(description="gains, `{name = value}`, in each gain's own unit")] = {}
    tuning: Annotated[dict[str, Any], Meta(
        description="how the gains were found (written by `dsmc-pin tune`: study, trials, objective, split, "
                    "rates); not read")] = {}


# ----------------------------------------------------------------------------- scenario: selector tables
class _Selector(_Table, tag_field="type"):
    """A table whose key ``type`` selects its model (and so its other keys)."""


class PaperReferenceTable(_Selector, tag="paper"):
    """the paper's q_d = [cos πt, sin πt] (two-joint arms only)"""


class SinusoidReferenceTable(_Selector, tag="sinusoid"):
    """q_d,i = c_i + a_i sin(ω_i t + φ_i)"""

    amplitude: Annotated[PerJoint, Meta(description="amplitude a, rad, one number or one per joint")] = 0.0
    frequency: Annotated[PerJoint, Meta(description="angular frequency ω, rad/s")] = 0.0
    phase: Annotated[PerJoint, Meta(description="phase φ, rad")] = 0.0
    offset: Annotated[PerJoint, Meta(description="offset c, rad")] = 0.0


class ConstantReferenceTable(_Selector, tag="constant", kw_only=True):
    """q_d = q"""

    q: Annotated[list[float], Meta(description="the constant desired position, rad, one per joint")]


ReferenceTable = PaperReferenceTable | SinusoidReferenceTable | ConstantReferenceTable


class _Scaled(_Selector):
    scale: Annotated[NonNegative, Meta(description="amplitude multiplier (0 switches the disturbance off)")] = 1.0


class NoDisturbanceTable(_Selector, tag="none"):
    """no disturbance"""


class PaperDisturbanceTable(_Scaled, tag="paper"):
    """the paper's u_d = [0.5 cos πt, 0.5 sin πt], N·m"""


class SinusoidDisturbanceTable(_Scaled, tag="sinusoid"):
    """u_d,i = c_i + a_i sin(ω_i t + φ_i)"""

    amplitude: Annotated[PerJoint, Meta(description="amplitude a, N·m, one number or one per joint")] = 0.0
    frequency: Annotated[PerJoint, Meta(description="angular frequency ω, rad/s")] = 0.0
    phase: Annotated[PerJoint, Meta(description="phase φ, rad")] = 0.0
    offset: Annotated[PerJoint, Meta(description="offset c, N·m")] = 0.0


class ConstantDisturbanceTable(_Scaled, tag="constant", kw_only=True):
    """u_d = torque"""

    torque: Annotated[list[float], Meta(description="the constant torque, N·m, one per joint")]


class RandomDisturbanceTable(_Scaled, tag="random"):
    """seeded Gaussian torque noise"""

    std: Annotated[PerJoint, Meta(description="standard deviation, N·m, one number or one per joint")] = 0.0
    hold: Annotated[Positive, Meta(description="each sample is held this long, s")] = 1e-3
    seed: Annotated[Seed | None, Meta(description="seeds the noise (default the top-level `seed`)")] = None


DisturbanceTable = (NoDisturbanceTable | PaperDisturbanceTable | SinusoidDisturbanceTable
                    | ConstantDisturbanceTable | RandomDisturbanceTable)
#: The selector tables: table name -> (its union, the default type).
REFERENCE_TYPES = (PaperReferenceTable, SinusoidReferenceTable, ConstantReferenceTable)
DISTURBANCE_TYPES = (NoDisturbanceTable, PaperDisturbanceTable, SinusoidDisturbanceTable,
                     ConstantDisturbanceTable, RandomDisturbanceTable)


# ----------------------------------------------------------------------------- scenario: stages
class SensorsTable(_Table):
    """``[sensors]`` (dsmc_pin/sensors.py: noise, then quantisation, then bias, then latency).

    A key not given keeps :class:`dsmc_pin.sensors.Sensors`' default (an ideal sensor)."""

    counts_per_rev: Annotated[Annotated[int, Meta(gt=0)] | list[Annotated[int, Meta(gt=0)]] | None, Meta(
        description="encoder counts per revolution, one or one per joint (default none: no quantisation)")] = None
    q_std: Annotated[NonNegativePerJoint | None, Meta(description="white noise on q, rad (default 0)")] = None
    v_std: Annotated[NonNegativePerJoint | None, Meta(
        description="white noise on a measured q̇, rad/s (default 0)")] = None
    q_bias: Annotated[PerJoint | None, Meta(description="constant offset on q, rad (default 0)")] = None
    v_bias: Annotated[PerJoint | None, Meta(
        description="constant offset on a measured q̇, rad/s (default 0)")] = None
    latency: Annotated[Annotated[int, Meta(ge=0)] | None, Meta(
        description="whole control periods between sampling and the controller (default 0)")] = None
    velocity: Annotated[str | None, Meta(
        description="`measured` (default: q̇ + noise) or `differentiated` (filtered backward difference of the "
                    "measured q, as a drive does)")] = None
    velocity_bandwidth: Annotated[Positive | None, Meta(
        description="bandwidth of that differentiation filter, rad/s (default 200)")] = None
    seed: Annotated[Seed | None, Meta(description="seeds the noise (default the top-level `seed` + 1)")] = None


class ActuatorsTable(_Table):
    """``[actuators]`` (dsmc_pin/actuators.py: saturation, then rate limit, then lag; faults act after)."""

    limit: Annotated[Literal["urdf"] | Positive | list[Positive] | None, Meta(
        description="saturation torque, N·m, one or one per joint, or `\"urdf\"` for the URDF's effort limits "
                    "(default none)")] = None
    rate_limit: Annotated[PositivePerJoint | None, Meta(
        description="largest rate of the saturated command, N·m/s (default none)")] = None
    bandwidth: Annotated[PositivePerJoint | None, Meta(
        description="first-order actuator lag, rad/s (default none: no lag)")] = None


class DiagnosisTable(_Table):
    """``[diagnosis]`` (dsmc_pin/diagnosis.py; needs a controller with a momentum residual, e.g. `dsmc`)."""

    enabled: Annotated[bool, Meta(description="run the diagnosis stage (true when the table is given)")] = True
    accommodate: Annotated[bool, Meta(description="let the controller reconfigure on a diagnosed free swing, "
                                                  "stuck or locked joint")] = True
    params: Annotated[dict[str, Any], Meta(description="overrides of `dsmc_pin.diagnosis.DiagnosisParams`, "
                                                       "`{name = value}`")] = {}


class SensorNoiseTable(_Table):
    """``[sensor_noise]``: white noise only on the measured q and q̇ (older form of ``[sensors]``)."""

    q_std: Annotated[NonNegativePerJoint, Meta(description="standard deviation on q, rad, one number or one "
                                                           "per joint")] = 0.0
    v_std: Annotated[NonNegativePerJoint, Meta(description="standard deviation on q̇, rad/s, one number or one "
                                                           "per joint")] = 0.0
    seed: Annotated[Seed | None, Meta(description="seeds the noise (default the top-level `seed` + 1)")] = None


class BoundsTable(_Table):
    """``[bounds]``: divergence bounds."""

    q_max: Annotated[Positive, Meta(description="the run is stopped as diverged when some |q_i| exceeds this, "
                                                "rad")] = 1e3
    v_max: Annotated[Positive, Meta(description="… or some |q̇_i| exceeds this, rad/s")] = 1e4


_METRICS_DEFAULT = MetricsConfig()


class MetricsTable(_Table):
    """``[metrics]``: metric settings (:class:`dsmc_pin.metrics.MetricsConfig`)."""

    steady_from: Annotated[NonNegative, Meta(description="start of the steady-state window, s")] = \
        _METRICS_DEFAULT.steady_from
    threshold: Annotated[Positive, Meta(description="error band for `recovery_time` and success, rad (m for a "
                                                    "prismatic joint)")] = \
        _METRICS_DEFAULT.threshold
    dwell: Annotated[NonNegative, Meta(description="how long the error must stay within `threshold`, up to the end "
                                                   "of a fault's window, for a recovery, s")] = \
        _METRICS_DEFAULT.dwell


# ----------------------------------------------------------------------------- scenario: [[faults]]
#: Meaning of the fault dataclasses' fields (dsmc_pin.faults), for the reference and the schema.
FAULT_FIELD_DOCS = {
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
    "offset": "what the sensor reads too much while the fault acts: rad (encoder), rad/s (velocity sensor)",
    "std": "standard deviation of the extra encoder noise, rad",
    "frozen": "the velocity reading holds its last value (instead of an offset)",
    "gap": "the play in the gear train, rad",
    "motor_inertia": "the motor side's inertia seen at the joint, kg·m² (how fast the gap is crossed)",
}
_FAULT_COMMON = ("joint", "onset", "end")


def _fault_summary(cls: type) -> str:
    doc = " ".join(x.strip() for x in (cls.__doc__ or "").strip().split("\n\n")[0].splitlines())
    return doc.replace("``", "`")


def _fault_table(kind: str, cls: type) -> type[Struct]:
    """A Struct of the fault dataclass ``cls``'s fields (its keys, types and defaults)."""
    hints = typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
    fields: list[Any] = []
    for f in dataclasses.fields(cls):
        tp = typing.cast(Any, Annotated)[hints[f.name], Meta(description=FAULT_FIELD_DOCS.get(f.name,
                                                                                              "see `dsmc_pin.faults`"))]
        if f.default is dataclasses.MISSING:
            fields.append((f.name, tp))
        else:
            fields.append((f.name, tp, f.default))
    return msgspec.defstruct(f"{cls.__name__}Table", fields, bases=(_Selector,), tag=kind, kw_only=True,
                             module=__name__)


#: The ``[[faults]]`` tables by fault type, generated from :data:`dsmc_pin.faults.FAULT_TYPES`.
FAULT_TABLES: dict[str, type[Struct]] = {k: _fault_table(k, c) for k, c in FAULT_TYPES.items()}
if TYPE_CHECKING:
    FaultTable = Any
else:
    FaultTable = Union[tuple(FAULT_TABLES.values())]  # noqa: UP007 (a union built at run time)


# ----------------------------------------------------------------------------- scenario: the file
class ScenarioFile(_Table):
    """A scenario file's top level."""

    name: Annotated[str | None, Meta(description="name of the run (default: the file name without "
                                                       "`.toml`)")] = None
    duration: Annotated[Positive, Meta(description="simulated time, s; an integer multiple of `control_dt`")] = \
        paper.DURATION
    dt: Annotated[Positive, Meta(description="plant integration step, s")] = paper.DT
    control_dt: Annotated[Positive | None, Meta(description="controller period, s, an integer multiple of "
                                                                  "`dt` (default `dt`)")] = None
    integrator: Annotated[str, Meta(description="`rk4` or `euler` (semi-implicit)")] = "rk4"
    q0: Annotated[list[float] | None, Meta(description="initial joint positions, rad, one per joint "
                                                             "(default zeros)")] = None
    v0: Annotated[list[float] | None, Meta(description="initial joint velocities, rad/s, one per joint "
                                                             "(default zeros)")] = None
    seed: Annotated[Seed, Meta(description="seeds random disturbances and sensor noise")] = 0
    record_every: Annotated[int, Meta(ge=0, description="record one sample every this many control periods; 0 "
                                                        "records nothing: only `metrics.json` is written")] = 1
    arm: Annotated[ArmTable, Meta(description="the plant (default the paper's two-link arm)")] = \
        field(default_factory=ArmTable)
    controller_arm: Annotated[ArmTable | None, Meta(
        description="the controller's model of the arm (model mismatch): keys of `[arm]`; keys not given are "
                    "taken from `[arm]`")] = None
    controller: Annotated[ControllerTable, Meta(description="the control law and its gains")] = \
        field(default_factory=ControllerTable)
    reference: Annotated[ReferenceTable, Meta(description="the desired trajectory q_d(t)")] = \
        field(default_factory=PaperReferenceTable)
    disturbance: Annotated[DisturbanceTable, Meta(description="the external torque u_d(t)")] = \
        field(default_factory=NoDisturbanceTable)
    sensors: Annotated[SensorsTable | None, Meta(
        description="the sensor stage: encoder, noise, bias, latency, velocity (default ideal)")] = None
    actuators: Annotated[ActuatorsTable | None, Meta(
        description="the actuator stage: saturation, rate limit, lag (default ideal)")] = None
    diagnosis: Annotated[DiagnosisTable | None, Meta(
        description="the fault diagnosis stage beside the controller and the accommodation (default off; see "
                    "`docs/diagnosis.md`)")] = None
    sensor_noise: Annotated[SensorNoiseTable | None, Meta(
        description="white noise only on the measured q and q̇ (older form of `[sensors]`; give one of the "
                    "two)")] = None
    faults: Annotated[list[FaultTable], Meta(description="actuator faults, `[[faults]]`, any number")] = []
    bounds: Annotated[BoundsTable, Meta(description="divergence bounds")] = field(default_factory=BoundsTable)
    metrics: Annotated[MetricsTable, Meta(description="metric settings")] = field(default_factory=MetricsTable)


# ----------------------------------------------------------------------------- campaign files
#: Columns a campaign can rank its worst cases by (``[output] worst_by``).
WORST_BY = ("fault_peak_error", "fault_recovery_time", "rms_error_max", "steady_max_error_max",
            "max_abs_torque_max", "torque_total_variation_max")


CampaignMode = Literal["grid", "random"]
#: The campaign modes (``mode = ...``).
MODES: tuple[str, ...] = typing.get_args(CampaignMode)


class OutputTable(_Table):
    """``[output]``: what a campaign writes besides the table (does not change the results)."""

    save_trajectories: Annotated[list[Annotated[int, Meta(ge=0)] | str], Meta(
        description="scenarios whose trajectories are saved: indices, or `\"worst:N\"` (the N worst)")] = []
    worst: Annotated[int, Meta(ge=0, description="how many worst cases the summary lists")] = 5
    worst_by: Annotated[str | None, Meta(
        description="the metric column the worst cases are ranked by (default `fault_peak_error` with a "
                    "`[fault]`, else `rms_error_max`): " + ", ".join(f"`{c}`" for c in WORST_BY),
        extra_json_schema={"anyOf": [{"enum": list(WORST_BY)}, {"type": "null"}]})] = None
    plots: Annotated[bool, Meta(description="write the campaign's plots")] = True


class RunTable(_Table):
    """``[run]``: how a campaign runs (does not change the results)."""

    chunk_size: Annotated[int, Meta(ge=1, description="scenarios per batched task")] = 32


class CampaignFile(_Table):
    """A campaign file's top level (format in ``docs/campaigns.md``)."""

    name: Annotated[str, Meta(min_length=1, extra={"rule": "a non-empty string"},
                              description="the campaign's name (default the file name without `.toml`)")] = \
        "campaign"
    description: Annotated[str, Meta(description="free text")] = ""
    mode: Annotated[CampaignMode, Meta(
        description="`grid`: the product of all axes; `random`: `samples` Monte Carlo draws")] = "grid"
    seed: Annotated[Seed, Meta(description="the campaign seed; scenario i gets its own seed from (seed, i)")] = 0
    samples: Annotated[Annotated[int, Meta(ge=1)] | None, Meta(
        description="the number of scenarios to draw (`mode = \"random\"` only)")] = None
    base: Annotated[str | dict[str, Any], Meta(
        description="the scenario every run starts from: a built-in name, a scenario file (relative to the "
                    "campaign file), or a table of scenario keys with an optional `scenario` (a name or file "
                    "whose keys the others override)")] = "paper-fault-free"
    fault: Annotated[dict[str, Any] | None, Meta(
        description="the varied fault, appended to the scenario's faults (the base's, or a [vary] variant's): "
                    "fault keys (`type`, `joint`, `onset`, ...) whose lists are axes; the type `\"none\"` adds "
                    "none")] = None
    vary: Annotated[dict[str, Any], Meta(
        description="dotted scenario keys -> a list (grid axis), `{linspace = [start, stop, n]}`, a random "
                    "range `{uniform|loguniform|normal|randint|choice = [...]}`, or an axis of named variants "
                    "`{variants = {label = {dotted keys = values}}}`")] = {}
    pair: Annotated[list[str], Meta(
        description="[vary] keys of the paired design: every sample is run once per value of these axes, with "
                    "the same seed (of the sample); in random mode they are not drawn")] = []
    output: Annotated[OutputTable, Meta(description="outputs")] = field(default_factory=OutputTable)
    run: Annotated[RunTable, Meta(description="execution")] = field(default_factory=RunTable)


# ----------------------------------------------------------------------------- controller presets
def read_preset(path: str | Path) -> PresetFile:
    """A preset file, decoded (:class:`PresetFile`); a :class:`ScenarioError` naming the file otherwise."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # Python 3.10
        import tomli as tomllib
    p = Path(path)
    if not p.is_file():
        what = "a folder" if p.is_dir() else "not found"
        raise ScenarioError(f"controller preset {str(p)!r}: {what}; expected a preset .toml file")
    try:
        data = tomllib.loads(p.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise ScenarioError(f"cannot read the controller preset {str(p)!r}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as exc:
        raise ScenarioError(f"controller preset {p.name} is not valid TOML: {exc}") from None
    check_finite(data, "")
    try:
        return decode(data, PresetFile)
    except ScenarioError as exc:
        raise ScenarioError(f"controller preset {p.name}: {exc}") from None


def inline_preset(spec: dict, base_dir: str | Path | None = None) -> dict:
    """``spec`` (a scenario dict, changed in place and returned) with its
    ``controller.preset`` replaced by the preset's gains: ``controller.gains`` becomes
    the preset's gains overridden by the table's own, ``controller.name`` the preset's
    controller (a different name given beside it is refused), and ``preset`` is removed.

    The path is relative to ``base_dir`` (the folder of the file that names it; the
    working folder when None).  A scenario holds the gains, not the path, so its key
    changes with the preset's content.
    """
    ctrl = spec.get("controller")
    if not isinstance(ctrl, dict) or "preset" not in ctrl:
        return spec
    ref = ctrl["preset"]
    if not isinstance(ref, str) or not ref:
        raise ScenarioError(f"controller.preset must be a path to a preset .toml file, got {ref!r}")
    path = Path(ref) if Path(ref).is_absolute() else Path(base_dir or ".") / ref
    preset = read_preset(path)
    name = ctrl.get("name", preset.controller)
    if name != preset.controller:
        raise ScenarioError(f"controller.preset {ref!r} holds gains of controller {preset.controller!r}, but "
                            f"controller.name is {name!r}")
    gains = ctrl.get("gains", {})
    if not isinstance(gains, dict):
        raise ScenarioError(f"controller.gains must be a table, got {gains!r}")
    rest = {k: v for k, v in ctrl.items() if k not in ("preset", "name", "gains")}
    spec["controller"] = {"name": name, "gains": {**preset.gains, **gains}, **rest}
    return spec



def _split(path: str) -> list[str | int | None]:
    """``.a.b[2][...]`` -> ``["a", "b", 2, None]`` (None: some key of a table)."""
    parts: list[str | int | None] = []
    for name, index in re.findall(r"\.([^.\[]+)|\[([^\]]*)\]", path):
        parts.append(name if name else (None if index == "..." else int(index)))
    return parts


def _unwrap(info: Any) -> tuple[Any, dict]:
    extra: dict = {}
    while isinstance(info, mi.Metadata):
        extra = {**(info.extra or {}), **extra}
        info = info.type
    return info, extra


def _member(info: Any, value: Any) -> Any:
    """The member of a union ``info`` that ``value`` (the data) is meant for (as declared,
    with its metadata), or the union itself when that is not clear."""
    if not isinstance(_unwrap(info)[0], mi.UnionType):
        return info
    members = [(t, _unwrap(t)[0]) for t in _unwrap(info)[0].types]

    def first(*kinds: type) -> Any:
        return next((t for t, m in members if isinstance(m, kinds)), None)

    found = None
    if isinstance(value, Mapping):
        found = next((t for t, m in members if isinstance(m, mi.StructType) and m.tag_field
                      and value.get(m.tag_field) == m.tag), None)
        maps = [t for t, m in members if isinstance(m, (mi.StructType, mi.DictType))]
        if found is None and len(maps) == 1:
            found = maps[0]
    elif isinstance(value, (list, tuple)):
        found = first(mi.ListType)
    elif isinstance(value, str):
        found = first(mi.StrType, mi.LiteralType)
    elif isinstance(value, int) and not isinstance(value, bool):
        found = first(mi.IntType) or first(mi.FloatType)
    elif isinstance(value, float):
        found = first(mi.FloatType)
    return info if found is None else found


def _bounds(info: Any) -> str:
    rules = [f"{op} {getattr(info, a):g}" for a, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
             if getattr(info, a, None) is not None]
    return " and ".join(rules)


_NOUNS: dict[type, tuple[str, str]] = {
    mi.FloatType: ("a number", "numbers"), mi.IntType: ("an integer", "integers"),
    mi.StrType: ("a string", "strings"), mi.BoolType: ("a boolean", "booleans"), mi.DictType: ("a table", "tables"),
    mi.StructType: ("a table", "tables"), mi.AnyType: ("any value", "any values")}


def describe_type(info: Any, plural: bool = False) -> str:
    """A reader's name of a msgspec type (``a number > 0``, ``an array of strings``)."""
    info, extra = _unwrap(info)
    if "rule" in extra and not plural:
        return str(extra["rule"])
    if isinstance(info, mi.UnionType):
        names = [describe_type(t, plural) for t in info.types if not isinstance(_unwrap(t)[0], mi.NoneType)]
        return " or ".join(dict.fromkeys(names))
    rule = _bounds(info)
    base = _NOUNS.get(type(info))
    if base is not None:
        return base[plural] + (f" {rule}" if rule else "")
    if isinstance(info, mi.ListType):
        return ("arrays" if plural else "an array") + f" of {describe_type(info.item_type, plural=True)}"
    if isinstance(info, mi.LiteralType):
        return " | ".join(f"`{v!r}`" if isinstance(v, str) else repr(v) for v in info.values)
    return type(info).__name__


def _walk(root: Any, data: Any, parts: list) -> tuple[list, Any, Any, Any]:
    """Follow ``parts`` through the type ``root`` and the data: (named parts, parent
    type, type, value) at the end, types unwrapped; a ``None`` part (some key of a
    table) is found by trying the table's values."""
    named: list = []
    parent, info, value = None, _unwrap(_member(root, data))[0], data
    for part in parts:
        parent = info
        if isinstance(info, mi.StructType):
            fi = next((f for f in info.fields if f.encode_name == part), None)
            nxt = fi.type if fi is not None else mi.AnyType()
        elif isinstance(info, mi.DictType):
            if part is None and isinstance(value, Mapping):   # which key: the first whose value fails
                part = next((k for k, v in value.items() if not _converts(v, info.value_type)), "...")
            nxt = info.value_type
        elif isinstance(info, mi.ListType):
            nxt = info.item_type
        else:
            nxt = mi.AnyType()
        if isinstance(value, Mapping):
            value = value.get(part)
        elif isinstance(value, (list, tuple)) and isinstance(part, int) and part < len(value):
            value = value[part]
        else:
            value = None
        info = _unwrap(_member(nxt, value))[0]
        named.append(part)
    return named, parent, info, value


def _converts(value: Any, info: Any) -> bool:
    try:
        msgspec.convert({"v": value}, msgspec.defstruct("_V", [("v", _type_of(info))]))
    except (msgspec.ValidationError, TypeError):
        return False
    return True


def _type_of(info: Any) -> Any:
    """Back from a msgspec.inspect node to a Python type (the few node kinds used here)."""
    info, _ = _unwrap(info)
    if isinstance(info, (mi.FloatType, mi.IntType)):
        bounds = {k: getattr(info, k) for k in ("gt", "ge", "lt", "le") if getattr(info, k) is not None}
        base = float if isinstance(info, mi.FloatType) else int
        return typing.cast(Any, Annotated)[base, typing.cast(Any, Meta)(**bounds)] if bounds else base
    if isinstance(info, mi.StrType):
        return str
    if isinstance(info, mi.BoolType):
        return bool
    if isinstance(info, mi.NoneType):
        return type(None)
    if isinstance(info, mi.UnionType):
        members = tuple(_type_of(t) for t in info.types)
        return Any if Any in members else Union[members]  # noqa: UP007 (built at run time)
    return Any


def _join(parts: list) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _located(parts: list) -> tuple[str, str]:
    """(the array item a key lies in, e.g. ``faults[0]``, and the key's path inside it):
    inside ``[[faults]]`` a key is written ``onset``, so errors say ``faults[0]: onset ...``."""
    last = max((i for i, p in enumerate(parts) if isinstance(p, int)), default=-1)
    if last < 0 or last == len(parts) - 1:
        return "", _join(parts)
    return _join(parts[:last + 1]), _join(parts[last + 1:])


def _message(exc: msgspec.ValidationError, root: Any, data: Any) -> str:
    text = str(exc)
    m = re.fullmatch(r"(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?", text, re.S)
    assert m is not None
    msg, parts = m["msg"], _split(m["path"] or "")
    field_error = re.fullmatch(r"Object (contains unknown|missing required) field `(.*)`", msg)
    if field_error:
        named, table, _, _ = _walk(root, data, parts + [field_error[2]])
        item, key = _located(named)
        where = f"{item}: " if item else ""
        if field_error[1] == "missing required":
            return _missing(where, named, key, table)
        allowed = sorted(({table.tag_field} if getattr(table, "tag_field", None) else set())
                         | {f.encode_name for f in getattr(table, "fields", ())})
        hint = ""
        if named[-1] == "kind" and getattr(table, "tag_field", None) == "type":
            hint = " (the selector key is 'type', which is given)"
        selected = ""
        if getattr(table, "tag", None) is not None:
            selected = f" for {'' if item else _join(named[:-1]) + '.'}type = {table.tag!r}"
        return f"{where}unknown key {key!r}{selected}{hint}; allowed keys here: {allowed}"
    named, parent, info, value = _walk(root, data, parts)
    item, key = _located(named)
    where = f"{item}: " if item else ""
    if msg.startswith("Invalid value") and isinstance(parent, mi.UnionType):
        tags = [t.tag for t in (_unwrap(x)[0] for x in parent.types) if isinstance(t, mi.StructType)]
        return f"{where}{key} {value!r} is unknown; valid: {' | '.join(repr(t) for t in tags)}"
    if msg.startswith("Invalid enum value"):
        return f"{where}{key} must be one of {list(getattr(info, 'values', ()))}, got {value!r}"
    if msg.startswith("Expected"):
        if named and isinstance(named[-1], int) and isinstance(parent, mi.ListType):
            item, key = _located(named[:-1])
            return (f"{item + ': ' if item else ''}{key} must hold {describe_type(parent.item_type, plural=True)}, "
                    f"got {value!r} (entry {named[-1]})")
        got = "a boolean" if isinstance(value, bool) else f"{type(value).__name__} {value!r}"
        declared = _declared(root, data, parts)
        if "got `" not in msg:                       # the right type, a bound broken
            rule = _unwrap(declared)[1].get("rule") or _bounds(info)
            return f"{where}{key} must be {rule}, got {value!r}"
        return f"{where}{key} must be {describe_type(declared)}, got {got}"
    return f"{where}{key}: {msg}" if key else msg


def _declared(root: Any, data: Any, parts: list) -> Any:
    """The declared type at ``parts`` (with its metadata; a union's member for the value)."""
    if not parts:
        return root
    _, _, table, value = _walk(root, data, parts[:-1])
    last = parts[-1]
    inner = value.get(last) if isinstance(value, Mapping) else None
    if isinstance(table, mi.StructType):
        fi = next((f for f in table.fields if f.encode_name == last), None)
        if fi is not None:
            return _member(fi.type, inner) if _unwrap(fi.type)[1] == {} else fi.type
    if isinstance(table, mi.DictType):
        return table.value_type
    return mi.AnyType()


def _missing(where: str, named: list, key: str, table: Any) -> str:
    members = [_unwrap(t)[0] for t in getattr(table, "types", ())]
    tags = [t.tag for t in members if isinstance(t, mi.StructType) and t.tag_field == named[-1]]
    if tags:                                   # a selector table without its selector
        return f"{where}[{_join(named[:-1])}] needs its selector key {named[-1]!r} " \
               f"(type = {' | '.join(repr(t) for t in tags)})"
    fi = next((f for f in getattr(table, "fields", ()) if f.encode_name == named[-1]), None)
    doc = _doc(fi) if fi is not None else ""
    return f"{where}{key} is required here" + (f" ({doc})" if doc else "")


def check_finite(data: Any, where: str = "") -> None:
    """Refuse a non-finite number (TOML's ``inf``, ``nan``) anywhere in ``data``, naming its key."""
    if isinstance(data, float) and not math.isfinite(data):
        raise ScenarioError(f"{where or 'value'} must be finite, got {data!r}")
    if isinstance(data, Mapping):
        for k, v in data.items():
            check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(data, (list, tuple)):
        for i, v in enumerate(data):
            check_finite(v, f"{where}[{i}]")


@functools.lru_cache(maxsize=64)
def _wrapper(where: str, type_: type) -> Any:
    """A Struct with the one field ``where`` (so that msgspec's paths start there)."""
    return msgspec.defstruct("_Where", [(where, type_)], forbid_unknown_fields=True)


def decode(data: Any, type_: type[T], where: str = "") -> T:
    """``data`` (a TOML dict) as the Struct ``type_``; a :class:`ScenarioError` naming the
    key path (``sensors.q_std``, ``faults[1]: onset``) and what is allowed otherwise.

    ``where`` prefixes the paths (``"arm"`` when ``data`` is an ``[arm]`` table).
    """
    if where:
        return getattr(decode({where: data}, _wrapper(where, typing.cast(Any, type_))), where)
    if not isinstance(data, Mapping):
        raise ScenarioError(f"expected a table, got {type(data).__name__} {data!r}")
    try:
        return msgspec.convert(data, type_, strict=True)
    except msgspec.ValidationError as exc:
        raise ScenarioError(_message(exc, mi.type_info(type_), data)) from None


# ----------------------------------------------------------------------------- the reference
def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _default(f: Any) -> str:
    if f.required:
        return "**required**"
    d = f.default
    if d is msgspec.NODEFAULT or d is None or isinstance(d, Struct) or d in ([], {}, ""):
        return ""
    return f"`{json.dumps(d)}`" if not isinstance(d, float) else f"`{d:g}`"


def _doc(f: Any) -> str:
    node, desc = f.type, ""
    while isinstance(node, mi.Metadata):
        desc = (node.extra_json_schema or {}).get("description", desc)
        node = node.type
    return desc


def _struct(cls: Any) -> mi.StructType:
    return typing.cast(mi.StructType, mi.type_info(cls))


def _rows(cls: Any, prefix: str = "", skip: tuple = ()) -> list[str]:
    info = _struct(cls)
    return [f"| `{prefix}{f.encode_name}` | {_cell(describe_type(f.type))} | {_default(f)} | {_cell(_doc(f))} |"
            for f in info.fields if f.encode_name not in skip]


_HEAD = "| key | type | default | meaning |\n|---|---|---|---|"


def _selector_section(where: str, members: tuple, default: str) -> list[str]:
    out = [f"`[{where}]`: the selector key is `type` (default `{default}`); the keys of each type:", "",
           "| `type` | meaning | keys |", "|---|---|---|"]
    for cls in members:
        info = _struct(cls)
        keys = "; ".join(f"`{f.encode_name}` ({_cell(describe_type(f.type))}"
                         f"{', ' + _default(f) if _default(f) else ''}): {_cell(_doc(f))}" for f in info.fields)
        out.append(f"| `{info.tag}` | {_cell((cls.__doc__ or '').strip())} | {keys or '–'} |")
    return out + [""]


def _summary(cls: type) -> str:
    return (cls.__doc__ or "").strip().split("\n\n")[0].replace("``", "`")


def schema_markdown() -> str:
    """The scenario-file reference (markdown), rendered from the Structs of this module.

    The README's "Scenario files" section holds exactly this text (a test checks it).
    """
    out = ["Top level:", "", _HEAD, *_rows(ScenarioFile), ""]
    out += ["`[arm]` and `[controller_arm]`:", "", _HEAD, *_rows(ArmTable), *_rows(FrictionTable, "friction."), ""]
    out += ["`[controller]`:", "", _HEAD, *_rows(ControllerTable), ""]
    out += _selector_section("reference", REFERENCE_TYPES, "paper")
    out += _selector_section("disturbance", DISTURBANCE_TYPES, "none")
    for cls in (SensorsTable, ActuatorsTable, DiagnosisTable, SensorNoiseTable):
        out += [_summary(cls).split(": ", 1)[0].rstrip(".") + ":" if cls is SensorNoiseTable
                else _summary(cls).rstrip(".") + ":", "", _HEAD, *_rows(cls), ""]
    common = _struct(next(iter(FAULT_TABLES.values())))
    out += [("`[[faults]]` (any number; on one joint they combine as documented in `dsmc_pin/faults.py`): "
             "every fault has `type`, `joint`, `onset` and `end`:"), "", _HEAD,
            f"| `type` | {_cell(' | '.join(f'`{k!r}`' for k in FAULT_TABLES))} | **required** | the fault model |",
            *[r for r in _rows(common.cls) if r.split("`")[1] in _FAULT_COMMON], "",
            "| `type` | model | its own keys |", "|---|---|---|"]
    for kind, table in FAULT_TABLES.items():
        fields = [f for f in _struct(table).fields if f.encode_name not in _FAULT_COMMON]
        keys = "; ".join(f"`{f.encode_name}`: {_doc(f)} (default {_default(f).strip('`')})" for f in fields)
        out.append(f"| `{kind}` | {_cell(_fault_summary(FAULT_TYPES[kind]))} | {_cell(keys) or '–'} |")
    out += ["", "`[bounds]`:", "", _HEAD, *_rows(BoundsTable), ""]
    out += ["`[metrics]`:", "", _HEAD, *_rows(MetricsTable)]
    return "\n".join(out) + "\n"


def campaign_markdown() -> str:
    """The campaign-file reference (markdown), rendered from :class:`CampaignFile`."""
    out = ["Top level:", "", _HEAD, *_rows(CampaignFile), ""]
    out += ["`[output]`:", "", _HEAD, *_rows(OutputTable), ""]
    out += ["`[run]`:", "", _HEAD, *_rows(RunTable), ""]
    out += ["A controller preset file (named by `[controller] preset`; `dsmc-pin tune` writes them):", "", _HEAD,
            *_rows(PresetFile)]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- JSON Schemas
#: The repository the package sits in (a source checkout), else the working folder.
_SOURCE = Path(__file__).resolve().parents[1]
REPO_ROOT = _SOURCE if (_SOURCE / "pyproject.toml").is_file() else Path.cwd()
#: Where the generated JSON Schemas are committed (the repository's ``schemas/``).
SCHEMA_DIR = REPO_ROOT / "schemas"


def json_schemas() -> dict[str, dict]:
    """The JSON Schemas of scenario and campaign files, by file name (``scenario.schema.json``)."""
    out = {}
    for name, cls, title in (("scenario", ScenarioFile, "dsmc-pin scenario file"),
                             ("campaign", CampaignFile, "dsmc-pin campaign file")):
        schema = msgspec.json.schema(cls)
        out[f"{name}.schema.json"] = {"$schema": "https://json-schema.org/draft/2020-12/schema",
                                      "title": title, **schema}
    return out


def _schema_text(schema: dict) -> str:
    return json.dumps(schema, indent=2, ensure_ascii=False, sort_keys=True) + "\n"


def write_schemas(folder: str | Path = SCHEMA_DIR) -> list[Path]:
    """Write :func:`json_schemas` into ``folder``; returns the paths."""
    from .atomic import atomic_write_text

    paths = []
    for name, schema in json_schemas().items():
        p = Path(folder) / name
        atomic_write_text(p, _schema_text(schema))
        paths.append(p)
    return paths


def stale_schemas(folder: str | Path = SCHEMA_DIR) -> list[str]:
    """The schema files in ``folder`` that differ from :func:`json_schemas` (or are missing)."""
    out = []
    for name, schema in json_schemas().items():
        p = Path(folder) / name
        if not p.is_file() or p.read_text(encoding="utf-8") != _schema_text(schema):
            out.append(name)
    return out


#: The generated blocks of the repository's documents: (file, marker, renderer).
REFERENCE_BLOCKS = (("README.md", "scenario-reference", "schema_markdown"),
                    ("docs/file_formats.md", "scenario-keys", "schema_markdown"),
                    ("docs/file_formats.md", "campaign-keys", "campaign_markdown"))


def write_references(root: str | Path = REPO_ROOT) -> list[Path]:
    """Rewrite the generated key references between their ``<!-- name:begin ... -->`` and
    ``<!-- name:end -->`` markers (:data:`REFERENCE_BLOCKS`); returns the files changed."""
    from .atomic import atomic_write_text

    changed = []
    for name, marker, render in REFERENCE_BLOCKS:
        path = Path(root) / name
        text = path.read_text(encoding="utf-8")
        m = re.search(rf"(<!-- {marker}:begin[^>]*-->\n)(.*?)(<!-- {marker}:end -->)", text, re.S)
        if m is None:
            raise ScenarioError(f"{path} lacks the markers <!-- {marker}:begin --> ... <!-- {marker}:end -->")
        new = text[:m.start(2)] + globals()[render]() + text[m.end(2):]
        if new != text:
            atomic_write_text(path, new)
            changed.append(path)
    return changed


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m dsmc_pin.config", description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=REPO_ROOT,
                    help="the repository (default: the checkout the package is in, else the working folder)")
    ap.add_argument("--write-schemas", action="store_true", help="write the JSON Schemas into ROOT/schemas")
    ap.add_argument("--check", action="store_true", help="exit 1 when the committed JSON Schemas are stale")
    ap.add_argument("--write-references", action="store_true",
                    help="rewrite the generated key references in README.md and docs/file_formats.md")
    ap.add_argument("--markdown", choices=("scenario", "campaign"), help="print a key reference")
    args = ap.parse_args(argv)
    if args.write_schemas:
        for p in write_schemas(args.root / "schemas"):
            print(p)
    if args.write_references:
        for p in write_references(args.root):
            print(p)
    if args.check:
        stale = stale_schemas(args.root / "schemas")
        if stale:
            print(f"stale: {stale}; run python -m dsmc_pin.config --write-schemas", file=sys.stderr)
            return 1
    if args.markdown:
        print(schema_markdown() if args.markdown == "scenario" else campaign_markdown(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
