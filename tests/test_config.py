"""The file formats (dsmc_pin.config): typed scenario and campaign tables, their errors,
the generated key references and JSON Schemas, and the one canonical-JSON key."""

import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

import msgspec
import numpy as np
import pytest

from dsmc_pin import config
from dsmc_pin.campaigns import Campaign, load_campaign
from dsmc_pin.errors import DsmcError, ScenarioError
from dsmc_pin.metrics import MetricsConfig
from dsmc_pin.scenarios import BUILTIN_SCENARIOS, Scenario, builtin_scenario, canonical_json, content_key
from dsmc_pin.simulation import SimOptions

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGN_FILES = sorted((ROOT / "campaigns").glob("*.toml"))


def _spec(**patch):
    return {**builtin_scenario("paper-fault-free").spec, "duration": 1.0, "dt": 0.002, **patch}


def _all_structs():
    """Every Struct the two file formats are made of (the fault tables included)."""
    seen, todo = {}, [config.ScenarioFile, config.CampaignFile]
    while todo:
        cls = todo.pop()
        if cls in seen:
            continue
        seen[cls] = None
        for f in msgspec.structs.fields(cls):
            todo += [t for t in _struct_types(f.type)]
    return list(seen)


def _struct_types(tp):
    import typing

    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        return [tp]
    return [s for a in typing.get_args(tp) for s in _struct_types(a)]


# ----------------------------------------------------------------------------- what the repository ships decodes
@pytest.mark.parametrize("name", sorted(BUILTIN_SCENARIOS))
def test_every_builtin_scenario_decodes_through_the_structs(name):
    spec = BUILTIN_SCENARIOS[name]()
    cfg = msgspec.convert(spec, config.ScenarioFile, strict=True)
    assert cfg.duration == spec["duration"] and cfg.dt == spec["dt"]
    assert len(cfg.faults) == len(spec.get("faults", []))
    for table, given in zip(cfg.faults, spec.get("faults", []), strict=True):
        assert type(table) is config.FAULT_TABLES[given["type"]] and table.onset == given["onset"]


@pytest.mark.parametrize("path", CAMPAIGN_FILES, ids=[p.name for p in CAMPAIGN_FILES])
def test_every_campaign_file_decodes_through_the_structs(path):
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    cfg = msgspec.convert(data, config.CampaignFile, strict=True)
    assert cfg.name == data.get("name", "campaign") and cfg.mode == data.get("mode", "grid")
    base = data.get("base", {})
    if isinstance(base, dict):   # the scenario keys the base overrides are scenario keys
        config.decode({k: v for k, v in base.items() if k != "scenario"}, config.ScenarioFile)


def test_campaign_files_exist():
    assert len(CAMPAIGN_FILES) >= 3, CAMPAIGN_FILES


# ----------------------------------------------------------------------------- JSON Schemas
def test_committed_json_schemas_are_what_the_structs_generate():
    for name, schema in config.json_schemas().items():
        path = ROOT / "schemas" / name
        assert path.is_file(), f"{path} missing: run python -m dsmc_pin.config --write-schemas"
        assert json.loads(path.read_text(encoding="utf-8")) == schema, (
            f"{path} is stale: run python -m dsmc_pin.config --write-schemas")
    assert config.stale_schemas(ROOT / "schemas") == []


@pytest.mark.slow
def test_the_check_command_finds_a_stale_schema(tmp_path):
    folder = tmp_path / "schemas"
    config.write_schemas(folder)
    assert config.stale_schemas(folder) == []
    p = folder / "campaign.schema.json"
    p.write_text(p.read_text().replace('"grid"', '"lattice"'))
    assert config.stale_schemas(folder) == ["campaign.schema.json"]
    run = [sys.executable, "-m", "dsmc_pin.config", "--check", "--root"]
    r = subprocess.run([*run, str(ROOT)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([*run, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "stale: ['campaign.schema.json']" in r.stderr, r.stderr


def test_schemas_carry_the_rules_and_a_description_of_every_key():
    scenario = config.json_schemas()["scenario.schema.json"]
    defs = scenario["$defs"]
    assert defs["ScenarioFile"]["additionalProperties"] is False
    assert {"type": "integer", "minimum": 0} in defs["SensorsTable"]["properties"]["latency"]["anyOf"]
    assert defs["ScenarioFile"]["properties"]["dt"]["exclusiveMinimum"] == 0
    assert defs["MetricsTable"]["properties"]["threshold"]["exclusiveMinimum"] == 0
    assert defs["ArmTable"]["properties"]["kind"]["enum"] == ["example-robot-data", "paper", "urdf"]
    campaign = config.json_schemas()["campaign.schema.json"]["$defs"]
    assert campaign["RunTable"]["properties"]["chunk_size"]["minimum"] == 1
    for schema in (scenario["$defs"], campaign):
        for name, d in schema.items():
            for key, prop in d.get("properties", {}).items():
                if key != "type":      # a selector's tag is described by its table
                    assert prop.get("description"), (name, key)


@pytest.mark.slow
def test_builtins_and_campaign_files_validate_against_the_json_schemas():
    jsonschema = pytest.importorskip("jsonschema")
    schemas = {n: json.loads((ROOT / "schemas" / n).read_text()) for n in config.json_schemas()}
    for name in BUILTIN_SCENARIOS:
        jsonschema.validate(BUILTIN_SCENARIOS[name](), schemas["scenario.schema.json"])
    for path in CAMPAIGN_FILES:
        jsonschema.validate(tomllib.loads(path.read_text()), schemas["campaign.schema.json"])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_spec(sensors={"latency": -1}), schemas["scenario.schema.json"])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_spec(faults=[{"type": "loss", "joint": 0, "onset": 1, "fctor": 1}]),
                            schemas["scenario.schema.json"])


# ----------------------------------------------------------------------------- errors: key paths
@pytest.mark.parametrize("patch,expected", [
    ({"sensors": {"q_std": -1.0}}, "sensors.q_std must be >= 0, got -1.0"),
    ({"sensors": {"q_std": [1e-4, -1.0]}}, "sensors.q_std must hold numbers >= 0, got -1.0 (entry 1)"),
    ({"faults": [{"type": "loss", "joint": 0, "onset": 0.5}, {"type": "loss", "joint": 0, "onset": "x"}]},
     "faults[1]: onset must be a number, got str 'x'"),
    ({"faults": [{"type": "loss", "joint": 0}]}, "faults[0]: onset is required here (time the fault starts, s)"),
    ({"faults": [{"type": "melt", "joint": 0, "onset": 0.5}]},
     "faults[0]: type 'melt' is unknown; valid: 'loss' | 'stuck' | 'bias' | 'intermittent' | 'drift' | 'locked'"),
    ({"arm": {"kind": "paper", "friction": {"viscous": 0.1, "viscus": 1}}},
     "unknown key 'arm.friction.viscus'; allowed keys here: ['coulomb', 'coulomb_velocity', 'viscous']"),
    ({"arm": {"kind": "paper", "locked_joints": {"joint1": 0.0, "joint2": "up"}}},
     "arm.locked_joints.joint2 must be a finite angle in rad, got str 'up'"),
    ({"arm": {"kind": "mujoco"}}, "arm.kind must be one of ['example-robot-data', 'paper', 'urdf'], got 'mujoco'"),
    ({"reference": {"type": "spline"}}, "reference.type 'spline' is unknown; valid: 'paper' | 'sinusoid' | 'constant'"),
    ({"disturbance": {"type": "random", "hold": 0.0}}, "disturbance.hold must be > 0, got 0.0"),
    ({"disturbance": {"type": "paper", "std": 0.1}},
     "unknown key 'disturbance.std' for disturbance.type = 'paper'; allowed keys here: ['scale', 'type']"),
    ({"record_every": 1.5}, "record_every must be an integer >= 0, got float 1.5"),
    ({"seed": True}, "seed must be an integer >= 0, got a boolean"),
    ({"bounds": {"q_max": float("inf")}}, "bounds.q_max must be finite, got inf"),
    ({"q0": [0.0, float("nan")]}, "q0[1] must be finite, got nan"),
    ({"controller": "dsmc"}, "controller must be a table, got str 'dsmc'"),
])
def test_errors_name_the_key_path_and_what_is_allowed(patch, expected):
    with pytest.raises(ScenarioError) as info:
        Scenario(_spec(**patch))
    assert expected in str(info.value), str(info.value)
    assert isinstance(info.value, DsmcError) and isinstance(info.value, ValueError)
    assert "$." not in str(info.value)          # msgspec's path is turned into the dotted one


def test_an_unknown_top_level_key_lists_every_valid_key():
    with pytest.raises(ScenarioError) as info:
        Scenario(_spec(sensorz={}))
    allowed = re.search(r"allowed keys here: (\[.*\])", str(info.value))
    assert allowed and eval(allowed[1]) == sorted(f.encode_name for f in msgspec.structs.fields(config.ScenarioFile))


def test_a_new_table_is_a_field_and_its_keys_are_checked():
    """Adding a table to a file format is a Struct and a field: its unknown keys are refused
    with the dotted path, its bounds are checked, and it appears in the reference."""
    class Demo(config._Table):
        delay: float = msgspec.field(default=0.0)

    File = msgspec.defstruct("File", [("sensorsx", Demo, msgspec.field(default_factory=Demo))],
                             bases=(config._Table,))
    assert config.decode({"sensorsx": {"delay": 0.001}}, File).sensorsx.delay == 0.001
    with pytest.raises(ScenarioError, match=r"unknown key 'sensorsx\.dealy'; allowed keys here: \['delay'\]"):
        config.decode({"sensorsx": {"dealy": 0.001}}, File)
    assert "| `delay` | a number | `0` |" in "\n".join(config._rows(Demo))


def test_decode_with_where_names_the_table():
    with pytest.raises(ScenarioError, match=r"unknown key 'controller_arm\.mas'"):
        config.decode({"mas": 1}, config.ArmTable, "controller_arm")
    assert config.decode({"kind": "urdf", "name": "a.urdf"}, config.ArmTable, "arm").name == "a.urdf"


@pytest.mark.parametrize("data,expected", [
    ({"name": "x", "colour": 1}, "unknown key 'colour'; allowed keys here: ['base', 'description', 'fault'"),
    ({"name": "x", "run": {"chunk_size": 0}}, "run.chunk_size must be >= 1, got 0"),
    ({"name": "x", "output": {"worst": -1}}, "output.worst must be >= 0, got -1"),
    ({"name": "x", "output": {"save_trajectories": [-1]}}, "output.save_trajectories must hold"),
    ({"name": "", "base": "paper-fault-free"}, "name must be a non-empty string, got ''"),
    ({"name": "x", "samples": 0, "mode": "random"}, "samples must be >= 1, got 0"),
    ({"name": "x", "mode": "lattice"}, "mode must be one of ['grid', 'random'], got 'lattice'"),
])
def test_campaign_errors_name_the_key(data, expected):
    with pytest.raises(ScenarioError) as info:
        Campaign.from_dict(data)
    assert expected in str(info.value), str(info.value)


def test_the_python_campaign_constructor_checks_the_same_types():
    with pytest.raises(ScenarioError, match=r"seed must be an integer >= 0, got a boolean"):
        Campaign("paper-fault-free", seed=True)
    with pytest.raises(ScenarioError, match=r"run\.chunk_size must be an integer >= 1, got float 2\.5"):
        Campaign("paper-fault-free", run={"chunk_size": 2.5})


# ----------------------------------------------------------------------------- defaults are the engine's
def test_struct_defaults_are_the_engines_defaults():
    cfg = config.ScenarioFile()
    assert (cfg.metrics.steady_from, cfg.metrics.threshold) == (MetricsConfig().steady_from, MetricsConfig().threshold)
    opts = SimOptions(duration=cfg.duration, dt=cfg.dt)
    assert (cfg.bounds.q_max, cfg.bounds.v_max) == (opts.q_max, opts.v_max)
    from dsmc_pin.faults import FAULT_TYPES

    for kind, cls in FAULT_TYPES.items():
        import dataclasses

        table = config.FAULT_TABLES[kind]
        assert {f.name for f in msgspec.structs.fields(table)} == {f.name for f in dataclasses.fields(cls)}
        made = msgspec.convert({"type": kind, "joint": 0, "onset": 1.0}, table)
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                assert getattr(made, f.name) == f.default, (kind, f.name)


def test_scenario_exposes_the_typed_tables():
    sc = builtin_scenario("paper-realistic")
    assert isinstance(sc.config, config.ScenarioFile)
    assert sc.config.sensors.latency == 1 and sc.config.actuators.limit == "urdf"
    assert isinstance(sc.config.disturbance, config.PaperDisturbanceTable)
    assert Scenario(_spec()).config.sensors is None


# ----------------------------------------------------------------------------- generated references
def test_references_name_every_key_of_every_struct():
    text = config.schema_markdown() + config.campaign_markdown()
    for cls in _all_structs():
        for f in msgspec.structs.fields(cls):
            assert re.search(rf"`(\w+\.)?{f.encode_name}`", text), (cls.__name__, f.name)   # friction.viscous


def test_docs_file_formats_holds_the_generated_references():
    text = (ROOT / "docs" / "file_formats.md").read_text(encoding="utf-8")
    for name, render in (("scenario", config.schema_markdown), ("campaign", config.campaign_markdown)):
        m = re.search(rf"<!-- {name}-keys:begin[^>]*-->\n(.*?)<!-- {name}-keys:end -->", text, re.S)
        assert m, name
        assert m.group(1) == render(), f"docs/file_formats.md: the {name} reference is stale"
    assert "schemas/scenario.schema.json" in text and "schemas/campaign.schema.json" in text


# ----------------------------------------------------------------------------- canonical JSON, written once
def test_scenario_and_campaign_keys_are_one_canonical_json_hash():
    spec = _spec()
    reordered = dict(reversed(list(spec.items())))
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"))
    assert canonical_json(spec) == canonical_json(reordered) == text
    assert Scenario(spec).key() == Scenario(reordered).key() == hashlib.sha256(text.encode()).hexdigest()[:16]
    camp = load_campaign(ROOT / "campaigns" / "smoke.toml")
    ident = json.dumps(camp.identity(), sort_keys=True, separators=(",", ":"))
    assert camp.identity_hash() == hashlib.sha256(ident.encode()).hexdigest()[:16] == content_key(camp.identity())


def test_mass_error_draws_independent_per_link_factors_from_its_seed():
    """[controller_arm] mass_error: each link's mass times its own factor in
    [1 − e, 1 + e], the same for the same seed, another for another seed; a uniform
    mass_scale on top multiplies (issue 19: a uniform error tests nothing for the DSMC)."""
    from dsmc_pin.scenarios import mass_errors

    def model_masses(spec):
        plant, case, _ = Scenario(spec).build()
        return (np.array([i.mass for i in plant.model.inertias[1:]]),
                np.array([i.mass for i in case.controller.arm.model.inertias[1:]]))

    spec = {"controller_arm": {"mass_error": 0.15, "mass_error_seed": 3}, "duration": 0.1}
    true, model = model_masses(spec)
    ratio = model / true
    np.testing.assert_allclose(ratio, mass_errors(2, 0.15, 3), rtol=1e-12)
    assert np.all(np.abs(ratio - 1.0) <= 0.15) and abs(ratio[0] - ratio[1]) > 1e-3
    _, again = model_masses(spec)
    np.testing.assert_array_equal(again, model)
    _, other = model_masses({**spec, "controller_arm": {"mass_error": 0.15, "mass_error_seed": 4}})
    assert not np.allclose(other, model)
    _, scaled = model_masses({**spec, "controller_arm": {"mass_error": 0.15, "mass_error_seed": 3,
                                                         "mass_scale": 2.0}})
    np.testing.assert_allclose(scaled, 2.0 * model, rtol=1e-12)
    np.testing.assert_array_equal(mass_errors(5, 0.1, 7)[:3], mass_errors(3, 0.1, 7))
    with pytest.raises(DsmcError, match="mass_error"):
        Scenario({"controller_arm": {"mass_error": 1.5}}).build()


def test_friction_scale_sizes_the_friction_per_joint():
    """``[arm] friction_scale`` multiplies both coefficients joint by joint (the
    generalisation benchmark sizes its friction levels to light wrists with it); a bad
    scale is refused with its value."""
    from dsmc_pin.errors import ScenarioError
    from dsmc_pin.scenarios import build_arm

    arm = build_arm({"kind": "paper", "friction": {"viscous": 1.0, "coulomb": 2.0}, "friction_scale": [1.0, 0.25]})
    np.testing.assert_allclose(arm.friction.viscous, [1.0, 0.25])
    np.testing.assert_allclose(arm.friction.coulomb, [2.0, 0.5])
    plain = build_arm({"kind": "paper", "friction": {"viscous": 1.0, "coulomb": 2.0}})
    np.testing.assert_allclose(plain.friction.coulomb, [2.0, 2.0])
    with pytest.raises(ScenarioError, match=r"friction_scale must be finite and >= 0, got \[1.0, -1.0\]"):
        build_arm({"kind": "paper", "friction": {"viscous": 1.0}, "friction_scale": [1.0, -1.0]})
    with pytest.raises(ScenarioError, match="friction_scale has 3 entries"):
        build_arm({"kind": "paper", "friction": {"viscous": [1.0, 1.0]}, "friction_scale": [1.0, 1.0, 1.0]})
