"""Issue 11, scenario side: bad scenario files are refused with the key named, and the
README's scenario reference is the schema's own rendering."""

import re
from pathlib import Path

import numpy as np
import pytest

from dsmc_pin import scenarios
from dsmc_pin.errors import ScenarioError
from dsmc_pin.scenarios import Scenario, builtin_scenario, load_scenario, load_toml

ROOT = Path(__file__).resolve().parents[1]


def _spec(**patch):
    return {**builtin_scenario("paper-fault-free").spec, "duration": 1.0, "dt": 0.002, **patch}


# ----------------------------------------------------------------------------- files (item 7, 9)
def test_non_utf8_file_is_a_scenario_error(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes('name = "caf\u00e9"\nduration = 1.0\n'.encode("latin-1"))
    with pytest.raises(ScenarioError, match="not UTF-8.*line 1"):
        load_scenario(p)


def test_deeply_nested_arrays_are_a_scenario_error(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("q0 = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ScenarioError, match="nested too deeply"):
        load_toml(p)


@pytest.mark.parametrize("text", ["", "# only a comment\n"])
def test_empty_scenario_file_is_refused_not_run_as_40_s_default(tmp_path, text):
    p = tmp_path / "empty.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError, match="holds no keys"):
        load_scenario(p)


# ----------------------------------------------------------------------------- values (items 7, 9)
@pytest.mark.parametrize("patch,match", [
    ({"reference": {"type": "constant"}}, r"reference\.q is required"),
    ({"disturbance": {"type": "constant"}}, r"disturbance\.torque is required"),
    ({"metrics": {"steady_from": 2.0, "windw": 1}}, r"unknown key 'metrics\.windw'"),
    ({"seed": -1, "disturbance": {"type": "random", "std": 0.1}}, r"seed must be an integer >= 0, got -1"),
    ({"sensor_noise": {"q_std": 1e-4, "seed": -3}}, r"sensor_noise\.seed must be an integer >= 0"),
    ({"disturbance": {"type": "random", "std": 0.1, "seed": -2}}, r"disturbance\.seed must be an integer >= 0"),
    ({"metrics": {"threshold": -1.0}}, r"metrics\.threshold must be > 0"),
    ({"metrics": {"threshold": 0}}, r"metrics\.threshold must be > 0"),
    ({"metrics": {"steady_from": -1.0}}, r"metrics\.steady_from must be >= 0"),
    ({"arm": {"kind": "paper", "package_dirs": [1, 2]}}, r"arm\.package_dirs must hold strings"),
    ({"arm": {"kind": "paper", "locked_joints": [3]}}, r"arm\.locked_joints must hold strings"),
    ({"disturbance": {"type": "paper", "scale": -1.0}}, r"disturbance\.scale must be >= 0"),
    ({"sensor_noise": {"q_std": [1e-4, 1e-4, 1e-4]}}, r"sensor_noise\.q_std has 3 values; this arm has 2 joints"),
    ({"disturbance": {"type": "random", "std": [0.1, 0.1, 0.1]}}, r"disturbance\.std has 3 values"),
    ({"reference": {"type": "sinusoid", "amplitude": [1, 1, 1]}}, r"reference\.amplitude has 3 values"),
])
def test_bad_values_name_the_key(patch, match):
    with pytest.raises(ScenarioError, match=match):
        Scenario(_spec(**patch))


@pytest.mark.parametrize("patch,match", [
    ({"faults": [{"type": "loss", "joint": 1, "onset": 0.5}, {"type": "loss", "joint": "j9", "onset": 0.5}]},
     r"faults\[1\]: .*'j9'.*joint1"),
    ({"faults": [{"type": "loss", "joint": 1.5, "onset": 0.5}]}, r"faults\[0\]: .*1\.5"),
    ({"arm": {"kind": "paper", "gravity": [0.0, -9.8]}}, r"\[arm\]: gravity"),
    ({"controller_arm": {"mass_scale": [1.0, 1.0, 1.0]}}, r"\[controller_arm\]: mass scale"),
    ({"arm": {"kind": "paper", "locked_joints": {"joint1": "up"}}},
     r"arm\.locked_joints\.joint1 must be a finite angle"),
])
def test_errors_say_which_table_they_come_from(patch, match):
    with pytest.raises(ScenarioError, match=match):
        Scenario(_spec(**patch))


def test_zero_disturbance_scale_is_allowed_and_switches_it_off():
    r = Scenario(_spec(disturbance={"type": "paper", "scale": 0.0}, duration=0.1)).run()
    assert np.all(r.disturbance == 0.0)


def test_scalar_mass_scale_works_and_equals_the_per_joint_form():
    """Item 22: a scalar mass_scale is accepted (the README says so)."""
    a = Scenario(_spec(controller_arm={"mass_scale": 1.05})).controller_arm()
    b = Scenario(_spec(controller_arm={"mass_scale": [1.05, 1.05]})).controller_arm()
    base = Scenario(_spec()).controller_arm()
    q = np.array([0.3, -0.4])
    np.testing.assert_allclose(a.mass_matrix(q), b.mass_matrix(q), rtol=0, atol=1e-14)
    np.testing.assert_allclose(a.mass_matrix(q), 1.05 * base.mass_matrix(q), rtol=1e-12)


# ----------------------------------------------------------------------------- selector key (item 12)
def test_reference_kind_says_the_selector_key_is_type():
    with pytest.raises(ScenarioError) as exc:
        Scenario(_spec(reference={"kind": "paper"}))
    msg = str(exc.value)
    assert "selector key" in msg and "'type'" in msg and "None" not in msg


def test_reference_with_type_and_kind_names_kind_and_the_allowed_keys():
    with pytest.raises(ScenarioError) as exc:
        Scenario(_spec(reference={"type": "paper", "kind": "paper"}))
    msg = str(exc.value)
    assert "reference.kind" in msg and "'type'" in msg and "[]" not in msg


def test_missing_selector_lists_the_types():
    with pytest.raises(ScenarioError, match=r"\[disturbance\] needs its selector key 'type'.*'random'"):
        Scenario(_spec(disturbance={"scale": 2.0}))


# ----------------------------------------------------------------------------- joints (item 16)
def test_fault_joint_by_name_and_by_index_are_the_same_scenario_run():
    f = {"type": "bias", "onset": 0.5, "bias": 2.0}
    by_name = Scenario(_spec(faults=[{**f, "joint": "joint2"}])).run()
    by_index = Scenario(_spec(faults=[{**f, "joint": 1}])).run()
    np.testing.assert_array_equal(by_name.q, by_index.q)
    assert by_name.metrics["faults"][0]["joint"] == 1


def test_unknown_joint_name_lists_the_joints():
    with pytest.raises(ScenarioError, match=r"'elbow'.*joint1.*joint2"):
        Scenario(_spec(faults=[{"type": "loss", "joint": "elbow", "onset": 0.5, "factor": 0.5}]))


# ----------------------------------------------------------------------------- resources (item 8)
def test_dt_1e_300_is_refused_with_the_step_count():
    with pytest.raises(ScenarioError, match=r"4e\+301 plant steps"):
        Scenario(_spec(dt=1e-300, duration=40.0))


def test_duration_1e12_is_refused():
    with pytest.raises(ScenarioError, match=r"1e\+15 plant steps"):
        Scenario(_spec(duration=1e12, dt=1e-3))


def test_a_run_whose_recording_cannot_fit_is_refused_with_the_estimate():
    sc = Scenario(_spec(duration=2e4, dt=1e-3))
    need = sc.recorded_bytes()
    # 2e7 samples of 2 joints: at least q, v, q_ref, v_ref, tau_cmd, tau_applied, disturbance in float64
    assert 2e7 * 2 * 7 * 8 <= need <= 2e7 * 2 * 20 * 8
    gib = need / 2 ** 30
    with pytest.raises(ScenarioError, match=rf"2e\+07 samples .* needs about {gib:.3g} GiB.* 4 GiB"):
        sc.check_resources(available=4 * 2 ** 30)
    sc.check_resources(available=int(2.5 * need))
    # The same run recording nothing needs no memory for histories.
    assert Scenario(_spec(duration=2e4, dt=1e-3, record_every=0)).recorded_bytes() == 0
    with pytest.raises(ScenarioError, match="memory available"):
        Scenario(_spec()).check_resources(available=1000)


# ----------------------------------------------------------------------------- record_every = 0 (item 4)
def test_record_every_zero_returns_the_metrics_and_no_samples():
    r = Scenario(_spec(record_every=0)).run()
    assert r is not None and r.t.shape == (0,) and r.q.shape == (0, 2)
    full = Scenario(_spec()).run()
    assert r.metrics["rms_error"] == pytest.approx(full.metrics["rms_error"], rel=1e-12)
    assert r.metrics["steps"] == full.metrics["steps"] == 500


# ----------------------------------------------------------------------------- reference (items 12, 17)
def test_readme_scenario_reference_is_the_rendered_schema():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    m = re.search(r"<!-- scenario-reference:begin[^>]*-->\n(.*?)<!-- scenario-reference:end -->", text, re.S)
    assert m, "README lacks the generated scenario reference block"
    assert m.group(1) == scenarios.schema_markdown(), (
        "README's scenario reference is stale: paste the output of "
        "`python -c 'from dsmc_pin.scenarios import schema_markdown; print(schema_markdown())'`")


def test_reference_names_every_key_selector_and_fault_key():
    import msgspec

    from dsmc_pin import config
    from dsmc_pin.faults import FAULT_TYPES

    md = scenarios.schema_markdown()
    for table in (config.ScenarioFile, config.ArmTable, config.SensorNoiseTable, config.BoundsTable,
                  config.MetricsTable, config.SensorsTable, config.ActuatorsTable, config.DiagnosisTable):
        for f in msgspec.structs.fields(table):
            assert f"`{f.encode_name}`" in md, (table, f.name)
    assert "`[reference]`: the selector key is `type`" in md
    assert "`[disturbance]`: the selector key is `type`" in md
    for where, kinds in (("reference", config.REFERENCE_TYPES), ("disturbance", config.DISTURBANCE_TYPES)):
        section = md[md.index(f"`[{where}]`: the selector"):]
        section = section[:section.index("\n\n", section.index("|---"))]
        for cls in kinds:
            kind = cls.__struct_config__.tag
            row = next(line for line in section.splitlines() if line.startswith(f"| `{kind}` |"))
            for f in msgspec.structs.fields(cls):
                assert f"`{f.encode_name}`" in row, (kind, f.name)
    import dataclasses

    for kind, cls in FAULT_TYPES.items():
        row = next(line for line in md.splitlines() if line.startswith(f"| `{kind}` |"))
        for f in dataclasses.fields(cls):
            if f.name not in ("joint", "onset", "end"):
                assert f"`{f.name}`" in row, (kind, f.name)
