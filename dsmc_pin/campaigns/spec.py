"""A campaign: one base scenario and the axes to vary, expanded into scenarios up front.

A campaign is a TOML file (format in ``docs/campaigns.md``) or the equivalent
:class:`Campaign` object::

    name = "loss-sweep"
    mode = "grid"                  # or "random" (Monte Carlo) with samples = N
    seed = 1

    [base]                         # the scenario every run starts from
    scenario = "paper-fault-free"  # built-in name or a scenario .toml (relative to this file)
    duration = 2.0                 # any scenario key: an override (tables are merged)

    [fault]                        # the varied fault, appended to the scenario's faults
    type = ["loss", "stuck"]       # a list is a grid axis; a single value is fixed
    joint = [0, 1]
    onset = 1.0
    factor = [0.2, 0.5]            # applies to the types that have it (loss, intermittent)

    [vary]                         # dotted scenario keys -> lists (grid) or ranges (random)
    "disturbance.scale" = [0.5, 1.0, 2.0]
    "controller_arm.mass_scale" = [0.95, 1.05]

Grid mode takes the product of all axes; a fault key applies only to the fault types
that have such a field (``factor`` to loss and intermittent, ``torque`` to stuck, ...),
so each fault type contributes the product of *its* axes.  The fault type ``"none"``
(:data:`NO_FAULT`) adds fault-free scenarios (no fault key applies to it).  Random mode
draws ``samples`` samples, sample s from its own generator seeded by (seed, s), so the
first N samples do not depend on how many are drawn.

**Paired design**: ``pair = ["controller"]`` names [vary] axes that are not drawn or
crossed like the others: every sample (a grid point without them, or a random draw)
is run once per value (combination) of the paired axes, with the same scenario seed,
``scenario_seed(seed, s)`` of the *sample* index s, so the same sensor noise,
disturbance and drawn values.  In random mode a paired axis must be enumerable (a
list, ``{choice = [...]}`` or ``{variants = {...}}``).  Scenario ``index`` is
``s × P + p`` (P the number of paired combinations); the column ``sample`` holds s.
A ``{variants = {label = {dotted keys}}}`` axis takes the labels as its values, each
setting several scenario keys at once (e.g. a controller and its diagnosis).

A campaign holds at most :data:`MAX_SCENARIOS` scenarios; its size is computed from
the axes' lengths (never by enumerating them) and a larger one is refused.

The file's own keys are the typed tables :class:`~dsmc_pin.config.CampaignFile`,
:class:`~dsmc_pin.config.OutputTable` and :class:`~dsmc_pin.config.RunTable` (types,
bounds, unknown keys refused; the JSON Schema ``schemas/campaign.schema.json`` and the
reference in ``docs/file_formats.md`` are generated from them); the rules between keys
(``samples`` only in random mode, axes, ranges) are checked here.

Every scenario is validated (:class:`~dsmc_pin.scenarios.Scenario` checks every value)
when the campaign is expanded, before anything runs; a bad value is reported with the
scenario's index and its axis values.  A scenario is the base with its axis values set
by :meth:`~dsmc_pin.scenarios.Scenario.with_changes` (the one dotted-key rule) and is
keyed by :meth:`~dsmc_pin.scenarios.Scenario.key`.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import MODES, WORST_BY, CampaignFile, RunTable, decode
from ..errors import DsmcError, ScenarioError
from ..metrics import MetricsConfig
from ..scenarios import (
    BUILTIN_SCENARIOS,
    Scenario,
    content_key,
    load_scenario,
    load_toml,
)

__all__ = [
    "DISTRIBUTIONS",
    "EXPANSION_VERSION",
    "MAX_SCENARIOS",
    "MODES",
    "NO_FAULT",
    "Campaign",
    "PlannedScenario",
    "batch_group_key",
    "load_campaign",
    "scenario_seed",
]

#: Bumped whenever the expansion (order, seeding, sampling) changes, so results of an
#: older expansion are never mixed with a newer one (it is part of the identity hash).
#: 2: the paired design (seeds of the sample index), the fault type "none", the
#: diagnosis in the batch group key.
EXPANSION_VERSION = 2
#: The largest campaign (scenarios, paired runs included) that is expanded; beyond it
#: the campaign is refused before anything is enumerated (expanding validates every
#: scenario, about a millisecond each: 10 million would take hours).
MAX_SCENARIOS = 10_000_000
#: The fault type of a fault-free scenario in the [fault] type axis.
NO_FAULT = "none"
#: Ranges for ``mode = "random"``: name -> what the two-element (or list) argument means.
DISTRIBUTIONS = {
    "uniform": "[low, high]: a float drawn uniformly, low < high",
    "loguniform": "[low, high]: exp of a uniform draw in [ln low, ln high], 0 < low < high",
    "normal": "[mean, std]: a Gaussian draw, std > 0",
    "randint": "[low, high]: an integer drawn uniformly from low..high inclusive",
    "choice": "[v1, v2, ...]: one of the values, equally likely",
}
#: Generators allowed in both modes (in random mode: a choice among the points).
GENERATORS = {"linspace": "[start, stop, n]: n evenly spaced numbers, n >= 1",
              "variants": "{label = {dotted scenario keys = values}, ...}: named sets of values (a [vary] axis)"}

_FAULT_COMMON = ("type", "joint", "onset", "end")


def _fault_types() -> dict:
    from ..faults import FAULT_TYPES

    return FAULT_TYPES


def _fault_fields(kind: str) -> set[str]:
    """The keys a fault of type ``kind`` takes (its dataclass fields; not its ClassVars
    ``kind`` and ``role``); none for :data:`NO_FAULT`."""
    if kind == NO_FAULT:
        return set()
    return {f.name for f in dataclasses.fields(_fault_types()[kind])}


def scenario_seed(campaign_seed: int, index: int) -> int:
    """The seed of scenario ``index``: 31 bits of SHA-256("campaign_seed:index").

    Independent of numpy's generators, so it never changes with a numpy upgrade.
    """
    digest = hashlib.sha256(f"{int(campaign_seed)}:{int(index)}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def batch_group_key(spec: Mapping) -> str:
    """The key of the batch a scenario can run in, computed from its spec alone.

    Scenarios with equal keys share what :func:`~dsmc_pin.simulation.simulate_batch`
    requires to be shared: the plant arm, the controller's arm (model), the controller
    type and its non-gain parameters, and the time options and bounds (SimOptions).
    Gains, faults, disturbances, noise, references and initial states may differ.
    """
    from ..controllers import CONTROLLERS

    arm = spec.get("arm", {"kind": "paper"})
    carm = {**arm, **spec["controller_arm"]} if "controller_arm" in spec else arm
    ctrl = spec.get("controller", {})
    name = ctrl.get("name", "dsmc")
    joint_fields = set(CONTROLLERS[name].Params.joint_fields()) if name in CONTROLLERS else set()
    non_gain = {k: v for k, v in ctrl.get("gains", {}).items() if k not in joint_fields}
    # the diagnosis too: a batch shares one diagnosis setting (simulate_batch refuses a mix)
    opts = {k: spec.get(k) for k in ("duration", "dt", "control_dt", "integrator", "record_every",
                                     "bounds", "metrics", "diagnosis")}
    return content_key([arm, carm, name, non_gain, opts])


# ---------------------------------------------------------------------------- axes
@dataclass(frozen=True)
class Axis:
    """One varied key: grid ``values`` or, in random mode, a distribution."""

    key: str                       # the CSV column: "fault.factor", "disturbance.scale"
    values: tuple = ()             # grid points (or the choices; the labels of variants)
    dist: str | None = None        # random: "uniform", "loguniform", "normal", "randint" or None
    args: tuple = ()
    overlays: tuple = ()           # variants: per label, the dotted scenario keys it sets

    def sample(self, rng: np.random.Generator) -> Any:
        if self.dist is None:
            return self.values[int(rng.integers(len(self.values)))]
        a, b = self.args
        if self.dist == "uniform":
            return float(rng.uniform(a, b))
        if self.dist == "loguniform":
            return float(math.exp(rng.uniform(math.log(a), math.log(b))))
        if self.dist == "normal":
            return float(rng.normal(a, b))
        return int(rng.integers(a, b + 1))   # randint, inclusive

    def describe(self) -> str:
        if self.overlays:
            return f"{self.key} ({len(self.values)} variants: {', '.join(map(str, self.values))})"
        if self.dist is None:
            return f"{self.key} ({len(self.values)} values)"
        return f"{self.key} ~ {self.dist}{list(self.args)}"


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _parse_axis(where: str, key: str, value: Any, mode: str, allow_scalar: bool) -> Axis | None:
    """An :class:`Axis` for a list / range table, or None for a fixed value."""
    if isinstance(value, list):
        if not value:
            raise ScenarioError(f"{where}: {key!r} is an empty list; an axis needs at least one value")
        return Axis(key, tuple(value))
    if isinstance(value, dict) and len(value) == 1 and next(iter(value)) in {**DISTRIBUTIONS, **GENERATORS}:
        name, arg = next(iter(value.items()))
        if name == "variants":
            return _variants_axis(where, key, arg)
        if name == "linspace":
            if not (isinstance(arg, list) and len(arg) == 3 and _is_number(arg[0]) and _is_number(arg[1])
                    and isinstance(arg[2], int) and not isinstance(arg[2], bool) and arg[2] >= 1):
                raise ScenarioError(f"{where}: {key!r} = {{linspace = {arg!r}}}: expected "
                                    f"{GENERATORS['linspace']}")
            if arg[2] > MAX_SCENARIOS:    # before numpy builds it
                raise ScenarioError(f"{where}: {key!r} = {{linspace = {arg!r}}} has {arg[2]:,} points, more than "
                                    f"a campaign may hold ({MAX_SCENARIOS:,} scenarios)")
            return Axis(key, tuple(float(x) for x in np.linspace(arg[0], arg[1], arg[2])))
        if mode != "random":
            raise ScenarioError(f"{where}: {key!r} = {{{name} = ...}} is a random range and needs "
                                f"mode = \"random\"; grid mode takes a list or {{linspace = [start, stop, n]}}")
        if name == "choice":
            if not isinstance(arg, list) or not arg:
                raise ScenarioError(f"{where}: {key!r} = {{choice = {arg!r}}}: expected a non-empty list")
            return Axis(key, tuple(arg))
        if not (isinstance(arg, list) and len(arg) == 2 and all(_is_number(x) for x in arg)):
            raise ScenarioError(f"{where}: {key!r} = {{{name} = {arg!r}}}: expected {DISTRIBUTIONS[name]}")
        a, b = arg
        ok = {"uniform": a < b, "loguniform": 0 < a < b, "normal": b > 0,
              "randint": isinstance(a, int) and isinstance(b, int) and a <= b}[name]
        if not ok:
            raise ScenarioError(f"{where}: {key!r} = {{{name} = {arg!r}}} is impossible: expected "
                                f"{DISTRIBUTIONS[name]}")
        return Axis(key, (), name, (a, b))
    if isinstance(value, dict) and len(value) == 1 and not allow_scalar:
        raise ScenarioError(f"{where}: {key!r} = {{{next(iter(value))} = ...}} is not a known range; "
                            f"valid: {sorted({**DISTRIBUTIONS, **GENERATORS})}")
    if not allow_scalar:
        raise ScenarioError(f"{where}: {key!r} = {value!r} is a single value, not an axis: put fixed values "
                            "in [base], or give a list (to vary whole tables, a list of tables)")
    return None


#: Keys a variant (and a [vary] key) may not set: the campaign sets them, or they would
#: defeat the pairing or the preset rule.
_NOT_VARIED = {"name": "the campaign names its scenarios",
               "seed": "a sample's seed is shared by its paired runs",
               "controller.preset": "vary whole controller tables ({name = ..., preset = ...}): a preset's gains "
                                    "are inlined into the table that names it"}


def _check_varied_key(where: str, k: Any) -> None:
    if not isinstance(k, str) or not k or any(not p for p in k.split(".")):
        raise ScenarioError(f"{where} key {k!r} must be a dotted scenario key like 'disturbance.scale'")
    # "faults" (the whole list, e.g. a variant with a second fault) may be varied: the
    # [fault] table's fault is appended to it
    if k == "fault" or k.startswith("fault."):
        raise ScenarioError(f"{where} key {k!r}: vary the fault in the [fault] table (e.g. factor = [0.2, 0.5])")
    if k in _NOT_VARIED and not (k == "seed" and where == "[vary]"):
        raise ScenarioError(f"{where} cannot set {k!r}: {_NOT_VARIED[k]}")


def _variants_axis(where: str, key: str, arg: Any) -> Axis:
    """``{variants = {label = {dotted key = value, ...}, ...}}``: an axis of labels."""
    if not isinstance(arg, Mapping) or not arg:
        raise ScenarioError(f"{where}: {key!r} = {{variants = {arg!r}}}: expected {GENERATORS['variants']}")
    labels, overlays = [], []
    for label, overlay in arg.items():
        if not isinstance(overlay, Mapping) or not overlay:
            raise ScenarioError(f"{where}: {key!r} variant {label!r} must be a non-empty table of scenario keys, "
                                f"got {overlay!r}")
        for k in overlay:
            _check_varied_key(f"{where}: {key!r} variant {label!r}:", k)
        labels.append(str(label))
        overlays.append(_plain(dict(overlay)))
    return Axis(key, tuple(labels), overlays=tuple(overlays))


def _plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays (a campaign built in Python) as plain
    Python numbers and lists, which scenarios, JSON and TOML take; a deep copy."""
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return copy.deepcopy(value)


def _vary_axis(key: str, value: Any, mode: str) -> Axis:
    axis = _parse_axis("[vary]", key, value, mode, allow_scalar=False)
    assert axis is not None   # allow_scalar=False raises for a single value
    return axis


# ---------------------------------------------------------------------------- planned scenarios
@dataclass(frozen=True)
class PlannedScenario:
    """One expanded, validated scenario of a campaign."""

    index: int
    seed: int
    params: dict                 # axis column -> value (only this scenario's axes; "sample" when paired)
    scenario: Scenario = field(repr=False)
    key: str = ""
    group: str = ""
    fault_index: int | None = None  # which entry of metrics["faults"] is the varied fault
    sample: int | None = None    # the sample (pair id) it belongs to; its index when unpaired

    @property
    def spec(self) -> dict:
        return self.scenario.spec


def _check_dotted_path(spec: Mapping, dotted: str) -> None:
    """Refuse a [vary] key that runs through a value that is not a table (a check only:
    the value is set by Scenario.with_changes)."""
    node: Any = spec
    parts = dotted.split(".")
    for i, p in enumerate(parts[:-1]):
        if not isinstance(node, Mapping) or p not in node:
            return
        node = node[p]
        if not isinstance(node, Mapping):
            raise ScenarioError(f"[vary] key {dotted!r}: {'.'.join(parts[:i + 1])} is "
                                f"{type(node).__name__} {node!r}, not a table")


def rebase_paths(spec: Mapping, from_dir: Path, to_dir: Path | None = None) -> dict:
    """A copy of ``spec`` whose file paths (a ``urdf`` arm's ``name`` and every arm's
    ``package_dirs``, in ``[arm]`` and ``[controller_arm]``, and ``controller.preset``),
    relative to ``from_dir``, are made relative to ``to_dir``, or absolute without ``to_dir``."""
    def move(p: str) -> str:
        if os.path.isabs(p):
            return p
        target = (Path(from_dir) / p).resolve()
        return str(target) if to_dir is None else os.path.relpath(target, Path(to_dir).resolve())

    out = copy.deepcopy(dict(spec))
    kind = out.get("arm", {}).get("kind", "paper") if isinstance(out.get("arm"), dict) else None
    for table in ("arm", "controller_arm"):
        t = out.get(table)
        if not isinstance(t, dict):
            continue
        if t.get("kind", kind) == "urdf" and isinstance(t.get("name"), str):   # controller_arm inherits kind
            t["name"] = move(t["name"])
        if isinstance(t.get("package_dirs"), list):
            t["package_dirs"] = [move(d) if isinstance(d, str) else d for d in t["package_dirs"]]
    ctrl = out.get("controller")
    if isinstance(ctrl, dict) and isinstance(ctrl.get("preset"), str):
        ctrl["preset"] = move(ctrl["preset"])
    return out


def _merge(base: dict, over: Mapping) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


# ---------------------------------------------------------------------------- the campaign
class Campaign:
    """A validated campaign description.

    ``Campaign.from_dict(toml_dict)`` and :func:`load_campaign` build the same object
    from the TOML layout.

    Parameters
    ----------
    base : a built-in scenario name, a scenario file path, a :class:`Scenario`, or a
        table (``{"scenario": "paper-fault-free", "duration": 2.0, ...}``; without
        ``scenario`` the table is the whole scenario).
    fault : the varied-fault template (``{"type": [...], "joint": [...], ...}``) or None.
    vary : dotted scenario keys -> lists (grid) or range tables (random).
    mode : ``"grid"`` (the product of all axes) or ``"random"`` (``samples`` draws).
    seed : the campaign seed; scenario i gets :func:`scenario_seed` (seed, i) as its
        scenario ``seed`` (unless ``seed`` is itself varied).
    output : ``save_trajectories`` (indices or ``"worst:N"``), ``worst`` (how many worst
        cases to list, default 5), ``worst_by`` (a metric column), ``plots`` (bool).
    run : ``chunk_size`` (scenarios per batched task, default 32).  ``output`` and ``run``
        do not change the results and are not part of :meth:`identity`.
    pair : [vary] keys whose values every sample is run with (the paired design, see
        the module doc); none by default.
    base_dir : where relative paths in the campaign (base scenario file, URDFs,
        controller presets) start.
    """

    DEFAULT_CHUNK = RunTable().chunk_size

    def __init__(self, base: Any = "paper-fault-free", fault: Mapping | None = None,
                 vary: Mapping | None = None, *, mode: str = "grid", samples: int | None = None,
                 seed: int = 0, name: str = "campaign", description: str = "",
                 output: Mapping | None = None, run: Mapping | None = None, pair: Sequence[str] | None = None,
                 base_dir: str | os.PathLike | None = None):
        self.base_dir = Path(base_dir).resolve() if base_dir is not None else Path.cwd()
        self.name = name
        self.description = description
        self.mode = mode
        self.samples = samples
        self.seed = seed
        self.fault = _plain(dict(fault)) if isinstance(fault, Mapping) else copy.deepcopy(fault)
        self.vary = _plain(dict(vary or {}))
        self.output = copy.deepcopy(dict(output or {}))
        self.run = copy.deepcopy(dict(run or {}))
        self.pair = list(pair) if isinstance(pair, (list, tuple)) else pair
        self._base_input = base
        self._planned: list[PlannedScenario] | None = None
        self._urdf: dict[str, str] | None = None
        self.source: Path | None = None     # the TOML file, when loaded from one
        self._validate_structure()
        self.base = _plain(self._resolve_base(base))
        self.fault_axes, self.fault_fixed = self._fault_axes()
        self.vary_axes = [_vary_axis(k, v, self.mode) for k, v in self.vary.items()]
        for a in self.vary_axes:
            for k in ([k for o in a.overlays for k in o] if a.overlays else [a.key]):
                _check_dotted_path(self.base, k)
        self._validate_pair()
        self._presets = self._preset_digests()    # now: the scenarios' inlined gains are read from these files
        n = self.count
        if n > MAX_SCENARIOS:
            raise ScenarioError(f"campaign {self.name!r} has {n:,} scenarios ({self.describe()}), more than the "
                                f"{MAX_SCENARIOS:,} a campaign may hold: split it, or sample it (mode = \"random\" "
                                f"with samples <= {MAX_SCENARIOS:,})")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(cls, data: Mapping, base_dir: str | os.PathLike | None = None,
                  default_name: str = "campaign") -> Campaign:
        """A campaign from the TOML layout (a dict as :mod:`tomllib` returns it)."""
        if not isinstance(data, Mapping):
            raise ScenarioError(f"a campaign is a table, got {type(data).__name__}")
        decode(data, CampaignFile)        # the keys and their types, before anything is built
        d = dict(data)
        return cls(d.get("base", "paper-fault-free"), d.get("fault"), d.get("vary"), mode=d.get("mode", "grid"),
                   samples=d.get("samples"), seed=d.get("seed", 0), name=d.get("name", default_name),
                   description=d.get("description", ""), output=d.get("output"), run=d.get("run"),
                   pair=d.get("pair"), base_dir=base_dir)

    def to_dict(self) -> dict:
        """The TOML layout of this campaign (with the base resolved to a full scenario table)."""
        out = {"name": self.name, "mode": self.mode, "seed": self.seed}
        if self.description:
            out["description"] = self.description
        if self.samples is not None:
            out["samples"] = self.samples
        if self.pair:
            out["pair"] = list(self.pair)
        out["base"] = copy.deepcopy(self.base)
        if self.fault is not None:
            out["fault"] = copy.deepcopy(self.fault)
        if self.vary:
            out["vary"] = copy.deepcopy(self.vary)
        if self.output:
            out["output"] = copy.deepcopy(self.output)
        if self.run:
            out["run"] = copy.deepcopy(self.run)
        return out

    def _validate_structure(self) -> None:
        # The types and bounds of every key but the base (which may be a Scenario object).
        decode({"name": self.name, "description": self.description, "mode": self.mode, "seed": self.seed,
                "samples": self.samples, "fault": self.fault, "vary": self.vary, "output": self.output,
                "run": self.run, "pair": self.pair or []}, CampaignFile)
        if self.mode == "random" and self.samples is None:
            raise ScenarioError('mode = "random" needs samples = N (the number of scenarios to draw)')
        if self.mode != "random" and self.samples is not None:
            raise ScenarioError('samples is only for mode = "random"; a grid runs every combination')
        self._validate_vary_keys()
        self._validate_output()

    def _validate_vary_keys(self) -> None:
        for k in self.vary:
            _check_varied_key("[vary]", k)

    def _validate_pair(self) -> None:
        if not self.pair:
            return
        if len(set(self.pair)) != len(self.pair):
            raise ScenarioError(f"pair = {self.pair!r} names an axis twice")
        by_key = {a.key: a for a in self.vary_axes}
        for k in self.pair:
            if k == "seed":
                raise ScenarioError("pair cannot name 'seed': the paired runs of a sample share its seed")
            if k not in by_key:
                raise ScenarioError(f"pair names {k!r}, which is not a [vary] key; the [vary] keys: {list(by_key)}")
            if by_key[k].dist is not None:
                raise ScenarioError(f"pair names {k!r} = {{{by_key[k].dist} = ...}}: a paired axis is run with every "
                                    "one of its values, so it must be a list, {choice = [...]} or {variants = ...}")

    def _validate_output(self) -> None:
        wb = self.output.get("worst_by")
        if wb is not None and wb not in WORST_BY:
            raise ScenarioError(f"output.worst_by {wb!r} is not a metric column; valid: {list(WORST_BY)}")
        for item in self.output.get("save_trajectories", []):
            if isinstance(item, str) and not (item.startswith("worst:") and item[6:].isdigit()):
                raise ScenarioError(f"output.save_trajectories entries are scenario indices (>= 0) or "
                                    f"'worst:N', got {item!r}")

    def _resolve_base(self, base: Any) -> dict:
        if isinstance(base, Scenario):
            return copy.deepcopy(base.spec)
        if isinstance(base, (str, os.PathLike)):
            base = {"scenario": str(base)}
        if not isinstance(base, Mapping):
            raise ScenarioError(f"base must be a scenario name, a file or a table, got {type(base).__name__}")
        base = dict(base)
        ref = base.pop("scenario", None)
        if ref is None:
            return copy.deepcopy(base)
        if not isinstance(ref, str):
            raise ScenarioError(f"base.scenario must be a built-in name or a file path, got {ref!r}")
        if ref in BUILTIN_SCENARIOS:
            spec = load_scenario(ref).spec
        else:
            path = Path(ref) if os.path.isabs(ref) else self.base_dir / ref
            if not path.is_file():
                raise ScenarioError(f"base.scenario {ref!r} is neither a built-in scenario "
                                    f"({sorted(BUILTIN_SCENARIOS)}) nor a file (looked for {str(path)!r})")
            # keep its URDF paths valid from the campaign's folder
            spec = rebase_paths(load_toml(path), path.parent, self.base_dir)
        return _merge(spec, base)

    def _fault_axes(self) -> tuple[list[Axis], dict]:
        if self.fault is None:
            return [], {}
        f = self.fault
        types = _fault_types()
        valid = [*sorted(types), NO_FAULT]
        if "type" not in f:
            raise ScenarioError(f"[fault] needs a type (one of {valid}, or a list of them)")
        type_axis = _parse_axis("[fault]", "type", f["type"], self.mode, allow_scalar=True)
        kinds = list(type_axis.values) if type_axis else [f["type"]]
        if type_axis is not None and (type_axis.dist is not None or type_axis.overlays):
            raise ScenarioError("[fault]: type takes a list (or {choice = [...]}), not a range or variants")
        for k in kinds:
            if not isinstance(k, str) or (k not in types and k != NO_FAULT):
                raise ScenarioError(f"[fault] type {k!r} is unknown; valid fault types: {valid} "
                                    f"({NO_FAULT!r}: a fault-free scenario)")
        if any(k != NO_FAULT for k in kinds):
            for req in ("joint", "onset"):
                if req not in f:
                    raise ScenarioError(f"[fault] needs {req!r} (a value or a list)")
        axes, fixed = [type_axis or Axis("type", (f["type"],))], {}
        for key, value in f.items():
            if key == "type":
                continue
            applies = [k for k in kinds if key in _fault_fields(k)]
            if not applies:
                by_type = {k: sorted(_fault_fields(k) - set(_FAULT_COMMON)) for k in sorted(types)}
                raise ScenarioError(f"[fault] key {key!r} applies to none of the fault types {kinds}; "
                                    f"common keys: {[k for k in _FAULT_COMMON if k != 'type']}; "
                                    f"keys by type: {by_type}")
            ax = _parse_axis("[fault]", key, value, self.mode, allow_scalar=True)
            if ax is None:
                fixed[key] = value
            else:
                axes.append(ax)
        return axes, fixed

    # ------------------------------------------------------------------ identity
    def identity(self) -> dict:
        """What determines the scenario table (hashed into :meth:`identity_hash`).

        Besides the description, ``urdf`` holds the SHA-256 of every URDF file the
        scenarios load (:meth:`urdf_digests`): a scenario's key names its URDF by path,
        so an edited URDF must change the campaign, not keep stale results.
        """
        out = {"expansion": EXPANSION_VERSION, "name": self.name, "mode": self.mode, "seed": self.seed,
               "samples": self.samples, "base": self.base, "fault": self.fault, "vary": self.vary,
               "urdf": self.urdf_digests()}
        if self.pair:
            out["pair"] = list(self.pair)
        if self._presets:
            out["presets"] = dict(self._presets)
        return out

    def _preset_digests(self) -> dict[str, str]:
        """SHA-256 (hex) of every controller preset file the campaign names (``preset``
        keys in [base] and [vary], variants included), by path as written, read when
        the campaign is made: a scenario holds a preset's gains, not its path, but the
        identity must still change when the file does."""
        found: list[str] = []

        def walk(x: Any) -> None:
            if isinstance(x, Mapping):
                for k, v in x.items():
                    if k == "preset" and isinstance(v, str):
                        found.append(v)
                    else:
                        walk(v)
            elif isinstance(x, list):
                for v in x:
                    walk(v)

        walk(self.base)
        walk(self.vary)
        out = {}
        for ref in dict.fromkeys(found):
            path = Path(ref) if os.path.isabs(ref) else self.base_dir / ref
            try:
                out[ref] = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as exc:
                raise ScenarioError(f"cannot read the controller preset {str(path)!r}: {exc.strerror or exc}") \
                    from None
        return out

    def urdf_digests(self) -> dict[str, str]:
        """SHA-256 (hex) of the bytes of every URDF file the scenarios load, by path as
        written (relative to the campaign's folder), the bundled arm as ``"paper"``.

        Only the URDF file itself is hashed, not the meshes it refers to (they do not
        enter the dynamics).  ``example-robot-data`` arms are identified by name: their
        files belong to that package's installed version.  Expands the campaign.
        """
        if self._urdf is not None:
            return self._urdf
        from ..urdf import paper_urdf_path

        out: dict[str, str] = {}
        for p in self.scenarios():
            arm = p.spec.get("arm", {"kind": "paper"})
            tables = [arm] + ([{**arm, **p.spec["controller_arm"]}] if "controller_arm" in p.spec else [])
            for t in tables:
                kind = t.get("kind", "paper")
                if kind == "paper":
                    label, path = "paper", paper_urdf_path()
                elif kind == "urdf":
                    label = t["name"]
                    path = Path(label) if os.path.isabs(label) else self.base_dir / label
                else:
                    continue
                if label not in out:
                    try:
                        out[label] = hashlib.sha256(Path(path).read_bytes()).hexdigest()
                    except OSError as exc:
                        raise ScenarioError(f"cannot read the URDF {str(path)!r}: {exc.strerror or exc}") from None
        self._urdf = out
        return out

    def startup_warnings(self) -> list[str]:
        """Warnings for fault onsets inside the start-up window ``t < metrics.steady_from``.

        Before ``steady_from`` (2 s by default) the tracking error is the start-up
        transient, so a fault's peak error and recovery time there measure the transient
        as much as the fault.  Expands the campaign.
        """
        default = MetricsConfig().steady_from
        hits: dict[float, tuple[int, set]] = {}
        planned = self.scenarios()
        for p in planned:
            steady = float(p.spec.get("metrics", {}).get("steady_from", default))
            early = {float(f["onset"]) for f in p.spec.get("faults", []) if float(f.get("onset", math.inf)) < steady}
            if early:
                n, onsets = hits.get(steady, (0, set()))
                hits[steady] = (n + 1, onsets | early)
        return [f"{n} of {len(planned)} scenarios have a fault onset inside the start-up window "
                f"t < metrics.steady_from = {steady:g} s (onsets {', '.join(f'{x:g}' for x in sorted(onsets))} s): "
                f"their fault metrics measure the start-up transient as much as the fault; move the onset "
                f"after {steady:g} s" for steady, (n, onsets) in sorted(hits.items())]

    def identity_hash(self) -> str:
        return content_key(self.identity())

    @property
    def chunk_size(self) -> int:
        return int(self.run.get("chunk_size", self.DEFAULT_CHUNK))

    @property
    def axes(self) -> list[Axis]:
        """All axes, in column order (the fault's type first when there is a [fault])."""
        return self.fault_axes_named + self.vary_axes

    @property
    def fault_axes_named(self) -> list[Axis]:
        return [Axis("fault." + a.key, a.values, a.dist, a.args) for a in self.fault_axes]

    @property
    def columns(self) -> list[str]:
        """The parameter columns of the table, in order (``sample`` first when paired)."""
        return (["sample"] if self.pair else []) + [a.key for a in self.axes]

    @property
    def paired_axes(self) -> list[Axis]:
        """The [vary] axes named by ``pair``, in [vary] order."""
        return [a for a in self.vary_axes if a.key in (self.pair or ())]

    # ------------------------------------------------------------------ expansion
    @property
    def pairs(self) -> int:
        """How many runs each sample gives: the product of the paired axes' lengths (1 unpaired)."""
        return math.prod([len(a.values) for a in self.paired_axes])

    @property
    def sample_count(self) -> int:
        """The number of samples (grid points without the paired axes, or random draws)."""
        if self.mode == "random":
            return int(self.samples or 0)
        n_vary = math.prod([len(a.values) for a in self.vary_axes if a.key not in (self.pair or ())])
        if self.fault is None:
            return n_vary
        type_axis, others = self.fault_axes[0], self.fault_axes[1:]
        total = 0
        for kind in type_axis.values:
            fields = _fault_fields(kind)
            total += math.prod([len(a.values) for a in others if a.key in fields])
        return total * n_vary

    @property
    def count(self) -> int:
        """The number of scenarios, computed from the axes' lengths alone (nothing is
        enumerated or built): samples × paired runs per sample."""
        return self.sample_count * self.pairs

    def _samples(self) -> Iterator[dict]:
        """Per sample, in order: {"fault.<key>": v, ..., "<vary key>": v}, the paired axes left out."""
        free = [a for a in self.vary_axes if a.key not in (self.pair or ())]
        if self.mode == "grid":
            vary_vals = [a.values for a in free]
            if self.fault is None:
                for combo in itertools.product(*vary_vals):
                    yield {a.key: v for a, v in zip(free, combo, strict=True)}
                return
            type_axis, others = self.fault_axes[0], self.fault_axes[1:]
            for kind in type_axis.values:
                fields = _fault_fields(kind)
                mine = [a for a in others if a.key in fields]
                for combo in itertools.product(*[a.values for a in mine], *vary_vals):
                    out: dict[str, Any] = {"fault.type": kind}
                    out.update({"fault." + a.key: v for a, v in zip(mine, combo[:len(mine)], strict=True)})
                    out.update({a.key: v for a, v in zip(free, combo[len(mine):], strict=True)})
                    yield out
            return
        for i in range(self.samples or 0):
            rng = np.random.default_rng([self.seed, i])
            out = {}
            if self.fault is not None:
                type_axis, others = self.fault_axes[0], self.fault_axes[1:]
                kind = type_axis.sample(rng)
                out["fault.type"] = kind
                fields = _fault_fields(kind)
                for a in others:
                    if a.key in fields:
                        out["fault." + a.key] = a.sample(rng)
            for a in free:                 # a paired axis is not drawn: all its values are run
                out[a.key] = a.sample(rng)
            yield out

    def _assignments(self) -> Iterator[tuple[int, dict]]:
        """Per scenario, in index order: (its sample, {"sample": s (paired only),
        "fault.<key>": v, ..., "<vary key>": v}), each sample once per combination of
        the paired axes (the last paired axis varying fastest)."""
        paired = self.paired_axes
        combos = list(itertools.product(*[a.values for a in paired]))
        order = [a.key for a in self.axes]
        for s, assign in enumerate(self._samples()):
            for combo in combos:
                merged = {**assign, **{a.key: v for a, v in zip(paired, combo, strict=True)}}
                out = {"sample": s} if self.pair else {}
                out.update({k: merged[k] for k in order if k in merged})
                yield s, out

    def _changes_for(self, index: int, assign: Mapping, sample: int | None = None) -> tuple[dict, int | None]:
        """The dotted-key changes that turn the base into scenario ``index`` (of ``sample``)."""
        sample = index if sample is None else sample
        overlays = {a.key: dict(zip(a.values, a.overlays, strict=True)) for a in self.vary_axes if a.overlays}
        changes: dict[str, Any] = {}
        for k, v in assign.items():
            if k.startswith("fault.") or (k == "sample" and self.pair):
                continue
            if k in overlays:
                changes.update(overlays[k][v])      # a variant sets its keys
            else:
                changes[k] = v
        # the varied fault is appended to the scenario's faults: the base's, or those a
        # variant sets (e.g. a second fault in a "two faults at once" variant)
        base_faults = list(changes.get("faults", self.base.get("faults", [])))
        fault_index = 0 if base_faults else None
        if self.fault is not None:
            kind = assign["fault.type"]
            if kind == NO_FAULT:
                fault_index = None                  # fault-free: no varied fault (the base's faults stay)
            else:
                fields = _fault_fields(kind)
                fault = {"type": kind}
                for k, v in self.fault.items():
                    if k == "type" or k not in fields:
                        continue
                    fault[k] = assign.get("fault." + k, v)
                fault_index = len(base_faults)
                changes["faults"] = base_faults + [fault]
        changes["name"] = f"{self.name}-{index:05d}"
        if "seed" not in assign:
            # of the sample, not of the scenario: paired runs share their noise and disturbance
            changes["seed"] = scenario_seed(self.seed, sample)
        return changes, fault_index

    def scenarios(self) -> list[PlannedScenario]:
        """Expand and validate every scenario (cached); raises ScenarioError naming the
        first bad scenario, its axis values and the problem."""
        if self._planned is not None:
            return self._planned
        where = f"{self.source.name}: " if self.source is not None else ""
        try:
            base = Scenario(self.base, self.base_dir)
        except DsmcError as exc:
            raise ScenarioError(f"{where}campaign {self.name!r}: the base scenario is invalid: {exc}") from None
        planned: list[PlannedScenario] = []
        for index, (sample, assign) in enumerate(self._assignments()):
            changes, fault_index = self._changes_for(index, assign, sample)
            try:
                sc = base.with_changes(changes)
            except (DsmcError, AttributeError, TypeError) as exc:
                # AttributeError/TypeError: a dotted key through a value that a table-valued
                # axis made a non-table (the base itself was checked in __init__)
                shown = ", ".join(f"{k} = {v!r}" for k, v in assign.items()) or "no varied keys"
                raise ScenarioError(f"{where}campaign {self.name!r}: scenario {index} ({shown}) is invalid: "
                                    f"{exc}") from None
            group = batch_group_key(sc.spec)
            planned.append(PlannedScenario(index, int(sc.spec.get("seed", 0)), dict(assign), sc, sc.key(),
                                           group, fault_index, sample))
        keys: dict[str, int] = {}
        for p in planned:
            if p.key in keys:  # cannot happen (names hold the index), but resume relies on it
                raise ScenarioError(f"scenarios {keys[p.key]} and {p.index} have the same key {p.key}")
            keys[p.key] = p.index
        self._planned = planned
        return planned

    def describe(self) -> str:
        """One line: the count and how it arises."""
        pairing = ""
        if self.pair:
            pairing = (f", each sample run {self.pairs} times, paired on "
                       + ", ".join(a.describe() for a in self.paired_axes))
        if self.mode == "random":
            shown = ", ".join(a.describe() for a in self.axes if a.key not in (self.pair or ())) or "no axes"
            drawn = f"{self.samples} samples of " if self.pair else ""
            return f"{self.count} scenarios (random, seed {self.seed}: {drawn}{shown}{pairing})"
        parts = []
        if self.fault is not None:
            type_axis, others = self.fault_axes[0], self.fault_axes[1:]
            per_type = []
            for kind in type_axis.values:
                fields = _fault_fields(kind)
                n = math.prod([len(a.values) for a in others if a.key in fields])
                per_type.append(f"{kind} {n}")
            parts.append("faults (" + " + ".join(per_type) + ")")
        parts += [f"{a.key} {len(a.values)}" for a in self.vary_axes if a.key not in (self.pair or ())]
        return f"{self.count} scenarios (grid: " + (" × ".join(parts) or "the base alone") + pairing + ")"

    def __repr__(self) -> str:
        return f"Campaign({self.name!r}, {self.describe()})"


def load_campaign(path: str | os.PathLike) -> Campaign:
    """Read and validate a campaign TOML file (scenarios are expanded lazily by
    :meth:`Campaign.scenarios`)."""
    p = Path(path)
    data = load_toml(p)
    try:
        campaign = Campaign.from_dict(data, base_dir=p.parent, default_name=p.stem)
    except ScenarioError as exc:
        raise ScenarioError(f"{p.name}: {exc}") from None
    campaign.source = p
    return campaign
